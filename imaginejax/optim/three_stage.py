"""The three-stage finetuning schedule of VLN-Imagine as one pure optax transformation.

The original (`main_nav.py --experimental_warmup --experimental_warmup_type variant4`) keeps three AdamW
parameter groups, [imagination MLP, imagination type embedding, the rest of the navigation model], and
before every `log_every` chunk sets per group `requires_grad` and the learning rate:

| stage | condition (chunk start idx)  | trains           | lr                                   |
|-------|------------------------------|------------------|--------------------------------------|
| 1     | idx < 0.25 * iters           | new parts only   | new 10 * lr                          |
| 2     | idx < 0.5 * iters            | everything       | new 5 * lr, base 0.1 * lr            |
| 3     | otherwise                    | everything       | all 0.1 * lr                         |

What is reproduced exactly, as torch does it:
- `clip_grad_norm_(vln_bert.parameters(), 40)` before the step: the total norm covers only the
  parameters that have a gradient (a frozen base has none in stage 1), scale = max_norm / (norm + 1e-6)
  clamped at 1.
- torch AdamW (betas 0.9/0.999, eps 1e-8, weight decay 0.01): `p *= 1 - lr * wd` and then the Adam step
  with bias corrections from the parameter's own step count.
- A parameter whose gradient is None is skipped entirely by torch: no update, no weight decay, and no
  optimizer state is created. The base therefore gets its Adam state only at its first stage-2 update,
  where its step count starts at 1 while the new parts' count keeps running. Each group here carries its
  own Adam count and its moments stay bit-identical while the group is frozen.

HAMT-Imagine (`critic_pattern` set) adds a fourth group, the critic: the original trains it with its own
AdamW (`critic_optimizer`, lr 1e-5 in every stage, stage 1 included, weight decay 0.01) and clips only
`vln_bert`, so the critic is updated at `critic_lr` throughout, keeps its own Adam count from iteration 1,
and is neither clipped nor counted in the clip norm.

Everything is a function of the optimizer state (the step counter lives in it), so the transformation
jits, pmaps and runs on sharded parameters (the moments have the parameters' tree and sharding).
"""
from __future__ import annotations

import dataclasses
import math
import re
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from imaginejax.errors import ConfigError

# Group names in the paper's words; HAMT uses the same top-level parameter names.
IMAGINATION_MLP = "imagination_mlp"
IMAGINATION_TYPE_EMBEDDING = "imagination_type_embedding"
BASE = "base"
CRITIC = "critic"
GROUPS = (IMAGINATION_MLP, IMAGINATION_TYPE_EMBEDDING, BASE)  # the navigation model's groups
NEW_GROUPS = (IMAGINATION_MLP, IMAGINATION_TYPE_EMBEDDING)


