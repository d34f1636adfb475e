"""Sweeps: several seeds / learning rates of one config trained at once with vmap on one device,
each member equal to its own single run, reported as mean ± std."""
import jax
import numpy as np
import pytest

from imaginejax import parallel
from imaginejax.optim.three_stage import ThreeStageConfig
from imaginejax.train import loop, toy
from imaginejax.train.metrics_log import read_records

ITERS = 8
SEEDS = (0, 1, 2)


def config(lr=1e-2, **kw):
    base = dict(iters=ITERS, batch_size=8, optimizer=ThreeStageConfig(iters=ITERS, lr=lr), log_every=4,
                eval_every=4, checkpoint_every=100, progress=False, tensorboard=False)
    base.update(kw)
    return loop.TrainConfig(**base)


@pytest.fixture(scope="module")
def problem():
    examples = toy.toy_examples(40, seed=21)
    return toy.toy_batches(examples[:32], 8), toy.toy_eval_fn(examples[32:])


def run(problem, workdir, **kw):
    data, eval_fn = problem
    return loop.train(kw.pop("cfg", config()), loss_fn=toy.toy_loss, data=data, init_params=toy.init_toy,
                      eval_fn=eval_fn, workdir=workdir, mesh=parallel.data_mesh(1), **kw)


@pytest.fixture(scope="module")
def seed_sweep(problem, tmp_path_factory):
    return run(problem, tmp_path_factory.mktemp("sweep"), sweep=loop.Sweep(seeds=SEEDS))


@pytest.fixture(scope="module")
def singles(problem, tmp_path_factory):
    # a member reads the data in the config's order (data_seed 0), like these single runs
    return [run(problem, tmp_path_factory.mktemp(f"seed{s}"), cfg=config(seed=s, data_seed=0)) for s in SEEDS]


def test_seed_members_equal_their_single_runs(seed_sweep, singles):
    assert seed_sweep.members == [(s, 1e-2) for s in SEEDS]
    for m, single in enumerate(singles):
        for a, b in zip(jax.tree.leaves(seed_sweep.member_params(m)), jax.tree.leaves(single.params)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-6)
        np.testing.assert_allclose([seed_sweep.losses[i][m] for i in range(1, ITERS + 1)],
                                   [single.losses[i] for i in range(1, ITERS + 1)], rtol=1e-6)
    # the members really differ (own init and dropout)
    finals = [np.asarray(seed_sweep.member_params(m)["encoder"]["kernel"]) for m in range(len(SEEDS))]
    assert not np.allclose(finals[0], finals[1])


def test_sweep_reports_mean_and_std(seed_sweep, singles, tmp_path):
    last_train = seed_sweep.train_log[-1]
    per_member = [np.mean([s.losses[i] for i in range(5, 9)]) for s in singles]
    np.testing.assert_allclose(last_train["loss_members"], per_member, rtol=1e-6)
    assert last_train["loss_std"] == pytest.approx(np.std(last_train["loss_members"]), rel=1e-12)
    # members agree with the single runs to 1e-6 relative of ~0.3, so their std to a few 1e-7
    np.testing.assert_allclose(last_train["loss_std"], np.std(per_member), rtol=0, atol=1e-6)
    srs = [s.eval_log[-1]["sr"] for s in singles]
    last_eval = seed_sweep.eval_log[-1]
    assert last_eval["iteration"] == ITERS and last_eval["split"] == "val_unseen"
    np.testing.assert_allclose(last_eval["sr_members"], srs, rtol=1e-5)
    np.testing.assert_allclose(last_eval["sr"], np.mean(srs), rtol=1e-5)
    np.testing.assert_allclose(last_eval["sr_std"], np.std(srs), rtol=1e-3, atol=1e-6)
    summary = seed_sweep.summary()
    assert summary["val_unseen/sr"] == loop.mean_std(last_eval["sr_members"])
    assert summary["train/loss"] == loop.mean_std(last_train["loss_members"])
    mean, std = summary["val_unseen/sr"].split(" ± ")
    assert float(mean) == pytest.approx(np.mean(srs), rel=1e-3)
    # the JSONL log holds the same record
    records = read_records(seed_sweep.workdir / "metrics.jsonl")
    assert [r for r in records if r["split"] == "val_unseen"][-1]["sr_members"] == last_eval["sr_members"]
    # the best checkpoint is chosen by the members' mean score
    assert seed_sweep.best_iteration in (4, 8)


def test_learning_rate_members_match_single_runs(problem, tmp_path):
    # three members, as the seed sweep, so the vmapped step is the compiled one; the third is not re-run
    lrs = (1e-2, 3e-2, 2e-3)
    sweep = run(problem, tmp_path / "sweep", sweep=loop.Sweep(learning_rates=lrs))
    for m, lr in enumerate(lrs[:2]):
        single = run(problem, tmp_path / f"lr{m}", cfg=config(lr=lr))
        for a, b in zip(jax.tree.leaves(sweep.member_params(m)), jax.tree.leaves(single.params)):
            # update = lr_ratio x the update at the config's lr: exact in real arithmetic, float32 rounding here
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=2e-6)
        np.testing.assert_allclose([sweep.losses[i][m] for i in range(1, ITERS + 1)],
                                   [single.losses[i] for i in range(1, ITERS + 1)], rtol=1e-5)
    d0 = np.asarray(sweep.member_params(0)["imagination_mlp"]["fc1"]["kernel"])
    d1 = np.asarray(sweep.member_params(1)["imagination_mlp"]["fc1"]["kernel"])
    assert not np.allclose(d0, d1)
