"""moss simulation suite: robosuite tasks with a hidden physical variable, as gymnasium envs.

Importing this package registers ``moss/<Task>-v0`` with gymnasium (gymnasium 1.x loads no
plugin entry points), so either

    import moss_plugins.sim; gymnasium.make("moss/SortByWeight-v0")
    gymnasium.make("moss_plugins.sim:moss/SortByWeight-v0")   # imports this module for you

Keyword arguments go to :class:`moss_plugins.sim.env.MossSimEnv` (``modalities=("proximity",)``
adds a third-party modality, ``render=True`` adds ``observation.images.agentview``).
"""

from __future__ import annotations

import gymnasium as gym

from moss_plugins.sim import verbosity

verbosity.install()  # before robosuite's first import: its per-env INFO / WARNING lines only with --verbose

TASK_NAMES = ("SortByWeight", "FragileGrasp", "BoardWipe")


def gym_id(task: str) -> str:
    return f"moss/{task}-v0"


def _register() -> None:
    from moss_plugins.sim.tasks import TASKS

    for name, cls in TASKS.items():
        if gym_id(name) not in gym.registry:
            gym.register(id=gym_id(name), entry_point="moss_plugins.sim.env:MossSimEnv",
                         kwargs={"task": name}, max_episode_steps=None, disable_env_checker=True)


_register()