@dataclasses.dataclass(frozen=True)
class ThreeStageConfig:
    """Configuration of the three-stage AdamW schedule (defaults: DUET-Imagine R2R).

    `chunk=None` switches stages at the exact fractions (stage 1 = iterations 1..ceil(0.25 * iters));
    `chunk=2000` reproduces the original, which decides the stage at each `log_every` chunk start
    (idx = 0, 2000, ...), so with 100k iterations stage 1 covers 1..26,000 and stage 2 26,001..50,000.
    Patterns are regular expressions searched (`re.search`) in the '/'-joined parameter path; every
    parameter must match exactly one group. `never_trained_patterns` names parameters that never get a
    gradient in the original (torch grad None, e.g. HAMT's text layers whose inputs are detached): they
    are never updated, decayed or given Adam moments, in any stage.

    `critic_pattern` (HAMT: r"^critic/") makes the matching parameters a separate `critic` group with
    its own optimizer in the original: trained in every stage at `critic_lr` (None: `lr`), never
    clipped and left out of the clip norm of the navigation model. The base pattern must then exclude
    them (every parameter still matches exactly one group).
    """

    iters: int = 100_000
    lr: float = 1e-5
    stage1_fraction: float = 0.25
    stage2_fraction: float = 0.5
    chunk: int | None = None
    stage1_new_multiplier: float = 10.0
    stage2_new_multiplier: float = 5.0
    stage2_base_multiplier: float = 0.1
    stage3_multiplier: float = 0.1
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    weight_decay: float = 0.01
    max_grad_norm: float | None = 40.0
    imagination_mlp_pattern: str = r"^imagination_mlp/"
    imagination_type_embedding_pattern: str = r"^imagination_type_embedding/"
    base_pattern: str = r"^(?!imagination_mlp/|imagination_type_embedding/)"
    never_trained_patterns: tuple[str, ...] = ()
    critic_pattern: str | None = None
    critic_lr: float | None = None

    def __post_init__(self):
        if isinstance(self.iters, bool) or not isinstance(self.iters, int) or self.iters < 1:
            raise ConfigError(f"ThreeStageConfig.iters must be a positive int, got {self.iters!r}")
        if not (0.0 <= self.stage1_fraction <= self.stage2_fraction <= 1.0):
            raise ConfigError(
                "ThreeStageConfig needs 0 <= stage1_fraction <= stage2_fraction <= 1, got "
                f"stage1_fraction={self.stage1_fraction!r}, stage2_fraction={self.stage2_fraction!r}")
        if self.chunk is not None and (isinstance(self.chunk, bool) or not isinstance(self.chunk, int)
                                       or self.chunk < 1):
            raise ConfigError(f"ThreeStageConfig.chunk must be None or a positive int, got {self.chunk!r}")
        if not (self.lr > 0.0 and math.isfinite(self.lr)):
            raise ConfigError(f"ThreeStageConfig.lr must be a positive finite float, got {self.lr!r}")
        for name in ("stage1_new_multiplier", "stage2_new_multiplier", "stage2_base_multiplier",
                     "stage3_multiplier", "weight_decay", "eps"):
            value = getattr(self, name)
            if not (value >= 0.0 and math.isfinite(value)):
                raise ConfigError(f"ThreeStageConfig.{name} must be a finite float >= 0, got {value!r}")
        for name in ("b1", "b2"):
            value = getattr(self, name)
            if not (0.0 <= value < 1.0):
                raise ConfigError(f"ThreeStageConfig.{name} must be in [0, 1), got {value!r}")
        if self.max_grad_norm is not None and not (self.max_grad_norm > 0.0):
            raise ConfigError(
                f"ThreeStageConfig.max_grad_norm must be None or > 0, got {self.max_grad_norm!r}")
        if self.critic_lr is not None:
            if self.critic_pattern is None:
                raise ConfigError("ThreeStageConfig.critic_lr is set but critic_pattern is None (no critic group)")
            if isinstance(self.critic_lr, bool) or not (self.critic_lr > 0.0 and math.isfinite(self.critic_lr)):
                raise ConfigError(f"ThreeStageConfig.critic_lr must be None or a positive finite float, "
                                  f"got {self.critic_lr!r}")
        if self.critic_pattern is not None and not isinstance(self.critic_pattern, str):
            raise ConfigError(f"ThreeStageConfig.critic_pattern must be None or a regex string, "
                              f"got {self.critic_pattern!r}")
        if not isinstance(self.never_trained_patterns, tuple):
            raise ConfigError("ThreeStageConfig.never_trained_patterns must be a tuple of regex strings, "
                              f"got {type(self.never_trained_patterns).__name__}")
        for name, pattern in self._named_patterns():
            try:
                re.compile(pattern)
            except (re.error, TypeError) as err:
                raise ConfigError(f"ThreeStageConfig.{name} is not a valid regex: {pattern!r} ({err})") from None

    def _named_patterns(self):
        yield "imagination_mlp_pattern", self.imagination_mlp_pattern
        yield "imagination_type_embedding_pattern", self.imagination_type_embedding_pattern
        yield "base_pattern", self.base_pattern
        if self.critic_pattern is not None:
            yield "critic_pattern", self.critic_pattern
        for i, pattern in enumerate(self.never_trained_patterns):
            yield f"never_trained_patterns[{i}]", pattern

    def group_patterns(self) -> dict[str, str]:
        patterns = {IMAGINATION_MLP: self.imagination_mlp_pattern,
                    IMAGINATION_TYPE_EMBEDDING: self.imagination_type_embedding_pattern,
                    BASE: self.base_pattern}
        if self.critic_pattern is not None:
            patterns[CRITIC] = self.critic_pattern
        return patterns

    def groups(self) -> tuple[str, ...]:
        """The groups of this config: GROUPS, plus CRITIC when `critic_pattern` is set."""
        return GROUPS + ((CRITIC,) if self.critic_pattern is not None else ())


