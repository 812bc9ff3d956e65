"""Every file the library writes is written whole or not at all, and never over a shipped model.

`write_files` puts the bytes of each file under a temporary name in the file's own folder, syncs
them, and only then renames them over the targets: a kill, a full disk or any other failed write
leaves the earlier files as they were and no temporary behind. `append_line` adds a line to a file
that grows line by line (a run's `steps.jsonl`) and cuts a failed append back, so no half line is
left. A full disk (ENOSPC, or EDQUOT: over quota) is a `DiskFullError`, one line naming the folder
and what was kept. Figures are drawn into memory and written the same way (`write_figure`).

Nothing is ever written into the package's own models folder (`paths.refuse_shipped`): a result
that landed there would replace a model the library ships.
"""

from __future__ import annotations

import errno
import io
import itertools
import os
from collections.abc import Callable
from pathlib import Path

from .errors import DiskFullError
from .paths import refuse_shipped

DISK_FULL = frozenset(code for code in (errno.ENOSPC, getattr(errno, "EDQUOT", None)) if code is not None)
_counter = itertools.count()
TEMPORARY_STEM = 128  # characters of a file's name kept in its temporary's


def is_disk_full(exc: BaseException) -> bool:
    """Whether an error is the file system's "no space left" or "quota exceeded"."""
    return isinstance(exc, OSError) and exc.errno in DISK_FULL


def write_all(fd: int, data: bytes) -> None:
    """Write every byte of `data` to the descriptor (one `os.write` may take only part of it)."""
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def _temporary(path: Path) -> Path:
    """A temporary name beside `path`, short enough for any folder where `path` itself fits (a
    name of 255 bytes is allowed, a temporary of it with its suffix would not be)."""
    return path.with_name(f".{path.name[:TEMPORARY_STEM]}.{os.getpid()}-{next(_counter)}.tmp")


def _write_synced(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_BINARY", 0), 0o666)
    try:
        write_all(fd, data)
        os.fsync(fd)  # a file system that reports a full disk late reports it here, before the rename
    finally:
        os.close(fd)


def disk_full(paths, kept: str) -> DiskFullError:
    """The one-line error of a write that ran out of space: the folder, the files, what was kept."""
    paths = [Path(p) for p in paths]
    return DiskFullError(
        f"disk full writing {paths[0].parent}: {', '.join(p.name for p in paths)} not written; {kept}"
    )


def write_files(files: dict[Path, bytes], before_rename: Callable[[], None] | None = None) -> None:
    """Write each of `files` (path -> bytes) whole, all or none: each to a temporary beside it, then
    all renamed into place in order (`before_rename` runs between the two). On any failure the
    temporaries are removed and the earlier files are left as they were."""
    paths = [Path(p) for p in files]
    for path in paths:
        refuse_shipped(path)
    temps = [_temporary(p) for p in paths]
    try:
        for temp, data in zip(temps, files.values()):
            _write_synced(temp, data)
        if before_rename is not None:
            before_rename()
        for temp, path in zip(temps, paths):
            os.replace(temp, path)
    except BaseException as exc:
        for temp in temps:
            temp.unlink(missing_ok=True)
        if is_disk_full(exc):
            if not any(p.exists() for p in paths):
                kept = "no file is left in its place"
            else:
                kept = (
                    "the earlier file is kept as it was"
                    if len(paths) == 1
                    else "the earlier files are kept as they were"
                )
            raise disk_full(paths, kept) from None
        raise


def write_bytes(path: str | Path, data: bytes, before_rename: Callable[[], None] | None = None) -> None:
    """Write one file whole or not at all (see `write_files`)."""
    write_files({Path(path): data}, before_rename)


def write_text(path: str | Path, text: str, before_rename: Callable[[], None] | None = None) -> None:
    """Write one UTF-8 text file whole or not at all."""
    write_bytes(path, text.encode("utf-8"), before_rename)


def write_figure(fig, path: str | Path, **savefig) -> Path:
    """Draw a matplotlib figure into memory (format from the file's suffix) and write it whole."""
    path = Path(path)
    buffer = io.BytesIO()
    fig.savefig(buffer, format=path.suffix.lstrip(".") or "png", **savefig)
    write_bytes(path, buffer.getvalue())
    return path


def append_line(fd: int, path: Path, line: bytes) -> None:
    """Append `line` at the end of the open file `path` (descriptor `fd`), or nothing: a failed write
    is cut back to where the file ended, so the file keeps whole lines only."""
    end = os.lseek(fd, 0, os.SEEK_END)
    try:
        write_all(fd, line)
    except BaseException as exc:
        os.ftruncate(fd, end)
        os.lseek(fd, end, os.SEEK_SET)
        if is_disk_full(exc):
            raise disk_full([path], "the lines before it are kept") from None
        raise


def hold_room(path: Path, size: int, least: int) -> None:
    """Hold `size` bytes of disk in a file of zeros, for a writer to give up (remove) when the disk
    fills and a last file must still be written; on a disk with less room than that, `least` bytes
    (a nearly full disk is where it is needed); where even this does not fit, nothing is held."""
    for wanted in (size, least):
        try:
            _write_synced(path, bytes(wanted))  # written, not a sparse file: the blocks are taken
            return
        except OSError:
            path.unlink(missing_ok=True)
