"""Three-stage AdamW schedule: stage boundaries, frozen base, parity with torch AdamW, and identical
results under jit, a sharded batch, shard_map + pmean and pmap (4 forced host CPU devices)."""
import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import torch
from jax.sharding import AxisType, NamedSharding, PartitionSpec as P

from imaginejax.errors import ConfigError
from imaginejax.optim import three_stage
from imaginejax.optim import (
    BASE,
    CRITIC,
    GROUPS,
    IMAGINATION_MLP,
    IMAGINATION_TYPE_EMBEDDING,
    ThreeStageConfig,
    ThreeStageState,
    effective_learning_rates,
    group_labels,
    learning_rates_in_state,
    parameter_names,
    stage_at,
    stage_boundaries,
    three_stage_adamw,
)

H = 8  # hidden size of the toy model
D_IN = 6
D_IMG = 4
BATCH = 8  # divisible by the 4 devices


# ----------------------------------------------------------------------------------------------------
# A toy navigation model whose parameter tree has the DUET top-level names.

def toy_params(seed=0):
    rng = np.random.default_rng(seed)

    def dense(i, o, bias=True):
        d = {"kernel": rng.normal(0.0, 0.5, (i, o)).astype(np.float32)}
        if bias:
            d["bias"] = rng.normal(0.0, 0.1, (o,)).astype(np.float32)
        return d

    return {
        "imagination_mlp": {"fc1": dense(D_IMG, H), "fc2": dense(H, H), "fc3": dense(H, H)},
        "imagination_type_embedding": {"embedding": rng.normal(0.0, 0.02, (1, H)).astype(np.float32)},
        "encoder": dense(D_IN, H),
        "layers": [dense(H, H, bias=False), dense(H, H, bias=False)],
        "head": dense(H, 1),
    }


def toy_batches(n, seed=1):
    rng = np.random.default_rng(seed)
    return [{"x": rng.normal(size=(BATCH, D_IN)).astype(np.float32),
             "img": rng.normal(size=(BATCH, D_IMG)).astype(np.float32),
             "y": rng.normal(0.0, 3.0, size=(BATCH,)).astype(np.float32)} for _ in range(n)]


def toy_loss(params, batch, np_=jnp):
    """Works with jax.numpy and (np_=torch) with torch tensors, so both sides compute the same loss."""
    act_tanh = np_.tanh
    relu = (lambda a: np_.maximum(a, 0.0)) if np_ is jnp else torch.relu
    mlp = params["imagination_mlp"]
    h = act_tanh(batch["x"] @ params["encoder"]["kernel"] + params["encoder"]["bias"])
    for layer in params["layers"]:
        h = act_tanh(h @ layer["kernel"])
    z = relu(batch["img"] @ mlp["fc1"]["kernel"] + mlp["fc1"]["bias"])
    z = relu(z @ mlp["fc2"]["kernel"] + mlp["fc2"]["bias"])
    z = z @ mlp["fc3"]["kernel"] + mlp["fc3"]["bias"] + params["imagination_type_embedding"]["embedding"]
    out = ((h + z) @ params["head"]["kernel"] + params["head"]["bias"])[:, 0]
    # Regression term plus an alignment-like term between navigation and imagination features.
    return ((out - batch["y"]) ** 2).mean() + 0.5 * ((h - z) ** 2).mean()


def _named_leaves(tree):
    return dict(zip(parameter_names(tree), jax.tree.leaves(tree)))


def _group_of(name):
    return name.split("/")[0] if name.split("/")[0] in (IMAGINATION_MLP, IMAGINATION_TYPE_EMBEDDING) else BASE


# ----------------------------------------------------------------------------------------------------
# Stage boundaries and effective learning rates.

def test_boundaries_100k_chunked_reproduce_original():
    config = ThreeStageConfig(iters=100_000, chunk=2000)
    assert stage_boundaries(config) == (26_000, 50_000)
    # The same numbers from a literal replay of the original's chunk loop.
    iters, log_every = 100_000, 2000
    stage_of_iteration = {}
    for idx in range(0, iters, log_every):
        stage = 1 if idx < 0.25 * iters else (2 if idx < 0.5 * iters else 3)
        for it in range(idx + 1, min(idx + log_every, iters) + 1):
            stage_of_iteration[it] = stage
    assert max(i for i, s in stage_of_iteration.items() if s == 1) == 26_000
    assert min(i for i, s in stage_of_iteration.items() if s == 2) == 26_001
    assert max(i for i, s in stage_of_iteration.items() if s == 2) == 50_000
    assert min(i for i, s in stage_of_iteration.items() if s == 3) == 50_001
    for it in (1, 2000, 2001, 24_000, 24_001, 25_000, 25_001, 26_000, 26_001, 49_999, 50_000, 50_001,
               100_000):
        assert stage_at(config, it) == stage_of_iteration[it], it


