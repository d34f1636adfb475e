#!/usr/bin/env python
"""Where a compiled DUET-Imagine rollout spends its time, kernel by kernel (XLA:CPU or any backend whose
profiler reports XLA ops).

    python benchmarks/kernel_profile.py                          # tiny argmax, 15 decisions, one device
    python benchmarks/kernel_profile.py --run full_argmax_15 --calls 2
    python benchmarks/kernel_profile.py --cpu-devices 2          # the batch split over two XLA:CPU devices

The rollout of ``benchmarks/duet_speed.py`` (same setup: random weights, batch 8, 80 tokens, 3 imaginations,
the sample world's val_unseen paths) is compiled with XLA's optimized module written to a temporary folder,
run ``--warmup`` times, then ``--calls`` times under ``jax.profiler``. Every kernel the trace reports
(``hlo_op``) is joined with the optimized module: its source location (the innermost project function of the
first matmul of a fusion, else of the fusion's root) and, for matmuls, the FLOPs from the operand shapes.
Printed and written (``--out``): per call the wall time, the time some kernel was running (busy), the sum of
the kernels' times (sum / busy = how many kernels ran at once on average), kernels per call, the matmul
kernels' share and GFLOP/s, and the kernel time by project function. This is what the floor statements of
benchmarks/README.md ("Where the tiny argmax rollout's time goes") are measured with.
"""
from __future__ import annotations

import argparse
import collections
import gzip
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROLLOUT_RUNS = ("tiny_argmax_15", "full_argmax_15", "tiny_argmax", "full_argmax", "tiny_teacher", "full_teacher")
# the model's building blocks: a kernel is labelled by the first project function outside them (the encoder
# or GraphMap step that called them), with the block named first
BLOCKS = {"dense", "_matmul", "layer_norm", "attention_probs", "multi_head_context", "bert_attention", "bert_ffn",
          "split_heads", "merge_heads", "gelu", "embed", "dropout", "attention_kv", "_select", "<lambda>"}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--run", default="tiny_argmax_15", choices=ROLLOUT_RUNS)
    p.add_argument("--calls", type=int, default=5, help="profiled calls")
    p.add_argument("--warmup", type=int, default=3, help="untimed calls before profiling (the first compiles)")
    p.add_argument("--cpu-devices", type=int, default=1,
                   help="XLA:CPU devices to split the batch over (a data mesh; imaginejax --cpu-devices)")
    p.add_argument("--top", type=int, default=30, help="rows of the by-function table")
    p.add_argument("--out", default=None, help="write the record here (JSON)")
    return p.parse_args(argv)


# ------------------------------------------------------------------------------ optimized module


