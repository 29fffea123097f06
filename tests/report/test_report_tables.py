import csv
import io
import math
import re

import numpy as np
import pytest

from ualpr.report.document import Report, Section, write_report
from ualpr.report.figures import error_rejection_curves, precision_map
from ualpr.report.latex import latex_caption, to_latex
from ualpr.report.tables import (
    CellIndex,
    CellResult,
    Table,
    cost_benefit_table,
    degeneracy_table,
    difference_table,
    direction_table,
    error_type_table,
    main_table,
    runtime_table,
    to_csv,
    to_html,
    to_markdown,
)


def _cells():
    rng = np.random.default_rng(0)
    cells = []
    for env in ("a", "b"):
        for method in ("standard", "ensemble"):
            for ts in ("a", "b", "c_loop"):
                m = {k: float(rng.uniform(0, 100)) for k in (
                    "recall@1", "auroc", "auer", "auroc_similarity", "auer_similarity",
                    "auroc_incorrect_match", "auer_incorrect_match", "auroc_no_match",
                    "auer_no_match")}
                cells.append(CellResult(env, method, ts, novel=ts != env, metrics=m))
    return cells


def test_main_table_averages_bold_and_novel_marks():
    cells = _cells()
    t = main_table(cells, ["a", "b", "c_loop"], "standard")
    assert len(t.rows) == 4
    row = t.rows[0]  # trained on a, standard
    by = {(c.train_env, c.method, c.test_set): c.metrics for c in cells}
    r1 = [by[("a", "standard", ts)]["recall@1"] for ts in ("a", "b", "c_loop")]
    assert math.isclose(row[2 + 9].value, sum(r1) / 3)  # average R@1 column
    # bold: per column within the training block, higher R@1 / lower AuER is better
    for col, key, better in ((2, "recall@1", max), (4, "auer", min)):
        vals = {m: by[("a", m, "a")][key] for m in ("standard", "ensemble")}
        best = better(vals, key=vals.get)
        best_row = 0 if best == "standard" else 1
        assert (best_row, col) in t.bold and (1 - best_row, col) not in t.bold
    # novel cells: trained on a, tested on b → marked; tested on a → not
    assert (0, 5) in t.marked and (0, 2) not in t.marked
    sim = main_table(cells, ["a", "b", "c_loop"], "standard", suffix="_similarity")
    assert sim.rows[0][3].value == by[("a", "standard", "a")]["auroc_similarity"]
    md, tex, csv = to_markdown(t), to_latex(t), to_csv(t)
    assert "**" in md and "†" in md and r"\textbf" in tex and csv.count("\n") == 5


def test_error_type_table_is_relative_to_standard():
    cells = _cells()
    t = error_type_table(cells, ["c_loop"], "standard")
    by = {(c.train_env, c.method, c.test_set): c.metrics for c in cells}
    assert t.rows[0][1] == "standard" and t.rows[1][1] == "Δensemble"
    want = by[("a", "ensemble", "c_loop")]["auroc_no_match"] - by[("a", "standard", "c_loop")][
        "auroc_no_match"]
    assert math.isclose(t.rows[1][4].value, want)


def test_cost_benefit_table_shares_and_ratios():
    def cell(method, ts, auroc):
        return CellResult("a", method, ts, novel=False, metrics={"auroc": auroc})

    cells = [cell("standard", "x", 70.0), cell("standard", "y", 74.0),   # mean 72
             cell("ensemble", "x", 78.0), cell("ensemble", "y", 74.0),   # mean 76: gain 4
             cell("distilled", "x", 75.0), cell("distilled", "y", 72.0)]  # mean 73.5: gain 1.5
    runtime = [{"method": "standard", "name": "standard", "ms_per_query": 20.0},
               {"method": "ensemble5", "name": "ensemble", "ms_per_query": 70.0},
               {"method": "distilled5", "name": "distilled", "ms_per_query": 24.0}]
    t = cost_benefit_table(cells, runtime, "standard", "ensemble")
    rows = {r[1]: [getattr(v, "value", v) for v in r[2:]] for r in t.rows}
    assert rows["standard"] == [72.0, 0.0, 0.0, 20.0, 1.0]
    assert rows["ensemble5"] == [76.0, 4.0, 100.0, 70.0, 3.5]
    auroc, gain, share, ms, ratio = rows["distilled5"]
    assert (auroc, gain, ms) == (73.5, 1.5, 24.0)
    assert math.isclose(share, 37.5) and math.isclose(ratio, 1.2)


