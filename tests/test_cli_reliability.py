"""One CLI error handler: bad input, unwritable or occupied folders, bad plugins and embodiment
files come out as one `error: ...` line (exit 2); Ctrl-C says how to resume."""

from __future__ import annotations

import errno
import importlib.metadata as md
import os
import subprocess
import sys
import textwrap

import pytest
import typer
from typer.testing import CliRunner

from moss_core.cli.app import app
from moss_core.cli.errors import handled
from moss_core.registry import Registry
from moss_core.specs import EmbodimentSpec, SpecError

MOSS = [sys.executable, "-m", "moss_core.cli"]


def moss(*args, timeout=600):
    return subprocess.run(MOSS + list(args), capture_output=True, text=True, timeout=timeout, check=False)


def one_error_line(res, needle):
    assert res.returncode == 2, res.stderr[-2000:]
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr[-2000:]
    assert needle in lines[0], lines[0]


@pytest.mark.slow  # moss build three times in processes
def test_build_out_refuses_a_model_or_run_and_force_replaces(tmp_path, moss_cli):
    out = tmp_path / "model"
    args = ["build", "--embodiment", "robosuite_panda", "--modalities", "torque", "--expert", "pi0", "--out", str(out)]
    assert moss_cli(*args).returncode == 0
    before = (out / "model.safetensors").read_bytes()
    one_error_line(moss_cli(*args), "already holds config.json, model.safetensors")
    assert (out / "model.safetensors").read_bytes() == before
    run = tmp_path / "run"
    (run / "final").mkdir(parents=True)
    one_error_line(moss_cli(*args[:-1], str(run)), "already holds final")
    assert moss_cli(*args, "--force").returncode == 0


def test_an_unwritable_out_fails_before_building(tmp_path, moss_cli):
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    res = moss_cli("build", "--modalities", "torque", "--out", str(blocker / "model"))
    one_error_line(res, str(blocker))
    assert "building" not in res.stdout


@pytest.mark.parametrize("exc, needle", [
    (PermissionError(errno.EACCES, "Permission denied", "/data/run"), "/data/run: Permission denied (no permission"),
    (OSError(errno.ENOSPC, "No space left on device", "/data/x.parquet"), "/data/x.parquet: No space left on device (the disk is full"),
])
def test_os_errors_are_one_line_naming_the_file(exc, needle, capsys):
    with pytest.raises(typer.Exit) as info, handled():
        raise exc
    assert info.value.exit_code == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: {needle}" or err.startswith(f"error: {needle}")


@pytest.mark.parametrize("value, shown", [("-3", "-3"), ("0", "0"), ("7.9", "7.9"), ("true", "True"),
                                          ('"seven"', "'seven'")])
def test_embodiment_dims_must_be_positive_integers(tmp_path, value, shown):
    path = tmp_path / "arm.toml"
    path.write_text(textwrap.dedent(f"""
        name = "arm"
        [action]
        dim = 3
        [state]
        dim = 3
        [sensors.torque]
        dim = {value}
    """))
    with pytest.raises(SpecError) as info:
        EmbodimentSpec.from_toml(path)
    assert str(path) in str(info.value) and f"[sensors.torque] dim must be a positive integer, got {shown}" in str(info.value)
    path.write_text(path.read_text().replace("[action]\ndim = 3", f"[action]\ndim = {value}"))
    with pytest.raises(SpecError, match=r"\[action\] dim must be a positive integer"):
        EmbodimentSpec.from_toml(path)


@pytest.mark.slow  # the real entry point, in a process
def test_a_bad_embodiment_file_through_the_cli(tmp_path):  # the real entry point: exit code 2
    path = tmp_path / "arm.toml"
    path.write_text('name = "arm"\n[action]\ndim = -2\n[state]\ndim = 3\n')
    one_error_line(moss("build", "--embodiment", str(path), "--modalities", ""), f"{path}: [action] dim")


def test_entry_points_that_are_not_specs_fail_alone(tmp_path, monkeypatch):
    (tmp_path / "fake_plugin.py").write_text(textwrap.dedent("""
        from moss_core.specs import ModalitySpec
        good = ModalitySpec(name="proximity", dim=4)
        misnamed = ModalitySpec(name="sonar", dim=2)
        not_a_spec = {"name": "oops", "dim": 3}
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    eps = [md.EntryPoint(name=n, value=v, group="moss.modalities") for n, v in
           (("proximity", "fake_plugin:good"), ("radar", "fake_plugin:misnamed"), ("oops", "fake_plugin:not_a_spec"))]
    monkeypatch.setattr(md, "entry_points", lambda group: [e for e in eps if e.group == group])
    reg = Registry()
    assert reg.names("modalities") == ["proximity"]
    failures = {f.name: f.error for f in reg.failures("modalities")}
    assert "resolves to a dict, not a ModalitySpec" in failures["oops"]
    assert "'radar' differs from the spec's name 'sonar'" in failures["radar"]


def test_ctrl_c_prints_how_to_resume(tmp_path, monkeypatch):
    from moss_core.recipe import runner

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "train", interrupted)
    res = CliRunner().invoke(app, ["train", "sim_pi0_small", "--data", str(tmp_path), "--out", str(tmp_path / "run")])
    assert res.exit_code == 130
    assert f"resume with: moss train --resume {tmp_path / 'run'}" in res.output


@pytest.mark.slow  # robosuite episodes in three processes
def test_two_concurrent_collect_appends_leave_a_loadable_dataset(tmp_path, moss_cli):
    from moss_core.data.lerobot import LeRobotDataset

    out = tmp_path / "ds"
    base = ["collect", "--task", "SortByWeight", "--out", str(out)]
    assert moss_cli(*base, "--episodes", "1").returncode == 0  # the dataset both processes append to
    procs = [subprocess.Popen(MOSS + base + ["--episodes", "2", "--append", "--seed", str(s)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=dict(os.environ)) for s in (100, 200)]
    results = [(p.wait(timeout=600), p.stderr.read()) for p in procs]
    ok = [rc for rc, _ in results if rc == 0]
    refused = [err for rc, err in results if rc != 0]
    assert len(ok) >= 1
    for err in refused:
        assert "being written by another process" in err, err[-2000:]
    ds = LeRobotDataset(out)  # loads, and holds exactly the committed episodes
    assert len(ds.episodes) == 1 + 2 * len(ok)
    assert [e["episode_index"] for e in ds.episodes] == list(range(len(ds.episodes)))
    print(f"concurrent appends: {len(ok)} committed, {len(refused)} refused")


def test_a_message_that_starts_with_a_quoted_name_keeps_its_quotes():
    """An error naming a key first ('observation.state' has 10 values ...) prints whole; only a
    message wrapped entirely in quotes (a KeyError's repr) loses them."""
    from moss_core.cli.errors import message_of
    from moss_core.policy import ObservationError

    msg = "'observation.state' has 10 values (shape [10]), the policy expects 9"
    assert message_of(ObservationError(msg)) == msg
    assert message_of(KeyError("no feature 'observation.wrench'")) == "no feature 'observation.wrench'"
    assert message_of(ValueError("'whole message quoted'")) == "whole message quoted"
