"""Experiment report: evaluation results -> Markdown tables like the paper's, a JSON summary, PNG plots.

Input is a list of ``EvalResult`` rows (one per variant x expert x task x training seed x eval
condition), stored as JSON by ``save_results`` / ``load_results``:

    {"format": "moss.results/1", "meta": {...},
     "rows": [{"variant": "moss", "expert": "gr00t_n15", "task": "sort_weight", "seed": 0,
               "successes": 41, "episodes": 50, "failures": {"wrong_bin": 7, "drop": 2},
               "condition": ""}, ...]}

A table row is one (variant, expert, condition); a column is a task, plus "Average" when there are
several tasks (counts pooled over the tasks, i.e. the mean of task rates when every task has the
same number of episodes; shown only for rows evaluated on every task).
A cell is the rate pooled over seeds in percent with its Wilson 95% interval, "62.0 [48.2, 74.1]",
marked ↑ / ↓ where it differs from the reference row (Fisher exact, Holm-corrected over every
comparison in the table, adjusted p < alpha).

    python -m moss_plugins.sim.experiment.report results.json --reference base --out reports/sim
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from moss_plugins.sim.experiment.stats import Pooled, fisher_exact, holm, pool_seeds

FORMAT = "moss.results/1"
AVERAGE = "Average"
UP, DOWN = "↑", "↓"


# -- results ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class EvalResult:
    """Evaluation of one trained model (variant, expert, training seed) on one task.

    failures:  failure reason -> episode count (need not cover every failed episode).
    condition: evaluation condition, "" for the normal one, e.g. "dead: torque masked".
    """

    variant: str
    expert: str
    task: str
    seed: int
    successes: int
    episodes: int
    failures: Mapping[str, int] = field(default_factory=dict)
    condition: str = ""

    def __post_init__(self) -> None:
        where = f"result ({self.variant}, {self.expert}, {self.task}, seed {self.seed})"
        if self.episodes <= 0 or not 0 <= self.successes <= self.episodes:
            raise ValueError(f"{where}: need 0 <= successes <= episodes, episodes > 0; got {self.successes}/{self.episodes}")
        if any(v < 0 for v in self.failures.values()):
            raise ValueError(f"{where}: negative failure count in {dict(self.failures)}")
        if sum(self.failures.values()) > self.episodes - self.successes:
            raise ValueError(f"{where}: {sum(self.failures.values())} failures by reason but only "
                             f"{self.episodes - self.successes} failed episodes")

    @property
    def key(self) -> tuple[str, str, str]:
        return (self.variant, self.expert, self.condition)


_FIELDS = {f for f in EvalResult.__dataclass_fields__}
_REQUIRED = {"variant", "expert", "task", "seed", "successes", "episodes"}


def result_from_dict(d: Mapping[str, Any], where: str = "row") -> EvalResult:
    missing, unknown = _REQUIRED - set(d), set(d) - _FIELDS
    if missing or unknown:
        raise ValueError(f"{where}: missing keys {sorted(missing)}, unknown keys {sorted(unknown)}; "
                         f"allowed: {sorted(_FIELDS)}")
    return EvalResult(variant=str(d["variant"]), expert=str(d["expert"]), task=str(d["task"]),
                      seed=int(d["seed"]), successes=int(d["successes"]), episodes=int(d["episodes"]),
                      failures={str(k): int(v) for k, v in dict(d.get("failures", {})).items()},
                      condition=str(d.get("condition", "")))


def save_results(path: str | Path, rows: Iterable[EvalResult], meta: Mapping[str, Any] | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"format": FORMAT, "meta": dict(meta or {}),
           "rows": [{**asdict(r), "failures": dict(r.failures)} for r in rows]}
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1, ensure_ascii=False))
    tmp.replace(path)
    return path


def load_results(path: str | Path) -> tuple[list[EvalResult], dict[str, Any]]:
    """-> (rows, meta)."""
    doc = json.loads(Path(path).read_text())
    if doc.get("format") != FORMAT:
        raise ValueError(f"{path}: format {doc.get('format')!r}, expected {FORMAT!r}")
    rows = [result_from_dict(r, f"{path} row {i}") for i, r in enumerate(doc["rows"])]
    return rows, dict(doc.get("meta", {}))


# -- summary ----------------------------------------------------------------------------------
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


# -- Markdown ---------------------------------------------------------------------------------
def _md(s: str) -> str:
    return str(s).replace("|", "\\|")


def _table(header: list[str], rows: list[list[str]], right_from: int) -> str:
    align = ["---" if i < right_from else "---:" for i in range(len(header))]
    lines = ["| " + " | ".join(_md(h) for h in header) + " |", "| " + " | ".join(align) + " |"]
    lines += ["| " + " | ".join(_md(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _id_columns(summary: Summary) -> tuple[bool, bool]:
    return len({k[1] for k in summary.rows}) > 1, any(k[2] for k in summary.rows)


def success_table(summary: Summary) -> str:
    show_expert, show_condition = _id_columns(summary)
    header = ["Variant"] + (["Expert"] if show_expert else []) + (["Condition"] if show_condition else [])
    n_id = len(header)
    header += summary.columns
    body = []
    for key in summary.rows:
        is_ref = summary.reference is not None and key[0] == summary.reference and key not in summary.references
        row = [key[0] + (" (ref)" if is_ref else "")]
        row += [key[1]] if show_expert else []
        row += [key[2] or "—"] if show_condition else []
        row += [summary.cells[key][c].text() if c in summary.cells[key] else "—" for c in summary.columns]
        body.append(row)
    return _table(header, body, n_id)


def failure_table(summary: Summary) -> str:
    """Failure reasons as percent of all episodes of the row (tasks and seeds pooled)."""
    reasons = sorted({r for f in summary.failures.values() for r in f}, key=lambda r: (r == "unlabelled", r))
    if not reasons:
        return ""
    show_expert, show_condition = _id_columns(summary)
    header = ["Variant"] + (["Expert"] if show_expert else []) + (["Condition"] if show_condition else [])
    n_id = len(header)
    body = []
    for key in summary.rows:
        row = [key[0]] + ([key[1]] if show_expert else []) + ([key[2] or "—"] if show_condition else [])
        n = summary.episodes[key]
        row += [f"{100 * summary.failures[key].get(r, 0) / n:.1f}" for r in reasons]
        body.append(row)
    return _table(header + reasons, body, n_id)


def legend(summary: Summary) -> str:
    ns = {c.pooled.episodes for k in summary.rows for t, c in summary.cells[k].items() if t != AVERAGE}
    seeds = {c.pooled.n_seeds for k in summary.rows for c in summary.cells[k].values()}
    n_txt = f"{ns.pop()} episodes" if len(ns) == 1 else "a varying number of episodes (see summary.json)"
    s_txt = f"{seeds.pop()} training seed(s)" if len(seeds) == 1 else "a varying number of training seeds"
    conf = f"{100 * summary.confidence:g}%"
    text = (f"Success rate in percent over {n_txt} per cell, pooled over {s_txt}, with the Wilson {conf} "
            f"interval in brackets. {AVERAGE}: successes and episodes pooled over the tasks.")
    if summary.reference is not None:
        text += (f" {UP} / {DOWN}: higher / lower than the reference row `{summary.reference}` (same expert, same "
                 f"condition if it was evaluated there, else the normal condition) by a two-sided Fisher exact "
                 f"test, Holm-Bonferroni corrected over the {summary.n_comparisons} comparisons in this table, "
                 f"adjusted p < {summary.alpha:g}.")
    return text


def markdown(summary: Summary, title: str = "Results") -> str:
    parts = [f"## {title}", "", success_table(summary), "", legend(summary)]
    ft = failure_table(summary)
    if ft:
        parts += ["", "### Failure reasons (% of episodes)", "", ft]
    return "\n".join(parts) + "\n"


# -- JSON summary -----------------------------------------------------------------------------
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


# -- plots ------------------------------------------------------------------------------------
def _figure(w: float, h: float):
    """A matplotlib Figure on the Agg canvas (no pyplot, no display)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=120)
    FigureCanvasAgg(fig)
    return fig


