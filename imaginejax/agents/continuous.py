"""Continuous batching of argmax rollouts (DUET-Imagine and HAMT-Imagine): a finished episode's slot takes
the next episode at once, so no step is spent on episodes that have already stopped.

    runner = ContinuousArgmax(env=env, model_config=config, agent_config=agent)   # compile_config=...
    for meta, output in runner.run(params, batches):   # batches: (AgentBatch, BatchMeta) of one shape
        records += duet_agent.predictions(output, world, meta)
    runner = HamtContinuousArgmax(env=hamt_env, model_config=hamt_config, agent_config=hamt_agent)
    for meta, output in runner.run(vln_bert_params, batches):
        records += hamt_agent.predictions(output, world, meta)

The schedule (``SlotPool``) is the same for both models; each model gives its own begin (once per
episode), step (one step of every slot, each at its own step index) and the decoding of a finished
slot's outputs. HAMT's language stream changes at every step (its cross-modal layers update the text
too), so its contexts are never padded to a common width: one pool per run of same-shape batches.

Why: a batched rollout (``duet_agent.rollout``) runs until the longest episode of its batch stops, as
the original does; an episode takes 1 to 15 decisions (on the full-scale synthetic val_unseen a random
DUET-Imagine moves 5.1 times on average, the longest episode of a batch of 8 11.2 times), so about half
of a batch's step work is for episodes that already ended. Here the batch is a pool of slots: every slot is at its own step (``navigation_step``
with one step index per item), and between two steps the host hands the slots whose episode ended to
the next episodes. Each episode's context (language + imaginations + alignment, ``begin_episodes``) is
still computed once, in full batches: the next batch is begun as soon as the previous one's episodes
have all been given a slot.

What an episode computes does not depend on the schedule: the same ``begin_episodes`` and
``navigation_step`` on its own inputs. Batches may come from different text buckets (the language
encoder, whose cost grows with the square of the text length, runs per bucket): with ``context_width``
every begun context is padded to that many text + imagination tokens before it joins the pool, so one
step program serves a whole split (one compile instead of one per text bucket). A padded token is a
zero key / value under the additive mask's -10000, whose softmax weight is exactly 0, as for the padding
a bucket already has; only the summation order of the cross-attentions may differ, in the last bits.
Padding applies to the paper's model (imaginations concatenated to the text); with LAD fusion or
imaginations in the visual streams each run of same-shape batches gets its own pool. DUET's runner is where
the step's compilation is chosen (``duet_agent.CompileConfig``, as ``jit_rollout`` chooses it for a
batched rollout): the bucketed encoders (``map_buckets`` / ``view_buckets``) choose their widths from
the pool's current slots instead of a fixed batch, as they choose them from a batch in the batched
rollout, so results are the same (tests/test_predict.py compares every trajectory of a split with the
batched rollout's); the step loop options (``early_exit``, ``unroll_steps``, the teacher plan) have
nothing to do here, where the host runs the loop one step at a time.

Argmax (evaluation) only: training rollouts have a gradient through the whole episode.
"""
from __future__ import annotations

import dataclasses
import itertools
from typing import Callable, Iterable, Iterator

import jax
import jax.numpy as jnp
import numpy as np

from imaginejax.agents import duet_agent as A
from imaginejax.agents import hamt_agent as H
from imaginejax.agents.batching import AgentBatch, BatchMeta
from imaginejax.errors import ConfigError
from imaginejax.models import duet, layers

ARGMAX = A.MODES.index("argmax")
# the AgentBatch fields whose widths (text L, imaginations K) only shape the context
_CONTEXT_FIELDS = ("txt_ids", "txt_masks", "imagine_feats", "imagine_masks", "np_token_counts", "sub_instr_masks")


def pads_context(model_config: duet.DuetConfig) -> bool:
    """Whether a pool can pad contexts to a common width (module doc): imaginations concatenated to the
    text, no LAD fusion (its imagination tokens are sliced from the context by position)."""
    return model_config.concat_imagine_with == "language" and not model_config.lad_fusion