@pytest.mark.parametrize(
    "chunk, expected",
    [
        # iteration: (imagination_mlp, imagination_type_embedding, base)
        (None, {1: (1e-4, 1e-4, 0.0), 25_000: (1e-4, 1e-4, 0.0), 25_001: (5e-5, 5e-5, 1e-6),
                50_000: (5e-5, 5e-5, 1e-6), 50_001: (1e-6, 1e-6, 1e-6), 100_000: (1e-6, 1e-6, 1e-6),
                100_001: (1e-6, 1e-6, 1e-6)}),
        (2000, {1: (1e-4, 1e-4, 0.0), 25_000: (1e-4, 1e-4, 0.0), 26_000: (1e-4, 1e-4, 0.0),
                26_001: (5e-5, 5e-5, 1e-6), 50_000: (5e-5, 5e-5, 1e-6), 50_001: (1e-6, 1e-6, 1e-6),
                100_000: (1e-6, 1e-6, 1e-6)}),
    ],
)
def test_effective_learning_rates_at_boundaries(chunk, expected):
    config = ThreeStageConfig(iters=100_000, lr=1e-5, chunk=chunk)
    traced = jax.jit(lambda step: learning_rates_in_state(config, _state_with_step(step)))
    for iteration, lrs in expected.items():
        got = effective_learning_rates(config, iteration)
        assert set(got) == set(GROUPS)
        for group, want in zip((IMAGINATION_MLP, IMAGINATION_TYPE_EMBEDDING, BASE), lrs):
            assert math.isclose(got[group], want, rel_tol=1e-12, abs_tol=0.0), (iteration, group)
        # The compiled path (the one the update uses) agrees, in float32.
        traced_lrs = traced(jnp.int32(iteration - 1))
        for group in GROUPS:
            assert float(traced_lrs[group]) == float(np.float32(got[group])), (iteration, group)


def _state_with_step(step):
    return ThreeStageState(step=step, count={g: jnp.zeros([], jnp.int32) for g in GROUPS}, mu={}, nu={})


def test_boundaries_configurable_and_validated():
    config = ThreeStageConfig(iters=10, stage1_fraction=0.3, stage2_fraction=0.7,
                              stage1_new_multiplier=2.0, stage2_new_multiplier=3.0,
                              stage2_base_multiplier=0.5, stage3_multiplier=0.25, lr=1.0)
    assert stage_boundaries(config) == (3, 7)
    assert effective_learning_rates(config, 3) == {IMAGINATION_MLP: 2.0, IMAGINATION_TYPE_EMBEDDING: 2.0,
                                                   BASE: 0.0}
    assert effective_learning_rates(config, 4) == {IMAGINATION_MLP: 3.0, IMAGINATION_TYPE_EMBEDDING: 3.0,
                                                   BASE: 0.5}
    assert effective_learning_rates(config, 8)[BASE] == 0.25
    # Non-integer fraction * iters: idx < 2.5 holds for idx 0, 1, 2 -> 3 iterations.
    assert stage_boundaries(ThreeStageConfig(iters=10, stage1_fraction=0.25))[0] == 3
    # A chunk that would run past iters ends at iters.
    assert stage_boundaries(ThreeStageConfig(iters=10, chunk=4, stage1_fraction=0.5,
                                             stage2_fraction=0.9)) == (8, 10)
    with pytest.raises(ConfigError, match="stage1_fraction"):
        ThreeStageConfig(stage1_fraction=0.6, stage2_fraction=0.5)
    with pytest.raises(ConfigError, match="chunk"):
        ThreeStageConfig(chunk=0)
    with pytest.raises(ConfigError, match="iters"):
        ThreeStageConfig(iters=0)
    with pytest.raises(ConfigError, match="base_pattern"):
        ThreeStageConfig(base_pattern="(")
    with pytest.raises(ConfigError, match="iteration"):
        effective_learning_rates(ThreeStageConfig(), 0)


