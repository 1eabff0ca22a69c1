"""`moss experiment CONFIG`: the paper's tables re-run in simulation, resumable.

    collect  -> OUT/data                      (scripted experts, all tasks, one LeRobot dataset)
    budget   -> OUT/runs/budget/*, OUT/budget.json   (pilot runs; the steps from validation loss, see budget.py)
    pretrain -> OUT/runs/pretrain_<expert>    (base policy: backbone + expert, no streams)
    finetune -> OUT/runs/<variant>_s<seed>    (every variant, init_from the pretrained base)
    evaluate -> OUT/results/<row>__s<seed>__<task>.json   (held-out seeds)
    report   -> OUT/results.md, results.json, plots/*.png, recordings/*.rrd

Every job writes its output atomically and is skipped when the output exists, so re-running
the same command resumes: a half-finished training run continues from its last checkpoint.
``--until PHASE`` stops after that phase; the same command without it goes on from there.
Jobs run in ``workers`` processes (one torch thread each), started once and kept across
the phases (``JobPool``).

Steps: with a ``[budget]`` table every training run holds out the same validation episodes,
the budget phase chooses pretraining and stage 1 / stage 2 steps per expert from pilot runs'
validation curves and writes OUT/budget.json, and the later phases read it (they refuse to
start without it).  Without ``[budget]`` the config fixes the steps explicitly
(``[pretrain] steps``, ``[finetune] stage1_steps`` / ``stage2_steps``).

Experts: ``[experts.NAME] recipe = "sim_gr00t_small"`` names the training recipe of every run of
that expert; ``overrides = {expert_overrides = {cond_dim = 128, ...}}`` (recipe keys) are applied to
all of them, pretraining and fine-tunes alike, so the fine-tunes load the pretrained weights into the
same model.  Keys the experiment sets per phase (variant, modalities, seed, steps, init_from, the
validation split) are refused there; a variant's own keys still win on its fine-tunes.

Follow-ups: ``extends = "sim_three_norm"`` starts from that config; this file's tables update its
tables key by key, and lists and values replace its own (``read_config``).
"""

from __future__ import annotations

import copy
import filecmp
import json
import os
import time
import tomllib
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from rich.console import Console

from moss_core.io import atomic_write_json, atomic_write_text

console = Console()

KNOWN_TOP = {"name", "description", "tasks", "workers", "collect", "budget", "pretrain", "finetune", "eval",
             "experts", "variants", "tables", "quick", "decisions"}
VARIANT_KEYS = {"name", "expert", "variant", "modalities", "seeds", "conditions", "one_stage", "future_prediction",
                "modality_dropout", "shared_tau", "lambda_phy", "silent_start", "stream_width",
                "stage1_action_loss", "draw_seed", "stream_init"}
COLLECT_KEYS = {"episodes", "seed", "quiet_at_object"}
EXPERT_KEYS = {"recipe", "overrides"}
# recipe keys the experiment sets itself for each phase: [experts.X] overrides may not set them
PHASE_KEYS = {"variant", "modalities", "seed", "stage1.steps", "stage2.steps", "stage2.lr", "init_from",
              "validation_episodes", "validation_every", "validation_frames"}
BUDGET_KEYS = {"pilots", "validation_episodes", "validation_every", "validation_frames", "window", "min_improvement",
               "pretrain_max_steps", "stage1_max_steps", "stage2_max_steps"}
EXPLICIT_STEPS = (("pretrain", "steps"), ("finetune", "stage1_steps"), ("finetune", "stage2_steps"))
PHASES = ("collect", "budget", "pretrain", "finetune", "evaluate")  # --until stops after one (the report is last)


class ExperimentError(ValueError):
    pass


@dataclass(frozen=True)
class Variant:
    name: str
    expert: str
    variant: str = "moss"
    modalities: tuple[str, ...] = ()
    seeds: tuple[int, ...] = (0,)
    conditions: tuple[str, ...] = ()
    overrides: dict[str, Any] = field(default_factory=dict)

    def run_name(self, seed: int) -> str:
        return f"{self.name}_s{seed}"


