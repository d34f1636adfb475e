"""HAMT-Imagine finetuning through imaginejax.train.loop on the bundled sample world: parameter groups (every
parameter once, the never-trained ones are exactly those autograd gives no gradient), checkpoint /
resume of the {VLN-BERT, critic} train state, and a short finetune that raises SR, run once start to end
and once killed at iteration 12 and resumed, which must end bit-identical to it (one device, one compile).

Measured (2-core CPU, low load): the fast tests 5 s; the slow ones 28 s (one-step gradient), 103 s
(1 device) and 113 s (then on 4 devices, killed at 12 and resumed), each mostly compiling; at load ~4 the
uninterrupted run 85 s (its compile 39 s) and the killed-and-resumed one 48 s (no compile). Both give
train-episode SR 2.00 -> 10.00, SPL 0.52 -> 6.18, nDTW 17.77 -> 23.40 (24 iterations, seed 0; an earlier
version of the agent gave SPL 7.21, nDTW 23.82, on 1 and 4 devices alike)."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imaginejax.errors import ConfigError
from imaginejax.models import hamt
from imaginejax.optim import BASE, CRITIC, IMAGINATION_MLP, IMAGINATION_TYPE_EMBEDDING, group_labels, parameter_names
from imaginejax.optim.three_stage import _assign
from imaginejax.train import hamt_task as HT
from imaginejax.train import wiring
from imaginejax.train.configs import get_experiment

from cheap_compile import CHEAP_COMPILE

FEAT = 64


def _labels(config, params):
    groups, never = _assign(config, parameter_names(params))
    return dict(zip(parameter_names(params), groups)), dict(zip(parameter_names(params), never))


def test_paper_param_groups_match_every_parameter_once():
    """The paper-size HAMT-Imagine (shapes only): the groups of the original's two AdamW optimisers."""
    cfg = hamt.HAMTConfig.imagine_r2r()
    params = jax.eval_shape(lambda r: HT.init_params(r, cfg), jax.random.PRNGKey(0))
    opt = HT.hamt_imagine_optimizer(100_000, 1e-5, cfg, chunk=2000)
    groups, never = _labels(opt, params)
    names = list(groups)
    assert len(names) == 391 + 4  # the state_dict: 387 + 4 imagination vln_bert tensors, 4 critic tensors
    tops = {}
    for name in names:
        tops.setdefault((groups[name], never[name]), set()).add(name.split("/")[0])
    assert tops[(IMAGINATION_MLP, False)] == {"imagination_mlp"}
    assert tops[(IMAGINATION_TYPE_EMBEDDING, False)] == {"imagination_type_embedding"}
    assert tops[(CRITIC, False)] == {"critic"}
    # effectively trained (HAMT_SPEC c): the token-type table, the observation embeddings, the
    # cross-modal layers and the action head; the text and history paths never get a gradient
    assert tops[(BASE, False)] == {"text_embeddings", "observation_embeddings", "cross_modal_encoder", "action_head"}
    assert [n for n in names if not never[n] and n.startswith("text_")] == ["text_embeddings/token_type/embedding"]
    assert tops[(BASE, True)] == {"text_embeddings", "text_encoder", "history_embeddings"}
    assert set(tops) == {(IMAGINATION_MLP, False), (IMAGINATION_TYPE_EMBEDDING, False), (CRITIC, False),
                         (BASE, False), (BASE, True)}
    assert opt.critic_lr == 1e-5 and opt.max_grad_norm == 40.0 and opt.weight_decay == 0.01
    # the non-bypass ablation's imagination encoder is the original's imagine_embeddings group
    ablation = hamt.HAMTConfig.imagine_r2r(bypass_imag_encoder=False)
    groups, _ = _labels(HT.hamt_imagine_optimizer(10, 1e-5, ablation),
                        jax.eval_shape(lambda r: HT.init_params(r, ablation), jax.random.PRNGKey(0)))
    assert {g for n, g in groups.items() if n.startswith("imagination_encoder/")} == {IMAGINATION_TYPE_EMBEDDING}
    with pytest.raises(ConfigError, match="match no group"):
        group_labels(dataclasses.replace(opt, base_pattern=r"^(?!imagination_|critic/|action_head/)"), params)


