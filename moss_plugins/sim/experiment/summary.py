"""Statistics of a results table: seeds pooled per (row, task), the task average, and every row
compared with a reference row.

A table row is one (variant, expert, condition); a column is a task, plus "Average" when there are
several tasks (counts pooled over the tasks, i.e. the mean of task rates when every task has the
same number of episodes; shown only for rows evaluated on every task).
A cell is the rate pooled over seeds with its Wilson 95% interval, marked better / worse where it
differs from the reference row (Fisher exact, Holm-corrected over every comparison in the table,
adjusted p < alpha).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from moss_plugins.sim.experiment.results import EvalResult
from moss_plugins.sim.experiment.stats import Pooled, fisher_exact, holm, pool_seeds

AVERAGE = "Average"
UP, DOWN = "↑", "↓"


@dataclass
class Cell:
    pooled: Pooled
    interval: tuple[float, float]
    p_value: float | None = None  # Fisher vs the reference row; None for the reference / no reference
    p_holm: float | None = None
    significant: bool = False
    direction: int = 0  # +1 better than the reference, -1 worse

    def text(self) -> str:
        lo, hi = self.interval
        mark = (" " + (UP if self.direction > 0 else DOWN)) if self.significant else ""
        return f"{100 * self.pooled.rate:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]{mark}"


@dataclass
class Summary:
    tasks: list[str]
    rows: list[tuple[str, str, str]]  # (variant, expert, condition) in first-appearance order
    cells: dict[tuple[str, str, str], dict[str, Cell]]  # row -> column (task or AVERAGE) -> cell
    failures: dict[tuple[str, str, str], dict[str, int]]
    episodes: dict[tuple[str, str, str], int]
    reference: str | None
    references: dict[tuple[str, str, str], tuple[str, str, str]]  # compared row -> its reference row
    alpha: float
    confidence: float
    n_comparisons: int

    @property
    def columns(self) -> list[str]:
        return self.tasks + ([AVERAGE] if len(self.tasks) > 1 else [])


def row_label(key: tuple[str, str, str]) -> str:
    variant, _, condition = key
    return f"{variant} ({condition})" if condition else variant


def _find_reference(key, keys, reference):
    """Reference row for ``key``: same expert and condition if present, else same expert, normal condition."""
    _, expert, condition = key
    for cand in ((reference, expert, condition), (reference, expert, "")):
        if cand in keys and cand != key:
            return cand
    return None


def summarise(rows: Sequence[EvalResult], reference: str | None = None, alpha: float = 0.05,
              confidence: float = 0.95) -> Summary:
    """Pool seeds per (row, task), add the task average, compare every row with ``reference``."""
    if not rows:
        raise ValueError("summarise: no results")
    tasks = list(dict.fromkeys(r.task for r in rows))
    keys = list(dict.fromkeys(r.key for r in rows))
    if reference is not None and reference not in {k[0] for k in keys}:
        raise ValueError(f"reference variant '{reference}' not in results; variants: "
                         f"{', '.join(dict.fromkeys(k[0] for k in keys))}")
    seen: dict[tuple, set] = {}
    for r in rows:
        s = seen.setdefault((r.key, r.task), set())
        if r.seed in s:
            raise ValueError(f"duplicate result for {row_label(r.key)} / {r.expert} / {r.task} / seed {r.seed}")
        s.add(r.seed)

    cells: dict[tuple, dict[str, Cell]] = {}
    failures: dict[tuple, dict[str, int]] = {}
    episodes: dict[tuple, int] = {}
    for key in keys:
        mine = [r for r in rows if r.key == key]
        cells[key] = {}
        for task in tasks:
            per_seed = [(r.successes, r.episodes) for r in mine if r.task == task]
            if per_seed:
                p = pool_seeds(per_seed)
                cells[key][task] = Cell(p, p.interval(confidence))
        if len(tasks) > 1 and len(cells[key]) == len(tasks):  # average only over a complete row
            k = sum(c.pooled.successes for c in cells[key].values())
            n = sum(c.pooled.episodes for c in cells[key].values())
            seeds = sorted({r.seed for r in mine})
            per_seed = [(sum(r.successes for r in mine if r.seed == s), sum(r.episodes for r in mine if r.seed == s))
                        for s in seeds]
            avg = Pooled(k, n, len(seeds), pool_seeds(per_seed).seed_mean, pool_seeds(per_seed).seed_std)
            cells[key][AVERAGE] = Cell(avg, avg.interval(confidence))
        failures[key] = {}
        for r in mine:
            for reason, c in r.failures.items():
                failures[key][reason] = failures[key].get(reason, 0) + c
            unlabelled = r.episodes - r.successes - sum(r.failures.values())
            if unlabelled:
                failures[key]["unlabelled"] = failures[key].get("unlabelled", 0) + unlabelled
        episodes[key] = sum(r.episodes for r in mine)

    references: dict[tuple, tuple] = {}
    family: list[Cell] = []
    if reference is not None:
        for key in keys:
            if key[0] == reference and key[2] == "":
                continue
            ref = _find_reference(key, keys, reference)
            if ref is None:
                continue
            references[key] = ref
            for col, cell in cells[key].items():
                rc = cells[ref].get(col)
                if rc is None:
                    continue
                a, b = cell.pooled, rc.pooled
                cell.p_value = fisher_exact(a.successes, a.episodes, b.successes, b.episodes)
                cell.direction = int(np.sign(a.rate - b.rate))
                family.append(cell)
    if family:
        adjusted, reject = holm([c.p_value for c in family], alpha)
        for c, p, rj in zip(family, adjusted, reject):
            c.p_holm, c.significant = float(p), bool(rj) and c.direction != 0
    return Summary(tasks, keys, cells, failures, episodes, reference, references, alpha, confidence, len(family))


def summary_dict(summary: Summary) -> dict[str, Any]:
    out_rows = []
    for key in summary.rows:
        cols = {}
        for col, c in summary.cells[key].items():
            cols[col] = {"successes": c.pooled.successes, "episodes": c.pooled.episodes, "rate": c.pooled.rate,
                         "interval": list(c.interval), "n_seeds": c.pooled.n_seeds,
                         "seed_mean": c.pooled.seed_mean, "seed_std": c.pooled.seed_std,
                         "p_value": c.p_value, "p_holm": c.p_holm, "significant": c.significant,
                         "direction": c.direction}
        ref = summary.references.get(key)
        out_rows.append({"variant": key[0], "expert": key[1], "condition": key[2], "label": row_label(key),
                         "reference": None if ref is None else {"variant": ref[0], "expert": ref[1], "condition": ref[2]},
                         "columns": cols, "failures": summary.failures[key], "episodes": summary.episodes[key]})
    return {"format": "moss.summary/1", "tasks": summary.tasks, "reference": summary.reference,
            "alpha": summary.alpha, "confidence": summary.confidence, "n_comparisons": summary.n_comparisons,
            "rows": out_rows}
