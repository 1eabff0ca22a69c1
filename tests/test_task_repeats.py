"""task_repeats: a task's frames drawn k times per epoch, the held-out ones never repeated, the
order still a pure function of (seed, step), and bad values refused before anything trains."""

from __future__ import annotations

import numpy as np
import pytest

from moss_core.data.order import batch_indices, repeat_tasks
from moss_core.data.synthetic import write_synthetic
from moss_core.recipe.runner import prepare
from moss_core.recipe.schema import RecipeError, load_recipe

TINY = ["expert_overrides={horizon = 4}", "batch_size=4"]
HOLD = "hold the signal"  # write_synthetic's odd episodes; the even ones "follow the signal"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("syn"), modalities=(), episodes=6, length=10)


def test_repeat_tasks_lists_each_frame_of_a_named_task_k_times_and_the_others_once():
    task_index = np.array([0, 0, 1, 1, 1, 2])
    rows = np.array([5, 0, 2, 4])
    out = repeat_tasks(rows, task_index, ["a", "b", "c"], {"b": 3, "c": 2})
    assert out.tolist() == [5, 5, 0, 2, 2, 2, 4, 4, 4]
    assert repeat_tasks(rows, task_index, ["a", "b", "c"], {}) is rows
    with pytest.raises(ValueError, match=r"\['z'\].*its tasks: \['a', 'b', 'c'\]"):
        repeat_tasks(rows, task_index, ["a", "b", "c"], {"z": 2})


def test_prepare_repeats_the_training_frames_of_a_task_but_not_the_held_out_ones(data):
    split = ["validation_episodes=0.34"]
    plain = prepare(load_recipe("sim_gr00t_small", ["variant=\"base\"", *TINY, *split]), data)
    weighted = prepare(load_recipe("sim_gr00t_small", ["variant=\"base\"", *TINY, *split,
                                                       f'task_repeats={{"{HOLD}" = 3}}']), data)
    ds = plain.dataset
    hold = ds.tasks.index(HOLD)
    counts = np.bincount(weighted.train_rows, minlength=len(ds))
    assert (counts[plain.train_rows] == np.where(ds.task_index[plain.train_rows] == hold, 3, 1)).all()
    assert counts[plain.validation_rows].sum() == 0  # held-out frames stay out of training
    assert np.array_equal(weighted.validation_rows, plain.validation_rows)
    # one epoch of draws (make_batch's indexing, batch 1) holds every HOLD frame three times, the others once
    n = len(weighted.train_rows)
    drawn = np.concatenate([weighted.train_rows[batch_indices(7, s, n, 1)] for s in range(n)])
    assert np.array_equal(np.bincount(drawn, minlength=len(ds)), counts)


@pytest.mark.parametrize("value, message", [
    ('{"hold the signal" = 0}', "integer >= 1"), ('{"hold the signal" = 1.5}', "integer >= 1"),
    ('{"hold the signal" = true}', "integer >= 1"), ("3", "must be a table"),
])
def test_bad_task_repeats_are_refused_by_the_recipe(value, message):
    with pytest.raises(RecipeError, match=message):
        load_recipe("sim_gr00t_small", [f"task_repeats={value}"])


def test_a_task_the_dataset_does_not_hold_is_refused_with_its_tasks(data):
    with pytest.raises(RecipeError, match=r"\['hold the signals'\].*follow the signal"):
        prepare(load_recipe("sim_gr00t_small", ["variant=\"base\"", *TINY, 'task_repeats={"hold the signals" = 2}']), data)