@dataclass
class Experiment:
    config: dict[str, Any]
    out: Path
    variants: list[Variant]
    pilots: list[Variant] = field(default_factory=list)  # [budget] pilots (also when --quick leaves them out)
    until: str = ""  # stop after this phase (PHASES); "" runs them all and the report

    @property
    def tasks(self) -> list[str]:
        return list(self.config["tasks"])

    @property
    def workers(self) -> int:
        return int(self.config.get("workers", 2))


# ---------------------------------------------------------------------------------- config
def _config_path(name: str | Path, beside: Path | None = None) -> Path:
    """A config by path (relative to ``beside``, the file that names it, when given) or shipped name."""
    path = Path(name)
    if beside is not None and not path.is_absolute() and (beside / path).is_file():
        return beside / path
    if path.is_file():
        return path
    from recipes import path as recipe_path

    try:
        return recipe_path(path)
    except FileNotFoundError as exc:
        raise ExperimentError(str(exc)) from None


def read_config(path: Path, chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    """The experiment TOML at ``path`` with ``extends = "BASE"`` resolved: BASE's config (a shipped name
    or a path beside this file, itself resolved the same way), each of whose tables ([collect],
    [eval], [experts], ...) this file's table of the same name updates key by key (an expert, a
    key, a list such as ``tasks`` or ``variants`` is replaced whole); ``name`` is this file's own,
    or its stem."""
    try:
        cfg = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ExperimentError(f"{path}: not valid TOML: {exc}") from None
    unknown = set(cfg) - KNOWN_TOP - {"extends"}
    if unknown:
        raise ExperimentError(f"{path}: unknown key(s) {sorted(unknown)}; known: {', '.join(sorted(KNOWN_TOP | {'extends'}))}")
    base_name = cfg.pop("extends", None)
    if base_name is None:
        return cfg
    if not isinstance(base_name, str):
        raise ExperimentError(f"{path}: extends must be a config's name or path, got {base_name!r}")
    base_path = _config_path(base_name, path.parent)
    seen = chain + (path.resolve(),)
    if base_path.resolve() in seen:
        raise ExperimentError(f"{path}: extends makes a cycle: {' -> '.join(str(p) for p in seen + (base_path,))}")
    merged = read_config(base_path, seen)
    for key, value in cfg.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    merged["name"] = cfg.get("name", path.stem)
    if "description" not in cfg:  # the base's describes the base
        merged.pop("description", None)
    return merged


def load_experiment(path: str | Path, out: str | Path, quick: bool = False, until: str = "") -> Experiment:
    path = _config_path(path)
    cfg = copy.deepcopy(read_config(path))
    if until and until not in PHASES:
        raise ExperimentError(f"--until {until}: not a phase; the phases are {', '.join(PHASES)}")
    if until == "budget" and "budget" not in cfg:
        raise ExperimentError(f"--until budget: {path} has no [budget] table (its steps are fixed explicitly)")
    keep_variants, quick_seeds = None, None
    if quick:
        for key, value in cfg.get("quick", {}).items():
            if key == "variants":
                keep_variants = list(value)
            elif key == "seeds":
                quick_seeds = tuple(value)
            elif isinstance(value, dict):  # TOML reads `eval.episodes = 10` as {"eval": {"episodes": 10}}
                cfg.setdefault(key, {}).update(value)
            else:
                cfg[key] = value
    unknown = set(cfg.get("collect", {})) - COLLECT_KEYS
    if unknown:
        raise ExperimentError(f"[collect]: unknown key(s) {sorted(unknown)}; known: {', '.join(sorted(COLLECT_KEYS))}")
    _check_episodes(cfg)
    _check_quiet_at_object(cfg)
    for name, table in cfg.get("experts", {}).items():
        _check_expert(name, table)
    variants, every = [], {}
    for raw in cfg.get("variants", []):
        unknown = set(raw) - VARIANT_KEYS
        if unknown:
            raise ExperimentError(f"variant {raw.get('name', '?')}: unknown key(s) {sorted(unknown)}; "
                                  f"known: {', '.join(sorted(VARIANT_KEYS))}")
        if raw["expert"] not in cfg.get("experts", {}):
            raise ExperimentError(f"variant {raw['name']}: expert '{raw['expert']}' has no [experts.{raw['expert']}] recipe")
        v = Variant(
            name=raw["name"], expert=raw["expert"], variant=raw.get("variant", "moss"),
            modalities=tuple(raw.get("modalities", ())), seeds=tuple(raw.get("seeds", (0,))),
            conditions=tuple(raw.get("conditions", ())),
            overrides={k: raw[k] for k in raw if k not in {"name", "expert", "variant", "modalities", "seeds", "conditions"}},
        )
        if quick_seeds is not None:
            v = Variant(v.name, v.expert, v.variant, v.modalities, quick_seeds[: len(v.seeds)] or quick_seeds,
                        v.conditions, v.overrides)
        every[v.name] = v
        if keep_variants is None or v.name in keep_variants:
            variants.append(v)
    names = [v.name for v in variants]
    if len(set(names)) != len(names):
        raise ExperimentError(f"duplicate variant names in {path}")
    _check_budget(cfg, path, list(every))
    pilots = [every[n] for n in cfg.get("budget", {}).get("pilots", [])]
    for cond in (c for v in variants for c in v.conditions):
        kind, _, mod = cond.partition(":")
        if kind not in ("dead", "zero") or not mod:
            raise ExperimentError(f"condition '{cond}' must be 'dead:<modality>' or 'zero:<modality>'")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "experiment.toml", path.read_text())  # the run's config, kept beside its results
    atomic_write_text(out / "experiment.resolved.json", json.dumps({"quick": quick, "config": cfg}, indent=2, default=str))
    return Experiment(cfg, out, variants, pilots, until)


