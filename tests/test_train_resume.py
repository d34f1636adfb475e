"""Kill and resume: parameters bit-identical to an uninterrupted run (in-process stop and a real SIGKILL)."""
import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from imaginejax.errors import CheckpointError
from imaginejax.optim.three_stage import ThreeStageConfig
from train import loop, toy
from train.metrics_log import read_records

ITERS = 12


def config(**kw):
    base = dict(iters=ITERS, batch_size=8, optimizer=ThreeStageConfig(iters=ITERS, lr=1e-2), log_every=2,
                checkpoint_every=3, progress=False, tensorboard=False)
    base.update(kw)
    return loop.TrainConfig(**base)


@pytest.fixture(scope="module")
def problem():
    examples = toy.toy_examples(32, seed=5)
    return toy.toy_batches(examples, 8)


def run(data, workdir, **kw):
    return loop.train(kw.pop("cfg", config()), loss_fn=toy.toy_loss, data=data, init_params=toy.init_toy,
                      workdir=workdir, **kw)


@pytest.fixture(scope="module")
def uninterrupted(problem, tmp_path_factory):
    return run(problem, tmp_path_factory.mktemp("full"))


def assert_bit_identical(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes()


class Killed(Exception):
    pass


def test_data_crosses_epochs(problem):
    # The run must cover an epoch boundary for the test to mean something.
    assert problem.batches_per_epoch < ITERS


def test_kill_at_random_iteration_and_resume_is_bit_identical(problem, uninterrupted, tmp_path):
    kill_at = int(np.random.default_rng().integers(2, ITERS))  # any iteration; printed on failure

    with pytest.raises(Killed):
        run(problem, tmp_path, callback=stop_at(kill_at))
    resumed = run(problem, tmp_path)
    last_checkpoint = (kill_at // 3) * 3
    assert min(resumed.losses) == last_checkpoint + 1, kill_at
    assert_bit_identical(resumed.state, uninterrupted.state)
    for it, loss in resumed.losses.items():
        assert np.float32(loss).tobytes() == np.float32(uninterrupted.losses[it]).tobytes(), (kill_at, it)
    # The resumed log reads like an uninterrupted one: every train record once, in order.
    its = [r["iteration"] for r in read_records(tmp_path / "metrics.jsonl") if r["split"] == "train"]
    assert its == list(range(2, ITERS + 1, 2)), kill_at
    # The parameters moved at all (a run that changes nothing would pass the comparison trivially).
    init = toy.init_toy(loop.iteration_rng(0, 0))
    assert not np.allclose(np.asarray(uninterrupted.params["encoder"]["kernel"]), np.asarray(init["encoder"]["kernel"]))


def stop_at(k):
    def callback(iteration, state):
        if iteration == k:
            raise Killed(iteration)
    return callback


def test_resume_refuses_another_trajectory_config(problem, tmp_path):
    with pytest.raises(Killed):
        run(problem, tmp_path, callback=stop_at(3))
    with pytest.raises(CheckpointError, match="seed: checkpoint 0 vs now 1"):
        run(problem, tmp_path, cfg=config(seed=1))
    with pytest.raises(CheckpointError, match="already holds checkpoints"):
        run(problem, tmp_path, resume=False)


KILL_SCRIPT = textwrap.dedent("""
    import os, signal, sys
    from imaginejax.optim.three_stage import ThreeStageConfig
    from train import loop, toy

    def kill(iteration, state):
        if iteration == int(sys.argv[2]):
            os.kill(os.getpid(), signal.SIGKILL)   # no cleanup, no waiting for checkpoint writes

    cfg = loop.TrainConfig(iters={iters}, batch_size=8, optimizer=ThreeStageConfig(iters={iters}, lr=1e-2),
                           log_every=2, checkpoint_every=3, progress=False, tensorboard=False)
    loop.train(cfg, loss_fn=toy.toy_loss, data=toy.toy_batches(toy.toy_examples(32, seed=5), 8),
               init_params=toy.init_toy, workdir=sys.argv[1], callback=kill)
""")


@pytest.mark.slow
def test_sigkill_subprocess_then_resume_is_bit_identical(problem, uninterrupted, tmp_path):
    script = tmp_path / "kill_run.py"
    script.write_text(KILL_SCRIPT.format(iters=ITERS))
    workdir = tmp_path / "run"
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, str(script), str(workdir), "8"], env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == -9, proc.stderr[-2000:]
    resumed = run(problem, workdir)
    assert min(resumed.losses) in (4, 7)  # from checkpoint 6, or 3 if the write of 6 was cut short
    assert_bit_identical(resumed.state, uninterrupted.state)
    records = read_records(workdir / "metrics.jsonl")
    assert [r["iteration"] for r in records if r["split"] == "train"] == list(range(2, ITERS + 1, 2))
    json.dumps(records)  # the log stays valid JSON lines
