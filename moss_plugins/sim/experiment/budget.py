"""The training budget, chosen from held-out validation loss before anything is evaluated.

Pilot runs (the config's ``[budget] pilots``: base and headline MoSS on each expert) train with
the validation split every run of the experiment uses and record their curves
(``moss_core.recipe.validation``).  ONE rule turns a curve into a step count:

    S_i  = mean(L_{i-w+1} .. L_i)           trailing mean over w evaluations (w = ``window``)
    stop = the first evaluation step s_i (i >= 1: at least one evaluation interval, never
           0 steps) after which no later evaluation of the pilot improves the smoothed loss
           by more than x (``min_improvement``, relative):
           min(S_{i+1} .. S_N) > (1 - x) * S_i
           (the pilot's last step, flagged ``still_improving``, when even the last
           evaluation improves by more than x)

The look-ahead is the rest of the pilot, not a few evaluations: a curve that rests on a
plateau (during warmup, say) and then falls again is not cut on the plateau.  In the first
quick run a look-ahead of w = 3 evaluations stopped the base fine-tune pilot at 25 steps on
such a plateau, 200 steps before its validation loss fell by a further 25 %.

applied to

    pretrain steps  the expert's base pilot pretraining, validation L_act
    stage 1 steps   the expert's MoSS pilots, stage 1, validation L_phy   (largest over them)
    stage 2 steps   the expert's base and MoSS pilots, stage 2, L_act     (largest over them)

so every row of one expert trains with the same steps, and none is cut before its own
curve flattens.  ``budget.json`` holds the steps, the rule, its parameters and the pilot
curves' summaries; fine-tuning and evaluation refuse to start without it.  Success rates
never enter.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

FORMAT = "moss.budget/1"
RULE = ("first validation step (after the first evaluation interval) after which the trailing mean of the last "
        "`window` evaluations never improves by more than `min_improvement` (relative) for the rest of the pilot; "
        "the pilot's last step if it still does")


def smoothed(values: Sequence[float], window: int) -> np.ndarray:
    """Trailing mean over ``window`` points: S_i = mean(L_{max(0, i-w+1)} .. L_i)  [N]."""
    v = np.asarray(values, dtype=np.float64)
    c = np.concatenate([[0.0], np.cumsum(v)])
    i = np.arange(len(v))
    lo = np.maximum(0, i - window + 1)
    return (c[i + 1] - c[lo]) / (i + 1 - lo)


def stop_step(steps: Sequence[int], losses: Sequence[float], window: int, min_improvement: float) -> tuple[int, bool]:
    """The rule on one curve -> (step, still_improving).  steps [N] ascending, losses [N]."""
    if len(steps) != len(losses) or not len(steps):
        raise ValueError(f"a validation curve needs as many steps as losses (>= 1), got {len(steps)} and {len(losses)}")
    if window < 1 or not 0 <= min_improvement < 1:
        raise ValueError(f"window must be >= 1 and min_improvement in [0, 1), got {window} and {min_improvement}")
    s = smoothed(losses, window)
    for i in range(min(1, len(s) - 1), len(s) - 1):  # at least one evaluation interval: never 0 steps
        if s[i + 1:].min() > (1 - min_improvement) * s[i]:
            return int(steps[i]), False
    return int(steps[-1]), True


def stage_curve(records: Sequence[dict[str, Any]], stage: str, key: str) -> tuple[list[int], list[float]]:
    """(steps counted from the stage's start, values) of ``key`` in one stage of a validation curve.

    A stage's first point is the record that closed the stage before it (or step 0)."""
    mine = [r for r in records if r["stage"] == stage]
    if not mine:
        return [], []
    first = records.index(mine[0])
    start = records[first - 1] if first > 0 else None
    points = ([start] if start is not None else []) + mine
    origin = points[0]["step"]
    return [int(r["step"]) - origin for r in points], [float(r[key]) for r in points]


def overtake_step(base: tuple[Sequence[int], Sequence[float]], moss: tuple[Sequence[int], Sequence[float]],
                  window: int) -> int | None:
    """The first stage-2 step (on the steps both curves share) from which MoSS's smoothed
    validation L_act stays below the base's to the end of the shorter curve; None if never."""
    shared = sorted(set(base[0]) & set(moss[0]))
    if not shared:
        return None
    b = dict(zip(base[0], smoothed(base[1], window)))
    m = dict(zip(moss[0], smoothed(moss[1], window)))
    below = [m[s] < b[s] for s in shared]
    for i, s in enumerate(shared):
        if all(below[i:]):
            return int(s)
    return None


def choose(pretrain: dict[str, Sequence[dict[str, Any]]], pilots: dict[str, dict[str, Any]], window: int,
           min_improvement: float) -> dict[str, Any]:
    """pretrain: {expert: the pilot pretraining's validation records};
    pilots: {name: {"expert", "variant", "curve": the pilot fine-tune's validation records}}
    -> the budget document (steps per expert, each curve and its stop step, overtakes)."""
    out: dict[str, Any] = {}
    for expert, records in pretrain.items():
        steps, act = stage_curve(records, "stage2", "act")
        if not steps:
            raise ValueError(f"budget: expert '{expert}': the pilot pretraining recorded no validation curve")
        stop, more = stop_step(steps, act, window, min_improvement)
        mine = {n: p for n, p in pilots.items() if p["expert"] == expert}
        info: dict[str, Any] = {}
        for name, p in mine.items():
            info[name] = {"variant": p["variant"]}
            for stage, key in (("stage1", "phy"), ("stage2", "act")):
                s, v = stage_curve(p["curve"], stage, key)
                if s:
                    st, mo = stop_step(s, v, window, min_improvement)
                    info[name][stage] = {"steps": st, "still_improving": mo, "curve": [s, v]}
            if "stage2" not in info[name]:
                raise ValueError(f"budget: pilot '{name}' recorded no stage 2 validation curve")
        stage1 = [i["stage1"]["steps"] for i in info.values() if "stage1" in i]
        if not stage1:
            raise ValueError(f"budget: expert '{expert}' has no MoSS pilot with a stage 1 (future prediction)")
        base = next((n for n, i in info.items() if i["variant"] == "base"), None)
        overtakes = {}
        for n, i in info.items():
            if i["variant"] != "base" and base is not None:
                overtakes[n] = overtake_step(tuple(info[base]["stage2"]["curve"]), tuple(i["stage2"]["curve"]), window)
        out[expert] = {"pretrain_steps": stop, "stage1_steps": max(stage1),
                       "stage2_steps": max(i["stage2"]["steps"] for i in info.values()),
                       "pretrain": {"steps": stop, "still_improving": more, "curve": [steps, act]},
                       "pilots": info, "overtake": {"reference": base, "stage2_step": overtakes}}
    return {"format": FORMAT, "rule": RULE, "window": window, "min_improvement": min_improvement, "experts": out}
