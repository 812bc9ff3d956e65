"""`report.html`: a bench's tables, figures, unfinished cases and provenance on one page that opens
from disk with no network and no script (the figures are embedded as data URIs), to read on a
laptop screen and to send as one file.

Made from what `report.write_report` computes for the Markdown tables (the same cells), so the
page and table3.md never disagree.
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

from ..safe_writes import write_text
from ..status import CaseState

PAGE_FILE = "report.html"

STYLE = """
body { font-family: system-ui, sans-serif; margin: 1.5rem auto; max-width: 78rem; padding: 0 1rem;
       color: #1b1b1b; line-height: 1.4; }
h1 { font-size: 1.5rem; } h2 { font-size: 1.2rem; margin-top: 2rem; }
.scroll { overflow-x: auto; }
table { border-collapse: collapse; font-size: 0.8rem; }
th, td { border: 1px solid #ccc; padding: 0.2rem 0.4rem; text-align: right; white-space: nowrap; }
th { background: #f0f0f0; position: sticky; top: 0; }
td:first-child, th:first-child { text-align: left; }
tr.unfinished td { background: #fff4e5; }
figure { margin: 1rem 0; } figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { font-size: 0.85rem; color: #555; }
dl { display: grid; grid-template-columns: max-content auto; gap: 0.2rem 1rem; font-size: 0.85rem; }
dt { font-weight: 600; }
"""


def _table(titles: list[str], cells: list[list[str]], unfinished: list[bool] | None = None) -> str:
    head = "".join(f"<th>{html.escape(t)}</th>" for t in titles)
    body = []
    for i, row in enumerate(cells):
        marked = ' class="unfinished"' if unfinished and unfinished[i] else ""
        body.append(f"<tr{marked}>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>")
    return f'<div class="scroll"><table><thead><tr>{head}</tr></thead><tbody>{"".join(body)}</tbody></table></div>'


def _figure(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    name = html.escape(path.stem.replace("_", " "))
    return f'<figure><img alt="{name}" src="data:image/png;base64,{data}"><figcaption>{name}</figcaption></figure>'


def _provenance(records) -> str:
    """Versions and machine of the first run that recorded them (a bench runs on one machine)."""
    recorded = next((r.summary["provenance"] for r in records if r.summary.get("provenance")), None)
    if not recorded:
        return "<p>No run recorded its provenance.</p>"
    machine = recorded.get("machine") or {}
    entries = {
        "surrogate-nmpc": recorded.get("surrogate_nmpc"),
        "Python": recorded.get("python"),
        "Ipopt": recorded.get("ipopt"),
        **{name: version for name, version in (recorded.get("packages") or {}).items()},
        **{f"machine {key}": value for key, value in machine.items()},
        "command": " ".join(recorded["command"]) if isinstance(recorded.get("command"), list) else None,
    }
    items = "".join(
        f"<dt>{html.escape(str(k))}</dt><dd>{html.escape(str(v))}</dd>"
        for k, v in entries.items()
        if v is not None
    )
    return f"<dl>{items}</dl>"


def write_html_report(out_dir: Path, records, rows: list[dict], sections, figures: list[Path]) -> Path:
    """The page, from the report's `sections` ((title, intro, column titles, cells); the first is the
    combinations' table, one row per record) and its `figures` (PNG files)."""
    unfinished = [CaseState(row["state"]) is not CaseState.COMPLETED for row in rows]
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>bench {html.escape(out_dir.name)}</title><style>{STYLE}</style></head><body>",
        f"<h1>Bench {html.escape(out_dir.name)}</h1>",
        f"<p>{len(rows)} combinations, {len(rows) - sum(unfinished)} completed. Times are seconds per solve "
        "on the machine below; ratios are measured in this run.</p>",
    ]
    for index, (title, intro, titles, cells) in enumerate(sections):
        parts.append(f"<h2>{html.escape(title)}</h2>")
        if intro:
            parts.append(f"<p>{html.escape(intro)}</p>")
        parts.append(_table(titles, cells, unfinished if index == 0 else None))
    parts.append("<h2>Cases that did not complete</h2>")
    left = [row for row, u in zip(rows, unfinished) if u]
    if left:
        parts.append(
            _table(["id", "state", "reason"], [[r["id"], str(r["state"]), r["message"] or ""] for r in left])
        )
    else:
        parts.append("<p>None: every case completed.</p>")
    if figures:
        parts.append("<h2>Figures</h2>")
        parts += [_figure(path) for path in figures if path.suffix == ".png"]
    parts += ["<h2>Provenance</h2>", _provenance(records), "</body></html>"]
    path = Path(out_dir) / PAGE_FILE
    write_text(path, "\n".join(parts) + "\n")
    return path