def test_write_report_embeds_figures(tmp_path):
    cells = _cells()
    fig = error_rejection_curves({"a": {"standard": (np.linspace(0, 1, 5), np.arange(5.0))}},
                                 tmp_path / "figures" / "er.png")
    pos = np.c_[np.linspace(0, 100, 20), np.zeros(20)]
    is_q = np.arange(20) >= 5
    m = precision_map(pos, np.arange(15) % 2 == 0, np.arange(15.0), is_q, np.ones(15, bool),
                      tmp_path / "map.png")
    runtime = runtime_table([{"method": "standard", "queries_per_s": 5.0, "ms_per_query": 200.0}],
                            "cpu")
    rep = Report("t", sections=[
        Section("Per test set", tables=[("table1", main_table(cells, ["a", "b"], "standard"))]),
        Section("Cost", tables=[("table3", runtime)], figures=[("er", fig), ("map", m)])],
        facts=[("seed", "0")], links=[("results.json", "results.json")])
    out = write_report(rep, tmp_path)
    html = out["html"].read_text()
    assert html.count("data:image/png;base64,") == 2
    assert (tmp_path / "tables" / "table1.tex").exists()
    assert "figures/er.png" in out["markdown"].read_text()
    # a table of contents, every section under its anchor, a link to results.json, no dump
    assert "<li><a href='#per-test-set'>Per test set</a></li>" in html
    assert "<section id='cost'>" in html and "<a href='results.json'>" in html
    assert "<pre" not in html and "{" not in html.split("<body>", 1)[1].split("<section")[0]


def _replicated_cells(shift: float):
    """Two methods on two sets whose bootstrap replicates differ by `shift` (paired)."""
    rng = np.random.default_rng(1)
    cells = []
    for ts in ("x", "y"):
        noise = {k: rng.normal(0, 2.0, 500) for k in ("recall@1", "auroc", "auer")}
        for method, delta in (("standard", 0.0), ("ensemble", shift)):
            point = {"recall@1": 60.0 + delta, "auroc": 70.0 + delta, "auer": 30.0 - delta}
            reps = {k: point[k] + noise[k] + rng.normal(0, 0.1, 500) for k in point}
            cells.append(CellResult("a", method, ts, ts == "y", point, reps))
    return cells


def test_intervals_and_verdicts_in_every_renderer():
    t = main_table(_replicated_cells(5.0), ["x", "y"], "standard")
    standard, ensemble = t.rows
    # the cell's interval is the percentile interval of its replicates
    cell = ensemble[2]
    assert cell.lo < cell.value < cell.hi and 3 < cell.hi - cell.lo < 12
    # paired: the difference interval is narrow, so every metric separates from Standard,
    # AuER by being lower
    assert all(e.verdict == +1 for e in ensemble[2:]) and all(e.verdict == 0 for e in standard[2:])
    assert 4.5 < ensemble[2].diff_lo < 5.0 < ensemble[2].diff_hi < 5.5
    # the average column resamples within every set, then averages: narrower than one set's
    avg = ensemble[2 + 6]
    assert avg.value == pytest.approx(65.0) and avg.hi - avg.lo < (cell.hi - cell.lo)
    md, tex, csv_text, html = to_markdown(t), to_latex(t, "t1"), to_csv(t), to_html(t)
    assert "▲" in md and "[" in md and "paired-bootstrap" in md
    assert r"\blacktriangle" in tex and r"\toprule" in tex and r"\label{tab:t1}" in tex
    assert "Table I:" not in tex.split("caption", 1)[1].split("\n")[0]
    header = csv_text.splitlines()[0].split(",")
    assert header[2:7] == ["x R@1", "x R@1_lo", "x R@1_hi", "x R@1_diff_lo", "x R@1_diff_hi"]
    assert "class='better'" in html and '<div class="table-scroll"' in html
    undecided = main_table(_replicated_cells(0.0), ["x", "y"], "standard")
    assert all(e.verdict == 0 for e in undecided.rows[1][2:])


