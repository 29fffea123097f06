"""The report as one Markdown file and one self-contained HTML file (figures embedded)."""

from __future__ import annotations

import base64
import html
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from ualpr.fileio import write_text_atomic
from ualpr.report.tables import Table, to_csv, to_html, to_latex, to_markdown


@dataclass
class Report:
    title: str
    intro: str = ""
    tables: list[tuple[str, Table]] = field(default_factory=list)  # (file stem, table)
    figures: list[tuple[str, Path]] = field(default_factory=list)  # (caption, png path)
    provenance: dict = field(default_factory=dict)  # versions, seeds, config, wall times


def write_report(report: Report, out_dir: Path) -> dict[str, Path]:
    """Write `report.md`, `report.html` and `tables/<stem>.{csv,tex,md}` under `out_dir`."""
    out_dir = Path(out_dir)
    tables_dir = out_dir / "tables"
    for stem, table in report.tables:
        write_text_atomic(tables_dir / f"{stem}.csv", to_csv(table))
        write_text_atomic(tables_dir / f"{stem}.tex", to_latex(table, label=stem))
        write_text_atomic(tables_dir / f"{stem}.md", to_markdown(table))

    md = [f"# {report.title}", ""]
    if report.intro:
        md += [report.intro, ""]
    for _, table in report.tables:
        md += [to_markdown(table), ""]
    for caption, png in report.figures:
        rel = os.path.relpath(png, out_dir)
        md += [f"![{caption}]({Path(rel).as_posix()})", "", f"*{caption}*", ""]
    md += ["## Provenance", "", "```json", json.dumps(report.provenance, indent=2, default=str),
           "```", ""]
    write_text_atomic(out_dir / "report.md", "\n".join(md))

    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>{html.escape(report.title)}</title>",
        "<style>body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em}"
        "table{border-collapse:collapse;margin:1em 0;font-size:0.85em}"
        "td,th{border:1px solid #ccc;padding:2px 6px}td.num{text-align:right}"
        "th{background:#f0f0f0}.note{color:#555;font-size:0.85em}img{max-width:100%}"
        "pre{background:#f7f7f7;padding:1em;overflow:auto;font-size:0.8em}"
        ".table-scroll{overflow-x:auto;max-width:100%}"
        ".ci{color:#666;font-size:0.8em;margin-left:3px}"
        ".better{color:#1a7f37;margin-left:2px}.worse{color:#b42318;margin-left:2px}"
        "td{white-space:nowrap}</style></head><body>",
        f"<h1>{html.escape(report.title)}</h1>",
    ]
    if report.intro:
        parts += [f"<p>{html.escape(p)}</p>" for p in report.intro.split("\n\n")]
    parts += [to_html(table) for _, table in report.tables]
    for caption, png in report.figures:
        data = base64.b64encode(Path(png).read_bytes()).decode()
        alt = html.escape(caption)
        parts.append(f"<figure><img src='data:image/png;base64,{data}' alt='{alt}'>"
                     f"<figcaption>{alt}</figcaption></figure>")
    parts += ["<h2>Provenance</h2>",
              f"<pre>{html.escape(json.dumps(report.provenance, indent=2, default=str))}</pre>",
              "</body></html>"]
    write_text_atomic(out_dir / "report.html", "\n".join(parts))
    return {"markdown": out_dir / "report.md", "html": out_dir / "report.html"}
