"""Held-out validation of a training run: episodes split off the training data, the loss
terms on them at fixed noise, and how far the streams move the expert's action output.

Split (``validation_episodes`` = fraction f > 0): per task, round(f * E_task) episodes (at
least one, never all) are held out, picked by a permutation seeded with a constant, so the
split depends on the dataset only, never on the training seed: every row and every seed of
an experiment validates on the same episodes and trains on the same others.

Validation set: up to ``validation_frames`` frames spread evenly over the held-out episodes,
every sensor present (no modality dropout), in chunks of ``batch_size``.  Chunk c draws its
flow noise (eps, tau) from a generator seeded with (VALIDATION_SEED, c), so two evaluations of
the same weights give the same numbers and a resumed run records the curve of an
uninterrupted one.

Recorded per evaluation (``validation.jsonl`` in the run folder, one JSON object a line):

    act, phy, phy/<m>   L_act, L_phy and its terms on the held-out frames
    action_change       mean |v_moss - v_bare| / mean |v_bare|: the action velocity of the
                        model against the bare expert's on the same weights, observation,
                        noisy actions A_t^tau and tau (None without streams)
    read_gates          {m: [t_l per joint layer]} with ``silent_start`` (t = 0 closed)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from moss_core.data.lerobot import LeRobotDataset

VALIDATION = "validation.jsonl"
VALIDATION_SEED = 0x7A11D  # the split and the validation noise: constants, not the training seed


def split_episodes(dataset: LeRobotDataset, fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """-> (train rows [N_train], held-out rows [N_val]) dataset frame indices, split by episode.

    fraction 0: every frame trains, none is held out."""
    n = dataset.num_frames
    if fraction <= 0:
        return np.arange(n, dtype=np.int64), np.zeros(0, dtype=np.int64)
    bounds = dataset.episode_bounds()  # [E, 2]
    task_of = dataset.task_index[bounds[:, 0]] if len(bounds) else np.zeros(0, np.int64)
    held = np.zeros(len(bounds), dtype=bool)
    rng = np.random.default_rng(VALIDATION_SEED)
    for task in np.unique(task_of):
        eps = np.flatnonzero(task_of == task)
        if len(eps) < 2:
            continue  # one episode of a task: it trains
        k = min(len(eps) - 1, max(1, int(round(fraction * len(eps)))))
        held[rng.permutation(eps)[:k]] = True
    if not held.any():
        raise ValueError(f"validation_episodes={fraction}: {dataset.root} has no task with 2 or more episodes "
                         "to hold one out")
    frame_held = np.zeros(n, dtype=bool)
    for lo, hi in bounds[held]:
        frame_held[lo:hi] = True
    return np.flatnonzero(~frame_held), np.flatnonzero(frame_held)


def validation_frames(held_out: np.ndarray, count: int) -> np.ndarray:
    """Up to ``count`` of the held-out rows, evenly spaced (all of them when there are fewer)."""
    if len(held_out) <= count:
        return held_out
    return held_out[np.unique(np.linspace(0, len(held_out) - 1, count).round().astype(np.int64))]


def _chunk_generator(chunk: int, device: torch.device) -> torch.Generator:
    return torch.Generator(device=device).manual_seed(VALIDATION_SEED * 1000 + chunk)


def action_change(model: torch.nn.Module, batch: dict[str, Any], generator: torch.Generator) -> tuple[float, float]:
    """-> (sum |v_moss - v_bare|, sum |v_bare|) over the batch's real action dims.

    Same observation, noisy actions A_t^tau = interpolate(A_t, eps, tau) and tau for both; the
    streams get their noisy true futures at the same tau."""
    A = batch["action"].shape[-1]
    x = model.noisy_inputs(batch, generator, shared_tau=True)
    v, _, _ = model.velocity(batch, x.ctx, x.noisy_actions, x.tau, x.noisy_futures, x.stream_tau)
    bare = model.expert.velocity(x.obs, x.noisy_actions, x.tau)
    return float((v - bare)[..., :A].abs().sum()), float(bare[..., :A].abs().sum())


def read_gates(model: torch.nn.Module) -> dict[str, list[float]] | None:
    """{m: [t_l]} per stream and joint layer with ``silent_start``; None without it."""
    if not getattr(model.config, "silent_start", False) or not model.streams:
        return None
    return {m: [float(t) for t in s.read_gate().detach().cpu()] for m, s in model.streams.items()}


@torch.no_grad()
def evaluate(prep: Any, frames: np.ndarray, batch_of_rows, lambda_phy: float) -> dict[str, Any]:
    """The validation record of the model's current weights on ``frames`` (held-out rows).

    prep: the runner's ``Prepared`` run (its ``model``; this module does not import the runner,
    which imports it).

    batch_of_rows(rows [b]) -> the normalised batch on the run's device, every sensor present."""
    model = prep.model
    was_training = model.training
    model.eval()
    try:
        sums: dict[str, float] = {}
        diff = norm = 0.0
        size = prep.recipe.batch_size
        for c, lo in enumerate(range(0, len(frames), size)):
            rows = frames[lo:lo + size]
            batch = batch_of_rows(rows)
            dev = batch["action"].device
            terms = model.compute_loss(batch, lambda_phy, True, _chunk_generator(c, dev))
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(v) * len(rows)
            if model.streams:
                d, n = action_change(model, batch, _chunk_generator(10_000 + c, dev))
                diff, norm = diff + d, norm + n
        record: dict[str, Any] = {k: v / len(frames) for k, v in sums.items() if k != "loss"}
        record["action_change"] = diff / norm if model.streams and norm > 0 else None
        record["read_gates"] = read_gates(model)
        record["frames"] = int(len(frames))
        return record
    finally:
        model.train(was_training)


def read_curve(run_dir: str | Path) -> list[dict[str, Any]]:
    """The run's validation records in step order ([] when it recorded none)."""
    path = Path(run_dir) / VALIDATION
    if not path.exists():
        return []
    records = []
    for ln in path.read_text().splitlines():
        try:
            records.append(json.loads(ln))
        except ValueError:  # a partial last line of a killed run
            continue
    return records
