"""PNG figures (matplotlib on the Agg canvas, no display): success bars per task, and the paper's
insight panels (measured vs predicted physical signal, attention mass per stream)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from moss_core.io import atomic_path
from moss_core.registry import REGISTRY
from moss_plugins.sim.experiment.summary import DOWN, UP, Summary, row_label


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
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return Path(path)


def plot_validation_curves(curves: Mapping[str, tuple[Sequence[float], Sequence[float]]], path: str | Path,
                           title: str, ylabel: str, marks: Mapping[str, float] | None = None,
                           bands: Mapping[str, tuple[Sequence[float], Sequence[float]]] | None = None) -> Path:
    """Validation loss against step, one line per run (label -> (steps [N], values [N])).

    marks: vertical lines (label -> step), e.g. the chosen budget or an overtake.
    bands: label -> (low [N], high [N]) shaded around that label's line (e.g. min/max over seeds)."""
    fig = _figure(7.0, 3.6)
    ax = fig.add_subplot()
    for label, (steps, values) in curves.items():
        line, = ax.plot(np.asarray(steps, dtype=np.float64), np.asarray(values, dtype=np.float64), marker=".",
                        lw=1.3, label=label)
        if bands and label in bands:
            lo, hi = bands[label]
            ax.fill_between(np.asarray(steps, dtype=np.float64), lo, hi, color=line.get_color(), alpha=0.2)
    for k, (label, step) in enumerate((marks or {}).items()):
        if step is not None:
            ax.axvline(float(step), color=f"C{7 + k % 3}", ls="--", lw=1.0, label=f"{label}: {step:g}")
    ax.set_xlabel("step (from the start of the stage)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return Path(path)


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
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return Path(path)


def recording_figure(rrd: Path, out_dir: Path) -> Path:
    """The paper's two insight panels for one recorded episode: joint-2 torque (or the first
    channel of the first stream) measured vs predicted per re-plan, and attention z-scores."""
    from moss_core.viz.rerun_recording import entities, read_series

    names = entities(rrd)
    streams = sorted({n.split("/")[2] for n in names if n.startswith("/attention_z/")})
    m = "torque" if "torque" in streams else streams[0]
    channel = "joint_2" if m == "torque" else None
    spec = REGISTRY.get("modalities", m)
    channels = list(spec.channel_names or [str(i) for i in range(spec.dim)])
    column = channels.index(channel) if channel in channels else 0  # predictions hold channels in spec order
    pick = f"physical/{m}/measured/{channels[column]}"
    steps, values = read_series(rrd, pick)
    predictions = []
    for plan in sorted(n for n in names if n.startswith(f"/physical/{m}/predicted/plan_")):
        ps, pv = read_series(rrd, plan)
        predictions.append((ps, pv[:, column]))
    attention = {s_: read_series(rrd, f"attention_z/{s_}/mean") for s_ in streams}
    attention = {k: (v[0], v[1][:, 0]) for k, v in attention.items()}
    out_dir.mkdir(parents=True, exist_ok=True)
    return plot_traces(out_dir / f"{rrd.stem}.png", (steps, values[:, 0]), predictions, attention,
                       label=f"{m} {pick.rsplit('/', 1)[-1]}", title=rrd.stem.replace("__", " on "))