def test_cost_benefit_share_needs_a_significant_reference_gain():
    def with_gain(shift: float):
        cells = _replicated_cells(shift)
        runtime = [{"method": "standard", "name": "standard", "ms_per_query": 20.0},
                   {"method": "ensemble5", "name": "ensemble", "ms_per_query": 70.0}]
        table = cost_benefit_table(cells, runtime, "standard", "ensemble")
        return {r[1]: r[2:] for r in table.rows}

    rows = with_gain(5.0)
    auroc, gain, share = rows["ensemble5"][:3]
    assert gain.value == pytest.approx(5.0) and gain.verdict == +1 and gain.lo > 4
    assert share.value == pytest.approx(100.0)
    rows = with_gain(0.0)  # no reference gain at all: no share ('n/a', see below)
    assert math.isnan(rows["ensemble5"][2]) and str(rows["ensemble5"][2]) == "n/a"
    # a reference gain of a point, but so noisy that it may be zero: no share either ('–')
    cells = _replicated_cells(1.0)
    noise = np.random.default_rng(2).normal(0, 5.0, 500)
    cells = [CellResult(c.train_env, c.method, c.test_set, c.novel, c.metrics,
                        {**c.replicates, "auroc": c.replicates["auroc"] + noise})
             if c.method == "ensemble" else c for c in cells]
    table = cost_benefit_table(cells, [{"method": "standard", "name": "standard",
                                        "ms_per_query": 20.0}], "standard", "ensemble")
    assert table.rows[1][3].value == pytest.approx(1.0) and math.isnan(table.rows[1][4])
    assert "| – |" in to_markdown(table) and not table.footnotes


def test_error_type_differences_are_not_bolded_when_nothing_improves():
    cells = []
    for method in ("standard", "ppe"):
        m = dict.fromkeys(("auroc_incorrect_match", "auer_incorrect_match", "auroc_no_match",
                           "auer_no_match"), 50.0)
        cells.append(CellResult("a", method, "loop", False, m))
    t = error_type_table(cells, ["loop"], "standard")
    assert t.rows[1][2].value == 0.0 and not t.bold


def test_runtime_table_shows_the_interquartile_range_where_the_rows_have_it():
    rows = [{"method": "standard", "queries_per_s": 50.0, "ms_per_query": 20.0,
             "ms_per_query_p25": 19.5, "ms_per_query_p75": 21.25, "device": "cuda:0"},
            {"method": "ensemble5", "queries_per_s": 12.5, "ms_per_query": 80.0}]  # format 2
    table = runtime_table(rows, "GPU")
    text = to_markdown(table)
    assert "| Standard | 50.0 | 20.0 [19.5, 21.2] |" in text  # median [p25, p75]
    assert "| ensemble5 | 12.5 | 80.0 |" in text
    assert "interquartile range" in table.note
    assert to_csv(table).splitlines()[1] == "standard,50.0000,20.0000,19.5000,21.2500"
    assert "interquartile" not in runtime_table(rows[1:], "cpu").note


def _awkward_cells():
    """Set and method names with LaTeX's special characters, one novel set."""
    rng = np.random.default_rng(3)
    cells = []
    for method in ("standard", "ens_5 & co"):
        for ts in ("night_50%", "loop#1"):
            m = {k: float(rng.uniform(0, 100)) for k in (
                "recall@1", "auroc", "auer", "auroc_similarity", "auer_similarity")}
            cells.append(CellResult("home_env", method, ts, ts == "loop#1", m))
    return cells


def _columns(line: str) -> int:
    """The columns of one LaTeX table row: unescaped `&` separators plus one."""
    return len(re.findall(r"(?<!\\)&", line)) + 1


