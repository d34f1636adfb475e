"""The train loop on the toy problem: 4-device mesh vs 1 device, NaN stop, bf16, checkpoint retention,
bucketed data order, initialisation from a checkpoint, metrics logs."""
import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imaginejax import parallel
from imaginejax.errors import CheckpointError, ConfigError
from imaginejax.optim.three_stage import ThreeStageConfig
from imaginejax.train import loop, toy
from imaginejax.train.checkpointing import TrainCheckpoints
from imaginejax.train.metrics_log import Progress, read_records

ITERS = 8


def config(**kw):
    base = dict(iters=ITERS, batch_size=8, optimizer=ThreeStageConfig(iters=ITERS, lr=1e-2), log_every=4,
                checkpoint_every=100, progress=False, tensorboard=False)
    base.update(kw)
    return loop.TrainConfig(**base)


@pytest.fixture(scope="module")
def examples():
    return toy.toy_examples(32, seed=11)


@pytest.fixture(scope="module")
def data(examples):
    return toy.toy_batches(examples, 8)


def run(data, workdir, **kw):
    return loop.train(kw.pop("cfg", config()), loss_fn=kw.pop("loss_fn", toy.toy_loss), data=data,
                      init_params=kw.pop("init_params", toy.init_toy), workdir=workdir, **kw)


@pytest.fixture(scope="module")
def run4(data, tmp_path_factory):
    assert len(jax.devices()) == 4
    return run(data, tmp_path_factory.mktemp("mesh4"), mesh=parallel.data_mesh(4))


# ----------------------------------------------------------------------------------------------------
# Data order


