"""Data order as a pure function of (seed, step): what makes resuming and DDP sharding exact.

Global sample position p = step * B_global + j (j < B_global) lies in epoch e = p // N at
slot p % N of the permutation perm_e = default_rng([seed, e]).permutation(N).  Rank r of W
takes the contiguous slice j in [r * B_global / W, (r + 1) * B_global / W).  No sampler state
exists, so a resumed run (or a different world size with the same global batch) sees exactly
the frames an uninterrupted run sees.

Task repeats (a repeat factor per task, as multi-dataset VLA recipes weight their mixtures):
the rows batches draw from list each frame of task t ``repeats[t]`` times, so an epoch holds
those frames that many times and every draw stays a pure function of (seed, step).
"""

from __future__ import annotations

import numpy as np


def batch_indices(seed: int, step: int, num_frames: int, global_batch: int, rank: int = 0, world: int = 1) -> np.ndarray:
    """-> [global_batch / world] dataset row indices for ``rank`` at ``step``."""
    if num_frames <= 0:
        raise ValueError("dataset has no frames")
    if global_batch % world:
        raise ValueError(f"batch_size {global_batch} is not divisible by world size {world}")
    local = global_batch // world
    pos = step * global_batch + rank * local + np.arange(local, dtype=np.int64)
    epochs, slots = pos // num_frames, pos % num_frames
    out = np.empty(local, dtype=np.int64)
    for e in np.unique(epochs):
        perm = np.random.default_rng([seed, int(e)]).permutation(num_frames)
        sel = epochs == e
        out[sel] = perm[slots[sel]]
    return out


def repeat_tasks(rows: np.ndarray, task_index: np.ndarray, tasks: list[str],
                 repeats: dict[str, int]) -> np.ndarray:
    """rows [N] dataset row indices -> [N'] with each row of task t listed repeats[t] times
    (a task not named: once), in the order of ``rows``.  ``task_index`` [num_frames] is the
    dataset's per-frame task, ``tasks`` its task strings by index."""
    unknown = sorted(set(repeats) - set(tasks))
    if unknown:
        raise ValueError(f"task_repeats names {unknown}, which the dataset does not hold; its tasks: {tasks}")
    if not repeats:
        return rows
    factor = np.ones(len(tasks), dtype=np.int64)
    for task, k in repeats.items():
        factor[tasks.index(task)] = k
    return np.repeat(rows, factor[task_index[rows]])


def dropout_mask(seed: int, step: int, rank: int, batch: int, modalities: list[str], p: float) -> dict[str, np.ndarray]:
    """Modality dropout: {m: [B] bool present}, each stream marked absent with probability p."""
    if p <= 0 or not modalities:
        return {m: np.ones(batch, dtype=bool) for m in modalities}
    rng = np.random.default_rng([seed, step, rank, 0xD20])
    return {m: rng.random(batch) >= p for m in modalities}
