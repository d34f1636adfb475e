"""FLOP accounting for the benchmark records: XLA's own count of a compiled program, an analytic count of
DUET-Imagine's matmuls to check it against, and the dense-matmul peak of the device measured in the same
process, so a record says how far a run is from the machine's limit.

    cost = compiled_cost(jitted, *args, **kwargs)      # XLA cost analysis: flops, bytes accessed
    peak = matmul_peak()                               # GFLOP/s of a timed jnp.dot loop, this device
    ana  = duet_step_flops(cfg, ...)                   # analytic matmul FLOPs of one forward step
    roofline(flops, seconds, peak)                     # achieved GFLOP/s and the fraction of the peak

How XLA counts (``Compiled.cost_analysis()``, HloCostAnalysis): a multiply-add is 2 FLOPs; the body of a
``while`` loop (a rolled ``lax.scan``, the early-exit step loop) is counted ONCE whatever its trip count;
a ``lax.cond`` / ``lax.switch`` counts its costliest branch. So XLA's figure is a per-program static
count: for the straight-line train step (unrolled steps, no branches) it is the FLOPs of a call; for a
rolled rollout it is one step plus everything outside the loop, and the FLOPs of a call are the analytic
count over the steps really computed (``duet_rollout_flops``). Each record says which it used.

Used by benchmarks/duet_speed.py and benchmarks/device_check.py; this is a module, not a test.
"""
from __future__ import annotations

import math
import re
import time


# ------------------------------------------------------------------------------------------ XLA's count


def compiled_cost(jitted, *args, **kwargs) -> dict:
    """XLA's cost analysis of ``jitted`` compiled for these arguments (a second lowering + compile of the
    program: its time is recorded as ``analysis_compile_s``, never added to the run's compile time)."""
    t0 = time.perf_counter()
    lowered = jitted.lower(*args, **kwargs)
    compiled = lowered.compile()
    seconds = time.perf_counter() - t0
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):   # older JAX: one dict per program
        cost = cost[0] if cost else {}
    cost = dict(cost or {})
    out = {"xla_flops": float(cost.get("flops", float("nan"))),
           "xla_transcendentals": float(cost.get("transcendentals", 0.0)),
           "xla_bytes_accessed": float(cost.get("bytes accessed", float("nan"))),
           "analysis_compile_s": round(seconds, 3)}
    try:
        out["dot_ops_by_dtype"] = dot_dtypes(lowered.as_text())
    except Exception as e:  # noqa: BLE001 - text of an unusual program: the figure is only informative
        out["dot_ops_by_dtype"] = {"error": str(e)}
    try:
        mem = compiled.memory_analysis()
        if mem is not None:
            out["xla_memory"] = {k: int(getattr(mem, k)) for k in (
                "argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes",
                "generated_code_size_in_bytes") if hasattr(mem, k)}
    except Exception:  # noqa: BLE001 - not every backend / version implements it
        pass
    return out


_DOT = re.compile(r"stablehlo\.dot_general[^\n]*->\s*tensor<([^>]*)>")


def dot_dtypes(stablehlo_text: str) -> dict:
    """The program's matmuls (``stablehlo.dot_general``, as JAX lowered it, before XLA's own rewrites) counted
    by result element type: which dtype the model really multiplies in (a bf16 run whose dots stay f32
    promotes somewhere)."""
    counts: dict = {}
    for m in _DOT.finditer(stablehlo_text):
        dt = m.group(1).split("x")[-1]
        counts[dt] = counts.get(dt, 0) + 1
    return dict(sorted(counts.items()))


# ------------------------------------------------------------------------------------------ the peak


