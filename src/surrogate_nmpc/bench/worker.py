"""One bench combination in its own process: `python -m surrogate_nmpc.bench.worker CASE_DIR`.

Reads `case.json` (written by the runner), builds the closed loop and runs it into CASE_DIR,
continuing from the steps already recorded there. It stops itself between steps when the case's
time limit (counted from the start of this process, build included) is reached; the runner kills it
if a single solve overruns. Exit status: 0 when the run ended normally or at its limit, 2 on a
library error, 130 when interrupted.

A worker dies with its bench, however the bench ends (SIGKILL, a closed terminal, a crash): one left
running would write the same steps as the worker of a resumed bench. Its stdin is a pipe that the
bench holds open and never writes, so end-of-file there means the bench is gone (run it by hand with
stdin left open, e.g. from a terminal).
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

CASE_FILE = "case.json"
PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>


def die_with_parent() -> None:
    """Be killed when the bench ends, records so far kept (steps are flushed one by one, a line cut
    short is dropped on resume). On Linux the kernel does it (PR_SET_PDEATHSIG), which works even
    while a solver holds the interpreter; a thread waiting for end-of-file on stdin does it
    everywhere, and covers a bench that ended before this process got here."""
    kill = getattr(signal, "SIGKILL", signal.SIGTERM)  # Windows has no SIGKILL; its SIGTERM is as final
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(kill), 0, 0, 0)
        except (OSError, AttributeError):
            pass  # the thread below still does it

    def watch() -> None:
        while os.read(0, 4096):  # the raw descriptor: a buffered stdin would block the interpreter's exit
            pass
        os.kill(os.getpid(), kill)

    threading.Thread(target=watch, name="bench-watchdog", daemon=True).start()


def main(argv=None) -> int:
    started = time.monotonic()
    case_dir = Path((argv or sys.argv[1:])[0])
    case = json.loads((case_dir / CASE_FILE).read_text(encoding="utf-8"))
    deadline = started + case["time_limit_s"] if case.get("time_limit_s") else None

    from ..controller import assemble_experiment, build_into
    from ..errors import SurrogateNMPCError
    from ..interrupts import interrupt_on_signals

    try:
        with interrupt_on_signals():
            # a problem too large to build leaves the summary of a failed run in the case's folder
            loop = build_into(assemble_experiment(case["experiment"]), case_dir)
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
    die_with_parent()
    sys.exit(main())
