"""`report.html`: one self-contained page of a bench (tables, figures, unfinished cases, provenance),
rendered here in a real headless Chromium (`make test` installs one from the system's packages where
it can; the browser checks skip only where there is none)."""

import base64
import re
import shutil
import subprocess
import sys
from html.parser import HTMLParser

import pytest

pytest.importorskip("casadi")
pytest.importorskip("matplotlib")

MATRIX = """
name = "page"

[[case]]
id = "b1-mechanistic"
plant = "b1"
backend = "casadi-ipopt"

[[case]]
id = "b1-pinn-20-nodes"
plant = { name = "b1", options = { n_nodes = 20 } }
surrogate = "pinn"
embedding = "efe"
backend = "casadi-ipopt"
"""

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


class _Page(HTMLParser):
    def __init__(self):
        super().__init__()
        self.tables, self.images, self.scripts, self.links, self.cells = 0, [], 0, [], []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        self.tables += tag == "table"
        self.scripts += tag == "script"
        if tag == "img":
            self.images.append(attrs.get("src", ""))
        if tag in ("link", "a") and attrs.get("href"):
            self.links.append(attrs["href"])

    def handle_data(self, data):
        self.cells.append(data)


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    folder = tmp_path_factory.mktemp("page")
    (folder / "page.toml").write_text(MATRIX)
    out = folder / "out"
    done = subprocess.run(
        [sys.executable, "-m", "surrogate_nmpc.cli", "bench", str(folder / "page.toml"), "--out", str(out)]
        + ["--steps", "3", "--html"],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return out / "report.html"


def test_the_page_holds_the_tables_the_figures_and_the_unfinished_cases_and_needs_nothing_else(page):
    parsed = _Page()
    parsed.feed(page.read_text(encoding="utf-8"))
    text = " ".join(parsed.cells)
    assert parsed.tables >= 2  # the combinations and the cases that did not complete
    assert "b1-mechanistic" in text and "completed" in text
    assert (
        "the pinn model was trained for n_nodes = 10, not 20" in text
    )  # the not-applicable case, its reason
    assert "surrogate-nmpc" in text and "Provenance" in text
    assert len(parsed.images) >= 2  # fig 9 and fig 10
    for src in parsed.images:  # every figure inside the page, a PNG
        prefix = "data:image/png;base64,"
        assert src.startswith(prefix)
        assert base64.b64decode(src[len(prefix) :])[:8] == b"\x89PNG\r\n\x1a\n"
    assert parsed.scripts == 0 and not parsed.links  # nothing to fetch, nothing to run


def test_the_page_renders_in_a_headless_browser_without_script_errors(page, tmp_path):
    browser = next((path for name in BROWSERS if (path := shutil.which(name))), None)
    if browser is None:
        pytest.skip(
            "no Chromium here (make test installs one with apt-get where it may: apt-get install chromium)"
        )
    common = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--enable-logging=stderr", "--v=0"]
    dumped = subprocess.run(
        [*common, "--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120
    )
    assert dumped.returncode == 0, dumped.stderr[-2000:]
    assert not re.search(r"CONSOLE.*(Uncaught|Error)", dumped.stderr), dumped.stderr[-2000:]
    dom = dumped.stdout
    assert dom.count("<table") >= 2 and dom.count("<img") >= 2 and "not applicable" in dom
    shot = tmp_path / "laptop.png"
    rendered = subprocess.run(
        [*common, "--window-size=1366,768", f"--screenshot={shot}", page.as_uri()],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert rendered.returncode == 0 and shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", rendered.stderr[-2000:]
    import matplotlib.image

    pixels = matplotlib.image.imread(shot)
    assert pixels.shape[:2] == (768, 1366) and pixels.std() > 0.01  # a laptop screen of something, not blank
