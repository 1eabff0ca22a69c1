"""Recipes: the TOML files in recipes/ as typed dataclasses, with ``key=value`` overrides.

A recipe fixes everything a run needs besides the data: expert and size, backbone,
modalities, variant, the two stages (steps, lr, warmup, which groups freeze), optimiser,
batch size, lambda_phy, seed, logging/checkpoint cadence.  Overrides use dotted keys and
TOML values (``stage2.steps=500``, ``modalities=["torque"]``, ``one_stage=true``); an
unknown key is an error naming it, the known keys and the closest match.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import json
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

VARIANTS = ("moss", "single_stream", "base")
STRATEGIES = ("ddp", "fsdp")
SCHEDULES = ("cosine", "constant")
STREAM_INITS = ("random", "expert")  # the paper's random streams | copies of the action member


class RecipeError(ValueError):
    """A recipe or override that cannot run; the message names the key and allowed values."""


@dataclass
class StageConfig:
    """One training stage.  steps = optimiser steps; warmup = linear warmup steps, then cosine."""

    steps: int = 1000
    lr: float = 1e-4
    warmup: int = 100
    freeze_backbone: bool = True


@dataclass
class OptimizerConfig:
    """AdamW(betas, weight_decay); ``schedule`` cosine-to-zero after warmup or constant."""

    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.0
    schedule: str = "cosine"
    grad_clip: float = 1.0
    eps: float = 1e-8


@dataclass
class DistributedConfig:
    """Used when launched under torchrun (WORLD_SIZE > 1).  backend "auto": nccl on GPU, gloo on CPU."""

    strategy: str = "ddp"
    backend: str = "auto"


@dataclass
class Recipe:
    name: str = "custom"
    expert: str = "gr00t_n15"
    size: str = "small"
    backbone: str = "lowdim"
    embodiment: str = ""  # "" = from the data: the dataset's robot_type, when registered under that name
    modalities: list[str] = field(default_factory=lambda: ["tactile", "torque"])
    variant: str = "moss"
    future_prediction: bool = True
    shared_tau: bool = True
    fused_streams: bool = False  # streams of equal shapes as one batched computation (same weights)
    silent_start: bool = False  # beyond the paper: streams' read gates start closed
    stream_width: int = 0  # beyond the paper: residual width of each stream, 0 = the expert's
    one_stage: bool = False
    stage1_action_loss: bool = False  # beyond the paper: stage 1 on L_act + lambda_phy L_phy, the expert still frozen
    stage1: StageConfig = field(default_factory=StageConfig)
    stage2: StageConfig = field(default_factory=StageConfig)
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    distributed: DistributedConfig = field(default_factory=DistributedConfig)
    batch_size: int = 32
    lambda_phy: float = 0.1
    modality_dropout: float = 0.0
    seed: int = 0
    draw_seed: int = -1  # the training draws (batches, dropouts, flow noise) from their own seed; -1: from seed
    stream_init: str = "random"  # "random" (the paper) | "expert": stream members start as copies of the action member
    checkpoint_every: int = 1000
    checkpoint_keep: int = 2  # newest step checkpoints kept; >= 2 leaves a fallback if the latest is damaged
    log_every: int = 10
    validation_episodes: float = 0.0  # fraction of each task's episodes held out for validation; 0 = none
    validation_every: int = 0  # validation loss on the held-out episodes every K steps (and at stage ends); 0 = off
    validation_frames: int = 256  # held-out frames the validation loss averages over (evenly spaced)
    task_repeats: dict[str, int] = field(default_factory=dict)  # {dataset task string: k}: its frames drawn k x per epoch
    init_from: str = ""  # a (base) run's checkpoint: load its expert. and backbone. tensors
    weights: str = ""  # a released expert checkpoint (file, shards, folder): as `moss build --weights`
    device: str = "auto"  # "auto" | "cpu" | "cuda"
    cpu_threads: int = 0  # torch intra-op threads on CPU; 0 keeps torch's default
    backbone_kwargs: dict[str, Any] = field(default_factory=dict)
    expert_overrides: dict[str, Any] = field(default_factory=dict)
    description: str = ""

    # -- derived ---------------------------------------------------------------------------
    @property
    def draws(self) -> int:
        """The seed of the training draws: batch order, modality dropout, flow noise (eps, tau)
        and the layers' dropout.  ``seed`` alone fixes the initial weights."""
        return self.seed if self.draw_seed < 0 else self.draw_seed

    def stages(self, has_phy: bool = True) -> list[tuple[str, StageConfig, bool, bool]]:
        """[(name, config, train_expert, use_action_loss)] in order, after the switches.

        two-stage:  ("stage1", stage1, expert frozen, L_phy), ("stage2", stage2, all, L)
        one_stage:  ("joint", stage2 with steps = stage1.steps + stage2.steps, all, L)
        base:       stage 1 skipped (there is nothing new to align).
        no L_phy (future_prediction=False, single_stream): stage 1 still trains only the new
                    physical parameters with the expert frozen, on L_act, so the ablation
                    changes one thing (the prediction objective) and keeps the step budget.
        stage1_action_loss (beyond the paper): stage 1 trains the streams on L, the expert
                    still frozen, so what a stream writes is read by the expert from the start.
        """
        if self.one_stage:
            joint = dataclasses.replace(self.stage2, steps=self.stage1.steps + self.stage2.steps)
            return [("joint", joint, True, True)]
        skip1 = self.variant == "base" or self.stage1.steps == 0
        out = [] if skip1 else [("stage1", self.stage1, False, not has_phy or self.stage1_action_loss)]
        return out + [("stage2", self.stage2, True, True)]

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["optimizer"]["betas"] = list(self.optimizer.betas)
        return d

    def validate(self) -> "Recipe":
        if self.variant not in VARIANTS:
            raise RecipeError(f"variant '{self.variant}' not in {', '.join(VARIANTS)}")
        if self.distributed.strategy not in STRATEGIES:
            raise RecipeError(f"distributed.strategy '{self.distributed.strategy}' not in {', '.join(STRATEGIES)}")
        if self.optimizer.schedule not in SCHEDULES:
            raise RecipeError(f"optimizer.schedule '{self.optimizer.schedule}' not in {', '.join(SCHEDULES)}")
        if len(self.optimizer.betas) != 2:
            raise RecipeError(f"optimizer.betas must be two numbers, got {self.optimizer.betas}")
        for key, v in (("batch_size", self.batch_size), ("checkpoint_every", self.checkpoint_every),
                       ("checkpoint_keep", self.checkpoint_keep), ("log_every", self.log_every)):
            if v < 1:
                raise RecipeError(f"{key} must be >= 1, got {v}")
        for s in ("stage1", "stage2"):
            st = getattr(self, s)
            if st.steps < 0 or st.warmup < 0 or st.lr <= 0:
                raise RecipeError(f"{s}: steps and warmup must be >= 0 and lr > 0, got {st}")
        if self.draw_seed < -1:
            raise RecipeError(f"draw_seed must be >= 0, or -1 to draw from seed, got {self.draw_seed}")
        if self.stream_init not in STREAM_INITS:
            raise RecipeError(f"stream_init '{self.stream_init}' not in {', '.join(STREAM_INITS)}")
        copy = "stream_init \"expert\" copies the action member into the decoupled streams at the expert's width"
        if self.stream_init == "expert" and self.variant != "moss":
            raise RecipeError(f"{copy}; variant '{self.variant}' has no decoupled streams")
        if self.stream_init == "expert" and self.stream_width:
            raise RecipeError(f"{copy}; stream_width must stay 0")
        if self.stream_width < 0:
            raise RecipeError(f"stream_width must be >= 0 (0 = the expert's width), got {self.stream_width}")
        if self.variant == "single_stream" and (self.silent_start or self.stream_width):
            raise RecipeError("silent_start and stream_width shape the decoupled streams; variant 'single_stream' "
                              "has none (use variant \"moss\" or leave them off)")
        if self.stage1_action_loss and (self.one_stage or self.variant == "base"):
            raise RecipeError("stage1_action_loss changes stage 1's loss; "
                              + ("one_stage=true has no stage 1" if self.one_stage else "variant 'base' skips stage 1"))
        if not 0.0 <= self.validation_episodes < 1.0:
            raise RecipeError(f"validation_episodes must be in [0, 1) (a fraction of each task's episodes), "
                              f"got {self.validation_episodes}")
        if self.validation_every < 0 or self.validation_frames < 1:
            raise RecipeError(f"validation_every must be >= 0 and validation_frames >= 1, got "
                              f"{self.validation_every} and {self.validation_frames}")
        if self.validation_every and not self.validation_episodes:
            raise RecipeError("validation_every needs held-out episodes: set validation_episodes to a fraction in "
                              "(0, 1), e.g. 0.1")
        bad = {t: k for t, k in self.task_repeats.items() if isinstance(k, bool) or not isinstance(k, int) or k < 1}
        if bad:
            raise RecipeError(f"task_repeats: each value must be an integer >= 1 (how many times an epoch holds that "
                              f"task's frames), got {bad}")
        if not 0.0 <= self.modality_dropout < 1.0:
            raise RecipeError(f"modality_dropout must be in [0, 1), got {self.modality_dropout}")
        if self.weights and self.init_from:
            raise RecipeError("weights and init_from both set; choose one: weights= a released expert checkpoint, "
                              "init_from= a moss run")
        if self.variant == "base" and self.modalities:
            self.modalities = []  # the base policy has no streams; the list is ignored
        if self.variant != "base" and not self.modalities:
            raise RecipeError(f"variant '{self.variant}' needs at least one modality (or use variant=\"base\")")
        return self


