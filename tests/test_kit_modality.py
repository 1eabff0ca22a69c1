"""moss_core.testing.check_modality: the built-in modalities pass, and each kind of broken spec
fails with one AssertionError that names the modality and what is wrong."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from moss_core.registry import REGISTRY
from moss_core.specs import ModalitySpec
from moss_core.testing import check_modality, reading_bounds

BUILTINS = ("tactile", "torque", "force", "wrench")


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_modalities_pass(name):
    check_modality(REGISTRY.get("modalities", name))


class HalfWidthEncoder(nn.Module):
    """A typical slip: tokens of width D // 2 instead of D."""

    def __init__(self, dim, width, horizon):
        super().__init__()
        self.proj = nn.Linear(dim, width // 2)

    def forward(self, past):
        return self.proj(past)


class ConstantEncoder(nn.Module):
    """Ignores the signal: a learned token per step."""

    def __init__(self, dim, width, horizon):
        super().__init__()
        self.tokens = nn.Parameter(torch.randn(horizon, width))

    def forward(self, past):
        return self.tokens.expand(past.shape[0], -1, -1)


class BatchCentredEncoder(nn.Module):
    """Subtracts the batch mean: sample 0's tokens depend on the other samples."""

    def __init__(self, dim, width, horizon):
        super().__init__()
        self.proj = nn.Linear(dim, width)

    def forward(self, past):
        return self.proj(past - past.mean(dim=0, keepdim=True))


class PooledHead(nn.Module):
    """Predicts one step instead of the window: [B, D] -> [B, d]."""

    def __init__(self, width, dim, horizon):
        super().__init__()
        self.proj = nn.Linear(width, dim)

    def forward(self, tokens):
        return self.proj(tokens.mean(dim=1))


def _message(spec, **kwargs) -> str:
    with pytest.raises(AssertionError) as caught:
        check_modality(spec, **kwargs)
    return str(caught.value)


def test_wrong_encoder_output_is_named_with_expected_and_got():
    msg = _message(ModalitySpec(name="proximity", dim=4, encoder=HalfWidthEncoder))
    assert msg.startswith("modality 'proximity': encoder output")
    assert "expected shape [B, T, D] = [3, T, 32]" in msg and "got [3, 4, 16]" in msg


def test_wrong_head_output_is_named():
    msg = _message(ModalitySpec(name="proximity", dim=4, head=PooledHead))
    assert "modality 'proximity': head output" in msg and "[B, H, d] = [3, 4, 4]" in msg and "got [3, 4]" in msg


def test_encoder_that_ignores_its_input_is_named():
    msg = _message(ModalitySpec(name="proximity", dim=4, encoder=ConstantEncoder))
    assert "encoder output does not depend on its input" in msg


def test_encoder_that_mixes_the_batch_is_named():
    msg = _message(ModalitySpec(name="proximity", dim=4, encoder=BatchCentredEncoder))
    assert "encoder mixes the batch" in msg


def test_factory_that_raises_is_named_with_its_arguments():
    def encoder(dim, width, horizon):
        raise ValueError("needs an even dim")

    msg = _message(ModalitySpec(name="proximity", dim=3, encoder=encoder))
    assert "encoder(dim=3, width=32, horizon=4) raised ValueError: needs an even dim" in msg


def test_registry_name_mismatch_is_named():
    spec = ModalitySpec(name="proximity", dim=4)
    REGISTRY.register("modalities", "prox", spec, package="kit-test")
    try:
        msg = _message(spec)  # found in the registry by identity
    finally:
        REGISTRY.unregister("modalities", "prox")
    assert "registered as 'prox' but spec.name is 'proximity'" in msg
    assert "registered as 'prox'" in _message(spec, name="prox")  # or named by the caller
    check_modality(spec, name="proximity")


def test_units_that_do_not_split_the_channels_are_named():
    msg = _message(ModalitySpec(name="wrist", dim=4, units="N | N m | rad"))
    assert "units 'N | N m | rad' name 3 blocks" in msg and "dim 4" in msg


def test_repeated_channel_names_are_named():
    msg = _message(ModalitySpec(name="pair", dim=2, channel_names=("x", "x")))
    assert "channel_names must be distinct, repeated: x" in msg


def _with_range(spec: ModalitySpec, value) -> ModalitySpec:
    """The spec with a ``range`` attribute, whether or not ModalitySpec has that field yet."""
    object.__setattr__(spec, "range", value)
    return spec


def test_range_forms_give_per_channel_bounds():
    low, high = reading_bounds(_with_range(ModalitySpec(name="beams", dim=3), (0.0, [0.3, 0.3, 0.5])))
    assert low.tolist() == [0.0, 0.0, 0.0] and high.tolist() == [0.3, 0.3, 0.5]
    low, high = reading_bounds(_with_range(ModalitySpec(name="beams", dim=2), 40.0))  # saturation +-40
    assert low.tolist() == [-40.0, -40.0] and high.tolist() == [40.0, 40.0]


def test_inverted_or_misshapen_range_is_named():
    msg = _message(_with_range(ModalitySpec(name="beams", dim=3), ([0, 0, 1], [1, 1, 0.5])))
    assert "modality 'beams': range: channel 2 has low 1 >= high 0.5" in msg
    msg = _message(_with_range(ModalitySpec(name="beams", dim=3), ([0, 0], 1)))
    assert "modality 'beams': range.low: expected a number or 3 numbers (dim)" in msg
