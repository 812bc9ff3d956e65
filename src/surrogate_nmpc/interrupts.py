"""Stopping long runs cleanly: Ctrl-C, SIGTERM and SIGHUP become KeyboardInterrupt, and are not lost.

Closed loops, benches and training runs catch KeyboardInterrupt to close their records (steps,
summaries, checkpoints). SIGTERM (a scheduler's or `kill`'s) and SIGHUP (a closed terminal, a
dropped ssh connection) would otherwise end the process without that, and a process started in the
background may have SIGINT ignored. SIGHUP is left alone where it is ignored (`nohup`), which asks
the process to outlive its terminal. Solvers that run Python callbacks (CasADi's Ipopt interface,
cyipopt) catch the exception raised inside them and return an error status instead, so the
handler also records the request: `take_request()` after a solve tells the caller to stop.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager

_requested = False
_deferring = 0  # depth of `deferred_interrupts` blocks
_pending = False  # an interrupt arrived inside one of them


def _interrupt(signum, frame):
    global _requested, _pending
    _requested = True
    if _deferring:
        _pending = True
        return
    raise KeyboardInterrupt


@contextmanager
def deferred_interrupts():
    """Within the block an interrupt only takes note; it is raised when the block ends, so that what
    the block writes (a record line and its count) is written whole."""
    global _deferring, _pending, _requested
    _deferring += 1
    try:
        yield
    finally:
        _deferring -= 1
    if not _deferring and _pending:
        _pending = _requested = False
        raise KeyboardInterrupt


def take_request() -> bool:
    """True once if an interrupt arrived (inside `interrupt_on_signals`) since the last call."""
    global _requested
    requested, _requested = _requested, False
    return requested


@contextmanager
def interrupt_on_signals():
    """Within the block, SIGINT, SIGTERM and SIGHUP raise KeyboardInterrupt and are recorded; the
    previous handlers return after it. Outside the main thread (where handlers cannot be set) it does nothing."""
    global _requested
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _requested = False
    signums = [signal.SIGINT, signal.SIGTERM]
    hangup = getattr(signal, "SIGHUP", None)  # not on Windows
    if hangup is not None and signal.getsignal(hangup) is not signal.SIG_IGN:
        signums.append(hangup)
    previous = {signum: signal.signal(signum, _interrupt) for signum in signums}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
