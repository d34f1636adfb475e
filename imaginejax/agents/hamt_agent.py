"""The HAMT-Imagine agent (``Seq2SeqCMTAgent.rollout`` of VLN-Imagine's HAMT) as one compiled program.

Public API (the train loop codes against it):

  HamtAgentConfig             frozen dataclass of the original's run args: max_action_len, ml_weight,
                              teacher_weight, cosine_weight, entropy_weight, critic_weight, gamma,
                              normalize_loss, feedback, feat_dropout, critic_dropout, imagination,
                              concat_imagine_with, success_distance, ndtw_threshold, start_heading
  HamtEnv(world, view_feats)  the device-resident world (environment.WorldArrays) + the (R, 36, D) view
                              features in ``World.feature_keys`` row order; build it with
                              make_hamt_env(world, view_feats, model_config)
  agent_params(vln_bert, critic) -> params     ONE pytree: the VLN-BERT params at the top level (the
  split_agent_params(params) -> (vln_bert, critic)   names the three-stage optimizer's groups expect)
                              plus ``params['critic']`` (the optimizer's critic group, lr 1e-5 in every
                              stage: critic_pattern r"^critic/")
  rollout(params, critic_params, batch, rng, *, env, model_config, agent_config, mode, train=None,
          train_ml=None, train_rl=None, replay_actions=None) -> HamtRolloutOutput
                              mode 'teacher' | 'argmax' | 'sample'; pure. Mode, IL weight and RL switch
                              are traced values: ``jit_rollout`` compiles once per (batch shapes,
                              configs, train, critic given or None) for every mode / loss combination.
                              Evaluation: jit_rollout(vln_bert, None, ..., mode='argmax') (no critic:
                              the lean program, without the RL part)
  hamt_loss(params, batch, rng, *, env, model_config, agent_config, sample_batch=None,
            return_rollouts=False) -> (scalar loss, metrics dict)
                              one ``train(feedback=agent_config.feedback)`` iteration: 'sample' = a
                              teacher rollout (IL x ml_weight) + a sampled A2C rollout; 'teacher' = one
                              teacher rollout (IL x teacher_weight); each rollout adds cosine_weight x
                              the alignment loss. ``params`` = agent_params(vln_bert, critic). Both
                              rollouts of a 'sample' iteration run as ONE vmapped program when the
                              two batches have the same shapes.
  begin_episodes(params, batch, keys, *, env, cfg, agent_config) -> (HamtEpisodes, HamtStepState, align_loss, starts)
  navigation_step(params, episodes, state, t, key, replay_t, mode_code, use_ml, train_rl, *, env, cfg,
                  agent_config, train, with_rl) -> (state, step outputs)
                              the two pieces a rollout is made of: once per episode, then one step of
                              every episode (t shared by the batch, or one per episode: continuous
                              batching, imaginejax/agents/continuous.py)
  trajectories(output, world, meta) / predictions(output, world, meta)   host-side decoding
  check_output(output, meta)  DataError for impossible moves, teacher targets off the candidates and
                              moves that do not change the distance to the goal (the original raises)

One rollout = language + imagine + align once, the history [CLS] (``begin_episodes``), then ``lax.scan``
over ``max_action_len`` steps (``navigation_step``) of: observe_hamt -> visual pass (navigate; the critic state
txt[:, 0] * hist[:, 0]) -> teacher target (``_teacher_action``: the candidate of gt_path[t + 1], STOP
at the end of the ground-truth path, -100 once ended) -> action (teacher / argmax / categorical sample,
or ``replay_actions``) -> the history token of the chosen action (position t, the action's angle
feature, zeros for STOP) -> env move -> (train_rl) reward. The original breaks out of the loop when
every episode has ended; here the remaining steps run with every episode ended, which adds nothing
(ended episodes do not move, their history does not grow, their rewards and masks are 0).

A2C (train_rl, as the original): reward on STOP +2 + 2 nDTW if the distance to the goal is < 3 m else
-2; on a move +-1 by the sign of the distance decrease plus the nDTW change, minus 2 (1 - last_dist)
when last_dist <= 1 and the move goes away from the goal; 0 once ended. An extra visual pass after the
last step gives ``last_h``; R starts from critic(last_h) (detached) for episodes not ended, then
backwards R = gamma R + r_t, A = (R - v_t) detached with v_t = critic(h_t) (h_t NOT detached, so the
critic loss also trains the VLN-BERT); RL loss = sum_t [-log p(a_t) A m + critic_weight (R - v)^2 m
- entropy_weight H m] / sum(m) (normalize_loss 'total'). log p and H use torch's
``Categorical(probs)`` (probabilities clamped to [eps, 1 - eps] inside the log).

The RL part (rewards, extra visual pass, critic) is compiled whenever critic params are given and
switched by a traced flag (its masks are 0 otherwise, so it adds exactly 0 and no gradient); pass
``critic_params=None`` for a lean evaluation program without it.

Dropout: ``rng=None`` (or ``train=False``) is evaluation mode. In training every dropout of the model
runs, including drop_env (feat_dropout) on the image features and the critic's dropout.
"""
from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from imaginejax.agents.batching import AgentBatch, BatchMeta, same_shapes
from imaginejax.agents.duet_agent import (IGNORE_ID, across_batch_any, check_token_ids, checked_view_table,
                                         cross_entropy_sum, episode_geometry)
from imaginejax.env import environment as E
from imaginejax.env import graphs as G
from imaginejax.errors import ConfigError, DataError
from imaginejax.models import hamt

MODES = ("teacher", "argmax", "sample")
FEEDBACKS = ("sample", "teacher")
NORMALIZE_LOSS = ("total", "batch", "none")
CRITIC_KEY = "critic"
# torch.distributions.Categorical(probs) clamps probabilities to [eps, 1 - eps] before the log.
_PROB_EPS = float(np.finfo(np.float32).eps)