def _check_budget(cfg: dict[str, Any], path: Path, all_names: list[str]) -> None:
    """[budget] keys known and complete, pilots named among the variants, and the steps fixed
    in exactly one place: by the budget phase or explicitly."""
    b = cfg.get("budget")
    explicit = [f"{sec}.{key}" for sec, key in EXPLICIT_STEPS if key in cfg.get(sec, {})]
    if b is None:
        missing = [f"{sec}.{key}" for sec, key in EXPLICIT_STEPS if key not in cfg.get(sec, {})]
        if missing:
            raise ExperimentError(f"{path}: without a [budget] table the steps must be fixed explicitly; missing "
                                  f"{', '.join(missing)}")
        return
    if explicit:
        raise ExperimentError(f"{path}: [budget] chooses the steps from validation loss, so {', '.join(explicit)} "
                              "must not be set too (remove one of them)")
    unknown, missing = set(b) - BUDGET_KEYS, BUDGET_KEYS - set(b)
    if unknown or missing:
        raise ExperimentError(f"{path}: [budget] unknown key(s) {sorted(unknown)}, missing key(s) {sorted(missing)}; "
                              f"keys: {', '.join(sorted(BUDGET_KEYS))}")
    for name in b["pilots"]:
        if name not in all_names:
            raise ExperimentError(f"[budget] pilot '{name}' is no variant; variants: {', '.join(all_names)}")
    if not 0 < float(b["validation_episodes"]) < 1 or int(b["validation_every"]) < 1:
        raise ExperimentError(f"[budget] validation_episodes must be in (0, 1) and validation_every >= 1, got "
                              f"{b['validation_episodes']} and {b['validation_every']}")


# ---------------------------------------------------------------------------------- jobs
def _worker_init() -> None:
    import logging

    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("MUJOCO_GL", "egl")
    # robosuite warns per env about controller parts a Panda does not have; keep the bar readable
    from robosuite.utils.log_utils import ROBOSUITE_DEFAULT_LOGGER

    ROBOSUITE_DEFAULT_LOGGER.setLevel(logging.ERROR)


