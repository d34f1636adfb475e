"""XLA:CPU's cheap backend for test programs whose checks hold for any correct build (imported by the
tests, not collected).

LLVM optimization off (what ``jax_disable_most_optimizations`` sets): the same HLO, i.e. the same
computation, about 35% less compile, about 4x slower code (measured on a 30-layer MLP gradient, 2 shared
cores: compile 9.7 -> 6.2 CPU-s, run 1.6 -> 6.1 CPU-s). So only for programs that run once or a few
times (a gradient checked for which parameters get one, a short train of a tiny model), never for one
that trains or evaluates for long, and never for the replays of the original's recorded fixtures, which
keep the default compilation. Results are within float32 rounding of the default build, but not bit
for bit: compare a cheap program only with itself or with another cheap one. The persistent cache keys
on these options, so nothing is shared with default builds.
"""
from __future__ import annotations

import contextlib

# for jax.jit(..., compiler_options=CHEAP_COMPILE)
CHEAP_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}

# LLVM optimization level 0 alone, as jax.jit keyword arguments (``jax.jit(f, **SMALL_JIT)``): for tests
# that compare two programs of one model built the same way (or with the eager reference), which keep
# every tolerance's meaning; ~45% less compile measured on a bucketed training gradient (54 -> 30 CPU-s,
# gradients within 6e-7 of the default build's). Never for the replays of the original's fixtures.
SMALL_JIT = dict(compiler_options={"xla_backend_optimization_level": 0})


@contextlib.contextmanager
def cheap_compile():
    """Every program compiled inside (jits inside library code too) gets CHEAP_COMPILE's options. JAX's
    in-memory caches do not key on the option, so they are cleared on entry (no default executable serves
    a cheap caller: what a test compares inside is built one way) and on exit (no cheap executable serves
    a later default caller)."""
    import jax

    before = jax.config.read("jax_disable_most_optimizations")
    jax.clear_caches()
    jax.config.update("jax_disable_most_optimizations", True)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", before)
        jax.clear_caches()
