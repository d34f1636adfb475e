"""hamt_tiny: every recorded run replayed as ONE compiled HAMT-Imagine rollout (imaginejax.agents.hamt_agent).

The rollout builds its own observations, history tokens, teacher targets, actions and env moves from
the fixture's synthetic world; nothing is taken from the recorded calls except, for the RL run, the
sampled actions (`rl/sampled_actions`). Sizes, runs and flags come from config.json / the arrays.
"""
import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imaginejax.checkpoints_convert.hamt import import_hamt_checkpoint, load_config_json
from imaginejax.agents import hamt_agent as HA
from imaginejax.errors import ConfigError, DataError
from imaginejax.eval.metrics import dtw_scores
from imaginejax.testing import hamt_fixture as F
from imaginejax.testing.compare import ATOL

from cheap_compile import CHEAP_COMPILE


@pytest.fixture(scope="module")
def fx(reference_dir):
    d = reference_dir / "hamt_tiny"
    cfg_json = load_config_json(d / "config.json")
    params, critic, config = import_hamt_checkpoint(d / "state_dict.pt", config_json=cfg_json)
    with np.load(d / "inputs_outputs.npz") as z:
        arrays = {k: z[k] for k in z.files}
    world, table = F.fixture_world(arrays)
    env = HA.make_hamt_env(world, table, config)
    batch, meta = F.fixture_batch(arrays, world, hidden_size=config.hidden_size)
    return dict(dir=d, cfg_json=cfg_json, runs=cfg_json["runs"], params=params, critic=critic, config=config,
                arrays=arrays, world=world, table=table, env=env, batch=batch, meta=meta)


@pytest.fixture(scope="module")
def outs(fx):
    """One compiled rollout per run (runs differing only in mode / IL / RL share one compilation)."""
    res = {}
    for run, run_cfg in fx["runs"].items():
        res[run] = F.run_fixture_rollout(run, run_cfg, fx["cfg_json"], fx["arrays"], fx["params"], fx["critic"],
                                         fx["config"], fx["env"], fx["batch"])
    return res


@pytest.fixture(scope="module")
def replay(fx, outs):
    return F.replay_hamt_rollouts(fx["dir"], fx["params"], fx["critic"], fx["config"],
                                  recording=(fx["cfg_json"], fx["arrays"]))


RUNS = ["tf", "tf_base", "tf_visconcat", "argmax", "rl"]


def test_fixture_lists_the_runs(fx):
    assert sorted(fx["runs"]) == sorted(RUNS)


@pytest.mark.parametrize("run", RUNS)
def test_rollout_replays_run(replay, fx, run):
    mine = [r for r in replay if r.name.startswith(f"rollout:{run}/")]
    failing = [r.line() for r in mine if not r.ok]
    assert not failing, "\n".join(failing)
    names = {r.name for r in mine}
    calls = fx["runs"][run]["calls"]
    # every recorded visual step's logits (with their -inf pattern), the trajectory and the total loss
    visual = [c for c in calls if c.endswith("_visual")]
    rl = bool(fx["runs"][run].get("train_rl"))
    for c in visual[:-1] if rl else visual:
        assert {f"rollout:{c}/out/act_logits", f"rollout:{c}/in/hist_lens"} <= names
    if rl:  # the extra pass after the last step: the bootstrap state last_h
        assert f"rollout:{visual[-1]}/out/states" in names
    for key in ("trajectory", "total_loss"):
        assert f"rollout:{run}/{key}" in names
    if fx["runs"][run].get("train_ml") is not None:
        assert {f"rollout:{run}/teacher_actions", f"rollout:{run}/logs/IL_loss"} <= names
    if fx["runs"][run].get("imagine_on"):
        assert f"rollout:{run}/logs/contrastive_loss" in names
    if fx["runs"][run].get("train_rl"):
        for k in ("entropy", "policy_loss", "critic_loss", "total", "RL_loss"):
            assert f"rollout:{run}/logs/{k}" in names
        assert sum(n.endswith("_critic/out/value") for n in names) == sum(c.endswith("_critic") for c in calls)
    assert all(r.max_abs_diff <= ATOL and r.pattern_ok for r in mine)


