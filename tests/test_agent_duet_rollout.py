"""The compiled DUET-Imagine rollout against the duet_tiny fixture's R2R `teacher` and `argmax` runs.

Everything here is produced by `imaginejax.agents.duet_agent.rollout` from the fixture's episodes, its
checkpoint and a view-feature table rebuilt from the recorded observations (the fixture's view features
are seeded noise, so each viewpoint's (36, D) table is recovered through the environment's slot -> view
map); no recorded intermediate array is fed in. Checked: teacher targets exactly, per-step CE, IL /
contrastive / total losses to 1e-4, the decision logits of every step (and their -inf pattern), the
trajectories (segment lists, incl. the stop-time jump) exactly, the env actions per step. The sampled
rollout is checked against a float64 host implementation of the `spl` expert and the graph, and the
DAgger loss for finite, non-zero gradients. The REVERIE `teacher` run (objects in the panorama,
object-grounding loss, pred_objid) is reproduced the same way, with the objects rebuilt too. The checks
that compare two programs of one model (a speed option of ``CompileConfig`` changes nothing), the DAgger
loss and force_max_steps run a one-layer random-weight model (the `small` fixture) on the same world and batch:
what they check does not depend on the trained weights, and their compile time grows with the layers.
"""
import dataclasses
import json
import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imaginejax.checkpoints_convert.duet import import_duet_checkpoint
from imaginejax.testing.duet_fixture import fixture_start_heading
from fixture_worlds import duet_tiny_episodes, rebuild_view_table
from cheap_compile import SMALL_JIT
from numpy_params import duet_params
from imaginejax.agents import batching as BT
from imaginejax.data import segmentation as SEG
from imaginejax.agents import duet_agent as A
from imaginejax.data.r2r import Episode
from imaginejax.env import environment as E
from imaginejax.env.graphs import load_graphs, neighbour_candidate, view_elevation, view_heading
from imaginejax.errors import ConfigError, DataError
from imaginejax.models import duet

TOL = 1e-4
SCANS = ["8194nk5LbLH", "zsNo4HB9uLZ"]
# batch of 4 for the fixture's 3 episodes: one padded item rides along and must change nothing
BUCKETS = BT.BucketConfig(batch_size=4, text_lengths=(24, 32), imagination_counts=(4,), max_path_len=8)
# the GraphMap can hold every node a 15-step rollout can see in these scans (53: all of zsNo4HB9uLZ)
N_MAX = 53
# the fixture's mock simulator kept the continuous start heading (config.json "start_heading")
START = fixture_start_heading(pathlib.Path(__file__).resolve().parent / "data" / "reference" / "duet_tiny")
AGENT = A.AgentConfig(n_max=N_MAX, start_heading=START)
# how this module's rollouts are compiled: view buckets below the fixture world's longest panorama (38
# views), so the panorama / fine-encoder switch is exercised by every replay of this module
FAST = A.CompileConfig(view_buckets=(36, 37))


@pytest.fixture(scope="module")
def fx(data_dir):
    ref = data_dir / "reference" / "duet_tiny"
    episodes = json.loads((ref / "episodes.json").read_text())["r2r"]
    z = dict(np.load(ref / "inputs_outputs.npz"))
    params, _, cfg = import_duet_checkpoint(ref / "state_dict.pt", num_heads=4)
    graphs = load_graphs(data_dir / "connectivity", SCANS)
    world = E.build_world(graphs, candidate_order="viewpoint_id")  # the fixture's env sorted candidates
    items = episodes["items"]
    table = rebuild_view_table(world, items, episodes["runs"], z, cfg.image_feat_size)
    feats = z["teacher.01.imagine.in.imagine_feats"]
    eps, imags, nps = duet_tiny_episodes(items, feats)
    batch, meta = BT.make_batch(eps, world, BUCKETS, imaginations=imags, noun_phrase_segs=nps,
                                imagination_dim=cfg.imagination_feat_size)
    assert A.safe_n_max(world, AGENT.max_action_len) == N_MAX
    # on a subset of the scans: the bound of those scans only (benchmarks/duet_speed.py sizes its maps so)
    per_scan = [A.safe_n_max(world, AGENT.max_action_len, scans=[s]) for s in SCANS]
    assert per_scan[1] == N_MAX == len(world.graphs[SCANS[1]])      # all of zsNo4HB9uLZ
    assert 2 <= per_scan[0] <= len(world.graphs[SCANS[0]])
    with pytest.raises(ConfigError, match="not in the world"):
        A.safe_n_max(world, 1, scans=["no_such_scan"])
    env = A.make_env(world, table, cfg)
    return dict(episodes=episodes, z=z, params=params, cfg=cfg, graphs=graphs, world=world, env=env,
                batch=batch, meta=meta, eps=eps, imags=imags, nps=nps)


def _run(fx, mode, batch=None, rng=None, train=False, train_ml=1.0, agent=AGENT, compiled=FAST):
    out = A.jit_rollout(fx["params"], fx["batch"] if batch is None else batch, rng, env=fx["env"],
                        model_config=fx["cfg"], agent_config=agent, mode=mode, train=train, train_ml=train_ml,
                        compile_config=compiled)
    return jax.tree.map(np.asarray, out)


# The small model's programs and the plain reference programs are compiled with tests/cheap_compile.py's
# SMALL_JIT (LLVM optimization off: the same HLO, less optimized machine code). Those tests compare two
# programs built the same way, or check exact properties (moves, flags, targets), so every tolerance keeps
# its meaning; the fixture replays (parity with the original code) keep the default compilation.


# one jitted function for the SMALL_JIT rollouts, so that the same program is compiled once: the mode
# static (each compiles its own mode's code only) ...
_small_jit_rollout = jax.jit(A.rollout, static_argnames=("model_config", "agent_config", "compile_config", "mode",
                                                         "train", "train_ml"), **SMALL_JIT)
# ... or a value (jit_rollout's program: one compilation for the modes)
_small_jit_modes = jax.jit(A._rollout, static_argnames=("model_config", "agent_config", "compile_config", "train",
                                                        "plan"), **SMALL_JIT)


def _small_rollout(fx, small, mode, compiled, agent=AGENT, rng=None, train=False, train_ml=1.0, batch=None):
    """A rollout of the ``small`` model (or any {params, cfg}) on the fixture's batch (compiled with
    SMALL_JIT), as numpy."""
    out = _small_jit_rollout(small["params"], fx["batch"] if batch is None else batch, rng, env=fx["env"],
                             model_config=small["cfg"], agent_config=agent, mode=mode, train=train,
                             train_ml=train_ml, compile_config=compiled)
    return jax.tree.map(np.asarray, out)


def _plain_checkpoint(fx, mode):
    """The checkpoint's PLAIN rollout (no dropout) as jit_rollout runs it, compiled with SMALL_JIT: the
    reference that the fixture replays' speed options (default compilation) are compared with; the
    modes share the compilation."""
    A._check_static(fx["cfg"], AGENT, mode, PLAIN)
    out = _small_jit_modes(fx["params"], fx["batch"], jax.random.PRNGKey(0), np.int32(A.MODES.index(mode)),
                           np.float32(1.0), env=fx["env"], model_config=fx["cfg"], agent_config=AGENT,
                           compile_config=PLAIN, train=False, plan=None)
    return jax.tree.map(np.asarray, out)


@pytest.fixture(scope="module")
def small(fx):
    """A one-layer (1 language / 1 panorama / 1 cross-modal layer) random-weight model with the
    fixture's feature sizes and dropout rates, for the tests that compare two programs of the same
    model (a speed option changes nothing) or check properties that do not depend on the trained
    weights: compile time grows with the model's layers, and those checks do not need the recorded
    outputs. The fixture-weight replays stay on the checkpoint. The weights are drawn with numpy at
    init_duet's shapes and inits (jax.random would compile one program per tensor shape)."""
    cfg = dataclasses.replace(fx["cfg"], num_l_layers=1, num_x_layers=1, num_pano_layers=1)
    assert cfg.hidden_dropout_prob > 0 and cfg.attention_probs_dropout_prob > 0
    return dict(cfg=cfg, params=duet_params(cfg, 11))


