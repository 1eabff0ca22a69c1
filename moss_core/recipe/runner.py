"""The two-stage recipe runner (paper §3.3):

    stage 1 (physical alignment)  expert psi frozen (backbone too where the recipe says so),
                                  streams phi_i trained on  L_phy = sum_i L_flow(m_i future)
    stage 2 (joint fine-tuning)   everything trained on     L = L_act + lambda_phy * L_phy

Switches: ``one_stage`` (one stage on L for stage1.steps + stage2.steps), ``variant="base"``
(no streams, stage 1 skipped, L = L_act), ``future_prediction=False`` (no L_phy, so no
stage 1), ``single_stream`` (physical tokens inside the expert; same recipe),
``stage1_action_loss`` (beyond the paper: stage 1 on L, the expert still frozen), ``init_from``
(start expert. and backbone. from a base run's checkpoint; streams stay freshly initialised),
``stream_init="expert"`` (beyond the paper: the streams' members start as copies of the action
member, taken after ``init_from`` or ``weights`` are loaded).

Exact resume: the batch at global step s, the modality-dropout draw and the flow noise
(eps, tau) are pure functions of (seed, s, rank) (``draw_seed`` in place of seed where it is
set: ``seed`` alone then fixes the initial weights); optimiser + scheduler state are saved with
each checkpoint, so ``resume`` after a stop at any step ends with the weights of an
uninterrupted run.  Everything the run needs is checked (recipe, data, model) before the
run directory is touched.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch

from moss_core.data.lerobot import DatasetError, LeRobotDataset
from moss_core.data.normalize import Normalizer
from moss_core.data.order import batch_indices, dropout_mask, repeat_tasks
from moss_core.data.validate import check_keys, check_shapes, check_finite
from moss_core.data.windows import WindowedDataset
from moss_core.io import CheckpointError, append_json_line, atomic_write_json, atomic_write_text
from moss_core.model_files import load_parts, read_model_files
from moss_core.recipe import checkpoint as ckpt
from moss_core.recipe import distributed as dist_
from moss_core.recipe import validation as val_
from moss_core.recipe.schema import Recipe, RecipeError, apply_overrides, load_recipe, recipe_from_dict

RUN_FILE = "run.json"
METRICS = "metrics.jsonl"


# ---------------------------------------------------------------------------------------------
# preparation: data + model, all checks before anything is written
# ---------------------------------------------------------------------------------------------
@dataclass
class Prepared:
    recipe: Recipe
    data_root: Path
    dataset: LeRobotDataset
    windows: WindowedDataset
    normalizer: Normalizer
    model: torch.nn.Module
    frame_keys: list[str]
    train_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # frames batches draw from
    validation_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # held-out episodes' frames


def processor_modes(model_config, specs: Mapping[str, Any], vectors: list[str]) -> dict[str, str]:
    """Normalisation per feature: state/action and the backbone's vector inputs mean_std, modality m its spec's mode."""
    modes = {"observation.state": "mean_std", "action": "mean_std"}
    for key in vectors:
        modes[key] = "mean_std"
    for m in model_config.modalities:
        modes[f"observation.{m}"] = specs[m].normalization
    return modes


def prepare(recipe: Recipe, data: str | Path) -> Prepared:
    from moss_core.builder import build_policy, resolve_embodiment
    from moss_core.registry import REGISTRY

    root = Path(data)
    modalities = [] if recipe.variant == "base" else list(recipe.modalities)
    for m in modalities:
        REGISTRY.get("modalities", m)  # unknown modality: registry error with the known ones
    backbone_cls = REGISTRY.get("backbones", recipe.backbone)
    info_path = root / "meta/info.json"
    if not info_path.exists():
        raise DatasetError(f"{root} is not a LeRobot dataset: meta/info.json is missing")
    info = json.loads(info_path.read_text())
    features = info["features"]  # keys and shapes checked before loading
    recipe.embodiment = embodiment_for_data(recipe.embodiment, info.get("robot_type"), root)
    emb = resolve_embodiment(recipe.embodiment)
    need = ["observation.state", "action"] + [f"observation.{m}" for m in modalities]
    check_keys(features, need, root)
    check_shapes(features, emb, modalities)
    # the backbone configures itself from the features (e.g. env_dim) and says what else it reads
    backbone_kwargs = backbone_cls.configure(features, emb, recipe.backbone_kwargs)
    torch.manual_seed(recipe.seed)  # identical initial weights for a seed (and on every rank)
    model = build_policy(
        embodiment=recipe.embodiment, modalities=modalities, expert=recipe.expert, size=recipe.size,
        backbone=recipe.backbone, variant=recipe.variant, future_prediction=recipe.future_prediction,
        shared_tau=recipe.shared_tau, backbone_kwargs=backbone_kwargs,
        expert_overrides=dict(recipe.expert_overrides) or None, weights=recipe.weights or None,
        fused_streams=recipe.fused_streams, silent_start=recipe.silent_start, stream_width=recipe.stream_width,
    )
    if recipe.draw_seed >= 0:  # the layers' dropout draws from here on, apart from the initial weights
        torch.manual_seed(recipe.draw_seed)
    inputs = model.backbone.inputs()
    check_keys(features, [i.key for i in inputs if i.required], root)
    present = [i for i in inputs if i.key in features]
    vectors = [i.key for i in present if i.kind == "vector"]
    images = [i.key for i in present if i.kind == "image"]
    frame_keys = [i.key for i in present if i.kind == "raw"]
    need += [i.key for i in present if i.required]
    # raw per-frame inputs (cached VLM features) and camera frames are memory-mapped, never loaded whole
    ds = LeRobotDataset(root, keys=need + [k for k in frame_keys + images if k not in need],
                        mapped=frame_keys + images)
    check_finite(ds, need)
    if len(ds) == 0:
        raise DatasetError(f"dataset {root} has no frames")
    if recipe.init_from:
        load_init(model, recipe.init_from)
    if recipe.stream_init == "expert":  # after the expert's weights are in: the streams copy those
        try:
            model.init_streams_from_expert()
        except ValueError as exc:
            raise RecipeError(str(exc)) from None
    specs = {m: REGISTRY.get("modalities", m) for m in model.config.modalities}
    normalizer = Normalizer.from_dataset(ds, processor_modes(model.config, specs, vectors))
    windows = WindowedDataset(ds, horizon=model.config.horizon, modalities=list(model.config.modalities),
                              images=images, vectors=vectors)
    try:
        train_rows, validation_rows = val_.split_episodes(ds, recipe.validation_episodes)
        train_rows = repeat_tasks(train_rows, ds.task_index, ds.tasks, recipe.task_repeats)  # held-out rows once
    except ValueError as exc:
        raise RecipeError(str(exc)) from None
    return Prepared(recipe, root, ds, windows, normalizer, model, frame_keys, train_rows, validation_rows)


def embodiment_for_data(embodiment: str, robot_type: str | None, root: Path) -> str:
    """The recipe's embodiment, or with ``embodiment=""`` the dataset's ``robot_type`` when an
    embodiment is registered under that name.  An explicit one wins; a warning names both when
    they differ."""
    import warnings

    from moss_core.registry import REGISTRY

    if embodiment:
        if robot_type and robot_type != embodiment:
            warnings.warn(f"embodiment '{embodiment}' (recipe) differs from the dataset's robot_type '{robot_type}' "
                          f"({root}); using '{embodiment}'", stacklevel=3)
        return embodiment
    known = REGISTRY.names("embodiments")
    if not robot_type:
        raise RecipeError(f"embodiment is unset and dataset {root} names no robot_type; set embodiment= to one of "
                          f"{', '.join(known)} or a TOML path")
    if robot_type not in known:
        raise RecipeError(f"embodiment is unset and dataset {root} has robot_type '{robot_type}', which is no registered "
                          f"embodiment; set embodiment= to one of {', '.join(known)} or a TOML path")
    return robot_type


def load_init(model: torch.nn.Module, path: str | Path) -> list[str]:
    """Load only ``expert.`` and ``backbone.`` tensors of a checkpoint (a base run's, typically)."""
    try:
        return load_parts(model, path, ("expert.", "backbone."))
    except CheckpointError as exc:
        raise CheckpointError(f"init_from {exc}") from None


# ---------------------------------------------------------------------------------------------
# schedules and step-level pieces
# ---------------------------------------------------------------------------------------------
def lr_factor(step: int, warmup: int, total: int, schedule: str) -> float:
    """Linear warmup over ``warmup`` steps, then cosine from 1 to 0 (or constant) until ``total``."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    if schedule == "constant" or total <= warmup:
        return 1.0
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return 0.5 * (1.0 + math.cos(math.pi * progress))


def step_generator(seed: int, step: int, rank: int, device: torch.device) -> torch.Generator:
    """Flow noise (eps, tau) for one step: a function of (seed, step, rank) only."""
    s = int(np.random.SeedSequence([seed, step, rank, 0xF10]).generate_state(1, dtype=np.uint64)[0]) >> 1
    return torch.Generator(device=device).manual_seed(s)


def make_batch(prep: Prepared, step: int, ctx: dist_.DistContext) -> dict[str, Any]:
    r = prep.recipe
    rows = prep.train_rows  # every frame (or those outside the held-out episodes), task_repeats[t] times each
    idx = rows[batch_indices(r.draws, step, len(rows), r.batch_size, ctx.rank, ctx.world)]
    return batch_of_rows(prep, idx, ctx, step)


def batch_of_rows(prep: Prepared, idx: np.ndarray, ctx: dist_.DistContext, step: int | None = None) -> dict[str, Any]:
    """The normalised batch at dataset rows idx [B] on the run's device; ``step`` draws the
    modality dropout of that training step (None: every sensor present, as in validation)."""
    r = prep.recipe
    raw = prep.windows.batch(idx)
    for k in prep.frame_keys:
        raw[k] = torch.from_numpy(prep.dataset.frames(k, idx))
    if r.modality_dropout > 0 and step is not None:
        keep = dropout_mask(r.draws, step, ctx.rank, len(idx), list(prep.model.config.modalities), r.modality_dropout)
        for m, present in keep.items():
            raw[f"observation.{m}.present"] = torch.from_numpy(present)
    batch = prep.normalizer(raw)
    return {k: v.to(ctx.device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


def set_trainable(model, train_expert: bool, train_backbone: bool) -> list[torch.nn.Parameter]:
    for p in model.parameters():
        p.requires_grad_(True)
    for p in model.expert_parameters():
        p.requires_grad_(train_expert)
    for p in model.backbone_parameters():
        p.requires_grad_(train_backbone)
    return [p for p in model.parameters() if p.requires_grad]


# ---------------------------------------------------------------------------------------------
# the run
# ---------------------------------------------------------------------------------------------
def _run_config(prep: Prepared, step: int, stage: str) -> dict[str, Any]:
    return {
        "model": prep.model.config.to_dict(),
        "processor": prep.normalizer.to_dict(),
        "recipe": prep.recipe.to_dict(),
        "data": {"root": str(prep.data_root.resolve()), "num_frames": len(prep.dataset),
                 "num_episodes": len(prep.dataset.episodes), "fps": prep.dataset.fps,
                 "robot_type": prep.dataset.robot_type, "validation_frames": int(len(prep.validation_rows))},
        "train": {"step": step, "stage": stage},
        "weights": getattr(prep.model, "weights_source", None),  # {"path", "sha256"} of a released checkpoint
    }


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop metric lines past ``step`` (written by the run that stopped after its checkpoint)."""
    if not path.exists():
        return
    keep = [ln for ln, rec in _json_lines(path) if rec.get("step", 0) <= step]
    atomic_write_text(path, "".join(ln + "\n" for ln in keep))


def _json_lines(path: Path) -> list[tuple[str, dict[str, Any]]]:
    """(line, record) of a JSON-lines log; a partial last line (a kill mid-append) is skipped."""
    out = []
    for ln in path.read_text().splitlines():
        try:
            out.append((ln, json.loads(ln)))
        except ValueError:
            continue
    return out


#: recipe keys a resume may change: they extend or re-time the run, never the model or its math
RESUMABLE_KEYS = ("stage1.steps", "stage2.steps", "checkpoint_every", "checkpoint_keep", "log_every", "device",
                  "cpu_threads", "description", "distributed.strategy", "distributed.backend")


class TrainingDiverged(RecipeError):
    """The loss or the weights became NaN/inf; the run stopped before writing a bad checkpoint."""


def _flat(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping) and k in ("stage1", "stage2", "optimizer", "distributed"):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def check_resume_changes(saved: Recipe, asked: Recipe, what: str) -> None:
    """Refuse a resume whose recipe differs from the run's in any key outside RESUMABLE_KEYS."""
    a, b = _flat(saved.to_dict()), _flat(asked.to_dict())
    changed = [k for k in a if k not in RESUMABLE_KEYS and k != "name" and a[k] != b.get(k)]
    if changed:
        k = changed[0]
        raise RecipeError(
            f"--resume: {what} changes '{k}' ({a[k]!r} in the run, {b.get(k)!r} now); a resumed run keeps its model "
            f"and optimisation; only {', '.join(RESUMABLE_KEYS)} may change (start a new --out for the rest)"
        )


def _resume_point(out: Path) -> tuple[Path | None, dict[str, Any] | None]:
    """The newest step checkpoint whose weights and run state read back whole -> (dir, train state).

    A damaged newer checkpoint is skipped with a message naming it and the one used instead.
    """
    cks = ckpt.list_checkpoints(out)
    skipped: list[str] = []
    for _, ck in reversed(cks):
        try:
            ckpt.read_checkpoint(ck)
            state = ckpt.read_train_state(ck)
        except ckpt.CheckpointError as exc:
            skipped.append(str(exc))
            continue
        if skipped:
            print(f"warning: {skipped[0]}; resuming from the previous complete checkpoint {ck}", file=sys.stderr)
        return ck, state
    if skipped:
        raise ckpt.CheckpointError(f"--resume: no readable checkpoint in {out}; newest: {skipped[0]}")
    return None, None


def train(recipe: str | Path | Recipe | None, data: str | Path | None, out: str | Path,
          overrides: list[str] | Mapping[str, Any] | None = None, resume: bool = False,
          max_steps: int | None = None, progress: bool = False,
          on_log: Callable[[dict[str, Any]], None] | None = None,
          on_end: Callable[[torch.nn.Module], None] | None = None) -> Path:
    """Run a recipe; -> the run dir (its ``final/`` is the trained policy checkpoint).

    resume:    continue RUN_DIR (``out``) from its latest complete checkpoint; recipe/data
               default to the run's own and, if given, must be the same; overrides may only
               change RESUMABLE_KEYS (e.g. a longer stage2.steps).
    max_steps: stop after this global step with a checkpoint, as if killed (resume goes on).
    on_log:    called on rank 0 with each metrics record;  on_end: called on every rank with
               the trained model (before the process group closes).
    """
    out = Path(out)
    state = None
    start_ck = None
    if resume:
        start_ck, state = _resume_point(out)
        if start_ck is not None:
            saved = ckpt.read_config(start_ck)
        elif (out / RUN_FILE).exists():
            saved = json.loads((out / RUN_FILE).read_text())
        else:
            raise RecipeError(f"--resume: {out} holds no run (no {RUN_FILE}, no checkpoints/step-*)")
        base = recipe_from_dict({k: v for k, v in saved["recipe"].items() if k != "name"}, name=saved["recipe"]["name"])
        if recipe is not None:
            asked = recipe.name if isinstance(recipe, Recipe) else load_recipe(recipe).name
            if asked != base.name:
                raise RecipeError(f"--resume: {out} is a run of recipe '{base.name}', not '{asked}'; resume it without "
                                  "a recipe (moss train --resume RUN) or start a new --out")
        rec = apply_overrides(recipe_from_dict({k: v for k, v in saved["recipe"].items() if k != "name"},
                                               name=saved["recipe"]["name"]), overrides).validate()
        check_resume_changes(base, rec, "override")
        saved_root = Path(saved["data"]["root"])
        if data is not None and Path(data).resolve() != saved_root.resolve():
            raise RecipeError(f"--resume: {out} was trained on --data {saved_root}, not {data}; its normalisation "
                              "stats and batches come from that dataset (start a new --out to train on other data)")
        data = saved_root
    else:
        if recipe is None or data is None:
            raise RecipeError("train needs a recipe and --data (or --resume RUN_DIR)")
        rec = load_recipe(recipe, overrides)
        if (out / RUN_FILE).exists() or ckpt.list_checkpoints(out) or (out / "final").exists():
            raise RecipeError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    ctx = dist_.setup(rec.device, rec.distributed.strategy, rec.distributed.backend)
    threads = torch.get_num_threads()
    if rec.cpu_threads > 0 and ctx.device.type == "cpu":
        torch.set_num_threads(rec.cpu_threads)
    try:
        return _train(rec, data, out, ctx, state, max_steps, progress, on_log, on_end, start_ck)
    finally:
        torch.set_num_threads(threads)  # the caller's setting, also after an error
        dist_.teardown(ctx)


def _train(rec: Recipe, data, out: Path, ctx: dist_.DistContext, state: dict | None, max_steps: int | None,
           progress: bool, on_log, on_end, start_ck: Path | None = None) -> Path:
    prep = prepare(rec, data)  # every check; raises before anything is written
    if rec.batch_size % ctx.world:
        raise RecipeError(f"batch_size {rec.batch_size} is not divisible by the {ctx.world} processes")
    model = prep.model
    step = 0
    if state is not None:  # the step checkpoint the state came from (never a stale final/)
        try:
            model.load_state_dict(read_model_files(start_ck).state, strict=True)
        except RuntimeError as exc:
            raise ckpt.CheckpointError(f"{start_ck}: weights do not fit this run's model "
                                       f"({str(exc).splitlines()[0]})") from None
        step = int(state["step"])
        torch.set_rng_state(state["torch_rng"])
    model.to(ctx.device).train()
    stages = rec.stages(has_phy=model.predicts_futures)
    total = sum(st.steps for _, st, _, _ in stages)
    if ctx.is_main:
        out.mkdir(parents=True, exist_ok=True)
        if not (out / RUN_FILE).exists():
            atomic_write_json(out / RUN_FILE, _run_config(prep, 0, stages[0][0]), sort_keys=True)
        _truncate_metrics(out / METRICS, step)
        _truncate_metrics(out / val_.VALIDATION, step)
    dist_.barrier(ctx)
    validate = _validator(prep, out, ctx)
    if state is not None and step >= total:
        if progress and ctx.is_main:
            print(f"run {out} is already complete ({step} of {total} steps); nothing to train (extend it with "
                  f"e.g. stage2.steps={rec.stage2.steps + max(rec.stage2.steps, 1)})")
        if not (out / "final" / ckpt.WEIGHTS).is_file() and ctx.is_main:
            sd, cfg, _ = ckpt.read_checkpoint(start_ck)
            ckpt.write_checkpoint(out, "final", sd, cfg, None)
        if on_end is not None:
            on_end(model)
        return out
    if validate is not None and step == 0 and not val_.read_curve(out):
        validate(0, stages[0][0])  # the curve's start: the initial (or init_from) weights
    bar = _Progress(total, step, enabled=progress and ctx.is_main)
    stop = total if max_steps is None else min(total, max_steps)
    begin = 0
    try:
        for name, st, train_expert, use_act in stages:
            end = begin + st.steps
            if step >= end:
                begin = end
                continue
            params = set_trainable(model, train_expert, not st.freeze_backbone)
            if not params:
                raise RecipeError(f"{name}: nothing to train (expert frozen, no streams, backbone frozen)")
            wrapped = dist_.wrap(model, ctx)
            params = [p for p in model.parameters() if p.requires_grad]
            opt = torch.optim.AdamW(params, lr=st.lr, betas=tuple(rec.optimizer.betas),
                                    weight_decay=rec.optimizer.weight_decay, eps=rec.optimizer.eps)
            sched = torch.optim.lr_scheduler.LambdaLR(
                opt, lambda s, st=st: lr_factor(s, st.warmup, st.steps, rec.optimizer.schedule))
            if state is not None and state.get("stage") == name and step > begin:
                dist_.load_optimizer_state(model, opt, state["optimizer"], ctx)
                sched.load_state_dict(state["scheduler"])
            bar.stage(name)
            t_log, n_log = time.perf_counter(), 0
            while step < min(end, stop):
                batch = make_batch(prep, step, ctx)
                gen = step_generator(rec.draws, step, ctx.rank, ctx.device)
                terms = wrapped(batch, rec.lambda_phy, use_act, gen)
                _check_finite_loss(terms, step + 1, name, out, ctx)
                opt.zero_grad(set_to_none=True)
                terms["loss"].backward()
                if rec.optimizer.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(params, rec.optimizer.grad_clip)
                opt.step()
                sched.step()
                step += 1
                n_log += 1
                at_end = step == end or step == stop
                if step % rec.log_every == 0 or at_end:
                    now = time.perf_counter()
                    vals = dist_.mean_over_ranks({k: float(v.detach()) for k, v in terms.items()}, ctx)
                    rec_ = {"step": step, "stage": name, **vals, "lr": sched.get_last_lr()[0],
                            "steps_per_s": n_log / max(now - t_log, 1e-9), "time": time.time()}
                    t_log, n_log = now, 0
                    if ctx.is_main:
                        with open(out / METRICS, "a") as f:
                            f.write(json.dumps(rec_) + "\n")
                        if on_log is not None:
                            on_log(rec_)
                    bar.update(step, rec_)
                else:
                    bar.update(step, None)
                if validate is not None and (step % max(rec.validation_every, 1) == 0 and rec.validation_every
                                             or step == end):
                    t_log += validate(step, name)  # before the checkpoint: a resume re-records it
                if step % rec.checkpoint_every == 0 or at_end:
                    _save(prep, out, ctx, step, name, opt, sched)
            begin = end
            if step >= stop:
                break
        if step >= total and ctx.is_main:
            # the last step checkpoint, without optimiser state (a resumed, extended run
            # replaces the final/ of its shorter self)
            last = read_model_files(ckpt.latest_checkpoint(out))
            ckpt.write_checkpoint(out, "final", last.state, last.config, None)
        dist_.barrier(ctx)
        if on_end is not None:
            on_end(model)
    finally:
        bar.close()
    return out


def _validator(prep: Prepared, out: Path, ctx: dist_.DistContext) -> Callable[[int, str], float] | None:
    """validate(step, stage) -> seconds it took: appends the validation record of the current
    weights to ``validation.jsonl`` (rank 0); None when the recipe holds no episodes out."""
    rec = prep.recipe
    if not len(prep.validation_rows):
        return None
    if ctx.enabled and ctx.strategy == "fsdp":
        raise RecipeError("validation_episodes under distributed.strategy 'fsdp' is not supported (the held-out loss "
                          "runs the unsharded model on rank 0); use strategy 'ddp' or validation_episodes=0")
    frames = val_.validation_frames(prep.validation_rows, rec.validation_frames)

    def validate(step: int, stage: str) -> float:
        if not ctx.is_main:
            return 0.0
        t0 = time.perf_counter()
        record = val_.evaluate(prep, frames, lambda rows: batch_of_rows(prep, rows, ctx), rec.lambda_phy)
        append_json_line(out / val_.VALIDATION, {"step": step, "stage": stage, **record})
        return time.perf_counter() - t0

    return validate


def _save(prep: Prepared, out: Path, ctx, step: int, stage: str, opt, sched) -> None:
    sd = dist_.full_state_dict(prep.model, ctx)  # collective under fsdp: every rank calls
    opt_state = dist_.optimizer_state(prep.model, opt, ctx)
    bad = [k for k, v in sd.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise TrainingDiverged(f"training diverged at step {step} ({stage}): weight '{bad[0]}' is NaN/inf after "
                               f"the optimiser step; {_last_good(out)}")
    if ctx.is_main:
        train_state = {"step": step, "stage": stage, "optimizer": opt_state, "scheduler": sched.state_dict(),
                       "torch_rng": torch.get_rng_state()}
        ckpt.write_checkpoint(out, f"step-{step:06d}", sd, _run_config(prep, step, stage), train_state)
        ckpt.prune_checkpoints(out, prep.recipe.checkpoint_keep)
    dist_.barrier(ctx)


def _last_good(out: Path) -> str:
    latest = ckpt.latest_checkpoint(out)
    where = f"the last good checkpoint is {latest} (kept)" if latest else "no checkpoint was written yet"
    return f"{where}; lower the learning rate or set optimizer.grad_clip > 0, then start again or --resume"


def _check_finite_loss(terms: Mapping[str, torch.Tensor], step: int, stage: str, out: Path,
                       ctx: dist_.DistContext) -> None:
    """Stop (on every rank together) before a NaN/inf loss reaches the weights."""
    finite = torch.isfinite(terms["loss"].detach()).all().to(torch.float32).reshape(1)
    if ctx.enabled:
        import torch.distributed as tdist

        tdist.all_reduce(finite, op=tdist.ReduceOp.MIN)
    if bool(finite.item()):
        return
    vals = ", ".join(f"{k}={float(v.detach()):.4g}" for k, v in terms.items())
    raise TrainingDiverged(f"training diverged at step {step} ({stage}): loss is not finite ({vals}); "
                           f"{_last_good(out)}")


class _Progress:
    """rich progress bar: stage, step, loss terms, steps/s, ETA (rank 0, CLI only)."""

    def __init__(self, total: int, start: int, enabled: bool):
        self.enabled = enabled
        if not enabled:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self.p = Progress(TextColumn("[bold]{task.fields[stage]}"), BarColumn(bar_width=24), MofNCompleteColumn(),
                          TextColumn("{task.fields[terms]}"), TextColumn("{task.fields[rate]}"),
                          TimeRemainingColumn())
        self.p.start()
        self.task = self.p.add_task("train", total=total, completed=start, stage="", terms="", rate="")

    def stage(self, name: str) -> None:
        if self.enabled:
            self.p.update(self.task, stage=name)

    def update(self, step: int, rec: dict | None) -> None:
        if not self.enabled:
            return
        fields = {}
        if rec is not None:
            fields["terms"] = " ".join(f"{k}={rec[k]:.3f}" for k in ("loss", "act", "phy") if k in rec)
            fields["rate"] = f"{rec['steps_per_s']:.1f} it/s"
        self.p.update(self.task, completed=step, **fields)

    def close(self) -> None:
        if self.enabled:
            self.p.stop()