@pytest.mark.parametrize("run", RUNS)
def test_teacher_actions_trajectory_and_losses(outs, fx, run):
    """The same facts stated directly: targets / trajectories exact, losses at 1e-4, -inf exact."""
    out, agent_config = outs[run]
    z, run_cfg = fx["arrays"], fx["runs"][run]
    assert agent_config.max_action_len == fx["cfg_json"]["agent_args"]["max_action_len"]
    if f"{run}/teacher_actions" in z:
        ref = z[f"{run}/teacher_actions"]
        np.testing.assert_array_equal(np.asarray(out.targets)[: ref.shape[0]], ref)
        if run_cfg["feedback"] == "teacher":
            np.testing.assert_array_equal(np.asarray(out.actions)[: ref.shape[0]], ref)
    traj = HA.trajectories(out, fx["world"], fx["meta"])
    ref_traj = [r["path"] for r in json.loads(str(z[f"{run}/trajectory"]))]
    assert [[p[0] for p in t] for t in traj] == [[p[0] for p in t] for t in ref_traj]
    np.testing.assert_allclose(np.array([p[1:] for t in traj for p in t]),
                               np.array([p[1:] for t in ref_traj for p in t]), atol=1e-12, rtol=0)
    assert abs(float(out.loss) - float(z[f"{run}/total_loss"])) <= ATOL
    if run_cfg.get("train_ml") is not None:
        assert abs(float(out.il_loss) - float(z[f"{run}/logs/IL_loss"][0])) <= ATOL
    else:
        assert float(out.il_loss) == 0.0
    if run_cfg.get("imagine_on"):
        assert abs(float(out.contrastive_loss) - float(z[f"{run}/logs/contrastive_loss"][0])) <= ATOL
    else:
        assert float(out.contrastive_loss) == 0.0
    # -inf exactly on nav type 0 (other views, padding) of every step
    logits = np.asarray(out.logits)
    assert np.isneginf(logits).any() and not np.isnan(logits).any()
    assert not np.isposinf(logits).any()
    predictions = HA.predictions(out, fx["world"], fx["meta"])
    assert [p["instr_id"] for p in predictions] == list(fx["meta"].instr_ids)
    assert all(p["trajectory"][0][0] == vp for p, vp in zip(predictions, fx["meta"].start_vps))


def test_rl_terms(outs, fx):
    out, agent_config = outs["rl"]
    z = fx["arrays"]
    S = z["rl/sampled_actions"].shape[0]
    np.testing.assert_array_equal(np.asarray(out.actions)[:S], z["rl/sampled_actions"])
    for name in ("policy_loss", "critic_loss"):  # the original logs them backwards in time
        ours = np.asarray(getattr(out, name))
        assert np.max(np.abs(ours[:S][::-1] - z[f"rl/logs/{name}"])) <= ATOL
        assert (ours[S:] == 0).all()
    assert np.max(np.abs(np.asarray(out.entropy_log)[:S] - z["rl/logs/entropy"])) <= ATOL
    assert float(out.total) == float(z["rl/logs/total"][0])
    assert abs(float(out.rl_loss) - float(z["rl/logs/RL_loss"][0])) <= ATOL
    # RL_loss = (sum policy + critic + entropy terms) / total, with entropy_weight from the config
    terms = np.sum(out.policy_loss) + np.sum(out.critic_loss) + np.sum(out.entropy_loss)
    assert abs(float(terms / out.total) - float(out.rl_loss)) <= 1e-6
    masks = np.asarray(out.masks)
    np.testing.assert_allclose(np.asarray(out.entropy_loss),
                               -agent_config.entropy_weight * np.sum(np.asarray(out.entropy) * masks, 1), atol=1e-6)
    # the rewards against the original's formula in float64 on the host (graph distances, cal_dtw)
    world, meta, batch = fx["world"], fx["meta"], fx["batch"]
    graph = world.graphs[meta.scans[0]]
    nodes, moved, env_a = np.asarray(out.nodes), np.asarray(out.moved), np.asarray(out.env_actions)
    for b in range(meta.size):
        gt = [int(x) for x in batch.gt_path[b, : batch.gt_len[b]]]
        path = [int(batch.start[b])]
        last_d = graph.distances[path[-1], gt[-1]]
        last_n = dtw_scores(graph.distances, path, gt)["nDTW"]
        for t in range(nodes.shape[0]):
            if not bool(out.active[t, b]):
                assert out.rewards[t, b] == 0 and masks[t, b] == 0
                continue
            if moved[t, b]:
                path.append(int(nodes[t, b]))
            d = graph.distances[path[-1], gt[-1]]
            n = dtw_scores(graph.distances, path, gt)["nDTW"]
            if env_a[t, b] < 0:
                r = 2.0 + 2.0 * n if d < 3.0 else -2.0
            else:
                r = (1.0 if d < last_d else -1.0) + (n - last_n)
                if last_d <= 1.0 and d > last_d:
                    r -= (1.0 - last_d) * 2.0
            assert abs(float(out.rewards[t, b]) - r) <= 1e-5, (b, t)
            last_d, last_n = d, n
    # returns: R_t = r_t + gamma R_{t+1}, bootstrapped with the (detached) last value where not ended
    R = np.where(np.asarray(out.ended), 0.0, np.asarray(out.last_value))
    for t in reversed(range(nodes.shape[0])):
        R = R * agent_config.gamma + np.asarray(out.rewards)[t]
        np.testing.assert_allclose(np.asarray(out.returns)[t], R, atol=1e-5)