def _one_step_loss(params, inputs, cfg, rng):
    """One HAMT-Imagine navigation step with every loss the finetuning has: IL on the action logits,
    the critic's value regression (its input is not detached) and the cosine alignment."""
    p, r = {k: v for k, v in params.items() if k != "critic"}, jax.random.split(rng, 8)
    txt = hamt.encode_language(p, inputs["ids"], inputs["mask"], config=cfg, rng=r[0])
    cls = jnp.broadcast_to(hamt.history_cls(p, config=cfg, rng=r[1]), (inputs["ids"].shape[0], cfg.hidden_size))
    h0 = hamt.embed_history_step(p, inputs["hist_img"], inputs["hist_ang"], inputs["pano_img"], inputs["pano_ang"], 0,
                                 config=cfg, rng=r[2])
    hist = jnp.stack([cls, h0], axis=1)
    imag = hamt.embed_imagination(p, inputs["imag"], inputs["imag_mask"], config=cfg, rng=r[3])
    imag, cos = hamt.align_imagination(p, txt, imag, inputs["imag_mask"], inputs["counts"], config=cfg, rng=r[4])
    out = hamt.navigate(p, txt, inputs["mask"], hist, jnp.full((hist.shape[0],), 2), inputs["ob_img"],
                        inputs["ob_ang"], inputs["nav"], inputs["nav"] > 0, imag, inputs["imag_mask"], config=cfg,
                        rng=r[5])
    logp = jax.nn.log_softmax(out["act_logits"], axis=-1)
    il = -jnp.mean(jnp.take_along_axis(jnp.where(jnp.isfinite(logp), logp, 0.0), inputs["target"][:, None], 1))
    value = hamt.critic(params["critic"], out["states"], config=cfg, rng=r[6])
    return il + 0.5 * jnp.mean((value - 1.0) ** 2) + 0.5 * cos


@pytest.mark.slow  # compiles the gradient of one full HAMT-Imagine step (about a minute on 2 shared cores)
def test_never_trained_parameters_are_exactly_those_without_a_gradient():
    cfg = HT.tiny_hamt_config(FEAT, vocab_size=1000)
    params = HT.init_params(jax.random.PRNGKey(1), cfg)
    rng = np.random.default_rng(0)
    B, L, O, K = 3, 10, 6, 3
    mask = np.arange(L)[None] < np.array([[10], [8], [6]])
    counts = np.zeros((B, K, L), np.int32)
    counts[:, 0, 1:3] = 1
    counts[:, 1, 4] = 1
    inputs = dict(
        ids=jnp.asarray(rng.integers(1, 1000, (B, L)) * mask), mask=jnp.asarray(mask),
        hist_img=jnp.asarray(rng.normal(size=(B, FEAT)), jnp.float32), hist_ang=jnp.asarray(rng.normal(size=(B, 4)), jnp.float32),
        pano_img=jnp.asarray(rng.normal(size=(B, 36, FEAT)), jnp.float32),
        pano_ang=jnp.asarray(rng.normal(size=(B, 36, 4)), jnp.float32),
        imag=jnp.asarray(rng.normal(size=(B, K, FEAT)), jnp.float32), imag_mask=jnp.asarray([[1, 1, 1], [1, 1, 0], [1, 0, 0]], bool),
        counts=jnp.asarray(counts), ob_img=jnp.asarray(rng.normal(size=(B, O, FEAT)), jnp.float32),
        ob_ang=jnp.asarray(rng.normal(size=(B, O, 4)), jnp.float32),
        nav=jnp.asarray([[1, 1, 2, 0, 0, 0], [1, 2, 0, 0, 0, 0], [1, 1, 1, 2, 0, 0]]), target=jnp.asarray([1, 0, 3]))
    # run once, and which gradients are zero is what it checks: tests/cheap_compile.py's cheap build
    grads = jax.jit(jax.grad(_one_step_loss), static_argnums=2, compiler_options=CHEAP_COMPILE)(
        params, inputs, cfg, jax.random.PRNGKey(2))
    _, never = _labels(HT.hamt_imagine_optimizer(10, 1e-4, cfg), params)
    flat = dict(zip(parameter_names(grads), jax.tree.leaves(grads)))
    # the action head's output bias shifts every logit alike, so its gradient is a sum of softmax
    # gradients, zero up to float32 rounding (exactly 0.0 or a few 1e-8, depending on the compiled sum
    # order); torch gives it a zero tensor, not None: it is trained and decayed
    bias = "action_head/out/bias"
    assert np.abs(np.asarray(flat.pop(bias))).max() <= 1e-6
    no_grad = sorted(n for n, g in flat.items() if not np.any(np.asarray(g)))
    assert no_grad == sorted(n for n, v in never.items() if v)
    assert len(no_grad) > 20 and "text_embeddings/token_type/embedding" not in no_grad


