"""End to end: the `duet_tiny` experiment (the train loop on the DUET-Imagine DAgger loss, duet_tiny
checkpoint and episodes, 4 CPU devices, validation by argmax rollouts through R2REvaluator), with a
stop-and-resume that must end bit-identical to the uninterrupted run.

The view features and imaginations are seeded noise (a training-mechanics test; parity of the rollout
with the original is tests/test_agent_duet_rollout.py's job).

Cost: one compilation of the sharded DAgger gradient (about 2.5 min on 2 shared cores) and one of the
argmax rollout, then seconds per iteration. (Measured once by hand, not repeated here to spare another
compilation: three iterations on a 1-device mesh gave losses 7.812678, 5.582511, 4.458830 vs 7.812678,
5.582511, 4.458829 on 4 devices, max |diff| 4.8e-7.)
"""
import jax
import numpy as np
import pytest

from imaginejax.train import configs, loop, wiring

ITERS = 2  # stage 1 (base frozen) at iteration 1, stage 3 at 2

# training mechanics on noise features (no replay of the original), 4 short iterations and 3-episode
# validations of a tiny model: tests/cheap_compile.py's cheap build for the whole module
pytestmark = pytest.mark.usefixtures("cheap_xla_compile")


@pytest.fixture(scope="module")
def experiment(data_dir):
    e = configs.get_experiment("duet_tiny", [
        f"iters={ITERS}", "log_every=1", "checkpoint_every=1", f"eval_every={ITERS}", "progress=False",
        "tensorboard=False", f"fixture_dir={str(data_dir / 'reference' / 'duet_tiny')!r}",
        f"connectivity_dir={str(data_dir / 'connectivity')!r}"])
    return e, wiring.setup(e)


def run(experiment, workdir, **kw):
    e, s = experiment
    return loop.train(e.train, loss_fn=s.loss_fn, data=s.data, init_params=s.init_params, eval_fn=s.eval_fn,
                      device_inputs=s.device_inputs, model_meta=s.model_meta, workdir=workdir, **kw)


class Stop(Exception):
    pass


@pytest.mark.slow  # compiles the gradient of the two DAgger rollouts on a 4-device mesh, and an argmax rollout
def test_dagger_training_runs_validates_and_resumes_bit_identical(experiment, tmp_path):
    init = experiment[1].init_params
    full = run(experiment, tmp_path / "full")
    assert sorted(full.losses) == [1, 2] and all(np.isfinite(v) for v in full.losses.values())
    rec = full.train_log[0]
    assert {"IL_loss", "contrastive_loss", "teacher_IL_loss", "sample_IL_loss"} <= set(rec)
    assert rec["overflow"] == 0.0 and rec["invalid"] == 0.0
    # validation: argmax rollouts -> DUET predictions -> R2REvaluator, at the last iteration
    (val,) = full.eval_log
    assert val["iteration"] == ITERS and val["split"] == "val_train_seen"
    # the logged metrics are the returned parameters' own: the same validation run again outside the loop
    direct = experiment[1].eval_fn(full.params, ITERS)["val_train_seen"]
    assert set(direct) == set(val) - {"iteration", "split", "time"}
    assert {k: val[k] for k in direct} == pytest.approx(direct, rel=1e-12, abs=1e-12)
    assert full.best_iteration == ITERS
    # after stage 3 the base moved too (stage 1 is checked below: the base stays bit-identical)
    moved = {k: not np.array_equal(np.asarray(jax.tree.leaves(full.params[k])[0]), np.asarray(jax.tree.leaves(init[k])[0]))
             for k in ("imagination_mlp", "text_encoder", "global_encoder")}
    assert all(moved.values()), moved

    def stop(iteration, state):
        if iteration == 1:
            for a, b in zip(jax.tree.leaves(state.params["global_encoder"]), jax.tree.leaves(init["global_encoder"])):
                assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
            raise Stop

    with pytest.raises(Stop):
        run(experiment, tmp_path / "killed", callback=stop)
    resumed = run(experiment, tmp_path / "killed")
    assert sorted(resumed.losses) == [2]
    for a, b in zip(jax.tree.leaves(resumed.state), jax.tree.leaves(full.state)):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    assert resumed.eval_log[0]["sr"] == val["sr"] and resumed.eval_log[0]["spl"] == val["spl"]
