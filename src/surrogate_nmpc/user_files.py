"""Reading files a user names (an experiment or ranges TOML, a bench matrix, a model's JSON, an ONNX graph).

Every such file is read here, so that each gets the same checks before a byte is read: it must be a
regular file (a folder, a FIFO, a device such as /dev/zero or /dev/urandom is refused in one line
instead of hanging or reading until memory runs out) no larger than a cap; text must be UTF-8; TOML
and JSON must parse and nest no deeper than `MAX_NESTING` (Python's parsers recurse, and a deeply
nested file would otherwise end in a RecursionError). Each failure is one line, of the error class
the caller names (a `ConfigError` for configurations, a `ModelFileError` for models).
"""

from __future__ import annotations

import json
import os
import stat
import sys
from pathlib import Path
from typing import Any

from .errors import ConfigError, SurrogateNMPCError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

#: the largest text file read (experiment and ranges TOML, bench matrices, model metadata)
MAX_TEXT_BYTES = 16 * 2**20
#: the largest binary file read whole (an ONNX graph: protobuf cannot hold more than 2 GiB)
MAX_BINARY_BYTES = 2**31
#: how deeply lists and tables may nest in a TOML or JSON file (the shipped files nest 4 deep)
MAX_NESTING = 64


def _kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISDIR, "a folder"),
        (stat.S_ISFIFO, "a FIFO (named pipe)"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def checked_path(
    path: str | Path, what: str, max_bytes: int, error: type[SurrogateNMPCError] = ConfigError
) -> Path:
    """`path` where it is an existing regular file of at most `max_bytes` bytes (found by `stat`,
    which opens nothing: a FIFO never blocks), else `error` in one line naming what it is."""
    path = Path(path)
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise error(f"{what} {str(path)!r} does not exist") from None
    except OSError as exc:
        raise error(f"{what} {str(path)!r} cannot be read: {exc.strerror or exc}") from None
    if not stat.S_ISREG(info.st_mode):
        raise error(f"{what} {str(path)!r} is {_kind(info.st_mode)}, not a regular file")
    if info.st_size > max_bytes:
        raise error(
            f"{what} {str(path)!r} is {info.st_size:,} bytes, more than the {max_bytes:,} bytes read at most"
        )
    return path


def read_bytes(
    path: str | Path,
    what: str,
    max_bytes: int = MAX_BINARY_BYTES,
    error: type[SurrogateNMPCError] = ConfigError,
) -> bytes:
    """The file's bytes, once `checked_path` accepts it (read at most `max_bytes` + 1, in case it grew)."""
    path = checked_path(path, what, max_bytes, error)
    try:
        with open(path, "rb") as fh:
            data = fh.read(max_bytes + 1)
    except OSError as exc:
        raise error(f"{what} {str(path)!r} cannot be read: {exc.strerror or exc}") from None
    if len(data) > max_bytes:
        raise error(f"{what} {str(path)!r} is more than the {max_bytes:,} bytes read at most")
    return data


def read_text(
    path: str | Path,
    what: str,
    max_bytes: int = MAX_TEXT_BYTES,
    error: type[SurrogateNMPCError] = ConfigError,
) -> str:
    """The file as UTF-8 text; a binary file (NUL bytes, or not UTF-8) is refused in one line."""
    data = read_bytes(path, what, max_bytes, error)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(
            f"{what} {str(path)!r} is not UTF-8 text (byte {exc.start}: {data[exc.start : exc.start + 1]!r})"
        ) from None
    if "\x00" in text:
        raise error(f"{what} {str(path)!r} is a binary file (it holds NUL bytes), not text")
    return text


def nesting_depth(value: Any) -> int:
    """How deeply lists and dicts nest in a parsed value (a scalar: 0), counted without recursion."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        children = item.values() if isinstance(item, dict) else item if isinstance(item, list) else None
        if children is None:
            continue
        deepest = max(deepest, depth)
        stack.extend((child, depth + 1) for child in children)
    return deepest


def _parse(path, what: str, error, parse, decode_error: type[Exception], language: str) -> Any:
    """`parse` of the file's text, one line for text that does not parse or nests too deeply."""
    text = read_text(path, what, error=error)
    try:
        value = parse(text)
    except decode_error as exc:
        raise error(f"{what} {str(path)!r} is not valid {language}: {exc}") from None
    except RecursionError:
        raise error(
            f"{what} {str(path)!r} nests deeper than the parser can follow; at most {MAX_NESTING} levels are read"
        ) from None
    depth = nesting_depth(value)
    if depth > MAX_NESTING:
        raise error(f"{what} {str(path)!r} nests {depth} levels deep; at most {MAX_NESTING} levels are read")
    return value


def read_toml(path: str | Path, what: str, error: type[SurrogateNMPCError] = ConfigError) -> dict[str, Any]:
    """A TOML file as a dict, checked by `read_text` and `MAX_NESTING`."""
    return _parse(path, what, error, tomllib.loads, tomllib.TOMLDecodeError, "TOML")


def read_json(path: str | Path, what: str, error: type[SurrogateNMPCError] = ConfigError) -> Any:
    """A JSON file's value, checked by `read_text` and `MAX_NESTING`."""
    return _parse(path, what, error, json.loads, json.JSONDecodeError, "JSON")
