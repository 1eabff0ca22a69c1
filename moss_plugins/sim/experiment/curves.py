"""What the runs' validation curves say, for the experiment's report: the budget the rule
chose, base vs MoSS stage-2 validation L_act (and when MoSS overtakes), and how far the
streams move the expert's action output after each stage beside their read gates.

Reads each run's ``validation.jsonl`` (moss_core.recipe.validation) and OUT/budget.json.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from moss_core.recipe.validation import read_curve
from moss_plugins.sim.experiment.budget import overtake_step, stage_curve

if TYPE_CHECKING:
    from moss_plugins.sim.experiment.runner import Experiment


def _gate_summary(gates: dict[str, list[float]] | None) -> dict[str, float] | None:
    return None if gates is None else {m: float(np.mean(t)) for m, t in gates.items()}


def stream_probes(exp: "Experiment") -> list[dict[str, Any]]:
    """Per fine-tuned run with streams: the action change vs the bare expert and the read
    gates at init, at the end of stage 1 and at the end of training."""
    rows = []
    for v in exp.variants:
        for seed in v.seeds:
            recs = read_curve(exp.out / "runs" / v.run_name(seed))
            if not recs or recs[0].get("action_change") is None:
                continue
            points = {"init": recs[0]}
            stage1 = [r for r in recs if r["stage"] == "stage1"]
            if stage1:
                points["stage1_end"] = stage1[-1]
            points["end"] = recs[-1]
            rows.append({"variant": v.name, "expert": v.expert, "seed": seed,
                         **{k: {"step": r["step"], "action_change": r["action_change"], "read_gates": r["read_gates"],
                                "read_gate_mean": _gate_summary(r["read_gates"])} for k, r in points.items()}})
    return rows


def probe_table(probes: list[dict[str, Any]]) -> str:
    if not probes:
        return ""
    lines = ["## The streams' effect on the action output\n",
             "mean |v_moss - v_bare| / mean |v_bare| on the held-out validation frames (same observation, noisy "
             "actions and tau for both; the bare expert uses the run's own expert weights), with the read gates t "
             "(mean over joint layers; `—`: paper-faithful, no gate) where `silent_start` is on.\n",
             "| Run | Expert | at init | after stage 1 | at the end | gates after stage 1 | gates at the end |",
             "| --- | --- | ---: | ---: | ---: | --- | --- |"]

    def gates(p):
        g = p.get("read_gate_mean") if p else None
        return "—" if not g else ", ".join(f"{m} {t:.3f}" for m, t in g.items())

    for p in probes:
        s1 = p.get("stage1_end")
        lines.append(f"| {p['variant']} s{p['seed']} | {p['expert']} | {p['init']['action_change']:.4f} | "
                     f"{'—' if s1 is None else format(s1['action_change'], '.4f')} | {p['end']['action_change']:.4f} | "
                     f"{gates(s1)} | {gates(p['end'])} |")
    return "\n".join(lines) + "\n"


def stage2_curves(exp: "Experiment", names: list[str]) -> dict[str, dict[str, Any]]:
    """{variant: {"steps", "mean", "low", "high", "seeds"}}: stage-2 validation L_act of the
    named variants' runs, mean and min / max over the training seeds on their shared steps."""
    out = {}
    for v in (v for v in exp.variants if v.name in names):
        curves = [stage_curve(read_curve(exp.out / "runs" / v.run_name(s)), "stage2", "act") for s in v.seeds]
        curves = [c for c in curves if c[0]]
        if not curves:
            continue
        shared = sorted(set.intersection(*(set(c[0]) for c in curves)))
        vals = np.array([[dict(zip(*c))[s] for s in shared] for c in curves])  # [seeds, steps]
        out[v.name] = {"expert": v.expert, "steps": shared, "mean": vals.mean(0).tolist(),
                       "low": vals.min(0).tolist(), "high": vals.max(0).tolist(), "seeds": len(curves)}
    return out


def validation_section(exp: "Experiment", budget: dict[str, Any] | None, figures: Path) -> tuple[str, dict[str, Any]]:
    """The report's budget and validation-curve section and its JSON summary; writes the
    stage-2 figures (base vs MoSS per expert) into ``figures``."""
    from moss_plugins.sim.experiment.plots import plot_validation_curves

    if budget is None:
        return "", {}
    window = int(budget["window"])
    parts = ["## Training budget from validation loss\n",
             f"Rule ({budget['rule']}; window = {window} evaluations, min_improvement = "
             f"{100 * budget['min_improvement']:g} %), applied to the pilot runs' held-out validation curves before any "
             "evaluation: pretraining on the base pilot's L_act, stage 1 on the MoSS pilots' L_phy, stage 2 on every "
             "pilot's L_act (the largest step over the pilots). Every row of an expert trains with these steps.\n",
             "| Expert | pretrain | stage 1 | stage 2 | still improving at the pilot's end |",
             "| --- | ---: | ---: | ---: | --- |"]
    summary: dict[str, Any] = {"steps": {}, "overtake": {}}
    for e, info in budget["experts"].items():
        still = ["pretrain"] if info["pretrain"]["still_improving"] else []
        for n, p in info["pilots"].items():
            still += [f"{n} {st}" for st in ("stage1", "stage2") if p.get(st, {}).get("still_improving")]
        parts.append(f"| {e} | {info['pretrain_steps']} | {info['stage1_steps']} | {info['stage2_steps']} | "
                     f"{', '.join(still) or 'none'} |")
        summary["steps"][e] = {k: info[f"{k}_steps"] for k in ("pretrain", "stage1", "stage2")}
    parts.append("")
    pilots_by_expert = {e: info["pilots"] for e, info in budget["experts"].items()}
    curves = stage2_curves(exp, [n for p in pilots_by_expert.values() for n in p])
    for e, pilots in pilots_by_expert.items():
        mine = {n: c for n, c in curves.items() if c["expert"] == e}
        base = next((n for n in mine if pilots[n]["variant"] == "base"), None)
        if not mine:
            continue
        over = {n: (None if base is None else overtake_step((mine[base]["steps"], mine[base]["mean"]),
                                                            (c["steps"], c["mean"]), window))
                for n, c in mine.items() if n != base}
        summary["overtake"][e] = {"reference": base, "stage2_step": over}
        fig = plot_validation_curves({f"{n} ({c['seeds']} seed{'s' * (c['seeds'] > 1)})": (c["steps"], c["mean"])
                                      for n, c in mine.items()},
                                     figures / f"validation_stage2_{e}.png", f"stage 2 validation L_act, {e}",
                                     "validation L_act", marks={f"{n} overtakes": s for n, s in over.items()},
                                     bands={f"{n} ({c['seeds']} seed{'s' * (c['seeds'] > 1)})": (c["low"], c["high"])
                                            for n, c in mine.items()})
        said = "no base row of this expert to compare with" if base is None else "; ".join(f"`{n}` overtakes `{base}` from stage-2 step {s} on" if s is not None
                         else f"`{n}` never stays below `{base}`" for n, s in over.items())
        pilot_fig = figures / f"budget_{e}.png"
        pilot_md = f"![pilot runs {e}]({pilot_fig.relative_to(exp.out)})\n" if pilot_fig.exists() else ""
        parts.append(f"**{e}**: stage-2 validation L_act, mean over seeds (band: min to max). {said}.\n\n"
                     f"![stage 2 validation {e}]({fig.relative_to(exp.out)})\n{pilot_md}")
    return "\n".join(parts) + "\n", summary