def pad_context(ctx: duet.EpisodeContext, width: int) -> duet.EpisodeContext:
    """``ctx`` with its text + imagination tokens padded to ``width``: zero tokens and cached keys /
    values, additive mask ``layers.BERT_MASK_VALUE`` (``extended_attention_mask`` of a padding token)."""
    n = ctx.tokens.shape[1]
    if n == width:
        return ctx
    if n > width:
        raise ConfigError(f"pad_context: a context of {n} tokens does not fit the pool's {width}")

    def pad(x, axis, value=0.0):
        widths = [(0, 0)] * x.ndim
        widths[axis] = (0, width - n)
        return jnp.pad(x, widths, constant_values=value)

    masked = layers.BERT_MASK_VALUE   # extended_attention_mask of a padding token: (1 - 0) * -10000
    kv = None if ctx.kv is None else {enc: [(pad(k, 2), pad(v, 2)) for k, v in lkv] for enc, lkv in ctx.kv.items()}
    return dataclasses.replace(ctx, tokens=pad(ctx.tokens, 1), additive_mask=pad(ctx.additive_mask, 3, masked), kv=kv)


def _begin(params, batch, *, env, model_config, agent_config, context_width=None, sharding=None):
    ep, state, _ = A.begin_episodes(params, batch, None, env=env, model_config=model_config,
                                    agent_config=agent_config, train=False)
    if context_width is not None:
        ep = ep._replace(ctx=pad_context(ep.ctx, context_width))
    return _split_over_slots((ep, state), batch.txt_ids.shape[0], sharding)


def _split_over_slots(tree, slots: int, sharding):
    """Every per-slot leaf of a begun pool split over the batch's devices (``sharding``; None: as it is),
    as the step returns them: otherwise the leaves begun from constants (an empty GraphMap, a fresh
    history) come out replicated and the first step call compiles a second program for that sharding."""
    if sharding is None:
        return tree
    return jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, sharding)
                        if x.ndim >= 1 and x.shape[0] == slots else x, tree)


def _step(params, ep, state, t, *, env, model_config, agent_config, compile_config=A.CompileConfig()):
    state, ys = A.navigation_step(params, ep, state, t, None, ARGMAX, env=env, model_config=model_config,
                                  agent_config=agent_config, train=False, compile_config=compile_config)
    out = {k: ys[k] for k in ContinuousArgmax.step_fields}
    out.update(ended=state.env.ended, overflow=state.graph_map.overflow, invalid=state.env.invalid,
               node=state.env.node)
    return state, out


def _refill(pool, new, src, fresh):
    """Slot s takes row src[s] of ``new`` where fresh[s]; every leaf has the slots as its first axis."""
    def one(p, n):
        f = fresh.reshape(fresh.shape + (1,) * (p.ndim - 1))
        return jnp.where(f, jnp.take(n, src, axis=0), p)
    return jax.tree.map(one, pool, new)


# env is an argument, not a closure: it is a pytree of device arrays (hashing it would be wrong)
_begin_jit = jax.jit(_begin, static_argnames=("model_config", "agent_config", "context_width", "sharding"))
_step_jit = jax.jit(_step, static_argnames=("model_config", "agent_config", "compile_config"))
_refill_jit = jax.jit(_refill)