def test_latex_is_booktabs_with_grouped_headers_a_label_and_escaped_names():
    table = main_table(_awkward_cells(), ["night_50%", "loop#1"], "standard")
    tex = to_latex(table)
    lines = tex.splitlines()
    assert "\\hline" not in tex
    assert [lines.count(rule) for rule in ("\\toprule", "\\midrule", "\\bottomrule")] == [1, 1, 1]
    # the caption is the title without "Table I:", capitalised; one training set: no column for
    # it, the caption names it; a label is there without being asked
    caption = next(line for line in lines if line.startswith("\\caption{"))
    assert caption == ("\\caption{Place recognition and uncertainty per test set, trained on "
                       "home\\_env}")
    assert "\\label{tab:place-recognition-and-uncertainty-per-test-set}" in lines
    assert "\\label{tab:table1_native}" in to_latex(table, label="table1_native")
    # two header rows: each set's name over its R@1 / AuROC / AuER, with a rule under it
    top = lines.index("\\toprule")
    groups, rules, labels = lines[top + 1:top + 4]
    assert groups == (" & \\multicolumn{3}{c}{night\\_50\\%} & \\multicolumn{3}{c}{loop\\#1} "
                      "& \\multicolumn{3}{c}{average} \\\\")
    assert rules == "\\cmidrule(lr){2-4} \\cmidrule(lr){5-7} \\cmidrule(lr){8-10}"
    assert labels == "method" + " & R@1 & AuROC & AuER" * 3 + " \\\\"
    assert lines[top + 4] == "\\midrule"
    # every body row has as many columns as the header: `&` in a name is escaped
    body = lines[top + 5:lines.index("\\bottomrule")]
    assert len(body) == 2 and all(_columns(row) == 10 for row in body)
    assert body[1].startswith("ens\\_5 \\& co & ")
    assert "night_50" not in tex.replace("night\\_50", "")  # no bare underscore left


def test_every_grouped_table_spans_its_columns():
    cells = _cells()
    for table in (main_table(cells, ["a", "b", "c_loop"], "standard"),
                  error_type_table(cells, ["c_loop"], "standard"),
                  difference_table(cells, ["a", "b", "c_loop"], "standard")):
        assert sum(span for _, span in table.groups) == len(table.header)
        assert len(table.subheader) == len(table.header)
        header = to_latex(table).split("\\toprule\n", 1)[1].split("\n\\midrule", 1)[0]
        assert "\\cmidrule(lr){3-" in header and _columns(header.splitlines()[-1]) == len(
            table.header)
    tex = to_latex(error_type_table(cells, ["c_loop"], "standard"))
    assert "\\multicolumn{2}{c}{incorrect match} & \\multicolumn{2}{c}{no match}" in tex
    # a table without groups keeps its one flat header row
    flat = to_latex(Table("Ensemble size ablation", ["members", "R@1"], [["M=2", 50.0]]))
    assert "\\multicolumn" not in flat and "members & R@1 \\\\" in flat
    assert "\\label{tab:ensemble-size-ablation}" in flat


def test_latex_captions_drop_only_the_table_number():
    assert latex_caption("Table I bis: similarity-based uncertainty") == \
        "Similarity-based uncertainty"
    assert latex_caption("Table III: run time per query at batch 1 on cpu") == \
        "Run time per query at batch 1 on cpu"
    assert latex_caption("Table of contents: not a number") == "Table of contents: not a number"
    assert latex_caption("Uncertainty gain per cost") == "Uncertainty gain per cost"