def test_bucketed_batches_order_and_coverage(examples, data):
    assert sorted(data.buckets) == [4, 8]
    n = data.batches_per_epoch
    sizes = {b: sum(toy.bucket_length(len(e["x"])) == b for e in examples) for b in (4, 8)}
    assert n == sum(-(-c // 8) for c in sizes.values())
    for epoch in range(3):
        plan = data.epoch_plan(0, epoch)
        assert len(plan) == n
        seen = np.concatenate(plan)
        assert set(seen.tolist()) == set(range(len(examples)))  # nothing skipped
        assert len(seen) - len(examples) == sum(-c % 8 for c in sizes.values())  # only wrap-around fill
        for batch in plan:
            assert len(batch) == 8
            assert len({toy.bucket_length(len(examples[i]["x"])) for i in batch}) == 1
    # a function of (seed, epoch) only
    fresh = toy.toy_batches(examples, 8)
    for it in (1, n, n + 1, 3 * n + 2):
        np.testing.assert_array_equal(fresh.indices(0, it), data.indices(0, it))
    assert not all(np.array_equal(a, b) for a, b in zip(data.epoch_plan(0, 0), data.epoch_plan(0, 1)))
    assert not all(np.array_equal(a, b) for a, b in zip(data.epoch_plan(0, 0), data.epoch_plan(1, 0)))
    np.testing.assert_array_equal(data.indices(0, n + 1), data.epoch_plan(0, 1)[0])
    batch = data.batch(0, 1)
    assert batch["x"].shape[:2] == batch["mask"].shape and batch["x"].shape[1] in (4, 8)


# ----------------------------------------------------------------------------------------------------
# Mesh


def test_batch_is_sharded_over_the_mesh(data):
    mesh = parallel.data_mesh()
    assert parallel.data_size(mesh) == 4
    batch = parallel.shard_batch(data.batch(0, 1), mesh)
    for leaf in jax.tree.leaves(batch):
        assert leaf.sharding.spec == jax.sharding.PartitionSpec("data")
        assert {s.data.shape[0] for s in leaf.addressable_shards} == {2}
    with pytest.raises(ConfigError, match="not divisible by the 4 devices"):
        parallel.shard_batch({"x": np.zeros((6, 3))}, mesh)
    with pytest.raises(ConfigError, match="disagree"):
        parallel.shard_batch({"x": np.zeros((8, 3)), "y": np.zeros((4,))}, mesh)


def test_four_devices_match_one_device(data, run4, tmp_path):
    run1 = run(data, tmp_path, mesh=parallel.data_mesh(1))
    assert sorted(run1.losses) == list(range(1, ITERS + 1))
    np.testing.assert_allclose([run4.losses[i] for i in range(1, ITERS + 1)],
                               [run1.losses[i] for i in range(1, ITERS + 1)], rtol=0, atol=1e-5)
    for a, b in zip(jax.tree.leaves(run4.params), jax.tree.leaves(run1.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-5)
    # the loss moved: the comparison is not between two constants
    assert np.std([run4.losses[i] for i in range(1, ITERS + 1)]) > 1e-3


ONE_DEVICE_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax
    from imaginejax.optim.three_stage import ThreeStageConfig
    from imaginejax.train import loop, toy
    assert len(jax.devices()) == 1, jax.devices()
    cfg = loop.TrainConfig(iters={iters}, batch_size=8, optimizer=ThreeStageConfig(iters={iters}, lr=1e-2),
                           log_every=4, checkpoint_every=100, progress=False, tensorboard=False)
    r = loop.train(cfg, loss_fn=toy.toy_loss, data=toy.toy_batches(toy.toy_examples(32, seed=11), 8),
                   init_params=toy.init_toy, workdir=sys.argv[1])
    print("LOSSES", json.dumps(r.losses))
""")


@pytest.mark.slow
def test_one_device_process_matches_four_devices(run4, tmp_path):
    script = tmp_path / "one_device.py"
    script.write_text(ONE_DEVICE_SCRIPT.format(iters=ITERS))
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=1", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, str(script), str(tmp_path / "wd")], env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("LOSSES ")][-1]
    losses = {int(k): v for k, v in json.loads(line[len("LOSSES "):]).items()}
    np.testing.assert_allclose([losses[i] for i in range(1, ITERS + 1)],
                               [run4.losses[i] for i in range(1, ITERS + 1)], rtol=0, atol=1e-5)


def test_batch_size_must_divide_over_devices(data, tmp_path):
    with pytest.raises(ConfigError, match="batch_size 6 is not divisible by the 4 devices"):
        run(data, tmp_path, cfg=config(batch_size=6))


# ----------------------------------------------------------------------------------------------------
# The three-stage schedule through the loop


def test_stage_one_leaves_the_base_bit_identical(data, tmp_path):
    # iters=8: stage 1 = iterations 1..2; stop after them and read the checkpoint.
    class Stop(Exception):
        pass

    def stop(iteration, state):
        if iteration == 2:
            base = {k: v for k, v in state.params.items() if not k.startswith("imagination")}
            init = toy.init_toy(loop.iteration_rng(0, 0))
            for name in ("encoder", "head"):
                for leaf in ("kernel", "bias"):
                    assert np.asarray(base[name][leaf]).tobytes() == np.asarray(init[name][leaf]).tobytes()
            assert not np.array_equal(np.asarray(state.params["imagination_mlp"]["fc1"]["kernel"]),
                                      np.asarray(init["imagination_mlp"]["fc1"]["kernel"]))
            raise Stop

    with pytest.raises(Stop):
        run(data, tmp_path, callback=stop)


# ----------------------------------------------------------------------------------------------------
# NaN / Inf


def test_nan_loss_stops_naming_the_iteration_and_term(examples, tmp_path):
    poisoned = [dict(e) for e in examples]
    poisoned[5]["y"] = np.float32(np.nan)
    data = toy.toy_batches(poisoned, 8)
    first = next(it for it in range(1, 100) if 5 in data.indices(0, it))
    cfg = config(iters=max(first + 2, ITERS), optimizer=ThreeStageConfig(iters=max(first + 2, ITERS), lr=1e-2),
                 checkpoint_every=1)
    with pytest.raises(loop.NonFiniteLossError, match=rf"iteration {first}: loss term 'mse' is nan") as err:
        run(data, tmp_path, cfg=cfg)
    assert err.value.iteration == first and err.value.term == "mse"
    # nothing from the diverged iteration was checkpointed
    ckpts = TrainCheckpoints(tmp_path / "checkpoints")
    try:
        assert ckpts.iterations() == ([] if first == 1 else list(range(max(first - 1, 1), first)))
    finally:
        ckpts.close()


def test_inf_total_loss_is_named(data, tmp_path):
    def loss_fn(params, batch, rng):
        loss, metrics = toy.toy_loss(params, batch, rng)
        return loss + jnp.inf, metrics

    with pytest.raises(loop.NonFiniteLossError, match=r"iteration 1: loss term 'loss' \(the total\) is inf"):
        run(data, tmp_path, loss_fn=loss_fn, cfg=config(iters=2, optimizer=ThreeStageConfig(iters=2)))


# ----------------------------------------------------------------------------------------------------
# bf16


def test_bfloat16_compute_float32_master_weights(data, run4, tmp_path):
    seen = []

    def loss_fn(params, batch, rng):
        seen.append((str(params["encoder"]["kernel"].dtype), str(batch["x"].dtype), str(batch["mask"].dtype)))
        return toy.toy_loss(params, batch, rng)

    result = run(data, tmp_path, loss_fn=loss_fn, cfg=config(compute_dtype="bfloat16"))
    assert set(seen) == {("bfloat16", "bfloat16", "bool")}
    for leaf in jax.tree.leaves(result.params) + jax.tree.leaves(result.state.opt_state.mu):
        assert leaf.dtype == jnp.float32
    bf, f32 = np.asarray([result.losses[i] for i in range(1, ITERS + 1)]), \
        np.asarray([run4.losses[i] for i in range(1, ITERS + 1)])
    # bf16 has 8 significant bits: the losses agree to a few 1e-3 relative, and are not identical.
    np.testing.assert_allclose(bf, f32, rtol=3e-2)
    assert not np.array_equal(bf, f32)


# ----------------------------------------------------------------------------------------------------
# Checkpoints: latest + best retention, validation records


def test_keeps_latest_and_best_by_sr_plus_spl(data, tmp_path):
    scores = {2: 10.0, 4: 50.0, 6: 20.0, 8: 5.0}

    def eval_fn(params, iteration):
        assert set(params) == {"encoder", "head", "imagination_mlp", "imagination_type_embedding"}
        s = scores[iteration]
        return {"val_unseen": {"sr": s, "spl": s / 2}, "val_seen": {"sr": 99.0, "spl": 99.0}}

    cfg = config(eval_every=2, checkpoint_every=1, keep_latest=2, keep_best=1)
    result = run(data, tmp_path, cfg=cfg, eval_fn=eval_fn)
    assert result.best_iteration == 4
    ckpts = TrainCheckpoints(tmp_path / "checkpoints")
    try:
        assert ckpts.iterations() == [4, 7, 8]  # the best + the 2 latest
        assert ckpts.best_iteration() == 4
        assert ckpts.metrics(4)["score"] == 75.0
        assert ckpts.metrics(8)["val_unseen/sr"] == 5.0
        assert ckpts.metrics(7) is None
        meta = ckpts.restore_meta(4)
        assert meta["iteration"] == 4 and meta["eval"]["val_unseen"]["sr"] == 50.0
        assert meta["train_config"]["optimizer"]["iters"] == ITERS
    finally:
        ckpts.close()
    val = [r for r in read_records(tmp_path / "metrics.jsonl") if r["split"] == "val_unseen"]
    assert [(r["iteration"], r["sr"]) for r in val] == sorted((k, v) for k, v in scores.items())


def test_best_split_must_be_evaluated(data, tmp_path):
    with pytest.raises(ConfigError, match="best-checkpoint split 'val_unseen' not among"):
        run(data, tmp_path, cfg=config(eval_every=2), eval_fn=lambda p, it: {"val_seen": {"sr": 1.0, "spl": 1.0}})


# ----------------------------------------------------------------------------------------------------
# Metrics log, progress


def test_metrics_jsonl_and_tensorboard(data, tmp_path):
    result = run(data, tmp_path, cfg=config(tensorboard=True, progress=True))
    records = read_records(tmp_path / "metrics.jsonl")
    train = [r for r in records if r["split"] == "train"]
    assert [r["iteration"] for r in train] == [4, 8]
    for r in train:
        assert {"loss", "mse", "alignment", "it_per_s", "eta_s", "lr/base", "lr/imagination_mlp"} <= set(r)
    # window means of the per-iteration losses
    np.testing.assert_allclose(train[0]["loss"], np.mean([result.losses[i] for i in range(1, 5)]), rtol=1e-6)
    # iters 8, lr 1e-2: iteration 4 is in stage 2 (new parts 5 lr, base 0.1 lr), 8 in stage 3 (all 0.1 lr)
    assert train[0]["lr/base"] == pytest.approx(1e-3) and train[0]["lr/imagination_mlp"] == pytest.approx(5e-2)
    assert train[1]["lr/base"] == pytest.approx(1e-3) and train[1]["lr/imagination_mlp"] == pytest.approx(1e-3)
    assert train[1]["it_per_s"] > 0 and train[1]["eta_s"] == 0.0
    events = list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))
    assert events and events[0].stat().st_size > 0


def test_progress_rate_and_eta(monkeypatch):
    clock = iter([10.0, 12.0, 14.0])
    monkeypatch.setattr("imaginejax.train.metrics_log.time.perf_counter", lambda: next(clock))
    p = Progress(total=10, initial=2, enabled=False)
    assert p.rate() == 0.0 and p.eta() == float("inf")
    p.update(3)
    p.update(5)  # 2 iterations in 2 s
    assert p.rate() == pytest.approx(1.0)
    assert p.eta() == pytest.approx(5.0)
    p.update(7)
    assert p.rate() == pytest.approx(1.0)


# ----------------------------------------------------------------------------------------------------
# Initialisation


def test_initial_params_from_a_checkpoint_keeps_new_parts_random(tmp_path):
    from imaginejax.checkpoint import save_model

    rng = jax.random.key(3)
    pretrained = toy.init_toy(jax.random.key(99))
    base_only = {k: v for k, v in pretrained.items() if not k.startswith("imagination")}
    params, fresh = loop.initial_params(rng, toy.init_toy, base_only)
    assert sorted(fresh) == ["imagination_mlp/fc1/kernel", "imagination_type_embedding/embedding"]
    random = toy.init_toy(rng)
    for name in ("encoder", "head"):
        for leaf in ("kernel", "bias"):
            np.testing.assert_array_equal(np.asarray(params[name][leaf]), np.asarray(pretrained[name][leaf]))
    np.testing.assert_array_equal(np.asarray(params["imagination_mlp"]["fc1"]["kernel"]),
                                  np.asarray(random["imagination_mlp"]["fc1"]["kernel"]))
    std = np.std(np.asarray(params["imagination_mlp"]["fc1"]["kernel"]))
    assert 0.01 < std < 0.03  # N(0, 0.02)
    # from a model directory (the converted-checkpoint format)
    save_model(tmp_path / "model", jax.tree.map(np.asarray, base_only), model="toy", config={})
    from_dir, fresh_dir = loop.initial_params(rng, toy.init_toy, tmp_path / "model")
    assert fresh_dir == fresh
    for a, b in zip(jax.tree.leaves(from_dir), jax.tree.leaves(params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # strictness
    with pytest.raises(CheckpointError, match="missing"):
        loop.initial_params(rng, toy.init_toy, {"encoder": base_only["encoder"]})
    with pytest.raises(CheckpointError, match="does not have"):
        loop.initial_params(rng, toy.init_toy, {**pretrained, "extra": {"w": np.zeros(2)}})
    with pytest.raises(CheckpointError, match="shape mismatch"):
        bad = {**base_only, "head": {"kernel": np.zeros((3, 1), np.float32), "bias": np.zeros(1, np.float32)}}
        loop.initial_params(rng, toy.init_toy, bad)


def test_config_errors():
    with pytest.raises(ConfigError, match="compute_dtype"):
        loop.TrainConfig(iters=4, batch_size=8, compute_dtype="float16")
    with pytest.raises(ConfigError, match="the three-stage schedule must span the run"):
        loop.TrainConfig(iters=4, batch_size=8, optimizer=ThreeStageConfig(iters=5))
    with pytest.raises(ConfigError, match="iters"):
        loop.TrainConfig(iters=0, batch_size=8)
    with pytest.raises(ConfigError, match="pair them"):
        loop.Sweep(seeds=(0, 1), learning_rates=(1e-3,)).members(loop.TrainConfig(iters=4, batch_size=8))


def test_validation_through_the_evaluator(data, run4, data_dir, tmp_path):
    from imaginejax.eval.evaluator import R2REvaluator, shortest_path_predictions

    evaluator = R2REvaluator.from_data_dir(data_dir / "eval", "val_unseen")
    gt = shortest_path_predictions(evaluator)
    shortest = [{"instr_id": p.instr_id, "trajectory": [[v] for v in p.path]} for p in gt]
    stay = [{"instr_id": p.instr_id, "trajectory": [[p.path[0]]]} for p in gt]
    calls = []

    def predict(params, split):
        assert "imagination_mlp" in params
        calls.append(split)
        return shortest if split == "val_unseen" else stay

    eval_fn = loop.evaluator_eval_fn(predict, {"val_unseen": evaluator, "val_seen": evaluator})
    result = run(data, tmp_path, cfg=config(eval_every=4), eval_fn=eval_fn)
    assert calls == ["val_unseen", "val_seen"] * 2
    by_split = {(r["iteration"], r["split"]): r for r in result.eval_log}
    assert set(by_split) == {(4, "val_unseen"), (4, "val_seen"), (8, "val_unseen"), (8, "val_seen")}
    assert by_split[(8, "val_unseen")]["sr"] == 100.0 and by_split[(8, "val_unseen")]["spl"] == 100.0
    assert by_split[(8, "val_seen")]["sr"] < 100.0 and by_split[(8, "val_seen")]["nav_error"] > 0
    ckpts = TrainCheckpoints(tmp_path / "checkpoints")
    try:
        assert ckpts.metrics(8)["score"] == 200.0
    finally:
        ckpts.close()
