"""build_policy: any registered expert + N physical streams, from names.

    model = build_policy("franka", ["tactile", "torque"], expert="gr00t_n15", size="full")

Everything is looked up in the registry (moss_core.registry); nothing here knows a plugin by
name.  Validation happens before any tensor is allocated: unknown names list the known ones
with a closest match, a modality the embodiment has no sensor for or a dimension that
disagrees are errors naming both sides.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable

from moss_core.experts.base import ActionExpert, config_overrides
from moss_core.model import MossConfig, MossModel
from moss_core.registry import REGISTRY
from moss_core.specs import EmbodimentSpec, ModalitySpec, SpecError


def resolve_embodiment(embodiment: str | Path | EmbodimentSpec) -> EmbodimentSpec:
    if isinstance(embodiment, EmbodimentSpec):
        return embodiment
    if _is_path(embodiment):
        return EmbodimentSpec.from_toml(embodiment)
    return REGISTRY.get("embodiments", str(embodiment))


def resolve_modalities(names: Iterable[str] | str | None) -> dict[str, ModalitySpec]:
    if names is None:
        return {}
    if isinstance(names, str):
        names = [n for n in names.split(",") if n.strip()]
    specs: dict[str, ModalitySpec] = {}
    for n in names:
        n = n.strip()
        if n in specs:
            raise SpecError(f"modality '{n}' requested twice")
        specs[n] = REGISTRY.get("modalities", n)
    return specs


def make_config(
    embodiment: str | Path | EmbodimentSpec,
    modalities: Iterable[str] | str | None = None,
    expert: str = "gr00t_n15",
    size: str = "small",
    backbone: str = "lowdim",
    variant: str = "moss",
    future_prediction: bool = True,
    shared_tau: bool = True,
    backbone_kwargs: dict[str, Any] | None = None,
    expert_overrides: dict[str, Any] | None = None,
    fused_streams: bool = False,
    silent_start: bool = False,
    stream_width: int = 0,
) -> MossConfig:
    emb = resolve_embodiment(embodiment)
    specs = resolve_modalities(modalities)
    emb.check_modalities(specs)
    expert_cls = REGISTRY.get("experts", expert)
    REGISTRY.get("backbones", backbone)  # unknown backbone fails here, before building
    if size not in expert_cls.configs:
        raise SpecError(f"expert '{expert}' has no size '{size}'; sizes: {', '.join(expert_cls.configs)}")
    horizon = dict(expert_overrides or {}).get("horizon", expert_cls.configs[size].horizon)
    return MossConfig(
        # a file given by path is remembered by path, a registered one by name
        embodiment=str(embodiment) if _is_path(embodiment) else emb.name,
        expert=expert,
        size=size,
        modalities=tuple(specs),
        modality_dims=tuple(emb.sensor_dim(m) for m in specs),
        backbone=backbone,
        backbone_kwargs=dict(backbone_kwargs or {}),
        expert_overrides=dict(expert_overrides or {}),
        variant="base" if variant == "moss" and not specs else variant,
        future_prediction=future_prediction,
        shared_tau=shared_tau,
        action_dim=emb.action.dim,
        state_dim=emb.state.dim,
        horizon=horizon,
        fused_streams=bool(fused_streams),
        silent_start=silent_start,
        stream_width=stream_width,
    )


def _is_path(embodiment) -> bool:
    return isinstance(embodiment, Path) or (isinstance(embodiment, str) and (embodiment.endswith(".toml") or "/" in embodiment))


def build_from_config(config: MossConfig, expert: ActionExpert | None = None,
                      own_tensors: bool = False) -> MossModel:
    """Rebuild a model from its config; ``expert`` is a ready expert (e.g. loaded from a checkpoint).

    own_tensors: the caller loads the model's own saved tensors next (``model_files``), so a
    backbone need not read the released checkpoint its options name (``rebuild_options``:
    e.g. the ``paligemma`` backbone drops ``weights`` when its sizes are recorded)."""
    expert_cls = REGISTRY.get("experts", config.expert)
    if expert is None:
        expert = expert_cls.from_size(config.size, **config.expert_overrides)
    backbone_cls = REGISTRY.get("backbones", config.backbone)
    kwargs = dict(config.backbone_kwargs)
    if own_tensors and hasattr(backbone_cls, "rebuild_options"):
        kwargs = backbone_cls.rebuild_options(kwargs)
    backbone = backbone_cls(
        out_dim=expert.config.cond_dim, state_dim=config.state_dim,
        embodiment=resolve_embodiment(config.embodiment), **kwargs,
    )
    specs = {m: REGISTRY.get("modalities", m) for m in config.modalities}
    return MossModel(config, expert, backbone, specs)


def build_policy(
    embodiment: str | Path | EmbodimentSpec = "franka",
    modalities: Iterable[str] | str | None = ("tactile", "torque"),
    expert: str = "gr00t_n15",
    size: str = "small",
    backbone: str = "lowdim",
    variant: str = "moss",
    future_prediction: bool = True,
    shared_tau: bool = True,
    backbone_kwargs: dict[str, Any] | None = None,
    expert_overrides: dict[str, Any] | None = None,
    weights: str | Path | None = None,
    fused_streams: bool = False,
    silent_start: bool = False,
    stream_width: int = 0,
) -> MossModel:
    """Build a MoSS model.

    silent_start: (beyond the paper) every stream gets read gates closed at initialisation,
             so the action output starts as the bare expert's exactly (moss_core.read_gate).
    stream_width: (beyond the paper) the streams' residual width, 0 = the expert's; heads,
             kv heads, head_dim, depth and block kinds stay the expert's.

    weights: a pretrained expert checkpoint in its reference layout (GR00T N1.5: Isaac-GR00T /
             LeRobot safetensors; pi0: LeRobot), file, shard index or folder.  The expert's
             config is read from it (``size`` then only names the base the differences are
             recorded against); ``expert_overrides`` are set on top of the checkpoint's config
             (e.g. ``mask_vl_padding=False``; one that changes a tensor shape is an error naming
             the tensor); the streams and backbone stay freshly initialised, the backbone sized
             to the width the expert attends to (``cond_dim``), except a backbone class with
             ``reads_expert_checkpoint`` (``paligemma``), which without a ``weights`` option of
             its own loads its half of the same checkpoint (pi0 whole).  The loader's report is kept as
             ``model.weights_report``, ``{"path", "sha256"}`` of the files as ``model.weights_source``.
    fused_streams: run streams of equal shapes as one batched computation per block
             (moss_core.fused); the weights are the same either way
             (``model.use_fused_streams`` switches later).
    """
    from moss_core.io import checkpoint_digest

    loaded, report, source = None, None, None
    if weights is not None:
        expert_cls = REGISTRY.get("experts", expert)
        if size not in expert_cls.configs:
            raise SpecError(f"expert '{expert}' has no size '{size}'; sizes: {', '.join(expert_cls.configs)}")
        loaded, report = expert_cls.from_checkpoint(weights, **dict(expert_overrides or {}))
        expert_overrides = config_overrides(loaded.config, expert_cls.configs[size])
        source = {"path": str(Path(weights).resolve()), "sha256": checkpoint_digest(weights),
                  "layout": released_layout(report)}
        backbone_cls = REGISTRY.get("backbones", backbone)
        if getattr(backbone_cls, "reads_expert_checkpoint", False) and "weights" not in (backbone_kwargs or {}):
            # a whole VLA checkpoint (pi0 + PaliGemma): the backbone's half comes from the same files
            backbone_kwargs = {**(backbone_kwargs or {}), "weights": source["path"]}
    backbone_cls = REGISTRY.get("backbones", backbone)
    if hasattr(backbone_cls, "settled_options"):  # sizes a released checkpoint fixes, recorded in the config
        backbone_kwargs = backbone_cls.settled_options(dict(backbone_kwargs or {}))
    config = make_config(
        embodiment, modalities, expert, size, backbone, variant, future_prediction, shared_tau,
        backbone_kwargs, expert_overrides, fused_streams, silent_start, stream_width,
    )
    model = build_from_config(config, loaded)
    model.weights_report = report
    model.weights_source = source
    return model


def released_layout(report: Any) -> dict[str, str]:
    """How a loader's report says the checkpoint spelled its keys, for exporting back the same
    way: GR00T's key prefix (``"action_head."`` or LeRobot's ``"_groot_model.action_head."``),
    pi0's language-model layout."""
    if report is None:
        return {}
    if hasattr(report, "prefix"):
        return {"prefix": report.prefix + "action_head."}
    if hasattr(report, "layout"):
        return {"layout": report.layout}
    return {}