def test_rl_off_rollouts_have_no_rl_terms(outs):
    for run in ("tf", "argmax"):
        out, _ = outs[run]
        for name in ("rewards", "masks", "policy_loss", "critic_loss", "entropy_loss", "values", "returns"):
            assert not np.asarray(getattr(out, name)).any(), (run, name)
        assert float(out.total) == 0 and float(out.rl_loss) == 0


def test_dtw_row_matches_cal_dtw():
    rng = np.random.default_rng(0)
    n = 7
    pts = rng.normal(size=(n, 3))
    dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    for _ in range(5):
        pred = [int(x) for x in rng.integers(0, n, rng.integers(1, 6))]
        ref = [int(x) for x in rng.integers(0, n, rng.integers(1, 5))]
        P = 6  # padded reference width
        row = jnp.asarray([[0.0] + [np.inf] * P], jnp.float32)
        refp = np.full((1, P), 0.0)
        refp[0, : len(ref)] = 1
        for p in pred:
            cost = np.zeros((1, P), np.float32)
            cost[0, : len(ref)] = dist[p, ref]
            row = HA._dtw_row(row, jnp.asarray(cost))
        ndtw = float(HA._ndtw(row, jnp.asarray([len(ref)]), 3.0)[0])
        assert abs(ndtw - dtw_scores(dist, pred, ref)["nDTW"]) <= 1e-6


def test_step_rewards_every_branch():
    f = jax.jit(HA.step_rewards, static_argnames=("success_distance",))
    dist = jnp.asarray([2.0, 4.0, 1.5, 3.0, 0.8, 5.0, 5.0], jnp.float32)
    last = jnp.asarray([2.5, 3.0, 2.0, 2.0, 0.5, 6.0, 5.0], jnp.float32)
    ndtw = jnp.asarray([0.5, 0.5, 0.7, 0.6, 0.9, 0.1, 0.2], jnp.float32)
    last_ndtw = jnp.asarray([0.4, 0.4, 0.6, 0.7, 0.95, 0.1, 0.2], jnp.float32)
    stop = jnp.asarray([True, True, False, False, False, False, False])
    ended = jnp.asarray([False, False, False, False, False, True, False])
    r, zero = f(dist, last, ndtw, last_ndtw, stop, ended, success_distance=3.0)
    expect = [2.0 + 2 * 0.5,            # stop within 3 m: success + 2 nDTW
              -2.0,                      # stop farther than 3 m
              1.0 + 0.1,                 # closer: +1 + nDTW change
              -1.0 - 0.1,                # farther: -1 + nDTW change
              -1.0 - 0.05 - 2 * 0.5,     # within 1 m and moving away: minus 2 (1 - last_dist)
              0.0,                       # ended
              -1.0]                      # no change: flagged (the original raises)
    np.testing.assert_allclose(np.asarray(r), expect, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(zero), [False] * 6 + [True])