def _check_episodes(cfg: dict[str, Any]) -> None:
    """[collect] episodes: demonstrations per task, one integer for every task or a table naming each."""
    episodes, tasks = cfg.get("collect", {}).get("episodes"), list(cfg.get("tasks", []))
    counts = episodes if isinstance(episodes, dict) else {t: episodes for t in tasks}
    missing, extra = [t for t in tasks if t not in counts], sorted(set(counts) - set(tasks))
    if missing or extra:
        raise ExperimentError(f"[collect] episodes = {{...}} must name each of the config's tasks ({', '.join(tasks)}): "
                              + "; ".join([f"missing {', '.join(missing)}"] * bool(missing)
                                          + [f"not a task of this config: {', '.join(extra)}"] * bool(extra)))
    bad = {t: n for t, n in counts.items() if isinstance(n, bool) or not isinstance(n, int) or n < 1}
    if bad:
        raise ExperimentError(f"[collect] episodes must be an integer >= 1, or a table of them by task; got {bad}")


def _check_quiet_at_object(cfg: dict[str, Any]) -> None:
    """[collect] quiet_at_object: a bool, and only with tasks whose expert has it (the grasp tasks)."""
    quiet = cfg.get("collect", {}).get("quiet_at_object")
    if quiet is None:
        return
    if not isinstance(quiet, bool):
        raise ExperimentError(f"[collect] quiet_at_object must be true or false, got {quiet!r}")
    from moss_plugins.sim.demonstrators import grasp_tasks

    others = [t for t in cfg.get("tasks", []) if t not in grasp_tasks()]
    if others:
        raise ExperimentError(f"[collect] quiet_at_object exists for {', '.join(grasp_tasks())}, not {', '.join(others)}")


def _check_expert(name: str, table: Any) -> None:
    """[experts.NAME]: a recipe, and optional overrides that every training run of it applies
    (pretraining and fine-tunes alike, so they agree on the model), checked against the recipe now."""
    from moss_core.recipe import load_recipe
    from moss_core.recipe.schema import RecipeError

    if not isinstance(table, dict) or "recipe" not in table:
        raise ExperimentError(f"[experts.{name}] needs recipe = \"<recipe name or TOML path>\"")
    unknown = set(table) - EXPERT_KEYS
    if unknown:
        raise ExperimentError(f"[experts.{name}]: unknown key(s) {sorted(unknown)}; known: {', '.join(sorted(EXPERT_KEYS))}")
    overrides = table.get("overrides", {})
    if not isinstance(overrides, dict):
        raise ExperimentError(f"[experts.{name}] overrides must be a table of recipe keys, got {overrides!r}")
    clash = sorted(set(overrides) & PHASE_KEYS)
    if clash:
        raise ExperimentError(f"[experts.{name}] overrides set {', '.join(clash)}, which the experiment sets per phase "
                              "([pretrain], [finetune], the variants)")
    try:
        load_recipe(table["recipe"], overrides)
    except RecipeError as exc:
        raise ExperimentError(f"[experts.{name}]: {exc}") from None


def expert_overrides(cfg: dict[str, Any], expert: str) -> dict[str, Any]:
    """[experts.NAME] overrides: what every training run of that expert sets ({} without)."""
    return dict(cfg["experts"][expert].get("overrides", {}))


def collect_job(tasks: list[str], episodes: int | dict[str, int], seed: int, out: str,
                quiet_at_object: bool | None = None) -> dict[str, Any]:
    """All tasks into one dataset (appending task after task); skipped tasks already there.
    ``episodes``: demonstrations per task (one count, or {task: count}); task i collects from
    seed + 10000 i, so a task's first N demonstrations do not depend on how many it collects.
    ``quiet_at_object``: collect.collect's, for every task."""
    from moss_plugins.sim.collect import collect

    summary = {}
    done_file = Path(out + ".tasks.json")
    done = json.loads(done_file.read_text()) if done_file.exists() else {}
    for i, task in enumerate(tasks):
        if task in done:
            summary[task] = done[task]
            continue
        count = episodes[task] if isinstance(episodes, dict) else episodes
        result = collect(task, count, out, seed=seed + 10_000 * i, append=Path(out, "meta", "info.json").exists(),
                         quiet_at_object=quiet_at_object)
        done[task] = summary[task] = result
        atomic_write_text(done_file, json.dumps(done, indent=2, default=str))
    return summary