# ----------------------------------------------------------------------------------------------------
# Training through imaginejax.train.loop on the sample world
#
# The finetune starts from the untrained HAMT-Imagine (N(0, 0.02) / torch-init weights, as `init_params`)
# so that a run short enough for a test measurably changes navigation: stage 1 (the first 10%) trains
# the imagination parts alone, then every group (critic included) trains at 1e-3 (the rate of the base
# HAMT and DUET of the main job). It is scored on its own training episodes (the original's
# val_train_seen): the machinery test is that the loss through imaginejax.train.loop teaches the agent, and that a
# run killed half-way and resumed is that run, not a claim about unseen scans (the main job's table is).
# Both runs are on one device and share one compiled step (the sharded step equals the one-device one:
# tests/test_train_loop.py checks 1 vs 4 devices, tests/test_train_duet.py trains DUET on 4).

ITERS = 24
KILL_AT = 12
AGENT = dict(max_action_len=10)  # sample-world paths have at most 7 viewpoints


def finetune_config(cfg, **kw):
    from imaginejax.train import loop

    opt = HT.hamt_imagine_optimizer(ITERS, 1e-3, cfg, critic_lr=1e-3, stage1_fraction=0.1, stage1_new_multiplier=1.0,
                                    stage2_new_multiplier=1.0, stage2_base_multiplier=1.0, stage3_multiplier=1.0)
    return loop.TrainConfig(iters=ITERS, batch_size=8, optimizer=opt, log_every=ITERS // 4, progress=False,
                            tensorboard=False, async_checkpoints=False, **kw)


@pytest.fixture(scope="module")
def sample():
    from imaginejax.agents import hamt_agent as H
    from imaginejax.data.sample_world import load_sample_world

    world = load_sample_world()
    task = HT.HamtTask.from_sample_world(world, HT.tiny_hamt_config(world.feat_dim), H.HamtAgentConfig(**AGENT),
                                         splits=("train",))
    init = task.init_params(jax.random.PRNGKey(0))
    before = task.evaluate(init, "train", "normal")
    return task, init, before


def _finetune(sample, workdir, devices, **kw):
    from imaginejax import parallel
    from imaginejax.train import loop

    task, init, _ = sample
    return loop.train(finetune_config(task.model_config, **kw.pop("train", {})), loss_fn=task.loss_fn,
                      data=task.batches("train", "normal"), init_params=init, device_inputs=task.env,
                      workdir=workdir, mesh=parallel.data_mesh(devices), **kw)