@pytest.fixture(scope="module")
def teacher(fx):
    return _run(fx, "teacher")


@pytest.fixture(scope="module")
def argmax(fx):
    return _run(fx, "argmax")


def _check_logits(fx, run, out):
    rec, z = fx["episodes"]["runs"][run], fx["z"]
    navs = [c for c in rec["calls"] if c["mode"] == "navigation"]
    worst = 0.0
    for t, call in enumerate(navs):
        ref = z[call["prefix"] + ".out.fused_logits"]
        n = ref.shape[1]
        act = np.array(rec["active_per_step"][t])
        np.testing.assert_array_equal(out.active[t, :3], act)
        mine = out.logits[t, :3, :n][act]
        want = ref[act]
        np.testing.assert_array_equal(np.isfinite(mine), np.isfinite(want), err_msg=f"{call['prefix']} -inf pattern")
        assert not np.isfinite(out.logits[t, :3, n:][act]).any()  # beyond the recorded width: padding
        fin = np.isfinite(want)
        worst = max(worst, float(np.abs(mine[fin] - want[fin]).max()))
    assert worst <= TOL, worst
    # after the recorded steps every item has ended
    assert not out.active[len(navs):].any()
    return worst


@pytest.mark.slow  # one compilation of the whole rollout (~25 s on 2 shared cores)
def test_teacher_run_targets_losses_and_trajectories(fx, teacher):
    rec, z = fx["episodes"]["runs"]["teacher"], fx["z"]
    navs = [c for c in rec["calls"] if c["mode"] == "navigation"]
    worst_logit = _check_logits(fx, "teacher", teacher)
    worst_ce = 0.0
    for t, call in enumerate(navs):
        np.testing.assert_array_equal(teacher.targets[t, :3], z[call["prefix"] + ".derived.nav_targets"])
        worst_ce = max(worst_ce, abs(float(teacher.ce[t]) - float(z[call["prefix"] + ".derived.nav_ce_sum"])))
    assert worst_ce <= TOL, worst_ce
    assert (teacher.targets[len(navs):] == A.IGNORE_ID).all() and (teacher.targets[:, 3] == A.IGNORE_ID).all()
    assert (teacher.ce[len(navs):] == 0).all()
    logs = rec["logs"]
    assert abs(float(teacher.il_loss) - logs["IL_loss"][0]) <= TOL
    assert abs(float(teacher.contrastive_loss) - logs["contrastive_loss"][0]) <= TOL
    assert abs(float(teacher.loss) - rec["total_loss"]) <= TOL
    assert A.trajectories(teacher, fx["world"], fx["meta"]) == [r["path"] for r in rec["trajectories"]]
    _check_env_actions(fx, "teacher", teacher)
    print(f"\nteacher: max |logit diff| {worst_logit:.2e}, max |CE diff| {worst_ce:.2e}, "
          f"loss {float(teacher.loss):.6f} vs {rec['total_loss']:.6f}")


def _check_env_actions(fx, run, out):
    """The viewpoint the env moved to at each step (None: stop / ended) is the recorded one."""
    rec, world, meta = fx["episodes"]["runs"][run], fx["world"], fx["meta"]
    for t, row in enumerate(rec["env_actions_per_step"]):
        for b, want in enumerate(row):
            seg = [int(i) for i in out.move_ids[t, b] if i >= 0]
            got = world.viewpoint(world.scan_index[meta.scans[b]], seg[-1]) if seg else None
            assert got == want, (run, t, b)


@pytest.mark.slow
def test_argmax_run_trajectories_exactly(fx, argmax):
    rec = fx["episodes"]["runs"]["argmax"]
    worst = _check_logits(fx, "argmax", argmax)
    assert A.trajectories(argmax, fx["world"], fx["meta"]) == [r["path"] for r in rec["trajectories"]]
    _check_env_actions(fx, "argmax", argmax)
    preds = A.predictions(argmax, fx["world"], fx["meta"])
    assert [p["instr_id"] for p in preds] == list(fx["meta"].instr_ids)
    assert [p["trajectory"] for p in preds] == [r["path"] for r in rec["trajectories"]]
    # the padded 4th item never acts
    assert not argmax.active[:, 3].any() and (argmax.move_ids[:, 3] == -1).all() and (argmax.jump_ids[:, 3] == -1).all()
    print(f"\nargmax: max |logit diff| {worst:.2e}")


@pytest.mark.slow
def test_same_bucket_reuses_the_compilation_and_items_are_independent(fx, teacher, argmax):
    """The modes share one compilation; another batch of the same bucket (the items in reverse order)
    runs without recompiling and gives each item the same trajectory as before (no leakage between
    batch items)."""
    eps = fx["eps"][::-1]
    batch, meta = BT.make_batch(eps, fx["world"], BUCKETS, imaginations=fx["imags"], noun_phrase_segs=fx["nps"],
                                imagination_dim=fx["cfg"].imagination_feat_size)
    before = A._rollout_jit._cache_size()
    out = _run(fx, "argmax", batch=batch)
    assert A._rollout_jit._cache_size() == before
    want = A.trajectories(argmax, fx["world"], fx["meta"])[::-1]
    assert A.trajectories(out, fx["world"], meta) == want


# ------------------------------------------------------------------ speed options change nothing

PLAIN = A.CompileConfig(map_buckets=(), view_buckets=(), early_exit=False)  # full widths, every step run
FULL = N_MAX + 1   # GraphMap entries: [stop] + the n_max node slots


def test_gmap_widths():
    assert FAST.gmap_widths(FULL) == (16, 24, 40, 54)
    assert FAST.gmap_widths(FULL, train=True) == (54,)  # automatic buckets are off in training rollouts
    assert A.CompileConfig(map_buckets=(16,)).gmap_widths(FULL, train=True) == (16, 54)
    # a step's cap (map_width_cap / the teacher plan): the widths below it, then the cap
    assert FAST.gmap_widths(FULL, cap=30) == (16, 24, 30) and FAST.gmap_widths(FULL, train=True, cap=20) == (20,)
    assert PLAIN.gmap_widths(FULL) == (54,)
    # panorama widths: automatic (38, P) without dropout, P in training; explicit everywhere
    assert A.CompileConfig().view_widths(41) == (38, 41) and A.CompileConfig().view_widths(41, train=True) == (41,)
    assert A.CompileConfig().view_widths(38) == (38,) and FAST.view_widths(38, train=True) == (36, 37, 38)
    assert PLAIN.view_widths(38) == (38,)
    with pytest.raises(ConfigError, match="view_buckets"):
        A.CompileConfig(view_buckets=(37, 37))
    # the ended-step skip: automatic = only without dropout; explicit values apply everywhere
    assert FAST.skips_ended_steps() and not FAST.skips_ended_steps(train=True)
    assert A.CompileConfig(early_exit=True).skips_ended_steps(train=True)
    assert not PLAIN.skips_ended_steps() and not PLAIN.skips_ended_steps(train=True)
    assert A.CompileConfig().gmap_widths(16) == (16,)   # n_max 15
    assert A.CompileConfig(map_buckets=[8, 20, 64]).gmap_widths(41) == (8, 20, 41)
    with pytest.raises(ConfigError, match="map_buckets"):
        A.CompileConfig(map_buckets=(24, 16))


