"""The README's and docs' result sections are rendered from the committed demo results file."""

from __future__ import annotations

import copy
import importlib.util
import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _tool():
    spec = importlib.util.spec_from_file_location("render_docs", REPO / "tools" / "render_docs.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_readme_and_docs_agree_with_docs_results_demo_json():
    tool = _tool()
    doc = json.loads(tool.RESULTS.read_text())
    assert tool.stale(tool.FILES, doc) == [], "run `make readme` (tools/render_docs.py)"
    readme = (REPO / "README.md").read_text()
    for block in ("demo-table", "demo-differences", "demo-verdict", "demo-runtime", "demo-time"):
        assert f"<!-- results:{block} -->" in readme, block


def test_a_changed_result_makes_the_readme_stale():
    tool = _tool()
    doc = json.loads(tool.RESULTS.read_text())
    changed = copy.deepcopy(doc)
    train = next(iter(changed["cells"]))
    changed["averages"][train]["standard"]["all"]["auroc"] += 1.0
    assert str(REPO / "README.md") in tool.stale(tool.FILES, changed)
    with pytest.raises(KeyError, match="unknown results block"):
        tool.render_text("<!-- results:nope -->\n<!-- /results:nope -->", doc)