def _check_improved(sample, result, devices):
    task, init, before = sample
    after = task.evaluate(result.params, "train", "normal")
    print(f"\n{devices} device(s): train-episode SR {before['sr']:.2f} -> {after['sr']:.2f}, SPL {before['spl']:.2f} -> "
          f"{after['spl']:.2f}, nDTW {before['nDTW']:.2f} -> {after['nDTW']:.2f}")
    assert all(np.isfinite(v) for v in result.losses.values())
    assert after["sr"] >= before["sr"] + 4.0, (before, after)  # 6 more of the 150 episodes reach the goal
    assert after["spl"] > before["spl"]
    # every group moved: the imagination parts from iteration 1, the base and critic after stage 1
    for name in ("imagination_mlp", "imagination_type_embedding", "cross_modal_encoder", "critic"):
        a, b = jax.tree.leaves(result.params[name])[0], jax.tree.leaves(init[name])[0]
        assert not np.array_equal(np.asarray(a), np.asarray(b)), name
    for name in ("text_encoder", "history_embeddings"):  # detached: never trained, bit-identical
        for a, b in zip(jax.tree.leaves(result.params[name]), jax.tree.leaves(init[name])):
            assert np.asarray(a).tobytes() == np.asarray(b).tobytes(), name
    return after


class Stop(Exception):
    pass


# One test, so that the uninterrupted run (most of the module's time) is never repeated by a second
# worker under pytest-xdist. Both runs are on one device and share one compiled step (the loop's 1 vs 4
# device equality is tests/test_train_loop.py::test_four_devices_match_one_device's).
@pytest.mark.slow  # compiles the IL + A2C gradient of two rollouts (about 1 min on 2 idle cores, 3+ when shared)
def test_finetune_improves_sr_and_a_killed_run_resumes_bit_identical(sample, tmp_path):
    from imaginejax.train.checkpointing import TrainCheckpoints

    uninterrupted = _finetune(sample, tmp_path / "uninterrupted", 1)
    _check_improved(sample, uninterrupted, 1)
    state = uninterrupted.state.opt_state
    assert int(state.count[CRITIC]) == ITERS and int(state.count[BASE]) == ITERS - 3  # stage 1: iterations 1-3

    workdir = tmp_path / "run"
    seen = {}

    def stop(iteration, state):
        if iteration == KILL_AT:
            seen["state"] = state
            raise Stop

    with pytest.raises(Stop):
        _finetune(sample, workdir, 1, train=dict(checkpoint_every=KILL_AT), callback=stop)
    # the checkpoint holds the whole {VLN-BERT, critic} train state, optimizer counts and moments included
    ckpts = TrainCheckpoints(workdir / "checkpoints", async_save=False)
    try:
        assert ckpts.iterations() == [KILL_AT]
        restored, meta = ckpts.restore(KILL_AT, seen["state"])
    finally:
        ckpts.close()
    assert meta["train_config"]["optimizer"]["critic_pattern"] == "^critic/"
    assert int(np.asarray(restored.opt_state.count[CRITIC])) == KILL_AT
    for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(seen["state"])):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    assert restored.params["critic"]["hidden"]["kernel"].shape == (FEAT, 512)

    resumed = _finetune(sample, workdir, 1, train=dict(checkpoint_every=KILL_AT))
    assert sorted(resumed.losses) == list(range(KILL_AT + 1, ITERS + 1))
    assert int(np.asarray(resumed.state.opt_state.count[CRITIC])) == ITERS
    # the resumed run is the uninterrupted one: same losses, and a bit-identical end state (params, critic,
    # optimizer counts and moments)
    assert resumed.losses == {it: uninterrupted.losses[it] for it in resumed.losses}
    for a, b in zip(jax.tree.leaves(resumed.state), jax.tree.leaves(uninterrupted.state)):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    # bit-identical to the uninterrupted run, whose improvement is checked above: evaluating the same
    # parameters again would check nothing more