def test_groups_cover_every_parameter_exactly_once():
    params = toy_params()
    labels = _named_leaves(group_labels(ThreeStageConfig(), params))
    assert labels["imagination_mlp/fc2/kernel"] == IMAGINATION_MLP
    assert labels["imagination_type_embedding/embedding"] == IMAGINATION_TYPE_EMBEDDING
    assert labels["layers/1/kernel"] == BASE and labels["encoder/bias"] == BASE
    assert all(labels[name] == _group_of(name) for name in labels)

    with pytest.raises(ConfigError, match=r"2 parameter\(s\) match no group: encoder/bias, encoder/kernel;"):
        group_labels(ThreeStageConfig(base_pattern=r"^(layers|head)/"), params)
    with pytest.raises(ConfigError, match=r"several groups: imagination_mlp/fc1/bias \(imagination_mlp, base\)"):
        group_labels(ThreeStageConfig(base_pattern=r"."), params)
    with pytest.raises(ConfigError, match="match no group"):
        three_stage_adamw(ThreeStageConfig(base_pattern=r"^head/")).init(params)

    opt = three_stage_adamw(ThreeStageConfig())
    state = opt.init(params)
    with pytest.raises(ConfigError, match="needs params"):
        opt.update(params, state)
    fewer = {k: v for k, v in params.items() if k != "head"}
    with pytest.raises(ConfigError, match="params has another tree structure"):
        opt.update(params, state, fewer)


# ----------------------------------------------------------------------------------------------------
# Frozen base through stage 1, then a fresh Adam count for it in stage 2.

@pytest.fixture(scope="module")
def jit_step():
    def make(config):
        opt = three_stage_adamw(config)

        @jax.jit
        def step(params, state, batch):
            loss, grads = jax.value_and_grad(toy_loss)(params, batch)
            updates, state = opt.update(grads, state, params)
            return optax.apply_updates(params, updates), state, loss

        return opt, step
    return make


def test_base_frozen_bit_identical_through_stage1(jit_step):
    config = ThreeStageConfig(iters=12, lr=1e-3, max_grad_norm=1.0)  # stage 1 = iterations 1..3
    opt, step = jit_step(config)
    params0 = jax.tree.map(jnp.asarray, toy_params())
    # A -0.0 in the base must survive too (x + 0.0 would turn it into +0.0).
    params0["head"]["bias"] = jnp.asarray([-0.0], jnp.float32)
    state = opt.init(params0)
    params = params0
    for i, batch in enumerate(toy_batches(4)):
        params, state, _ = step(params, state, batch)
        after, before = _named_leaves(params), _named_leaves(params0)
        mu, nu = _named_leaves(state.mu), _named_leaves(state.nu)
        if i < 3:  # stage 1
            for name in after:
                if _group_of(name) == BASE:
                    assert np.asarray(after[name]).tobytes() == np.asarray(before[name]).tobytes(), name
                    assert not np.any(np.asarray(mu[name])) and not np.any(np.asarray(nu[name])), name
                else:
                    assert not np.array_equal(after[name], before[name]), name
            assert int(state.count[BASE]) == 0
        else:  # first stage-2 update: the base trains and its Adam count starts at 1
            assert int(state.count[BASE]) == 1
            assert int(state.count[IMAGINATION_MLP]) == 4
            assert all(not np.array_equal(after[n], before[n]) for n in after if _group_of(n) == BASE)
    assert int(state.step) == 4


def test_never_trained_parameters_are_left_alone(jit_step):
    # e.g. HAMT's text layers: unfrozen in stage 2 but their inputs are detached, so torch grad is None.
    config = ThreeStageConfig(iters=4, lr=1e-3, never_trained_patterns=(r"^layers/0/",))
    opt, step = jit_step(config)
    params0 = jax.tree.map(jnp.asarray, toy_params())
    params, state = params0, opt.init(params0)
    for batch in toy_batches(4):
        params, state, _ = step(params, state, batch)
    assert int(state.count[BASE]) == 3
    assert np.array_equal(params["layers"][0]["kernel"], params0["layers"][0]["kernel"])
    assert not np.any(np.asarray(state.mu["layers"][0]["kernel"]))
    assert not np.array_equal(params["layers"][1]["kernel"], params0["layers"][1]["kernel"])


# ----------------------------------------------------------------------------------------------------
# HAMT's critic: a separate torch AdamW at its own constant lr, outside the clip of vln_bert.

