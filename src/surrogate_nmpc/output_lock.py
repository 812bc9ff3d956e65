"""One writer per output folder: an operating-system lock on `<folder>/.lock`.

`run` and `bench` write records that a second process would interleave or overwrite, so each holds
this lock while it writes. The lock is the kernel's (`fcntl.flock` on POSIX, `msvcrt.locking` on
Windows), so it is released whenever its holder ends, also by SIGKILL: a crash never leaves a stale
lock. The file keeps the holder's pid so that a refused process can name it.
"""

from __future__ import annotations

import os
from pathlib import Path

from .errors import OutputInUseError

LOCK_FILE = ".lock"

try:  # pragma: no cover - the branch taken depends on the platform
    import fcntl

    def _try_lock(fd: int) -> bool:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        return True

    def _unlock(fd: int) -> None:
        fcntl.flock(fd, fcntl.LOCK_UN)

except ImportError:  # pragma: no cover - Windows
    import msvcrt

    def _try_lock(fd: int) -> bool:
        try:
            os.lseek(fd, 0, os.SEEK_SET)
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
        except OSError:
            return False
        return True

    def _unlock(fd: int) -> None:
        os.lseek(fd, 0, os.SEEK_SET)
        msvcrt.locking(fd, msvcrt.LK_UNLCK, 1)


class OutputLock:
    """Held while a process writes into `folder` (created if missing); a second holder is refused
    with an `OutputInUseError` naming the first one's pid. Re-entrant within one process (the CLI
    holds it around its checks, the closed loop around its writes)."""

    _held: dict[Path, list[int]] = {}  # resolved folder -> [file descriptor, nesting depth] in this process

    def __init__(self, folder: str | Path, what: str = "output folder"):
        self.folder = Path(folder)
        self.what = what
        self._key: Path | None = None

    def acquire(self) -> OutputLock:
        self.folder.mkdir(parents=True, exist_ok=True)
        key = self.folder.resolve()
        if key in OutputLock._held:
            OutputLock._held[key][1] += 1
            self._key = key
            return self
        fd = os.open(self.folder / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        if not _try_lock(fd):
            holder = os.read(fd, 64).decode("ascii", errors="replace").strip() or "unknown"
            os.close(fd)
            raise OutputInUseError(
                f"{self.what} {self.folder} is in use by another surrogate-nmpc process (pid {holder}); "
                "wait for it to end or choose another folder"
            )
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode("ascii"))
        OutputLock._held[key] = [fd, 1]
        self._key = key
        return self

    def release(self) -> None:
        if self._key is None:
            return
        held = OutputLock._held[self._key]
        held[1] -= 1
        if held[1] == 0:
            del OutputLock._held[self._key]
            _unlock(held[0])
            os.close(held[0])
        self._key = None

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
