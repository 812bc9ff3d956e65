"""No tracked file holds an absolute path of a developer's machine (a checkout folder, a home folder):
such a path means nothing on another machine and tells the world how one was laid out."""

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: a checkout or home folder (work, root, home/NAME, Users/NAME at the top of the file system), not
#: inside a longer word or a relative path; the samples below are split so that this file holds none
MACHINE_PATH = re.compile(r"(?<![\w.~/-])/(?:work|root|hom[e]/[^/\s\"'`]+|User[s]/[^/\s\"'`]+)/")


def tracked_files() -> list[Path]:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    listed = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    return [ROOT / name for name in listed.decode().split("\0") if name]


def machine_paths(text: str) -> list[str]:
    return [line.strip()[:120] for line in text.splitlines() if MACHINE_PATH.search(line)]


@pytest.mark.parametrize(
    "line",
    [
        'sys.path.insert(0, "/' + 'work/checkout/examples")',
        "--init-from /" + "root/models/b3.json",
        "cd /" + "home/alice/src",
    ],
)
def test_a_machine_path_is_found(line):
    assert machine_paths(line) == [line]


@pytest.mark.parametrize("line", ["--out /tmp/run", "src/surrogate_nmpc/models/b3.json", "network/work/x"])
def test_a_portable_path_is_not(line):
    assert machine_paths(line) == []


def test_no_tracked_file_holds_a_machine_path():
    found = []
    for path in tracked_files():
        if not path.is_file():  # deleted in the work tree, not yet committed
            continue
        data = path.read_bytes()
        if b"\0" in data:  # binary: figures, weights
            continue
        found += [
            f"{path.relative_to(ROOT)}: {line}" for line in machine_paths(data.decode("utf-8", "replace"))
        ]
    assert found == []
