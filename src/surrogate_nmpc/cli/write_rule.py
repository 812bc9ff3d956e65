"""The one rule of every command that writes (run, train, export, bench, report, plot), in its help."""

from __future__ import annotations

#: the help epilog of every command that writes: the one rule for what it may replace, and how
WRITE_RULE = """\
Nothing already written is replaced without --overwrite. Every file is written to a temporary
name and renamed into place, so a failed write leaves the earlier file as it was; a full disk
stops the command with one line saying what was kept. The package's shipped models folder is
never written."""


def add_overwrite(parser, help: str) -> None:
    """`--overwrite` of a command that writes results, and the write rule in its help."""
    parser.add_argument("--overwrite", action="store_true", help=help)
    parser.epilog = f"{WRITE_RULE}\n\n{parser.epilog}" if parser.epilog else WRITE_RULE
