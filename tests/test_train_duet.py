"""End to end: the train loop on the DUET-Imagine DAgger loss (duet_tiny checkpoint and episodes,
4 CPU devices), with a stop-and-resume that must end bit-identical to the uninterrupted run.

Cost: one compilation of the sharded DAgger gradient, about 2.5 min on 2 shared cores, then ~5 s
per iteration. (Measured once by hand, not repeated here to spare another compilation: the same three
iterations on a 1-device mesh gave losses 7.812678, 5.582511, 4.458830 vs 7.812678, 5.582511,
4.458829 on 4 devices, max |diff| 4.8e-7.)

The view features and imaginations are seeded noise (this is a training-mechanics test; parity with the
original's rollout is tests/test_agent_duet_rollout.py's job).
"""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from checkpoints_convert.duet import import_duet_checkpoint
from imaginejax.agents import batching as BT
from imaginejax.agents import duet_agent as A
from imaginejax.data.r2r import Episode
from imaginejax.env import environment as E
from imaginejax.env.graphs import load_graphs
from imaginejax.optim.three_stage import ThreeStageConfig
from train import loop

SCANS = ["8194nk5LbLH", "zsNo4HB9uLZ"]
BUCKETS = BT.BucketConfig(batch_size=4, text_lengths=(24, 32), imagination_counts=(4,), max_path_len=8)
ITERS = 2  # stage 1 (base frozen) at iteration 1, stage 3 at 2


@pytest.fixture(scope="module")
def duet(data_dir):
    ref = data_dir / "reference" / "duet_tiny"
    items = json.loads((ref / "episodes.json").read_text())["r2r"]["items"]
    params, _, cfg = import_duet_checkpoint(ref / "state_dict.pt", num_heads=4)
    world = E.build_world(load_graphs(data_dir / "connectivity", SCANS), candidate_order="viewpoint_id")
    noise = np.random.default_rng(0)
    table = noise.normal(size=(len(world.feature_keys), 36, cfg.image_feat_size)).astype(np.float32)
    episodes, imaginations, nps = [], {}, {}
    for it in items:
        flags = tuple(f == "True" for f in it["flags"])
        episodes.append(Episode(it["instr_id"], it["path_id"], it["scan"], tuple(it["path"]), float(it["heading"]),
                                it["instruction"], int(it["instr_id"].rsplit("_", 1)[1]), source="duet_tiny",
                                instr_encoding=tuple(it["instr_encoding"]), imagine_flags=flags))
        imaginations[it["instr_id"]] = noise.normal(size=(sum(flags), cfg.imagination_feat_size)).astype(np.float32)
        nps[it["instr_id"]] = it["noun_phrase_segs"]
    agent = A.AgentConfig(n_max=A.safe_n_max(world, 15))

    def make_batch(indices):
        batch, _ = BT.make_batch([episodes[i] for i in indices], world, BUCKETS, imaginations=imaginations,
                                 noun_phrase_segs=nps, imagination_dim=cfg.imagination_feat_size)
        return batch

    def loss_fn(p, batch, rng, env):
        return A.dagger_loss(p, batch, rng, env=env, model_config=cfg, agent_config=agent)

    data = loop.BucketedBatches(len(episodes), BUCKETS.batch_size, make_batch,
                                bucket_of=lambda i: BT.pick_bucket(len(episodes[i].instr_encoding),
                                                                   BUCKETS.text_lengths, "text"))
    env = A.AgentEnv(world.arrays, jnp.asarray(table))
    return dict(params=params, data=data, loss_fn=loss_fn, env=env)


def run(duet, workdir, **kw):
    cfg = loop.TrainConfig(iters=ITERS, batch_size=BUCKETS.batch_size, optimizer=ThreeStageConfig(iters=ITERS, lr=1e-4),
                           log_every=1, checkpoint_every=1, progress=False, tensorboard=False)
    return loop.train(cfg, loss_fn=duet["loss_fn"], data=duet["data"], init_params=duet["params"],
                      device_inputs=duet["env"], workdir=workdir, **kw)


class Stop(Exception):
    pass


@pytest.mark.slow  # compiles the gradient of the two DAgger rollouts on a 4-device mesh
def test_dagger_training_runs_and_resumes_bit_identical(duet, tmp_path):
    full = run(duet, tmp_path / "full")
    assert sorted(full.losses) == [1, 2] and all(np.isfinite(v) for v in full.losses.values())
    rec = full.train_log[0]
    assert {"IL_loss", "contrastive_loss", "teacher_IL_loss", "sample_IL_loss"} <= set(rec)
    assert rec["overflow"] == 0.0 and rec["invalid"] == 0.0
    # after stage 3 the base moved too (stage 1 is checked below: the base stays bit-identical)
    init, final = duet["params"], full.params
    moved = {k: not np.array_equal(np.asarray(jax.tree.leaves(final[k])[0]), np.asarray(jax.tree.leaves(init[k])[0]))
             for k in ("imagination_mlp", "text_encoder", "global_encoder")}
    assert all(moved.values()), moved

    def stop(iteration, state):
        if iteration == 1:
            base = jax.tree.leaves(state.params["global_encoder"])
            for a, b in zip(base, jax.tree.leaves(init["global_encoder"])):
                assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
            raise Stop

    with pytest.raises(Stop):
        run(duet, tmp_path / "killed", callback=stop)
    resumed = run(duet, tmp_path / "killed")
    assert sorted(resumed.losses) == [2]
    for a, b in zip(jax.tree.leaves(resumed.state), jax.tree.leaves(full.state)):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