def train_job(recipe: str, data: str, out: str, overrides: dict[str, Any]) -> str:
    """One training run; resumes a run directory that holds checkpoints but no final/.  A run
    directory trained with other settings than the config asks for now is an error (never
    silently reused)."""
    from moss_core.recipe import load_recipe, train
    from moss_core.recipe.schema import Recipe

    out_p = Path(out)
    args = [f"{k}={json.dumps(v)}" for k, v in overrides.items()]
    if (out_p / "run.json").exists():
        default = Recipe().to_dict()  # a key the run predates had its default value then
        saved = {**default, **json.loads((out_p / "run.json").read_text())["recipe"]}
        wanted = load_recipe(recipe, args).to_dict()
        differ = sorted(k for k in wanted if k != "name" and saved.get(k) != wanted[k]
                        and not (k == "init_from" and same_weights(saved[k], wanted[k])))
        if differ:
            raise ExperimentError(f"{out} was trained with other settings ({', '.join(differ)}); "
                                  "delete it or use another --out")
    if (out_p / "final").exists():
        return out
    resume = out_p.exists() and any(out_p.iterdir())
    train(recipe if not resume else None, data if not resume else None, out, None if resume else args, resume=resume)
    return out


def same_weights(a: str, b: str) -> bool:
    """Two init_from checkpoints hold the same weights (byte-identical model.safetensors): an
    experiment directory copied or moved elsewhere keeps its fine-tunes, whose run.json still names
    the pretraining under the old path."""
    fa, fb = Path(a) / "model.safetensors", Path(b) / "model.safetensors"
    return bool(a and b) and fa.is_file() and fb.is_file() and filecmp.cmp(fa, fb, shallow=False)


def eval_job(checkpoint: str, task: str, episodes: int, seed: int, n_action_steps: int, condition: str,
             out: str, rerun: str | None = None) -> dict[str, Any]:
    from moss_core.policy import MossPolicy
    from moss_plugins.sim.evaluate import evaluate

    kind, _, mod = condition.partition(":")
    dead, zero = ((mod,) if kind == "dead" else ()), ((mod,) if kind == "zero" else ())
    policy = MossPolicy.from_checkpoint(checkpoint)
    if rerun is not None:
        from moss_plugins.sim.recording import record_episode

        result = record_episode(policy, task, seed, rerun, n_action_steps, dead, zero)
    else:
        result = evaluate(policy, task, episodes, seed=seed, n_action_steps=n_action_steps, dead=dead, zero=zero)
    atomic_write_text(out, json.dumps(result, indent=2, default=str))
    return result


# ---------------------------------------------------------------------------------- steps
BUDGET_FILE = "budget.json"


def validation_overrides(cfg: dict[str, Any]) -> dict[str, Any]:
    """The held-out split every training run of a budgeted experiment shares ({} without [budget])."""
    b = cfg.get("budget")
    if not b:
        return {}
    return {"validation_episodes": float(b["validation_episodes"]), "validation_every": int(b["validation_every"]),
            "validation_frames": int(b["validation_frames"])}


def pretrain_overrides(cfg: dict[str, Any], expert: str, steps: int) -> dict[str, Any]:
    return {**expert_overrides(cfg, expert), "variant": "base", "modalities": [], "stage2.steps": int(steps),
            "stage2.lr": float(cfg.get("pretrain", {}).get("lr", 1e-3)), "seed": 0, **validation_overrides(cfg)}


def finetune_overrides(cfg: dict[str, Any], v: Variant, seed: int, init: Path, stage1: int, stage2: int) -> dict[str, Any]:
    return {**expert_overrides(cfg, v.expert), "variant": v.variant, "modalities": list(v.modalities), "seed": seed,
            "stage1.steps": int(stage1), "stage2.steps": int(stage2), "init_from": str(init),
            **validation_overrides(cfg), **v.overrides}


def _budget_config(cfg: dict[str, Any]) -> dict[str, Any]:
    """What the budget depends on: a budget.json chosen under other settings is refused."""
    from moss_plugins.sim.experiment.budget import RULE

    return {"rule": RULE, "budget": cfg["budget"], "tasks": cfg["tasks"], "collect": cfg["collect"],
            "pretrain_lr": float(cfg.get("pretrain", {}).get("lr", 1e-3)),
            # an expert without overrides as before, so budget.json files chosen then still match
            "experts": {e: cfg["experts"][e]["recipe"] if not expert_overrides(cfg, e)
                        else {"recipe": cfg["experts"][e]["recipe"], "overrides": expert_overrides(cfg, e)}
                        for e in sorted(cfg["experts"])}}


