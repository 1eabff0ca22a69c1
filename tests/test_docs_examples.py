"""Every example in docs/plugins.md runs: a modality with its own encoder, head and sensor
adapter; an embodiment file; a user-defined expert; a user-defined backbone."""

from pathlib import Path

import pytest
import torch

from moss_core.builder import build_policy, example_batch
from moss_core.registry import REGISTRY

EXAMPLES = Path(__file__).resolve().parents[1] / "docs" / "examples"


@pytest.fixture
def proximity():
    from proximity_plugin import proximity

    REGISTRY.register("modalities", "proximity", proximity, package="docs-example")
    yield proximity
    REGISTRY.unregister("modalities", "proximity")


def test_modality_with_own_encoder_and_head_on_own_embodiment(proximity):
    from proximity_plugin import ConvEncoder, MLPHead

    model = build_policy(EXAMPLES / "proxbot.toml", ["proximity", "torque"], expert="gr00t_n15")
    stream = model.streams["proximity"]
    assert isinstance(stream.encoder, ConvEncoder) and isinstance(stream.head, MLPHead)
    batch = example_batch(model, 2)
    out = model.compute_loss(batch)
    assert torch.isfinite(out["loss"]) and out["phy/proximity"].item() > 0
    assert model.sample(batch).futures["proximity"].shape == (2, model.config.horizon, 4)


def test_user_expert_builds_trains_and_samples(tiny_expert):
    model = build_policy("robosuite_panda", ["tactile"], expert="tiny", backbone_kwargs={"env_dim": 3})
    batch = example_batch(model, 2)
    model.compute_loss(batch)["loss"].backward()
    assert model.sample(batch).actions.shape == (2, 8, 7)


def test_user_backbone():
    from mean_backbone import StateMLPBackbone

    REGISTRY.register("backbones", "statemlp", StateMLPBackbone, package="docs-example")
    try:
        model = build_policy("franka", ["tactile", "torque"], backbone="statemlp")
        feats, mask = model.backbone(example_batch(model, 2))
        assert feats.shape == (2, 4, model.expert.config.cond_dim) and mask.all()
        assert torch.isfinite(model.compute_loss(example_batch(model, 2))["loss"])
    finally:
        REGISTRY.unregister("backbones", "statemlp")


def test_command_plugin_adds_its_command_and_prints_the_sensors():
    """The docs' `moss sensors franka`, on a fresh app through the registry's `commands` group."""
    import typer
    from sensors_command import register
    from typer.testing import CliRunner

    from moss_core.cli.app import register_commands

    REGISTRY.register("commands", "sensors", register, package="docs-example")
    try:
        app = typer.Typer()
        register_commands(app)
        result = CliRunner().invoke(app, ["sensors", "franka"])
    finally:
        REGISTRY.unregister("commands", "sensors")
    assert result.exit_code == 0, result.output
    assert result.output.splitlines() == ["tactile  30-d  15 Hz", "torque  7-d  15 Hz"]


@pytest.mark.slow  # robosuite episode
def test_sensor_adapter_feeds_the_simulator(proximity):
    from moss_plugins.sim.env import MossSimEnv

    env = MossSimEnv("SortByWeight", modalities=["proximity"])
    try:
        obs, _ = env.reset(seed=0)
        first = obs["observation.proximity"]
        assert first.shape == (4,) and first[0] > 0.05  # the gripper starts above the table
        for _ in range(10):
            obs, *_ = env.step(env.action_space.sample() * 0 + [0, 0, -1, 0, 0, 0, -1])
        assert obs["observation.proximity"][0] < first[0]  # moving down brings the table closer
    finally:
        env.close()


# -- every code block of docs/plugins.md -------------------------------------------------------
PLUGINS_MD = EXAMPLES.parent / "plugins.md"
EXAMPLE_FILES = sorted(p for p in EXAMPLES.iterdir() if p.suffix in (".py", ".toml"))


def code_blocks(lang: str) -> list[str]:
    """The ```lang fenced blocks of docs/plugins.md, in order."""
    blocks, current = [], None
    for line in PLUGINS_MD.read_text().splitlines():
        if current is None and line.strip() == f"```{lang}":
            current = []
        elif current is not None and line.strip() == "```":
            blocks.append("\n".join(current))
            current = None
        elif current is not None:
            current.append(line)
    return blocks