# ---------------------------------------------------------------------------------------------
# from dicts / files, with type checks
# ---------------------------------------------------------------------------------------------
_SECTIONS = {"stage1": StageConfig, "stage2": StageConfig, "optimizer": OptimizerConfig,
             "distributed": DistributedConfig}


def known_keys() -> list[str]:
    keys = []
    for f in dataclasses.fields(Recipe):
        if f.name in _SECTIONS:
            keys.extend(f"{f.name}.{g.name}" for g in dataclasses.fields(_SECTIONS[f.name]))
        else:
            keys.append(f.name)
    return keys


def _unknown(key: str) -> RecipeError:
    keys = known_keys()
    close = difflib.get_close_matches(key, keys, n=1, cutoff=0.5)
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    return RecipeError(f"unknown recipe key '{key}'{hint}; known keys: {', '.join(keys)}")


def _coerce(key: str, value: Any, default: Any) -> Any:
    """Check ``value`` against the type of the field's default; ints are accepted for floats."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise RecipeError(f"recipe key '{key}' must be true or false, got {value!r}")
        return value
    if isinstance(default, int) and not isinstance(default, bool):
        if isinstance(value, bool) or not isinstance(value, int):
            raise RecipeError(f"recipe key '{key}' must be an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise RecipeError(f"recipe key '{key}' must be a number, got {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise RecipeError(f"recipe key '{key}' must be a string, got {value!r}")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)):
            raise RecipeError(f"recipe key '{key}' must be a list, got {value!r}")
        return tuple(float(v) for v in value)
    if isinstance(default, list):
        if isinstance(value, str):  # modalities="tactile,torque"
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise RecipeError(f"recipe key '{key}' must be a list, got {value!r}")
        return list(value)
    if isinstance(default, dict):
        if not isinstance(value, Mapping):
            raise RecipeError(f"recipe key '{key}' must be a table, got {value!r}")
        return dict(value)
    return value


def recipe_from_dict(data: Mapping[str, Any], name: str = "custom") -> Recipe:
    recipe = Recipe(name=name)
    apply_dict(recipe, data)
    return recipe


def apply_dict(recipe: Recipe, data: Mapping[str, Any], prefix: str = "") -> None:
    for key, value in data.items():
        full = f"{prefix}{key}"
        if not prefix and key in _SECTIONS:
            if not isinstance(value, Mapping):
                raise RecipeError(f"recipe key '{key}' must be a table ([{key}]), got {value!r}")
            apply_dict(getattr(recipe, key), value, prefix=f"{key}.")
            continue
        target = recipe
        if not hasattr(target, key) or key.startswith("_") or callable(getattr(type(target), key, None)):
            raise _unknown(full)
        setattr(target, key, _coerce(full, value, getattr(target, key)))


def parse_override(text: str) -> tuple[str, Any]:
    """``stage2.steps=500`` -> ("stage2.steps", 500); the value is read as TOML, then JSON, else as a string."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise RecipeError(f"override '{text}' is not KEY=VALUE (e.g. stage2.steps=500)")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        try:
            value = json.loads(raw)  # expert_overrides={"horizon": 8}
        except ValueError:
            value = raw  # bare words: expert=pi0
    return key, value


