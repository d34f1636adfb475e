"""The predict path (train/predict.py after build_task) reproduces the reference fixtures' recorded argmax runs.

`imaginejax predict` loads the checkpoint with `load_agent` and calls `task.predict(params, split, mode,
mesh=..., per_device_batch=...)` (train/evaluation.py: global batch = per-device batch x devices, sharded
over the mesh). A data folder cannot hold the fixtures' mock-simulator worlds (duet_tiny's tiny vocabulary
and viewpoint-id candidate order, hamt_tiny's synthetic candidate tables), so here the DuetTask / HamtTask
are built directly from the fixture's pieces with the evaluation agent config build_task uses, and
everything from the checkpoint file onwards is predict's own code. The records must equal the recorded
argmax trajectories exactly on 1 and 4 devices with two per-device batch sizes each (the fixtures' 3
episodes then run in 1, 2 or 3 batches, padded items alongside).
"""
import json
import math

import numpy as np
import pytest

from imaginejax.testing.duet_fixture import fixture_start_heading, start_heading_flag
from imaginejax.checkpoints_convert.hamt import import_hamt_checkpoint, load_config_json
from imaginejax.testing import hamt_fixture as F
from fixture_worlds import duet_tiny_world, hamt_tiny_episodes
from imaginejax import parallel
from imaginejax.agents import batching as BT
from imaginejax.agents import duet_agent as A
from imaginejax.agents import hamt_agent as H
from imaginejax.train.agent_checkpoint import load_agent
from imaginejax.train.duet_task import DuetTask, _buckets
from imaginejax.train.hamt_task import HamtTask, _text_buckets
from imaginejax.train.hamt_task import make_env as make_hamt_env


SPLIT = "fixture"
# (devices, per-device batch): one device with all 3 episodes in one batch, and 4 devices with one
# episode each (global batch 4, a padding item): both device counts and two batch sizes, two compiles
CASES = [(1, 3), (4, 1)]
TEXT_SIZES = (48, 64, 96, 128, 192, 256)  # from_data_dir's text buckets


def _buckets_of(episodes, text_lengths):
    """The BucketConfig from_data_dir gives these episodes (batch_size: predict sets the global one)."""
    most = max(len(e.imagine_flags or ()) for e in episodes)
    return BT.BucketConfig(batch_size=8, text_lengths=text_lengths, imagination_counts=(max(8, most),),
                           max_path_len=20)


def _check_stats(stats, devices, per_device):
    global_batch = devices * per_device
    assert (stats.episodes, stats.devices, stats.global_batch) == (3, devices, global_batch)
    assert stats.batches == math.ceil(3 / global_batch)


# ------------------------------------------------------------------------------------------ duet_tiny


@pytest.fixture(scope="module")
def duet(data_dir):
    ref = data_dir / "reference" / "duet_tiny"
    agent = load_agent(ref / "state_dict.pt", num_heads=4)
    assert (agent.model, agent.family, agent.task) == ("duet", "duet_imagine", "r2r")
    w = duet_tiny_world(data_dir, agent.config.image_feat_size)
    world, eps = w["world"], w["episodes"]
    # build_task's evaluation config; the fixture's mock simulator kept the continuous start heading
    agent_config = A.AgentConfig(start_heading=fixture_start_heading(ref), sub_instruction_text=False)
    assert agent_config.start_heading == "unsnapped"
    longest = max(len(e.instr_encoding) for e in eps)
    task = DuetTask(world, A.make_env(world, w["table"], agent.config), agent.config, agent_config,
                    _buckets_of(eps, _buckets(longest, TEXT_SIZES)), {SPLIT: eps}, {SPLIT: w["imaginations"]},
                    {SPLIT: w["noun_phrases"]}, {}, eval_n_max=A.safe_n_max(world, agent_config.max_action_len))
    recorded = w["r2r"]["runs"]["argmax"]["trajectories"]
    return dict(agent=agent, task=task, recorded=recorded, ids=[e.instr_id for e in eps])