HAMT_GROUPS = dict(imagination_mlp_pattern=r"^vln_bert/imagination_mlp/",
                   imagination_type_embedding_pattern=r"^vln_bert/imagination_type_embedding/",
                   base_pattern=r"^vln_bert/(?!imagination_mlp/|imagination_type_embedding/)",
                   critic_pattern=r"^critic/")


def critic_params(seed=0):
    rng = np.random.default_rng(seed)
    return {"vln_bert": toy_params(seed),
            "critic": {"kernel": rng.normal(0.0, 0.5, (H, 1)).astype(np.float32),
                       "bias": rng.normal(0.0, 0.1, (1,)).astype(np.float32)}}


def critic_loss(params, batch, np_=jnp):
    """toy_loss on vln_bert + a value regression on its (not detached) hidden state, as HAMT's A2C."""
    nav = params["vln_bert"]
    h = np_.tanh(batch["x"] @ nav["encoder"]["kernel"] + nav["encoder"]["bias"])
    value = (h @ params["critic"]["kernel"] + params["critic"]["bias"])[:, 0]
    return toy_loss(nav, batch, np_) + 0.5 * ((value - batch["y"]) ** 2).mean()


def _hamt_group_of(name):
    return CRITIC if name.startswith("critic/") else _group_of(name[len("vln_bert/"):])


def test_critic_group_has_its_own_lr_and_is_not_clipped():
    config = ThreeStageConfig(iters=8, lr=1e-3, max_grad_norm=0.5, critic_lr=2e-3, **HAMT_GROUPS)
    assert config.groups() == GROUPS + (CRITIC,) and ThreeStageConfig().groups() == GROUPS
    labels = _named_leaves(group_labels(config, critic_params()))
    assert labels["critic/kernel"] == CRITIC and labels["vln_bert/imagination_mlp/fc1/bias"] == IMAGINATION_MLP
    assert all(labels[n] == _hamt_group_of(n) for n in labels)
    for it in (1, 2, 3, 4, 5, 8):  # the critic's lr does not follow the stages
        assert effective_learning_rates(config, it)[CRITIC] == 2e-3
    assert effective_learning_rates(config, 1)[BASE] == 0.0
    assert effective_learning_rates(dataclasses.replace(config, critic_lr=None), 1)[CRITIC] == 1e-3

    # torch, as Seq2SeqCMTAgent: one AdamW over vln_bert's three groups (stages as the original) with
    # clip_grad_norm_(vln_bert, max_norm), and a second AdamW for the critic, never clipped.
    named = {n: torch.nn.Parameter(torch.tensor(a)) for n, a in _named_leaves(critic_params()).items()}
    groups = {g: [p for n, p in named.items() if _hamt_group_of(n) == g] for g in config.groups()}
    nav_opt = torch.optim.AdamW([{"params": groups[g]} for g in GROUPS], lr=config.lr)
    critic_opt = torch.optim.AdamW(groups[CRITIC], lr=2e-3)
    tree = jax.tree.unflatten(jax.tree.structure(critic_params()), list(named.values()))
    batches = toy_batches(config.iters, seed=4)
    history, norms = [], []
    for idx, batch in enumerate(batches):
        stage = stage_at(config, idx + 1)
        lr = config.lr
        lrs = {1: (10 * lr, 10 * lr, None), 2: (5 * lr, 5 * lr, 0.1 * lr), 3: (0.1 * lr,) * 3}[stage]
        for g, group_lr, pg in zip(GROUPS, lrs, nav_opt.param_groups):
            for p in groups[g]:
                p.requires_grad_(g != BASE or stage >= 2)
            if group_lr is not None:
                pg["lr"] = group_lr
        nav_opt.zero_grad()
        critic_opt.zero_grad()
        critic_loss(tree, {k: torch.tensor(v) for k, v in batch.items()}, np_=torch).backward()
        nav = [p for g in GROUPS for p in groups[g]]
        norms.append(float(torch.nn.utils.clip_grad_norm_(nav, config.max_grad_norm)))
        nav_opt.step()
        critic_opt.step()
        history.append({n: p.detach().numpy().copy() for n, p in named.items()})
    assert all(n > config.max_grad_norm for n in norms)  # every step clips vln_bert
    critic_grad_norm = float(torch.cat([p.grad.reshape(-1) for p in groups[CRITIC]]).norm())
    assert critic_grad_norm > config.max_grad_norm  # so clipping the critic would have changed it

    opt = three_stage_adamw(config)

    @jax.jit
    def step(params, state, batch):
        grads = jax.grad(critic_loss)(params, batch)
        updates, state = opt.update(grads, state, params)
        return optax.apply_updates(params, updates), state

    params = jax.tree.map(jnp.asarray, critic_params())
    state = opt.init(params)
    for i, batch in enumerate(batches):
        params, state = step(params, state, batch)
        for name, got in _named_leaves(params).items():
            np.testing.assert_allclose(np.asarray(got), history[i][name], rtol=0, atol=1e-6,
                                       err_msg=f"iteration {i + 1}, {name}")
    assert int(state.count[CRITIC]) == config.iters and int(state.count[BASE]) == config.iters - 2

    with pytest.raises(ConfigError, match="critic_lr is set but critic_pattern is None"):
        ThreeStageConfig(critic_lr=1e-5)
    with pytest.raises(ConfigError, match="critic_lr"):
        ThreeStageConfig(critic_lr=0.0, critic_pattern=r"^critic/")
    with pytest.raises(ConfigError, match="critic_pattern is not a valid regex"):
        ThreeStageConfig(critic_pattern="(")
    # the base pattern must leave the critic out: every parameter in exactly one group
    with pytest.raises(ConfigError, match=r"critic/bias \(base, critic\)"):
        group_labels(dataclasses.replace(config, base_pattern=r"^(vln_bert/(?!imagination_)|critic/)"),
                     critic_params())


