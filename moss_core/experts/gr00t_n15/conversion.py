"""Load and save GR00T N1.5 action-head weights in the released safetensors layout.

Accepted inputs: a ``.safetensors`` file, a ``model.safetensors.index.json`` (sharded) or a
folder holding either.  Keys are read as Isaac-GR00T stores them
(``action_head.model.transformer_blocks.0.attn1.to_q.weight``, ``action_head.state_encoder.
layer1.W``, ...) with any leading prefix before ``action_head.`` accepted (LeRobot stores
``_groot_model.action_head.*``).  Every other tensor (``backbone.*``: the Eagle VLM and its
projector) is skipped without being read and listed in the report.

The config comes from the folder's ``config.json`` (its ``action_head_cfg``: Isaac-GR00T's
field names, see CONFIG_FIELDS) when there is one; fields it lacks are inferred from the
tensor shapes (layers, widths, embodiments, ...).  Head counts are not visible in shapes:
without a config they follow from ``head_dim`` (GR00T N1.5: 48 in the DiT, 64 in
vl_self_attention).

    config, state_dict, report = GR00T_N15.read_checkpoint("GR00T-N1.5-3B/")
    expert, report = GR00T_N15.from_checkpoint("GR00T-N1.5-3B/")
    expert.save_checkpoint("out/", max_shard_bytes=2**30)     # same layout, reloadable

This module works on configs and state dicts only (``modeling`` builds the expert).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from safetensors import safe_open
from torch import Tensor, nn

from moss_core.experts.base import apply_overrides
from moss_core.experts.gr00t_n15.config import GR00TConfig
from moss_core.io import CheckpointError, atomic_write_json, resolve_safetensors, write_sharded

HEAD = "action_head."

# action_head_cfg field -> GR00TConfig field
CONFIG_FIELDS = {
    "action_horizon": "horizon",
    "action_dim": "action_dim",
    "max_state_dim": "state_dim",
    "backbone_embedding_dim": "cond_dim",
    "num_inference_timesteps": "num_inference_steps",
    "hidden_size": "hidden_size",
    "max_num_embodiments": "num_embodiments",
    "num_target_vision_tokens": "num_future_tokens",
    "max_seq_len": "max_seq_len",
    "add_pos_embed": "add_pos_embed",
    "use_vlln": "use_vlln",
    "noise_beta_alpha": "noise_beta_alpha",
    "noise_beta_beta": "noise_beta_beta",
    "noise_s": "noise_s",
    "num_timestep_buckets": "num_timestep_buckets",
}
DIT_FIELDS = {
    "num_layers": "num_layers", "num_attention_heads": "num_heads", "attention_head_dim": "head_dim", "dropout": "dropout"
}
VL_FIELDS = {"num_layers": "vl_layers", "num_attention_heads": "vl_heads", "attention_head_dim": "vl_head_dim"}


@dataclass
class LoadReport:
    files: list[str]
    prefix: str  # what stood before "action_head." in the keys ("" or "_groot_model.")
    config_source: str  # "config.json", "config.json + shapes", "shapes" or "given"
    loaded: int = 0
    skipped: list[str] = field(default_factory=list)  # keys not read (backbone.* etc.)
    dtype: str = ""
    config_layout: str = ""  # config.json's layout: "isaac-gr00t", "lerobot", "flat" ("" without one)

    @property
    def skipped_groups(self) -> dict[str, int]:
        """Skipped tensors counted by their first two key components (``backbone.eagle_model``)."""
        return dict(Counter(".".join(k.split(".")[:2]) for k in self.skipped))

    def __str__(self) -> str:
        groups = ", ".join(f"{g} ({n})" for g, n in sorted(self.skipped_groups.items())) or "none"
        return (
            f"gr00t_n15 checkpoint: {self.loaded} action-head tensors ({self.dtype}) from {len(self.files)} file(s), "
            f"key prefix '{self.prefix}{HEAD}', config from {self.config_source}"
            f"{f' ({self.config_layout} layout)' if self.config_layout else ''}; skipped {len(self.skipped)}: {groups}"
        )


# -- reading ------------------------------------------------------------------------------------
def _head_key(key: str) -> tuple[str, str] | None:
    """'_groot_model.action_head.model.x' -> ('_groot_model.', 'model.x'); None if not head."""
    i = key.find(HEAD)
    if i < 0 or (i > 0 and key[i - 1] != "."):
        return None
    return key[:i], key[i + len(HEAD):]


#: top-level keys that mark config.json as a flat action-head config
FLAT_MARKERS = ("diffusion_model_cfg", "action_horizon", "backbone_embedding_dim", "input_embedding_dim")
#: LeRobot's GR00T policy config field -> action_head_cfg field (LeRobot pads state/action to max dims)
LEROBOT_FIELDS = {"chunk_size": "action_horizon", "max_state_dim": "max_state_dim", "max_action_dim": "action_dim"}


def read_action_head_cfg(folder: Path) -> tuple[dict, str] | None:
    """config.json's action-head config -> (action_head_cfg dict, layout name), None when absent.

    Layouts read: Isaac-GR00T's nested ``action_head_cfg`` ("isaac-gr00t"); LeRobot's GR00T
    policy config (``"type": "groot"``; its ``chunk_size`` / ``max_state_dim`` /
    ``max_action_dim``, with any nested ``action_head_cfg`` under them: "lerobot"); a flat
    action-head config at the top level ("flat").  A config.json in none of these is an error
    naming its top-level keys: it is never ignored."""
    p = Path(folder) / "config.json"
    if not p.exists():
        return None
    try:
        cfg = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{p} is not valid JSON: {exc}") from None
    if not isinstance(cfg, dict):
        raise CheckpointError(f"{p} holds a {type(cfg).__name__}, expected a JSON object")
    nested = cfg.get("action_head_cfg")
    if nested is not None and not isinstance(nested, dict):
        raise CheckpointError(f"{p}: action_head_cfg is a {type(nested).__name__}, expected an object")
    if cfg.get("type") == "groot":  # LeRobot's GrootConfig
        head = dict(nested or {})
        head.update({theirs: cfg[ours] for ours, theirs in LEROBOT_FIELDS.items() if cfg.get(ours) is not None})
        return head, "lerobot"
    if nested is not None:
        return nested, "isaac-gr00t"
    if any(k in cfg for k in FLAT_MARKERS):
        return cfg, "flat"
    raise CheckpointError(
        f"{p} is not a GR00T N1.5 config: no action_head_cfg, no LeRobot \"type\": \"groot\", no flat action-head "
        f"fields ({', '.join(FLAT_MARKERS)}); top-level keys: {', '.join(sorted(cfg)) or 'none'}"
    )


def head_splits(width: int) -> list[str]:
    """Every heads x head_dim split of ``width`` (head_dim >= 4), for error messages."""
    return [f"{width // d}x{d}" for d in range(4, width + 1) if width % d == 0]


def _head_dim_from(section: dict) -> int | None:
    """attention_head_dim of a diffusion_model_cfg / vl_self_attention_cfg section (None if absent)."""
    return section.get("attention_head_dim")


def config_from_action_head_cfg(cfg: dict, base: GR00TConfig) -> GR00TConfig:
    """Overlay Isaac-GR00T's action_head_cfg fields on ``base``; reject what gr00t_n15 does
    not implement (sinusoidal per-block positions, no interleaving, other norms)."""
    values = {CONFIG_FIELDS[k]: v for k, v in cfg.items() if k in CONFIG_FIELDS and v is not None}
    dit = cfg.get("diffusion_model_cfg") or {}
    values.update({DIT_FIELDS[k]: v for k, v in dit.items() if k in DIT_FIELDS})
    vl = cfg.get("vl_self_attention_cfg") or {}
    values.update({VL_FIELDS[k]: v for k, v in vl.items() if k in VL_FIELDS})
    for section, sub in (("diffusion_model_cfg", dit), ("vl_self_attention_cfg", vl)):
        if sub.get("positional_embeddings") is not None:
            raise CheckpointError(
                f"action_head_cfg.{section}.positional_embeddings = {sub['positional_embeddings']!r}; "
                "gr00t_n15 implements only null (as released GR00T N1.5)"
            )
    if dit.get("interleave_self_attention", True) is not True:
        raise CheckpointError("action_head_cfg.diffusion_model_cfg.interleave_self_attention must be true")
    if dit.get("norm_type", "ada_norm") != "ada_norm":
        raise CheckpointError(f"diffusion_model_cfg.norm_type {dit['norm_type']!r} not supported; allowed: 'ada_norm'")
    cfg_out = dataclasses.replace(base, **values)
    checks = (
        ("input_embedding_dim", cfg.get("input_embedding_dim"), cfg_out.width, "num_attention_heads x attention_head_dim"),
        ("diffusion_model_cfg.cross_attention_dim", dit.get("cross_attention_dim"), cfg_out.cond_dim,
         "backbone_embedding_dim"),
        ("diffusion_model_cfg.output_dim", dit.get("output_dim"), cfg_out.hidden_size, "hidden_size"),
    )
    for name, got, want, what in checks:
        if got is not None and got != want:
            raise CheckpointError(f"action_head_cfg.{name} = {got} but gr00t_n15 needs it equal to {what} = {want}")
    return cfg_out


def config_to_action_head_cfg(c: GR00TConfig) -> dict:
    """GR00TConfig -> Isaac-GR00T's action_head_cfg dict (what save_action_head writes)."""
    out: dict[str, Any] = {k: getattr(c, v) for k, v in CONFIG_FIELDS.items()}
    out.update(
        input_embedding_dim=c.width,
        max_action_dim=c.action_dim,
        diffusion_model_cfg={**{k: getattr(c, v) for k, v in DIT_FIELDS.items()}, "cross_attention_dim": c.cond_dim,
                             "output_dim": c.hidden_size, "interleave_self_attention": True, "norm_type": "ada_norm",
                             "final_dropout": True, "positional_embeddings": None},
        vl_self_attention_cfg={**{k: getattr(c, v) for k, v in VL_FIELDS.items()}, "dropout": c.dropout,
                               "final_dropout": True, "positional_embeddings": None},
    )
    return out