def test_compile_config_is_apart_from_the_agent_and_static():
    """What the agent computes (AgentConfig) and how its rollouts compile (CompileConfig) share no option;
    a CompileConfig is hashable (a static jit argument: lists become tuples) and refused where it does not
    fit the agent (a teacher plan longer than its steps) or is not one."""
    agent_fields = {f.name for f in dataclasses.fields(A.AgentConfig)}
    compile_fields = {f.name for f in dataclasses.fields(A.CompileConfig)}
    assert compile_fields == {"map_buckets", "view_buckets", "early_exit", "unroll_steps", "force_max_steps",
                              "bucket_remat", "teacher_map_widths", "step_remat"}
    assert not agent_fields & compile_fields
    c = A.CompileConfig(map_buckets=[8, 20], teacher_map_widths=[3, 5])
    assert hash(c) == hash(A.CompileConfig(map_buckets=(8, 20), teacher_map_widths=(3, 5)))
    cfg = duet.DuetConfig.tiny()
    A._check_static(cfg, A.AgentConfig(max_action_len=2), "teacher", A.CompileConfig(teacher_map_widths=(3, 5)))
    with pytest.raises(ConfigError, match="teacher_map_widths must be 1 to max_action_len=1"):
        A._check_static(cfg, A.AgentConfig(max_action_len=1), "teacher", c)
    with pytest.raises(ConfigError, match="teacher_map_widths"):
        A.CompileConfig(teacher_map_widths=(1,))
    with pytest.raises(ConfigError, match="compile_config must be a CompileConfig"):
        A._check_static(cfg, AGENT, "argmax", AGENT)


def test_unrolled_steps_are_chosen_by_backend_in_one_place(monkeypatch):
    """CompileConfig.unroll_steps None (the default and the paper experiments'): the training rollouts'
    step loop unrolled on an accelerator, rolled on a CPU; True / False force it; never without a gradient.
    step_remat None: a rolled training loop's steps rematerialized on a CPU for the real-width models."""
    import jax as jax_module

    assert A.CompileConfig().unroll_steps is None
    for backend, unrolled in (("cpu", False), ("gpu", True), ("tpu", True)):
        monkeypatch.setattr(jax_module, "default_backend", lambda b=backend: b)
        auto = A.CompileConfig()
        assert auto.unrolls_steps(train=True) is unrolled and auto.unrolls_steps(train=False) is False, backend
        assert A.CompileConfig(unroll_steps=True).unrolls_steps(train=True) is True
        assert A.CompileConfig(unroll_steps=False).unrolls_steps(train=True) is False
        assert A.CompileConfig(unroll_steps=True).unrolls_steps(train=False) is False
        # rolled training loops remat their bucket branches (remats_buckets follows the choice), and on a
        # CPU the steps of the real-width models (remats_steps)
        assert auto.remats_buckets(train=True) is (not unrolled)
        wide, tiny = duet.DuetConfig(), duet.DuetConfig.tiny()
        assert auto.remats_steps(True, wide) is (backend == "cpu") and not auto.remats_steps(True, tiny)
        assert not auto.remats_steps(False, wide)
        assert A.CompileConfig(step_remat=True).remats_steps(True, tiny) is (not unrolled)
        assert not A.CompileConfig(step_remat=False).remats_steps(True, wide)


def test_batch_wide_branch_values_stay_unbatched_under_vmap():
    x = jnp.array([[1, 5, 2], [7, 0, 3]], jnp.int32)
    # every vmapped member sees the max / any over all members
    np.testing.assert_array_equal(jax.vmap(A._across_batch_max)(x), [7, 7])
    np.testing.assert_array_equal(jax.vmap(lambda r: A.across_batch_any(r > 6))(x), [True, True])
    assert int(A._across_batch_max(x[0])) == 5

    def branchy(r):
        return jax.lax.switch(jnp.minimum(A._across_batch_max(r), 1), [lambda v: v + 1, lambda v: v * 2], r)

    # so a switch on it stays a real branch under vmap (a batched index would become a select of both)
    jaxpr = str(jax.make_jaxpr(jax.vmap(branchy))(x))
    assert "cond[" in jaxpr and "select_n" not in jaxpr
    np.testing.assert_array_equal(jax.vmap(branchy)(x), x * 2)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["teacher", "argmax"])
def test_map_buckets_and_early_exit_change_nothing(fx, teacher, argmax, mode):
    """The bucketed coarse encoder + skipped ended steps give the full-width, every-step rollout's
    results: same decisions and moves, logits equal on active steps, documented fill on skipped ones."""
    fast = teacher if mode == "teacher" else argmax
    # the reference program (not a fixture replay) compiled with SMALL_JIT: both modes share it
    plain = _plain_checkpoint(fx, mode)
    np.testing.assert_array_equal(fast.active, plain.active)
    for k in ("actions", "targets", "move_ids", "jump_ids", "final_node", "stop_node"):
        np.testing.assert_array_equal(getattr(fast, k), getattr(plain, k), err_msg=k)
    live = fast.active.any(1)
    assert (~live).any()  # the fixture's episodes end before the 15-step cap: steps were skipped
    a = fast.active[live]
    np.testing.assert_array_equal(np.isfinite(fast.logits[live][a]), np.isfinite(plain.logits[live][a]))
    fin = np.isfinite(plain.logits[live][a])
    assert np.abs(fast.logits[live][a][fin] - plain.logits[live][a][fin]).max() <= 1e-5
    assert np.isneginf(fast.logits[~live]).all() and (fast.targets[~live] == A.IGNORE_ID).all()
    assert (fast.move_ids[~live] == -1).all() and (fast.ce[~live] == 0).all()
    assert abs(float(fast.loss) - float(plain.loss)) <= 1e-5


def _assert_same_gradients(grads, ref, tol=1e-5):
    """Two gradient pytrees: the same structure, every leaf within ``tol``, and not all zero."""
    assert jax.tree.structure(grads) == jax.tree.structure(ref)
    worst = max(float(np.abs(np.asarray(a) - np.asarray(b)).max()) for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(ref)))
    assert worst <= tol, worst
    assert sum(float(np.square(np.asarray(g)).sum()) for g in jax.tree.leaves(grads)) > 0


def _train_teacher(fx, small, compiled):
    """A training teacher rollout (dropout on, PRNGKey(3)) of the ``small`` model compiled as ``compiled``
    and its gradient: ((loss, output), grads)."""
    def loss(p):
        out = A.rollout(p, fx["batch"], jax.random.PRNGKey(3), env=fx["env"], model_config=small["cfg"],
                        agent_config=AGENT, mode="teacher", train=True, train_ml=1.0, compile_config=compiled)
        return out.loss, out
    return jax.jit(jax.value_and_grad(loss, has_aux=True), **SMALL_JIT)(small["params"])


@pytest.fixture(scope="module")
def plain_train_teacher(fx, small):
    """The reference of the training speed options: the full-width, every-step program's teacher
    rollout (the ``small`` model; teacher forcing walks the ground truth whatever the weights, so the
    maps, steps and widths are those of the checkpoint's run)."""
    assert small["cfg"].hidden_dropout_prob > 0 and AGENT.feat_dropout > 0
    return _train_teacher(fx, small, PLAIN)


@pytest.mark.slow
def test_map_buckets_gradients_match_the_full_width(fx, small, plain_train_teacher):
    """Backward through lax.switch (remat'd branches, as in rolled training loops) / lax.cond: the
    gradients of a training rollout's teacher loss (train=True, dropout on: keyed_bits draws the same
    masks at a cropped width) are the full-width every-step program's (the ``small`` model)."""
    # one map bucket below the full width: a two-branch switch (the maps never outgrow 16, so wider
    # buckets would only add branches that are compiled and never run)
    fast = dataclasses.replace(FAST, map_buckets=(16,), early_exit=True)
    assert fast.gmap_widths(FULL, train=True) == (16, FULL) and fast.skips_ended_steps(train=True)
    assert fast.remats_buckets(train=True) and not fast.remats_buckets(train=False)
    (l_fast, _), g_fast = _train_teacher(fx, small, fast)
    (l_plain, out_plain), g_plain = plain_train_teacher
    # the mechanisms are exercised: the maps fit the narrowest bucket (16 < the full 54), and steps
    # after every episode ended are skipped by the cond
    used = 1 + (np.asarray(out_plain.gmap_vp_ids) >= 0).sum(-1)
    assert used.max() < fast.gmap_widths(FULL, train=True)[0] < N_MAX + 1
    assert (~np.asarray(out_plain.active).any(1)).any()
    assert abs(float(l_fast) - float(l_plain)) <= 1e-5
    _assert_same_gradients(g_fast, g_plain)