# ----------------------------------------------------------------------------------------------------
# Parity with torch.optim.AdamW + requires_grad toggling + clip_grad_norm_, run as the original does.

def torch_reference(config, log_every, batches):
    params = jax.tree.map(lambda a: torch.nn.Parameter(torch.tensor(a)), toy_params())
    named = _named_leaves(params)
    groups = {g: [p for n, p in named.items() if _group_of(n) == g] for g in GROUPS}
    # Three groups, all starting at lr; torch defaults betas (0.9, 0.999), eps 1e-8, weight_decay 0.01.
    opt = torch.optim.AdamW([{"params": groups[g]} for g in GROUPS], lr=config.lr)
    lr = config.lr
    history, grads, norms, it = [], [], [], 0
    for idx in range(0, config.iters, log_every):
        if idx < config.stage1_fraction * config.iters:
            trainable, lrs = {IMAGINATION_MLP, IMAGINATION_TYPE_EMBEDDING}, (10 * lr, 10 * lr, None)
        elif idx < config.stage2_fraction * config.iters:
            trainable, lrs = set(GROUPS), (5 * lr, 5 * lr, 0.1 * lr)
        else:
            trainable, lrs = set(GROUPS), (0.1 * lr, 0.1 * lr, 0.1 * lr)
        for group, group_lr, param_group in zip(GROUPS, lrs, opt.param_groups):
            for p in groups[group]:
                p.requires_grad_(group in trainable)
            if group_lr is not None:
                param_group["lr"] = group_lr
        for _ in range(min(log_every, config.iters - idx)):
            opt.zero_grad()
            batch = {k: torch.tensor(v) for k, v in batches[it].items()}
            loss = toy_loss(params, batch, np_=torch)
            loss.backward()
            # Raw gradients before clipping; None where torch has none (frozen parameters).
            grads.append({n: (None if p.grad is None else p.grad.numpy().copy()) for n, p in named.items()})
            norms.append(float(torch.nn.utils.clip_grad_norm_(list(named.values()), config.max_grad_norm)))
            opt.step()
            history.append({n: p.detach().numpy().copy() for n, p in named.items()})
            it += 1
    state = {n: {k: (v.detach().numpy().copy() if torch.is_tensor(v) else v)
                 for k, v in opt.state[p].items()} for n, p in named.items()}
    return history, grads, norms, state


@pytest.fixture(scope="module")
def jit_update():
    def make(config):
        opt = three_stage_adamw(config)

        @jax.jit
        def update(params, state, grads):
            updates, state = opt.update(grads, state, params)
            return optax.apply_updates(params, updates), state
        return opt, update
    return make


