"""The report files: one table folder (report.md, summary.json, success.png) from results rows,
and an experiment's OUT/results.md stitching its tables, decision tables and episode figures."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from moss_core.io import atomic_write_text
from moss_plugins.sim.experiment.plots import plot_success_bars, recording_figure
from moss_plugins.sim.experiment.results import EvalResult, save_results
from moss_plugins.sim.experiment.summary import summarise, summary_dict
from moss_plugins.sim.experiment.tables import decision_table, failure_kind_table, markdown

if TYPE_CHECKING:
    from moss_plugins.sim.experiment.runner import Experiment


def write_report(rows: Sequence[EvalResult], out_dir: str | Path, reference: str | None = None,
                 title: str = "Results", alpha: float = 0.05) -> dict[str, Path]:
    """Write report.md, summary.json and success.png into out_dir; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarise(rows, reference, alpha)
    paths = {"markdown": out / "report.md", "summary": out / "summary.json", "plot": out / "success.png"}
    atomic_write_text(paths["markdown"], markdown(summary, title) + f"\n![success per task]({paths['plot'].name})\n")
    atomic_write_text(paths["summary"], json.dumps(summary_dict(summary), indent=1, ensure_ascii=False))
    plot_success_bars(summary, paths["plot"], title)
    return paths


def collect_results(exp: "Experiment") -> list[EvalResult]:
    """Every results/<row>__s<seed>__<task>.json as EvalResult rows."""
    experts = {v.name: v.expert for v in exp.variants}
    rows = []
    for f in sorted((exp.out / "results").glob("*.json")):
        row, seed, task = f.stem.split("__")
        variant, _, cond = row.partition("@")
        if variant not in experts:
            continue
        r = json.loads(f.read_text())
        rows.append(EvalResult(variant=variant, expert=experts[variant], task=task, seed=int(seed[1:]),
                               successes=int(r["successes"]), episodes=int(r["episodes"]),
                               failures=dict(r.get("failures", {})), condition=cond.replace("-", ":", 1)))
    return rows


def write_experiment_report(exp: "Experiment", timings: dict[str, float]) -> Path:
    """One Markdown report per [[tables]] entry, stitched into OUT/results.md (+ JSON, PNGs)."""
    from moss_plugins.sim.experiment.curves import probe_table, stream_probes, validation_section
    from moss_plugins.sim.experiment.runner import read_budget

    rows = collect_results(exp)
    budget = read_budget(exp)
    curves_md, curves = validation_section(exp, budget, exp.out / "plots")
    probes = stream_probes(exp)
    save_results(exp.out / "results.json", rows, {"experiment": exp.config.get("name", ""), "timings_s": timings,
                                                  "budget": curves.get("steps"), "overtake": curves.get("overtake"),
                                                  "streams": probes})
    parts = [f"# {exp.config.get('name', 'experiment')}: results\n"]
    for i, table in enumerate(exp.config.get("tables", [])):
        wanted = [(r.partition("@")[0], r.partition("@")[2]) for r in table["rows"]]
        subset = [r for r in rows if (r.variant, r.condition) in wanted]
        if not subset:
            continue
        order = {key: k for k, key in enumerate(wanted)}
        subset.sort(key=lambda r: (order[(r.variant, r.condition)], r.task, r.seed))
        folder = exp.out / "tables" / f"{i}_{''.join(c if c.isalnum() else '_' for c in table['title'].lower())[:40]}"
        paths = write_report(subset, folder, table.get("reference"), table["title"])
        body = paths["markdown"].read_text().replace(f"]({paths['plot'].name})", f"]({paths['plot'].relative_to(exp.out)})")
        parts.append(body)
    parts.append(failure_kind_table(rows, base_rows=tuple(v.name for v in exp.variants if v.variant == "base")))
    for decision in exp.config.get("decisions", []):
        parts.append(decision_table(rows, decision))
    parts += [p for p in (curves_md, probe_table(probes)) if p]
    figures = [recording_figure(rrd, exp.out / "figures") for rrd in sorted((exp.out / "recordings").glob("*.rrd"))]
    if figures:
        parts.append("## Inside one episode (rerun recordings)\n\nMeasured signal against each re-plan's predicted "
                     "future window, and the action tokens' attention mass on each stream (z-scored over the "
                     "episode).\n\n" + "".join(f"![{f.stem}]({f.relative_to(exp.out)})\n" for f in figures))
    parts.append("## Wall time per phase\n\n| phase | minutes |\n|---|---|\n"
                 + "".join(f"| {k} | {v / 60:.1f} |\n" for k, v in timings.items()))
    report = exp.out / "results.md"
    atomic_write_text(report, "\n".join(parts))
    return report