@pytest.mark.slow
def test_jit_equals_eager(fx, outs):
    """The un-jitted rollout (everything outside the scan dispatched op by op, the scan body compiled on
    its own) = the one compiled program, on the first step of the RL run (sampled action replayed;
    rewards, log-probs, entropy, states). (jax.disable_jit is 3x slower here for the same check.)"""
    jitted, agent_config = outs["rl"]
    short = dataclasses.replace(agent_config, max_action_len=1)
    replay = fx["arrays"]["rl/sampled_actions"][:1]
    eager = HA.rollout(fx["params"], fx["critic"], fx["batch"], None, env=fx["env"], model_config=fx["config"],
                       agent_config=short, mode="sample", train=False, replay_actions=replay)
    logits_e, logits_j = np.asarray(eager.logits), np.asarray(jitted.logits)[:1]
    np.testing.assert_array_equal(np.isneginf(logits_e), np.isneginf(logits_j))
    finite = np.isfinite(logits_j)
    assert np.max(np.abs(logits_e[finite] - logits_j[finite])) <= 1e-5
    for name in ("actions", "env_actions", "nodes", "view_index", "targets"):
        np.testing.assert_array_equal(np.asarray(getattr(eager, name)), np.asarray(getattr(jitted, name))[:1], name)
    for name in ("states", "log_probs", "entropy", "rewards", "masks"):
        np.testing.assert_allclose(np.asarray(getattr(eager, name)), np.asarray(getattr(jitted, name))[:1],
                                   atol=1e-5, err_msg=name)
    assert abs(float(eager.contrastive_loss) - float(jitted.contrastive_loss)) <= 1e-6
    assert np.isfinite(float(eager.rl_loss)) and float(eager.total) == float(np.sum(jitted.masks[0]))


def test_start_heading_is_snapped(fx, outs):
    """The simulator snaps the start heading: hamt_tiny's episodes have continuous headings (0.5, 2.0,
    4.4 rad) and no start_heading flag, and its recorded trajectories start at the snapped ones (the
    replays check them). HAMT's observations are relative to the camera's view, so the batch with the
    headings already snapped gives the same rollout; under 'unsnapped' (a fixture recorded with the
    continuous heading) only the trajectory's start heading changes, to the continuous one."""
    out, agent_config = outs["argmax"]
    assert agent_config.start_heading == "snapped"
    heads = np.asarray(fx["batch"].heading, np.float64)
    n = fx["meta"].size
    ref = [r["path"][0] for r in json.loads(str(fx["arrays"]["argmax/trajectory"]))]
    assert np.abs(heads[:n] - [r[1] for r in ref]).min() > 0.02   # continuous, off the grid
    snapped = fx["batch"]._replace(heading=np.asarray(heads, np.float32).copy())
    snapped.heading[:n] = [r[1] for r in ref]
    kw = dict(env=fx["env"], model_config=fx["config"], mode="argmax", train=False)
    mine = HA.jit_rollout(fx["params"], fx["critic"], snapped, None, agent_config=agent_config, **kw)
    np.testing.assert_array_equal(np.asarray(mine.logits), np.asarray(out.logits))
    assert HA.trajectories(mine, fx["world"], fx["meta"]) == HA.trajectories(out, fx["world"], fx["meta"])
    assert not np.asarray(out.start_turn).any()
    # 'unsnapped': one step of the lean program is enough (the observations do not depend on it)
    short = dataclasses.replace(agent_config, max_action_len=1, start_heading="unsnapped")
    one = HA.jit_rollout(fx["params"], None, fx["batch"], None, agent_config=short, **kw)
    logits_1, logits_j = np.asarray(one.logits), np.asarray(out.logits)[:1]
    np.testing.assert_array_equal(np.isneginf(logits_1), np.isneginf(logits_j))
    assert np.max(np.abs(logits_1[np.isfinite(logits_j)] - logits_j[np.isfinite(logits_j)])) <= 1e-5
    starts = [t[0] for t in HA.trajectories(one, fx["world"], fx["meta"])]
    assert [s[0] for s in starts] == [r[0] for r in ref] and [s[2] for s in starts] == [r[2] for r in ref]
    np.testing.assert_allclose([s[1] for s in starts], heads[:n], atol=1e-6, rtol=0)
    with pytest.raises(ConfigError, match="start_heading"):
        HA.HamtAgentConfig(start_heading="continuous")


