"""The optional ``[vlm]`` extra: transformers (SigLIP) and sentencepiece (the tokenizer).

Imported only when a VLM part is built, so a core install lists and builds everything else.
"""

from __future__ import annotations

from types import ModuleType

from moss_core.extras import EXTRA_OF, MissingExtraError
from moss_core.extras import require as require_module

EXTRA = "vlm"
PACKAGES = tuple(m for m, extra in EXTRA_OF.items() if extra == EXTRA)  # transformers, sentencepiece

__all__ = ["EXTRA", "PACKAGES", "MissingExtraError", "require"]


def require(module: str, what: str) -> ModuleType:
    """Import ``module`` (transformers or sentencepiece) for ``what`` or raise MissingExtraError."""
    if module not in PACKAGES:
        raise ValueError(f"'{module}' is not part of the [{EXTRA}] extra; it holds: {', '.join(PACKAGES)}")
    return require_module(module, what)
