"""The browser probe itself: it must see a broken image and a table that overflows its page,
and nothing on a page without them (skipped without Chromium)."""

from __future__ import annotations

import base64
import io
from pathlib import Path

from browser_probe import SCREEN, probe


def _png() -> str:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig = plt.figure(figsize=(1, 1))
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _page(tmp_path: Path, image: str, wrapped: bool) -> Path:
    row = "".join(f"<td>column {i} with a long value</td>" for i in range(40))
    table = f"<table><tr>{row}</tr></table>"
    if wrapped:
        table = f'<div class="table-scroll" style="overflow-x:auto">{table}</div>'
    path = tmp_path / "page.html"
    path.write_text(f'<html><body><img alt="fig" src="data:image/png;base64,{image}">'
                    f"{table}</body></html>")
    return path


def test_the_probe_sees_broken_images_and_overflowing_tables(tmp_path: Path) -> None:
    good = probe(_page(tmp_path, _png(), wrapped=True), tmp_path)
    assert good == {"images": 1, "broken": [], "tables": 1, "overflowing": [], "summary": None}
    bad = probe(_page(tmp_path, "bm90IGEgcG5n", wrapped=False), tmp_path)
    assert bad["broken"] == ["fig"] and bad["overflowing"] == [0]


def test_the_first_screen_shows_the_summary_table_with_averages_and_intervals(tmp_path: Path):
    """A demo-sized report (15 rows, 7 sets) at 1400 x 900: the summary's table is whole on
    the first screen, with every method's mean and its interval."""
    from report_cells import METHODS, SETS, runtime_rows, wide_cells

    from ualpr.methods import display_name
    from ualpr.report.document import Report, Section, write_report
    from ualpr.report.tables import main_table, summary_table

    cells = wide_cells()
    summary = Section("What this run shows", "Trained on oldtown, Ensemble minus Standard on "
                      "the mean over the test sets: R@1 +6.5 [+5.4, +7.7]: better; AuROC +2.6 "
                      "[+0.8, +4.3]: better; AuER -5.5 [-6.7, -4.3]: better.",
                      [("summary", summary_table(cells, SETS, "standard", runtime_rows()))])
    rep = Report("ualpr benchmark: demo", "Benchmark `demo`. Seven generated and real sets.",
                 summary, [Section("Per test set", tables=[
                     ("table1", main_table(cells, SETS, "standard"))])])
    seen = probe(write_report(rep, tmp_path / "out")["html"], tmp_path)
    box, (width, height) = seen["summary"], SCREEN
    assert box is not None and box["top"] >= 0 and box["bottom"] <= height, box
    assert box["right"] <= width and seen["overflowing"] == []
    rows = box["text"].splitlines()
    assert all(any(line.startswith(display_name(m)) for line in rows) for m in METHODS)
    assert "all sets" in box["text"] and "novel sets" in box["text"]
    assert box["text"].count("[") >= 6 * len(METHODS)  # an interval in every mean's cell