@pytest.fixture(scope="module")
def train_step(fx, outs):
    """One training iteration (feedback 'sample', dropout on): value, gradient and both rollouts."""
    _, agent_config = outs["rl"]
    agent_config = dataclasses.replace(agent_config, feedback="sample", imagination=True)
    params = HA.agent_params(fx["params"], fx["critic"])

    # run once and not a replay (its checks compare outputs of this one program, or are exact):
    # tests/cheap_compile.py's cheap build (the replays above keep the default compilation)
    @functools.partial(jax.jit, compiler_options=CHEAP_COMPILE)
    def step(p, key):
        return jax.value_and_grad(
            lambda q: HA.hamt_loss(q, fx["batch"], key, env=fx["env"], model_config=fx["config"],
                                   agent_config=agent_config, return_rollouts=True), has_aux=True)(p)

    (loss, (metrics, (teacher, sampled))), grads = step(params, jax.random.PRNGKey(3))
    return dict(loss=loss, metrics=metrics, teacher=teacher, sampled=sampled, grads=grads, agent_config=agent_config)


@pytest.mark.slow
def test_hamt_loss_iteration(train_step, fx):
    """Teacher (IL x ml_weight) + sampled A2C rollout, vmapped in one program, dropout on."""
    ts = train_step
    teacher, sampled, m, cfg = ts["teacher"], ts["sampled"], ts["metrics"], ts["agent_config"]
    assert np.isfinite(float(ts["loss"]))
    np.testing.assert_allclose(float(ts["loss"]), float(teacher.loss + sampled.loss), rtol=1e-6)
    np.testing.assert_allclose(float(m["IL_loss"]), float(teacher.il_loss), rtol=1e-6)
    assert float(sampled.il_loss) == 0.0 and float(teacher.rl_loss) == 0.0 and float(teacher.total) == 0.0
    np.testing.assert_allclose(float(m["RL_loss"]), float(sampled.rl_loss), rtol=1e-6)
    # the cosine loss is added in both rollouts (twice per iteration), each with its own dropout
    np.testing.assert_allclose(float(m["contrastive_loss"]),
                               float(teacher.contrastive_loss + sampled.contrastive_loss), rtol=1e-6)
    assert float(teacher.contrastive_loss) > 0 and float(sampled.contrastive_loss) > 0
    # IL weight ml_weight: the teacher's IL loss = sum_t CE_t * ml_weight / B
    B = fx["meta"].size
    np.testing.assert_allclose(float(teacher.il_loss), float(np.sum(teacher.ce)) * cfg.ml_weight / B, rtol=1e-6)
    # teacher forcing follows the ground truth whatever the dropout: the recorded teacher actions
    ref = fx["arrays"]["tf/teacher_actions"]
    np.testing.assert_array_equal(np.asarray(teacher.targets)[: ref.shape[0]], ref)
    np.testing.assert_array_equal(np.asarray(teacher.actions)[: ref.shape[0]], ref)
    assert float(sampled.total) >= B and int(m["sample_steps"]) == int(np.sum(sampled.active))
    assert not bool(m["invalid"]) and not bool(m["target_missing"])


def _paths(tree, prefix=""):
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from _paths(v, f"{prefix}{k}/")
    elif isinstance(tree, (list, tuple)):
        for i, v in enumerate(tree):
            yield from _paths(v, f"{prefix}{i}/")
    else:
        yield prefix.rstrip("/"), tree


@pytest.mark.slow
def test_gradients_finite_and_zero_where_detached(train_step):
    """HAMT_SPEC: the text and history paths are detached (fix_lang_embedding / fix_hist_embedding),
    so they get exactly zero gradient; the token-type table (observation token type 1), observation
    embeddings, cross-modal layers, action head, imagination parts and the critic are trained."""
    grads = dict(_paths(train_step["grads"]))
    assert all(np.isfinite(np.asarray(g)).all() for g in grads.values())
    detached = ("text_embeddings/word/", "text_embeddings/position/", "text_embeddings/norm/", "text_encoder/",
                "history_embeddings/")
    trained = ("text_embeddings/token_type/", "observation_embeddings/", "cross_modal_encoder/", "action_head/",
               "imagination_mlp/", "imagination_type_embedding/", "critic/")
    for name, g in grads.items():
        if name.startswith(detached):
            assert not np.asarray(g).any(), name
    for prefix in trained:
        assert any(np.asarray(g).any() for n, g in grads.items() if n.startswith(prefix)), prefix
    # token type: only row 1 (the observation token type) is used outside the detached text path
    tt = np.asarray(grads["text_embeddings/token_type/embedding"])
    assert not tt[0].any() and tt[1].any()


