"""Compile LaTeX tables in an IEEEtran two-column paper and report what a reader would see
broken: overfull boxes (a table wider than its column or page) and floats too large to place.

Tests skip where pdflatex or the IEEEtran class is missing, saying how to get them, unless
`UALPR_REQUIRE_LATEX=1` (set by `.ci/run`, which installs them): then they fail.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from collections.abc import Sequence
from pathlib import Path

import pytest

PREAMBLE = ("\\documentclass[journal]{IEEEtran}\n\\usepackage[T1]{fontenc}\n"
            "\\usepackage{booktabs,amssymb}\n\\begin{document}\n")


def _has(tex_file: str) -> bool:
    return bool(shutil.which("kpsewhich") and subprocess.run(
        ["kpsewhich", tex_file], capture_output=True, text=True).stdout.strip())


def engine() -> str:
    """pdflatex with IEEEtran, or a skip (a failure under `UALPR_REQUIRE_LATEX=1`)."""
    found = shutil.which("pdflatex")
    missing = None
    if found is None:
        missing = "no pdflatex (apt-get install texlive-latex-base texlive-latex-recommended)"
    elif not _has("IEEEtran.cls"):
        missing = "no IEEEtran.cls (apt-get install texlive-publishers)"
    elif not _has("ptmr7t.tfm"):
        missing = "no Times fonts for IEEEtran (apt-get install texlive-fonts-recommended)"
    if missing:
        if os.environ.get("UALPR_REQUIRE_LATEX") == "1":
            pytest.fail(f"UALPR_REQUIRE_LATEX=1 but {missing}")
        pytest.skip(f"{missing}: the LaTeX tables were not compiled")
    return str(found)


def compile_tables(tex: Sequence[Path], work: Path) -> list[str]:
    """Compile every file in `tex` (each after a `\\clearpage`, so floats never pile up) and
    return the problems of the log: overfull boxes, floats too large, errors."""
    body = "".join(f"\\clearpage\n% {p.name}\n{p.read_text(encoding='utf-8')}\n" for p in tex)
    (work / "paper.tex").write_text(PREAMBLE + "Tables.\n" + body + "\\end{document}\n",
                                    encoding="utf-8")
    done = subprocess.run([engine(), "-interaction=nonstopmode", "-halt-on-error", "paper.tex"],
                          cwd=work, capture_output=True, text=True, timeout=300)
    log = (work / "paper.log").read_text(encoding="latin-1") if (work / "paper.log").exists() \
        else done.stdout
    problems = re.findall(r"^(?:Overfull \\[hv]box.*|.*Float too large.*|! .*)$", log, re.M)
    if done.returncode != 0 and not problems:
        problems = [f"pdflatex exited {done.returncode}: {done.stdout[-1500:]}"]
    return problems