@pytest.mark.slow
def test_rematerialized_steps_change_nothing(fx, small, plain_train_teacher):
    """CompileConfig.step_remat: the rolled training loop's step as a jax.checkpoint (the backward
    recomputes each step's forward from its carry; keyed_bits draws the same dropout masks again) gives
    the plain rolled loop's loss, outputs and gradients (the ``small`` model)."""
    remat = dataclasses.replace(PLAIN, unroll_steps=False, step_remat=True)
    assert remat.remats_steps(train=True) and not remat.remats_steps(train=False)
    assert not dataclasses.replace(remat, unroll_steps=True).remats_steps(train=True)   # rolled loops only
    (l_m, out_m), g_m = _train_teacher(fx, small, remat)
    (l_p, out_p), g_p = plain_train_teacher
    assert abs(float(l_m) - float(l_p)) <= 1e-5
    for k in ("active", "actions", "targets", "move_ids", "gmap_vp_ids"):
        np.testing.assert_array_equal(getattr(out_m, k), getattr(out_p, k), err_msg=k)
    _assert_same_gradients(g_m, g_p)


@pytest.mark.slow
def test_teacher_plan_changes_nothing(fx, small, plain_train_teacher):
    """CompileConfig.teacher_map_widths (the teacher plan) with the unrolled loop, as the paper experiments
    train: only the steps the longest ground-truth path needs, each coarse encoder on the planned
    width, give the full-width every-step program's loss, outputs (padded like skipped steps) and
    gradients; the plan is exactly the widest map of each step; a plan too narrow or too short is
    flagged per episode and refused by check_output. On the ``small`` model: teacher forcing (and so
    the plan, the maps and the flags) does not depend on the weights."""
    (l_r, out_r), g_r = plain_train_teacher
    plan = A.teacher_map_widths(fx["world"], fx["eps"], AGENT.max_action_len)
    lengths = np.array([len(e.path) for e in fx["eps"]])
    assert len(plan) == lengths.max() < AGENT.max_action_len
    # exactly the widest map of each step among the episodes still going ([stop] + used nodes)
    used = 1 + (np.asarray(out_r.gmap_vp_ids) >= 0).sum(-1)
    active = np.asarray(out_r.active)
    assert plan == tuple(int(used[t][active[t]].max()) for t in range(len(plan)))
    assert plan[-1] < N_MAX + 1   # narrower than the full map: the crop is exercised
    lost = dataclasses.replace(fx["eps"][1], path=fx["eps"][1].path + ("no_such_viewpoint",))
    with pytest.raises(DataError, match=f"episode '{lost.instr_id}'.*no_such_viewpoint"):
        A.teacher_map_widths(fx["world"], [fx["eps"][0], lost], AGENT.max_action_len)

    planned = dataclasses.replace(PLAIN, teacher_map_widths=plan, unroll_steps=True)
    (l_p, out_p), g_p = _train_teacher(fx, small, planned)
    assert abs(float(l_p) - float(l_r)) <= 1e-5
    for k in ("active", "actions", "targets", "move_ids", "jump_ids", "final_node", "stop_node",
              "overflow", "invalid", "plan_exceeded"):
        np.testing.assert_array_equal(getattr(out_p, k), getattr(out_r, k), err_msg=k)
    assert not np.asarray(out_p.plan_exceeded).any()
    a = active
    np.testing.assert_array_equal(np.asarray(out_p.gmap_vp_ids)[a], np.asarray(out_r.gmap_vp_ids)[a])
    np.testing.assert_array_equal(np.isneginf(out_p.logits)[a], np.isneginf(out_r.logits)[a])
    fin = np.isfinite(np.asarray(out_r.logits)[a])
    assert np.abs(np.asarray(out_p.logits)[a][fin] - np.asarray(out_r.logits)[a][fin]).max() <= 1e-5
    after = slice(len(plan), None)   # the steps not run: a skipped step's outputs
    assert np.isneginf(out_p.logits[after]).all() and (out_p.targets[after] == A.IGNORE_ID).all()
    assert (np.asarray(out_p.gmap_vp_ids)[after] == -1).all() and not active[after].any()
    _assert_same_gradients(g_p, g_r)
    assert A._teacher_plan(fx["env"], planned, "sample") is None   # the plan is the teacher's only

    # a slot and a step too few (the rolled loop, no dropout, runs every step at the widest planned width)
    short = dataclasses.replace(PLAIN, teacher_map_widths=tuple(w - 1 for w in plan[:-1]))
    out = _small_rollout(fx, small, "teacher", short)
    n, cap = fx["meta"].size, plan[-2] - 1
    want = (active & (used > cap))[:len(plan) - 1, :n].any(0) | (lengths == lengths.max())
    assert want.any() and not want.all()
    np.testing.assert_array_equal(np.asarray(out.plan_exceeded)[:n], want)
    with pytest.raises(ConfigError, match="teacher_map_widths"):
        A.check_output(out, fx["meta"])


@pytest.mark.slow
def test_unrolled_training_rollout_matches_the_rolled_scan(fx, small):
    """CompileConfig.unroll_steps (the automatic choice on an accelerator): the training rollout's step
    loop as straight-line code, each step's coarse encoder cropped to the GraphMap width it can reach
    (map_width_cap), gives the rolled full-width scan's loss and outputs, with dropout on (same keys;
    keyed_bits draws the same masks at the cropped width). The unrolled loop's gradients are checked
    by test_teacher_plan_changes_nothing (the same per-step crops, at the plan's widths). Kept cheap:
    2 steps (both cropped, the second after a move) and a one-layer model (random weights) on the
    fixture's episodes, since the unrolled program compiles the step once per step."""
    cfg, params = small["cfg"], small["params"]
    agent = dataclasses.replace(AGENT, max_action_len=2)
    rolled = dataclasses.replace(PLAIN, unroll_steps=False)
    unrolled = dataclasses.replace(rolled, unroll_steps=True)
    assert unrolled.unrolls_steps(train=True) and not unrolled.unrolls_steps(train=False)
    assert not rolled.unrolls_steps(train=True)
    # the crop is exercised: both steps run narrower than the map's n_max + 1 slots
    max_cands = fx["env"].world.cand_nodes.shape[-1]
    caps = [A.map_width_cap(t, max_cands, N_MAX + 1) for t in range(2)]
    assert caps[1] < N_MAX + 1 and caps == sorted(caps), caps

    def run(compiled):
        return jax.jit(lambda p: A.rollout(p, fx["batch"], jax.random.PRNGKey(5), env=fx["env"], model_config=cfg,
                                           agent_config=agent, mode="teacher", train=True, train_ml=1.0,
                                           compile_config=compiled), **SMALL_JIT)(params)

    out_u, out_r = run(unrolled), run(rolled)
    assert abs(float(out_u.loss) - float(out_r.loss)) <= 1e-5 and float(out_r.il_loss) > 0
    for k in ("actions", "active", "targets", "move_ids", "gmap_vp_ids"):
        np.testing.assert_array_equal(getattr(out_u, k), getattr(out_r, k), err_msg=k)
    assert (np.isneginf(out_u.logits) == np.isneginf(out_r.logits)).all()
    fin = np.isfinite(np.asarray(out_r.logits))
    assert np.abs(np.asarray(out_u.logits)[fin] - np.asarray(out_r.logits)[fin]).max() <= 1e-5


