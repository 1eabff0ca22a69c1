"""The proximity plugin's own tests, written with moss's plugin-author kit.

Run with ``pytest``: the kit's fixtures (``moss_sim_env``, ``moss_demo_episode`` and their
``moss_task`` / ``moss_seed`` / ``moss_modalities`` knobs) come with moss, nothing to import.
"""

import pytest
from proximity_plugin import proximity

from moss_core.testing import check_modality
from moss_plugins.sim.testing import check_sensor_adapter


def test_the_modality_is_well_formed():
    check_modality(proximity)  # encoder [B, H, 4] -> [B, T, D], head [B, H, D] -> [B, H, 4], fields


@pytest.mark.parametrize("task", ["SortByWeight", "BoardWipe"])
def test_the_adapter_reads_a_real_episode(task):
    check_sensor_adapter(proximity, task=task, seed=0)  # dim, float32, finite, reacts, reset contract


@pytest.mark.parametrize("moss_modalities", [[proximity]])
def test_the_beams_see_the_block_come_closer(moss_demo_episode):
    beams = moss_demo_episode.readings("proximity")  # [T+1, 4], m
    touching = moss_demo_episode.contact  # [T+1], the gripper touches the block
    assert beams[0].min() > 0.1  # the episode starts with the gripper well above the table
    assert beams[touching].mean() < 0.5 * beams[~touching].mean()  # the grasp brings the block under the beams