def read_module(text: str) -> dict:
    """op name -> {'frames': [(file, function, line), ...] innermost first, 'dot_flops': int} for every
    instruction of an optimized HLO module dump (its FileNames / FunctionNames / FileLocations / StackFrames
    tables give each op's Python stack)."""
    files, funcs, locs, frames = {}, {}, {}, {}
    section = None
    comp_ops: dict[str, list] = {}
    shapes: dict[str, list[int]] = {}
    ops: dict[str, dict] = {}
    cur = None
    for line in text.split("\n"):
        s = line.strip()
        if s in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            section = s
            continue
        if section and s and not s.startswith(("%", "ROOT", "ENTRY", "}")):
            i, rest = s.split(" ", 1)
            if section == "FileNames":
                files[int(i)] = Path(rest.strip('"')).name
            elif section == "FunctionNames":
                funcs[int(i)] = rest.strip('"')
            elif section == "FileLocations":
                m = re.match(r"\{file_name_id=(\d+) function_name_id=(\d+) line=(\d+)", rest)
                locs[int(i)] = (files[int(m[1])], funcs[int(m[2])], int(m[3]))
            else:
                m = re.match(r"\{file_location_id=(\d+) parent_frame_id=(\d+)", rest)
                frames[int(i)] = (int(m[1]), int(m[2]) - 1)   # printed 1-based, 0 = no parent
            continue
        section = None
        m = re.match(r"^(?:ENTRY )?%([\w.\-]+) .*\{$", line)
        if m and not line.startswith(" "):
            cur = m[1]
            comp_ops[cur] = []
            continue
        m = re.match(r"\s+(?:ROOT )?%([\w.\-]+) = (\w+)\[([\d,]*)\]", line)
        if not m:
            continue
        name = m[1]
        shapes[name] = [int(x) for x in m[3].split(",") if x]
        fid = re.search(r"stack_frame_id=(\d+)", line)
        calls = re.search(r"calls=%([\w.\-]+)", line)
        flops = 0
        d = re.search(r" dot\(%([\w.\-]+), %([\w.\-]+)\).*?lhs_contracting_dims=\{([\d,]*)\}", line)
        if d and d[1] in shapes:
            k = 1
            for ax in d[3].split(","):
                k *= shapes[d[1]][int(ax)]
            out = 1
            for x in shapes[name]:
                out *= x
            flops = 2 * out * k
        ops[name] = {"frame": int(fid[1]) if fid else 0, "calls": calls[1] if calls else None,
                     "dot_flops": flops, "is_dot": bool(d)}
        if cur is not None:
            comp_ops[cur].append(name)

    def chain(fid):
        out, seen = [], set()
        while fid > 0 and fid in frames and fid not in seen:
            seen.add(fid)
            loc, parent = frames[fid]
            out.append(locs[loc])
            fid = parent
        return out

    result = {}
    for name, o in ops.items():
        inner = comp_ops.get(o["calls"], []) if o["calls"] else []
        dots = [ops[x] for x in inner if ops[x]["is_dot"]]
        frame = dots[0]["frame"] if dots else o["frame"]
        result[name] = {"frames": chain(frame),
                        "dot_flops": sum(x["dot_flops"] for x in dots) if inner else o["dot_flops"],
                        "matmul": bool(dots) or o["is_dot"]}
    return result


def label(frames) -> str:
    if not frames:
        return "(no source: copies, parameters)"
    names = [f[1] for f in frames]
    block = names[0] if names[0] in BLOCKS else None
    caller = next((n for n in names if n not in BLOCKS), names[0])
    return f"{block} in {caller}" if block else caller


# ------------------------------------------------------------------------------------------ trace


def kernel_events(trace_dir: str) -> list[dict]:
    path = sorted(Path(trace_dir).rglob("*.trace.json.gz"))[-1]
    with gzip.open(path) as f:
        d = json.load(f)
    out = []
    for e in d["traceEvents"]:
        op = e.get("args", {}).get("hlo_op") if e.get("ph") == "X" else None
        # control flow (while / conditional / call) wraps kernels that are reported themselves
        if op and not re.match(r"(while|cond|conditional|call)\b", op):
            out.append({"op": op, "ts": e["ts"], "dur": e["dur"], "tid": (e["pid"], e["tid"])})
    return out


def union_us(intervals) -> float:
    total, end = 0.0, None
    start = None
    for s, e in sorted(intervals):
        if start is None or s > end:
            if start is not None:
                total += end - start
            start, end = s, e
        else:
            end = max(end, e)
    return total + (end - start if start is not None else 0.0)