def matmul_peak(n: int | None = None, dtype: str = "float32", seconds: float = 1.0, device=None,
                before: dict | None = None) -> dict:
    """The dense matmul rate of this device: an (n, n) x (n, n) ``jnp.dot`` of ``dtype`` in a jitted loop
    of ``inner`` products, timed until ``seconds`` have passed; the best of the timed calls (a peak, not a
    typical value). n: 1024 on CPU, 8192 on accelerators. ``before``: an earlier measurement of the same
    process; the better of the two is returned, both figures kept (``gflops_each``)."""
    import jax
    import jax.numpy as jnp

    device = device or jax.devices()[0]
    if n is None:
        n = 1024 if device.platform == "cpu" else 8192
    inner = 4 if device.platform == "cpu" else 32
    dt = jnp.dtype(dtype)
    key = jax.random.PRNGKey(0)
    a = jax.device_put(jax.random.normal(key, (n, n), dt) / math.sqrt(n), device)
    b = jax.device_put(jax.random.normal(jax.random.fold_in(key, 1), (n, n), dt) / math.sqrt(n), device)

    @jax.jit
    def loop(a, b):
        def body(_, x):
            return jnp.dot(x, b, preferred_element_type=dt)
        return jax.lax.fori_loop(0, inner, body, a)

    jax.block_until_ready(loop(a, b))   # compile + warm up
    best, calls, t_end = math.inf, 0, time.perf_counter() + seconds
    while calls < 3 or time.perf_counter() < t_end:
        t0 = time.perf_counter()
        jax.block_until_ready(loop(a, b))
        best = min(best, time.perf_counter() - t0)
        calls += 1
    flops = 2.0 * n ** 3 * inner
    if before is not None and before.get("best_call_s") and before["n"] == n and before["dtype"] == dtype:
        earlier = before["best_call_s"]
        each = [before["gflops"], round(flops / best / 1e9, 2)]
        calls += before["calls"]
        best = min(best, earlier)
    else:
        each = [round(flops / best / 1e9, 2)]
    return {"gflops_each": each, "dtype": dtype, "n": n, "products_per_call": inner, "calls": calls, "best_call_s": round(best, 6),
            "gflops": round(flops / best / 1e9, 2), "device": str(device), "device_kind": device.device_kind,
            "how": f"best of {calls} calls of a jitted loop of {inner} ({n}x{n}) @ ({n}x{n}) jnp.dot, {dtype}"
                   + (" (measured before and after the run)" if len(each) > 1 else "")}


def roofline(flops: float | None, seconds: float | None, peak: dict | None) -> dict:
    """Achieved GFLOP/s of ``flops`` done in ``seconds``, and that as a fraction of ``peak['gflops']``."""
    if not flops or not seconds or not math.isfinite(flops):
        return {"achieved_gflops": None, "fraction_of_peak": None}
    achieved = flops / seconds / 1e9
    frac = achieved / peak["gflops"] if peak and peak.get("gflops") else None
    return {"achieved_gflops": round(achieved, 2), "fraction_of_peak": None if frac is None else round(frac, 4)}


# ------------------------------------------------------------------------------------------ DUET's matmuls


def _bert_self_layer(n: int, h: int, i: int) -> float:
    """One BERT layer's matmuls on n tokens: Q, K, V, output projections, scores, context, the FFN."""
    return 2.0 * n * (4 * h * h + 2 * h * i) + 4.0 * n * n * h


def _cross_modal_layer(n: int, m: int, h: int, i: int) -> float:
    """One DUET cross-modal layer on n visual tokens attending to m context tokens whose keys / values are
    cached once per episode (counted in ``duet_episode_flops``): cross Q + output, scores + context over
    m, then a BERT self-attention layer (without its FFN counted twice) and the FFN."""
    cross = 2.0 * n * 2 * h * h + 4.0 * n * m * h
    self_attn = 2.0 * n * 4 * h * h + 4.0 * n * n * h
    ffn = 2.0 * n * 2 * h * i
    return cross + self_attn + ffn


def duet_episode_flops(cfg, batch: int, text_len: int, imagination_slots: int) -> dict:
    """Matmul FLOPs done once per batch of episodes (forward): the language encoder (``num_l_layers`` BERT
    layers on the text), the imagination MLP, and the cached cross-attention keys / values of the text +
    imagination context for both cross-modal encoders."""
    h, i = cfg.hidden_size, cfg.intermediate_size
    k = imagination_slots if cfg.use_imagination else 0
    m = text_len + k
    text = cfg.num_l_layers * _bert_self_layer(text_len, h, i)
    imag = 2.0 * k * (cfg.imagination_feat_size * cfg.imagination_mlp_hidden + cfg.imagination_mlp_hidden * h) \
        if cfg.use_imagination else 0.0
    kv = 2 * cfg.num_x_layers * 2 * (2.0 * m * h * h)
    return {"language_encoder": batch * text, "imagination_mlp": batch * imag, "context_kv": batch * kv}