def example_batch(model: MossModel, batch_size: int = 1, context_tokens: int = 256, generator=None) -> dict[str, Any]:
    """A random batch with every key the model reads, at the model's dims (for shape checks,
    FLOP counts and smoke tests).  Follows the model's device (works on "meta")."""
    import torch

    cfg, B, H = model.config, batch_size, model.config.horizon
    dev = next(model.parameters()).device
    rand = lambda *s: torch.randn(*s, generator=generator, device=dev)  # noqa: E731
    batch: dict[str, Any] = {
        "observation.state": rand(B, cfg.state_dim),
        "action": rand(B, H, cfg.action_dim),
        "action_is_pad": torch.zeros(B, H, dtype=torch.bool, device=dev),
        "task": ["pick up the object"] * B,
    }
    for inp in model.backbone.inputs():  # whatever the backbone reads, at the shapes it declares
        shape = tuple(context_tokens if n == -1 else n for n in inp.shape)
        if inp.key.endswith("_mask") and inp.kind == "raw":
            batch[inp.key] = torch.ones(B, *shape, dtype=torch.bool, device=dev)
        else:
            batch[inp.key] = rand(B, *shape)
    for m, d in zip(cfg.modalities, cfg.modality_dims):
        key = f"observation.{m}"
        batch[f"{key}.past"], batch[f"{key}.future"] = rand(B, H, d), rand(B, H, d)
        batch[f"{key}.past_is_pad"] = torch.zeros(B, H, dtype=torch.bool, device=dev)
        batch[f"{key}.future_is_pad"] = torch.zeros(B, H, dtype=torch.bool, device=dev)
    return batch