@pytest.mark.parametrize("chunk, max_grad_norm, norm", [(None, 0.5, "flat"), (4, 40.0, "flat"), (4, 40.0, "per_leaf")])
def test_matches_torch_adamw(jit_step, jit_update, chunk, max_grad_norm, norm, monkeypatch):
    """norm: how the clip norm is compiled (three_stage.FLAT_NORM_MAX_ELEMENTS): one reduction per group
    over its leaves concatenated (small models, this toy), or one per leaf (large models)."""
    if norm == "per_leaf":
        monkeypatch.setattr(three_stage, "FLAT_NORM_MAX_ELEMENTS", 0)
    config = ThreeStageConfig(iters=12, lr=1e-3, chunk=chunk, max_grad_norm=max_grad_norm)
    batches = toy_batches(config.iters)
    ref_history, ref_grads, ref_norms, ref_state = torch_reference(config, chunk or 1, batches)
    # max norm 0.5 clips at every step; 40 clips at some steps (norm ~51 at iteration 8) and not others.
    clipped = [n > max_grad_norm for n in ref_norms]
    assert all(clipped) if max_grad_norm < 1 else (any(clipped) and not all(clipped))
    treedef = jax.tree.structure(toy_params())
    stage1 = stage_boundaries(config)[0]

    # 1. The optimizer alone: driven by torch's own raw gradients; where torch has none (the frozen
    #    base in stage 1) it gets NaN, which must not reach the update, the clip norm or the moments.
    opt, update = jit_update(config)
    params = jax.tree.map(jnp.asarray, toy_params())
    state = opt.init(params)
    max_diff = 0.0
    for i, step_grads in enumerate(ref_grads):
        assert all((g is None) == (i < stage1 and _group_of(n) == BASE) for n, g in step_grads.items())
        flat = [np.full(p.shape, np.nan, np.float32) if step_grads[n] is None else step_grads[n]
                for n, p in _named_leaves(params).items()]
        params, state = update(params, state, jax.tree.unflatten(treedef, flat))
        for name, got in _named_leaves(params).items():
            np.testing.assert_allclose(np.asarray(got), ref_history[i][name], rtol=0, atol=1e-6,
                                       err_msg=f"iteration {i + 1}, {name}")
            max_diff = max(max_diff, float(np.max(np.abs(np.asarray(got) - ref_history[i][name]))))
    mu, nu = _named_leaves(state.mu), _named_leaves(state.nu)
    for name, torch_state in ref_state.items():
        group = _group_of(name)
        assert int(torch_state["step"]) == int(state.count[group]), name
        assert int(state.count[group]) == (config.iters if group != BASE else config.iters - stage1)
        np.testing.assert_allclose(np.asarray(mu[name]), torch_state["exp_avg"], rtol=0, atol=1e-6,
                                   err_msg=name)
        np.testing.assert_allclose(np.asarray(nu[name]), torch_state["exp_avg_sq"], rtol=0, atol=1e-6,
                                   err_msg=name)
    assert max_diff < 1e-6
    # The stage comes from the step in the state: one compilation serves all three stages.
    assert update._cache_size() == 1

    # 2. End to end with JAX's own gradients of the same loss: the parameter trajectory agrees too.
    opt, step = jit_step(config)
    params = jax.tree.map(jnp.asarray, toy_params())
    state = opt.init(params)
    for i, batch in enumerate(batches):
        params, state, _ = step(params, state, batch)
        for name, got in _named_leaves(params).items():
            np.testing.assert_allclose(np.asarray(got), ref_history[i][name], rtol=0, atol=1e-6,
                                       err_msg=f"end to end, iteration {i + 1}, {name}")


def test_weight_decay_bit_identical_to_torch_at_paper_rates(jit_update):
    # Zero gradients isolate the decoupled decay p *= 1 - lr * wd. At the paper's rates the float32
    # factor matters: at lr 1e-6 it rounds to 1.0, so torch (and this) leave the parameter unchanged.
    config = ThreeStageConfig(iters=3, lr=1e-5, stage1_fraction=1 / 3, stage2_fraction=2 / 3)
    opt, update = jit_update(config)
    params = jax.tree.map(jnp.asarray, toy_params())
    state = opt.init(params)
    zeros = jax.tree.map(jnp.zeros_like, params)
    torch_params = {n: torch.nn.Parameter(torch.tensor(np.asarray(a))) for n, a in _named_leaves(params).items()}
    for iteration in (1, 2, 3):
        lrs = effective_learning_rates(config, iteration)
        params, state = update(params, state, zeros)
        for name, tp in torch_params.items():
            lr = lrs[_group_of(name)]
            if lr == 0.0:  # frozen: torch has no gradient and skips the parameter
                continue
            opt_t = torch.optim.AdamW([tp], lr=lr)  # a fresh state: zero moments give a zero Adam step
            tp.grad = torch.zeros_like(tp)
            opt_t.step()
        for name, got in _named_leaves(params).items():
            assert np.asarray(got).tobytes() == torch_params[name].detach().numpy().tobytes(), (iteration, name)
    # 1e-4 and 5e-5 decay the new parts; 1e-6 (base in stage 2, all in stage 3) changes nothing.
    base0 = _named_leaves(jax.tree.map(jnp.asarray, toy_params()))
    after = _named_leaves(params)
    assert all(np.array_equal(after[n], base0[n]) for n in after if _group_of(n) == BASE)
    assert all(not np.array_equal(after[n], base0[n]) for n in after if _group_of(n) != BASE)