def read_budget(exp: Experiment) -> dict[str, Any] | None:
    """OUT/budget.json, checked against the config (None when it is not there)."""
    path = exp.out / BUDGET_FILE
    if "budget" not in exp.config or not path.exists():
        return None
    doc = json.loads(path.read_text())
    if doc.get("config") != _budget_config(exp.config):
        raise ExperimentError(f"{path} was chosen under other settings than this config's [budget], tasks, collect or "
                              f"expert recipes; delete it and {exp.out / 'runs' / 'budget'} to choose again, or use "
                              "another --out")
    return doc


def training_steps(exp: Experiment) -> dict[str, dict[str, int]]:
    """{expert: {"pretrain", "stage1", "stage2"}}: from budget.json, or the config's explicit steps."""
    cfg = exp.config
    experts = sorted({v.expert for v in exp.variants})
    if "budget" not in cfg:
        ft = cfg["finetune"]
        return {e: {"pretrain": int(cfg["pretrain"]["steps"]), "stage1": int(ft["stage1_steps"]),
                    "stage2": int(ft["stage2_steps"])} for e in experts}
    doc = read_budget(exp)
    if doc is None:
        raise ExperimentError(f"{exp.out / BUDGET_FILE} is missing: the budget phase did not finish (a pilot run "
                              "failed, see above); pretraining, fine-tuning and evaluation need the steps it fixes")
    missing = [e for e in experts if e not in doc["experts"]]
    if missing:
        raise ExperimentError(f"{exp.out / BUDGET_FILE} has no steps for expert(s) {', '.join(missing)}; add a pilot "
                              "of each expert to [budget] pilots")
    return {e: {"pretrain": int(doc["experts"][e]["pretrain_steps"]), "stage1": int(doc["experts"][e]["stage1_steps"]),
                "stage2": int(doc["experts"][e]["stage2_steps"])} for e in experts}


def run_budget(exp: Experiment, data: Path, pool: JobPool, tick: Callable[[], None] | None = None) -> dict[str, Any]:
    """Pilot pretraining per expert (at pretrain_max_steps), pilot fine-tunes from it (at the
    stage maxima), the rule on their validation curves -> OUT/budget.json + plots/budget_<expert>.png.
    The pilots run on ``pool``, the experiment's workers."""
    from moss_core.recipe.validation import read_curve
    from moss_plugins.sim.experiment import budget as budget_
    from moss_plugins.sim.experiment.plots import plot_validation_curves

    doc = read_budget(exp)
    if doc is not None:
        return doc
    cfg, out, b = exp.config, exp.out, exp.config["budget"]
    root = out / "runs" / "budget"
    experts = sorted({v.expert for v in exp.pilots})
    pre = {e: root / f"pretrain_{e}" for e in experts}
    failed = []
    for what, jobs in (
        ("budget: pretrain pilots", [(f"pretrain_{e}", train_job, (cfg["experts"][e]["recipe"], str(data), str(pre[e]),
                                      pretrain_overrides(cfg, e, b["pretrain_max_steps"]))) for e in experts]),
        ("budget: fine-tune pilots", [(v.name, train_job, (cfg["experts"][v.expert]["recipe"], str(data),
                                       str(root / v.name), finetune_overrides(
                                           cfg, v, v.seeds[0], pre[v.expert] / "final", b["stage1_max_steps"],
                                           b["stage2_max_steps"]))) for v in exp.pilots]),
    ):
        results = pool.run(jobs, what, tick)
        failed += [f"{name} ({type(r).__name__}: {r})" for name, r in results.items() if isinstance(r, Exception)]
        if failed:
            raise ExperimentError(f"budget: pilot run(s) failed: {'; '.join(failed)}; {out / BUDGET_FILE} not written")
    doc = budget_.choose({e: read_curve(pre[e]) for e in experts},
                         {v.name: {"expert": v.expert, "variant": v.variant, "curve": read_curve(root / v.name)}
                          for v in exp.pilots}, int(b["window"]), float(b["min_improvement"]))
    doc["config"] = _budget_config(cfg)
    for e, info in doc["experts"].items():
        curves = {n: p["stage2"]["curve"] for n, p in info["pilots"].items()}
        plot_validation_curves(curves, out / "plots" / f"budget_{e}.png", f"pilot runs, {e}: stage 2",
                               "validation L_act", marks={"stage 2 steps": info["stage2_steps"]})
    atomic_write_json(out / BUDGET_FILE, doc)
    return doc