def test_bad_inputs(fx, outs):
    kw = dict(env=fx["env"], model_config=fx["config"], agent_config=outs["argmax"][1])
    p, c, batch = fx["params"], fx["critic"], fx["batch"]
    with pytest.raises(DataError, match="replay_actions has shape"):
        HA.jit_rollout(p, c, batch, None, mode="sample", train=False, replay_actions=np.zeros((2, 5), np.int32), **kw)
    with pytest.raises(DataError, match="outside the model's vocabulary"):
        HA.jit_rollout(p, c, batch._replace(txt_ids=batch.txt_ids + fx["config"].vocab_size), None, mode="argmax", **kw)
    with pytest.raises(ConfigError, match="mode must be one of"):
        HA.jit_rollout(p, c, batch, None, mode="beam", **kw)
    with pytest.raises(ConfigError, match="needs a PRNG key"):
        HA.jit_rollout(p, c, batch, None, mode="sample", **kw)
    with pytest.raises(ConfigError, match="max_action_steps"):
        HA.jit_rollout(p, c, batch, None, mode="argmax",
                       **{**kw, "agent_config": dataclasses.replace(kw["agent_config"], max_action_len=10_000)})
    with pytest.raises(ConfigError, match="no imagination modules"):
        HA.jit_rollout(p, c, batch, None, mode="argmax",
                       **{**kw, "model_config": dataclasses.replace(fx["config"], imagine=False)})
    with pytest.raises(ConfigError, match="train_rl needs mode 'sample'"):
        HA.jit_rollout(p, c, batch, None, mode="teacher", train=False, train_ml=1.0, train_rl=True, **kw)
    with pytest.raises(DataError, match="World.feature_keys"):
        HA.make_hamt_env(fx["world"], fx["table"][:, :12], fx["config"])
    with pytest.raises(ConfigError, match="normalize_loss"):
        HA.HamtAgentConfig(normalize_loss="mean")
    # a replayed action beyond the candidates cannot raise under jit: check_output names the episode
    bad = np.array(fx["arrays"]["rl/sampled_actions"])
    bad[0, 1] = int(fx["env"].world.cand_nodes.shape[-1]) + 5  # not a candidate, not STOP
    out = HA.jit_rollout(p, c, batch, None, mode="sample", train=False, replay_actions=bad, **kw)
    with pytest.raises(DataError, match=fx["meta"].instr_ids[1]):
        HA.check_output(out, fx["meta"])


@pytest.mark.slow
def test_hamt_loss_teacher_feedback(fx, outs):
    """train(feedback='teacher'): one teacher rollout, IL x teacher_weight + cosine, no RL (no critic)."""
    _, agent_config = outs["tf"]
    agent_config = dataclasses.replace(agent_config, feedback="teacher", teacher_weight=0.7)
    params = HA.agent_params(fx["params"], fx["critic"])
    loss, (m, (teacher, sampled)) = HA.hamt_loss(params, fx["batch"], jax.random.PRNGKey(5), env=fx["env"],
                                                 model_config=fx["config"], agent_config=agent_config,
                                                 return_rollouts=True)
    assert sampled is None and float(m["RL_loss"]) == 0.0 and float(m["total"]) == 0.0
    B = fx["meta"].size
    np.testing.assert_allclose(float(teacher.il_loss), float(np.sum(teacher.ce)) * 0.7 / B, rtol=1e-6)
    np.testing.assert_allclose(float(loss), float(teacher.il_loss + teacher.contrastive_loss), rtol=1e-6)
    ref = fx["arrays"]["tf/teacher_actions"]
    np.testing.assert_array_equal(np.asarray(teacher.actions)[: ref.shape[0]], ref)
