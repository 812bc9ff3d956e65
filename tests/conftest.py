import importlib.util
import json
import os

import numpy as np
import pytest

from surrogate_nmpc.plugins import load_registry


def needs(*modules):
    """Skip marker for optional dependencies, with the missing module named."""
    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    return pytest.mark.skipif(bool(missing), reason=f"needs {', '.join(missing)}")


@pytest.fixture(scope="session")
def registry():
    return load_registry()


def read_jsonl(path):
    with open(path, encoding="utf-8") as fh:
        return [json.loads(line) for line in fh]


def assert_report_rebuilds(out, names, figures: bool = False) -> None:
    """`surrogate-nmpc report OUT` writes the bench tables `names` again, byte for byte, from the records
    (and the figures, with `figures`)."""
    import subprocess
    import sys

    before = {name: (out / name).read_text() for name in names}
    for name in before:
        (out / name).unlink()
    rep = subprocess.run(
        [
            sys.executable,
            "-m",
            "surrogate_nmpc.cli",
            "report",
            str(out),
            "--overwrite",  # the report's other tables are still there
            *([] if figures else ["--no-figures"]),
        ],
        capture_output=True,
        text=True,
    )
    assert rep.returncode == 0, rep.stderr
    assert {name: (out / name).read_text() for name in before} == before


def random_horizon_point(plant, steps: int, moves: int, seed: int = 0) -> np.ndarray:
    """y = (x_0..x_P, u_0..u_{M-1}) of the horizon's external equations, uniform inside the plant's bounds."""
    rng = np.random.default_rng(seed)
    lo, hi = plant.state_bounds()
    u_lo, u_hi = plant.input_bounds()
    return np.concatenate(
        [
            rng.uniform(lo, hi, (steps + 1, *plant.state_shape)).ravel(),
            rng.uniform(u_lo, u_hi, (moves, plant.n_inputs)).ravel(),
        ]
    )


def steps_array(steps, key):
    return np.array([s[key] for s in steps], dtype=float)


def pythonpath_with(folder) -> str:
    """PYTHONPATH with `folder` in front of the inherited one: how a subprocess finds a fake plugin."""
    return os.pathsep.join(p for p in (str(folder), os.environ.get("PYTHONPATH")) if p)


def fake_distribution(site, name, module, source=None):
    """An installed-looking distribution `name` 9.9 in folder `site` (put it on PYTHONPATH) whose entry
    point `name` loads `module`, written from `source`: a real third-party plugin, for subprocess tests."""
    dist = site / f"{name}-9.9.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 9.9\n")
    (dist / "entry_points.txt").write_text(f"[surrogate_nmpc]\n{name} = {module}\n")
    if source is not None:
        (site / f"{module}.py").write_text(source)


def assert_loads_no_heavy_library(code: str) -> None:
    """Run `code` in a fresh interpreter and fail if it imported torch, CasADi, Pyomo or OMLT."""
    import subprocess
    import sys

    check = (
        f"{code}\nimport sys\n"
        "heavy = [m for m in sys.modules if m.split('.')[0] in ('torch', 'casadi', 'pyomo', 'omlt')]\n"
        "assert not heavy, heavy\n"
    )
    subprocess.run([sys.executable, "-c", check], check=True, capture_output=True)
