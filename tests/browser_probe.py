"""Render an HTML report in a real headless browser and report what a reader would see broken:
images that do not decode, tables wider than their container with no scroll wrapper, and
where the summary's table (`#summary table`) lies on the first screen.

Chromium's own headless mode runs a probe script injected before `</body>` and prints the DOM
(`--dump-dom`), so no driver library is needed; tests skip where no browser is installed.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
PROBE = """<script>
window.addEventListener('load', () => {
  const broken = [...document.images].filter(i => !(i.complete && i.naturalWidth > 0))
    .map(i => i.alt || i.src.slice(0, 60));
  const overflowing = [];
  document.querySelectorAll('table').forEach((t, n) => {
    const wrap = t.closest('.table-scroll');
    const scrolls = wrap && ['auto', 'scroll'].includes(getComputedStyle(wrap).overflowX);
    const box = (wrap || t).parentElement;
    if (t.scrollWidth > box.clientWidth + 1 && !scrolls) overflowing.push(n);
  });
  const first = document.querySelector('#summary table');
  const box = first && first.getBoundingClientRect();
  const summary = first && {top: box.top, bottom: box.bottom, left: box.left, right: box.right,
    text: first.innerText};
  const out = document.createElement('pre');
  out.id = 'ualpr-probe';
  out.textContent = JSON.stringify({images: document.images.length, broken,
    tables: document.querySelectorAll('table').length, overflowing, summary});
  document.body.appendChild(out);
});
</script>"""


def browser() -> str:
    """The installed headless browser, or a skip that says how to get one."""
    found = next((b for b in map(shutil.which, BROWSERS) if b), None)
    if found is None:
        pytest.skip("no Chromium installed (apt-get install chromium): the HTML report was not "
                    "rendered in a browser")
    return found


SCREEN = (1400, 900)  # the first screen a reader sees, in CSS pixels


def probe(html: Path, work: Path) -> dict:
    """{images, broken: [alt...], tables, overflowing: [table index...], summary: {top, bottom,
    left, right, text} of the summary's table or None} of `html` as rendered at `SCREEN`."""
    page = work / "probed.html"
    page.write_text(html.read_text(encoding="utf-8").replace("</body>", PROBE + "</body>"),
                    encoding="utf-8")
    run = subprocess.run(
        [browser(), "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=10000",
         f"--window-size={SCREEN[0]},{SCREEN[1]}", f"--user-data-dir={work / 'profile'}",
         "--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=180)
    found = re.search(r'<pre id="ualpr-probe">(.*?)</pre>', run.stdout, re.S)
    assert found, f"the browser did not run the probe (exit {run.returncode}): {run.stderr[-500:]}"
    return json.loads(found.group(1))