class ThreeStageState(NamedTuple):
    """Optimizer state. `step` = updates applied so far (the next update is iteration step + 1);
    `count[group]` = Adam steps that group has taken (torch's per-parameter `step`)."""

    step: jax.Array
    count: dict
    mu: optax.Updates
    nu: optax.Updates


# ----------------------------------------------------------------------------------------------------
# Stage arithmetic (host side, Python ints; the compiled update only compares the step with them).

def stage_boundaries(config: ThreeStageConfig) -> tuple[int, int]:
    """(last iteration of stage 1, last iteration of stage 2), iterations counted from 1.

    The original compares a 0-based index with `fraction * iters` as a Python float; the indices
    0..n-1 with idx < x are exactly n = ceil(x) of them. In chunked mode the comparison is made at chunk
    starts k * chunk, so a stage lasts to the end of the last chunk that started inside it.
    """
    ends = []
    for fraction in (config.stage1_fraction, config.stage2_fraction):
        n = max(math.ceil(fraction * config.iters), 0)
        if config.chunk is not None:
            n = min(-(-n // config.chunk) * config.chunk, config.iters)
        ends.append(n)
    return ends[0], ends[1]


def stage_at(config: ThreeStageConfig, iteration: int) -> int:
    """The stage (1, 2 or 3) of a 1-based training iteration."""
    _check_iteration(iteration)
    end1, end2 = stage_boundaries(config)
    return 1 if iteration <= end1 else (2 if iteration <= end2 else 3)


def _multipliers(config: ThreeStageConfig, stage: int) -> dict[str, float]:
    # A multiplier of 0.0 for the base in stage 1 stands for "frozen": no update of any kind.
    if stage == 1:
        new, base = config.stage1_new_multiplier, 0.0
    elif stage == 2:
        new, base = config.stage2_new_multiplier, config.stage2_base_multiplier
    else:
        new, base = config.stage3_multiplier, config.stage3_multiplier
    return {IMAGINATION_MLP: new, IMAGINATION_TYPE_EMBEDDING: new, BASE: base}


def _group_lrs(config: ThreeStageConfig, stage: int) -> dict[str, float]:
    """Learning rate per group in a stage (Python floats); the critic's does not depend on the stage."""
    lrs = {g: config.lr * m for g, m in _multipliers(config, stage).items()}
    if config.critic_pattern is not None:
        lrs[CRITIC] = config.critic_lr if config.critic_lr is not None else config.lr
    return lrs


def effective_learning_rates(config: ThreeStageConfig, iteration: int) -> dict[str, float]:
    """Learning rate per group used at a 1-based iteration (0.0 for a frozen group), for logging.

    With a state at hand: `effective_learning_rates(config, int(state.step) + 1)` is the rate the next
    update will use.
    """
    return _group_lrs(config, stage_at(config, iteration))


def _check_iteration(iteration):
    if isinstance(iteration, bool) or not isinstance(iteration, int) or iteration < 1:
        raise ConfigError(f"iteration must be an int >= 1 (iterations count from 1), got {iteration!r}")


def _traced_stage(config: ThreeStageConfig, step: jax.Array) -> jax.Array:
    """Stage of the update at 0-based `step` (= iteration - 1), as a traced int32."""
    end1, end2 = stage_boundaries(config)
    return jnp.where(step < end1, 1, jnp.where(step < end2, 2, 3)).astype(jnp.int32)


def _stage_table(config: ThreeStageConfig, values) -> dict[str, jax.Array]:
    """Per group, a float32 array over stages 1..3 of `values(lr)`, computed on the host in float64.

    torch forms the scalars `lr` and `1 - lr * wd` as Python floats and rounds them to float32 only
    when they meet the float32 tensor; the table does the same. (So at lr 1e-6, wd 0.01 the decay
    factor 1 - 1e-8 rounds to exactly 1.0 in float32: torch's decay is a no-op there, and here too.)
    """
    per_stage = [_group_lrs(config, s) for s in (1, 2, 3)]
    return {g: jnp.asarray([values(lrs[g]) for lrs in per_stage], jnp.float32) for g in config.groups()}


def _traced_learning_rates(config: ThreeStageConfig, stage: jax.Array) -> dict[str, jax.Array]:
    table = _stage_table(config, lambda lr: lr)
    return {g: table[g][stage - 1] for g in config.groups()}


def _traced_decay_factors(config: ThreeStageConfig, stage: jax.Array) -> dict[str, jax.Array]:
    table = _stage_table(config, lambda lr: 1.0 - lr * config.weight_decay)
    return {g: table[g][stage - 1] for g in config.groups()}


def _traced_trainable(config: ThreeStageConfig, stage: jax.Array) -> dict[str, jax.Array]:
    # requires_grad: the new parts (and the critic) always, the base from stage 2 on.
    true = jnp.asarray(True)
    out = {IMAGINATION_MLP: true, IMAGINATION_TYPE_EMBEDDING: true, BASE: stage >= 2}
    if config.critic_pattern is not None:
        out[CRITIC] = true
    return out


def learning_rates_in_state(config: ThreeStageConfig, state: ThreeStageState) -> dict[str, jax.Array]:
    """Traced counterpart of `effective_learning_rates` for the next update of `state` (jit/pmap safe)."""
    stage = _traced_stage(config, state.step)
    lrs = _traced_learning_rates(config, stage)
    trainable = _traced_trainable(config, stage)
    return {g: jnp.where(trainable[g], lrs[g], 0.0) for g in config.groups()}


# ----------------------------------------------------------------------------------------------------
# Parameter groups.

def _path_name(path) -> str:
    parts = []
    for entry in path:
        if isinstance(entry, jax.tree_util.DictKey):
            parts.append(str(entry.key))
        elif isinstance(entry, jax.tree_util.SequenceKey):
            parts.append(str(entry.idx))
        elif isinstance(entry, jax.tree_util.GetAttrKey):
            parts.append(entry.name)
        elif isinstance(entry, jax.tree_util.FlattenedIndexKey):
            parts.append(str(entry.key))
        else:
            parts.append(str(entry))
    return "/".join(parts)


def parameter_names(tree) -> list[str]:
    """'/'-joined path names of the leaves, in `jax.tree.leaves` order."""
    return [_path_name(path) for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]


def _assign(config: ThreeStageConfig, names: list[str]) -> tuple[list[str], list[bool]]:
    patterns = {g: re.compile(p) for g, p in config.group_patterns().items()}
    never = [re.compile(p) for p in config.never_trained_patterns]
    groups, unmatched, multiple = [], [], []
    for name in names:
        hits = [g for g, rx in patterns.items() if rx.search(name)]
        if not hits:
            unmatched.append(name)
        elif len(hits) > 1:
            multiple.append(f"{name} ({', '.join(hits)})")
        else:
            groups.append(hits[0])
    if unmatched or multiple:
        lines = []
        if unmatched:
            lines.append(f"{len(unmatched)} parameter(s) match no group: {_first(unmatched)}")
        if multiple:
            lines.append(f"{len(multiple)} parameter(s) match several groups: {_first(multiple)}")
        raise ConfigError("three-stage parameter groups must cover every parameter exactly once; "
                          + "; ".join(lines) + f"; patterns: {config.group_patterns()}")
    never_trained = [any(rx.search(name) for rx in never) for name in names]
    return groups, never_trained


def _first(names: list[str], limit: int = 20) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f", ... ({len(names) - limit} more)" if len(names) > limit else "")


def group_labels(config: ThreeStageConfig, params) -> dict | list | tuple:
    """A tree like `params` holding each parameter's group name (raises ConfigError on bad coverage)."""
    groups, _ = _assign(config, parameter_names(params))
    return jax.tree.unflatten(jax.tree.structure(params), groups)


# ----------------------------------------------------------------------------------------------------
# The clip norm, compiled by model size.

# Models with at most this many clipped gradient elements get their clip norm from one reduction per
# parameter group over the group's leaves concatenated; larger ones one reduction per leaf. Both are the
# same sum of squares in another order (float32 rounding apart). What decides it is compile time against
# step time (benchmarks/README.md, "The optimizer's clip norm"): XLA:CPU compiles every leaf's reduction
# as a kernel of its own (203 leaves at tiny size: 455 kernels, ~1.4 s), while a concatenated reduction
# costs ~7 ns per element in the step (a few ms at tiny size, ~1.8 s at full size, where the per-leaf
# reductions take ~50 ms).
FLAT_NORM_MAX_ELEMENTS = 1 << 22


def _clip_norm(grads, has_grad, clipped, keys) -> jax.Array:
    """The total L2 norm of the clipped leaves that have a gradient (``has_grad``: a traced bool per leaf,
    the same for every leaf of one ``keys`` entry, its group and whether it is never trained)."""
    picked = [i for i, clip in enumerate(clipped) if clip]
    if not picked:
        return jnp.zeros([], jnp.float32)
    if sum(int(grads[i].size) for i in picked) > FLAT_NORM_MAX_ELEMENTS:
        sq = [jnp.where(has_grad[i], jnp.sum(jnp.square(grads[i].astype(jnp.float32))), 0.0) for i in picked]
        return jnp.sqrt(sum(sq))
    by_key: dict = {}
    for i in picked:
        by_key.setdefault(keys[i], []).append(i)
    sq = []
    for members in by_key.values():
        flat = jnp.concatenate([grads[i].astype(jnp.float32).reshape(-1) for i in members])
        sq.append(jnp.where(has_grad[members[0]], jnp.sum(jnp.square(flat)), 0.0))
    return jnp.sqrt(sum(sq))


# ----------------------------------------------------------------------------------------------------
# The transformation.

def three_stage_adamw(config: ThreeStageConfig) -> optax.GradientTransformation:
    """AdamW with the three-stage schedule and torch gradient clipping; returns final updates
    (apply with `optax.apply_updates`). `update` needs `params` (decoupled weight decay)."""
    if not isinstance(config, ThreeStageConfig):
        raise ConfigError(f"three_stage_adamw needs a ThreeStageConfig, got {type(config).__name__}")
    b1, b2, eps = config.b1, config.b2, config.eps
    # 1 - beta**count as -expm1(count * log(beta)): float32 `1 - 0.999**1` would be off by 1.3e-5
    # relative (0.999 is not exact in float32); torch forms it in float64.
    log_b1 = math.log(b1) if b1 > 0.0 else -math.inf
    log_b2 = math.log(b2) if b2 > 0.0 else -math.inf

    def init(params):
        _assign(config, parameter_names(params))  # fail early on bad coverage
        # zeros_like keeps each parameter's sharding when called outside jit.
        return ThreeStageState(
            step=jnp.zeros([], jnp.int32),
            count={g: jnp.zeros([], jnp.int32) for g in config.groups()},
            mu=jax.tree.map(jnp.zeros_like, params),
            nu=jax.tree.map(jnp.zeros_like, params))

    def update(updates, state, params=None):
        if params is None:
            raise ConfigError("three_stage_adamw.update needs params (decoupled weight decay)")
        treedef = jax.tree.structure(updates)
        for what, tree in (("params", params), ("state.mu", state.mu), ("state.nu", state.nu)):
            if jax.tree.structure(tree) != treedef:
                raise ConfigError(f"three_stage_adamw.update: {what} has another tree structure than the "
                                  f"gradients ({jax.tree.structure(tree)} vs {treedef})")
        groups, never_trained = _assign(config, parameter_names(updates))
        grads = treedef.flatten_up_to(updates)
        ps = treedef.flatten_up_to(params)
        mus = treedef.flatten_up_to(state.mu)
        nus = treedef.flatten_up_to(state.nu)

        stage = _traced_stage(config, state.step)
        lrs = _traced_learning_rates(config, stage)
        decay_factors = _traced_decay_factors(config, stage)
        group_trainable = _traced_trainable(config, stage)
        # A leaf "has a gradient" (torch: grad is not None) when its group trains and it is not one
        # of the parameters the original never feeds a gradient to.
        has_grad = [jnp.logical_and(group_trainable[g], not never)
                    for g, never in zip(groups, never_trained)]

        # The critic has its own optimizer in the original: it is not clipped and not in the norm.
        clipped = [g != CRITIC for g in groups]
        if config.max_grad_norm is not None:
            # clip_grad_norm_ over the parameters that have a gradient at this step.
            keys = [(g, bool(never)) for g, never in zip(groups, never_trained)]
            total_norm = _clip_norm(grads, has_grad, clipped, keys)
            clip_scale = jnp.minimum(config.max_grad_norm / (total_norm + 1e-6), 1.0)
        else:
            clip_scale = jnp.ones([], jnp.float32)

        count = {g: state.count[g] + group_trainable[g].astype(jnp.int32) for g in config.groups()}
        new_updates, new_mus, new_nus = [], [], []
        for grad, p, m, v, group, h, clip in zip(grads, ps, mus, nus, groups, has_grad, clipped):
            lr = lrs[group]
            # A frozen group's count may still be 0: keep the (discarded) arithmetic finite.
            c = jnp.maximum(count[group], 1).astype(jnp.float32)
            bias_correction1 = -jnp.expm1(c * jnp.float32(log_b1))
            bias_correction2 = -jnp.expm1(c * jnp.float32(log_b2))
            g32 = grad.astype(jnp.float32) * clip_scale if clip else grad.astype(jnp.float32)
            m32, v32, p32 = m.astype(jnp.float32), v.astype(jnp.float32), p.astype(jnp.float32)
            m_new = m32 + (1.0 - b1) * (g32 - m32)  # torch exp_avg.lerp_(grad, 1 - beta1)
            v_new = b2 * v32 + (1.0 - b2) * g32 * g32
            step_size = lr / bias_correction1
            denom = jnp.sqrt(v_new) / jnp.sqrt(bias_correction2) + eps
            # torch: p.mul_(1 - lr * wd), then p.addcdiv_(exp_avg, denom, value=-step_size).
            p_new = p32 * decay_factors[group] - step_size * (m_new / denom)
            # p + (p_new - p) gives back p_new exactly whenever the two are within a factor 2.
            u = (p_new - p32).astype(p.dtype)
            # -0.0 is the one additive identity that leaves every float bit-identical (even -0.0).
            new_updates.append(jnp.where(h, u, jnp.full_like(u, -0.0)))
            new_mus.append(jnp.where(h, m_new.astype(m.dtype), m))
            new_nus.append(jnp.where(h, v_new.astype(v.dtype), v))

        new_state = ThreeStageState(
            step=state.step + 1,
            count=count,
            mu=treedef.unflatten(new_mus),
            nu=treedef.unflatten(new_nus))
        return treedef.unflatten(new_updates), new_state

    return optax.GradientTransformation(init, update)