def duet_step_flops(cfg, batch: int, text_len: int, imagination_slots: int, view_width: int,
                    map_width: int) -> dict:
    """Matmul FLOPs of one navigation step (forward) of a batch: the panorama embedding and encoder on
    ``view_width`` views, the fine-scale encoder on [stop] + the views, the coarse-scale encoder on
    ``map_width`` GraphMap entries ([stop] + nodes), and the action heads (two-layer heads per token,
    the dynamic fusion gate)."""
    h, i = cfg.hidden_size, cfg.intermediate_size
    k = imagination_slots if cfg.use_imagination else 0
    m = text_len + k
    v, n = view_width, map_width
    pano = 2.0 * v * cfg.image_feat_size * h + cfg.num_pano_layers * _bert_self_layer(v, h, i)
    fine = cfg.num_x_layers * _cross_modal_layer(v + 1, m, h, i)
    coarse = cfg.num_x_layers * _cross_modal_layer(n, m, h, i)
    heads = 2.0 * (v + 1 + n) * h * h + 2.0 * 2 * h * h
    return {"panorama": batch * pano, "fine_encoder": batch * fine, "coarse_encoder": batch * coarse,
            "heads": batch * heads}


def duet_rollout_flops(cfg, batch: int, text_len: int, imagination_slots: int,
                       steps: list[tuple[int, int]], *, backward: bool = False) -> dict:
    """The analytic matmul count of a rollout: the per-episode part once, plus one ``duet_step_flops`` per
    (view_width, map_width) of ``steps``; ``backward``: times 3 (the backward computes the input and the
    weight gradient of every matmul, twice the forward's FLOPs). Returns the parts and ``total``."""
    parts = duet_episode_flops(cfg, batch, text_len, imagination_slots)
    for v, n in steps:
        for key, val in duet_step_flops(cfg, batch, text_len, imagination_slots, v, n).items():
            parts[key] = parts.get(key, 0.0) + val
    forward = float(sum(parts.values()))
    factor = 3.0 if backward else 1.0
    return {"forward_flops": forward, "total": forward * factor, "backward_factor": factor,
            "parts": {k: float(v) for k, v in parts.items()}, "steps": [list(s) for s in steps],
            "what": "matmuls only (projections, attention scores / context, FFNs, heads); "
                    + ("x3 for the backward" if backward else "forward")}


def agreement(xla_flops: float | None, analytic: float | None) -> float | None:
    """XLA's count / the analytic count (1.0: the same; > 1: XLA counts more, e.g. elementwise work)."""
    if not xla_flops or not analytic or not math.isfinite(xla_flops):
        return None
    return round(xla_flops / analytic, 4)


# ------------------------------------------------------------------------------------------ helpers


class LastCall:
    """Records the arguments of the last call of ``module.name`` (a jitted function) while active, so its
    compiled program can be asked for its cost afterwards (``compiled_cost(box.fn, *box.args,
    **box.kwargs)``: JAX keeps the executable, so this lowers and compiles nothing again).

        with LastCall(duet_agent, "_rollout_jit") as box:
            duet_agent.jit_rollout(...)
    ``box.error`` says why nothing was recorded (no such function, not a jitted one)."""

    def __init__(self, module, name: str):
        self.module, self.name = module, name
        self.fn = getattr(module, name, None)
        self.args = self.kwargs = None
        self.error = None if hasattr(self.fn, "lower") else f"{module.__name__}.{name} is not a jitted function"

    def __enter__(self):
        if self.error is None:
            def record(*args, **kwargs):
                self.args, self.kwargs = args, kwargs
                return self.fn(*args, **kwargs)
            setattr(self.module, self.name, record)
        return self

    def __exit__(self, *exc):
        if self.error is None:
            setattr(self.module, self.name, self.fn)
        if self.error is None and self.args is None:
            self.error = f"{self.module.__name__}.{self.name} was not called"

    def cost(self) -> dict:
        if self.error:
            return {"error": self.error}
        return compiled_cost(self.fn, *self.args, **self.kwargs)