def test_paper_config_wiring_on_a_data_dir_with_the_official_layout(tmp_path):
    """hamt_imagine_r2r's setup on the sample world (laid out like the public data), from a base HAMT
    checkpoint in the original layout (here the untrained tiny base, exported)."""
    from imaginejax.data.sample_world import load_sample_world

    world = load_sample_world()
    base_cfg = HT.tiny_hamt_config(world.feat_dim, imagine=False)
    base = HT.init_params(jax.random.PRNGKey(3), base_cfg)
    HT.export_base_checkpoint(base, base_cfg, tmp_path / "best_val_unseen")
    root = world.root
    exp = get_experiment("hamt_imagine_r2r", [
        f"settings.data_dir={root}", f"settings.view_features={world.view_features_path}",
        f"settings.imagination_dir={root / 'features'}", "settings.imagination_pattern=imaginations_{split}.hdf5",
        f"settings.noun_phrase_dir={root / 'noun_phrases'}", "settings.noun_phrase_pattern=noun_phrases_{split}.json",
        f"settings.init_checkpoint={tmp_path / 'best_val_unseen'}", "settings.num_heads=4",
        "settings.splits=('train','val_unseen')", "iters=10"])
    setup = wiring.setup(exp)
    params = setup.init_params
    assert params["imagination_mlp"]["fc1"]["kernel"].shape == (FEAT, 512)  # the paper MLP on H inputs
    for name in ("cross_modal_encoder", "critic", "history_embeddings"):  # the base and its critic, copied
        for a, b in zip(jax.tree.leaves(params[name]), jax.tree.leaves(base[name])):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    group_labels(exp.train.optimizer_config(), params)  # every parameter in exactly one group
    batch = setup.data.batch(0, 1)
    assert batch.txt_ids.shape[0] == 8 and batch.imagine_masks.any() and batch.np_token_counts.sum() > 0
    assert setup.model_meta["model"] == "hamt" and setup.model_meta["config"]["imagine"]
    missing = get_experiment("hamt_imagine_r2r")
    with pytest.raises(ConfigError, match="init_checkpoint"):
        wiring.setup(missing)
    bad = get_experiment("hamt_imagine_r2r", ["optimizer.never_trained_patterns=()"] + [
        o for o in [f"settings.data_dir={root}", f"settings.view_features={world.view_features_path}",
                    f"settings.imagination_dir={root / 'features'}", f"settings.noun_phrase_dir={root / 'noun_phrases'}",
                    f"settings.init_checkpoint={tmp_path / 'best_val_unseen'}", "settings.num_heads=4"]])
    with pytest.raises(ConfigError, match="never_trained_patterns"):
        wiring.setup(bad)


def test_imagination_modes_and_base_task():
    from imaginejax.data.sample_world import load_sample_world

    world = load_sample_world()
    task = HT.HamtTask.from_sample_world(world, HT.tiny_hamt_config(world.feat_dim), splits=("val_unseen",))
    eps = task.episodes["val_unseen"][:8]
    normal = task.make_batch(eps, task.imaginations["val_unseen"], "val_unseen")[0]
    null = task.batches("val_unseen", "null").make_batch(np.arange(8))
    assert normal.imagine_masks.any() and not null.imagine_masks.any() and null.np_token_counts.sum() == 0
    np.testing.assert_array_equal(null.imagine_feats, normal.imagine_feats)  # the tokens stay, masked
    assert not task.agent_for("none").imagination and task.agent_for("wrong").imagination
    base = task.base_task()
    assert not base.model_config.imagine and not base.agent_config.imagination
    assert "imagination_mlp" not in base.init_params(jax.random.PRNGKey(0))
    with pytest.raises(ConfigError, match="HAMT-Imagine task"):
        base.batches("val_unseen", "normal")
    with pytest.raises(ConfigError, match="imaginations must be one of"):
        task.batches("val_unseen", "sometimes")


def test_sample_config_starts_from_the_bundled_base_hamt():

    exp = get_experiment("hamt_imagine_sample", ["iters=4"])
    setup = wiring.setup(exp)
    base, _ = HT.import_base_checkpoint(HT.bundled_base_checkpoint(), HT.tiny_hamt_config(FEAT, imagine=False))
    for name in ("observation_embeddings", "cross_modal_encoder", "action_head", "critic"):
        for a, b in zip(jax.tree.leaves(setup.init_params[name]), jax.tree.leaves(base[name])):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert "imagination_mlp" in setup.init_params and "imagination_mlp" not in base
    opt = exp.train.optimizer_config()
    assert opt.iters == 4 and opt.critic_lr == opt.lr == 1e-4
