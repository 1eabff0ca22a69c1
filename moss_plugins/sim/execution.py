"""How predicted action chunks become the executed actions: receding-horizon chunks, temporal ensembling.

    executor = ChunkExecutor(n_action_steps=8)                   # first 8 of each chunk, then re-plan
    executor = ChunkExecutor(n_action_steps=1, ensemble=4)       # re-plan every step, average 4 chunks
    executor = ChunkExecutor(n_action_steps=2, inpaint=2)        # re-plan every 2 steps, keep 2 committed
    executor.reset()
    while ...:
        if executor.needs_plan():
            executor.add_chunk(policy.predict_action(obs, prefix=executor.committed()).actions)   # [H, A]
        action = executor.next_action()                             # [A]

Plain execution runs a_t..a_{t+n-1} of the chunk predicted at t open loop, then re-plans: the
policy can react to what it senses only every n control steps.

Temporal ensembling (ACT, Zhao et al. 2023) re-plans every ``n_action_steps`` and executes, at
each step t, the weighted mean of the actions that the last ``ensemble`` chunks predicted for t:
w_i = exp(-decay * i), i = 0 for the oldest chunk (ACT weights older predictions more, which
smooths; decay > 0 shifts the weight to the newest chunk).  With ``ensemble=1`` it is plain
execution.  The cost is inference: one policy call per ``n_action_steps`` control steps.

Real-time chunking (Black et al. 2025) re-plans every ``n_action_steps`` but keeps the next
``inpaint`` actions the current chunk had planned (``committed()``): the policy inpaints its new
chunk from them (``MossPolicy.predict_action(prefix=)``), so the new chunk continues the motion
(and the mode: left or right) the old one started, instead of re-drawing it at every re-plan.  An
observation at a re-plan changes the executed actions from ``inpaint`` steps later on.
"""

from __future__ import annotations

from collections import deque

import numpy as np


class ChunkExecutor:
    def __init__(self, n_action_steps: int = 8, ensemble: int = 1, decay: float = 0.01, inpaint: int = 0):
        if int(n_action_steps) != n_action_steps or n_action_steps <= 0:
            raise ValueError(f"n_action_steps must be a positive int, got {n_action_steps}")
        if int(ensemble) != ensemble or ensemble <= 0:
            raise ValueError(f"ensemble must be a positive int (chunks averaged per action), got {ensemble}")
        if decay < 0:
            raise ValueError(f"decay must be >= 0 (ACT weight exp(-decay * i)), got {decay}")
        if int(inpaint) != inpaint or inpaint < 0:
            raise ValueError(f"inpaint must be an int >= 0 (committed actions kept per re-plan), got {inpaint}")
        if inpaint and ensemble > 1:
            raise ValueError(f"inpaint={inpaint} needs ensemble=1 (an inpainted chunk already continues the last one), "
                             f"got ensemble={ensemble}")
        self.n_action_steps, self.ensemble, self.decay = int(n_action_steps), int(ensemble), float(decay)
        self.inpaint = int(inpaint)
        self.reset()

    def reset(self) -> None:
        """New episode: no chunk yet, time 0."""
        self._chunks: deque[tuple[int, np.ndarray]] = deque(maxlen=self.ensemble)  # (start step, [H, A])
        self._t = 0
        self._last_plan = None  # step of the last add_chunk

    def needs_plan(self) -> bool:
        """True when the policy must be queried before the next action."""
        if self._last_plan is None:
            return True
        return self._t - self._last_plan >= min(self.n_action_steps, len(self._chunks[-1][1]))

    def committed(self) -> np.ndarray | None:
        """The next ``inpaint`` actions the latest chunk planned from this step on (fewer where it
        ends), [k, A]; None without inpainting or before the first chunk."""
        if not self.inpaint or self._last_plan is None:
            return None
        start, chunk = self._chunks[-1]
        return chunk[self._t - start: self._t - start + self.inpaint].copy()

    def add_chunk(self, chunk) -> None:
        """A chunk predicted at the current step: chunk[0] is the action for this step.  [H, A]"""
        chunk = np.asarray(chunk, dtype=np.float32)
        if chunk.ndim != 2 or len(chunk) == 0:
            raise ValueError(f"an action chunk must be [H, A] with H >= 1, got shape {list(chunk.shape)}")
        self._chunks.append((self._t, chunk))
        self._last_plan = self._t

    def next_action(self) -> np.ndarray:
        """The action for the current step (then time advances by one).  [A]"""
        if self._last_plan is None:
            raise RuntimeError("next_action() before the first add_chunk()")
        # the predictions for this step, oldest first (i = 0 weighs most)
        actions = [chunk[self._t - start] for start, chunk in self._chunks if self._t - start < len(chunk)]
        w = np.exp(-self.decay * np.arange(len(actions), dtype=np.float64))
        action = (np.asarray(actions, dtype=np.float64) * w[:, None]).sum(0) / w.sum()
        self._t += 1
        return action.astype(np.float32)
