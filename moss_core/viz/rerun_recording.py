"""Rerun recordings (.rrd files) of evaluation episodes: what the streams saw, predicted and attended to.

One ``EpisodeRecorder`` per episode writes one .rrd file (rerun-sdk 0.23; never a viewer, no
network).  Two timelines: ``step`` (control steps, sequence) and ``time`` (step / fps, duration).
Entities (m = a physical modality, c = one of its channels, k = re-planning index):

    physical/<m>/measured/<c>           the current frame m_t, one scalar per channel
    physical/<m>/measured_summary/<g>   L2 norm per channel group (tactile: per pad), for wide modalities
    physical/<m>/predicted/plan_<k>     the stream's predicted future m_{t+1..t+H} of plan k, logged at
                                        steps t+1..t+H (one multi-series entity per plan, series named
                                        by channel), so prediction and measurement share the step axis
    physical/<m>/predicted_summary/plan_<k>  the same group norms of the prediction
    action/predicted/plan_<k>           the action chunk [H, A] of plan k at steps t..t+H-1
    attention/<j>/layer_<l>, /mean      mass the action tokens' queries put on member j, head-averaged,
                                        per joint-attention layer and averaged over layers (one row per plan)
    attention_z/<j>/layer_<l>, /mean    the same series standardised over the episode (written at close)
    camera/<cam>                        camera frames (uint8 [h, w, 3])
    state, info/<key>                   proprioceptive state and scalar extras from the environment
    events                              success / failure (with reason) / re-plan markers

Here H is the prediction horizon (data code), not the head dim.  ``read_series`` reads one scalar
entity back with rerun's own dataframe API.
"""

from __future__ import annotations

import re
import uuid
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from moss_core.extras import require

rr = require("rerun", "moss_core.viz (rerun recordings)")  # the [viz] extra; one line when it is missing

EVENT_LEVELS = {
    "success": rr.TextLogLevel.INFO,
    "failure": rr.TextLogLevel.ERROR,
    "replan": rr.TextLogLevel.DEBUG,
    "info": rr.TextLogLevel.INFO,
    "warning": rr.TextLogLevel.WARN,
}
SUMMARY_MIN_CHANNELS = 12  # modalities at least this wide also get per-group norm summaries
_SAFE = re.compile(r"[^A-Za-z0-9_.\-]")


def standardise(series: Any) -> np.ndarray:
    """z-score of a 1-D series over its length: (x - mean) / std.  A constant series -> zeros.

    series [T] -> [T] float64.  Used for the paper's attention figure, where each layer's mass on a
    stream (and the layer average) is standardised over the episode.
    """
    x = np.asarray(series, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"standardise expects a 1-D series, got shape {x.shape}")
    if x.size == 0:
        return x.copy()
    sd = x.std()
    if not np.isfinite(sd) or sd <= 1e-12 * max(1.0, float(np.abs(x).max())):
        return np.zeros_like(x)
    return (x - x.mean()) / sd


def channel_groups(channels: Sequence[str]) -> dict[str, list[int]]:
    """Group channels by their name prefix before the first '_' ("pad0_unit3_x" -> "pad0").

    Returns {} when that gives a single group or one group per channel (nothing to summarise).
    """
    groups: dict[str, list[int]] = {}
    for i, c in enumerate(channels):
        groups.setdefault(c.split("_", 1)[0], []).append(i)
    if len(groups) <= 1 or len(groups) == len(channels):
        return {}
    return groups


def _safe(name: str) -> str:
    return _SAFE.sub("_", str(name))


