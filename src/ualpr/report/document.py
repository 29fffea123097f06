"""The report as one Markdown file and one self-contained HTML file (figures embedded).

The verdict comes first: a short summary (its table and figures sized for the first screen),
then a table of contents, then the headed sections with the per-set tables. Provenance is a
few facts and links to the files that hold everything (results.json, the resolved config),
not a dump of them.
"""

from __future__ import annotations

import base64
import html
import os
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ualpr.fileio import write_text_atomic
from ualpr.report.latex import to_latex
from ualpr.report.tables import Table, to_csv, to_html, to_markdown


@dataclass
class Section:
    """One headed part of the report: a few sentences, its tables (file stem, table) and its
    figures (caption, png path)."""

    title: str
    text: str = ""
    tables: list[tuple[str, Table]] = field(default_factory=list)
    figures: list[tuple[str, Path]] = field(default_factory=list)

    @property
    def anchor(self) -> str:
        return re.sub(r"[^a-z0-9]+", "-", self.title.lower()).strip("-") or "section"


@dataclass
class Report:
    """`summary` opens the page, before the contents; `facts` (label, value) and `links`
    (label, path relative to the report) close it."""

    title: str
    lead: str = ""
    summary: Section | None = None
    sections: list[Section] = field(default_factory=list)
    facts: list[tuple[str, str]] = field(default_factory=list)
    links: list[tuple[str, str]] = field(default_factory=list)

    @property
    def all_sections(self) -> list[Section]:
        return ([self.summary] if self.summary else []) + self.sections

    @property
    def contents(self) -> list[tuple[str, str]]:
        """(anchor, title) of every section after the summary, provenance last."""
        out = [(s.anchor, s.title) for s in self.sections]
        return out + ([("provenance", "Provenance")] if self.facts or self.links else [])


STYLE = (
    "body{font-family:sans-serif;max-width:1320px;margin:1em auto;padding:0 1em;line-height:1.35}"
    "h1{font-size:1.5em;margin:0.3em 0}h2{font-size:1.25em;margin:1.2em 0 0.4em}"
    "h3{font-size:1em;margin:0.8em 0 0.3em}p{margin:0.4em 0}.lead{color:#444}"
    "table{border-collapse:collapse;margin:0.4em 0;font-size:0.85em}"
    "td,th{border:1px solid #ccc;padding:2px 6px}td.num{text-align:right}"
    "th{background:#f0f0f0}.note{color:#555;font-size:0.85em}img{max-width:100%}"
    ".table-scroll{overflow-x:auto;max-width:100%}"
    ".ci{color:#666;font-size:0.8em;margin-left:3px}"
    ".better{color:#1a7f37;margin-left:2px}.worse{color:#b42318;margin-left:2px}"
    "td{white-space:nowrap}nav ol{columns:2;margin:0.3em 0}"
    "#summary table{font-size:0.8em}#summary td,#summary th{padding:1px 5px}"
)


def write_report(report: Report, out_dir: Path) -> dict[str, Path]:
    """Write `report.md`, `report.html` and `tables/<stem>.{csv,tex,md}` under `out_dir`."""
    out_dir = Path(out_dir)
    tables_dir = out_dir / "tables"
    for section in report.all_sections:
        for stem, table in section.tables:
            write_text_atomic(tables_dir / f"{stem}.csv", to_csv(table))
            write_text_atomic(tables_dir / f"{stem}.tex", to_latex(table, label=stem))
            write_text_atomic(tables_dir / f"{stem}.md", to_markdown(table))
    write_text_atomic(out_dir / "report.md", _markdown(report, out_dir))
    write_text_atomic(out_dir / "report.html", _html(report))
    return {"markdown": out_dir / "report.md", "html": out_dir / "report.html"}


def _markdown(report: Report, out_dir: Path) -> str:
    md = [f"# {report.title}", ""]
    if report.lead:
        md += [report.lead, ""]

    def section(s: Section) -> None:
        nonlocal md
        md += [f"## {s.title}", ""]
        if s.text:
            md += [s.text, ""]
        md += [line for _, table in s.tables for line in (to_markdown(table), "")]
        for caption, png in s.figures:
            rel = Path(os.path.relpath(png, out_dir)).as_posix()
            md += [f"![{caption}]({rel})", "", f"*{caption}*", ""]

    if report.summary:
        section(report.summary)
    if report.contents:
        md += ["## Contents", ""] + [f"- [{title}](#{a})" for a, title in report.contents]
        md.append("")
    for s in report.sections:
        section(s)
    closing = _provenance(report, lambda label, path: f"[{label}]({path})", str)
    if closing:
        md += ["## Provenance", "", *(f"- {line}" for line in closing), ""]
    return "\n".join(md)


def _provenance(report: Report, link: Callable[[str, str], str],
                text: Callable[[str], str]) -> list[str]:
    return ([f"{text(label)}: {text(value)}" for label, value in report.facts]
            + [link(label, path) for label, path in report.links])


def _html(report: Report) -> str:
    esc = html.escape
    parts = ["<!DOCTYPE html><html><head><meta charset='utf-8'>",
             f"<title>{esc(report.title)}</title><style>{STYLE}</style></head><body>",
             f"<h1>{esc(report.title)}</h1>"]
    if report.lead:
        parts.append(f"<p class='lead'>{_inline(report.lead)}</p>")

    def section(s: Section, anchor: str) -> None:
        parts.append(f"<section id='{anchor}'><h2>{esc(s.title)}</h2>")
        parts.extend(f"<p>{_inline(p)}</p>" for p in s.text.split("\n\n") if p)
        parts.extend(to_html(table) for _, table in s.tables)
        for caption, png in s.figures:
            data = base64.b64encode(Path(png).read_bytes()).decode()
            alt = esc(caption)
            parts.append(f"<figure><img src='data:image/png;base64,{data}' alt='{alt}'>"
                         f"<figcaption>{alt}</figcaption></figure>")
        parts.append("</section>")

    if report.summary:
        section(report.summary, "summary")
    if report.contents:
        items = "".join(f"<li><a href='#{a}'>{esc(title)}</a></li>"
                        for a, title in report.contents)
        parts.append(f"<nav><h2>Contents</h2><ol>{items}</ol></nav>")
    for s in report.sections:
        section(s, s.anchor)
    closing = _provenance(report, lambda label, path: f"<a href='{esc(path)}'>{esc(label)}</a>",
                          _inline)
    if closing:
        parts.append("<section id='provenance'><h2>Provenance</h2><ul>"
                     + "".join(f"<li>{line}</li>" for line in closing) + "</ul></section>")
    parts.append("</body></html>")
    return "\n".join(parts)


def _inline(text: str) -> str:
    """Escaped text with its `code` spans set as code."""
    return re.sub(r"`([^`]+)`", r"<code>\1</code>", html.escape(text))