def plot_success_bars(summary: Summary, path: str | Path, title: str = "") -> Path:
    """Grouped bars: x = tasks (+ average), one bar per table row, Wilson interval error bars."""
    cols = summary.columns
    n_rows = len(summary.rows)
    fig = _figure(max(6.0, 1.2 * len(cols) * max(1, n_rows) / 2.5), 4.0)
    ax = fig.add_subplot()
    width = 0.8 / n_rows
    x = np.arange(len(cols))
    for i, key in enumerate(summary.rows):
        rate = np.array([summary.cells[key][c].pooled.rate if c in summary.cells[key] else np.nan for c in cols])
        lo = np.array([summary.cells[key][c].interval[0] if c in summary.cells[key] else np.nan for c in cols])
        hi = np.array([summary.cells[key][c].interval[1] if c in summary.cells[key] else np.nan for c in cols])
        label = row_label(key) + (f" / {key[1]}" if len({k[1] for k in summary.rows}) > 1 else "")
        pos = x - 0.4 + width * (i + 0.5)
        ax.bar(pos, 100 * rate, width, label=label,
               # clipped: at k = 0 (or n) the Wilson bound and the rate differ by float rounding
               yerr=100 * np.clip(np.nan_to_num(np.stack([rate - lo, hi - rate])), 0.0, None), capsize=2)
        for p, c in zip(pos, cols):
            cell = summary.cells[key].get(c)
            if cell is not None and cell.significant:
                ax.text(p, 100 * cell.interval[1] + 1.5, UP if cell.direction > 0 else DOWN, ha="center", fontsize=8)
    ax.set_xticks(x, cols, rotation=15 if len(cols) > 4 else 0)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 125)
    ax.set_yticks(range(0, 101, 20))
    ax.set_title(title or f"Success per task ({100 * summary.confidence:g}% Wilson intervals)")
    ax.legend(fontsize=8, ncols=min(n_rows, 4), loc="upper center")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def plot_traces(path: str | Path, measured: tuple[Any, Any], predictions: Sequence[tuple[Any, Any]] = (),
                attention_z: Mapping[str, tuple[Any, Any]] | None = None, label: str = "signal",
                units: str = "", title: str = "") -> Path:
    """The paper's two insight panels from arrays, on one step axis.

    measured:    (steps [T], values [T]) of one channel (or a summary such as a pad norm).
    predictions: (steps [H], values [H]) per re-plan: the stream's predicted m_{t+1..t+H}
                 (H = horizon), e.g. from moss_core.viz.read_series.
    attention_z: {member: (plan steps [P], z [P])} the action tokens' standardised attention mass.
    """
    panels = 2 if attention_z else 1
    fig = _figure(8.0, 2.8 * panels)
    axes = fig.subplots(panels, 1, sharex=True, squeeze=False)[:, 0]
    ax = axes[0]
    ms, mv = (np.asarray(a, dtype=np.float64).reshape(-1) for a in measured)
    if ms.shape != mv.shape:
        raise ValueError(f"measured steps {ms.shape} and values {mv.shape} differ in length")
    ax.plot(ms, mv, color="black", lw=1.5, label=f"measured {label}")
    for i, (ps, pv) in enumerate(predictions):
        ps, pv = np.asarray(ps, dtype=np.float64).reshape(-1), np.asarray(pv, dtype=np.float64).reshape(-1)
        if ps.shape != pv.shape:
            raise ValueError(f"prediction {i}: steps {ps.shape} and values {pv.shape} differ in length")
        ax.plot(ps, pv, color="tab:orange", lw=1.0, alpha=0.8, label="predicted (per re-plan)" if i == 0 else None)
        ax.plot(ps[:1], pv[:1], "o", color="tab:orange", ms=3)
    ax.set_ylabel(f"{label} ({units})" if units else label)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    if attention_z:
        az = axes[1]
        for member, (s, z) in attention_z.items():
            az.plot(np.asarray(s).reshape(-1), np.asarray(z).reshape(-1), marker=".", lw=1.2, label=member)
        az.axhline(0, color="grey", lw=0.8)
        az.set_ylabel("attention mass (z)")
        az.legend(fontsize=8)
        az.grid(alpha=0.3)
    axes[-1].set_xlabel("step")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