@dataclasses.dataclass(frozen=True)
class HamtAgentConfig:
    """Run options of the agent (the original's argparse args, R2R script values). Hashable: static."""

    max_action_len: int = 15          # --max_action_len 15
    ml_weight: float = 0.2            # IL weight of the teacher rollout in a 'sample' iteration
    teacher_weight: float = 1.0       # IL weight under feedback 'teacher'
    cosine_weight: float = 0.5        # alignment loss weight, added once per rollout
    entropy_weight: float = 0.01      # --entropy_loss_weight
    critic_weight: float = 0.5        # the 1/2 of the 1/2 L2 critic loss
    gamma: float = 0.9
    normalize_loss: str = "total"     # total | batch | none
    feedback: str = "sample"          # train(feedback=...): 'sample' (IL + A2C) | 'teacher' (IL only)
    feat_dropout: float = 0.4         # drop_env on image features (training only)
    critic_dropout: float = 0.5       # --dropout: the critic's dropout
    imagination: bool = True          # imagine_enc_pano at run time (False: plain HAMT, same weights)
    concat_imagine_with: str | None = None  # 'language' | 'visual'; None: the model config's
    success_distance: float = 3.0     # the reward's "dist < 3" (metres)
    ndtw_threshold: float = 3.0       # cal_dtw threshold
    # Model behaviour, as DUET's AgentConfig.start_heading: 'snapped' (the simulator snaps the start
    # heading to the 30 deg grid) or 'unsnapped' (a fixture recorded with the continuous start heading).
    # HAMT's observation is relative to the camera's view (always snapped), so it changes only the start
    # heading the trajectory reports.
    start_heading: str = "snapped"

    def __post_init__(self):
        if self.max_action_len < 1:
            raise ConfigError(f"HamtAgentConfig.max_action_len must be >= 1, got {self.max_action_len}")
        if self.normalize_loss not in NORMALIZE_LOSS:
            raise ConfigError(f"HamtAgentConfig.normalize_loss must be one of {NORMALIZE_LOSS}, "
                              f"got {self.normalize_loss!r}")
        if self.feedback not in FEEDBACKS:
            raise ConfigError(f"HamtAgentConfig.feedback must be one of {FEEDBACKS}, got {self.feedback!r}")
        if self.concat_imagine_with not in (None,) + hamt.CONCAT_IMAGINE_WITH:
            raise ConfigError(f"HamtAgentConfig.concat_imagine_with must be None or one of "
                              f"{hamt.CONCAT_IMAGINE_WITH}, got {self.concat_imagine_with!r}")
        for name in ("feat_dropout", "critic_dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ConfigError(f"HamtAgentConfig.{name} must be in [0, 1), got {getattr(self, name)}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ConfigError(f"HamtAgentConfig.gamma must be in [0, 1], got {self.gamma}")
        if self.start_heading not in E.START_HEADINGS:
            raise ConfigError(f"HamtAgentConfig.start_heading must be snapped | unsnapped, got {self.start_heading!r}")


class HamtEnv(NamedTuple):
    """Device-resident environment: world arrays + the (R, 36, D) view-feature table."""

    world: E.WorldArrays
    view_feats: jax.Array


def make_hamt_env(world: E.World, view_feats, model_config: hamt.HAMTConfig | None = None) -> HamtEnv:
    """A :class:`HamtEnv` from the host world and its feature table (rows in ``World.feature_keys``
    order), checking the table's shape against the world (and the model's image_feat_size)."""
    return HamtEnv(world.arrays, checked_view_table(world, view_feats, model_config, "make_hamt_env"))


# ------------------------------------------------------------------------------------- params


def agent_params(vln_bert: dict, critic: dict) -> dict:
    """The one parameter tree of the agent: VLN-BERT params at the top level + ``'critic'``."""
    if CRITIC_KEY in vln_bert:
        raise ConfigError(f"agent_params: the VLN-BERT params already have a {CRITIC_KEY!r} entry")
    return {**vln_bert, CRITIC_KEY: critic}


def split_agent_params(params: dict) -> tuple[dict, dict]:
    """(VLN-BERT params, critic params) of an :func:`agent_params` tree."""
    if CRITIC_KEY not in params:
        raise ConfigError(f"the agent params have no {CRITIC_KEY!r} entry (build them with agent_params)")
    return {k: v for k, v in params.items() if k != CRITIC_KEY}, params[CRITIC_KEY]


# ------------------------------------------------------------------------------------- outputs


class HamtRolloutOutput(NamedTuple):
    """Per-step arrays have a leading T = max_action_len axis; O = candidates + 36 observation slots."""

    logits: jax.Array        # (T, B, O) act_logits (-inf on nav type 0: other views / padding)
    targets: jax.Array       # (T, B) int32 teacher targets (candidate, ncand = STOP, -100 ignored)
    actions: jax.Array       # (T, B) int32 chosen index a_t (teacher target / argmax / sample)
    env_actions: jax.Array   # (T, B) int32 candidate moved to, -1 = STOP / ignore / ended
    active: jax.Array        # (T, B) bool not ended before the step
    ce: jax.Array            # (T,) CrossEntropy(ignore -100, reduction sum) over the batch
    states: jax.Array        # (T, B, H) critic input h_t = txt[:, 0] * hist[:, 0]
    nodes: jax.Array         # (T, B) int32 node after the step
    view_index: jax.Array    # (T, B) int32 camera view after the step
    moved: jax.Array         # (T, B) bool the step moved the agent (one trajectory entry)
    history: jax.Array       # (B, T + 1, H) history tokens [CLS, h_0, ...] (valid: < hist_lens)
    hist_lens: jax.Array     # (B,) int32 after the last step
    step_hist_lens: jax.Array  # (T, B) int32 hist_lens of the visual pass of each step
    start_node: jax.Array    # (B,) int32
    start_view: jax.Array    # (B,) int32 start view (the snapped heading)
    start_turn: jax.Array    # (B,) float32 start heading (environment.start_angles) minus the start view's: 0 when snapped
    final_node: jax.Array    # (B,) int32
    ended: jax.Array         # (B,) bool stopped within max_action_len
    invalid: jax.Array       # (B,) bool an impossible move was requested
    target_missing: jax.Array  # (B,) bool (IL rollouts) gt_path[t + 1] is not a candidate
    zero_move: jax.Array     # (B,) bool (RL) a move did not change the distance (the original raises)
    # A2C (zeros unless train_rl)
    log_probs: jax.Array     # (T, B) log p(a_t)
    entropy: jax.Array       # (T, B) entropy of the policy per item
    entropy_log: jax.Array   # (T,) sum over the real items (the original's logs['entropy'], unmasked)
    rewards: jax.Array       # (T, B)
    masks: jax.Array         # (T, B) float32
    returns: jax.Array       # (T, B) discounted returns R_t
    values: jax.Array        # (T, B) critic(h_t)
    last_state: jax.Array    # (B, H) last_h: the critic state of the extra visual pass after the last step
    last_value: jax.Array    # (B,) critic(last_h) (detached)
    policy_loss: jax.Array   # (T,) sum_b -log p A m, in forward time order (the logs are reversed)
    critic_loss: jax.Array   # (T,) critic_weight * sum_b (R - v)^2 m
    entropy_loss: jax.Array  # (T,) -entropy_weight * sum_b H m
    total: jax.Array         # () sum of the masks
    rl_loss: jax.Array       # () (policy + critic + entropy terms) / normaliser
    il_loss: jax.Array       # () sum_t ce_t * train_ml / B (0 when train_ml is None)
    align_loss: jax.Array    # () unweighted cosine alignment loss (0 without imaginations)
    contrastive_loss: jax.Array  # () cosine_weight * align_loss
    loss: jax.Array          # () il_loss + rl_loss + contrastive_loss
    # only from a rollout run with ``attention=True`` (None otherwise), see ``ATTENTION_FIELDS``
    attention: Any = None


# ``HamtRolloutOutput.attention`` of a rollout with ``attention=True``: per step (leading T axis) the
# x-layers' cross-attention in both directions and the step's observation tokens; once per episode the
# language stream the cross-attention reads. Ll = L + K (text, then imaginations: 'language'
# concatenation), Lv = T + 1 + O (history [CLS, h_0, ..., h_{T-1}], then the O observation slots).
ATTENTION_FIELDS = {
    "visn_to_lang": "(T, layers, B, heads, Lv, Ll) history + observation tokens over text + imaginations",
    "lang_to_visn": "(T, layers, B, heads, Ll, Lv) text + imagination tokens over history + observations",
    "ob_masks": "(T, B, O) valid observation slots (candidates, [stop], the other views)",
    "cand_nodes": "(T, B, C) node of each navigable candidate (observation slot c < count), -1 padded",
    "cand_count": "(T, B) navigable candidates; slot count is [stop]",
    "txt_embeds": "(B, L, H) the language output",
    "txt_masks": "(B, L)",
    "imagine_embeds": "(B, K, H) the aligned imagination tokens",
    "imagine_masks": "(B, K)",
}


# ------------------------------------------------------------------------------------- pieces


def teacher_targets(cands: E.Candidates, node, t, gt_path, gt_len, ended):
    """``_teacher_action`` with ``_teacher_path_action(t)`` (t: () or (B,)): the teacher viewpoint is gt_path[t + 1]
    (t < len - 1) or the current viewpoint; its candidate index, ncand (STOP) when it is the current
    viewpoint, -100 once ended. Returns (targets, missing): missing = the teacher viewpoint is neither
    a candidate nor the current viewpoint (the original asserts)."""
    t = jnp.broadcast_to(t, node.shape)   # () shared by the batch, or (B,) one step per episode
    nxt = jnp.take_along_axis(gt_path, jnp.minimum(t + 1, gt_path.shape[1] - 1)[:, None], 1)[:, 0]
    teacher_vp = jnp.where(t < gt_len - 1, nxt, node)
    hits = (cands.nodes == teacher_vp[:, None]) & cands.mask
    found = hits.any(-1)
    stop = teacher_vp == node
    tgt = jnp.where(found, jnp.argmax(hits, -1), jnp.where(stop, cands.count, IGNORE_ID))
    tgt = jnp.where(ended, IGNORE_ID, tgt).astype(jnp.int32)
    return tgt, ~ended & ~found & ~stop


def categorical_log_probs(logits):
    """log of torch ``Categorical(softmax(logits))`` probabilities: log(clamp(p, eps, 1 - eps))."""
    p = jax.nn.softmax(logits, -1)
    return p, jnp.log(jnp.clip(p, _PROB_EPS, 1.0 - _PROB_EPS))


def categorical_entropy(probs, log_probs):
    """``Categorical(probs).entropy()`` from ``categorical_log_probs``: 0 for the -inf (non-navigable) logits
    (p = 0 there)."""
    return -jnp.sum(log_probs * probs, -1)


def _dtw_row(prev, cost):
    """One new row of the DTW matrix (``cal_dtw``) for one more predicted viewpoint:
    cur[0] = inf, cur[j] = cost[j - 1] + min(prev[j], cur[j - 1], prev[j - 1])."""
    cols = [jnp.full(prev.shape[:1], jnp.inf, prev.dtype)]
    for j in range(1, prev.shape[1]):
        best = jnp.minimum(jnp.minimum(prev[:, j], cols[-1]), prev[:, j - 1])
        cols.append(cost[:, j - 1] + best)
    return jnp.stack(cols, 1)


def _dtw_cost(world: E.WorldArrays, scan, node, gt_path):
    d = world.distances[scan[:, None], node[:, None], jnp.maximum(gt_path, 0)]
    return jnp.where(gt_path >= 0, d, 0.0)  # padded reference columns are never read


def _ndtw(row, gt_len, threshold):
    dtw = jnp.take_along_axis(row, gt_len[:, None], 1)[:, 0]
    return jnp.exp(-dtw / (threshold * jnp.maximum(gt_len, 1).astype(row.dtype)))


def step_rewards(dist, last_dist, ndtw, last_ndtw, stop, ended_before, success_distance: float):
    """The original's per-step reward (see the module docstring) and whether a move left the distance
    unchanged (the original raises 'The action doesn't change the move')."""
    stop_r = jnp.where(dist < success_distance, 2.0 + ndtw * 2.0, -2.0)
    decrease = -(dist - last_dist)
    ndtw_reward = ndtw - last_ndtw
    move_r = jnp.where(decrease > 0.0, 1.0 + ndtw_reward, -1.0 + ndtw_reward)
    miss = (last_dist <= 1.0) & (dist - last_dist > 0.0)
    move_r = jnp.where(miss, move_r - (1.0 - last_dist) * 2.0, move_r)
    reward = jnp.where(ended_before, 0.0, jnp.where(stop, stop_r, move_r))
    zero = ~ended_before & ~stop & (decrease == 0.0)
    return reward.astype(jnp.float32), zero


# ------------------------------------------------------------------------------------- rollout


def _run_model_config(model_config: hamt.HAMTConfig, agent_config: HamtAgentConfig) -> hamt.HAMTConfig:
    """The model config of this run: the agent's dropouts and concatenation point (run args)."""
    kw = dict(feat_dropout=agent_config.feat_dropout, critic_dropout=agent_config.critic_dropout)
    if agent_config.concat_imagine_with is not None:
        kw["concat_imagine_with"] = agent_config.concat_imagine_with
    return dataclasses.replace(model_config, **kw)


def _check_static(model_config, agent_config, mode) -> None:
    if mode not in MODES:
        raise ConfigError(f"rollout mode must be one of {MODES}, got {mode!r}")
    if not isinstance(agent_config, HamtAgentConfig):
        raise ConfigError(f"agent_config must be a HamtAgentConfig, got {type(agent_config).__name__}")
    if not isinstance(model_config, hamt.HAMTConfig):
        raise ConfigError(f"model_config must be a HAMTConfig, got {type(model_config).__name__}")
    if agent_config.imagination and not model_config.imagine:
        raise ConfigError("HamtAgentConfig.imagination is on but the model has no imagination modules "
                          "(HAMTConfig.imagine is False)")
    if agent_config.max_action_len > model_config.max_action_steps:
        raise ConfigError(f"max_action_len {agent_config.max_action_len} exceeds the history position table "
                          f"(max_action_steps {model_config.max_action_steps})")


def _check_batch(batch: AgentBatch, model_config, agent_config, replay_actions) -> None:
    """Host-side checks of concrete inputs (a traced batch is the caller's responsibility)."""
    check_token_ids(batch, model_config)
    B = np.shape(batch.txt_ids)[0]
    for name in ("scan", "start", "heading", "gt_len", "item_mask"):
        if np.shape(getattr(batch, name)) != (B,):
            raise DataError(f"rollout: batch.{name} has shape {np.shape(getattr(batch, name))}, expected ({B},)")
    if agent_config.imagination:
        feats = np.shape(batch.imagine_feats)
        if len(feats) != 3 or feats[0] != B or feats[2] != model_config.hidden_size:
            raise DataError(f"rollout: batch.imagine_feats has shape {feats}, expected ({B}, K, "
                            f"{model_config.hidden_size}) (bypass imagination tokens have the hidden size)")
        if np.shape(batch.np_token_counts) != (B, feats[1], np.shape(batch.txt_ids)[1]):
            raise DataError(f"rollout: batch.np_token_counts has shape {np.shape(batch.np_token_counts)}, "
                            f"expected {(B, feats[1], np.shape(batch.txt_ids)[1])}")
    if replay_actions is not None:
        shape = np.shape(replay_actions)
        if len(shape) != 2 or shape[1] != B or not 1 <= shape[0] <= agent_config.max_action_len:
            raise DataError(f"rollout: replay_actions has shape {shape}, expected (S, {B}) with "
                            f"1 <= S <= max_action_len={agent_config.max_action_len}")
        if not isinstance(replay_actions, jax.core.Tracer) and np.min(np.asarray(replay_actions)) < 0:
            raise DataError("rollout: replay_actions must be observation slot indices >= 0")


def _defaults(agent_config, mode, train, train_rl, critic_params):
    train = (mode != "argmax") if train is None else bool(train)
    train_rl = (mode == "sample" and critic_params is not None) if train_rl is None else bool(train_rl)
    if train_rl and mode != "sample":
        # the original switches RL off for teacher / argmax feedback
        raise ConfigError(f"train_rl needs mode 'sample' (the original disables RL for {mode!r})")
    if train_rl and critic_params is None:
        raise ConfigError("rollout(train_rl=True) needs the critic params")
    return train, train_rl


def _prepare(params, critic_params, batch, rng, *, model_config, agent_config, mode, train, train_ml, train_rl,
             replay_actions):
    """Host-side checks and defaults; the traced arguments of `_rollout` after (params, critic, batch)."""
    _check_static(model_config, agent_config, mode)
    train, train_rl = _defaults(agent_config, mode, train, train_rl, critic_params)
    _check_batch(batch, model_config, agent_config, replay_actions)
    if rng is None:
        if train or (mode == "sample" and replay_actions is None):
            raise ConfigError(f"rollout(mode={mode!r}, train={train}) needs a PRNG key")
        rng = jax.random.PRNGKey(0)  # unused: no dropout, no sampling
    replay = _pad_replay(replay_actions, agent_config.max_action_len, np.shape(batch.txt_ids)[0])
    flags = dict(mode_code=np.int32(MODES.index(mode)), train_ml=np.float32(0.0 if train_ml is None else train_ml),
                 use_ml=np.bool_(train_ml is not None), train_rl=np.bool_(train_rl))
    return rng, replay, flags, train


def rollout(
    params,
    critic_params,
    batch: AgentBatch,
    rng,
    *,
    env: HamtEnv,
    model_config: hamt.HAMTConfig,
    agent_config: HamtAgentConfig,
    mode: str,
    train: bool | None = None,
    train_ml: float | None = None,
    train_rl: bool | None = None,
    replay_actions=None,
) -> HamtRolloutOutput:
    """One batched HAMT-Imagine rollout (see the module docstring). Pure and traceable.

    params / critic_params: the VLN-BERT and critic params (critic_params may be None unless train_rl).
    rng: PRNG key; None = evaluation mode (allowed unless train or mode 'sample' without replay).
    train: dropout on; default on for teacher / sample, off for argmax.
    train_ml: IL weight, None = no IL loss (the original's ``train_ml=None``).
    train_rl: A2C; default True for 'sample' when critic params are given.
    replay_actions: (S, B) int, S <= max_action_len: the actions of the first S steps instead of
      sampling (replays a recorded rollout); later steps are sampled.
    """
    rng, replay, flags, train = _prepare(params, critic_params, batch, rng, model_config=model_config,
                                         agent_config=agent_config, mode=mode, train=train, train_ml=train_ml,
                                         train_rl=train_rl, replay_actions=replay_actions)
    return _rollout(params, critic_params, batch, rng, replay, **flags, env=env, model_config=model_config,
                    agent_config=agent_config, train=train)


def _pad_replay(replay_actions, T: int, B: int):
    """(T, B) int32: the replayed actions, -1 where the step samples."""
    if replay_actions is None:
        return jnp.full((T, B), -1, jnp.int32)
    r = jnp.asarray(replay_actions, jnp.int32)
    return jnp.concatenate([r, jnp.full((T - r.shape[0], B), -1, jnp.int32)], 0)


# The outputs of a skipped step (every episode ended): what an ended episode's step outputs, with no logits.
_SKIPPED_FILL = {"logits": -jnp.inf, "targets": IGNORE_ID, "actions": 0, "env_actions": -1,
                 "attn_cand_nodes": -1}


class HamtEpisodes(NamedTuple):
    """What a rollout computes once per episode and every step reads: the language output, the aligned
    imaginations (None without) and the episode's geometry. Every leaf has the batch as its first axis."""

    txt: jax.Array                  # (B, L, H) language output
    txt_masks: jax.Array            # (B, L) bool
    imag: jax.Array | None          # (B, K, H) aligned imagination tokens
    imag_masks: jax.Array | None    # (B, K) bool
    scan: jax.Array                 # (B,) int32
    gt_path: jax.Array              # (B, P) int32
    gt_len: jax.Array               # (B,) int32
    goal: jax.Array                 # (B,) int32 goal node


class HamtStepState(NamedTuple):
    """What changes from step to step; every leaf has the batch as its first axis."""

    env: E.State
    history: jax.Array      # (B, T + 1, H) [CLS, h_0, ...]
    hist_lens: jax.Array    # (B,) int32
    last_dist: jax.Array    # (B,) reward shaping: the distance to the goal before the step
    last_ndtw: jax.Array    # (B,) and the nDTW of the trajectory so far
    dtw_row: jax.Array      # (B, P + 1) the DTW row of the trajectory so far
    missing: jax.Array      # (B,) bool a teacher target was off the candidates (IL)
    zero_move: jax.Array    # (B,) bool a move did not change the distance (RL)


def begin_episodes(params, batch: AgentBatch, keys, *, env: HamtEnv, cfg: hamt.HAMTConfig,
                   agent_config: HamtAgentConfig):
    """Once per episode: language, imaginations + alignment, the history [CLS], the reset environment.
    keys: (r_lang, r_imag, r_align, r_cls) dropout keys, or None (evaluation). Returns (HamtEpisodes,
    HamtStepState, align_loss, (start_node, start_view, start_turn))."""
    r_lang, r_imag, r_align, r_cls = (None,) * 4 if keys is None else keys
    W = env.world
    T = agent_config.max_action_len
    item_mask, scan, gt_path, gt_len, goal = episode_geometry(batch)
    B = item_mask.shape[0]
    txt_masks = jnp.asarray(batch.txt_masks, bool)
    txt = hamt.encode_language(params, jnp.asarray(batch.txt_ids, jnp.int32), txt_masks, config=cfg, rng=r_lang)
    align_loss = jnp.zeros((), txt.dtype)
    imag = imag_masks = None
    if agent_config.imagination:
        imag_masks = jnp.asarray(batch.imagine_masks, bool)
        imag = hamt.embed_imagination(params, jnp.asarray(batch.imagine_feats, txt.dtype), imag_masks,
                                      config=cfg, rng=r_imag)
        if cfg.alignment:
            imag, align_loss = hamt.align_imagination(params, txt, imag, imag_masks,
                                                      jnp.asarray(batch.np_token_counts), config=cfg, rng=r_align)
    # one dropout mask for the batch: the original expands the (1, H) [CLS] after its dropout
    cls = jnp.broadcast_to(hamt.history_cls(params, config=cfg, rng=r_cls), (B, cfg.hidden_size))
    history = jnp.zeros((B, T + 1, cfg.hidden_size), txt.dtype).at[:, 0].set(cls)
    hist_lens = jnp.ones((B,), jnp.int32)

    st = E.reset(W, scan, jnp.asarray(batch.start, jnp.int32), jnp.asarray(batch.heading, jnp.float32))
    st = st._replace(ended=~item_mask)
    start_turn = E.start_angles(st, batch.heading, agent_config.start_heading)[0] - E.camera_angles(st)[0]

    # reward shaping state: distance to the goal and the DTW row of the trajectory so far
    P = gt_path.shape[1]
    dtw0 = jnp.concatenate([jnp.zeros((B, 1)), jnp.full((B, P), jnp.inf)], 1).astype(jnp.float32)
    dtw_row = _dtw_row(dtw0, _dtw_cost(W, scan, st.node, gt_path))
    state = HamtStepState(env=st, history=history, hist_lens=hist_lens, last_dist=W.distances[scan, st.node, goal],
                          last_ndtw=_ndtw(dtw_row, gt_len, agent_config.ndtw_threshold), dtw_row=dtw_row,
                          missing=jnp.zeros((B,), bool), zero_move=jnp.zeros((B,), bool))
    ep = HamtEpisodes(txt=txt, txt_masks=txt_masks, imag=imag, imag_masks=imag_masks, scan=scan, gt_path=gt_path,
                      gt_len=gt_len, goal=goal)
    return ep, state, align_loss, (st.node, st.view_index, start_turn)


def _per_item(flag, leaf):
    """A (B,) flag broadcast against a (B, ...) leaf."""
    return flag.reshape(flag.shape + (1,) * (leaf.ndim - 1))


def navigation_step(params, ep: HamtEpisodes, state: HamtStepState, t, key, replay_t, mode_code, use_ml, train_rl, *,
                    env: HamtEnv, cfg: hamt.HAMTConfig, agent_config: HamtAgentConfig, train: bool,
                    with_rl: bool, attention: bool = False):
    """One step of every episode: observe -> visual pass -> teacher target -> action -> history token ->
    move -> (with_rl) reward. t: the step, () shared by the batch or (B,) one per episode (continuous
    batching); t == max_action_len is the extra RL iteration (visual pass only, nothing changes).
    key: the step's PRNG key (sampling; dropout when train). Returns (state, per-step outputs)."""
    W, view_feats = env.world, env.view_feats
    T = agent_config.max_action_len
    st, history, hist_lens = state.env, state.history, state.hist_lens
    B = hist_lens.shape[0]
    t = jnp.broadcast_to(jnp.asarray(t, jnp.int32), (B,))
    is_teacher, is_argmax = mode_code == 0, mode_code == 1
    k_nav, k_hist, k_sample = jax.random.split(key, 3)
    if not train:
        k_nav = k_hist = None
    bootstrap = t == T  # the extra RL iteration: visual pass only
    lens_before = hist_lens
    ended = st.ended | bootstrap
    o = E.observe_hamt(W, view_feats, st, cfg.angle_feat_size)
    out = hamt.navigate(params, ep.txt, ep.txt_masks, history, hist_lens, o.ob_img_feats, o.ob_ang_feats,
                        o.ob_nav_types, o.ob_masks, ep.imag, ep.imag_masks, config=cfg, rng=k_nav,
                        return_attention=attention)
    logits = out["act_logits"]
    targets, miss = teacher_targets(o.candidates, st.node, t, ep.gt_path, ep.gt_len, ended)
    missing = state.missing | (miss & use_ml)
    ce = cross_entropy_sum(logits, targets)

    frozen = jax.lax.stop_gradient(logits)
    greedy = jnp.argmax(frozen, -1).astype(jnp.int32)
    sampled = jax.random.categorical(k_sample, frozen, -1).astype(jnp.int32)
    sampled = jnp.where(replay_t >= 0, replay_t, sampled)
    actions = jnp.where(is_teacher, targets, jnp.where(is_argmax, greedy, sampled))
    count = o.candidates.count
    env_a = jnp.where((actions == count) | (actions == IGNORE_ID) | ended, -1, actions)

    # the history token of step t: the view faced, the chosen candidate's angle (zeros for STOP)
    slot = jnp.clip(env_a, 0, o.cand_ang_feats.shape[1] - 1)
    act_ang = jnp.take_along_axis(o.cand_ang_feats, slot[:, None, None], 1)[:, 0]
    act_ang = jnp.where((env_a >= 0)[:, None], act_ang, 0.0)
    position = jnp.minimum(t, T - 1)
    token = hamt.embed_history_step(params, o.hist_img_feats, act_ang, o.pano_img_feats, o.pano_ang_feats,
                                    position, config=cfg, rng=k_hist)
    # the token goes to history slot position + 1 of its own episode
    at = jnp.arange(history.shape[1])[None, :] == (position + 1)[:, None]
    updated = jnp.where(at[:, :, None], token[:, None], history)
    history = jnp.where(_per_item(bootstrap, history), history, updated)
    hist_lens = hist_lens + (~ended).astype(jnp.int32)  # the stop step's token is counted

    new = E.step(W, st, env_a)
    new = jax.tree.map(lambda a, b: jnp.where(_per_item(bootstrap, a), a, b), st, new)
    moved = new.node != st.node
    stop = env_a < 0

    ys = {"logits": logits, "targets": targets, "actions": actions, "env_actions": env_a,
          "active": ~ended, "step_hist_lens": lens_before, "ce": ce,
          "states": out["states"], "nodes": new.node,
          "view_index": new.view_index, "moved": moved}
    if attention:
        ys.update(attn_visn_to_lang=out["attention"]["visn_to_lang"],
                  attn_lang_to_visn=out["attention"]["lang_to_visn"], attn_ob_masks=o.ob_masks,
                  attn_cand_nodes=jnp.where(o.candidates.mask, o.candidates.nodes, -1),
                  attn_cand_count=o.candidates.count)
    last_dist, last_ndtw, dtw_row, zero_move = state.last_dist, state.last_ndtw, state.dtw_row, state.zero_move
    if with_rl:
        dtw_row = jnp.where(moved[:, None], _dtw_row(dtw_row, _dtw_cost(W, ep.scan, new.node, ep.gt_path)), dtw_row)
        dist = W.distances[ep.scan, new.node, ep.goal]
        ndtw = _ndtw(dtw_row, ep.gt_len, agent_config.ndtw_threshold)
        reward, zero = step_rewards(dist, last_dist, ndtw, last_ndtw, stop, ended, agent_config.success_distance)
        zero_move = zero_move | (zero & train_rl)
        probs, logp_all = categorical_log_probs(logits)
        logp = jnp.take_along_axis(logp_all, jnp.clip(actions, 0)[:, None], 1)[:, 0]
        ent = categorical_entropy(probs, logp_all)
        # masks are 0 unless RL is on: the A2C terms are then exactly 0, with zero gradient
        ys.update(rewards=reward * train_rl, masks=(~ended & train_rl).astype(jnp.float32), log_probs=logp,
                  entropy=ent)
        last_dist, last_ndtw = dist, ndtw
    state = HamtStepState(env=new, history=history, hist_lens=hist_lens, last_dist=last_dist, last_ndtw=last_ndtw,
                          dtw_row=dtw_row, missing=missing, zero_move=zero_move)
    return state, ys


def _rollout(params, critic_params, batch: AgentBatch, rng, replay, mode_code, train_ml, use_ml, train_rl, *,
             env: HamtEnv, model_config: hamt.HAMTConfig, agent_config: HamtAgentConfig,
             train: bool, attention: bool = False) -> HamtRolloutOutput:
    """The rollout with the mode (index into MODES), the IL weight, IL on/off and RL on/off as traced
    scalars: ``begin_episodes``, then ``navigation_step`` scanned over the steps, then (RL) A2C. The RL
    machinery exists when critic_params is not None (static: the pytree structure).
    attention (static): the output's ``attention`` holds ``ATTENTION_FIELDS`` (None without)."""
    with_rl = critic_params is not None
    cfg = _run_model_config(model_config, agent_config)
    T = agent_config.max_action_len
    item_mask = jnp.asarray(batch.item_mask, bool)
    B = item_mask.shape[0]

    keys = jax.random.split(rng, 8)
    r_lang, r_imag, r_align, r_cls, r_critic, r_last_critic, r_steps, _ = keys
    if not train:
        r_critic = r_last_critic = None
    # With RL the scan runs one extra iteration T whose visual pass is the bootstrap's last_h (one copy
    # of the model in the program); that iteration takes no action and changes nothing.
    n_iter = T + 1 if with_rl else T
    step_keys = jax.random.split(r_steps, n_iter)
    ep, carry, align_loss, (start_node, start_view, start_turn) = begin_episodes(
        params, batch, (r_lang, r_imag, r_align, r_cls) if train else None, env=env, cfg=cfg,
        agent_config=agent_config)

    def step(carry, xs):
        t, key, replay_t = xs
        return navigation_step(params, ep, carry, t, key, replay_t, mode_code, use_ml, train_rl, env=env, cfg=cfg,
                               agent_config=agent_config, train=train, with_rl=with_rl, attention=attention)

    if with_rl:
        replay = jnp.concatenate([replay, jnp.full((1, B), -1, jnp.int32)], 0)
    xs = (jnp.arange(n_iter, dtype=jnp.int32), step_keys, replay)
    if train or with_rl:
        step_fn = step
    else:
        # How it is compiled, not what it computes: the original breaks out of its loop once every
        # episode has ended, and a step with no active episode changes nothing, so rollouts without a
        # gradient skip it (lax.cond runs one branch) with "nothing happened" outputs: logits -inf,
        # targets -100, no move, the agents where they are. Under a gradient the cond would keep both
        # branches' residuals (as DUET's CompileConfig.skips_ended_steps), so training rollouts run every step.
        ys_shape = jax.eval_shape(step, carry, jax.tree.map(lambda x: x[0], xs))[1]

        def skip(carry, _):
            ys = {k: jnp.full(v.shape, _SKIPPED_FILL.get(k, 0), v.dtype) for k, v in ys_shape.items()}
            ys.update(nodes=carry.env.node, view_index=carry.env.view_index, step_hist_lens=carry.hist_lens)
            return carry, ys

        def step_fn(carry, x):
            return jax.lax.cond(across_batch_any(~carry.env.ended), step, skip, carry, x)
    final, ys = jax.lax.scan(step_fn, carry, xs)
    st, history, hist_lens, missing, zero_move = final.env, final.history, final.hist_lens, final.missing, final.zero_move
    last_h = ys["states"][T] if with_rl else None
    ys = jax.tree.map(lambda x: x[:T], ys)
    attn = None
    if attention:
        attn = {k[len("attn_"):]: ys.pop(k) for k in list(ys) if k.startswith("attn_")}
        attn.update(txt_embeds=ep.txt, txt_masks=ep.txt_masks, imagine_embeds=ep.imag, imagine_masks=ep.imag_masks)

    n_items = jnp.maximum(jnp.sum(item_mask), 1).astype(jnp.float32)
    il_loss = jnp.where(use_ml, jnp.sum(ys["ce"]) * train_ml / n_items, 0.0)
    zeros_tb = jnp.zeros((T, B), jnp.float32)
    rl = dict(log_probs=zeros_tb, entropy=zeros_tb, entropy_log=jnp.zeros((T,)), rewards=zeros_tb,
              masks=zeros_tb, returns=zeros_tb, values=zeros_tb, last_value=jnp.zeros((B,)),
              last_state=jnp.zeros((B, cfg.hidden_size)),
              policy_loss=jnp.zeros((T,)), critic_loss=jnp.zeros((T,)), entropy_loss=jnp.zeros((T,)),
              total=jnp.zeros(()), rl_loss=jnp.zeros(()))
    if with_rl:
        rl = _a2c(critic_params, ys, st, last_h, item_mask, n_items, r_critic, r_last_critic, cfg, agent_config,
                  train_rl)
    contrastive = agent_config.cosine_weight * align_loss
    return HamtRolloutOutput(
        logits=ys["logits"], targets=ys["targets"], actions=ys["actions"], env_actions=ys["env_actions"],
        active=ys["active"], ce=ys["ce"], states=ys["states"], nodes=ys["nodes"], view_index=ys["view_index"],
        moved=ys["moved"], history=history, hist_lens=hist_lens, step_hist_lens=ys["step_hist_lens"],
        start_node=start_node, start_view=start_view, start_turn=start_turn,
        final_node=st.node, ended=st.ended & item_mask, invalid=st.invalid, target_missing=missing,
        zero_move=zero_move, il_loss=il_loss, align_loss=align_loss, contrastive_loss=contrastive,
        loss=il_loss + rl["rl_loss"] + contrastive, attention=attn, **rl,
    )


def _a2c(critic_params, ys, st, last_h, item_mask, n_items, r_critic, r_last_critic, cfg, agent_config, train_rl):
    """The A2C loss of a sampled rollout (after the scan): bootstrap, returns, per-step terms."""
    last_value = jax.lax.stop_gradient(hamt.critic(critic_params, last_h, config=cfg, rng=r_last_critic))
    values = hamt.critic(critic_params, ys["states"], config=cfg, rng=r_critic)  # (T, B), h_t not detached
    masks, rewards = ys["masks"], ys["rewards"]
    gamma = agent_config.gamma

    def back(R, x):
        r = x
        R = R * gamma + r
        return R, R

    # the discounted returns in float32 whatever the compute dtype (a bf16 critic under mixed precision)
    R0 = jnp.where(st.ended, 0.0, last_value.astype(jnp.float32))
    _, returns = jax.lax.scan(back, R0, rewards, reverse=True)
    returns = jax.lax.stop_gradient(returns)
    adv = jax.lax.stop_gradient(returns - values)
    policy = jnp.sum(-ys["log_probs"] * adv * masks, -1)
    critic_l = jnp.sum(((returns - values) ** 2) * masks, -1) * agent_config.critic_weight
    entropy_l = jnp.sum(-agent_config.entropy_weight * ys["entropy"] * masks, -1)
    total = jnp.sum(masks)
    if agent_config.normalize_loss == "total":
        norm = jnp.maximum(total, 1.0)  # >= 1 whenever the batch has a real item (its step 0 counts)
    elif agent_config.normalize_loss == "batch":
        norm = n_items
    else:
        norm = jnp.ones(())
    rl_loss = (jnp.sum(policy) + jnp.sum(critic_l) + jnp.sum(entropy_l)) / norm
    out = dict(log_probs=ys["log_probs"], entropy=ys["entropy"],
               entropy_log=jnp.sum(ys["entropy"] * item_mask, -1), rewards=rewards, masks=masks,
               returns=returns, values=values, last_state=last_h, last_value=last_value, policy_loss=policy,
               critic_loss=critic_l, entropy_loss=entropy_l, total=total, rl_loss=rl_loss)
    # RL off (teacher / argmax rollouts of the same program): every A2C output reads 0
    return {k: jnp.where(train_rl, v, jnp.zeros_like(v)) for k, v in out.items()}


_rollout_jit = jax.jit(_rollout, static_argnames=("model_config", "agent_config", "train", "attention"))


def jit_rollout(params, critic_params, batch: AgentBatch, rng, *, env: HamtEnv, model_config: hamt.HAMTConfig,
                agent_config: HamtAgentConfig, mode: str, train: bool | None = None, train_ml: float | None = None,
                train_rl: bool | None = None, replay_actions=None, attention: bool = False) -> HamtRolloutOutput:
    """:func:`rollout`, compiled once per (batch shapes, configs, train, critic given or None): every
    mode, IL weight and RL switch shares the compilation. attention (static): a separate program whose
    output also holds the per-step cross-attention (``HamtRolloutOutput.attention``, ``ATTENTION_FIELDS``);
    the default program is unchanged by it."""
    rng, replay, flags, train = _prepare(params, critic_params, batch, rng, model_config=model_config,
                                         agent_config=agent_config, mode=mode, train=train, train_ml=train_ml,
                                         train_rl=train_rl, replay_actions=replay_actions)
    kw = {"attention": True} if attention else {}
    return _rollout_jit(params, critic_params, batch, rng, replay, **flags, env=env, model_config=model_config,
                        agent_config=agent_config, train=train, **kw)


# ------------------------------------------------------------------------------------- training loss


def hamt_rollouts(params, batch: AgentBatch, rng, *, env: HamtEnv, model_config: hamt.HAMTConfig,
                  agent_config: HamtAgentConfig, sample_batch: AgentBatch | None = None):
    """The rollouts of one training iteration with dropout on: (teacher or None, sampled or None).

    'sample' with ml_weight != 0: the teacher rollout (IL x ml_weight, no RL) and the sampled rollout
    (RL, no IL) run as ONE vmapped program when both batches have the same shapes (the mode, IL weight
    and RL switch are traced), otherwise one after the other. ml_weight == 0 skips the teacher rollout
    (and its cosine loss), as the original.
    """
    if rng is None:
        raise ConfigError("hamt_loss needs a PRNG key (dropout and sampling)")
    vln_bert, critic = split_agent_params(params)
    sample_batch = batch if sample_batch is None else sample_batch
    k_teacher, k_sample = jax.random.split(rng)
    kw = dict(env=env, model_config=model_config, agent_config=agent_config, train=True)
    prep = dict(model_config=model_config, agent_config=agent_config, train=True, replay_actions=None)
    if agent_config.feedback == "teacher":  # no RL: the lean program without the critic
        return rollout(vln_bert, None, batch, k_teacher, mode="teacher", train_ml=agent_config.teacher_weight,
                       train_rl=False, **kw), None
    if agent_config.ml_weight == 0:
        return None, rollout(vln_bert, critic, sample_batch, k_sample, mode="sample", train_ml=None, train_rl=True,
                             **kw)
    if not same_shapes(batch, sample_batch):
        teacher = rollout(vln_bert, critic, batch, k_teacher, mode="teacher", train_ml=agent_config.ml_weight,
                          train_rl=False, **kw)
        sampled = rollout(vln_bert, critic, sample_batch, k_sample, mode="sample", train_ml=None, train_rl=True, **kw)
        return teacher, sampled
    _, replay_t, flags_t, _ = _prepare(vln_bert, critic, batch, k_teacher, mode="teacher",
                                       train_ml=agent_config.ml_weight, train_rl=False, **prep)
    _, replay_s, flags_s, _ = _prepare(vln_bert, critic, sample_batch, k_sample, mode="sample", train_ml=None,
                                       train_rl=True, **prep)
    stack = lambda a, b: jnp.stack([jnp.asarray(a), jnp.asarray(b)])  # noqa: E731
    both = jax.tree.map(stack, batch, sample_batch)
    flags = {k: stack(flags_t[k], flags_s[k]) for k in flags_t}
    outs = jax.vmap(lambda bt, key, rp, fl: _rollout(vln_bert, critic, bt, key, rp, **fl, env=env,
                                                     model_config=model_config, agent_config=agent_config,
                                                     train=True))(
        both, jnp.stack([k_teacher, k_sample]), stack(replay_t, replay_s), flags)
    return jax.tree.map(lambda x: x[0], outs), jax.tree.map(lambda x: x[1], outs)


def hamt_loss(
    params,
    batch: AgentBatch,
    rng,
    *,
    env: HamtEnv,
    model_config: hamt.HAMTConfig,
    agent_config: HamtAgentConfig,
    sample_batch: AgentBatch | None = None,
    return_rollouts: bool = False,
):
    """One training iteration's loss (``Seq2SeqCMTAgent.train(feedback=agent_config.feedback)``).

    params: :func:`agent_params` (VLN-BERT + ``'critic'``), so one gradient covers both.
    'sample' (R2R): teacher rollout (IL x ml_weight, skipped when ml_weight is 0) + sampled A2C rollout;
    'teacher': one teacher rollout (IL x teacher_weight). Every rollout adds cosine_weight x its
    alignment loss (twice per 'sample' iteration, as the original). Differentiable:
    ``jax.value_and_grad(hamt_loss, has_aux=True)``.

    Returns (loss, metrics) with scalar metrics; with ``return_rollouts`` (static)
    (loss, (metrics, (teacher, sampled))), either rollout None when not run.
    """
    teacher, sampled = hamt_rollouts(params, batch, rng, env=env, model_config=model_config,
                                     agent_config=agent_config, sample_batch=sample_batch)
    outs = [o for o in (teacher, sampled) if o is not None]
    zero = jnp.zeros((), jnp.float32)
    loss = sum((o.loss for o in outs), zero)
    metrics = {
        "loss": loss,
        "IL_loss": sum((o.il_loss for o in outs), zero),
        "RL_loss": sampled.rl_loss if sampled is not None else zero,
        "contrastive_loss": sum((o.contrastive_loss for o in outs), zero),
        "policy_loss": jnp.sum(sampled.policy_loss) if sampled is not None else zero,
        "critic_loss": jnp.sum(sampled.critic_loss) if sampled is not None else zero,
        # mean policy entropy over the counted (masked) steps
        "entropy": (jnp.sum(sampled.entropy * sampled.masks) / jnp.maximum(sampled.total, 1.0)
                    if sampled is not None else zero),
        "total": sampled.total if sampled is not None else zero,
        "teacher_steps": jnp.sum(teacher.active) if teacher is not None else jnp.zeros((), jnp.int32),
        "sample_steps": jnp.sum(sampled.active) if sampled is not None else jnp.zeros((), jnp.int32),
        "invalid": jnp.any(jnp.stack([jnp.any(o.invalid) for o in outs])),
        "target_missing": jnp.any(jnp.stack([jnp.any(o.target_missing) for o in outs])),
        "zero_move": jnp.any(jnp.stack([jnp.any(o.zero_move) for o in outs])),
    }
    if return_rollouts:
        return loss, (metrics, (teacher, sampled))
    return loss, metrics


# ------------------------------------------------------------------------------------- host side


def check_output(output: HamtRolloutOutput, meta: BatchMeta, where: str = "rollout") -> None:
    """Raise DataError on what the compiled program cannot: impossible moves, a teacher target that is
    not a candidate (the ground-truth path is not a chain of graph edges) and, in RL, a move that did
    not change the distance to the goal (the original raises NameError there)."""
    n = meta.size
    for field, msg in (
        ("invalid", "requested a move that is not a candidate of their viewpoint"),
        ("target_missing", "have a ground-truth next viewpoint that is not a candidate (teacher action)"),
        ("zero_move", "made a move that does not change the distance to the goal (the original raises "
                      "\"The action doesn't change the move\")"),
    ):
        bad = np.flatnonzero(np.asarray(getattr(output, field))[:n])
        if len(bad):
            raise DataError(f"{where}: episodes {[meta.instr_ids[i] for i in bad]} {msg}")


def _camera(view: int) -> tuple[float, float]:
    return (view % G.VIEWS_PER_LEVEL) * G.VIEW_STEP, (view // G.VIEWS_PER_LEVEL - 1) * G.VIEW_STEP


def trajectories(output: HamtRolloutOutput, world: E.World, meta: BatchMeta) -> list[list[list]]:
    """Per real item, the HAMT trajectory ``[[viewpoint, heading, elevation], ...]``: the start, then
    one entry per move (the camera faces the candidate's view after a move)."""
    check_output(output, meta)
    nodes, views, moved = (np.asarray(x) for x in (output.nodes, output.view_index, output.moved))
    start_node, start_view = np.asarray(output.start_node), np.asarray(output.start_view)
    start_turn = np.asarray(output.start_turn, np.float64)
    scans = [world.scan_index[s] for s in meta.scans]
    out = []
    for b in range(meta.size):
        # the start heading as the simulator reports it: the start view's (exact), plus the turn a
        # fixture recorded with the continuous start heading kept
        h, e = _camera(int(start_view[b]))
        path = [[world.viewpoint(scans[b], start_node[b]), h + float(start_turn[b]), e]]
        for t in range(nodes.shape[0]):
            if moved[t, b]:
                path.append([world.viewpoint(scans[b], nodes[t, b]), *_camera(int(views[t, b]))])
        out.append(path)
    return out


def predictions(output: HamtRolloutOutput, world: E.World, meta: BatchMeta) -> list[dict[str, Any]]:
    """``[{'instr_id', 'trajectory'}]`` in the leaderboard format of ``imaginejax.eval``."""
    return [{"instr_id": iid, "trajectory": traj}
            for iid, traj in zip(meta.instr_ids, trajectories(output, world, meta))]
