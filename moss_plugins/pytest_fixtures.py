"""pytest fixtures for moss plugin authors, loaded by pytest through the ``pytest11`` entry
point of moss's ``pyproject.toml`` (nothing to import or list in a ``conftest.py``).

    moss_sim_env        a MossSimEnv for ``moss_task`` observing the embodiment's modalities
                        plus ``moss_modalities``; closed after the test
    moss_demo_episode   one scripted-demonstrator episode in it, reset with ``moss_seed``
                        (a ``moss_plugins.sim.testing.DemoEpisode``: observations, actions,
                        per-frame gripper contact, final info)
    moss_task           "SortByWeight"   )
    moss_seed           0                ) override by parametrizing, e.g.
    moss_modalities     ()               ) @pytest.mark.parametrize("moss_modalities", [[my_spec]])

``moss_modalities`` may hold names or ``ModalitySpec`` objects; a spec that is not installed
as an entry point is registered for the test only.

This module imports neither robosuite nor the simulation suite: they are imported when a
test first uses a simulator fixture, so pytest starts in a core-only install (without
``moss[sim]``), and a simulator fixture used there fails with a line saying what to install.
"""

from __future__ import annotations

import pytest


@pytest.fixture
def moss_task() -> str:
    """The simulation task ``moss_sim_env`` builds (``moss_plugins.sim.TASK_NAMES``)."""
    return "SortByWeight"


@pytest.fixture
def moss_seed() -> int:
    """The seed ``moss_demo_episode`` resets its episode with."""
    return 0


@pytest.fixture
def moss_modalities() -> tuple:
    """Modalities ``moss_sim_env`` observes on top of the embodiment's own (names or specs)."""
    return ()


def _sim_testing():
    """``moss_plugins.sim.testing``, or a test failure naming the missing simulator."""
    try:
        from moss_plugins.sim import testing
    except ImportError as exc:
        pytest.fail(
            f"this fixture needs the simulator: pip install 'moss[sim]' ({type(exc).__name__}: {exc})",
            pytrace=False,
        )
    return testing


@pytest.fixture
def moss_sim_env(moss_task, moss_modalities):
    """A ``MossSimEnv`` for ``moss_task`` observing the embodiment's modalities plus ``moss_modalities``."""
    with _sim_testing().sim_env(moss_task, moss_modalities) as env:
        yield env


@pytest.fixture
def moss_demo_episode(moss_sim_env, moss_seed):
    """One scripted-demonstrator episode in ``moss_sim_env``, reset with ``moss_seed``."""
    return _sim_testing().run_demonstration(moss_sim_env, moss_seed)
