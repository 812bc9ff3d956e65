"""Progress of long loops: a tqdm bar on a terminal, a few plain log lines otherwise.

With stderr redirected (a log file, CI, a pipe) a bar's carriage returns would fill the file, so
`progress_bar` then logs a plain line at the start, every ~10 % or 30 s, and at the end, through the
`surrogate_nmpc` logger (INFO), whose level `-q/--quiet` and `-v/--verbose` set.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

logger = logging.getLogger("surrogate_nmpc")

#: a plain progress line at least this often (seconds), and at every this fraction of the total
PLAIN_EVERY_S = 30.0
PLAIN_FRACTION = 0.1


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever `sys.stderr` is when a message is logged (a redirection, pytest's capture)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):  # StreamHandler.__init__ sets it
        pass


def configure_logging(verbosity: int = 0) -> None:
    """The CLI's logging: messages of the `surrogate_nmpc` logger on stderr, plain; verbosity -1 (quiet)
    shows warnings and errors only, 0 information too, 1 (verbose) debugging messages as well.
    Warnings raised with `warnings.warn` are routed into logging too."""
    level = {-1: logging.WARNING, 0: logging.INFO}.get(verbosity, logging.DEBUG)
    logger.setLevel(level)
    if not any(getattr(h, "_surrogate_nmpc_cli", False) for h in logger.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("%(message)s"))
        handler._surrogate_nmpc_cli = True
        logger.addHandler(handler)
    logger.propagate = False
    logging.captureWarnings(True)
    warnings_logger = logging.getLogger("py.warnings")
    if logger.handlers[0] not in warnings_logger.handlers:
        warnings_logger.addHandler(logger.handlers[0])
    warnings_logger.propagate = False


class PlainProgress:
    """The part of tqdm's interface used here, writing a plain line now and then instead of a bar."""

    def __init__(self, iterable=None, *, total=None, desc="", unit="it", initial=0, disable=False, **_):
        self.iterable = iterable
        self.total = total if total is not None else (len(iterable) if hasattr(iterable, "__len__") else None)
        self.desc, self.unit, self.n, self.disable = desc, unit, initial, disable
        self.postfix = ""
        self.started = self._last_time = time.monotonic()
        self._last_n = initial
        self._closed = False
        self._log(f"{desc}: started{f' ({self.total} {unit}s)' if self.total else ''}")

    def _log(self, message: str) -> None:
        if not self.disable:
            logger.info(message)

    def _line(self) -> str:
        done = f"{self.n}/{self.total}" if self.total else str(self.n)
        elapsed = time.monotonic() - self.started
        return (
            f"{self.desc}: {done} {self.unit}s, {elapsed:.0f} s{f' ({self.postfix})' if self.postfix else ''}"
        )

    def __iter__(self):
        for item in self.iterable:
            yield item
            self.update(1)

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        step = max(1, round(PLAIN_FRACTION * self.total)) if self.total else None
        due = now - self._last_time >= PLAIN_EVERY_S or (
            step is not None and self.n // step > self._last_n // step and self.n < self.total
        )
        if due:
            self._last_time, self._last_n = now, self.n
            self._log(self._line())

    def set_postfix_str(self, text: str = "", refresh: bool = True) -> None:
        self.postfix = text

    def write(self, line: str, file=None) -> None:
        self._log(line)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._log(f"{self._line()}; done")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def progress_bar(iterable=None, *, file=None, **kwargs):
    """A tqdm bar where `file` (default stderr) is a terminal, else a `PlainProgress`; the same keywords."""
    stream = file if file is not None else sys.stderr
    isatty = getattr(stream, "isatty", None)
    if isatty is not None and isatty():
        from tqdm import tqdm

        return tqdm(iterable, file=stream, **kwargs)
    return PlainProgress(iterable, **kwargs)


def add_verbosity(
    parser: argparse.ArgumentParser, quiet_help: str = "only warnings and errors on stderr"
) -> None:
    """`-q/--quiet` and `-v/--verbose`: the level of the `surrogate_nmpc` logger (WARNING, DEBUG; INFO
    without either). Given before or after the subcommand; the subcommand's wins."""
    default = argparse.SUPPRESS if parser.prog.count(" ") else False
    parser.add_argument("-q", "--quiet", action="store_true", default=default, help=quiet_help)
    parser.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        default=default,
        help="debugging messages too (the logging level DEBUG)",
    )
