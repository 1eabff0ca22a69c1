"""The `moss` command end to end, and third-party plugin packages built and installed for real.

Each plugin package is a throwaway project with an entry point, installed once per session
with pip (no network, no build isolation; conftest's ``plugin_site``) into its own target
folder that the `moss` subprocess sees through PYTHONPATH, so nothing leaks into the
interpreter running the tests.  Commands without plugins run in-process (``moss_cli``).
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest

MOSS = [sys.executable, "-m", "moss_core.cli"]


def run_moss(*args, pythonpath: Path | str | None = None, timeout=600):
    """`moss ARGS` in a new interpreter; ``pythonpath``: plugin folders (os.pathsep-joined) it sees."""
    env = dict(os.environ)
    if pythonpath is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(pythonpath), env.get("PYTHONPATH", "")])
    return subprocess.run(MOSS + list(args), capture_output=True, text=True, env=env, timeout=timeout)


GOOD = """
from moss_core import EmbodimentSpec, ModalitySpec

proximity = ModalitySpec(name="proximity", dim=4)

proxbot = EmbodimentSpec.from_dict({
    "name": "proxbot",
    "action": {"dim": 7},
    "state": {"dim": 7},
    "sensors": {"proximity": {"dim": 4}, "torque": {"dim": 7}},
})
"""


COMMANDS = """
import typer


def register(app: typer.Typer) -> None:
    \"\"\"hello: greets from a third-party package\"\"\"
    @app.command("hello")
    def hello(name: str = typer.Option("world", "--name")) -> None:
        typer.echo(f"hello {name} from a command plugin")


def register_raises(app: typer.Typer) -> None:
    raise RuntimeError("gpu driver missing")
