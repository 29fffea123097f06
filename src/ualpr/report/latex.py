r"""The tables as LaTeX a paper can print: booktabs tables that fit an IEEE two-column page.

A table narrower than a column is a `table`; a wider one a `table*` across both columns; one
wider than the page is split by its column groups (Table I by groups of test sets), each part a
`table*` of its own, and the averages, the verdict, get a small table of their own. An interval
is set in small type under its value, so a column is as wide as the wider of the two. A label
column that is the same in every row (the training set, when there is one) is left out and
named in the caption instead. Needs `\usepackage{booktabs,amssymb}`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import replace

from ualpr.report.tables import (
    MARKS,
    Estimate,
    Table,
    _fmt,
    _has_groups,
    _interval_text,
    _marks,
    _shown,
)

# IEEEtran (10 pt, letter or A4): the text and column widths, in points.
TEXT_WIDTH = 516.0
COLUMN_WIDTH = 252.0
COLUMN_SEP = 3.0  # \tabcolsep in these tables (LaTeX's default is 6 pt)
# The average widths of a character in \footnotesize (8 pt) and \scriptsize (7 pt), in points,
# with some room: a column estimated a little too wide costs less than an overfull box.
CHAR = 4.0
SMALL_CHAR = 2.8
OWN_TABLE_GROUPS = ("average",)  # groups that get a table of their own when a table is split

# One pass over the characters, so an escape's own braces and backslashes are never re-escaped.
_LATEX = {
    "\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "_": r"\_", "#": r"\#", "$": r"\$",
    "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}",
    "Δ": r"$\Delta$", "ρ": r"$\rho$", "†": r"$^\dagger$", "‡": r"$^\ddagger$",
    "▲": r"$^{\blacktriangle}$", "▼": r"$^{\blacktriangledown}$", "±": r"$\pm$", "–": "--",
    "−": "$-$", "×": r"$\times$", "✗": r"$\times$", "≤": r"$\leq$", "≥": r"$\geq$",
}


def latex_escape(text: str) -> str:
    return "".join(_LATEX.get(ch, ch) for ch in text)


# "Table I: ", "Table I bis: ", "Table III: ": LaTeX numbers its tables itself.
_TABLE_NUMBER = re.compile(r"^Table\s+[IVXLCDM]+\b[^:]*:\s*")


def latex_caption(title: str) -> str:
    """The title without its "Table I:" prefix (kept when nothing would be left), capitalised
    as a caption is."""
    caption = _TABLE_NUMBER.sub("", title, count=1) or title
    return caption[:1].upper() + caption[1:]


def latex_label(table: Table, label: str = "") -> str:
    """`tab:<label>`, by default a slug of the caption, so every table can be referenced."""
    if label:  # as given (a file stem), only what a label cannot hold replaced
        return "tab:" + re.sub(r"[^\w:.-]+", "-", label)
    slug = re.sub(r"[^a-z0-9]+", "-", latex_caption(table.title).lower()).strip("-")
    return "tab:" + (slug or "table")


def _label_columns(table: Table) -> int:
    """How many leading columns name the row (the first group without a name, else every
    column before the first number)."""
    if _has_groups(table) and not table.groups[0][0]:
        return table.groups[0][1]
    for c in range(len(table.header)):
        if any(isinstance(row[c], (float, Estimate)) for row in table.rows):
            return max(c, 1)
    return 1


def _select(table: Table, cols: Sequence[int], title: str, note: str) -> Table:
    """The table cut to `cols`, its marks and header groups following them."""
    where = {c: i for i, c in enumerate(cols)}
    groups: list[tuple[str, int]] = []
    if _has_groups(table):
        start = 0
        for name, span in table.groups:
            kept = sum(1 for c in range(start, start + span) if c in where)
            if kept:
                groups.append((name, kept))
            start += span

    def moved(cells: set | dict) -> dict:
        items = cells.items() if isinstance(cells, dict) else ((k, None) for k in cells)
        return {(r, where[c]): v for (r, c), v in items if c in where}

    return replace(table, title=title, note=note,
                   header=[table.header[c] for c in cols],
                   rows=[[row[c] for c in cols] for row in table.rows],
                   bold=set(moved(table.bold)), marked=set(moved(table.marked)),
                   footnotes=moved(table.footnotes), groups=groups,
                   subheader=[table.subheader[c] for c in cols] if groups else [])


def _without_constant_labels(table: Table) -> tuple[Table, list[str]]:
    """The table without its first label column (the training set) where that holds one value
    in every row and another label column names the rows, and "trained on X" for the
    caption."""
    if _label_columns(table) < 2 or len({str(row[0]) for row in table.rows}) != 1:
        return table, []
    said = [f"{_shown(table.header[0])} {_shown(table.rows[0][0])}"]
    return _select(table, range(1, len(table.header)), table.title, table.note), said


def _text_width(text: str, char: float = CHAR) -> float:
    return char * len(text)


def _cell_lines(table: Table, r: int, c: int) -> tuple[str, str]:
    """A cell as its two printed lines: the value with its marks, and the interval (or '')."""
    v = table.rows[r][c]
    first = _fmt(v) + _marks(table, r, c)
    if isinstance(v, Estimate) and not math.isnan(v.value):
        return first + MARKS[v.verdict], _interval_text(v).strip()
    return first, ""


def _column_width(table: Table, c: int) -> float:
    head = _shown(table.subheader[c] if table.subheader else table.header[c])
    widths = [_text_width(head)]
    for r in range(len(table.rows)):
        first, second = _cell_lines(table, r, c)
        bold = 1.1 if (r, c) in table.bold else 1.0
        widths += [bold * _text_width(first), _text_width(second, SMALL_CHAR)]
    return max(widths) + 2 * COLUMN_SEP


def _blocks(table: Table, labels: int) -> list[tuple[str, list[int]]]:
    """The column groups after the label columns, (name, columns); each column its own block
    in a table without groups."""
    if not _has_groups(table):
        return [("", [c]) for c in range(labels, len(table.header))]
    out, start = [], 0
    for name, span in table.groups:
        cols = [c for c in range(start, start + span) if c >= labels]
        if cols:
            out.append((name, cols))
        start += span
    return out


def _parts(table: Table) -> list[Table]:
    """The table, or its parts when it is wider than the page: each part keeps the label
    columns and as many column groups as fit, and an `OWN_TABLE_GROUPS` group gets its own."""
    labels = _label_columns(table)
    label_width = sum(_column_width(table, c) for c in range(labels))
    widths = {c: _column_width(table, c) for c in range(labels, len(table.header))}
    blocks = _blocks(table, labels)

    def width(cols: Sequence[int]) -> float:
        return label_width + sum(widths[c] for c in cols)

    if width([c for _, cols in blocks for c in cols]) <= TEXT_WIDTH:
        return [table]
    chunks: list[list[tuple[str, list[int]]]] = []
    for name, cols in blocks:
        own = name in OWN_TABLE_GROUPS
        last = chunks[-1] if chunks else None
        if (own or last is None or last[0][0] in OWN_TABLE_GROUPS
                or width([c for _, cs in last for c in cs] + cols) > TEXT_WIDTH):
            chunks.append([(name, cols)])
        else:
            last.append((name, cols))
    caption = latex_caption(table.title)
    parts = []
    for i, chunk in enumerate(chunks):
        names = [name for name, _ in chunk if name]
        if names == ["average"]:
            what = "average over the test sets"
        elif names:
            what = ", ".join(map(_shown, names))
        else:
            what = f"part {i + 1} of {len(chunks)}"
        cols = list(range(labels)) + [c for _, cs in chunk for c in cs]
        parts.append(_select(table, cols, f"{caption} ({what})",
                             table.note if i == 0 else "Notes as in the first part."))
    return parts


def _header(table: Table) -> list[str]:
    r"""The header rows: with `groups`, each group's name centred over its columns (a
    `\multicolumn` with a `\cmidrule` under it), then the short labels; else the flat header."""
    if not _has_groups(table):
        return [" & ".join(latex_escape(_shown(h)) for h in table.header) + r" \\"]
    top, rules, col = [], [], 1
    for name, span in table.groups:
        if name:
            top.append(rf"\multicolumn{{{span}}}{{c}}{{{latex_escape(_shown(name))}}}")
            rules.append(rf"\cmidrule(lr){{{col}-{col + span - 1}}}")
        else:
            top += [""] * span
        col += span
    return [" & ".join(top) + r" \\", " ".join(rules),
            " & ".join(latex_escape(_shown(h)) for h in table.subheader) + r" \\"]


def _environment(table: Table, label: str, extra: Sequence[str]) -> str:
    labels = _label_columns(table)

    def cell(r: int, c: int) -> str:
        first, second = _cell_lines(table, r, c)
        text = latex_escape(first)
        text = rf"\textbf{{{text}}}" if (r, c) in table.bold else text
        if second:  # the interval under the value, in small type
            return rf"\shortstack[r]{{{text}\\\scriptsize {latex_escape(second)}}}"
        return text

    width = sum(_column_width(table, c) for c in range(len(table.header)))
    env = "table" if width <= COLUMN_WIDTH else "table*"
    caption = latex_caption(table.title) + "".join(f", {e}" for e in extra)
    cols = "l" * labels + "r" * (len(table.header) - labels)
    lines = [rf"\begin{{{env}}}[t]", r"\centering", r"\footnotesize",
             rf"\setlength{{\tabcolsep}}{{{COLUMN_SEP:g}pt}}",
             rf"\caption{{{latex_escape(caption)}}}", rf"\label{{{label}}}",
             rf"\begin{{tabular}}{{{cols}}}", r"\toprule", *_header(table), r"\midrule"]
    for r in range(len(table.rows)):
        lines.append(" & ".join(cell(r, c) for c in range(len(table.header))) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    if table.note:
        lines.append(rf"\par\smallskip{{\raggedright\scriptsize {latex_escape(table.note)}\par}}")
    lines.append(rf"\end{{{env}}}")
    return "\n".join(lines)


def to_latex(table: Table, label: str = "") -> str:
    """The table as one or more LaTeX floats (`table` or `table*`, split when wider than the
    page), each with a capitalised caption LaTeX numbers itself and a `\\label`
    (`latex_label`; the parts after the first get `-2`, `-3`, ...)."""
    table, said = _without_constant_labels(table)
    parts = _parts(table)
    base = latex_label(table, label)
    out = ["% needs \\usepackage{booktabs,amssymb}"]
    for i, part in enumerate(parts):
        out.append(_environment(part, base if i == 0 else f"{base}-{i + 1}", said))
    return "\n".join(out) + "\n"
