"""Load and save pi0 weights in the LeRobot safetensors layout.

LeRobot's ``PI0Policy`` state dict (the ``lerobot/pi0*`` checkpoints) names the tensors moss
uses as follows (``<i>`` a layer index, ``<rest>`` one of ``self_attn.{q,k,v,o}_proj.weight``,
``mlp.{gate,up,down}_proj.weight``, ``input_layernorm.weight``,
``post_attention_layernorm.weight``):

    model.paligemma_with_expert.gemma_expert.model.layers.<i>.<rest>    -> action.blocks.<i>.<rest>
    model.paligemma_with_expert.gemma_expert.model.norm.weight          -> action.norm.weight
    <LM>.layers.<i>.<rest>                                              -> prefix.blocks.<i>.<rest>
    <LM>.norm.weight                                                    -> prefix.norm.weight
    model.{state_proj,action_in_proj,action_time_mlp_in,action_time_mlp_out,action_out_proj}.{weight,bias}
                                                                        -> action.<same>

where <LM>, the PaliGemma language model, depends on the transformers version that wrote it:

    "model_language_model"  model.paligemma_with_expert.paligemma.model.language_model   (transformers >= 4.52)
    "language_model_model"  model.paligemma_with_expert.paligemma.language_model.model   (older)

Everything else is skipped and reported: the SigLIP vision tower and the multi-modal
projector (the backbone's), the token embedding table ``embed_tokens`` (it embeds language
tokens, which is the backbone's job: moss's prefix member receives h_t already embedded)
and the LM heads.  Keys written without the leading ``model.`` (older exports) are accepted.

A path may be a ``.safetensors`` file, a shard index (``*.safetensors.index.json``) or a
folder holding either; ``config.json`` beside it (LeRobot's PI0Config) gives horizon, state
and action widths, step count and the Gemma variants.  Without it the dimensions are
inferred from tensor shapes (see ``infer_config``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open

from moss_core.experts.pi0.config import VARIANTS, GemmaConfig, PI0Config
from moss_core.io import CheckpointError, atomic_write_json, resolve_safetensors, write_sharded

ROOT = "model.paligemma_with_expert."
EXPERT = ROOT + "gemma_expert.model."
LM_LAYOUTS = {
    "model_language_model": ROOT + "paligemma.model.language_model.",
    "language_model_model": ROOT + "paligemma.language_model.model.",
}
DEFAULT_LAYOUT = "model_language_model"
PROJECTIONS = ("state_proj", "action_in_proj", "action_time_mlp_in", "action_time_mlp_out", "action_out_proj")


@dataclass
class LoadReport:
    """What a load did.  unused: group ('vision_tower', 'embed_tokens', ...) -> skipped keys."""

    path: str
    layout: str
    config_source: str  # "config.json" | "shapes"
    loaded: int
    unused: dict[str, list[str]] = field(default_factory=dict)

    def __str__(self) -> str:
        return self.summary()

    def summary(self) -> str:
        lines = [f"pi0 checkpoint {self.path}: {self.loaded} tensors loaded, LM layout '{self.layout}', "
                 f"config from {self.config_source}"]
        for group, keys in sorted(self.unused.items()):
            lines.append(f"  skipped {len(keys):5d} {group} tensors (e.g. {keys[0]})")
        return "\n".join(lines)


# -- key mapping --------------------------------------------------------------------------

def checkpoint_key(moss_name: str, layout: str = DEFAULT_LAYOUT) -> str:
    """moss parameter name ('action.blocks.3.mlp.up_proj.weight') -> LeRobot key."""
    if layout not in LM_LAYOUTS:
        raise CheckpointError(f"unknown LM layout '{layout}'; layouts: {', '.join(LM_LAYOUTS)}")
    member, _, rest = moss_name.partition(".")
    base = {"prefix": LM_LAYOUTS[layout], "action": EXPERT}.get(member)
    if base is None:
        raise CheckpointError(f"parameter '{moss_name}' belongs to no pi0 member (prefix, action)")
    if rest.startswith("blocks."):
        return base + "layers." + rest[len("blocks."):]
    if rest == "norm.weight":
        return base + "norm.weight"
    if rest.split(".")[0] in PROJECTIONS and member == "action":
        return "model." + rest
    raise CheckpointError(f"parameter '{moss_name}' has no LeRobot pi0 name")


def _normalise(key: str) -> str:
    """Older exports drop the policy's leading 'model.'."""
    if key.startswith("paligemma_with_expert.") or key.split(".")[0] in PROJECTIONS:
        return "model." + key
    return key


