"""Checks that an output path can be written, made before any work so that a long run cannot fail at its end,
and that it is not the package's shipped models folder (`refuse_shipped`), which nothing writes.

Both helpers probe by doing what the writer will do (create an entry in the folder, open the file
for writing) instead of reading permission bits: as root `os.access` says yes to everything, while
a read-only or virtual filesystem (/proc, /sys) still refuses the write.
"""

from __future__ import annotations

import os
import tempfile
from importlib.resources import files
from pathlib import Path

from .errors import ConfigError


def check_writable_dir(path: str | Path, flag: str) -> Path:
    """`path` as a Path, if it is a folder (or can be made one) that this process can write into;
    otherwise a `ConfigError` naming `flag`, the path and the component that is in the way."""
    path = Path(path)
    refuse_shipped(path, flag)
    _check_folder(path, flag, path)
    return path


def check_writable_file(path: str | Path, flag: str) -> Path:
    """`path` as a Path, if a file can be written there: not a folder, in a folder that
    `check_writable_dir` accepts (a writer may replace the file atomically), and writable itself
    if it exists already (or it may open it in place)."""
    path = Path(path)
    _check_folder(path.parent, flag, path)
    if path.is_dir():
        raise ConfigError(f"{flag} {path}: {path} is a folder, not a file")
    refuse_shipped(path, flag)
    if os.path.lexists(path):
        try:  # append without writing: changes nothing, and fails where the write would
            os.close(os.open(path, os.O_WRONLY | os.O_APPEND | os.O_NONBLOCK))
        except OSError:
            raise ConfigError(f"{flag} {path}: {path} is not writable") from None
    return path


def _check_folder(folder: Path, flag: str, given: Path) -> None:
    """Refuse unless the nearest existing one of `folder` and its parents is a folder we can create entries in."""
    existing = next(p for p in (folder, *folder.parents) if os.path.lexists(p))
    if not existing.is_dir():
        raise ConfigError(
            f"{flag} {given}: {existing} is {'a file' if existing.exists() else 'a broken link'}, not a folder"
        )
    try:
        name_max = os.pathconf(existing, "PC_NAME_MAX")
    except (OSError, ValueError):  # no such limit reported (e.g. not POSIX): the write says
        name_max = None
    for name in given.relative_to(existing).parts if name_max else ():
        if len(os.fsencode(name)) > name_max:
            raise ConfigError(
                f"{flag} {given}: the name {name[:16]}... is {len(os.fsencode(name))} bytes, longer than the "
                f"{name_max} bytes a name may have here"
            )
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".write-check-", dir=existing))
    except OSError:
        raise ConfigError(f"{flag} {given}: {existing} is not writable") from None


def shipped_models_folder() -> Path:
    """The package's own `models/` folder: the shipped model files, which no command writes."""
    return Path(str(files("surrogate_nmpc") / "models")).resolve()


def refuse_shipped(path: str | Path, flag: str | None = None) -> None:
    """A ConfigError for a path inside the package's shipped models folder, whatever `--overwrite` says."""
    shipped = shipped_models_folder()
    target = Path(path).resolve()
    if target == shipped or shipped in target.parents:
        where = f"{flag} {path}: " if flag else ""
        raise ConfigError(
            f"{where}{shipped} holds the models shipped with surrogate-nmpc, which nothing writes over "
            "(--overwrite included); write elsewhere and name the file with --surrogate-model or the model option"
        )