def test_table_one_is_split_for_an_ieee_page_with_the_averages_on_their_own():
    """Seven sets of R@1 / AuROC / AuER with intervals are too wide for any page: Table I is
    cut by groups of sets, each part a `table*` within the text width, the averages a table of
    their own; one training set is named in the captions, not in a column."""
    from report_cells import SETS, wide_cells

    from ualpr.report import latex

    tex = to_latex(main_table(wide_cells(), SETS, "standard"), label="table1_native")
    parts = tex.split("\\begin{table")[1:]
    assert len(parts) >= 3
    captions = re.findall(r"\\caption\{(.*)\}", tex)
    assert all(c.startswith("Place recognition") and c.endswith("trained on oldtown")
               for c in captions)
    assert "(average over the test sets)" in captions[-1]
    assert re.findall(r"\\label\{(.*)\}", tex)[:2] == ["tab:table1_native", "tab:table1_native-2"]
    shown = [name.replace("\\_", "_") for c in captions[:-1]
             for name in re.findall(r"(\w+\\?_?\w*) \[170\]", c)]
    assert sorted(set(shown)) == sorted(SETS)  # every set in exactly one part
    assert "trained on &" not in tex and "oldtown & " not in tex
    for part in parts:
        header = part.split("\\toprule\n", 1)[1].split("\n", 1)[0]
        assert _columns(header) <= 1 + 3 * 3  # the method and at most three sets
    assert latex.TEXT_WIDTH == 516.0  # IEEEtran's \textwidth


def test_tidy_csv_has_one_row_per_number_and_no_nan(tmp_path):
    from report_cells import METHODS, SETS, runtime_rows, wide_cells

    from ualpr.report.tidy import COLUMNS, tidy_csv

    cells = wide_cells()
    cells.append(CellResult("oldtown", "ensemble", "campus_loop", True, {"auroc": float("nan")}))
    rows = list(csv.DictReader(io.StringIO(tidy_csv(cells, [*SETS, "campus_loop"], "standard",
                                                     runtime_rows()))))
    assert tuple(rows[0]) == COLUMNS
    r1 = [r for r in rows if r["metric"] == "recall@1" and r["test_set"] in SETS]
    assert len(r1) == len(METHODS) * len(SETS)
    cell = next(r for r in r1 if r["method"] == "ensemble" and r["test_set"] == "suburb")
    assert cell["method_name"] == "Ensemble" and cell["novel"] == "True" and cell["unit"] == "%"
    assert float(cell["lo"]) < float(cell["value"]) < float(cell["hi"])
    assert cell["verdict"] in ("-1", "0", "1") and cell["resampling_units"] == "170"
    base = next(r for r in r1 if r["method"] == "standard")
    assert base["diff_lo"] == base["verdict"] == ""  # the baseline is not compared with itself
    means = {r["test_set"] for r in rows if r["metric"] == "auroc" and r["method"] == "ppe"}
    assert {"mean of all sets", "mean of novel sets"} <= means
    undefined = next(r for r in rows if r["test_set"] == "campus_loop")
    assert undefined["value"] == "" and undefined["lo"] == ""
    assert "nan" not in tidy_csv(cells, [*SETS, "campus_loop"], "standard").lower()
    ms = [r for r in rows if r["metric"] == "ms_per_query"]
    assert len(ms) == len(METHODS) and ms[0]["unit"] == "ms" and ms[0]["test_set"] == ""


def test_summary_table_is_the_verdict_in_one_compact_table():
    from report_cells import METHODS, SETS, runtime_rows, wide_cells

    from ualpr.report.tables import summary_table

    t = summary_table(wide_cells(), SETS, "standard", runtime_rows())
    assert [str(r[0]) for r in t.rows] == list(METHODS)  # one training set: no column for it
    assert t.header[1:4] == ["R@1 (all sets)", "AuROC (all sets)", "AuER (all sets)"]
    assert t.header[4:7] == ["R@1 (novel sets)", "AuROC (novel sets)", "AuER (novel sets)"]
    assert t.header[7:] == ["ms/query", "cost vs standard"]
    ens = t.rows[METHODS.index("ensemble")]
    index = CellIndex(wide_cells())
    assert ens[1].value == pytest.approx(index.average("oldtown", "ensemble", SETS, "recall@1"))
    novel = [s for s in SETS if s not in ("oldtown", "oldtown_02")]
    assert ens[5].value == pytest.approx(index.average("oldtown", "ensemble", novel, "auroc"))
    assert all(e.has_interval for e in ens[1:7]) and ens[8] == pytest.approx(14.0 / 10.0)
    assert t.rows[0][1].verdict == 0 and any(r[2].verdict for r in t.rows[1:])
    assert "<th colspan='3'>all sets</th>" in to_html(t)