# ----------------------------------------------------------------------------------------------------
# Same results under jit, jit with a sharded batch (and a sharded parameter), shard_map + pmean, pmap.

N_DEV = 4
PAR_CONFIG = ThreeStageConfig(iters=8, lr=1e-3, max_grad_norm=1.0)  # stages: 1-2, 3-4, 5-8


def _run(step, params, state, batches, place_batch=lambda b: b):
    """Runs every iteration; returns (params, state, losses, (params, state) at the end of stage 1)."""
    losses, snapshot = [], None
    for i, batch in enumerate(batches):
        params, state, loss = step(params, state, place_batch(batch))
        losses.append(float(np.asarray(loss).reshape(-1)[0]))
        if i + 1 == stage_boundaries(PAR_CONFIG)[0]:
            snapshot = jax.tree.map(np.asarray, (params, state))
    return params, state, losses, snapshot


@pytest.fixture(scope="module")
def parallel_runs():
    if jax.device_count() < N_DEV:
        pytest.skip(f"needs {N_DEV} devices (tests/conftest.py forces 4 host CPU devices)")
    opt = three_stage_adamw(PAR_CONFIG)
    batches = toy_batches(PAR_CONFIG.iters, seed=7)
    params0 = jax.tree.map(jnp.asarray, toy_params(seed=3))
    runs = {}

    def step(params, state, batch):
        loss, grads = jax.value_and_grad(toy_loss)(params, batch)
        updates, state = opt.update(grads, state, params)
        return optax.apply_updates(params, updates), state, loss

    def step_pmean(params, state, batch):
        loss, grads = jax.value_and_grad(toy_loss)(params, batch)
        grads, loss = jax.lax.pmean((grads, loss), "data")
        updates, state = opt.update(grads, state, params)
        return optax.apply_updates(params, updates), state, loss

    # (a) plain jit on one device
    runs["jit"] = _run(jax.jit(step), params0, opt.init(params0), batches)

    # (b) jit over a mesh: batch sharded on 'data', params replicated except one sharded kernel.
    mesh = jax.make_mesh((N_DEV,), ("data",), axis_types=(AxisType.Auto,))
    replicated = NamedSharding(mesh, P())
    param_sharding = jax.tree.map(lambda _: replicated, params0)
    param_sharding["layers"][0]["kernel"] = NamedSharding(mesh, P(None, "data"))
    params_b = jax.device_put(params0, param_sharding)
    state_b = opt.init(params_b)  # eagerly: the moments take each parameter's sharding
    runs["sharded_init_mu_sharding"] = state_b.mu["layers"][0]["kernel"].sharding
    runs["sharded"] = _run(jax.jit(step), params_b, state_b, batches,
                           lambda b: jax.device_put(b, NamedSharding(mesh, P("data"))))
    runs["sharded_final_shardings"] = (runs["sharded"][0]["layers"][0]["kernel"].sharding,
                                       runs["sharded"][1].mu["layers"][0]["kernel"].sharding,
                                       runs["sharded"][1].nu["layers"][0]["kernel"].sharding)

    # (c) shard_map, each device its slice of the batch, gradients averaged with pmean.
    smap = jax.jit(jax.shard_map(step_pmean, mesh=mesh, in_specs=(P(), P(), P("data")),
                                 out_specs=(P(), P(), P())))  # default check_vma=True
    runs["shard_map"] = _run(smap, params0, opt.init(params0), batches,
                             lambda b: jax.device_put(b, NamedSharding(mesh, P("data"))))

    # (d) pmap over a leading device axis (params and state replicated along it).
    def stack(tree):
        return jax.tree.map(lambda a: jnp.broadcast_to(a, (N_DEV,) + a.shape), tree)

    pstep = jax.pmap(step_pmean, axis_name="data")
    p_params, p_state, p_losses, p_snapshot = _run(
        pstep, stack(params0), stack(opt.init(params0)), batches,
        lambda b: jax.tree.map(lambda a: a.reshape((N_DEV, -1) + a.shape[1:]), b))
    for tree in (p_params, p_state):  # every replica must agree exactly
        for leaf in jax.tree.leaves(tree):
            leaf = np.asarray(leaf)
            assert all(np.array_equal(leaf[0], leaf[d]) for d in range(1, N_DEV))
    first = functools.partial(jax.tree.map, lambda a: a[0])
    runs["pmap"] = (first(p_params), first(p_state), p_losses, first(p_snapshot))
    runs["params0"] = params0
    return runs