"""


@pytest.fixture(scope="module")
def plugins(plugin_site):
    good = plugin_site("moss-proximity", "moss_proximity",
                       {"moss.modalities": {"proximity": "moss_proximity:proximity"},
                        "moss.embodiments": {"proxbot": "moss_proximity:proxbot"}}, GOOD)
    broken = plugin_site("moss-broken", "moss_broken", {"moss.modalities": {"sonar": "moss_broken:sonar"}},
                         "raise RuntimeError('sonar driver missing')\n")
    dup = plugin_site("moss-dup", "moss_dup", {"moss.modalities": {"proximity": "moss_dup:proximity"}},
                      "from moss_core import ModalitySpec\nproximity = ModalitySpec(name='proximity', dim=4)\n")
    commands = plugin_site("moss-hello", "moss_hello", {"moss.commands": {"hello": "moss_hello:register"}}, COMMANDS)
    broken_commands = plugin_site("moss-badcmd", "moss_badcmd",
                                  {"moss.commands": {"badimport": "moss_badcmd.missing:register",
                                                     "badregister": "moss_badcmd:register_raises"}}, COMMANDS)

    def site(*folders: Path) -> str:
        return os.pathsep.join(map(str, folders))

    return {
        "commands": site(commands),
        "broken_commands": site(commands, broken_commands),
        "good": site(good),
        "broken": site(good, broken),
        "dup": site(good, dup),
    }


def test_a_command_plugin_that_raises_is_recorded_and_the_others_register(monkeypatch):
    """In-process: register_commands over a registry holding a sound and a raising command plugin."""
    import typer

    from moss_core.cli import app as cli_app
    from moss_core.registry import Registry

    namespace: dict = {}
    exec(COMMANDS, namespace)
    registry = Registry()
    registry.register("commands", "hello", namespace["register"], package="moss-hello")
    registry.register("commands", "badregister", namespace["register_raises"], package="moss-badcmd")
    monkeypatch.setattr(cli_app, "REGISTRY", registry)
    app = typer.Typer()
    cli_app.register_commands(app)
    assert {"hello", "build", "train"} <= cli_app.command_names(app)
    failures = {f.name: f for f in registry.failures("commands")}
    assert failures["badregister"].package == "moss-badcmd" and failures["badregister"].error == "RuntimeError: gpu driver missing"


@pytest.mark.slow  # a `moss` process per plugin site (fast in-process checks: the test above, test_registry_and_specs)
def test_third_party_modality_and_embodiment_are_listed_and_built(plugins):
    r = run_moss("list", "modalities", pythonpath=plugins["good"])
    assert r.returncode == 0, r.stderr
    assert "proximity" in r.stdout and "moss-proximity" in r.stdout and "tactile" in r.stdout
    r = run_moss("build", "--embodiment", "proxbot", "--modalities", "proximity,torque", pythonpath=plugins["good"])
    assert r.returncode == 0, r.stderr
    assert "stream: proximity (d=4)" in r.stdout and "stream: torque (d=7)" in r.stdout


@pytest.mark.slow  # a `moss` process per plugin site (fast in-process checks: the test above, test_registry_and_specs)
def test_plugin_that_raises_on_import_is_reported_and_isolated(plugins):
    r = run_moss("list", "modalities", pythonpath=plugins["broken"])
    assert r.returncode != 0
    assert "proximity" in r.stdout  # the others still load
    assert "modality 'sonar' from package moss-broken failed to load: RuntimeError: sonar driver missing" in r.stdout
    r = run_moss("build", "--embodiment", "proxbot", "--modalities", "proximity", pythonpath=plugins["broken"])
    assert r.returncode == 0, r.stderr
    r = run_moss("build", "--embodiment", "proxbot", "--modalities", "sonar", pythonpath=plugins["broken"])
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "sonar driver missing" in r.stderr


@pytest.mark.slow  # a `moss` process per plugin site (fast in-process checks: the test above, test_registry_and_specs)
def test_two_packages_claiming_one_name_is_a_clear_error(plugins):
    r = run_moss("list", "modalities", pythonpath=plugins["dup"])
    assert r.returncode == 2
    line = r.stderr.strip()
    assert line.count("\n") == 0
    assert "modality 'proximity' is registered by more than one package" in line
    assert "moss-dup" in line and "moss-proximity" in line


@pytest.mark.slow  # a `moss` process per plugin site (fast in-process checks: the test above, test_registry_and_specs)
def test_command_plugin_adds_a_command_and_is_listed(plugins, moss_cli):
    r = run_moss("hello", "--name", "moss", pythonpath=plugins["commands"])
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "hello moss from a command plugin"
    r = run_moss("list", "commands", pythonpath=plugins["commands"])
    assert r.returncode == 0, r.stderr
    assert "moss-hello" in r.stdout and "greets from a third-party package" in r.stdout
    assert "sim" in r.stdout and "experiment" in r.stdout  # moss's own command plugins, same group
    r = moss_cli("--help")  # nothing leaked into the interpreter running the tests
    assert "hello" not in r.stdout and "collect" in r.stdout


@pytest.mark.slow  # a `moss` process per plugin site (fast in-process checks: the test above, test_registry_and_specs)
def test_broken_command_plugins_fail_in_isolation(plugins):
    site = plugins["broken_commands"]
    r = run_moss("hello", pythonpath=site)  # the healthy plugin still works
    assert r.returncode == 0 and "hello world" in r.stdout, r.stderr
    r = run_moss("build", "--embodiment", "franka", "--modalities", "torque", pythonpath=site)
    assert r.returncode == 0, r.stderr
    r = run_moss("list", "commands", pythonpath=site)
    assert r.returncode == 1
    assert "command plugin 'badimport' from package moss-badcmd failed to load: ModuleNotFoundError" in r.stdout
    assert "command plugin 'badregister' from package moss-badcmd failed to load: RuntimeError: gpu driver missing" in r.stdout
    r = run_moss("frobnicate", pythonpath=site)  # a command a broken plugin may have meant to add
    assert r.returncode == 2
    line = r.stderr.strip()
    assert line.count("\n") == 0 and line.startswith("error: unknown command 'frobnicate'")
    assert "'badregister' from package moss-badcmd failed to load: RuntimeError: gpu driver missing" in line


def _known(group: str) -> str:
    from moss_core.registry import REGISTRY

    return ", ".join(REGISTRY.names(group))  # whatever modality plugins are installed beside moss


@pytest.mark.parametrize(
    "args, needle",
    [
        (["build", "--modalities", "tactil"], f"unknown modality 'tactil'; known modalities: {_known('modalities')} (did you mean 'tactile'?)"),
        (["build", "--embodiment", "frank"], "did you mean 'franka'?"),
        (["build", "--expert", "groot"], "unknown expert 'groot'"),
        (["build", "--embodiment", "franka", "--modalities", "force"], "embodiment 'franka' has no sensor for modality 'force'"),
        (["build", "--size", "huge"], "expert 'gr00t_n15' has no size 'huge'; sizes: "),
        (["list", "plugins"], "unknown registry group 'plugins'"),
    ],
)
def test_bad_input_is_one_line_and_nonzero(args, needle, moss_cli):
    r = moss_cli(*args)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert needle in r.stderr and r.stderr.strip().count("\n") == 0, r.stderr


def test_dim_mismatch_names_both_numbers(tmp_path, moss_cli):
    emb = tmp_path / "bot.toml"
    emb.write_text('name = "bot"\n[action]\ndim = 7\n[state]\ndim = 7\n[sensors.tactile]\ndim = 20\n')
    r = moss_cli("build", "--embodiment", str(emb), "--modalities", "tactile")
    assert r.returncode == 2
    assert "sensor has dim 20, modality spec declares dim 30" in r.stderr


def test_build_out_writes_loadable_model(tmp_path, moss_cli):
    r = moss_cli("build", "--embodiment", "franka", "--modalities", "tactile,torque", "--out", str(tmp_path / "m"))
    assert r.returncode == 0, r.stderr
    from safetensors import safe_open

    from moss_core.model_files import load_model

    with safe_open(str(tmp_path / "m" / "model.safetensors"), "pt") as f:
        keys = list(f.keys())
    assert any(k.startswith("expert.") for k in keys)
    assert any(k.startswith("streams.tactile.") for k in keys) and any(k.startswith("streams.torque.") for k in keys)
    model = load_model(tmp_path / "m")
    assert model.config.embodiment == "franka" and model.config.modalities == ("tactile", "torque")


@pytest.mark.slow  # full-size FLOP counting
@pytest.mark.parametrize("expert", ["gr00t_n15", "pi0"])
def test_full_size_builds_for_both_experts(expert, moss_cli):
    r = moss_cli("build", "--embodiment", "franka", "--modalities", "tactile,torque", "--size", "full", "--expert", expert)
    assert r.returncode == 0, r.stderr
    assert "stream: tactile (d=30)" in r.stdout and "total" in r.stdout


def _stream_row(stdout: str, modality: str) -> tuple[int, float]:
    """(params, FLOPs/chunk) of a stream's row in the `moss build` table."""
    row = next(line for line in stdout.splitlines() if f"stream: {modality} " in line)
    cells = [c.strip() for c in row.split("│") if c.strip()]
    value, unit = cells[-1].split()
    return int(cells[2].replace(",", "")), float(value) * {"K": 1e3, "M": 1e6, "G": 1e9, "T": 1e12}[unit]


def test_build_stream_width_narrows_each_stream_and_saves_the_options(tmp_path, moss_cli):
    base = ["build", "--embodiment", "franka", "--modalities", "tactile,torque"]
    wide = moss_cli(*base)
    lean = moss_cli(*base, "--stream-width", "32", "--silent-start", "--out", str(tmp_path / "m"))
    assert wide.returncode == 0 and lean.returncode == 0, wide.stderr + lean.stderr
    assert "streams at width 32" in lean.stdout and "silent start" in lean.stdout
    for m in ("tactile", "torque"):
        (p_wide, f_wide), (p_lean, f_lean) = _stream_row(wide.stdout, m), _stream_row(lean.stdout, m)
        assert p_lean < p_wide and f_lean < f_wide
    from moss_core.model_files import load_model

    model = load_model(tmp_path / "m")
    assert model.config.stream_width == 32 and model.config.silent_start
    assert all(s.member.width == 32 and s.gate is not None for s in model.streams.values())
    bad = moss_cli(*base, "--stream-width", "31")
    assert bad.returncode == 2 and bad.stderr.startswith("error: ") and len(bad.stderr.strip().splitlines()) == 1
    assert "stream width 31" in bad.stderr
