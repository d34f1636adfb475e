"""Kill and resume: parameters bit-identical to an uninterrupted run (in-process stop and a real SIGKILL)."""
import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time

import jax
import numpy as np
import pytest

from imaginejax.errors import CheckpointError
from imaginejax.optim.three_stage import ThreeStageConfig
from imaginejax.train import loop, toy
from imaginejax.train.metrics_log import read_records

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
    from imaginejax.train import loop, toy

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


def test_resume_refuses_any_changed_setting_unless_forced(problem, tmp_path):
    meta = {"experiment": "toy", "settings": {"dropout": 0.1, "num_examples": 32}}
    with pytest.raises(Killed):
        run(problem, tmp_path, callback=stop_at(3), model_meta=meta)
    changed = {"experiment": "toy", "settings": {"dropout": 0.0, "num_examples": 32, "extra": True}}
    with pytest.raises(CheckpointError) as e:
        run(problem, tmp_path, model_meta=changed, cfg=config(log_every=3))
    msg = str(e.value)
    assert ("cannot resume, the run's config changed (log_every: checkpoint 2 vs now 3; settings.dropout: "
            "checkpoint 0.1 vs now 0.0; settings.extra: checkpoint '<absent>' vs now True)") in msg
    assert "\n" not in msg
    # display-only fields may change
    assert loop.resume_changes({"train_config": config().to_dict(), "sweep": None, "model": meta},
                               {"train_config": config(progress=True, tensorboard=True).to_dict(), "sweep": None,
                                "model": meta}) == []
    resumed = run(problem, tmp_path, model_meta=changed, force_resume_with_changes=True)
    assert min(resumed.losses) == 4
    record = json.loads((tmp_path / "resume_changes.jsonl").read_text())
    assert record["resumed_from"] == 3 and record["changes"] == [
        "settings.dropout: checkpoint 0.1 vs now 0.0", "settings.extra: checkpoint '<absent>' vs now True"]


def test_sigterm_writes_a_checkpoint_and_the_resume_is_bit_identical(tmp_path):
    """A real SIGTERM to the `imaginejax train` command: it finishes the step, writes the checkpoint, says
    where and exits 75; the same command resumes it to the state of an uninterrupted run, bit for bit."""
    from imaginejax.train import configs

    overrides = ["iters=40", "log_every=1", "eval_every=0", "checkpoint_every=40", "progress=False",
                 "tensorboard=False"]
    workdir = tmp_path / "run"
    env = dict(os.environ, IMAGINEJAX_ALLOCATOR="system")
    cmd = [sys.executable, "-m", "imaginejax.cli", "train", "--config", "toy", "--workdir", str(workdir),
           "--override", *overrides]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    log = workdir / "metrics.jsonl"
    deadline = time.time() + 240
    while time.time() < deadline and not (log.exists() and len(log.read_text().splitlines()) >= 3):
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == loop.PREEMPTED_EXIT_STATUS == 75, err[-2000:]
    line = err.strip().splitlines()[-1]
    m = re.fullmatch(r"stopped: SIGTERM after iteration (\d+) of 40: checkpoint written to (\S+); the same "
                     r"command resumes the run \(exit status 75\)", line)
    assert m, line
    stopped = int(m.group(1))
    assert 3 <= stopped < 40 and m.group(2) == str(workdir.absolute() / "checkpoints" / str(stopped))
    assert (workdir / "checkpoints" / str(stopped)).is_dir()

    experiment = configs.get_experiment("toy", overrides)
    setup = experiment.setup(experiment)
    meta = {"experiment": "toy", "settings": dict(experiment.settings), **dict(setup.model_meta or {})}

    def train_toy(wd):
        return loop.train(experiment.train, loss_fn=setup.loss_fn, data=setup.data, init_params=setup.init_params,
                          workdir=wd, eval_fn=setup.eval_fn, model_meta=meta)

    resumed = train_toy(workdir)
    assert min(resumed.losses) == stopped + 1
    assert_bit_identical(resumed.state, train_toy(tmp_path / "uninterrupted").state)


def test_a_checkpoint_that_cannot_fit_is_refused_before_writing(problem, tmp_path, monkeypatch):
    import collections
    import shutil

    usage = collections.namedtuple("usage", "total used free")
    free = {"bytes": 10 << 30}
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(100 << 30, 0, free["bytes"]))

    def fill_disk(iteration, state):
        if iteration == 4:
            free["bytes"] = 1 << 20   # the disk fills up during the run
    with pytest.raises(CheckpointError, match=r"1 MiB free, one checkpoint needs about \d+ MiB \(before the "
                                              r"checkpoint of iteration 6\); free some space or use another workdir"):
        run(problem, tmp_path, callback=fill_disk)
    # the checkpoint before stays whole and resumable; nothing of iteration 6 was written
    assert sorted(int(p.name) for p in (tmp_path / "checkpoints").iterdir() if p.name.isdigit()) == [3]
    free["bytes"] = 1 << 20
    with pytest.raises(CheckpointError, match=r"\(at the start\)"):
        run(problem, tmp_path / "new")