@pytest.mark.slow  # each case compiles the whole DUET rollout for its mesh and batch (~20-35 s on 2 shared cores)
@pytest.mark.parametrize("devices,per_device", CASES)
def test_duet_tiny_predict_reproduces_the_argmax_run(duet, devices, per_device):
    records, stats = duet["task"].predict(duet["agent"].params, SPLIT, "normal", mesh=parallel.data_mesh(devices),
                                          per_device_batch=per_device, with_stats=True)
    _check_stats(stats, devices, per_device)
    assert [r["instr_id"] for r in records] == duet["ids"] == [r["instr_id"] for r in duet["recorded"]]
    # DUET's format: one list of viewpoints per step (the stop-time jump included)
    assert [r["trajectory"] for r in records] == [r["path"] for r in duet["recorded"]]
    assert all(set(r) == {"instr_id", "trajectory"} for r in records)


# ------------------------------------------------------------------------------------------ hamt_tiny


@pytest.fixture(scope="module")
def hamt(reference_dir):
    d = reference_dir / "hamt_tiny"
    cfg_json = load_config_json(d / "config.json")
    agent = load_agent(d / "state_dict.pt", num_heads=cfg_json["navcmt_config"]["num_attention_heads"])
    assert (agent.model, agent.family, agent.task) == ("hamt", "hamt_imagine", "r2r")
    with np.load(d / "inputs_outputs.npz") as z:
        arrays = {k: z[k] for k in z.files}
    world, table = F.fixture_world(arrays)
    eps, imags, nps = hamt_tiny_episodes(arrays)
    # build_task's evaluation config, with the fixture's rollout cap (6 steps, not the real 15: episode
    # 100_0 of the argmax run is cut there)
    agent_config = H.HamtAgentConfig(imagination=True, start_heading=start_heading_flag(cfg_json, "config.json"),
                                     max_action_len=int(cfg_json["agent_args"]["max_action_len"]))
    longest = max(len(e.instr_encoding) for e in eps)
    task = HamtTask(world, make_hamt_env(world, table, agent.config), agent.config, agent_config,
                    _buckets_of(eps, _text_buckets(longest, TEXT_SIZES)), {SPLIT: eps}, {SPLIT: imags},
                    {SPLIT: nps}, {})
    recorded = json.loads(str(arrays["argmax/trajectory"]))
    return dict(agent=agent, task=task, recorded=recorded, ids=[e.instr_id for e in eps], dir=d, cfg_json=cfg_json)


def test_hamt_tiny_load_agent_gives_the_fixture_model(hamt):
    """load_agent (heads given, as predict's --num-heads) reads the model the fixture replays run."""
    params, critic, config = import_hamt_checkpoint(hamt["dir"] / "state_dict.pt", config_json=hamt["cfg_json"])
    assert hamt["agent"].config == config


# continuous batching with 2 slots for 3 episodes (the third takes the first free slot) and on 4 devices;
# static batching (the original's schedule) on one device (slow, as tests/test_predict.py's comparison of
# the two schedules on the sample world)
@pytest.mark.parametrize("devices,per_device,batching", [
    (1, 2, "continuous"), (4, 1, "continuous"), pytest.param(1, 3, "static", marks=pytest.mark.slow)])
def test_hamt_tiny_predict_reproduces_the_argmax_run(hamt, devices, per_device, batching):
    records, stats = hamt["task"].predict(hamt["agent"].params, SPLIT, "normal", mesh=parallel.data_mesh(devices),
                                          per_device_batch=per_device, with_stats=True, batching=batching)
    _check_stats(stats, devices, per_device)
    assert [r["instr_id"] for r in records] == hamt["ids"] == [r["instr_id"] for r in hamt["recorded"]]
    # HAMT's format: [viewpoint, heading, elevation] per step, the start at the snapped heading
    assert [r["trajectory"] for r in records] == [r["path"] for r in hamt["recorded"]]
