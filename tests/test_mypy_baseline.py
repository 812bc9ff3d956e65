"""The type-check baseline only shrinks: an error beyond it fails, one fixed must leave it."""

import importlib.util
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
spec = importlib.util.spec_from_file_location("mypy_baseline", ROOT / "tools" / "mypy_baseline.py")
mypy_baseline = importlib.util.module_from_spec(spec)
spec.loader.exec_module(mypy_baseline)

OUTPUT = """\
src/surrogate_nmpc/a.py:12: error: Item "None" of "X | None" has no attribute "y"  [union-attr]
src/surrogate_nmpc/a.py:40: note: See https://mypy.readthedocs.io
src/surrogate_nmpc/b.py:3:7: error: Name "z" is not defined  [name-defined]
Found 2 errors in 2 files (checked 2 source files)
"""


def test_errors_are_keyed_without_their_line_numbers_and_notes_are_left_out():
    assert mypy_baseline.errors(OUTPUT) == Counter(
        {
            'src/surrogate_nmpc/a.py: Item "None" of "X | None" has no attribute "y"  [union-attr]': 1,
            'src/surrogate_nmpc/b.py: Name "z" is not defined  [name-defined]': 1,
        }
    )
    moved = OUTPUT.replace("a.py:12:", "a.py:90:")
    assert mypy_baseline.errors(moved) == mypy_baseline.errors(OUTPUT)  # an edit above it moves nothing


def test_a_new_error_and_a_fixed_one_are_both_reported():
    baseline = mypy_baseline.errors(OUTPUT)
    a, b = sorted(baseline)
    new, fixed = mypy_baseline.compare(Counter({a: 2}), baseline)
    assert new == Counter({a: 1}) and fixed == Counter({b: 1})
    assert mypy_baseline.compare(baseline, baseline) == (Counter(), Counter())


def test_the_checked_in_baseline_is_sorted_and_names_files_that_exist():
    entries = mypy_baseline.errors_in(mypy_baseline.BASELINE)
    lines = mypy_baseline.BASELINE.read_text().splitlines()
    assert lines == sorted(lines)
    assert all((ROOT / entry.split(":", 1)[0]).is_file() for entry in entries)
