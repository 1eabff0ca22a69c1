"""Per-channel distribution of |reading| for every sensor over scripted-expert episodes.

    python benchmarks/sensor_distributions.py measure --episodes 5 --out docs/figures/sensors_after.json
    python benchmarks/sensor_distributions.py report docs/figures/sensors_before.json docs/figures/sensors_after.json \
        --png docs/figures/sensor_distributions.png

``measure`` runs the privileged expert of every task (SortByWeight, FragileGrasp, BoardWipe) on seeds
``--seed .. --seed + episodes - 1`` with every sensor of ``robosuite_panda`` and writes, per modality
and channel, p50 / p99 / max of |x| pooled over all frames of all tasks (and per task), plus the share
of frames in which any unit of a modality sits at its saturation (``ModalitySpec.range``).
``report`` prints a markdown table (before / after side by side) and draws the PNG.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

TASK_NAMES = ("SortByWeight", "FragileGrasp", "BoardWipe")


def _stats(x: np.ndarray) -> dict[str, list[float]]:
    """x [N, d] -> per channel p50 / p99 / max of |x|."""
    a = np.abs(x)
    return {"p50": np.percentile(a, 50, axis=0).tolist(), "p99": np.percentile(a, 99, axis=0).tolist(),
            "max": a.max(axis=0).tolist()}


def measure(episodes: int, seed: int) -> dict:
    from moss_plugins.sim.env import MossSimEnv
    from moss_plugins.sim.demonstrators import run_expert

    per_task: dict[str, dict[str, np.ndarray]] = {}
    meta: dict = {"episodes": episodes, "seed": seed, "modalities": {}, "expert_success": {}}
    for task in TASK_NAMES:
        env = MossSimEnv(task)
        frames: dict[str, list[np.ndarray]] = {m: [] for m in env.specs}
        ok = 0
        def keep(obs, action, frames=frames, specs=env.specs):
            for m, sp in specs.items():
                frames[m].append(obs[sp.key])

        for s in range(seed, seed + episodes):
            ok += bool(run_expert(env, seed=s, on_frame=keep)["success"])
        meta["expert_success"][task] = f"{ok}/{episodes}"
        for m, spec in env.specs.items():
            rng = getattr(spec, "range", None)
            meta["modalities"][m] = {"units": spec.units, "channels": list(spec.channel_names or range(spec.dim)),
                                     "saturation": None if rng is None else float(rng.saturation)}
        per_task[task] = {m: np.stack(v) for m, v in frames.items()}
        env.close()
    out = {"meta": meta, "pooled": {}, "per_task": {}, "saturated_share": {}}
    for m in meta["modalities"]:
        pooled = np.concatenate([per_task[t][m] for t in TASK_NAMES])
        out["pooled"][m] = _stats(pooled)
        out["per_task"][m] = {t: _stats(per_task[t][m]) for t in TASK_NAMES}
        sat = meta["modalities"][m]["saturation"]
        if sat is not None:
            hit = {t: float(np.mean(np.any(np.abs(per_task[t][m]) >= sat * (1 - 1e-6), axis=1))) for t in TASK_NAMES}
            hit["all"] = float(np.mean(np.any(np.abs(pooled) >= sat * (1 - 1e-6), axis=1)))
            out["saturated_share"][m] = hit
        out["meta"].setdefault("frames", {})[m] = len(pooled)
    return out


def table(before: dict, after: dict) -> str:
    lines = ["| modality | channel | units | before p50 | before p99 | before max | after p50 | after p99 | after max |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for m, info in after["meta"]["modalities"].items():
        b, a = before["pooled"].get(m), after["pooled"][m]
        for i, ch in enumerate(info["channels"]):
            cells = [f"{b[k][i]:.3g}" if b else "-" for k in ("p50", "p99", "max")]
            cells += [f"{a[k][i]:.3g}" for k in ("p50", "p99", "max")]
            units = info['units'].replace('|', '\\|')  # a pipe would split the markdown cell
            lines.append(f"| {m} | {ch} | {units} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(before: dict, after: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mods = list(after["meta"]["modalities"])
    fig, axes = plt.subplots(len(mods), 1, figsize=(12, 3.2 * len(mods)))
    for ax, m in zip(np.atleast_1d(axes), mods):
        chans = after["meta"]["modalities"][m]["channels"]
        x = np.arange(len(chans))
        for label, res, dx, colour in (("before", before, -0.2, "tab:red"), ("after", after, 0.2, "tab:blue")):
            if m not in res["pooled"]:
                continue
            s = res["pooled"][m]
            ax.vlines(x + dx, np.maximum(s["p50"], 1e-3), np.maximum(s["max"], 1e-3), colour, alpha=0.5)
            ax.plot(x + dx, np.maximum(s["p50"], 1e-3), "o", color=colour, ms=3, label=f"{label} p50")
            ax.plot(x + dx, np.maximum(s["p99"], 1e-3), "s", color=colour, ms=4, mfc="none", label=f"{label} p99")
            ax.plot(x + dx, np.maximum(s["max"], 1e-3), "^", color=colour, ms=4, label=f"{label} max")
        sat = after["meta"]["modalities"][m]["saturation"]
        if sat is not None:
            ax.axhline(sat, color="k", ls="--", lw=0.8, label="saturation")
        ax.set_yscale("log")
        ax.set_xticks(x, [str(c) for c in chans], rotation=90, fontsize=6)
        ax.set_ylabel(f"|{m}| ({after['meta']['modalities'][m]['units']})")
        ax.grid(alpha=0.3, which="both", axis="y")
    np.atleast_1d(axes)[0].legend(ncol=4, fontsize=7, loc="upper left")
    fig.suptitle(f"expert episodes of {', '.join(TASK_NAMES)}: |reading| per channel, before vs after")
    fig.tight_layout()
    from moss_core.io import atomic_path

    png.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(png) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    pm = sub.add_parser("measure")
    pm.add_argument("--episodes", type=int, default=5)
    pm.add_argument("--seed", type=int, default=0)
    pm.add_argument("--out", type=Path, required=True)
    pr = sub.add_parser("report")
    pr.add_argument("before", type=Path)
    pr.add_argument("after", type=Path)
    pr.add_argument("--png", type=Path)
    args = p.parse_args(argv)
    if args.cmd == "measure":
        from moss_core.io import atomic_write_json

        res = measure(args.episodes, args.seed)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(args.out, res)
        print(json.dumps({"expert_success": res["meta"]["expert_success"], "saturated_share": res["saturated_share"],
                          "max": {m: max(s["max"]) for m, s in res["pooled"].items()}}, indent=1))
    else:
        before, after = json.loads(args.before.read_text()), json.loads(args.after.read_text())
        print(table(before, after))
        for m, share in after["saturated_share"].items():
            print(f"\nframes with any '{m}' channel at saturation: " +
                  ", ".join(f"{t} {v:.2%}" for t, v in share.items()))
        if args.png:
            plot(before, after, args.png)
            print(f"\nwrote {args.png}")


if __name__ == "__main__":
    main()