# -- everything at once -----------------------------------------------------------------------
def write_report(rows: Sequence[EvalResult], out_dir: str | Path, reference: str | None = None,
                 title: str = "Results", alpha: float = 0.05) -> dict[str, Path]:
    """Write report.md, summary.json and success.png into out_dir; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarise(rows, reference, alpha)
    paths = {"markdown": out / "report.md", "summary": out / "summary.json", "plot": out / "success.png"}
    paths["markdown"].write_text(markdown(summary, title) + f"\n![success per task]({paths['plot'].name})\n")
    paths["summary"].write_text(json.dumps(summary_dict(summary), indent=1, ensure_ascii=False))
    plot_success_bars(summary, paths["plot"], title)
    return paths


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m moss_plugins.sim.experiment.report", description=__doc__.split("\n")[0])
    ap.add_argument("results", type=Path, help="results JSON (moss.results/1)")
    ap.add_argument("--reference", default=None, help="variant every other row is tested against")
    ap.add_argument("--out", type=Path, default=Path("report"), help="output folder")
    ap.add_argument("--title", default="Results")
    ap.add_argument("--alpha", type=float, default=0.05)
    a = ap.parse_args(argv)
    rows, _ = load_results(a.results)
    paths = write_report(rows, a.out, a.reference, a.title, a.alpha)
    print(paths["markdown"].read_text())
    for k, p in paths.items():
        print(f"{k}: {p}")


if __name__ == "__main__":
    main()
