#!/usr/bin/env python
"""In-process A/B timing of DUET rollout / train-step variants (the speed work on the train step and rollouts).

Separate benchmark runs on a shared 2-core VM drift by +-15% over minutes, more than most single
changes are worth. This script compiles every variant in ONE process and then alternates them call by
call (A B C A B C ...), so slow drifts hit all variants alike. Shapes, world and weights are those of
``duet_speed.py`` (its ``Setup``).

  python benchmarks/duet_ab.py --size full --kind argmax15 --variants old_width,default
  python benchmarks/duet_ab.py --size full --kind teacher --variants old_width+no_view_buckets,no_view_buckets,default
  python benchmarks/duet_ab.py --size full --kind train --variants threefry+old_width,default,default+early_exit --repeats 3

Variants ('+'-joined modifiers of the current defaults):
  default          the current code path
  old_width        panoramas padded to C + 35 slots (the width before WorldArrays.pano_view_ids) and no
                   panorama buckets, i.e. the previous behaviour
  no_view_buckets  CompileConfig.view_buckets=()    no_map_buckets  CompileConfig.map_buckets=()
  train_buckets    explicit map_buckets=(16, 24, 40), view_buckets=(38,): the buckets also in training
  early_exit       CompileConfig.early_exit=True (the ended-step lax.cond also in training)
  no_early_exit    CompileConfig.early_exit=False
  unroll           CompileConfig.unroll_steps=True   no_unroll  CompileConfig.unroll_steps=False
  remat            CompileConfig.bucket_remat=True   no_remat   CompileConfig.bucket_remat=False
  step_remat       CompileConfig.step_remat=True     no_step_remat  CompileConfig.step_remat=False
  map_buckets      explicit map_buckets=(16, 24, 40) only (the panorama keeps its defaults)
  no_cap           the unrolled loop without the per-step GraphMap width cap (duet_agent.map_width_cap)
  plain_dense      layers.dense as a plain jnp.matmul (autodiff's backward, no optimization barrier)
  plan             CompileConfig.teacher_map_widths planned over the run's episodes (teacher / train kinds)
  threefry         dropout masks from jax.random.bernoulli (threefry) instead of layers.keyed_bits
Train variants share the parameters and are not donated unless ``--donate`` (each variant then
trains its own copy, donated, as duet_speed.py run 3); undonated times include allocating the new
parameters and optimizer state.
"""
from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

MODIFIERS = ("default", "old_width", "no_view_buckets", "no_map_buckets", "train_buckets", "early_exit",
             "no_early_exit", "threefry", "unroll", "no_unroll", "remat", "no_remat", "step_remat", "no_step_remat",
             "map_buckets", "no_cap", "plain_dense", "plan")


def threefry_dropout(x, rate, rng):
    """The dropout of layers.dropout before keyed_bits: jax.random.bernoulli (threefry)."""
    import jax
    import jax.numpy as jnp

    if rng is None or rate <= 0.0:
        return x
    return jnp.where(jax.random.bernoulli(rng, 1.0 - rate, x.shape), x / (1.0 - rate), jnp.zeros_like(x))