class EpisodeRecorder:
    """Write one evaluation episode to a .rrd file.

    path:         output .rrd file (parent folders are created).
    modalities:   {m: channel names} or {m: dim} (channels then named "0".."d-1").
    member_names: mixture members in attention order, e.g. ["action", "tactile", "torque"] or
                  ["vlm_prefix", "action", "tactile", "torque"]; must contain "action".
    action_names: names of the A action dims (default "a0".."a{A-1}").
    fps:          control rate, for the ``time`` timeline.
    flush_every:  per-step scalars are written to the file every this many ``log_step`` calls
                  (and at ``close()``); images, predictions and events are written at once.

        rec = EpisodeRecorder("out/ep0.rrd", {"torque": 7}, ["action", "torque"])
        rec.log_step(0, {"observation.torque": tau})
        rec.log_prediction(0, out.actions, out.futures, out.attention)
        rec.log_event(57, "success", "object in bin B")
        rec.close()
    """

    def __init__(self, path: str | Path, modalities: Mapping[str, Sequence[str] | int],
                 member_names: Sequence[str], action_names: Sequence[str] | None = None,
                 fps: float = 20.0, episode_name: str = "", flush_every: int = 100):
        if fps <= 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        self.path = Path(path)
        self.fps = float(fps)
        self.channels: dict[str, list[str]] = {}
        for m, spec in modalities.items():
            if isinstance(spec, (int, np.integer)):
                if spec <= 0:
                    raise ValueError(f"modality '{m}': dim must be a positive int, got {spec}")
                self.channels[m] = [str(i) for i in range(int(spec))]
            else:
                self.channels[m] = [str(c) for c in spec]
                if not self.channels[m]:
                    raise ValueError(f"modality '{m}': empty channel list")
        self.groups = {m: channel_groups(ch) if len(ch) >= SUMMARY_MIN_CHANNELS else {}
                       for m, ch in self.channels.items()}
        self.member_names = [str(n) for n in member_names]
        if "action" not in self.member_names:
            raise ValueError(f"member_names must contain 'action' (the query member); got {self.member_names}")
        self.action_index = self.member_names.index("action")
        self.action_names = list(action_names) if action_names is not None else None
        self.num_plans = 0
        self.flush_every = int(flush_every)
        # per-step scalars are buffered and written column-wise (about 8x smaller files than one
        # log call per value): entity -> (steps, rows of values)
        self._buffer: dict[str, tuple[list[int], list[np.ndarray]]] = {}
        self._buffered_steps = 0
        # member -> list of (step, per-layer mass [L]) for the z-scores written at close()
        self._attention: dict[str, list[tuple[int, np.ndarray]]] = {}
        self._closed = False

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream("moss", recording_id=str(uuid.uuid4()))
        self.rec.save(self.path)  # file sink: everything logged from here on goes to the .rrd
        if episode_name:
            self.rec.send_recording_name(episode_name)
        for m, ch in self.channels.items():
            if self.groups[m]:
                for g in self.groups[m]:
                    self.rec.log(f"physical/{m}/measured_summary/{_safe(g)}_norm",
                                 rr.SeriesLines(names=[f"|{g}|"]), static=True)

    # -- time ---------------------------------------------------------------------------------
    def _set_time(self, step: int) -> None:
        self.rec.set_time("step", sequence=int(step))
        self.rec.set_time("time", duration=int(step) / self.fps)

    def _indexes(self, steps: np.ndarray) -> list:
        return [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("time", duration=steps / self.fps)]

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"EpisodeRecorder for {self.path} is closed")

    def _frame(self, m: str, value: Any, what: str) -> np.ndarray:
        x = np.asarray(value, dtype=np.float64)
        d = len(self.channels[m])
        if x.shape[-1:] != (d,):
            raise ValueError(f"{what} for modality '{m}' has shape {x.shape}; expected last dim {d} "
                             f"({', '.join(self.channels[m][:4])}{', ...' if d > 4 else ''})")
        return x

    def _group_norms(self, m: str, x: np.ndarray) -> np.ndarray:
        """x [..., d] -> [..., G] L2 norm per channel group."""
        return np.stack([np.linalg.norm(x[..., idx], axis=-1) for idx in self.groups[m].values()], axis=-1)

    def _scalars(self, entity: str, step: int, values: Any) -> None:
        steps, rows = self._buffer.setdefault(entity, ([], []))
        steps.append(int(step))
        rows.append(np.asarray(values, dtype=np.float64).reshape(-1))

    def _send(self, entity: str, steps: Any, rows: np.ndarray) -> None:
        """rows [R, C] at steps [R] as one column-wise chunk."""
        rows = np.asarray(rows, dtype=np.float64)
        rows = rows.reshape(len(rows), -1)
        self.rec.send_columns(entity, indexes=self._indexes(np.asarray(steps, dtype=np.int64)),
                              columns=rr.Scalars.columns(scalars=rows.reshape(-1)).partition([rows.shape[1]] * len(rows)))

    def flush(self) -> None:
        """Write the buffered per-step scalars."""
        for entity, (steps, rows) in self._buffer.items():
            widths = {r.size for r in rows}
            if len(widths) != 1:
                raise ValueError(f"{entity}: rows of different widths {sorted(widths)} within one episode")
            self._send(entity, steps, np.stack(rows))
        self._buffer.clear()
        self._buffered_steps = 0

    # -- logging ------------------------------------------------------------------------------
    def log_step(self, step: int, obs: Mapping[str, Any], prediction: Any = None,
                 info: Mapping[str, Any] | None = None) -> None:
        """One control step.  obs: "observation.<m>" current frames [d] for the recorder's modalities,
        optionally "observation.images.<cam>" uint8 [h, w, 3] and "observation.state" [s]; other keys
        are ignored.  prediction: a PolicyOutput-like object (actions, futures, attention) to log as
        a re-plan at this step.  info: scalars (reward, ...) logged under info/<key>."""
        self._check_open()
        self._set_time(step)
        for m, ch in self.channels.items():
            key = f"observation.{m}"
            if key not in obs:
                continue  # absent or failed sensor: nothing measured
            x = self._frame(m, obs[key], key).reshape(-1)
            for c, v in zip(ch, x):
                self._scalars(f"physical/{m}/measured/{_safe(c)}", step, v)
            if self.groups[m]:
                for g, v in zip(self.groups[m], self._group_norms(m, x)):
                    self._scalars(f"physical/{m}/measured_summary/{_safe(g)}_norm", step, v)
        for key, value in obs.items():
            if key.startswith("observation.images."):
                img = np.asarray(value)
                if img.dtype != np.uint8 or img.ndim != 3 or img.shape[-1] != 3:
                    raise ValueError(f"{key}: expected a uint8 [h, w, 3] image, got {img.dtype} {img.shape}")
                self.rec.log(f"camera/{_safe(key[len('observation.images.'):])}", rr.Image(img))
        if "observation.state" in obs:
            self._scalars("state", step, obs["observation.state"])
        for key, value in (info or {}).items():
            v = np.asarray(value)
            if v.dtype.kind in "biuf" and v.size >= 1:
                self._scalars(f"info/{_safe(key)}", step, v)
        self._buffered_steps += 1
        if self._buffered_steps >= self.flush_every:
            self.flush()
        if prediction is not None:
            self.log_prediction(step, prediction.actions, getattr(prediction, "futures", None) or {},
                                getattr(prediction, "attention", None))

    def log_prediction(self, step: int, actions: Any, futures: Mapping[str, Any] | None = None,
                       attention: Any = None) -> None:
        """A re-planning step t.  actions [H, A]; futures {m: [H, d]} = predicted m_{t+1..t+H};
        attention [L, N, M, M] (rows query member, cols key member; a leading batch dim of 1 or a
        list of L [N, M, M] arrays is accepted) or None."""
        self._check_open()
        step, k = int(step), self.num_plans
        plan = f"plan_{k:04d}"
        self._set_time(step)
        self.rec.log("events", rr.TextLog(f"re-plan {k}", level=EVENT_LEVELS["replan"]))

        a = np.asarray(actions, dtype=np.float64)
        if a.ndim != 2:
            raise ValueError(f"actions must be [H, A], got shape {a.shape}")
        if self.action_names is not None and a.shape[1] != len(self.action_names):
            raise ValueError(f"actions have {a.shape[1]} dims but {len(self.action_names)} action_names were given")
        names = self.action_names or [f"a{i}" for i in range(a.shape[1])]
        entity = f"action/predicted/{plan}"
        self.rec.log(entity, rr.SeriesLines(names=[f"{n} ({plan})" for n in names]), static=True)
        self._send(entity, step + np.arange(a.shape[0]), a)

        for m, fut in (futures or {}).items():
            if m not in self.channels:
                raise ValueError(f"prediction for unknown modality '{m}'; recorder has: {', '.join(self.channels)}")
            f = self._frame(m, fut, "predicted future")
            if f.ndim != 2:
                raise ValueError(f"predicted future for '{m}' must be [H, d], got shape {f.shape}")
            steps = step + 1 + np.arange(f.shape[0])  # m_{t+1..t+H}
            entity = f"physical/{m}/predicted/{plan}"
            self.rec.log(entity, rr.SeriesLines(names=[f"{c} ({plan})" for c in self.channels[m]]), static=True)
            self._send(entity, steps, f)
            if self.groups[m]:
                g = self._group_norms(m, f)  # [H, G]
                entity = f"physical/{m}/predicted_summary/{plan}"
                self.rec.log(entity, rr.SeriesLines(names=[f"|{n}| ({plan})" for n in self.groups[m]]), static=True)
                self._send(entity, steps, g)

        if attention is not None:
            self._log_attention(step, attention)
        self.num_plans += 1

    def _log_attention(self, step: int, attention: Any) -> None:
        if isinstance(attention, (list, tuple)):
            attention = np.stack([np.asarray(x) for x in attention])
        w = np.asarray(attention, dtype=np.float64)
        if w.ndim == 5 and w.shape[0] == 1:
            w = w[0]  # [1, L, N, M, M]
        M = len(self.member_names)
        if w.ndim != 4 or w.shape[2:] != (M, M):
            raise ValueError(f"attention must be [L, N, M, M] with M = {M} members ({', '.join(self.member_names)}); "
                             f"got shape {w.shape}")
        mass = w.mean(axis=1)[:, self.action_index, :]  # [L, M]: action queries' mass on each key member
        for j, member in enumerate(self.member_names):
            if j == self.action_index:
                continue
            per_layer = mass[:, j]  # [L]
            for l, v in enumerate(per_layer):
                self._scalars(f"attention/{_safe(member)}/layer_{l}", step, v)
            self._scalars(f"attention/{_safe(member)}/mean", step, per_layer.mean())
            self._attention.setdefault(member, []).append((step, per_layer.copy()))

    def log_event(self, step: int, kind: str, text: str = "") -> None:
        """kind: success, failure (text = the reason), replan, info or warning."""
        self._check_open()
        if kind not in EVENT_LEVELS:
            raise ValueError(f"event kind '{kind}' not in {', '.join(EVENT_LEVELS)}")
        self._set_time(step)
        self.rec.log("events", rr.TextLog(f"{kind}: {text}" if text else kind, level=EVENT_LEVELS[kind]))

    def close(self) -> Path:
        """Write the episode-level z-scores (attention_z/...) and finish the .rrd file."""
        if self._closed:
            return self.path
        for member, rows in self._attention.items():
            steps = np.array([s for s, _ in rows], dtype=np.int64)
            layers = np.stack([v for _, v in rows])  # [P, L] over the P re-plans
            series = {f"layer_{l}": layers[:, l] for l in range(layers.shape[1])}
            series["mean"] = layers.mean(axis=1)
            for name, x in series.items():
                self._send(f"attention_z/{_safe(member)}/{name}", steps, standardise(x))
        self.flush()
        self.rec.flush(blocking=True)
        self.rec.disconnect()
        self._closed = True
        return self.path

    def __enter__(self) -> "EpisodeRecorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_series(path: str | Path, entity: str, index: str = "step") -> tuple[np.ndarray, np.ndarray]:
    """Read a scalar entity back from a .rrd with rerun's dataframe API.

    returns (steps [R] int64, values [R, C] float64): one row per logged time, C series per row.
    """
    import rerun.dataframe as rdf

    entity = "/" + entity.strip("/")
    recording = rdf.load_recording(str(path))
    known = {c.entity_path for c in recording.schema().component_columns()}
    if entity not in known:
        raise KeyError(f"{path} has no entity '{entity}'; it has {len(known)} entities, e.g. "
                       f"{', '.join(sorted(known)[:8])}")
    table = recording.view(index=index, contents=entity).select(index, f"{entity}:Scalar").read_all()
    steps = np.asarray(table.column(index).to_pylist(), dtype=np.int64)
    rows = [r for r in table.column(f"{entity}:Scalar").to_pylist()]
    keep = [i for i, r in enumerate(rows) if r is not None]
    values = np.array([rows[i] for i in keep], dtype=np.float64).reshape(len(keep), -1)
    return steps[keep], values


def entities(path: str | Path) -> list[str]:
    """All entity paths in a .rrd file (without rerun's internal /__properties)."""
    import rerun.dataframe as rdf

    cols = rdf.load_recording(str(path)).schema().component_columns()
    return sorted({c.entity_path for c in cols if not c.entity_path.startswith("/__")})
