"""A small synthetic LeRobot dataset whose physical futures are a known function of their past.

For tests and benchmarks.  Per episode e, each channel c of each modality is a sinusoid
m_t[c] = A_c sin(omega_e t + phi_{e,c}) with a per-episode frequency omega_e, so the past
window determines the future window exactly (a damped-free linear recurrence:
m_{t+1} = 2 cos(omega_e) m_t - m_{t-1}).  Actions follow the torque signal and the state,
so L_act has something learnable too.  The dims are taken from an embodiment spec.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from moss_core.data.lerobot import LeRobotWriter


def write_synthetic(root: str | Path, embodiment: str = "robosuite_panda", modalities=("tactile", "torque"),
                    episodes: int = 6, length: int = 40, env_dim: int = 4, seed: int = 0,
                    images: tuple[str, ...] = (), fps: float = 20.0) -> Path:
    from moss_core.builder import resolve_embodiment

    emb = resolve_embodiment(embodiment)
    rng = np.random.default_rng(seed)
    ds, da = emb.state.dim, emb.action.dim
    features = {
        "observation.state": {"dtype": "float32", "shape": [ds], "names": list(emb.state.names or []) or None},
        "action": {"dtype": "float32", "shape": [da], "names": list(emb.action.names or []) or None},
    }
    if env_dim:
        features["observation.environment_state"] = {"dtype": "float32", "shape": [env_dim], "names": None}
    dims = {m: emb.sensor_dim(m) for m in modalities}
    for m, d in dims.items():
        features[f"observation.{m}"] = {"dtype": "float32", "shape": [d], "names": None}
    for cam in images:
        c = next((c for c in emb.cameras if f"observation.images.{c.name}" == cam), None)
        h, w = (c.height, c.width) if c else (32, 32)
        features[cam] = {"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channel"]}
    w = LeRobotWriter.create(root, fps=fps, robot_type=emb.name, features=features)
    t = np.arange(length)
    for e in range(episodes):
        omega = rng.uniform(0.15, 0.6)
        signals = {m: rng.uniform(0.5, 2.0, d) * np.sin(omega * t[:, None] + rng.uniform(0, 2 * np.pi, d))
                   for m, d in dims.items()}  # [T, d]
        state = np.cumsum(rng.normal(0, 0.05, (length, ds)), axis=0)
        env = rng.normal(0, 1, env_dim)
        first = signals[next(iter(dims))] if dims else np.zeros((length, 1))
        action = 0.5 * state[:, :da] if ds >= da else np.zeros((length, da))
        action = action + 0.3 * np.resize(first[:, :1], (length, 1))
        for k in range(length):
            frame = {"observation.state": state[k], "action": action[k]}
            if env_dim:
                frame["observation.environment_state"] = env
            for m in dims:
                frame[f"observation.{m}"] = signals[m][k]
            for cam in images:
                shape = features[cam]["shape"]
                frame[cam] = np.full(shape, int(127 + 100 * np.sin(omega * k)), dtype=np.uint8)
            w.add_frame(frame, task="follow the signal" if e % 2 == 0 else "hold the signal")
        w.save_episode(meta={"success": True, "hidden": {"omega": float(omega)}})
    w.close()
    return Path(root)