def summarise(events, module, calls: int, wall_ms: list[float], top: int) -> dict:
    by_label = collections.defaultdict(lambda: [0.0, 0])
    mm_us = mm_flops = 0.0
    mm_n = 0
    unknown = 0
    for e in events:
        info = module.get(e["op"])
        if info is None:
            unknown += 1
            lab = "(not in the module)"
        else:
            lab = label(info["frames"])
            if info["matmul"]:
                mm_us += e["dur"]
                mm_flops += info["dot_flops"]
                mm_n += 1
                lab += " [matmul]"
        by_label[lab][0] += e["dur"]
        by_label[lab][1] += 1
    sum_us = sum(e["dur"] for e in events)
    busy_us = union_us([(e["ts"], e["ts"] + e["dur"]) for e in events])
    rows = sorted(by_label.items(), key=lambda kv: -kv[1][0])
    return {
        "calls_profiled": calls,
        "wall_ms_per_call_unprofiled_median": round(sorted(wall_ms)[len(wall_ms) // 2], 2),
        "busy_ms_per_call": round(busy_us / calls / 1e3, 2),
        "kernel_ms_per_call": round(sum_us / calls / 1e3, 2),
        "kernels_running_at_once": round(sum_us / busy_us, 3) if busy_us else None,
        "threads_running_kernels": len({e["tid"] for e in events}),
        "kernels_per_call": round(len(events) / calls),
        "kernels_not_in_module": unknown,
        "matmul_kernels_per_call": round(mm_n / calls),
        "matmul_ms_per_call": round(mm_us / calls / 1e3, 2),
        "matmul_share_of_kernel_time": round(mm_us / sum_us, 3) if sum_us else None,
        "matmul_gflop_per_s": round(mm_flops / mm_us / 1e3, 1) if mm_us else None,
        "matmul_what": "kernels holding a dot (XLA:CPU fuses the attention's scale, mask and softmax max / exp into "
                       "the score matmul): their time includes that work, their FLOPs count the dots only",
        "by_function": [{"what": k, "ms_per_call": round(v[0] / calls / 1e3, 3), "kernels_per_call": round(v[1] / calls, 1)}
                        for k, v in rows[:top]],
    }


def main(argv=None) -> int:
    args = parse_args(argv)
    dump = tempfile.mkdtemp(prefix="kernel_profile_")
    flags = os.environ.get("XLA_FLAGS", "")
    flags += f" --xla_dump_to={dump}/hlo --xla_dump_hlo_as_text --xla_dump_hlo_pass_re=NONE --xla_dump_hlo_module_re=.*_rollout.*"
    os.environ["XLA_FLAGS"] = flags
    sys.path.insert(0, str(HERE))
    # imported here: JAX reads XLA_FLAGS (the dump above) when it starts
    import duet_speed as DS
    import jax

    from imaginejax.agents import duet_agent as A

    spec = DS.RUNS[DS.BY_NAME[args.run]]
    ds_args = DS.parse_args(["--runs", spec.name, "--no-write", "--cpu-devices", str(args.cpu_devices)])
    if args.cpu_devices > 1:
        DS.use_cpu_devices(args.cpu_devices)
    su, params, batches, kw = DS.rollout_setup(spec, ds_args)

    def call(i):
        return jax.block_until_ready(A.jit_rollout(params, batches[i % len(batches)], None, **kw))

    t0 = time.perf_counter()
    call(0)
    first_s = time.perf_counter() - t0
    for i in range(1, args.warmup):
        call(i)
    wall = []
    for i in range(max(args.calls, 3)):
        t0 = time.perf_counter()
        call(i)
        wall.append((time.perf_counter() - t0) * 1e3)
    trace = os.path.join(dump, "trace")
    jax.profiler.start_trace(trace)
    for i in range(args.calls):
        call(i)
    jax.profiler.stop_trace()
    # (the buffer-assignment / live-range / memory reports beside it end otherwise)
    mods = sorted(Path(dump, "hlo").glob("*jit__rollout*after_optimizations.txt"))
    if not mods:
        raise SystemExit(f"error: no optimized rollout module was dumped under {dump}/hlo")
    module = read_module(mods[-1].read_text())
    rec = {"schema": "imaginejax.benchmarks.kernel_profile/1", "run": spec.name, "what": spec.what,
           "backend": jax.default_backend(), "devices": args.cpu_devices,
           "first_call_s": round(first_s, 2), "batch": DS.BATCH, "machine": DS.machine_info(),
           **summarise(kernel_events(trace), module, args.calls, wall, args.top)}
    print(f"{spec.name} ({rec['devices']} device(s)): {rec['wall_ms_per_call_unprofiled_median']} ms a call unprofiled; "
          f"kernels busy {rec['busy_ms_per_call']} ms, kernel time {rec['kernel_ms_per_call']} ms "
          f"({rec['kernels_running_at_once']} at once), {rec['kernels_per_call']} kernels a call")
    print(f"matmul kernels: {rec['matmul_kernels_per_call']} a call, {rec['matmul_ms_per_call']} ms "
          f"({100 * rec['matmul_share_of_kernel_time']:.0f}% of kernel time), {rec['matmul_gflop_per_s']} GFLOP/s")
    for r in rec["by_function"]:
        print(f"  {r['ms_per_call']:8.2f} ms {r['kernels_per_call']:7.1f}  {r['what']}")
    if args.out:
        from imaginejax.atomic import atomic_write_json
        atomic_write_json(Path(args.out), rec)
    return 0


if __name__ == "__main__":
    sys.exit(main())