@pytest.mark.slow
def test_force_max_steps_makes_every_episode_decide_each_step(fx, small):
    """(The ``small`` model: the policy is forced whatever the weights; compiled as PLAIN, one width,
    since the option under test is the forced policy, not the widths.)"""
    agent = A.AgentConfig(n_max=N_MAX, max_action_len=4, start_heading=START)
    out = _small_rollout(fx, small, "argmax", dataclasses.replace(PLAIN, force_max_steps=True), agent=agent)
    # the real items act at every one of the 4 steps (these scans always leave an unvisited node)
    assert out.active[:, :3].all() and not out.active[:, 3].any()
    assert (out.actions[:3, :3] > 0).all()  # never STOP before the last step
    A.check_output(out, fx["meta"])


@pytest.mark.slow  # its own compilation (a snapped one-step program)
def test_start_heading_is_snapped_at_t0(fx, argmax):
    """The simulator snaps the episode's start heading to the 30 deg grid, so the step-0 decision (the
    GraphMap / viewpoint position features are relative to the agent's heading) of the fixture's
    continuous start headings equals that of the same batch with the headings already snapped, and
    differs under start_heading 'unsnapped' (the fixture's mock simulator, which the replays follow)."""
    assert START == "unsnapped"
    batch = fx["batch"]
    cont = np.asarray(batch.heading, np.float64)
    n = fx["meta"].size
    step = np.floor(np.mod(cont, 2 * math.pi) / math.radians(30) + 0.5).astype(int) % 12
    snapped_batch = batch._replace(heading=(step * math.radians(30)).astype(np.float32))
    assert np.abs(snapped_batch.heading[:n] - cont[:n]).min() > 0.05   # the fixture's headings are off the grid
    snap = dataclasses.replace(AGENT, max_action_len=1, start_heading="snapped")   # one cheap step
    # the one-step programs (one compilation for a and b) with SMALL_JIT: compared, not fixture replays
    checkpoint = dict(params=fx["params"], cfg=fx["cfg"])
    a = _small_rollout(fx, checkpoint, "argmax", PLAIN, agent=snap).logits[0, :n]
    b = _small_rollout(fx, checkpoint, "argmax", PLAIN, agent=snap, batch=snapped_batch).logits[0, :n]
    c = _run(fx, "argmax", batch=snapped_batch).logits[0, :n]   # AGENT: unsnapped, as the replays
    d = argmax.logits[0, :n]                                      # unsnapped, continuous headings
    np.testing.assert_array_equal(a, b)
    fin = np.isfinite(a)
    np.testing.assert_array_equal(np.isfinite(c), fin)
    assert np.abs(a[fin] - c[fin]).max() <= 1e-5   # a snapped start heading given as such: the same
    assert np.abs(a[fin] - d[fin]).max() > 1e-2    # the continuous one changes the decision inputs
    with pytest.raises(ConfigError, match="start_heading"):
        A.AgentConfig(start_heading="continuous")


def _expert_reference(graph, gmap_ids, unvisited, cur, goal, stats):
    """_teacher_action_r4r's spl branch in float64 over the viewpoint rows of one item; costs within
    EXPERT_TIE_TOLERANCE of the minimum are ties, resolved to the first in gmap order."""
    if cur == goal:
        return 0
    costs = {j: graph.distances[cur, vp] + graph.distances[vp, goal]
             for j, vp in enumerate(gmap_ids) if j > 0 and vp >= 0 and unvisited[j]}
    if not costs:
        return A.IGNORE_ID
    best = min(costs.values())
    ties = [j for j, c in costs.items() if c <= best + A.EXPERT_TIE_TOLERANCE]
    stats["ties"] += len(ties) > 1
    # no cost close to the tolerance, where float32 rounding could flip the tie decision
    assert all(c - best > 2 * A.EXPERT_TIE_TOLERANCE for j, c in costs.items() if j not in ties), sorted(c - best for c in costs.values())
    return ties[0]


@pytest.mark.slow
def test_sampled_rollout_follows_the_spl_expert_and_the_graph(fx, teacher):
    """Sample mode (same compilation as teacher / argmax): targets = the spl expert recomputed on the
    host from the true graph, every trajectory is a walk on the graph that starts at the start
    viewpoint, the same key gives the same rollout, and the agent stops at the goal (the training stop
    rule); a sampled 0 away from the goal ends the episode without the stop-time jump. Keys 0..7
    explore enough to visit several nodes."""
    world, meta, batch = fx["world"], fx["meta"], fx["batch"]
    before = A._rollout_jit._cache_size()
    outs = [_run(fx, "sample", rng=jax.random.PRNGKey(k)) for k in range(8)]
    assert A._rollout_jit._cache_size() == before
    again = _run(fx, "sample", rng=jax.random.PRNGKey(0))
    for a, b in zip(jax.tree.leaves(outs[0]), jax.tree.leaves(again)):
        np.testing.assert_array_equal(a, b)
    stats = {"checked": 0, "moves": 0, "ties": 0, "stops": 0, "ended_without_jump": 0}
    for out in outs:
        _check_sampled(world, meta, batch, out, stats)
    assert stats["checked"] >= 20 and stats["moves"] >= 10 and stats["ties"] >= 1, stats
    assert stats["stops"] >= 1 and stats["ended_without_jump"] >= 1, stats
    print(f"\nsampled rollouts: {stats}")


def _check_sampled(world, meta, batch, out, stats):
    for b in range(meta.size):
        g = world.graphs[meta.scans[b]]
        goal = int(batch.gt_path[b, batch.gt_len[b] - 1])
        cur = int(batch.start[b])
        visited = {cur}
        for t in range(AGENT.max_action_len):
            if not out.active[t, b]:
                break
            ids = out.gmap_vp_ids[t, b]
            logits = out.logits[t, b]
            # visited nodes are the -inf entries of the decision logits (besides padding)
            unvisited = [j > 0 and ids[j] >= 0 and np.isfinite(logits[j]) for j in range(len(ids))]
            assert {int(ids[j]) for j in range(1, len(ids)) if ids[j] >= 0 and not unvisited[j]} == visited
            assert out.targets[t, b] == _expert_reference(g, ids, unvisited, cur, goal, stats), (b, t)
            stats["checked"] += 1
            seg = [int(i) for i in out.move_ids[t, b] if i >= 0]
            ends = t == AGENT.max_action_len - 1 or not out.active[t + 1, b]
            if ends:
                # a real stop (goal, no node left, last step) jumps to the best-stop node; a sampled 0
                # elsewhere ends the episode without the jump (nav_vpids[0] is None in the original)
                real_stop = cur == goal or not any(unvisited) or t == AGENT.max_action_len - 1
                assert not seg
                if real_stop:
                    assert out.stop_node[b] >= 0
                    stats["stops"] += 1
                else:
                    assert out.actions[t, b] == 0 and out.stop_node[b] == -1 and (out.jump_ids[t, b] == -1).all()
                    stats["ended_without_jump"] += 1
            if seg:
                path = [cur] + seg
                assert all(g.adjacency[x, y] for x, y in zip(path[:-1], path[1:]))
                assert cur != goal  # at the goal the training rollout stops
                stats["moves"] += 1
                cur = seg[-1]
                visited.add(cur)
        assert int(out.final_node[b]) == cur
    traj = A.trajectories(out, world, meta)
    for b, tr in enumerate(traj):
        assert tr[0] == [meta.start_vps[b]]
    assert float(out.loss) == pytest.approx(float(out.il_loss) + float(out.contrastive_loss), abs=1e-6)
    assert np.isfinite(out.loss)