@pytest.mark.parametrize("mode", ["sharded", "shard_map", "pmap"])
def test_parallel_modes_match_jit(parallel_runs, mode):
    ref_params, ref_state, ref_losses, _ = parallel_runs["jit"]
    params, state, losses, _ = parallel_runs[mode]
    # Not bit-identical: a batch split over devices sums the loss mean in another order (float32 ulps).
    np.testing.assert_allclose(losses, ref_losses, rtol=1e-6, atol=0)
    for (name, want), got in zip(_named_leaves(ref_params).items(), jax.tree.leaves(params)):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=0, atol=1e-6, err_msg=name)
    for moments in ("mu", "nu"):
        for (name, want), got in zip(_named_leaves(getattr(ref_state, moments)).items(),
                                     jax.tree.leaves(getattr(state, moments))):
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=0, atol=1e-7,
                                       err_msg=f"{moments} {name}")
    assert int(state.step) == PAR_CONFIG.iters
    assert {g: int(c) for g, c in state.count.items()} == {IMAGINATION_MLP: 8, IMAGINATION_TYPE_EMBEDDING: 8,
                                                           BASE: 6}


def test_sharded_state_follows_parameter_sharding(parallel_runs):
    for sharding in (parallel_runs["sharded_init_mu_sharding"], *parallel_runs["sharded_final_shardings"]):
        assert isinstance(sharding, NamedSharding) and sharding.spec == P(None, "data"), sharding


@pytest.mark.parametrize("mode", ["jit", "sharded", "shard_map", "pmap"])
def test_parallel_modes_keep_base_frozen_in_stage1(parallel_runs, mode):
    params, state = parallel_runs[mode][3]
    before = _named_leaves(jax.tree.map(np.asarray, parallel_runs["params0"]))
    after, mu, nu = _named_leaves(params), _named_leaves(state.mu), _named_leaves(state.nu)
    for name in after:
        if _group_of(name) == BASE:
            assert after[name].tobytes() == before[name].tobytes(), name
            assert not np.any(mu[name]) and not np.any(nu[name]), name
        else:
            assert not np.array_equal(after[name], before[name]), name
    assert int(state.count[BASE]) == 0 and int(state.count[IMAGINATION_MLP]) == stage_boundaries(PAR_CONFIG)[0]


def test_vmap_over_sweep_axis_matches_separate_runs(jit_step):
    # Sweeps train several seeds at once with vmap over a leading axis; the step count is per member.
    config = ThreeStageConfig(iters=4, lr=1e-3, max_grad_norm=1.0)
    opt, step = jit_step(config)
    members = [jax.tree.map(jnp.asarray, toy_params(seed=s)) for s in (11, 12)]
    batches = toy_batches(config.iters, seed=5)
    separate = []
    for params in members:
        state = opt.init(params)
        for batch in batches:
            params, state, _ = step(params, state, batch)
        separate.append((params, state))

    def member_step(params, state, batch):
        loss, grads = jax.value_and_grad(toy_loss)(params, batch)
        updates, state = opt.update(grads, state, params)
        return optax.apply_updates(params, updates), state

    vstep = jax.jit(jax.vmap(member_step, in_axes=(0, 0, None)))
    params = jax.tree.map(lambda *a: jnp.stack(a), *members)
    state = jax.vmap(opt.init)(params)
    for batch in batches:
        params, state = vstep(params, state, batch)
    for i, (want_params, want_state) in enumerate(separate):
        for got, want in zip(jax.tree.leaves((params, state)), jax.tree.leaves((want_params, want_state))):
            np.testing.assert_allclose(np.asarray(got)[i], np.asarray(want), rtol=0, atol=1e-6)
    assert [int(c) for c in state.count[BASE]] == [3, 3]  # stage 1 is iteration 1 of 4