@dataclasses.dataclass
class _Episode:
    """One episode's per-step outputs, collected on the host while it holds a slot."""

    batch_meta: BatchMeta
    row: int                     # its row in the batch it was begun in
    steps: dict = dataclasses.field(default_factory=dict)   # step field -> list of per-step values

    def meta(self) -> BatchMeta:
        """The one-episode BatchMeta of this episode."""
        m = self.batch_meta
        return BatchMeta(instr_ids=(m.instr_ids[self.row],), scans=(m.scans[self.row],),
                         start_vps=(m.start_vps[self.row],), text_len=m.text_len,
                         num_imaginations=m.num_imaginations)

    def padded(self, field: str, T: int, fill) -> np.ndarray:
        """(T, 1, ...) the field's per-step values, padded with ``fill`` after the episode's last step."""
        values = self.steps[field]
        a = np.stack(values)[:, None]
        return np.concatenate([a, np.full((T - len(values),) + a.shape[1:], fill, a.dtype)])


class SlotPool:
    """The schedule of continuous batching, whatever the model: a pool of ``batch_size`` slots, each
    episode at its own step; between two steps the slots whose episode ended take the next episodes.

    A model's runner gives: ``max_steps``; ``step_fields`` (the per-step outputs an episode keeps);
    ``_check(batch)``; ``_begin(params, placed_batch, context_width, sharding) -> (ep, state)`` (device
    pytrees whose leaves all have the slots first); ``_step(params, ep, state, t) -> (state, out)`` with
    ``out`` holding ``step_fields`` and ``ended`` per slot; ``_finish(episode, out, slot) -> (meta, host
    output)``; ``_pads_context()``."""

    step_fields: tuple[str, ...] = ()
    max_steps: int

    def __init__(self, place: Callable[[AgentBatch], AgentBatch] | None = None):
        self.place = place or (lambda b: b)   # e.g. parallel.shard_batch over a mesh

    def _pads_context(self) -> bool:
        return False

    def run(self, params, batches: Iterable[tuple[AgentBatch, BatchMeta]],
            context_width: int | None = None) -> Iterator[tuple[BatchMeta, object]]:
        """Yield (meta, output) per finished episode: a one-episode BatchMeta and a host rollout output of
        shape (T, 1, ...) holding what decoding needs; episodes come out in the order they finish.

        context_width: pad every context to this many text + imagination tokens (at least the widest
        batch's), so batches of different text buckets share one pool and its one step program. None, or
        a model whose contexts cannot be padded (``_pads_context``): one pool per run of consecutive
        batches of the same shapes."""
        if context_width is not None and self._pads_context():
            yield from self._run_pool(params, iter(batches), context_width)
            return
        for _, same in itertools.groupby(batches, key=lambda bm: tuple(np.shape(x) for x in bm[0])):
            yield from self._run_pool(params, same, None)

    def _run_pool(self, params, batches: Iterator[tuple[AgentBatch, BatchMeta]],
                  context_width: int | None) -> Iterator[tuple[BatchMeta, object]]:
        """:meth:`run` over one pool: batches of one shape, or with ``context_width`` of one shape apart
        from their text / imagination widths."""
        T = self.max_steps
        shape = None

        def shapes(batch):
            # (slots,) + what must agree across the pool's batches: everything but the text / imagination
            # widths when contexts are padded (txt_ids is (B, L); the imagination arrays (B, K, ...))
            fields = [f for f in batch._fields if context_width is None or f not in _CONTEXT_FIELDS]
            return (np.shape(batch.txt_ids)[0],) + tuple(np.shape(getattr(batch, f)) for f in fields)

        def begin_next():
            nonlocal shape
            try:
                batch, meta = next(batches)
            except StopIteration:
                return None
            self._check(batch)
            this = shapes(batch)
            if shape is not None and this != shape:
                raise ConfigError(f"{type(self).__name__}.run: every batch of one pool must have the same shapes "
                                  f"apart from the padded text / imagination widths (first {shape}, now {this})")
            shape = this
            placed = self.place(batch)
            sharding = getattr(placed.txt_ids, "sharding", None)
            sharding = sharding if isinstance(sharding, jax.sharding.NamedSharding) else None
            ep, state = self._begin(params, placed, context_width, sharding)
            # [device inputs, device state, rows not yet given a slot, meta]
            return [ep, state, list(range(meta.size)), meta]

        queue = begin_next()
        if queue is None:
            return
        # the first begun batch is the pool; its padding rows are ended slots, refilled below
        pool_ep, pool_state, rows, meta0 = queue
        B = shape[0]   # slots: the batch size
        slots = [_Episode(meta0, r) if r < meta0.size else None for r in range(B)]
        queue = begin_next()
        t = np.zeros((B,), np.int32)
        while True:
            # hand free slots to the next episodes, beginning further batches as needed
            free = [s for s in range(B) if slots[s] is None]
            while free and queue is not None:
                ep_new, st_new, rows, meta = queue
                take = min(len(free), len(rows))
                src = np.zeros((B,), np.int32)
                fresh = np.zeros((B,), bool)
                for s, r in zip(free[:take], rows[:take]):
                    src[s], fresh[s] = r, True
                    slots[s] = _Episode(meta, r)
                    t[s] = 0
                pool_ep, pool_state = _refill_jit((pool_ep, pool_state), (ep_new, st_new), src, fresh)
                free, queue[2] = free[take:], rows[take:]
                if not queue[2]:
                    queue = begin_next()
            if all(s is None for s in slots):
                return
            pool_state, out = self._step(params, pool_ep, pool_state, jnp.asarray(t))
            out = jax.tree.map(np.asarray, jax.device_get(out))
            for s, e in enumerate(slots):
                if e is None:
                    continue
                for k in self.step_fields:
                    e.steps.setdefault(k, []).append(out[k][s])
                t[s] += 1
                if out["ended"][s] or t[s] >= T:
                    yield self._finish(e, out, s)
                    slots[s] = None


