"""The kit's pytest fixtures arrive through the pytest11 entry point, import no simulator
until a test uses one, and let pytest start in a core-only install (robosuite hidden)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

SIMULATOR = ("robosuite", "mujoco", "gymnasium", "trimesh")

# Hides the simulator packages from every import, as in an install without moss[sim].
HIDE_SIMULATOR = textwrap.dedent(
    f"""
    import sys

    class HideSimulator:
        def find_spec(self, name, path=None, target=None):
            if name.partition(".")[0] in {SIMULATOR!r}:
                raise ModuleNotFoundError(f"No module named {{name!r}} (hidden: core-only install)", name=name)
            return None

    sys.meta_path.insert(0, HideSimulator())
    """
)

CORE_TEST = textwrap.dedent(
    """
    import sys

    from moss_core import ModalitySpec
    from moss_core.testing import check_modality


    def test_core_only():
        check_modality(ModalitySpec(name="proximity", dim=4))
        assert not {"robosuite", "mujoco", "moss_plugins.sim"} & set(sys.modules)
    """
)

SIM_TEST = textwrap.dedent(
    """
    def test_needs_the_simulator(moss_sim_env):
        pass
    """
)


def _pytest(tmp_path: Path, hide_simulator: bool, *args: str) -> subprocess.CompletedProcess:
    env_dir = tmp_path / "site"
    env_dir.mkdir(exist_ok=True)
    pythonpath = []
    if hide_simulator:
        (env_dir / "sitecustomize.py").write_text(HIDE_SIMULATOR)
        pythonpath.append(str(env_dir))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(pythonpath)}
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *args],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300, check=False)


def test_the_hiding_works(tmp_path):
    (tmp_path / "site").mkdir()
    (tmp_path / "site" / "sitecustomize.py").write_text(HIDE_SIMULATOR)
    env = {**os.environ, "PYTHONPATH": str(tmp_path / "site")}
    probe = subprocess.run([sys.executable, "-c", "import robosuite"], env=env, capture_output=True, text=True, check=False)
    assert probe.returncode != 0 and "hidden: core-only install" in probe.stderr


def test_fixtures_arrive_through_the_pytest11_entry_point_in_this_session(request):
    """The fast check: this very session loaded the plugin by its entry-point name, fixtures and all."""
    plugin = request.config.pluginmanager.get_plugin("moss")  # setuptools plugins register under the entry point's name
    assert plugin is not None and plugin.__name__ == "moss_plugins.pytest_fixtures"
    assert request.getfixturevalue("moss_task") == "SortByWeight" and request.getfixturevalue("moss_seed") == 0
    assert all(callable(getattr(plugin, name, None)) for name in ("moss_sim_env", "moss_demo_episode", "moss_modalities"))


@pytest.mark.slow  # a pytest process (as are the next three)
def test_fixtures_are_registered_through_the_entry_point_without_a_simulator(tmp_path):
    (tmp_path / "test_core.py").write_text(CORE_TEST)
    listing = _pytest(tmp_path, True, "--fixtures", "test_core.py")
    assert listing.returncode == 0, listing.stdout + listing.stderr
    for fixture in ("moss_sim_env", "moss_demo_episode", "moss_task", "moss_seed", "moss_modalities"):
        assert fixture in listing.stdout, fixture
    assert "moss_plugins/pytest_fixtures.py" in listing.stdout


@pytest.mark.slow
def test_pytest_starts_and_runs_core_tests_without_a_simulator(tmp_path):
    (tmp_path / "test_core.py").write_text(CORE_TEST)
    run = _pytest(tmp_path, True, "test_core.py")
    assert run.returncode == 0, run.stdout + run.stderr
    assert "1 passed" in run.stdout


@pytest.mark.slow
def test_collection_imports_no_simulator_even_when_installed(tmp_path):
    (tmp_path / "test_core.py").write_text(CORE_TEST)
    run = _pytest(tmp_path, False, "test_core.py")
    assert run.returncode == 0, run.stdout + run.stderr


@pytest.mark.slow
def test_a_simulator_fixture_without_a_simulator_says_what_to_install(tmp_path):
    (tmp_path / "test_sim.py").write_text(SIM_TEST)
    run = _pytest(tmp_path, True, "test_sim.py")
    assert run.returncode == 1, run.stdout + run.stderr
    assert "1 error" in run.stdout
    assert "this fixture needs the simulator: pip install 'moss[sim]'" in run.stdout