def _unused_group(key: str) -> str:
    for group in ("vision_tower", "multi_modal_projector", "embed_tokens", "lm_head"):
        if f".{group}." in key or key.startswith(group + "."):
            return group
    return "other"


# -- reading ------------------------------------------------------------------------------

class _Tensors:
    """Lazy view of a (possibly sharded) safetensors checkpoint: normalised key -> shard."""

    def __init__(self, path: str | os.PathLike):
        found = resolve_safetensors(path)
        files, folder = found.files, found.folder
        self.path = Path(path)
        self.shard: dict[str, Path] = {}
        self.raw_key: dict[str, str] = {}
        for f in files:
            with safe_open(f, framework="pt") as h:
                for k in h.keys():
                    n = _normalise(k)
                    self.shard[n], self.raw_key[n] = f, k
        cfg = folder / "config.json"
        self.config: dict[str, Any] | None = json.loads(cfg.read_text()) if cfg.exists() else None

    def shape(self, key: str) -> tuple[int, ...]:
        with safe_open(self.shard[key], framework="pt") as h:
            return tuple(h.get_slice(self.raw_key[key]).get_shape())

    def get(self, key: str) -> torch.Tensor:
        with safe_open(self.shard[key], framework="pt") as h:
            return h.get_tensor(self.raw_key[key])


def detect_layout(keys) -> str:
    """Which LM layout the keys use; an error if none or both."""
    found = [name for name, base in LM_LAYOUTS.items() if any(k.startswith(base + "layers.") for k in keys)]
    if len(found) != 1:
        bases = " or ".join(base + "layers.*" for base in LM_LAYOUTS.values())
        what = "none" if not found else "both"
        raise CheckpointError(f"pi0 checkpoint has {what} of the VLM language-model layouts; expected exactly one of {bases}")
    return found[0]


# -- config -------------------------------------------------------------------------------

