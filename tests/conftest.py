"""Shared test fixtures.  Tests run on 2 CPU cores: keep torch to one thread per process."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
import torch

torch.set_num_threads(1)
os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "docs" / "examples"
if str(EXAMPLES) not in sys.path:
    sys.path.insert(0, str(EXAMPLES))


@pytest.fixture
def tiny_expert():
    """The documented user-defined expert (docs/examples/tiny_expert.py), registered at runtime."""
    from tiny_expert import TinyExpert

    from moss_core.registry import REGISTRY

    REGISTRY.register("experts", "tiny", TinyExpert, package="docs-example")
    yield TinyExpert
    REGISTRY.unregister("experts", "tiny")