class ContinuousArgmax(SlotPool):
    """DUET-Imagine's argmax rollouts of many batches through a pool of ``batch_size`` slots; the step
    program compiled as ``compile_config`` says (the encoders' widths, ``force_max_steps``)."""

    step_fields = ("move_ids", "jump_ids", "stop_ids", "stop_og", "active")

    def __init__(self, *, env: A.AgentEnv, model_config: duet.DuetConfig, agent_config: A.AgentConfig,
                 place: Callable[[AgentBatch], AgentBatch] | None = None,
                 compile_config: A.CompileConfig = A.CompileConfig()):
        A._check_static(model_config, agent_config, "argmax", compile_config)
        super().__init__(place)
        self.env, self.model_config, self.agent_config = env, model_config, agent_config
        self.compile_config = compile_config
        self.max_steps = agent_config.max_action_len

    def _kw(self):
        return dict(env=self.env, model_config=self.model_config, agent_config=self.agent_config)

    def _pads_context(self) -> bool:
        return pads_context(self.model_config)

    def _check(self, batch):
        A._check_reverie(self.env, batch, self.model_config)

    def _begin(self, params, batch, context_width, sharding):
        return _begin_jit(params, batch, context_width=context_width, sharding=sharding, **self._kw())

    def _step(self, params, ep, state, t):
        return _step_jit(params, ep, state, t, compile_config=self.compile_config, **self._kw())

    def _finish(self, e: _Episode, out: dict, s: int) -> tuple[BatchMeta, A.RolloutOutput]:
        T = self.max_steps
        stop_ids, stop_og = e.padded("stop_ids", T, -1), e.padded("stop_og", T, -1)
        output = A.RolloutOutput(
            logits=None, targets=None, actions=None, active=e.padded("active", T, False), ce=None,
            move_ids=e.padded("move_ids", T, -1), jump_ids=e.padded("jump_ids", T, -1), gmap_vp_ids=None,
            final_node=out["node"][s:s + 1], stop_node=np.max(stop_ids, 0),
            overflow=out["overflow"][s:s + 1], plan_exceeded=np.zeros((1,), bool), invalid=out["invalid"][s:s + 1],
            obj_targets=None, og_ce=None, pred_objid=np.max(stop_og, 0),
            il_loss=None, og_loss=None, align_loss=None, contrastive_loss=None, loss=None)
        return e.meta(), output