def infer_config(
    shapes: dict[str, tuple[int, ...]], head_dim: int | None = None, vl_head_dim: int | None = None,
    base: GR00TConfig | None = None,
) -> GR00TConfig:
    """Shapes of the action-head tensors (keys without ``action_head.``) -> config.

    Head counts are not visible in shapes: head_dim / vl_head_dim split the widths.  When
    one is None, only the released widths (DiT 1536 = 32 x 48, vl 2048 = 32 x 64) take the
    released split; any other width is an error naming the candidate splits (never a guess).
    Horizon, steps and noise parameters come from ``base`` (default: the released head)."""
    base = base or GR00TConfig()  # the released head

    def shape(key: str) -> tuple[int, ...]:
        if key not in shapes:
            raise CheckpointError(f"cannot infer the gr00t_n15 config: checkpoint lacks action_head.{key}")
        return shapes[key]

    def count(pattern: str) -> int:
        rx = re.compile(pattern)
        return len({m.group(1) for k in shapes if (m := rx.match(k))})

    D = shape("model.transformer_blocks.0.attn1.to_q.weight")[0]
    E, state_dim, hidden = shape("state_encoder.layer1.W")
    use_vlln = "vlln.weight" in shapes
    cond_dim = shape("model.transformer_blocks.0.attn1.to_k.weight")[1]
    values = dict(
        num_layers=count(r"model\.transformer_blocks\.(\d+)\."),
        cond_dim=cond_dim,
        hidden_size=hidden,
        state_dim=state_dim,
        num_embodiments=E,
        action_dim=shape("action_decoder.layer2.W")[2],
        num_future_tokens=shape("future_tokens.weight")[0],
        add_pos_embed="position_embedding.weight" in shapes,
        use_vlln=use_vlln,
    )
    head_dim = _split(D, head_dim, base.width, base.head_dim, "DiT width (action_head.model.transformer_blocks.0."
                      "attn1.to_q.weight rows)", "diffusion_model_cfg.attention_head_dim", "head_dim")
    values.update(num_heads=D // head_dim, head_dim=head_dim)
    if values["add_pos_embed"]:
        values["max_seq_len"] = shapes["position_embedding.weight"][0]
    if use_vlln:
        vl_head_dim = _split(cond_dim, vl_head_dim, base.vl_heads * base.vl_head_dim, base.vl_head_dim,
                             "vl_self_attention width (backbone_embedding_dim)", "vl_self_attention_cfg.attention_head_dim",
                             "vl_head_dim")
        values.update(vl_layers=count(r"vl_self_attention\.transformer_blocks\.(\d+)\."), vl_heads=cond_dim // vl_head_dim,
                      vl_head_dim=vl_head_dim)
    return dataclasses.replace(base, **values)


def _split(width: int, head_dim: int | None, released_width: int, released_head_dim: int, what: str,
           config_field: str, argument: str) -> int:
    """The head_dim to split ``width`` with: the given one (checked), the released one at the
    released width, else an error listing the candidate splits."""
    if head_dim is None:
        if width != released_width:
            raise CheckpointError(
                f"gr00t_n15: {what} {width} splits into heads ambiguously (heads x head_dim: "
                f"{', '.join(head_splits(width))}); give action_head_cfg.{config_field} in config.json or {argument}="
            )
        head_dim = released_head_dim
    if head_dim < 1 or width % head_dim:
        raise CheckpointError(f"gr00t_n15: {what} {width} is not a multiple of {argument} {head_dim}; "
                              f"candidates (heads x head_dim): {', '.join(head_splits(width))}")
    return head_dim


def read_action_head(
    path: str | os.PathLike,
    state_shapes: Callable[[GR00TConfig], dict[str, tuple[int, ...]]],
    config: GR00TConfig | None = None,
    head_dim: int | None = None,
    vl_head_dim: int | None = None,
    **overrides: Any,
) -> tuple[GR00TConfig, dict[str, Tensor], LoadReport]:
    """Read a GR00T N1.5 checkpoint's action head.

    path:      .safetensors file, *.index.json, or a folder with either
    state_shapes: config -> every state-dict key the expert has and its shape
                  (``GR00T_N15.state_shapes``)
    config:    use this config instead of config.json / shape inference
    head_dim, vl_head_dim: head widths used when heads must be inferred from shapes (None:
                  config.json's, else the released split at the released widths, else an error)
    overrides: GR00TConfig fields to set on top (e.g. horizon=16, mask_vl_padding=False);
               unknown fields are an error naming them
    returns:   (config, state_dict with ``action_head.`` and its prefix removed, report)
    raises CheckpointError naming missing tensors, or a tensor whose shape does not match.
    """
    found = resolve_safetensors(path)
    files, folder = found.files, found.folder
    key_file: dict[str, Path] = {}
    for f in files:
        with safe_open(str(f), framework="pt") as sf:
            for k in sf.keys():
                key_file[k] = f

    head: dict[str, str] = {}  # stripped key -> stored key
    prefixes: set[str] = set()
    skipped = []
    for k in sorted(key_file):
        hk = _head_key(k)
        if hk is None:
            skipped.append(k)
            continue
        prefixes.add(hk[0])
        head[hk[1]] = k
    if not head:
        raise CheckpointError(f"{path}: no '{HEAD}*' tensors among {len(key_file)} (is this a GR00T N1.5 checkpoint?)")
    if len(prefixes) > 1:
        raise CheckpointError(f"{path}: action-head keys under several prefixes {sorted(prefixes)}")

    shapes = {}
    for short, k in head.items():
        with safe_open(str(key_file[k]), framework="pt") as sf:
            shapes[short] = tuple(sf.get_slice(k).get_shape())

    found_cfg = None
    if config is not None:
        cfg, source = config, "given"
    else:
        found_cfg = read_action_head_cfg(folder)
        ah = found_cfg[0] if found_cfg is not None else None
        if ah is not None:  # head widths from the config, so inference splits heads as it says
            head_dim = head_dim or _head_dim_from(ah.get("diffusion_model_cfg") or {})
            vl_head_dim = vl_head_dim or _head_dim_from(ah.get("vl_self_attention_cfg") or {})
        inferred = infer_config(shapes, head_dim, vl_head_dim)
        if ah is not None:
            cfg, source = config_from_action_head_cfg(ah, inferred), "config.json"
        else:
            cfg, source = inferred, "shapes"
    if overrides:
        cfg = apply_overrides(cfg, overrides, "gr00t_n15")

    expected = state_shapes(cfg)
    missing = sorted(set(expected) - set(shapes))
    if missing:
        raise CheckpointError(
            f"{path}: {len(missing)} tensor(s) gr00t_n15 needs are missing: " + ", ".join(HEAD + m for m in missing)
        )
    for k, s in expected.items():
        if shapes[k] != s:
            raise CheckpointError(
                f"tensor {HEAD}{k}: checkpoint shape {list(shapes[k])}, gr00t_n15 ({source} config) expects {list(s)}"
            )
    unused = sorted(set(shapes) - set(expected))
    skipped += [head.pop(k) for k in unused]

    state: dict[str, Tensor] = {}
    by_file: dict[Path, list[str]] = {}
    for short, k in head.items():
        by_file.setdefault(key_file[k], []).append(short)
    for f, shorts in by_file.items():
        with safe_open(str(f), framework="pt") as sf:
            for short in shorts:
                state[short] = sf.get_tensor(head[short])
    dtypes = sorted({str(t.dtype).removeprefix("torch.") for t in state.values()})
    report = LoadReport(
        files=[str(f) for f in files], prefix=prefixes.pop(), config_source=source, loaded=len(state),
        skipped=sorted(skipped), dtype="/".join(dtypes), config_layout=found_cfg[1] if found_cfg else "",
    )
    return cfg, state, report


def load_into(expert: nn.Module, state_dict: dict[str, Tensor]) -> None:
    """Copy a loaded state dict into an expert (strict: same keys and shapes)."""
    own = expert.state_dict()
    for k, v in state_dict.items():
        if k in own and tuple(own[k].shape) != tuple(v.shape):
            raise CheckpointError(f"tensor {HEAD}{k}: checkpoint shape {list(v.shape)}, expert has {list(own[k].shape)}")
    result = expert.load_state_dict(state_dict, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise CheckpointError(
            f"state dict does not fit the expert: missing {result.missing_keys}, unexpected {result.unexpected_keys}"
        )


# -- writing ------------------------------------------------------------------------------------
def save_action_head(
    state_dict: dict[str, Tensor],
    config: GR00TConfig,
    folder: str | os.PathLike,
    max_shard_bytes: int | None = None,
    prefix: str = HEAD,
) -> list[Path]:
    """Write the expert in the released layout: ``config.json`` (with action_head_cfg) and
    ``model.safetensors``, or shards ``model-0000i-of-0000n.safetensors`` plus
    ``model.safetensors.index.json`` when the tensors exceed ``max_shard_bytes``
    (``moss_core.io.write_sharded``: atomic, stale shards removed).  Returns the written paths."""
    folder = Path(folder)
    tensors = {prefix + k: v.detach().contiguous().cpu() for k, v in state_dict.items()}
    written = write_sharded(tensors, folder, max_shard_bytes)
    released = {"model_type": "gr00t_n1_5", "action_horizon": config.horizon, "action_dim": config.action_dim,
                "action_head_cfg": config_to_action_head_cfg(config)}
    written.append(atomic_write_json(folder / "config.json", released))
    written.append(folder / "config.json")
    return written
