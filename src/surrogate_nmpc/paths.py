"""TEMPORARY stand-in for the paths module being written on another branch: drop this commit at merge."""

from __future__ import annotations

import os
from pathlib import Path

from .errors import ConfigError


def check_writable_dir(path: str | Path, flag: str) -> Path:
    """`path` as a Path if it is, or can be made, a writable folder; else a ConfigError naming `flag`."""
    path = Path(path)
    for existing in (path, *path.parents):
        if existing.exists():
            if not existing.is_dir():
                raise ConfigError(f"{flag} {path}: {existing} is a file, not a folder")
            if not os.access(existing, os.W_OK | os.X_OK):
                raise ConfigError(f"{flag} {path}: {existing} is not writable")
            break
    return path
