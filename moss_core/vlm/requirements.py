"""The optional ``[vlm]`` extra: transformers (SigLIP) and sentencepiece (the tokenizer).

Imported only when a VLM part is built, so a core install lists and builds everything else.
"""

from __future__ import annotations

import importlib
from types import ModuleType

EXTRA = "vlm"
#: import name -> distribution name, for the message
PACKAGES = {"transformers": "transformers", "sentencepiece": "sentencepiece"}


class MissingExtraError(ImportError):
    """A VLM part was asked for without the ``[vlm]`` extra installed (one line, names the fix)."""


def require(module: str, what: str) -> ModuleType:
    """Import ``module`` (transformers or sentencepiece) for ``what`` or raise MissingExtraError."""
    if module not in PACKAGES:
        raise ValueError(f"'{module}' is not part of the [{EXTRA}] extra; it holds: {', '.join(PACKAGES)}")
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name != module:
            raise
        raise MissingExtraError(
            f"{what} needs '{PACKAGES[module]}', which is not installed: pip install 'moss[{EXTRA}]'") from None
