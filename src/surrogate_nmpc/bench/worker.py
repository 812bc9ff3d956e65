"""One bench combination in its own process: `python -m surrogate_nmpc.bench.worker CASE_DIR`.

Reads `case.json` (written by the runner), builds the closed loop and runs it into CASE_DIR,
continuing from the steps already recorded there. It stops itself between steps when the case's
time limit (counted from the start of this process, build included) is reached; the runner kills it
if a single solve overruns. Exit status: 0 when the run ended normally or at its limit, 2 on a
library error, 130 when interrupted.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

CASE_FILE = "case.json"


def main(argv=None) -> int:
    started = time.monotonic()
    case_dir = Path((argv or sys.argv[1:])[0])
    case = json.loads((case_dir / CASE_FILE).read_text(encoding="utf-8"))
    deadline = started + case["time_limit_s"] if case.get("time_limit_s") else None

    from .. import build
    from ..errors import SurrogateNMPCError
    from ..interrupts import interrupt_on_signals

    try:
        with interrupt_on_signals():
            loop = build(case["experiment"])
            print(f"built in {loop.build_time_s:.2f} s: {loop.problem.n_variables} variables", flush=True)
            summary = loop.run(case_dir, resume=True, deadline=deadline)
    except KeyboardInterrupt:
        return 130
    except SurrogateNMPCError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return 2
    print(f"ended: {summary['completed']} after {summary['n_steps']} steps", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