# ---------------------------------------------------------------------------------- phases
class PhaseTimings:
    """Wall seconds per phase in ``OUT/timings.json``, summed over the pieces of a resumed run.

    The running phase's time so far is written again after every finished job (``tick``), so a
    piece killed outright (SIGKILL at a session's end, where no ``finally`` runs) loses only the
    time since its last finished job, not the whole piece.
    """

    def __init__(self, path: Path):
        self.path = path
        self.seconds: dict[str, float] = json.loads(path.read_text()) if path.exists() else {}
        self._running: tuple[str, float, float] | None = None  # (phase, seconds before this piece, t0)

    def run(self, name: str, fn: Callable[[], Any]) -> Any:
        self._running = (name, self.seconds.get(name, 0.0), time.perf_counter())
        try:
            return fn()
        finally:  # also a stopped (Ctrl-C) piece of a resumed run counts
            self.tick()
            self._running = None

    def tick(self) -> None:
        """Write the running phase's time so far (a no-op outside a phase)."""
        if self._running is None:
            return
        name, before, t0 = self._running
        self.seconds[name] = before + time.perf_counter() - t0
        atomic_write_json(self.path, self.seconds)


class JobPool:
    """The experiment's worker processes (one torch thread each, ``_worker_init``), started once
    and kept across phases: every phase would otherwise pay each worker's start again (importing
    torch and robosuite, ~3 s of CPU) and robosuite's first model load (~2 s).  A pool that a
    crashed worker broke is replaced before the next phase, so one phase's crash does not fail
    the next; a stop (Ctrl-C) cancels the queued jobs (a re-run resumes)."""

    def __init__(self, workers: int):
        self.workers = workers
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self) -> JobPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close(cancel=exc[0] is not None)

    def close(self, cancel: bool = False) -> None:
        """Stop the workers once the jobs they hold are done; ``cancel``: the queued jobs never start.
        (It waits: an executor dropped right after ``shutdown(wait=False)`` is collected before its
        manager thread cancels anything, and then runs every queued job.)"""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=cancel)
            self._pool = None

    def run(self, jobs: list[tuple[str, Callable, tuple]], what: str,
            tick: Callable[[], None] | None = None) -> dict[str, Any]:
        """Run ``(name, fn, args)`` jobs; {name: result or the exception}.  ``tick`` is called
        after every finished job (PhaseTimings.tick)."""
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        results: dict[str, Any] = {}
        if not jobs:
            return results
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=self.workers, initializer=_worker_init)
        with Progress(TextColumn(f"[bold]{what}[/]"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      TextColumn("{task.description}"), console=console) as bar:
            task = bar.add_task("", total=len(jobs))
            futures = {self._pool.submit(fn, *args): name for name, fn, args in jobs}
            try:
                for fut in as_completed(futures):
                    name = futures[fut]
                    try:
                        results[name] = fut.result()
                    except Exception as exc:  # one failed job must not lose the others' work
                        results[name] = exc
                        console.print(f"[red]{what} job {name} failed:[/] {type(exc).__name__}: {exc}")
                    bar.update(task, advance=1, description=name)
                    if tick is not None:
                        tick()
            except BaseException:  # stopped (Ctrl-C): the queued jobs do not start; a re-run resumes
                self.close(cancel=True)
                raise
        if any(isinstance(r, BrokenProcessPool) for r in results.values()):
            self.close(cancel=True)  # a worker died: the next phase starts new ones
        return results


def run_experiment(exp: Experiment) -> Path:
    with JobPool(exp.workers) as pool:
        return _run_phases(exp, pool)


def _run_phases(exp: Experiment, pool: JobPool) -> Path:
    cfg, out = exp.config, exp.out
    timings = PhaseTimings(out / "timings.json")
    phase, tick = timings.run, timings.tick

    data = out / "data"
    c = cfg["collect"]
    console.rule("collect")
    collected = Path(str(data) + ".tasks.json")  # written by collect_job after each task
    done = set(json.loads(collected.read_text())) if collected.exists() else set()
    jobs = [] if done >= set(exp.tasks) else [
        ("dataset", collect_job, (exp.tasks, c["episodes"], int(c.get("seed", 0)), str(data), c.get("quiet_at_object")))]
    phase("collect", lambda: pool.run(jobs, "collect", tick))
    if exp.until == "collect":  # e.g. to set the dataset's statistics before training (docs/results.md)
        return data

    if "budget" in cfg:
        console.rule("budget: pilot runs, steps from validation loss")
        phase("budget", lambda: run_budget(exp, data, pool, tick))
        if exp.until == "budget":
            return out / "budget.json"
    steps = training_steps(exp)  # refuses without budget.json when the budget phase sets the steps

    experts = sorted({v.expert for v in exp.variants})
    console.rule("pretrain base policies")
    phase("pretrain", lambda: pool.run(
        [(f"pretrain_{e}", train_job, (cfg["experts"][e]["recipe"], str(data), str(out / "runs" / f"pretrain_{e}"),
          pretrain_overrides(cfg, e, steps[e]["pretrain"])))
         for e in experts], "pretrain", tick))
    if exp.until == "pretrain":
        return out / "runs"

    jobs = []
    for v in exp.variants:
        for seed in v.seeds:
            overrides = finetune_overrides(cfg, v, seed, out / "runs" / f"pretrain_{v.expert}" / "final",
                                           steps[v.expert]["stage1"], steps[v.expert]["stage2"])
            jobs.append((v.run_name(seed), train_job,
                         (cfg["experts"][v.expert]["recipe"], str(data), str(out / "runs" / v.run_name(seed)), overrides)))
    console.rule(f"fine-tune {len(jobs)} runs")
    phase("finetune", lambda: pool.run(jobs, "fine-tune", tick))
    if exp.until == "finetune":
        return out / "runs"

    ev = cfg["eval"]
    results_dir = out / "results"
    results_dir.mkdir(exist_ok=True)
    (out / "recordings").mkdir(exist_ok=True)
    jobs = []
    for v in exp.variants:
        for k, seed in enumerate(v.seeds):
            conditions = [""] + (list(v.conditions) if k == 0 else [])  # sensor failures: first seed
            for cond in conditions:
                row = v.name + (f"@{cond}" if cond else "")
                for task in exp.tasks:
                    target = results_dir / f"{row.replace(':', '-')}__s{seed}__{task}.json"
                    if target.exists():
                        continue
                    jobs.append((f"{row} s{seed} {task}", eval_job,
                                 (str(out / "runs" / v.run_name(seed) / "final"), task, int(ev["episodes"]),
                                  int(ev["seed"]), int(ev.get("n_action_steps", 8)), cond, str(target))))
    for name in ev.get("record", []):
        for v in (v for v in exp.variants if v.name == name):
            for task in exp.tasks:
                rrd = out / "recordings" / f"{v.name}__{task}.rrd"
                if not rrd.exists():
                    jobs.append((f"record {v.name} {task}", eval_job,
                                 (str(out / "runs" / v.run_name(v.seeds[0]) / "final"), task, 1, int(ev["seed"]),
                                  int(ev.get("n_action_steps", 8)), "", str(rrd) + ".json", str(rrd))))
    console.rule(f"evaluate {len(jobs)} jobs")
    phase("evaluate", lambda: pool.run(jobs, "evaluate", tick))
    if exp.until == "evaluate":
        return results_dir

    console.rule("report")
    from moss_plugins.sim.experiment.report import write_experiment_report

    return phase("report", lambda: write_experiment_report(exp, timings.seconds))
