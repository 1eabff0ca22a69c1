"""Runner: stage 1 leaves the expert bit-identical, base / one-stage / init_from switches, bad input
stops before anything is written."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from moss_core.data.lerobot import DatasetError, LeRobotWriter
from moss_core.data.synthetic import write_synthetic
from moss_core.recipe import train
from moss_core.recipe.runner import prepare
from moss_core.recipe.schema import RecipeError, load_recipe

TINY = ["expert_overrides={horizon = 4}", "batch_size=4", "log_every=1", "checkpoint_every=100"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("syn"), modalities=("tactile", "torque"), episodes=3, length=20)


def weights(run, name):
    return load_file(str(run / "checkpoints" / name / "model.safetensors"))


@pytest.mark.parametrize("options", [[], ["silent_start=true"], ["stream_width=32"], ["stage1_action_loss=true"],
                                     ['stream_init="expert"']],
                         ids=["paper", "silent", "lean", "act1", "copy"])
@pytest.mark.parametrize("recipe", ["sim_pi0_small", "sim_gr00t_small"])
def test_stage1_trains_streams_only_then_stage2_moves_the_expert(data, tmp_path, recipe, options):
    init = prepare(load_recipe(recipe, TINY + options), data).model.state_dict()
    run = train(recipe, data, tmp_path / "run", TINY + options + ["stage1.steps=3", "stage2.steps=2"])
    s1, s2 = weights(run, "step-000003"), weights(run, "step-000005")
    expert = [k for k in init if k.startswith("expert.")]
    streams = [k for k in init if k.startswith("streams.")]
    assert expert and streams
    assert all(torch.equal(s1[k], init[k]) for k in expert)  # bit-identical after stage 1
    assert all(torch.equal(s1[k], init[k]) for k in init if k.startswith("backbone."))  # freeze_backbone
    # a closed read gate opens only where the loss asks for it (tests/test_stream_options.py)
    unchanged = [k for k in streams if torch.equal(s1[k], init[k]) and not k.endswith(".gate.alpha")]
    assert not unchanged, f"stream tensors that stage 1 did not train: {unchanged}"
    assert any(not torch.equal(s2[k], s1[k]) for k in expert)  # stage 2 fine-tunes the expert
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [m["stage"] for m in lines] == ["stage1"] * 3 + ["stage2"] * 2
    if "stage1_action_loss=true" in options:  # the streams learn on L while the expert stays frozen (above)
        assert all(m["loss"] == pytest.approx(m["act"] + 0.1 * m["phy"], rel=1e-5) for m in lines[:3])
    else:
        assert all(m["loss"] == pytest.approx(m["phy"]) for m in lines[:3])  # stage 1 optimises L_phy only
    assert all(m["loss"] == pytest.approx(m["act"] + 0.1 * m["phy"], rel=1e-5) for m in lines[3:])
    final = load_file(str(run / "final" / "model.safetensors"))
    assert all(torch.equal(final[k], s2[k]) for k in s2)


def test_base_then_init_from_loads_expert_and_backbone_only(data, tmp_path):
    base = train("sim_pi0_small", data, tmp_path / "base", TINY + ["variant=base", "stage1.steps=5", "stage2.steps=2"])
    lines = [json.loads(x) for x in (base / "metrics.jsonl").read_text().splitlines()]
    assert [m["stage"] for m in lines] == ["stage2"] * 2 and all(m["phy"] == 0 for m in lines)  # stage 1 skipped
    b = load_file(str(base / "final" / "model.safetensors"))
    assert not any(k.startswith("streams.") for k in b)
    rec = load_recipe("sim_pi0_small", TINY + [f"init_from=\"{base}\""])
    model = prepare(rec, data).model
    fresh = prepare(load_recipe("sim_pi0_small", TINY), data).model.state_dict()
    sd = model.state_dict()
    for k, v in sd.items():
        if k.startswith(("expert.", "backbone.")):
            assert torch.equal(v, b[k]), k
        else:  # streams keep the fresh initialisation of this seed
            assert torch.equal(v, fresh[k]), k


def test_draw_seed_moves_the_training_draws_and_not_the_initial_weights(data, tmp_path):
    from moss_core.recipe import distributed as dist_
    from moss_core.recipe.runner import make_batch, step_generator

    prep = {k: prepare(load_recipe("sim_gr00t_small", TINY + ["modality_dropout=0.5", *over]), data)
            for k, over in {"s0": ["seed=0"], "s0d1": ["seed=0", "draw_seed=1"], "s1": ["seed=1"],
                            "s1d0": ["seed=1", "draw_seed=0"]}.items()}
    init = {k: p.model.state_dict() for k, p in prep.items()}
    same = lambda a, b: all(torch.equal(a[k], b[k]) for k in a)  # noqa: E731
    assert same(init["s0"], init["s0d1"]) and same(init["s1"], init["s1d0"])  # seed fixes the weights
    assert not same(init["s0"], init["s1"])
    ctx = dist_.DistContext()
    batches = {k: make_batch(p, 3, ctx) for k, p in prep.items()}
    for a, b in (("s1d0", "s0"), ("s0d1", "s1")):  # the batch rows and the modality dropout follow the draws
        assert all(torch.equal(batches[a][k], batches[b][k]) for k in batches[a] if torch.is_tensor(batches[a][k]))
    assert any(not torch.equal(batches["s0"][k], batches["s1"][k]) for k in batches["s0"] if torch.is_tensor(batches["s0"][k]))
    eps = {k: torch.randn(4, generator=step_generator(p.recipe.draws, 3, 0, torch.device("cpu"))) for k, p in prep.items()}
    assert torch.equal(eps["s1d0"], eps["s0"]) and not torch.equal(eps["s0"], eps["s1"])  # the flow noise too
    # draw_seed=-1 is the default run, bit for bit; another draw seed trains other weights
    runs = [train("sim_gr00t_small", data, tmp_path / name, TINY + ["stage1.steps=1", "stage2.steps=2", *over])
            for name, over in (("a", []), ("b", ["draw_seed=-1"]), ("c", ["draw_seed=5"]))]
    w = [load_file(str(r / "final" / "model.safetensors")) for r in runs]
    assert same(w[0], w[1]) and not same(w[0], w[2])
    with pytest.raises(RecipeError, match="draw_seed must be >= 0, or -1"):
        load_recipe("sim_gr00t_small", ["draw_seed=-2"])


@pytest.mark.parametrize("recipe", ["sim_pi0_small", "sim_gr00t_small"])
def test_stream_init_expert_copies_the_loaded_action_member_into_each_stream_and_nothing_else(data, tmp_path, recipe):
    base = train(recipe, data, tmp_path / "base", TINY + ["variant=base", "stage2.steps=2"])
    init_from = [f'init_from="{base}"']
    paper = prepare(load_recipe(recipe, TINY + init_from), data).model
    copy = prepare(load_recipe(recipe, TINY + init_from + ['stream_init="expert"']), data).model
    action = copy.expert.members()[copy.expert.action_index].state_dict()  # the base run's trained weights
    assert all(torch.equal(v, paper.expert.members()[paper.expert.action_index].state_dict()[k]) for k, v in action.items())
    copied = total = 0
    for m, stream in copy.streams.items():
        own, rnd = stream.member.state_dict(), paper.streams[m].member.state_dict()
        for name, t in own.items():
            if name in action and action[name].shape == t.shape:  # a copy of the action member's tensor
                assert torch.equal(t, action[name]) and t.data_ptr() != action[name].data_ptr(), (m, name)
                copied += t.numel()
            else:  # the modality's own parts keep the seed's random initialisation
                assert torch.equal(t, rnd[name]), (m, name)
        assert any(not torch.equal(own[k], rnd[k]) for k in own)  # the copy is not the random start
        total += sum(t.numel() for t in own.values())
    assert copied > 0.9 * total  # the blocks: all but the modality's own input layers and positions
    # everything outside the stream members (expert, backbone, encoders, heads) is the paper run's
    members = {f"streams.{m}.member.{k}" for m, s_ in copy.streams.items() for k in s_.member.state_dict()}
    rnd = paper.state_dict()
    assert all(torch.equal(v, rnd[k]) for k, v in copy.state_dict().items() if k not in members)
    for bad, why in (("variant=base", "variant 'base' has no decoupled streams"),
                     ('variant="single_stream"', "variant 'single_stream' has no decoupled streams"),
                     ("stream_width=32", "stream_width must stay 0")):
        with pytest.raises(RecipeError, match=why):
            load_recipe(recipe, ['stream_init="expert"', bad])
    with pytest.raises(RecipeError, match="stream_init 'copy' not in random, expert"):
        load_recipe(recipe, ['stream_init="copy"'])
    with pytest.raises(ValueError, match="variant 'base', modalities \\[\\]\\) has none"):  # the model's own check
        prepare(load_recipe(recipe, TINY + ["variant=base"]), data).model.init_streams_from_expert()


def test_one_stage_trains_everything_from_the_start(data, tmp_path):
    run = train("sim_pi0_small", data, tmp_path / "one", TINY + ["one_stage=true", "stage1.steps=1", "stage2.steps=1"])
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [m["stage"] for m in lines] == ["joint", "joint"]
    assert lines[0]["loss"] == pytest.approx(lines[0]["act"] + 0.1 * lines[0]["phy"], rel=1e-5)


def nan_dataset(root):
    feats = {"observation.state": {"dtype": "float32", "shape": [10]}, "action": {"dtype": "float32", "shape": [7]},
             "observation.torque": {"dtype": "float32", "shape": [7]}, "observation.tactile": {"dtype": "float32", "shape": [30]}}
    w = LeRobotWriter.create(root, fps=20, robot_type="robosuite_panda", features=feats, check_finite=False)
    for e in range(2):
        for f in range(6):
            tq = np.zeros(7)
            tq[3] = np.nan if (e, f) == (1, 4) else 0.0
            w.add_frame({"observation.state": np.zeros(10), "action": np.zeros(7), "observation.torque": tq,
                         "observation.tactile": np.zeros(30)}, task="t")
        w.save_episode()
    w.close()
    return root


@pytest.mark.parametrize("case", ["missing_modality", "shape", "nan", "override"])
def test_bad_input_stops_before_training_and_keeps_existing_files(data, tmp_path, case):
    out = tmp_path / "run"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    root, extra = data, []
    if case == "missing_modality":
        extra, match, err = ["modalities=[\"tactile\", \"wrench\"]"], "no feature 'observation.wrench'", DatasetError
    elif case == "shape":
        extra, match, err = ["embodiment=\"franka\""], r"'observation.state' has shape \[10\].*'franka' expects", DatasetError
    elif case == "nan":
        root = nan_dataset(tmp_path / "nan")
        match, err = r"'observation.torque' at episode 1, frame 4", DatasetError
    else:
        extra, match, err = ["stage2.stepz=3"], "unknown recipe key 'stage2.stepz'", RecipeError
    with pytest.raises(err, match=match):
        train("sim_pi0_small", root, out, TINY + extra)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"] and (out / "notes.txt").read_text() == "keep me"


def test_existing_run_is_not_overwritten(data, tmp_path):
    run = train("sim_pi0_small", data, tmp_path / "r", TINY + ["stage1.steps=1", "stage2.steps=1"])
    before = (run / "final" / "model.safetensors").read_bytes()
    with pytest.raises(RecipeError, match="already holds a run; pass --resume"):
        train("sim_pi0_small", data, run, TINY)
    assert (run / "final" / "model.safetensors").read_bytes() == before


@pytest.mark.parametrize("extra, stages", [
    # no L_phy (tokens inside the expert / no future prediction): stage 1 trains the new
    # parameters on L_act with the expert frozen
    (["variant=\"single_stream\""], ["stage1", "stage2"]),
    (["future_prediction=false"], ["stage1", "stage2"]),
    (["backbone=\"image\""], ["stage1", "stage2"]),
])
def test_ablation_switches_run_end_to_end(tmp_path, extra, stages):
    from moss_core.policy import MossPolicy

    root = write_synthetic(tmp_path / "syn", modalities=("tactile", "torque"), episodes=2, length=10,
                           images=("observation.images.agentview",))
    run = train("sim_pi0_small", root, tmp_path / "run", TINY + ["stage1.steps=1", "stage2.steps=1"] + extra)
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [m["stage"] for m in lines] == stages
    policy = MossPolicy.from_checkpoint(run)
    assert policy.model.config.variant == ("single_stream" if "single" in extra[0] else "moss")