def build(variant: str, su, kind: str, opt, donate: bool = False):
    import jax
    import jax.numpy as jnp
    import optax

    from imaginejax.agents import duet_agent as A

    mods = set(variant.split("+"))
    unknown = mods - set(MODIFIERS)
    if unknown:
        raise SystemExit(f"unknown variant modifier(s) {sorted(unknown)}; known: {', '.join(MODIFIERS)}")
    env, agent = su.env, su.agent
    compiled = dataclasses.replace(su.compile, force_max_steps=(kind == "argmax15"))
    if "old_width" in mods:
        W = env.world
        C, P = W.cand_nodes.shape[-1], W.pano_view_ids.shape[-1]
        env = env._replace(world=W._replace(pano_view_ids=jnp.pad(
            W.pano_view_ids, ((0, 0), (0, 0), (0, C + 35 - P)), constant_values=-1)))
        compiled = dataclasses.replace(compiled, view_buckets=())
    for mod, field, value in (("no_view_buckets", "view_buckets", ()), ("no_map_buckets", "map_buckets", ()),
                              ("train_buckets", "map_buckets", (16, 24, 40)), ("train_buckets", "view_buckets", (38,)),
                              ("early_exit", "early_exit", True), ("no_early_exit", "early_exit", False),
                              ("unroll", "unroll_steps", True), ("no_unroll", "unroll_steps", False),
                              ("remat", "bucket_remat", True), ("no_remat", "bucket_remat", False),
                              ("step_remat", "step_remat", True), ("no_step_remat", "step_remat", False),
                              ("map_buckets", "map_buckets", (16, 24, 40))):
        if mod in mods:
            compiled = dataclasses.replace(compiled, **{field: value})
    if "plan" in mods:
        compiled = dataclasses.replace(compiled, teacher_map_widths=A.teacher_map_widths(su.world, su.episodes,
                                                                                         agent.max_action_len))
    if kind in ("argmax", "argmax15", "teacher"):
        mode = "teacher" if kind == "teacher" else "argmax"
        f = jax.jit(lambda p, b, e: A.rollout(p, b, jax.random.PRNGKey(0), env=e, model_config=su.cfg,
                                              agent_config=agent, mode=mode, train=False,
                                              compile_config=compiled).logits)
        return lambda i: f(su.params, su.device_batches[i % len(su.device_batches)], env)

    def loss_fn(params, batch, rng):
        return A.rollout(params, batch, rng, env=env, model_config=su.cfg, agent_config=agent, mode="teacher",
                         train=True, compile_config=compiled).loss

    def train_step(params, opt_state, batch, rng):
        loss, grads = jax.value_and_grad(loss_fn)(params, batch, rng)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    if not donate:
        step = jax.jit(train_step)
        opt_state = opt.init(su.params)
        return lambda i: step(su.params, opt_state, su.device_batches[i % len(su.device_batches)],
                              jax.random.PRNGKey(i))[2]
    # donated, as duet_speed.py run 3: every variant trains its own copy of the parameters
    step = jax.jit(train_step, donate_argnums=(0, 1))
    state = {"params": jax.tree.map(jnp.copy, su.params)}
    state["opt"] = opt.init(state["params"])

    def call(i):
        state["params"], state["opt"], loss = step(state["params"], state["opt"],
                                                   su.device_batches[i % len(su.device_batches)], jax.random.PRNGKey(i))
        return loss
    return call


def main(argv=None) -> int:
    if argv is None:
        from imaginejax.runtime import reexec_with_jemalloc
        reexec_with_jemalloc()   # as duet_speed.py: jemalloc when installed (imaginejax/runtime.py)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", choices=("full", "tiny"), default="full")
    ap.add_argument("--kind", choices=("argmax", "argmax15", "teacher", "train"), default="argmax15",
                    help="argmax15: STOP masked, 15 decisions (duet_speed run 6 / 7)")
    ap.add_argument("--variants", default="old_width,default", help="comma list of '+'-joined modifiers")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per variant, alternated")
    ap.add_argument("--donate", action="store_true",
                    help="train: donate each variant's own copy of the parameters / optimizer state")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    import duet_speed as DS
    from imaginejax.agents import duet_agent as A
    from imaginejax.models import layers

    ds_args = DS.parse_args(["--runs", "1"])   # only its defaults are used
    steps = 6 if args.kind in ("teacher", "train") else 15
    su = DS.Setup(args.size, ds_args, pool=4 * DS.BATCH, path_lengths=(5, 6), max_action_len=steps)
    opt, opt_name = DS.make_optimizer(ds_args)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    fns = {}
    original_dropout, original_cap, original_matmul = layers.dropout, A.map_width_cap, layers._matmul
    for v in variants:
        # layers.dropout / map_width_cap / layers._matmul are looked up at trace time, which is the first call
        layers.dropout = threefry_dropout if "threefry" in v.split("+") else original_dropout
        A.map_width_cap = (lambda step, max_cands, full: full) if "no_cap" in v.split("+") else original_cap
        # plain_dense: dense's matmul without the custom backward (autodiff's transpose)
        layers._matmul = jnp.matmul if "plain_dense" in v.split("+") else original_matmul
        try:
            fns[v] = build(v, su, args.kind, opt, donate=args.donate)
            t0 = time.perf_counter()
            jax.block_until_ready(fns[v](0))
            print(f"{v}: compile + first call {time.perf_counter() - t0:.1f} s", flush=True)
        finally:
            layers.dropout, A.map_width_cap, layers._matmul = original_dropout, original_cap, original_matmul
    samples = {v: [] for v in variants}
    for r in range(args.repeats):
        for v in variants:
            t0 = time.perf_counter()
            jax.block_until_ready(fns[v](r + 1))
            samples[v].append((time.perf_counter() - t0) * 1e3)
    print(f"\n{args.size} {args.kind}, batch {DS.BATCH}, {args.repeats} alternated calls per variant"
          + (f" ({opt_name}, {'donated' if args.donate else 'not donated'})" if args.kind == "train" else ""))
    for v in variants:
        s = samples[v]
        print(f"  {v:34s} median {statistics.median(s):9.1f} ms   min {min(s):9.1f}   "
              f"samples {[round(x, 1) for x in s]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