@pytest.mark.slow
def test_latex_tables_compile_in_an_ieee_two_column_paper(tmp_path):
    """Every table the report writes, at the demo's width (and with LaTeX's special characters
    in the names), compiles in IEEEtran without an overfull box or a float too large."""
    from latex_probe import compile_tables
    from report_cells import SETS, runtime_rows, wide_cells

    from ualpr.report.tables import summary_table

    cells = _replicated_cells(5.0)
    runtime = [{"method": "standard", "name": "standard", "queries_per_s": 50.0,
                "ms_per_query": 20.0},
               {"method": "ensemble5", "name": "ensemble", "queries_per_s": 14.0,
                "ms_per_query": 70.0}]
    wide = wide_cells()
    tables = [summary_table(wide, SETS, "standard", runtime_rows()),
              main_table(wide, SETS, "standard"),
              main_table(wide, SETS, "standard", suffix="_similarity"),
              difference_table(wide, SETS, "standard"),
              cost_benefit_table(wide, runtime_rows(), "standard", "ensemble"),
              runtime_table(runtime_rows(), "AMD EPYC 7B13 (2 CPUs)"),
              main_table(cells, ["x", "y"], "standard"),
              main_table(_awkward_cells(), ["night_50%", "loop#1"], "standard"),
              error_type_table(_cells(), ["c_loop"], "standard"),
              cost_benefit_table(_replicated_cells(0.0), runtime, "standard", "ensemble"),
              degeneracy_table({("a", m, ts): {"checked": True, "spearman_l1": 0.95,
                                               "degenerate": True}
                                for m in ("stun", "ppe") for ts in SETS}, list(SETS))]
    rep = Report("t", sections=[Section("All", tables=[(f"t{i}", t)
                                                      for i, t in enumerate(tables)])])
    write_report(rep, tmp_path / "out")
    assert compile_tables(sorted((tmp_path / "out" / "tables").glob("*.tex")), tmp_path) == []


def _gain_cells(ensemble_gain: float):
    """Standard at a mean AuROC of 72, Ensembles `ensemble_gain` above, Distilled 1.5 above."""
    def cell(method, ts, auroc):
        return CellResult("a", method, ts, novel=False, metrics={"auroc": auroc})

    return [cell("standard", "x", 70.0), cell("standard", "y", 74.0),
            cell("ensemble", "x", 70.0 + ensemble_gain),
            cell("ensemble", "y", 74.0 + ensemble_gain),
            cell("distilled", "x", 73.0), cell("distilled", "y", 74.0)]


RUNTIME = [{"method": "standard", "name": "standard", "ms_per_query": 20.0},
           {"method": "ensemble5", "name": "ensemble", "ms_per_query": 70.0},
           {"method": "distilled5", "name": "distilled", "ms_per_query": 24.0}]


def test_cost_benefit_share_is_na_where_the_reference_gain_is_near_zero():
    table = cost_benefit_table(_gain_cells(-0.2), RUNTIME, "standard", "ensemble")
    # 1.5 / -0.2 would read -750%: every share of this environment is n/a, footnoted
    assert [str(row[4]) for row in table.rows] == ["n/a"] * 3
    assert set(table.footnotes) == {(r, 4) for r in range(3)}
    md = to_markdown(table)
    assert "| n/a‡ |" in md and "%" not in md.split("\n\n")[1].split("|", 1)[1]
    assert "n/a‡: Ensemble's own gain over Standard is within ±0.5 AuROC points of zero" in md
    assert "trained on a (-0.2)" in table.note
    assert "n/a$^\\ddagger$" in to_latex(table) and "n/a‡" in to_html(table)
    assert to_csv(table).splitlines()[3].split(",")[4] == "nan"  # the CSV stays numeric
    # past the threshold the share is a number again, and no footnote is needed
    table = cost_benefit_table(_gain_cells(0.6), RUNTIME, "standard", "ensemble")
    assert table.rows[2][4] == pytest.approx(250.0) and not table.footnotes
    assert "n/a" not in table.note