# ------------------------------------------------------------------------------------- HAMT-Imagine

H_ARGMAX = H.MODES.index("argmax")


def _hamt_begin(params, batch, *, env, model_config, agent_config, sharding=None):
    cfg = H._run_model_config(model_config, agent_config)
    ep, state, _, starts = H.begin_episodes(params, batch, None, env=env, cfg=cfg, agent_config=agent_config)
    ep = (ep, starts)   # the start node / view / turn travel with the slot, for decoding
    return _split_over_slots((ep, state), batch.txt_ids.shape[0], sharding)


def _hamt_step(params, ep, state, t, *, env, model_config, agent_config):
    cfg = H._run_model_config(model_config, agent_config)
    episodes, (start_node, start_view, start_turn) = ep
    B = t.shape[0]
    # argmax without IL or RL: the key only feeds the unused sample; no replay
    state, ys = H.navigation_step(params, episodes, state, t, jax.random.PRNGKey(0), jnp.full((B,), -1, jnp.int32),
                                  H_ARGMAX, False, False, env=env, cfg=cfg, agent_config=agent_config, train=False,
                                  with_rl=False)
    out = {k: ys[k] for k in HamtContinuousArgmax.step_fields}
    out.update(ended=state.env.ended, invalid=state.env.invalid, node=state.env.node, start_node=start_node,
               start_view=start_view, start_turn=start_turn)
    return state, out


_hamt_begin_jit = jax.jit(_hamt_begin, static_argnames=("model_config", "agent_config", "sharding"))
_hamt_step_jit = jax.jit(_hamt_step, static_argnames=("model_config", "agent_config"))


class HamtContinuousArgmax(SlotPool):
    """HAMT-Imagine's argmax rollouts (no critic) of many batches through a pool of ``batch_size``
    slots: ``hamt_agent.begin_episodes`` once per episode, ``hamt_agent.navigation_step`` with one step
    index per slot (its history position and teacher step), the same functions the batched rollout
    scans, so an episode's trajectory does not depend on the schedule."""

    step_fields = ("nodes", "view_index", "moved", "active")

    def __init__(self, *, env: H.HamtEnv, model_config, agent_config: H.HamtAgentConfig,
                 place: Callable[[AgentBatch], AgentBatch] | None = None):
        H._check_static(model_config, agent_config, "argmax")
        super().__init__(place)
        self.env, self.model_config, self.agent_config = env, model_config, agent_config
        self.max_steps = agent_config.max_action_len

    def _kw(self):
        return dict(env=self.env, model_config=self.model_config, agent_config=self.agent_config)

    def _check(self, batch):
        H._check_batch(batch, self.model_config, self.agent_config, None)

    def _begin(self, params, batch, context_width, sharding):
        return _hamt_begin_jit(params, batch, sharding=sharding, **self._kw())

    def _step(self, params, ep, state, t):
        return _hamt_step_jit(params, ep, state, t, **self._kw())

    def _finish(self, e: _Episode, out: dict, s: int) -> tuple[BatchMeta, H.HamtRolloutOutput]:
        T = self.max_steps
        one = lambda k: out[k][s:s + 1]   # noqa: E731
        no = np.zeros((1,), bool)
        fields = dict.fromkeys(H.HamtRolloutOutput._fields)
        fields.update(nodes=e.padded("nodes", T, one("node")[0]), view_index=e.padded("view_index", T, -1),
                      moved=e.padded("moved", T, False), active=e.padded("active", T, False),
                      start_node=one("start_node"), start_view=one("start_view"), start_turn=one("start_turn"),
                      final_node=one("node"), ended=one("ended"), invalid=one("invalid"), target_missing=no,
                      zero_move=no)
        return e.meta(), H.HamtRolloutOutput(**fields)
