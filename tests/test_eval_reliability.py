"""`moss eval` / evaluate() fail fast and in one line: a bad checkpoint before any worker starts,
a worker that dies mid-episode, a sensor adapter that raises; one torch thread while evaluating."""

from __future__ import annotations

import os
import signal
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest
from typer.testing import CliRunner

from moss_core.cli.app import app
from moss_core.registry import REGISTRY
from moss_core.specs import ModalitySpec
from moss_plugins.sim.evaluate import EvalWorkerError, evaluate

runner = CliRunner()


def one_error_line(res) -> str:
    lines = [line for line in res.output.splitlines() if line.startswith("error:")]
    assert len(lines) == 1, res.output
    assert "Traceback" not in res.output
    return lines[0]


@pytest.mark.parametrize("workers", ["1", "2"])
def test_folder_without_checkpoint_fails_at_once(tmp_path, workers):
    (tmp_path / "empty").mkdir()
    t0 = time.monotonic()
    res = runner.invoke(app, ["eval", str(tmp_path / "empty"), "--task", "SortByWeight", "--episodes", "4",
                              "--workers", workers])
    assert res.exit_code == 2
    assert str(tmp_path / "empty") in one_error_line(res)
    assert time.monotonic() - t0 < 60  # no pool respawning a failing initializer


def test_broken_checkpoint_fails_at_once(tmp_path):
    ck = tmp_path / "ck"
    ck.mkdir()
    (ck / "config.json").write_text("{not json")
    (ck / "model.safetensors").write_bytes(b"\x00" * 64)
    res = runner.invoke(app, ["eval", str(ck), "--task", "SortByWeight", "--episodes", "4", "--workers", "2"])
    assert res.exit_code == 2
    one_error_line(res)


class KillerPolicy:
    """Stand-in policy: holds still; in a worker process (MOSS_TEST_KILL=1) it kills itself at its first query."""

    def __init__(self):
        self.parent, self.modalities, self.seen = os.getpid(), (), 0

    def reset(self):
        self.seen += 1

    def predict_action(self, obs, dead=()):
        if os.getpid() != self.parent and obs["observation.state"] is not None and self.kill_now():
            os.kill(os.getpid(), signal.SIGKILL)
        return SimpleNamespace(actions=np.zeros((8, 7), dtype=np.float32))

    def kill_now(self) -> bool:
        return os.environ.get("MOSS_TEST_KILL") == "1"


@pytest.mark.slow  # a process pool and robosuite episodes
def test_dead_worker_stops_the_evaluation_with_one_error(monkeypatch):
    monkeypatch.setenv("MOSS_TEST_KILL", "1")
    t0 = time.monotonic()
    with pytest.raises(EvalWorkerError, match="worker stopped.*unfinished seeds 1000"):
        evaluate(KillerPolicy(), "SortByWeight", episodes=6, seed=1000, workers=2)
    assert time.monotonic() - t0 < 120


class Faulty:
    dim = 2

    def __init__(self, env):
        self.env = env

    def reset(self):
        pass

    def read(self):
        raise RuntimeError("bus timeout")


@pytest.mark.slow  # moss eval on robosuite episodes
def test_raising_adapter_is_one_cli_line_naming_the_plugin(tmp_path):
    sys.modules[__name__].Faulty = Faulty
    REGISTRY.register("modalities", "faulty", ModalitySpec(name="faulty", dim=2, sensors={"robosuite": f"{__name__}:Faulty"}),
                      package="moss-faulty")
    try:
        res = runner.invoke(app, ["collect", "--task", "SortByWeight", "--episodes", "1", "--out", str(tmp_path / "d"),
                                  "--modality", "faulty"])
    finally:
        REGISTRY.unregister("modalities", "faulty")
    assert res.exit_code == 2
    line = one_error_line(res)
    assert "modality 'faulty' (package moss-faulty" in line and "bus timeout" in line


@pytest.mark.slow  # a robosuite evaluation
def test_evaluation_runs_on_one_torch_thread_and_restores(monkeypatch):
    import torch

    seen = []

    class Counting(KillerPolicy):
        def predict_action(self, obs, dead=()):
            seen.append(torch.get_num_threads())
            return super().predict_action(obs, dead)

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        evaluate(Counting(), "SortByWeight", episodes=1, seed=1000, workers=1)
        assert set(seen) == {1}
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_robosuite_logger_passes_info_and_warnings_only_when_verbose():
    """The gate `moss collect/eval --verbose` opens, checked on robosuite's logger in this process."""
    import logging

    from moss_plugins.sim.verbosity import ROBOSUITE_LOGGER, set_verbose

    logger = logging.getLogger(ROBOSUITE_LOGGER)

    def passes(level: int) -> bool:
        return bool(logger.filter(logger.makeRecord(ROBOSUITE_LOGGER, level, __file__, 0, "msg", (), None)))

    try:
        set_verbose(False)
        assert not passes(logging.INFO) and not passes(logging.WARNING) and passes(logging.ERROR)
        set_verbose(True)
        assert passes(logging.INFO) and passes(logging.WARNING)
    finally:
        set_verbose(False)


@pytest.mark.slow  # two `moss collect` processes, each importing robosuite and simulating an episode
def test_robosuite_log_lines_only_with_verbose(tmp_path):
    import subprocess

    def collect(*extra):
        return subprocess.run([sys.executable, "-m", "moss_core.cli", "collect", "--task", "SortByWeight", "--episodes",
                               "1", "--out", str(tmp_path / f"d{len(extra)}"), *extra],
                              capture_output=True, text=True, timeout=300)

    quiet, loud = collect(), collect("--verbose")
    assert quiet.returncode == 0 and loud.returncode == 0, quiet.stderr + loud.stderr
    assert "[robosuite" not in quiet.stdout + quiet.stderr
    assert "[robosuite" in loud.stderr  # controller configuration, macro file