def _error_type_cells(differences: dict[str, float]):
    """Standard at 50 on every error-type metric, each other method `differences[m]` better
    (higher AuROC, lower AuER)."""
    cells = [CellResult("a", "standard", "loop", False, dict.fromkeys(
        ("auroc_incorrect_match", "auer_incorrect_match", "auroc_no_match", "auer_no_match"),
        50.0))]
    for method, d in differences.items():
        cells.append(CellResult("a", method, "loop", False, {
            "auroc_incorrect_match": 50.0 + d, "auer_incorrect_match": 50.0 - d,
            "auroc_no_match": 50.0 + d, "auer_no_match": 50.0 - d}))
    return cells


def test_error_type_table_bolds_only_a_real_best_improvement():
    # a difference that shows as +0.0 (float noise, or 0.04) is no best improvement
    t = error_type_table(_error_type_cells({"ppe": 1e-12, "stun": 0.04}), ["loop"], "standard")
    md = to_markdown(t)
    assert "| a | ΔPPE | +0.0 | +0.0 | +0.0 | +0.0 |" in md and not t.bold  # no "-0.0" either
    assert "| a | ΔSTUN | +0.0 | +0.0 | +0.0 | +0.0 |" in md and "**" not in md.split("\n\n")[1]
    # every method worse: nothing bold either (the least bad is no improvement)
    t = error_type_table(_error_type_cells({"ppe": -3.0, "stun": -1.0}), ["loop"], "standard")
    assert not t.bold
    # a real improvement: bold on the best method only, in every column (AuER by being lower)
    t = error_type_table(_error_type_cells({"ppe": 2.0, "stun": 0.5, "dropout": -1.0}),
                         ["loop"], "standard")
    assert [r[1] for r in t.rows] == ["standard", "Δppe", "Δstun", "Δdropout"]
    assert t.bold == {(1, c) for c in range(2, 6)}
    assert "**+2.0**" in to_markdown(t) and "\\textbf{+2.0}" in to_latex(t)


def test_html_tables_scroll_and_the_report_wraps_every_one(tmp_path):
    cells = _cells()
    tables = [main_table(cells, ["a", "b", "c_loop"], "standard"),
              error_type_table(cells, ["c_loop"], "standard"),
              cost_benefit_table(_gain_cells(4.0), RUNTIME, "standard", "ensemble")]
    wrapper = '<div class="table-scroll" style="overflow-x:auto"><table>'
    for table in tables:
        html = to_html(table)
        assert html.count(wrapper) == 1 and html.count("<table") == 1
        assert "</table></div>" in html
    rep = Report("t", sections=[Section("All", tables=[(f"t{i}", t)
                                                    for i, t in enumerate(tables)])])
    page = write_report(rep, tmp_path)["html"].read_text()
    assert page.count("<table") == page.count(wrapper) == 3
    assert ".table-scroll{overflow-x:auto" in page


def test_a_native_uncertainty_equal_to_the_similarity_is_pointed_out():
    cells = []
    for method in ("standard", "ensemble", "mixed"):
        for i, ts in enumerate(("x", "y")):
            m = {"recall@1": 60.0, "auroc": 70.0 + i, "auer": 30.0 - i}
            same = method == "standard" or (method == "mixed" and ts == "x")
            m["auroc_similarity"] = m["auroc"] if same else m["auroc"] - 3.0
            m["auer_similarity"] = m["auer"] if same else m["auer"] + 3.0
            cells.append(CellResult("a", method, ts, False, m))
    table = main_table(cells, ["x", "y"], "standard")
    assert table.footnotes == {(0, 1): " (= similarity)"}  # not Ensembles, not equal on one set
    md = to_markdown(table)
    assert "| a | Standard (= similarity) |" in md and "| a | Ensemble |" in md
    assert "(= similarity): the method's native AuROC and AuER equal its similarity-based" in md
    assert "Standard (= similarity)" in to_latex(table) and "Standard (= similarity)" in \
        to_html(table)
    assert to_csv(table).splitlines()[1].startswith("a,standard,")  # the CSV keeps the name
    # the similarity table is the similarity for every method: nothing to point out
    assert not main_table(cells, ["x", "y"], "standard", suffix="_similarity").footnotes
    # metrics without similarity-based values: no claim either way
    bare = [CellResult("a", "standard", "x", False, {"recall@1": 1.0, "auroc": 2.0,
                                                     "auer": 3.0})]
    assert not main_table(bare, ["x"], "standard").footnotes


