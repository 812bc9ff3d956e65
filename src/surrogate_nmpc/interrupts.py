"""Stopping long runs cleanly: Ctrl-C and SIGTERM both become KeyboardInterrupt.

Closed loops, benches and training runs catch KeyboardInterrupt to close their records (steps,
summaries, checkpoints). SIGTERM (a scheduler's or `kill`'s) would otherwise end the process
without that, and a process started in the background may have SIGINT ignored.
"""

from __future__ import annotations

import signal
from contextlib import contextmanager


def _interrupt(signum, frame):
    raise KeyboardInterrupt


@contextmanager
def interrupt_on_signals():
    """Within the block, SIGINT and SIGTERM raise KeyboardInterrupt; the previous handlers return after it."""
    previous = {signal.SIGINT: signal.signal(signal.SIGINT, signal.default_int_handler),
                signal.SIGTERM: signal.signal(signal.SIGTERM, _interrupt)}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