def excerpt_of(block: str) -> Path | None:
    """The example file that contains ``block`` as consecutive lines, if any."""
    want = block.strip("\n").splitlines()
    for path in EXAMPLE_FILES:
        lines = path.read_text().splitlines()
        if any(lines[i : i + len(want)] == want for i in range(len(lines) - len(want) + 1)):
            return path
    return None


def resolve_target(target: str):
    """An entry point's "module:attr"; ``my_pkg.`` stands for docs/examples (on sys.path)."""
    import importlib

    module, _, attr = target.removeprefix("my_pkg.").partition(":")
    obj = importlib.import_module(module)
    for part in attr.split(".") if attr else []:
        obj = getattr(obj, part)
    return obj


def test_plugins_md_has_the_tutorial_blocks():
    assert len(code_blocks("python")) >= 5 and len(code_blocks("toml")) >= 3 and len(code_blocks("bash")) >= 2
    commands = bash_commands()
    assert any(c.startswith("moss ") for c in commands) and any(c.startswith("pytest ") for c in commands)


@pytest.mark.parametrize("index", range(len(code_blocks("python"))))
def test_python_block_is_an_excerpt_of_a_tested_example_or_runs(index):
    """An excerpt of a docs/examples file (each is run by a test here) or a block that runs alone."""
    block = code_blocks("python")[index]
    if excerpt_of(block) is None:
        exec(compile(block, f"docs/plugins.md python block {index}", "exec"), {})


@pytest.mark.parametrize("index", range(len(code_blocks("toml"))))
def test_toml_block_parses_and_its_entry_points_resolve(index):
    import tomllib

    from moss_core.backbones import Backbone
    from moss_core.experts.base import ActionExpert
    from moss_core.specs import EmbodimentSpec, ModalitySpec

    data = tomllib.loads(code_blocks("toml")[index])
    kinds = {"moss.modalities": ModalitySpec, "moss.experts": ActionExpert, "moss.backbones": Backbone,
             "moss.embodiments": EmbodimentSpec}
    groups = data.get("project", {}).get("entry-points", {})
    for group, entries in groups.items():
        for name, target in entries.items():
            obj = resolve_target(target)
            if group == "moss.commands":  # a register(app) callable
                assert callable(obj), (group, name, obj)
                continue
            kind = kinds[group]
            assert isinstance(obj, kind) or (isinstance(obj, type) and issubclass(obj, kind)), (group, name, obj)
            if group == "moss.modalities":
                assert obj.name == name  # the entry-point name is the spec's name
    if not groups:  # an embodiment file
        assert EmbodimentSpec.from_dict(data).sensors


def bash_commands() -> list[str]:
    return [line for block in code_blocks("bash") for line in block.splitlines() if line.strip()]


@pytest.mark.parametrize("command", [pytest.param(c, marks=pytest.mark.slow) if c.startswith("pytest ") else c
                                     for c in bash_commands()])  # slow: a pytest process
def test_every_bash_command_runs(command, proximity, tiny_expert, monkeypatch):
    """`moss ...` lines run in-process (with the examples registered); `pytest FILE` runs FILE."""
    import shlex
    import subprocess
    import sys

    from typer.testing import CliRunner

    from moss_core.cli.app import app

    root = EXAMPLES.parents[1]
    monkeypatch.chdir(root)
    words = shlex.split(command)
    if words[0] == "moss":
        result = CliRunner().invoke(app, words[1:])
        assert result.exit_code == 0, (command, result.output)
    else:
        assert words[0] == "pytest", f"docs/plugins.md shows a command this test cannot run: {command}"
        # -n 0: one process (this repository's addopts would start a pytest-xdist worker per core)
        run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-n", "0", *words[1:]],
                             cwd=root, capture_output=True, text=True, timeout=300, check=False)
        assert run.returncode == 0, (command, run.stdout[-3000:], run.stderr[-3000:])
        assert " passed" in run.stdout and "skipped" not in run.stdout