def _direction_cells():
    cells = []
    for method, (same, rev) in {"standard": (80.0, 20.0), "ensemble": (85.0, 10.0)}.items():
        for ts in ("loop_a", "loop_b"):
            m = {"recall@1_same_direction": same, "recall@1_reverse": rev,
                 "auroc_same_direction": same - 10, "auroc_reverse": rev + 40,
                 "auroc_same_direction_similarity": 1.0, "auroc_reverse_similarity": 2.0,
                 "num_same_direction": 40, "num_reverse": 30 if ts == "loop_a" else 31}
            cells.append(CellResult("town", method, ts, novel=ts == "loop_b", metrics=m))
        cells.append(CellResult("town", method, "cross", novel=False, metrics={"auroc": 1.0}))
    return cells


def test_direction_table_shows_each_groups_numbers_the_counts_and_the_best():
    t = direction_table(_direction_cells(), ["loop_a", "cross", "loop_b"])
    assert t.subheader[2:6] == ["same R@1", "reverse R@1", "same AuROC", "reverse AuROC"]
    assert [g for g, _ in t.groups] == ["", "loop_a", "loop_b"]  # the set without headings: out
    assert t.rows[0][2:6] == [80.0, 20.0, 70.0, 60.0] and t.rows[1][2:6] == [85.0, 10.0, 75.0, 50.0]
    assert (1, 2) in t.bold and (0, 3) in t.bold and (0, 2) not in t.bold
    assert (0, 6) in t.marked and (0, 2) not in t.marked  # loop_b is novel
    assert "loop_a 40 / 30, loop_b 40 / 31" in t.note
    sim = direction_table(_direction_cells(), ["loop_a"], suffix="_similarity")
    assert sim.rows[0][2:6] == [80.0, 20.0, 1.0, 2.0] and "similarity-based" in sim.note
    assert direction_table(_direction_cells(), ["cross"]) is None
    assert sum(span for _, span in t.groups) == len(t.header)
    assert "\\cmidrule(lr){2-5}" in to_latex(t) and "\\cmidrule(lr){6-9}" in to_latex(t)


def test_a_method_has_one_display_name_and_the_csv_keeps_its_key():
    """Markdown, HTML and LaTeX show `Ensemble`; the CSV, which scripts read, `ensemble`."""
    t = difference_table(_replicated_cells(5.0), ["x", "y"], "standard")
    assert t.title.startswith("Differences to Standard")
    assert "| a | Ensemble |" in to_markdown(t) and "<td>Ensemble</td>" in to_html(t)
    assert "Ensemble &" in to_latex(t)
    assert to_csv(t).splitlines()[1].startswith("a,ensemble,")
    runtime = [{"method": "ensemble5", "name": "ensemble", "queries_per_s": 14.0,
                "ms_per_query": 70.0},
               {"method": "ensemble5+verify", "name": "ensemble+verify", "queries_per_s": 9.0,
                "ms_per_query": 110.0}]
    table = runtime_table(runtime, "cpu")
    assert "| Ensemble | 14.0 |" in to_markdown(table)
    assert "| Ensemble + verification | 9.0 |" in to_markdown(table)
    assert [r.split(",")[0] for r in to_csv(table).splitlines()[1:]] == ["ensemble5",
                                                                         "ensemble5+verify"]