def apply_overrides(recipe: Recipe, overrides: list[str] | Mapping[str, Any] | None) -> Recipe:
    """Apply dotted-key overrides in place (validated afterwards by the caller)."""
    items = overrides.items() if isinstance(overrides, Mapping) else [parse_override(o) for o in overrides or []]
    for key, value in items:
        head, _, tail = key.partition(".")
        if tail:
            if head not in _SECTIONS:
                raise _unknown(key)
            apply_dict(recipe, {head: {tail: value}})
        else:
            if key in _SECTIONS:
                raise RecipeError(f"override '{key}' names a table; set one of its keys, e.g. {key}.steps=...")
            apply_dict(recipe, {key: value})
    return recipe


def recipe_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("recipes").iterdir() if p.name.endswith(".toml"))


def load_recipe(name_or_path: str | Path | Recipe, overrides: list[str] | Mapping[str, Any] | None = None) -> Recipe:
    """A shipped recipe by name (recipes/<name>.toml) or a TOML path, with overrides applied."""
    if isinstance(name_or_path, Recipe):
        recipe = copy.deepcopy(name_or_path)
    else:
        text_path = str(name_or_path)
        path = Path(text_path)
        if text_path.endswith(".toml") or path.is_file():
            if not path.is_file():
                raise RecipeError(f"recipe file {path} does not exist")
            data, name = tomllib.loads(path.read_text()), path.stem
        else:
            names = recipe_names()
            if text_path not in names:
                close = difflib.get_close_matches(text_path, names, n=1)
                hint = f" (did you mean '{close[0]}'?)" if close else ""
                raise RecipeError(f"unknown recipe '{text_path}'{hint}; shipped recipes: {', '.join(names)}")
            data = tomllib.loads(resources.files("recipes").joinpath(f"{text_path}.toml").read_text())
            name = text_path
        recipe = recipe_from_dict({k: v for k, v in data.items() if k != "name"}, name=data.get("name", name))
    apply_overrides(recipe, overrides)
    return recipe.validate()
