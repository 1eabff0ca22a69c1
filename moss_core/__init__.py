"""moss: modular sensory streams for pretrained VLA action experts (MoSS, CoRL 2026)."""

from moss_core.registry import REGISTRY
from moss_core.specs import EmbodimentSpec, ModalitySpec, SensorRange, SpecError

__all__ = ["REGISTRY", "ModalitySpec", "EmbodimentSpec", "SpecError", "SensorRange", "build_policy"]


def __getattr__(name: str):
    # Lazy so `import moss_core` stays cheap (no torch model code imported for `moss list`).
    if name == "build_policy":
        from moss_core.builder import build_policy

        return build_policy
    raise AttributeError(name)