@pytest.mark.slow  # compiles the gradient of two rollouts
def test_dagger_loss_gradients(fx, small):
    """The DAgger loss of the ``small`` model (what is checked, the losses' bookkeeping, the expert, the
    graph, which parts get gradients, the planned pair equal to the vmapped one, holds for any weights),
    compiled as a CPU trains by default (PLAIN: one width, every step, the rolled loop; the bucket
    switches' gradients are test_map_buckets_gradients_match_the_full_width's)."""
    assert PLAIN.view_widths(37, train=True) == A.CompileConfig().view_widths(37, train=True)
    assert PLAIN.gmap_widths(FULL, train=True) == A.CompileConfig().gmap_widths(FULL, train=True)
    f = jax.jit(jax.value_and_grad(A.dagger_loss, has_aux=True),
                static_argnames=("model_config", "agent_config", "compile_config", "return_rollouts"), **SMALL_JIT)
    (loss, (metrics, (t_out, s_out))), grads = f(small["params"], fx["batch"], jax.random.PRNGKey(0), env=fx["env"],
                                                 model_config=small["cfg"], agent_config=AGENT, compile_config=PLAIN,
                                                 return_rollouts=True)
    metrics, t_out, s_out = jax.tree.map(np.asarray, (metrics, t_out, s_out))
    assert np.isfinite(float(loss))
    assert float(loss) == pytest.approx(float(metrics["IL_loss"] + metrics["contrastive_loss"]), abs=1e-5)
    assert float(metrics["IL_loss"]) == pytest.approx(
        float(metrics["teacher_IL_loss"] + metrics["sample_IL_loss"]), abs=1e-5)
    assert not metrics["overflow"] and not metrics["invalid"]
    # the two rollouts of the vmapped program: weights and modes per rollout
    assert float(metrics["teacher_IL_loss"]) == pytest.approx(float(t_out.il_loss), abs=1e-6)
    assert float(loss) == pytest.approx(float(t_out.loss + s_out.loss), abs=1e-5)
    assert float(t_out.il_loss) == pytest.approx(float(t_out.ce.sum()) * AGENT.ml_weight / 3, abs=1e-5)
    assert float(s_out.il_loss) == pytest.approx(float(s_out.ce.sum()) * AGENT.sample_ml_weight / 3, abs=1e-5)
    assert float(t_out.contrastive_loss) > 0 and float(s_out.contrastive_loss) > 0
    assert int(metrics["teacher_steps"]) == int(t_out.active.sum())
    # teacher forcing with dropout still follows the ground truth to the goal, then jumps
    for b, tr in enumerate(A.trajectories(t_out, fx["world"], fx["meta"])):
        assert tr[: len(fx["eps"][b].path)] == [[v] for v in fx["eps"][b].path]
    # the sampled half: the spl expert, the graph, the stop rules
    stats = {"checked": 0, "moves": 0, "ties": 0, "stops": 0, "ended_without_jump": 0}
    _check_sampled(fx["world"], fx["meta"], fx["batch"], s_out, stats)
    assert stats["checked"] >= 3, stats
    leaves = jax.tree_util.tree_leaves_with_path(grads)
    assert all(np.isfinite(np.asarray(g)).all() for _, g in leaves)

    def norm(prefix):
        return sum(float(jnp.sum(g * g)) for p, g in leaves if jax.tree_util.keystr(p).startswith(prefix))

    # the IL loss trains every part the rollout uses, the alignment loss the imagination MLP
    for part in ("['imagination_mlp']", "['imagination_type_embedding']", "['text_encoder']",
                 "['panorama_encoder']", "['global_encoder']", "['local_encoder']", "['fusion_gate']"):
        assert norm(part) > 0, part

    # with a teacher plan the two rollouts run as two programs (the teacher shorter and narrower): the
    # same loss, metrics and rollouts as the vmapped pair (forward only; the planned teacher's gradients
    # are test_teacher_plan_changes_nothing's)
    planned = dataclasses.replace(PLAIN, teacher_map_widths=A.teacher_map_widths(fx["world"], fx["eps"],
                                                                                AGENT.max_action_len))
    p_loss, (p_metrics, (p_t, p_s)) = jax.jit(A.dagger_loss, static_argnames=(
        "model_config", "agent_config", "compile_config", "return_rollouts"), **SMALL_JIT)(
        small["params"], fx["batch"], jax.random.PRNGKey(0), env=fx["env"], model_config=small["cfg"],
        agent_config=AGENT, compile_config=planned, return_rollouts=True)
    assert float(p_loss) == pytest.approx(float(loss), abs=1e-5) and float(p_metrics["plan_exceeded"]) == 0.0
    for name in ("IL_loss", "teacher_IL_loss", "sample_IL_loss", "contrastive_loss", "teacher_steps", "sample_steps"):
        assert float(p_metrics[name]) == pytest.approx(float(metrics[name]), abs=1e-5), name
    for mine, ref in ((p_t, t_out), (p_s, s_out)):
        for k in ("active", "actions", "targets", "move_ids", "jump_ids", "stop_node"):
            np.testing.assert_array_equal(np.asarray(getattr(mine, k)), getattr(ref, k), err_msg=k)


# ------------------------------------------------------------------------------------------------ REVERIE


def _rebuild_reverie_env(fx, ep, z):
    """View features and objects of the REVERIE run. An object's recorded angle feature is relative to
    the agent's heading / elevation at that step (the episode's start heading until the first move,
    continuous as the fixture's mock simulator kept it, then the view through which the previous node
    saw the target), so adding that pose back
    gives the absolute direction; box features [h/480, w/640, area] give the pixel size."""
    world, graphs = fx["world"], fx["graphs"]
    W = world.arrays
    items, rec = ep["items"], ep["runs"]["teacher"]
    observe = jax.jit(E.observe_duet)
    zeros = jnp.zeros((len(world.feature_keys), 36, 32), jnp.float32)
    table = np.zeros((len(world.feature_keys), 36, 32), np.float32)
    objects = {}
    cur = [it["path"][0] for it in items]
    heading, elevation, n_moves = [float(it["heading"]) for it in items], [0.0] * len(items), [0] * len(items)
    for call in (c for c in rec["calls"] if c["mode"] == "panorama"):
        t, p = call["step"], call["prefix"]
        vf, loc = z[p + ".in.view_img_fts"], z[p + ".in.loc_fts"]
        of, ol = z[p + ".in.obj_img_fts"], z[p + ".in.obj_lens"]
        for b, it in enumerate(items):
            if not rec["active_per_step"][t][b]:
                continue
            s, n = world.encode(it["scan"], cur[b])
            o = observe(W, zeros, E.reset(W, [s], [n], [0.0]))
            L, k = int(o.view_lens[0]), int(ol[b])
            row = int(W.feat_rows[s, n])
            table[row, np.asarray(o.view_ids[0, :L])] = vf[b, :L]
            obj_loc = loc[b, L:L + k].astype(np.float64)
            objects[world.feature_keys[row]] = dict(
                feats=of[b, :k], obj_ids=call["obj_ids"][b],
                headings=np.arctan2(obj_loc[:, 0], obj_loc[:, 1]) + heading[b],
                elevations=np.arctan2(obj_loc[:, 2], obj_loc[:, 3]) + elevation[b],
                sizes=np.stack([obj_loc[:, 5] * 640, obj_loc[:, 4] * 480], 1))
        for b, a in enumerate(rec["env_actions_per_step"][t]):
            if a is None:
                continue
            n_moves[b] += 1
            seg = rec["trajectories"][b]["path"][n_moves[b]]
            prev = seg[-2] if len(seg) > 1 else cur[b]
            pid = neighbour_candidate(graphs[items[b]["scan"]], prev, a).point_id
            heading[b], elevation[b] = float(view_heading(pid)), float(view_elevation(pid))
            cur[b] = a
    assert sum(len(v["obj_ids"]) for v in objects.values()) >= 5
    return table, objects


