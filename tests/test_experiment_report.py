"""Experiment statistics and report: references for each statistic, significance marking, outputs."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from PIL import Image
from scipy import stats as sps

from moss_plugins.sim.experiment.plots import plot_traces
from moss_plugins.sim.experiment.report import write_report
from moss_plugins.sim.experiment.results import EvalResult, load_results, save_results
from moss_plugins.sim.experiment.summary import AVERAGE, DOWN, UP, summarise, summary_dict
from moss_plugins.sim.experiment.tables import failure_kind_table, markdown
from moss_plugins.sim.experiment.stats import compare_proportions, fisher_exact, holm, pool_seeds, wilson_interval


# -- stats ------------------------------------------------------------------------------------
def test_wilson_closed_forms_and_symmetry():
    z2 = sps.norm.ppf(0.975) ** 2
    assert wilson_interval(0, 10) == (0.0, pytest.approx(z2 / (10 + z2)))  # k = 0: [0, z^2 / (n + z^2)]
    assert wilson_interval(10, 10)[0] == pytest.approx(10 / (10 + z2))
    lo, hi = wilson_interval(75, 150)
    assert lo == pytest.approx(1 - hi)  # k = n/2: centred at 1/2
    for k, n in [(3, 17), (12, 40), (49, 50)]:
        lo, hi = wilson_interval(k, n)
        assert lo < k / n < hi
        assert wilson_interval(n - k, n) == (pytest.approx(1 - hi), pytest.approx(1 - lo))
        lo4, hi4 = wilson_interval(4 * k, 4 * n)
        assert hi4 - lo4 < hi - lo  # more episodes, narrower
        assert wilson_interval(k, n, 0.99)[1] > hi


def test_wilson_coverage_is_near_nominal():
    """Exact coverage of the 95% interval under Binomial(n, p), summed over all outcomes."""
    for p, n in [(0.3, 40), (0.6, 100), (0.85, 50)]:
        ks = np.arange(n + 1)
        cover = sum(sps.binom.pmf(k, n, p) for k in ks if wilson_interval(int(k), n)[0] <= p <= wilson_interval(int(k), n)[1])
        assert 0.92 < cover < 0.98, (p, n, cover)


def test_fisher_matches_hypergeometric_sum():
    """Two-sided p = sum of P(table) over tables no more likely than the observed one (margins fixed)."""
    for k1, n1, k2, n2 in [(9, 10, 3, 10), (20, 50, 32, 50), (5, 12, 5, 12), (0, 8, 6, 9)]:
        total, succ = n1 + n2, k1 + k2
        h = sps.hypergeom(total, succ, n1)
        support = np.arange(max(0, succ - n2), min(succ, n1) + 1)
        pmf = h.pmf(support)
        ref = pmf[pmf <= h.pmf(k1) * (1 + 1e-7)].sum()
        assert fisher_exact(k1, n1, k2, n2) == pytest.approx(ref, rel=1e-9)
        assert fisher_exact(k2, n2, k1, n1) == pytest.approx(ref, rel=1e-9)
    assert fisher_exact(5, 12, 5, 12) == pytest.approx(1.0)


def test_compare_proportions_newcombe_example():
    """Newcombe (1998), Stat. Med. 17:873, example 56/70 vs 48/80: method 10 gives [0.0524, 0.3339]."""
    c = compare_proportions(56, 70, 48, 80)
    assert c.difference == pytest.approx(0.2)
    assert c.interval == (pytest.approx(0.0524, abs=1e-4), pytest.approx(0.3339, abs=1e-4))
    assert c.direction == 1 and c.p_value == pytest.approx(fisher_exact(56, 70, 48, 80))
    assert compare_proportions(7, 20, 7, 20).direction == 0


def test_pool_seeds():
    p = pool_seeds([(8, 10), (6, 10), (13, 20)])
    assert (p.successes, p.episodes, p.n_seeds) == (27, 40, 3)
    assert p.rate == pytest.approx(27 / 40)
    assert p.seed_mean == pytest.approx(np.mean([0.8, 0.6, 0.65]))
    assert p.seed_std == pytest.approx(np.std([0.8, 0.6, 0.65], ddof=1))
    assert p.interval() == wilson_interval(27, 40)
    assert pool_seeds([(3, 10)]).seed_std == 0.0
    with pytest.raises(ValueError, match="seed 1.*11/10"):
        pool_seeds([(1, 10), (11, 10)])
    with pytest.raises(ValueError, match="no seeds"):
        pool_seeds([])


def test_holm():
    adj, rej = holm([0.01, 0.04, 0.03, 0.005])
    # sorted 0.005, 0.01, 0.03, 0.04 times 4, 3, 2, 1 = 0.02, 0.03, 0.06, 0.04 -> running max
    np.testing.assert_allclose(adj, [0.03, 0.06, 0.06, 0.02])
    assert rej.tolist() == [True, False, False, True]
    p = np.random.default_rng(0).uniform(size=20) ** 3
    adj, _ = holm(p)
    assert np.all(adj >= p) and np.all(adj <= np.minimum(1, 20 * p) + 1e-15)  # between raw and Bonferroni
    order = np.argsort(p)
    assert np.all(np.diff(adj[order]) >= 0)  # monotone in the raw order
    assert holm([0.2])[0].tolist() == [0.2]
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        holm([0.1, 1.5])


# -- report -----------------------------------------------------------------------------------
TASKS = ("sort_weight", "fragile_grasp", "board_wipe")


def _rows():
    rows = []
    for seed in range(2):
        for task in TASKS:
            rows.append(EvalResult("base", "gr00t_n15", task, seed, 12, 50, {"wrong_bin": 30, "drop": 8}))
            rows.append(EvalResult("moss", "gr00t_n15", task, seed, 44, 50, {"drop": 6}))  # clearly better
            rows.append(EvalResult("single_stream", "gr00t_n15", task, seed, 13, 50, {"wrong_bin": 37}))  # same
            rows.append(EvalResult("moss", "gr00t_n15", task, seed, 3, 50, {}, condition="dead: torque masked"))
    return rows


def _parse_table(md: str, first_header: str = "Variant"):
    """First Markdown table starting with ``| first_header`` -> (header, rows); asserts it is well formed."""
    lines = md.splitlines()
    start = next(i for i, l in enumerate(lines) if l.startswith(f"| {first_header} "))
    block = []
    for l in lines[start:]:
        if not l.startswith("|"):
            break
        block.append(l)
    split = [[c.strip() for c in l.strip().strip("|").split(" | ")] for l in block]
    header, sep, body = split[0], split[1], split[2:]
    assert all(re.fullmatch(r"-{3,}:?", c) for c in sep)
    assert all(len(r) == len(header) for r in [sep] + body)
    return header, [dict(zip(header, r)) for r in body]


CELL = re.compile(r"(\d+\.\d) \[(\d+\.\d), (\d+\.\d)\]( [↑↓])?")


def test_markdown_table_marks_only_real_differences():
    s = summarise(_rows(), reference="base")
    md = markdown(s, "Sim suite")
    header, body = _parse_table(md)
    assert header == ["Variant", "Condition", *TASKS, AVERAGE]
    by = {(r["Variant"], r["Condition"]): r for r in body}
    assert set(by) == {("base (ref)", "—"), ("moss", "—"), ("single_stream", "—"), ("moss", "dead: torque masked")}
    for (variant, cond), row in by.items():
        for col in (*TASKS, AVERAGE):
            m = CELL.fullmatch(row[col])
            assert m, row[col]
            rate, lo, hi = (float(g) for g in m.groups()[:3])
            assert lo <= rate <= hi
            mark = (m.group(4) or "").strip()
            expected = {"moss": UP, "base (ref)": "", "single_stream": ""}[variant] if cond == "—" else DOWN
            assert mark == expected, (variant, cond, col, row[col])
    assert by[("moss", "—")]["sort_weight"] == "88.0 [80.2, 93.0] ↑"  # 88 / 100 episodes, Wilson
    assert "Holm" in md and "Fisher" in md and "100 episodes" in md and "2 training seed(s)" in md
    _, fails = _parse_table(md.split("### Failure reasons")[1])  # also a well-formed table
    base = next(r for r in fails if r["Variant"] == "base")
    assert (base["wrong_bin"], base["drop"], base["unlabelled"]) == ("60.0", "16.0", "0.0")


def test_holm_correction_removes_a_marginal_difference():
    """One task of ten with raw p < 0.05: significant alone, not after correcting for 11 comparisons."""
    rows = [EvalResult("base", "pi0", f"t{i}", 0, 20, 50) for i in range(10)]
    rows += [EvalResult("moss", "pi0", f"t{i}", 0, 32 if i == 3 else 20, 50) for i in range(10)]
    cell = summarise(rows, "base").cells[("moss", "pi0", "")]["t3"]
    assert cell.p_value < 0.05 and cell.p_holm >= 0.05 and not cell.significant
    alone = summarise([r for r in rows if r.task == "t3"], "base").cells[("moss", "pi0", "")]["t3"]
    assert alone.significant and alone.direction == 1


def test_json_round_trips(tmp_path):
    rows = _rows()
    path = save_results(tmp_path / "results.json", rows, meta={"suite": "sim", "commit": "abc"})
    back, meta = load_results(path)
    assert back == rows and meta == {"suite": "sim", "commit": "abc"}
    paths = write_report(back, tmp_path / "report", reference="base", title="Sim")
    summary = json.loads(paths["summary"].read_text())
    assert summary == json.loads(json.dumps(summary_dict(summarise(rows, "base"))))
    moss = next(r for r in summary["rows"] if r["label"] == "moss")
    assert moss["columns"]["sort_weight"]["successes"] == 88 and moss["columns"]["sort_weight"]["significant"]
    assert moss["columns"][AVERAGE]["episodes"] == 300 and moss["reference"]["variant"] == "base"
    assert moss["columns"]["sort_weight"]["seed_std"] == 0.0 and moss["columns"]["sort_weight"]["n_seeds"] == 2
    dead = next(r for r in summary["rows"] if r["condition"])
    assert dead["reference"] == {"variant": "base", "expert": "gr00t_n15", "condition": ""}
    assert "success.png" in paths["markdown"].read_text()


def test_pngs_are_valid_images(tmp_path):
    paths = write_report(_rows(), tmp_path, reference="base")
    trace = plot_traces(tmp_path / "trace.png", measured=(np.arange(40), np.sin(np.arange(40) / 5)),
                        predictions=[(np.arange(t + 1, t + 9), np.sin(np.arange(t + 1, t + 9) / 5) + 0.1) for t in (0, 8, 16)],
                        attention_z={"torque": (np.array([0, 8, 16]), np.array([-1.2, 0.0, 1.2]))},
                        label="pad0 |F|", units="N", title="fragile grasp")
    for p in (paths["plot"], trace):
        with Image.open(p) as im:
            im.verify()
        with Image.open(p) as im:
            assert im.format == "PNG" and im.size[0] > 300 and im.size[1] > 200
            px = np.asarray(im.convert("L"))
            assert px.std() > 5  # something was drawn
    with pytest.raises(ValueError, match="prediction 0"):
        plot_traces(tmp_path / "bad.png", (np.arange(3), np.zeros(3)), [(np.arange(2), np.zeros(3))])


def test_bad_results_name_the_problem(tmp_path):
    with pytest.raises(ValueError, match=r"reference variant 'vla' not in results; variants: base, moss"):
        summarise(_rows(), reference="vla")
    with pytest.raises(ValueError, match="duplicate result .*seed 0"):
        summarise(_rows() + [EvalResult("base", "gr00t_n15", "board_wipe", 0, 1, 50)])
    with pytest.raises(ValueError, match="0 <= successes <= episodes.*51/50"):
        EvalResult("base", "pi0", "t", 0, 51, 50)
    with pytest.raises(ValueError, match="12 failures by reason but only 10"):
        EvalResult("base", "pi0", "t", 0, 40, 50, {"drop": 12})
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "moss.results/1", "rows": [{"variant": "a", "expert": "pi0", "task": "t",
                                                                    "seed": 0, "successes": 1, "episode": 2}]}))
    with pytest.raises(ValueError, match=r"row 0: missing keys \['episodes'\], unknown keys \['episode'\]"):
        load_results(bad)
    bad.write_text(json.dumps({"format": "csv", "rows": []}))
    with pytest.raises(ValueError, match="expected 'moss.results/1'"):
        load_results(bad)


def test_bars_at_zero_and_full_success_plot(tmp_path):
    """k = 0 and k = n: the Wilson bound equals the rate up to rounding; the plot must not fail."""

    rows = [EvalResult("base", "gr00t_n15", t, 0, k, 50) for t, k in (("A", 0), ("B", 50), ("C", 3))]
    rows += [EvalResult("moss", "gr00t_n15", t, s, k, 50) for t, k in (("A", 0), ("B", 50), ("C", 49)) for s in (0, 1)]
    paths = write_report(rows, tmp_path, reference="base")
    assert paths["plot"].read_bytes()[:4] == b"\x89PNG"


def test_decision_table_when_the_reference_row_reached_no_decision():
    """A base that never placed the block (all timeouts) has nothing to test against: no p, no error."""
    from moss_plugins.sim.experiment.tables import decision_table

    rows = [EvalResult("base", "g", "SortByWeight", 0, 0, 10, {"timeout": 10}),
            EvalResult("moss", "g", "SortByWeight", 0, 3, 10, {"wrong_side": 1, "timeout": 6})]
    md = decision_table(rows, {"task": "SortByWeight", "wrong": "wrong_side", "reference": ["base"]})
    assert "| base | — | 0 / 0 |" in md and "| moss | — | 3 / 4 | 75.0" in md
    assert "Holm-corrected over 0 rows" in md


def test_failure_kinds_split_execution_from_the_hidden_decision():
    """timeout is execution on every task, wrong_side the decision on SortByWeight, broken/dropped on
    FragileGrasp; an unlabelled failure counts as execution; a base row over the limit is flagged."""
    rows = [EvalResult("base", "gr00t_n15", "SortByWeight", 0, 5, 10, {"timeout": 2, "wrong_side": 3}),
            EvalResult("base", "gr00t_n15", "SortByWeight", 1, 6, 10, {"wrong_side": 4}),
            EvalResult("base", "gr00t_n15", "FragileGrasp", 0, 4, 10, {"broken": 3, "dropped": 2}),  # 1 unlabelled
            EvalResult("moss", "gr00t_n15", "SortByWeight", 0, 5, 10, {"timeout": 5})]
    table = failure_kind_table(rows, base_rows=("base",))
    lines = {line.split(" | ")[0].lstrip("| "): line for line in table.splitlines() if line.startswith("| ")}
    # base: FragileGrasp 1 exec / 5 decision of 10; SortByWeight 2 / 7 of 20; pooled 3 / 12 of 30
    assert lines["base"] == "| base | — | 10 / 50 | 10 / 35 | 10 / 40 |"
    assert "(!)" not in lines["base"]  # 10 % of its episodes: within 15 %
    assert failure_kind_table(rows, limit=0.05, base_rows=("base",)).count("(!) |") == 3  # every base cell is over 5 %
    assert failure_kind_table(rows, limit=0.05).count("(!) |") == 0  # no row named as a base
    assert lines["moss"] == "| moss | — | — | 50 / 0 | 50 / 0 |"  # not a base row: never flagged
