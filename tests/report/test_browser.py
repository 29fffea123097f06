"""The browser probe itself: it must see a broken image and a table that overflows its page,
and nothing on a page without them (skipped without Chromium)."""

from __future__ import annotations

import base64
import io
from pathlib import Path

from browser_probe import probe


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
    assert good == {"images": 1, "broken": [], "tables": 1, "overflowing": []}
    bad = probe(_page(tmp_path, "bm90IGEgcG5n", wrapped=False), tmp_path)
    assert bad["broken"] == ["fig"] and bad["overflowing"] == [0]