@pytest.fixture(scope="module")
def reverie(fx, data_dir):
    ref = data_dir / "reference" / "duet_tiny"
    ep = json.loads((ref / "episodes.json").read_text())["reverie"]
    z = fx["z"]
    params, _, cfg = import_duet_checkpoint(ref / "state_dict.pt", num_heads=4, og_head_path=ref / "reverie_og_head.pt")
    table, objects = _rebuild_reverie_env(fx, ep, z)
    env = A.make_env(fx["world"], table, cfg, objects=A.object_table(fx["world"], objects))
    feats = z["reverie.teacher.01.imagine.in.imagine_feats"]
    eps, imags = [], {}
    for b, it in enumerate(ep["items"]):
        eps.append(Episode(it["instr_id"], it["path_id"], it["scan"], tuple(it["path"]), float(it["heading"]),
                           it["instruction"], 0, source="duet_tiny/reverie", instr_encoding=tuple(it["instr_encoding"]),
                           imagine_flags=(True,), obj_id=it["objId"], goal_viewpoints=tuple(it["end_vps"])))
        imags[it["instr_id"]] = feats[b]
    batch, meta = BT.make_batch(eps, fx["world"], BUCKETS, imaginations=imags, imagination_dim=64, task="reverie")
    agent = A.AgentConfig(n_max=N_MAX, detach_text=False, start_heading=START)  # the REVERIE script does not detach the text
    out = A.jit_rollout(params, batch, None, env=env, model_config=cfg, agent_config=agent, mode="teacher",
                        train=False, train_ml=1.0)
    return dict(ep=ep, batch=batch, meta=meta, out=jax.tree.map(np.asarray, out), env=env, cfg=cfg, params=params)


@pytest.mark.slow  # its own compilation (objects in the panorama)
def test_reverie_teacher_run(fx, reverie):
    rec, z, out, batch = reverie["ep"]["runs"]["teacher"], fx["z"], reverie["out"], reverie["batch"]
    counts = z["reverie.teacher.02.align_with_contrastive_loss.derived.np_token_counts"]
    np.testing.assert_array_equal(batch.np_token_counts[:3, :1, : counts.shape[2]], counts)
    assert not batch.np_token_counts[:, 1:].any()
    navs = [c for c in rec["calls"] if c["mode"] == "navigation"]
    worst = 0.0
    for t, call in enumerate(navs):
        p = call["prefix"]
        np.testing.assert_array_equal(out.targets[t, :3], z[p + ".derived.nav_targets"], err_msg=p)
        np.testing.assert_array_equal(out.obj_targets[t, :3], z[p + ".derived.obj_targets"], err_msg=p)
        assert abs(float(out.ce[t]) - float(z[p + ".derived.nav_ce_sum"])) <= TOL
        assert abs(float(out.og_ce[t]) - float(z[p + ".derived.obj_ce_sum"])) <= TOL
        ref = z[p + ".out.fused_logits"]
        act = np.array(rec["active_per_step"][t])
        mine = out.logits[t, :3, : ref.shape[1]][act]
        np.testing.assert_array_equal(np.isfinite(mine), np.isfinite(ref[act]))
        fin = np.isfinite(ref[act])
        worst = max(worst, float(np.abs(mine[fin] - ref[act][fin]).max()))
    assert worst <= TOL
    assert (out.obj_targets[: len(navs)] >= 0).sum() >= 3  # the object loss was exercised
    logs = rec["logs"]
    assert abs(float(out.il_loss) - logs["IL_loss"][0]) <= TOL
    assert abs(float(out.og_loss) - logs["OG_loss"][0]) <= TOL
    assert abs(float(out.contrastive_loss) - logs["contrastive_loss"][0]) <= TOL
    assert abs(float(out.loss) - rec["total_loss"]) <= TOL
    preds = A.predictions(out, fx["world"], reverie["meta"], reverie=True)
    assert [p["trajectory"] for p in preds] == [r["path"] for r in rec["trajectories"]]
    assert [p["pred_objid"] for p in preds] == [r["pred_objid"] for r in rec["trajectories"]]
    print(f"\nreverie teacher: max |logit diff| {worst:.2e}, loss {float(out.loss):.6f} vs {rec['total_loss']:.6f}")


def test_reverie_needs_objects_head_and_batch_fields(fx):
    objects = A.object_table(fx["world"], {})
    env = A.make_env(fx["world"], np.asarray(fx["env"].view_feats), fx["cfg"], objects=objects)
    with pytest.raises(ConfigError, match="no object-grounding head"):
        A.rollout(fx["params"], fx["batch"], None, env=env, model_config=fx["cfg"], agent_config=AGENT, mode="argmax")
    cfg = A.duet.DuetConfig.tiny(obj_feat_size=32)
    with pytest.raises(ConfigError, match="task='reverie'"):
        A.rollout(fx["params"], fx["batch"], None, env=env, model_config=cfg, agent_config=AGENT, mode="argmax")
    with pytest.raises(DataError, match="not viewpoints of the world"):
        A.object_table(fx["world"], {"nope_x": dict(feats=np.zeros((1, 32)), obj_ids=[1], headings=[0.0],
                                                    elevations=[0.0], sizes=[[1, 1]])})
    with pytest.raises(DataError, match="REVERIE episode needs obj_id"):
        BT.make_batch(fx["eps"][:1], fx["world"], BUCKETS, imagination_dim=64, task="reverie")


# ------------------------------------------------------------------------------------------------ cheap


def test_null_imaginations_mask_every_slot(fx):
    context = jax.jit(A.episode_context, static_argnames=("model_config", "agent_config"))
    ctx, loss = context(fx["params"], fx["batch"], model_config=fx["cfg"],
                        agent_config=A.AgentConfig(null_imaginations=True))
    L = fx["batch"].txt_ids.shape[1]
    assert float(loss) == 0.0
    assert (np.asarray(ctx.additive_mask)[:, 0, 0, L:] == -10000.0).all()
    ctx, loss = context(fx["params"], fx["batch"], model_config=fx["cfg"], agent_config=AGENT)
    # the fixture's alignment loss (align out.loss), from the batch built by make_batch
    assert abs(float(loss) - float(fx["z"]["teacher.02.align_with_contrastive_loss.out.loss"])) <= TOL
    np.testing.assert_array_equal(np.asarray(ctx.additive_mask)[:, 0, 0, L:] == 0, fx["batch"].imagine_masks)


def test_bad_config_and_mode(fx):
    with pytest.raises(ConfigError, match="mode must be one of"):
        A.rollout(fx["params"], fx["batch"], None, env=fx["env"], model_config=fx["cfg"], agent_config=AGENT, mode="greedy")
    with pytest.raises(ConfigError, match="needs a PRNG key"):
        A.rollout(fx["params"], fx["batch"], None, env=fx["env"], model_config=fx["cfg"], agent_config=AGENT, mode="sample")
    with pytest.raises(ConfigError, match="ndtw"):
        A.AgentConfig(expert="ndtw")
    with pytest.raises(ConfigError, match="feat_dropout"):
        A.AgentConfig(feat_dropout=1.0)
    with pytest.raises(DataError, match=r"table has shape \(3, 36, 32\), the world needs \(73, 36, D\)"):
        A.make_env(fx["world"], np.zeros((3, 36, 32), np.float32))
    with pytest.raises(ConfigError, match="image_feat_size=32"):
        A.make_env(fx["world"], np.zeros((73, 36, 16), np.float32), fx["cfg"])