def _gemma_from_shapes(t: _Tensors, base: str, head_dim: int | None, what: str) -> GemmaConfig:
    pattern = re.compile(re.escape(base) + r"layers\.(\d+)\.")
    layers = {int(m.group(1)) for k in t.shard if (m := pattern.match(k))}
    if not layers:
        raise CheckpointError(f"no {what} layers under {base}layers.*")
    depth = max(layers) + 1
    attn = base + "layers.0.self_attn."
    for name in ("q_proj", "k_proj", "v_proj"):
        if attn + name + ".weight" not in t.shard:
            raise CheckpointError(f"missing {attn}{name}.weight, needed to infer the {what} config")
    q_rows, width = t.shape(attn + "q_proj.weight")
    k_rows, _ = t.shape(attn + "k_proj.weight")
    mlp_dim = t.shape(base + "layers.0.mlp.gate_proj.weight")[0]
    if head_dim is None:
        # pi0's Gemmas attend with one kv head (multi-query): head_dim = k_proj rows, which for the
        # released variants is Gemma's 256.  k_proj rows above 256 that 256 divides could also be
        # several kv heads of 256: refused rather than guessed.
        if k_rows > 256 and k_rows % 256 == 0:
            raise CheckpointError(
                f"pi0 {what}: k_proj rows {k_rows} split ambiguously into kv heads (1x{k_rows} or "
                f"{k_rows // 256}x256); give paligemma_variant / action_expert_variant in config.json or head_dim=")
        head_dim = k_rows
    if q_rows % head_dim or k_rows % head_dim:
        raise CheckpointError(
            f"{what}: q_proj rows {q_rows} / k_proj rows {k_rows} are not multiples of head_dim {head_dim}; pass head_dim=")
    return GemmaConfig(width=width, depth=depth, mlp_dim=mlp_dim, num_heads=q_rows // head_dim,
                       num_kv_heads=k_rows // head_dim, head_dim=head_dim)


def infer_config(t: _Tensors, layout: str, *, head_dim: int | None = None, **overrides: Any) -> tuple[PI0Config, str]:
    """PI0Config from config.json where present, else from tensor shapes.

    Gemma dimensions: config.json ``moss_gemma`` (written by ``save_pi0``, ``PI0.save_checkpoint``), else its
    ``paligemma_variant`` / ``action_expert_variant`` (gemma_2b, gemma_300m), else shapes:
    depth = 1 + largest layer index, width from q_proj columns, mlp from gate_proj rows,
    one kv head (multi-query, as every pi0 Gemma): head_dim = k_proj rows, heads = q_proj rows /
    head_dim; k_proj rows above 256 that 256 divides are ambiguous and refused; ``head_dim=`` overrides.
    state/action widths from state_proj / action_in_proj; horizon from config.json
    ``chunk_size``, else pi0's 50 (``horizon=`` overrides).
    """
    cfg = t.config or {}
    source = "config.json" if t.config is not None else "shapes"
    gemma = cfg.get("moss_gemma") or {}
    dims = {}
    for member, base, variant_key in (("prefix", LM_LAYOUTS[layout], "paligemma_variant"),
                                      ("expert", EXPERT, "action_expert_variant")):
        if member in gemma:
            dims[member] = GemmaConfig(**gemma[member])
        elif cfg.get(variant_key) in VARIANTS:
            dims[member] = VARIANTS[cfg[variant_key]]
        else:
            dims[member] = _gemma_from_shapes(t, base, head_dim, member)
    for key in ("model.state_proj.weight", "model.action_in_proj.weight"):
        if key not in t.shard:
            raise CheckpointError(f"pi0 checkpoint is missing {key}")
    fields = dict(
        prefix=dims["prefix"], expert=dims["expert"], cond_dim=dims["prefix"].width,
        state_dim=cfg.get("max_state_dim", t.shape("model.state_proj.weight")[1]),
        action_dim=cfg.get("max_action_dim", t.shape("model.action_in_proj.weight")[1]),
        horizon=cfg.get("chunk_size", 50),
        num_inference_steps=cfg.get("num_inference_steps", cfg.get("num_steps", 10)),
    )
    for ours, theirs in (("min_period", "min_period"), ("max_period", "max_period"),
                         ("time_scale", "time_sampling_scale"), ("time_offset", "time_sampling_offset")):
        if theirs in cfg:
            fields[ours] = cfg[theirs]
    if "time_sampling_beta_alpha" in cfg:
        fields["time_beta"] = (cfg["time_sampling_beta_alpha"], cfg.get("time_sampling_beta_beta", 1.0))
    unknown = set(overrides) - {f.name for f in dataclasses.fields(PI0Config)}
    if unknown:
        raise CheckpointError(f"unknown PI0Config field(s) {sorted(unknown)}")
    fields.update({k: v for k, v in overrides.items() if v is not None})
    return PI0Config(**fields), source


# -- load / save --------------------------------------------------------------------------

def read_pi0(path: str | os.PathLike, parameter_shapes: Callable[[PI0Config], dict[str, tuple[int, ...]]], *,
             head_dim: int | None = None, **overrides: Any) -> tuple[PI0Config, dict[str, torch.Tensor], LoadReport]:
    """Read a LeRobot pi0 checkpoint -> (config, {moss parameter name: tensor}, report).

    parameter_shapes: config -> every parameter name of the expert and its shape
    (``PI0.parameter_shapes``).  Raises CheckpointError listing every missing tensor, or
    naming a tensor whose shape disagrees with the config (both shapes).  ``overrides`` are
    PI0Config fields (horizon=, num_inference_steps=, ...).
    """
    t = _Tensors(path)
    layout = detect_layout(t.shard)
    config, source = infer_config(t, layout, head_dim=head_dim, **overrides)
    shapes = parameter_shapes(config)
    names = {name: checkpoint_key(name, layout) for name in shapes}
    missing = [key for key in names.values() if key not in t.shard]
    if missing:
        shown = "\n  ".join(missing[:20]) + (f"\n  ... and {len(missing) - 20} more" if len(missing) > 20 else "")
        raise CheckpointError(f"pi0 checkpoint {path} is missing {len(missing)} tensor(s):\n  {shown}")
    for name, key in names.items():
        if t.shape(key) != shapes[name]:
            raise CheckpointError(
                f"pi0 tensor {key} has shape {list(t.shape(key))}, the config needs {list(shapes[name])} "
                f"(for {name})")
    tensors = {name: t.get(key) for name, key in names.items()}
    used = set(names.values())
    unused: dict[str, list[str]] = defaultdict(list)
    for key in sorted(t.shard):
        if key not in used:
            unused[_unused_group(key)].append(key)
    return config, tensors, LoadReport(str(path), layout, source, len(used), dict(unused))


def _config_json(config: PI0Config) -> dict[str, Any]:
    variant = {v: k for k, v in VARIANTS.items()}
    out: dict[str, Any] = {
        "type": "pi0",
        "chunk_size": config.horizon,
        "n_action_steps": config.horizon,
        "max_state_dim": config.state_dim,
        "max_action_dim": config.action_dim,
        "num_inference_steps": config.num_inference_steps,
        "min_period": config.min_period,
        "max_period": config.max_period,
        "time_sampling_beta_alpha": config.time_beta[0],
        "time_sampling_beta_beta": config.time_beta[1],
        "time_sampling_scale": config.time_scale,
        "time_sampling_offset": config.time_offset,
        "moss_gemma": {"prefix": dataclasses.asdict(config.prefix), "expert": dataclasses.asdict(config.expert)},
    }
    if config.prefix in variant:
        out["paligemma_variant"] = variant[config.prefix]
    if config.expert in variant:
        out["action_expert_variant"] = variant[config.expert]
    return out


def save_pi0(parameters: dict[str, torch.Tensor], config: PI0Config, folder: str | os.PathLike, *,
             layout: str = DEFAULT_LAYOUT, max_shard_bytes: int | None = None,
             extra: dict[str, torch.Tensor] | None = None) -> Path:
    """Write an expert's parameters ({moss name: tensor}) in the LeRobot layout (+ config.json).

    One ``model.safetensors``, or with ``max_shard_bytes`` shards
    ``model-0000k-of-0000n.safetensors`` plus ``model.safetensors.index.json``; files are
    written atomically and stale shards removed (``moss_core.io.write_sharded``).  Only the
    expert's tensors are written, so load -> save -> load is bit-identical; ``extra`` adds
    tensors already under their LeRobot keys to the same files (pi0 whole: the PaliGemma
    backbone's vision tower, projector and token embedding, ``moss_core.vlm.conversion``).
    A key in both is an error.  -> the folder.
    """
    folder = Path(folder)
    tensors = {checkpoint_key(n, layout): p.detach().cpu().contiguous() for n, p in parameters.items()}
    clash = sorted(set(tensors) & set(extra or {}))
    if clash:
        raise CheckpointError(f"pi0 export: tensor {clash[0]} is written by both the expert and the backbone")
    tensors.update({k: v.detach().cpu().contiguous() for k, v in (extra or {}).items()})
    write_sharded({key: tensors[key] for key in sorted(tensors)}, folder, max_shard_bytes)
    atomic_write_json(folder / "config.json", _config_json(config))
    return folder
