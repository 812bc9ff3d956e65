"""mypy on src/ against a baseline that only shrinks: `make typecheck`.

The baseline (`tools/mypy-baseline.txt`) holds the errors the code had when type checking began, one
per line as `path: message  [code]` (no line number, so edits above an error do not move it). Any error
beyond those fails, and so does an entry that no longer occurs: `--shrink` drops those from the file
(it never adds one), so fixing a module makes the baseline smaller for good.
"""

from __future__ import annotations

import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BASELINE = ROOT / "tools" / "mypy-baseline.txt"
ERROR = re.compile(r"^(?P<path>[^:\s]+\.py):\d+(?::\d+)?: error: (?P<rest>.*)$")


def errors(mypy_output: str) -> Counter[str]:
    """The error lines of mypy's output without their line numbers, counted."""
    return Counter(
        f"{m['path']}: {m['rest']}" for line in mypy_output.splitlines() if (m := ERROR.match(line.strip()))
    )


def errors_in(path: Path) -> Counter[str]:
    """The baseline file's entries, counted."""
    lines = path.read_text().splitlines() if path.exists() else []
    return Counter(line for line in lines if line.strip())


def compare(found: Counter[str], baseline: Counter[str]) -> tuple[Counter[str], Counter[str]]:
    """(errors beyond the baseline, baseline entries that no longer occur)."""
    return found - baseline, baseline - found


def main(argv: list[str]) -> int:
    proc = subprocess.run(
        [sys.executable, "-m", "mypy"], cwd=ROOT, capture_output=True, text=True, stdin=subprocess.DEVNULL
    )
    if proc.returncode not in (0, 1):  # 2: mypy itself failed (bad configuration, a crash)
        sys.stderr.write(proc.stdout + proc.stderr)
        return proc.returncode
    found = errors(proc.stdout)
    baseline = errors_in(BASELINE)
    new, fixed = compare(found, baseline)
    if fixed and "--shrink" in argv:
        baseline -= fixed
        BASELINE.write_text("".join(f"{entry}\n" for entry in sorted(baseline.elements())))
        print(f"mypy baseline: {sum(fixed.values())} fixed error(s) removed")
        fixed = Counter()
    for line in proc.stdout.splitlines():
        if (m := ERROR.match(line.strip())) and f"{m['path']}: {m['rest']}" in new:
            print(line)
    if new:
        print(f"mypy: {sum(new.values())} error(s) not in {BASELINE.relative_to(ROOT)}: fix them")
    if fixed:
        print(
            f"mypy: {sum(fixed.values())} baseline error(s) no longer occur: run `{Path(__file__).name} --shrink`"
        )
        for entry in sorted(fixed):
            print(f"  {entry}")
    if not new and not fixed:
        print(f"mypy: no errors beyond the baseline ({sum(baseline.values())} left to fix)")
    return 1 if new or fixed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
