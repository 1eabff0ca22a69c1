"""Registry (entry points, isolation of broken plugins, duplicates) and spec validation."""

import textwrap

import pytest

from moss_core import EmbodimentSpec, ModalitySpec, SpecError
from moss_core.builder import build_policy, make_config
from moss_core.registry import REGISTRY, DuplicateNameError, Registry, UnknownNameError


def test_builtins_register_through_entry_points():
    assert {"tactile", "torque", "force", "wrench"} <= set(REGISTRY.names("modalities"))
    assert {"franka", "openarm_inspire", "robosuite_panda"} <= set(REGISTRY.names("embodiments"))
    assert {"gr00t_n15", "pi0"} <= set(REGISTRY.names("experts"))
    assert {"lowdim", "image", "cached"} <= set(REGISTRY.names("backbones"))
    assert REGISTRY.entry("modalities", "tactile").package == "moss"
    assert REGISTRY.get("modalities", "tactile").dim == 30


def test_unknown_name_lists_known_and_suggests():
    with pytest.raises(UnknownNameError) as e:
        REGISTRY.get("modalities", "tactil")
    msg = str(e.value)
    assert "unknown modality 'tactil'" in msg and "torque" in msg and "did you mean 'tactile'" in msg


def test_runtime_duplicate_from_two_packages_is_an_error():
    reg = Registry()
    reg.register("modalities", "proximity", ModalitySpec("proximity", 4), package="pkg-a")
    with pytest.raises(DuplicateNameError, match="pkg-a and pkg-b"):
        reg.register("modalities", "proximity", ModalitySpec("proximity", 4), package="pkg-b")


def test_minimal_modality_gets_default_encoder_and_head():
    import torch

    spec = ModalitySpec(name="proximity", dim=4)
    enc, head = spec.make_encoder(32, 16), spec.make_head(32, 16)
    assert enc(torch.randn(2, 16, 4)).shape == (2, 16, 32)
    assert head(torch.randn(2, 16, 32)).shape == (2, 16, 4)


def test_tactile_encoder_is_a_set_encoder_over_units():
    import torch

    enc = REGISTRY.get("modalities", "tactile").make_encoder(32, 8)
    x = torch.randn(1, 8, 30)
    # permuting units changes the output only through the unit embeddings: with them zeroed
    # the encoder is invariant to the order of the 10 units
    with torch.no_grad():
        enc.unit_embed.zero_()
    perm = torch.randperm(10)
    xp = x.view(1, 8, 10, 3)[:, :, perm].reshape(1, 8, 30)
    torch.testing.assert_close(enc(x), enc(xp), atol=1e-6, rtol=1e-5)


def test_embodiment_files_and_validation(tmp_path):
    franka = REGISTRY.get("embodiments", "franka")
    assert franka.action.dim == 8 and franka.sensors["tactile"].dim == 30 and franka.sensors["torque"].dim == 7
    arm = REGISTRY.get("embodiments", "openarm_inspire")
    assert arm.action.dim == 26 and arm.sensors["force"].dim == 12
    with pytest.raises(SpecError, match="no sensor for modality 'force'.*its sensors: tactile, torque"):
        make_config("franka", ["force"])
    bad = tmp_path / "bad.toml"
    bad.write_text(textwrap.dedent("""
        name = "bad"
        [action]
        dim = 3
        [state]
        dim = 3
        [sensors.torque]
        dim = 5
    """))
    with pytest.raises(SpecError, match="sensor has dim 5, modality spec declares dim 7"):
        make_config(str(bad), ["torque"])
    spec = EmbodimentSpec.from_toml(bad)
    assert spec.name == "bad" and spec.source == str(bad)
    with pytest.raises(SpecError, match="missing required key 'state'"):
        EmbodimentSpec.from_dict({"name": "x", "action": {"dim": 1}})


def test_bimanual_force_stream_takes_the_sensor_width():
    model = build_policy("openarm_inspire", ["force"], expert="gr00t_n15", size="small")
    assert model.streams["force"].dim == 12
