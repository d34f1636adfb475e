"""benchmarks/kernel_profile.py's reading of XLA's optimized module and of the profiler's trace, on a small
program compiled and profiled here (the script itself runs a DUET rollout: benchmarks/README.md)."""
from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import kernel_profile as KP  # noqa: E402


def projection(x, w):
    return jnp.tanh(x @ w)


def two_layers(x, w1, w2):
    return projection(projection(x, w1), w2).sum()


def test_union_of_kernel_intervals():
    # two threads' kernels overlapping by 2 us, a gap, one nested inside another
    assert KP.union_us([(0, 5), (3, 8), (10, 12), (10.5, 11)]) == 10.0
    assert KP.union_us([]) == 0.0


def test_module_and_trace_give_each_kernel_its_source_and_flops(tmp_path):
    x, w1, w2 = (jnp.asarray(np.random.default_rng(0).standard_normal(s), jnp.float32)
                 for s in ((64, 32), (32, 48), (48, 16)))
    compiled = jax.jit(two_layers).lower(x, w1, w2).compile(compiler_options={
        "xla_dump_to": str(tmp_path / "hlo"), "xla_dump_hlo_as_text": True, "xla_dump_hlo_pass_re": "NONE",
        "xla_dump_hlo_module_re": ".*two_layers.*"})
    (text,) = (tmp_path / "hlo").glob("*two_layers*after_optimizations.txt")
    module = KP.read_module(text.read_text())
    matmuls = {name: o for name, o in module.items() if o["matmul"]}
    # the two dots (each alone or in a fusion), with their FLOPs from the operand shapes
    flops = sorted({o["dot_flops"] for o in matmuls.values() if o["dot_flops"]})
    assert flops == sorted({2 * 64 * 32 * 48, 2 * 64 * 48 * 16}), flops
    for o in matmuls.values():
        if o["dot_flops"]:
            names = [f[1] for f in o["frames"]]
            assert names[0] == "projection" and "two_layers" in names, names
    assert KP.label([("m.py", "gelu", 1), ("m.py", "bert_ffn", 2), ("m.py", "encode_panorama", 3)]) == \
        "gelu in encode_panorama"
    assert KP.label([]).startswith("(no source")

    jax.block_until_ready(compiled(x, w1, w2))
    trace = tmp_path / "trace"
    jax.profiler.start_trace(str(trace))
    for _ in range(3):
        jax.block_until_ready(compiled(x, w1, w2))
    jax.profiler.stop_trace()
    events = KP.kernel_events(str(trace))
    rec = KP.summarise(events, module, calls=3, wall_ms=[1.0, 2.0, 3.0], top=10)
    assert rec["kernels_not_in_module"] == 0
    assert rec["matmul_kernels_per_call"] == 2
    # every call runs the same kernels
    assert len(events) % 3 == 0 and rec["kernels_per_call"] == len(events) // 3
    assert rec["busy_ms_per_call"] <= rec["kernel_ms_per_call"] + 1e-9
    assert rec["wall_ms_per_call_unprofiled_median"] == 2.0
    assert any(r["what"] == "projection [matmul]" for r in rec["by_function"]), rec["by_function"]