@pytest.mark.slow  # uses the teacher rollout
def test_check_output_names_overflowing_episodes(fx, teacher):
    bad = teacher._replace(overflow=np.array([False, True, False, False]))
    with pytest.raises(ConfigError, match="1001_1.*n_max=53"):
        A.trajectories(bad, fx["world"], fx["meta"])
    bad = teacher._replace(invalid=np.array([True, False, False, False]))
    with pytest.raises(DataError, match="1000_0"):
        A.check_output(bad, fx["meta"])


def test_make_batch_layout(fx):
    batch, meta = fx["batch"], fx["meta"]
    assert batch.txt_ids.shape == (4, 24) and batch.imagine_feats.shape == (4, 4, 64)
    assert batch.np_token_counts.shape == (4, 4, 24) and batch.gt_path.shape == (4, 8)
    assert batch.item_mask.tolist() == [True, True, True, False]
    assert meta.instr_ids == ("1000_0", "1001_1", "1002_2") and meta.text_len == 24
    z = fx["z"]
    ids = z["teacher.00.language.in.txt_ids"]
    np.testing.assert_array_equal(batch.txt_ids[:3, : ids.shape[1]], ids)
    assert not batch.txt_ids[:, ids.shape[1]:].any()
    K = z["teacher.01.imagine.in.imagine_feats"].shape[1]
    np.testing.assert_array_equal(batch.imagine_feats[:3, :K], z["teacher.01.imagine.in.imagine_feats"])
    np.testing.assert_array_equal(batch.imagine_masks[:3, :K], z["teacher.02.align_with_contrastive_loss.in.imagine_masks"])
    counts = z["teacher.02.align_with_contrastive_loss.derived.np_token_counts"]
    np.testing.assert_array_equal(batch.np_token_counts[:3, :K, : counts.shape[2]], counts)
    assert batch.gt_len[:3].tolist() == [len(e.path) for e in fx["eps"]]


def test_make_batch_errors(fx):
    world, eps, imags, nps = fx["world"], fx["eps"], fx["imags"], fx["nps"]
    kw = dict(imaginations=imags, noun_phrase_segs=nps, imagination_dim=64)
    from dataclasses import replace

    with pytest.raises(ConfigError, match="3 episodes for a batch of 2"):
        BT.make_batch(eps, world, BT.BucketConfig(batch_size=2, text_lengths=(32,)), **kw)
    with pytest.raises(ConfigError, match="1000_0.*instruction length 17 exceeds the largest bucket 16"):
        BT.make_batch(eps, world, BT.BucketConfig(batch_size=4, text_lengths=(16,)), **kw)
    with pytest.raises(DataError, match="1000_0: no instr_encoding"):
        BT.make_batch([replace(eps[0], instr_encoding=None)], world, BUCKETS, **kw)
    with pytest.raises(DataError, match="1001_1: no imagination features for its 2"):
        BT.make_batch(eps, world, BUCKETS, imaginations={"1000_0": imags["1000_0"]}, noun_phrase_segs=nps, imagination_dim=64)
    with pytest.raises(DataError, match=r"1000_0: imagination features of shape \(1, 64\)"):
        BT.make_batch(eps, world, BUCKETS, imaginations=dict(imags, **{"1000_0": imags["1000_0"][:1]}),
                      noun_phrase_segs=nps, imagination_dim=64)
    with pytest.raises(DataError, match="1000_0: imagination features have size 64, the model expects 32"):
        BT.make_batch(eps, world, BUCKETS, imaginations=imags, noun_phrase_segs=nps, imagination_dim=32)
    with pytest.raises(DataError, match="1001_1: no noun-phrase segments"):
        BT.make_batch(eps, world, BUCKETS, imaginations=imags, noun_phrase_segs={"1000_0": nps["1000_0"]}, imagination_dim=64)
    with pytest.raises(DataError, match="span \\[30, 31\\] is outside"):
        BT.make_batch(eps[:1], world, BUCKETS, imaginations=imags,
                      noun_phrase_segs={"1000_0": [[[30, 31]], [], []]}, imagination_dim=64)
    with pytest.raises(DataError, match="1000_0: no imagination flags"):
        BT.make_batch([replace(eps[0], imagine_flags=None)], world, BUCKETS, **kw)
    with pytest.raises(DataError, match="unknown scan 'nope'"):
        BT.make_batch([replace(eps[0], scan="nope")], world, BUCKETS, **kw)
    with pytest.raises(ConfigError, match="number of sub-instructions 5 exceeds the largest bucket 4"):
        BT.make_batch([replace(eps[0], imagine_flags=(True,) * 5)], world, BUCKETS,
                      imaginations={"1000_0": np.zeros((5, 64), np.float32)},
                      noun_phrase_segs={"1000_0": [[]] * 5}, imagination_dim=64)
    # without imaginations: every slot masked, no counts
    batch, _ = BT.make_batch(eps, world, BUCKETS, imagination_dim=64)
    assert not batch.imagine_masks.any() and not batch.np_token_counts.any()
    with pytest.raises(ConfigError, match="increasing"):
        BT.BucketConfig(text_lengths=(64, 32))


def test_make_batch_reads_an_imagination_store(fx, tmp_path):
    """The HDF5 store path gives the same batch as the in-memory features; a wrong row count is named."""
    from imaginejax.data.features import ImaginationStore, write_h5_atomic

    path = tmp_path / "imagine.h5"
    write_h5_atomic(path, {k: v for k, v in fx["imags"].items() if len(v)})  # all-'False' items have no key
    with ImaginationStore(path, 64) as store:
        batch, _ = BT.make_batch(fx["eps"], fx["world"], BUCKETS, imaginations=store, noun_phrase_segs=fx["nps"],
                                 imagination_dim=64)
    for a, b in zip(batch, fx["batch"]):
        np.testing.assert_array_equal(a, b)
    write_h5_atomic(path, {"1000_0": fx["imags"]["1000_0"][:1], "1001_1": fx["imags"]["1001_1"]})
    with ImaginationStore(path, 64) as store, pytest.raises(DataError, match="'1000_0' has 1 imaginations but 2"):
        BT.make_batch(fx["eps"], fx["world"], BUCKETS, imaginations=store, noun_phrase_segs=fx["nps"], imagination_dim=64)


def test_bucketed_batches_cover_every_episode_once(fx):
    from dataclasses import replace

    eps = [replace(e, instr_id=f"{e.instr_id}_{k}") for k in range(3) for e in fx["eps"]]
    buckets = BT.BucketConfig(batch_size=2, text_lengths=(12, 16, 32))
    groups = BT.bucketed_batches(eps, buckets)
    assert sorted(e.instr_id for g in groups for e in g) == sorted(e.instr_id for e in eps)
    assert all(1 <= len(g) <= 2 for g in groups)
    for g in groups:  # one text bucket per batch
        assert len({BT.pick_bucket(len(e.instr_encoding), buckets.text_lengths, "n") for e in g}) == 1
    assert len(groups) == 6  # 3 episodes of 11, 14 and 17 tokens each: three buckets of 2 + 1


def test_load_noun_phrase_segments(tmp_path):
    good = tmp_path / "seg.json"
    good.write_text(json.dumps([{"instruction_id": "7_0", "instr_segmentation_indices": [[1, 4]],
                                 "noun_phrase_indices": [[[2, 3]]]}]))
    assert SEG.load_noun_phrase_segments(good) == {"7_0": [[[2, 3]]]}
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([{"instruction_id": "7_0", "noun_phrase_indices": [[[2]]]}]))
    with pytest.raises(DataError, match=r"bad.json: record 0 \(7_0\): sub-instruction 0: span \[2\]"):
        SEG.load_noun_phrase_segments(bad)
    dup = tmp_path / "dup.json"
    dup.write_text(json.dumps([{"instruction_id": "7_0", "noun_phrase_indices": []}] * 2))
    with pytest.raises(DataError, match="duplicate instruction_id '7_0'"):
        SEG.load_noun_phrase_segments(dup)
