#!/usr/bin/env python
"""The device check: one command for the first lent accelerator (an H100: < 8 minutes), one JSON record.

    python benchmarks/device_check.py                 # on the accelerator: full size, writes benchmarks/results/
    python benchmarks/device_check.py --smoke --out rec.json    # the same code paths on a CPU, tiny

What it runs (each benchmark run in a process of its own, by benchmarks/duet_speed.py's own functions, so
peak device memory and RSS are per run):

1. full-size DUET-Imagine (random weights, 80-token instructions, 3 imaginations) at batch 8 and at
   ``--large-batch``: the argmax rollout (up to 15 decisions), the teacher rollout (6 steps, no gradient)
   and the train half-iteration (teacher forcing + backward + AdamW, donated), in float32; the train step
   also in bfloat16 (``train/loop.py``'s ``compute_dtype``: bf16 forward / backward, float32 master
   weights and optimizer). The rollouts have no dtype switch (predict / evaluation run float32): the
   record says so under ``not_supported`` instead of timing something else under that name.
   Per run: ms per batch, compile time (JAX's events), peak device memory (``memory_stats``), peak RSS,
   FLOPs per call (XLA's cost analysis, checked against the analytic matmul count; benchmarks/flops.py)
   and the fraction of the device's dense-matmul peak of the run's dtype, measured in the same process.
2. ``imaginejax predict`` end to end on a synthetic full-scale val_unseen (``imaginejax data synthesize``
   from ``--source``: the real graphs and R2R files; built while step 1 runs, it needs CPU only), with a
   random full-size DUET-Imagine checkpoint, by benchmarks/predict_full_scale.py's functions; compile
   cache off, so its compile time is a cold one.
3. the targets: val_unseen's 2,349 episodes < 15 s, a full-size train half-iteration at batch 8 < 50 ms,
   the bf16 train step within 24 GB of device memory; each met / not met / not measured.

On the lent machine (no network; the image's own JAX / optax / orbax): ``pip install --no-deps -e .``,
then this script with ``--source DIR`` where DIR holds ``connectivity/``, ``R2R/``, ``FGR2R/`` and
``R2R-Imagine/`` of the public data (~34 MB: copy them into an ignored folder of the checkout and carry it;
default: ``imaginejax data synthesize``'s own default, ``$IMAGINEJAX_DATA`` or ``../shared/data``).
``--smoke``: tiny configs with one layer per stack (1 language / 1 panorama / 1 cross-modal layer), 3
argmax / 2 teacher steps, every kind at batch 8 in float32 and the bf16 train step at batch 16, a 2-scan
synthetic val_unseen built from the bundled sample world and a tiny random plain DUET
(benchmarks/predict_full_scale.py ``checkpoint_config('smoke')``), every child compiled by XLA:CPU's cheap
backend (``SMOKE_XLA_FLAGS``: the same programs, ~40% less compile, slower code), so every code path above
runs on a CPU and no figure is judged (tests/test_device_check.py). Measured on the 2 shared cores
(load ~2): 114 s before these three cuts, 83 s after (argmax compile 5.8 s, the bf16 train step 34 s of
which ~5 s is AdamW's per-leaf update, predict 5.5 s). This is a script, not a test.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import duet_speed as DS  # noqa: E402
import predict_full_scale as PF  # noqa: E402

SCHEMA = "imaginejax.benchmarks.device_check/1"
TARGETS = {"predict_val_unseen_s": 15.0, "train_ms_at_batch_8": 50.0, "bf16_train_device_gb": 24.0}
VAL_UNSEEN = "val_unseen"
# (run kind, duet_speed run id at full size, at smoke size)
RUN_IDS = {"argmax": ("1", "4"), "teacher": ("2", "8"), "train": ("3", "5")}
SMOKE_SYNTH = ["--scans", "2", "--paths-per-split", "6", "--noun-phrases", "sub-instruction"]
# smoke: short rollouts (the compile time of a tiny program grows with its steps) and fewer runs: every kind
# at batch 8 in float32, the train step in bfloat16 at the large batch (each code path once)
SMOKE_STEPS = ["--argmax-steps", "3", "--teacher-steps", "2", "--agent-set", "map_buckets=[]",
               "--agent-set", "view_buckets=[]", "--tiny-set", "num_l_layers=1", "--tiny-set", "num_x_layers=1"]
# smoke: XLA:CPU's cheap backend (no LLVM optimisation): the same programs, compiled ~40% faster and run
# slower; the smoke checks that every code path runs and records, its figures are never judged
SMOKE_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"


def child_env() -> dict:
    """The children's environment: on a GPU, no preallocation of 75% of its memory (peak_bytes_in_use is then
    what the run used; the parent never touches the device)."""
    env = dict(os.environ)
    env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    return env


def machine(env: dict) -> dict:
    """duet_speed.machine_info() of a child process (this one never initialises the device)."""
    code = ("import json, sys; sys.path.insert(0, %r); import duet_speed, jax; "
            "info = duet_speed.machine_info(); "
            "info['default_matmul_precision'] = str(jax.config.jax_default_matmul_precision); "
            "print(json.dumps(info))" % str(HERE))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    if p.returncode != 0:
        return {"error": p.stderr[-2000:]}
    return json.loads(p.stdout.strip().splitlines()[-1])


def bench_args(run_id: str, args, batch: int, dtype: str):
    """duet_speed's own options for one run (its parse_args: the same defaults as a duet_speed.py run)."""
    argv = ["--runs", run_id, "--batch", str(batch), "--dtype", dtype, "--peak-dtype", dtype,
            "--peak-s", str(args.peak_s), "--warmup", str(args.warmup), "--repeats", str(args.repeats)]
    if args.smoke:
        argv += SMOKE_STEPS
    return DS.parse_args(argv)


def summarise_run(rec: dict) -> dict:
    """The figures of one run that the table and the targets read."""
    if "error" in rec:
        return {"error": rec["error"]}
    fl = rec.get("flops", {})
    dev = rec.get("device_memory", {})
    return {"ms_per_batch": rec.get("summary", {}).get("ms_per_batch"),
            "episodes_per_s": rec.get("summary", {}).get("episodes_per_s"),
            "compile_s": rec.get("compile_s"),
            "peak_device_bytes": dev.get("peak_bytes_in_use"),
            "peak_device_gb": None if dev.get("peak_bytes_in_use") is None else round(dev["peak_bytes_in_use"] / 2**30, 3),
            "peak_rss_mb": rec.get("peak_rss_mb"),
            "gflop_per_call": None if not fl.get("per_call") else round(fl["per_call"] / 1e9, 6),
            "flops_source": fl.get("per_call_source"),
            "xla_over_analytic": fl.get("xla_over_analytic"),
            "achieved_gflops": fl.get("achieved_gflops"),
            "peak_gflops": fl.get("matmul_peak", {}).get("gflops"),
            "fraction_of_peak": fl.get("fraction_of_peak"),
            # which dtype the program's matmuls really run in (a bf16 run's f32 dots were promoted)
            "dot_ops_by_dtype": fl.get("xla", {}).get("dot_ops_by_dtype")}


def start_synthesize(args, work: Path, env: dict):
    """``imaginejax data synthesize`` of val_unseen in a background thread (the build needs CPU only, the
    benchmark runs meanwhile), measured by predict_full_scale.run_measured (wall, peak RSS, exit status);
    (data folder, the thread and its result) or (data folder, None, None) for a folder that is there."""
    import threading

    data = Path(args.data_dir) if args.data_dir else work / "synthetic"
    if (data / "manifest.json").is_file():
        return data, None, None
    source = args.source or (DS.REPO / "imaginejax" / "data" / "assets" / "sample_world" if args.smoke else None)
    # JAX_PLATFORMS=cpu: the build never takes device memory from the benchmark runs beside it
    cmd = ["env", "JAX_PLATFORMS=cpu", sys.executable, "-m", "imaginejax.cli", "data", "synthesize", "--out", str(data),
           "--splits", VAL_UNSEEN,
           "--no-progress"] + (["--source", str(source)] if source else []) + (SMOKE_SYNTH if args.smoke else [])
    result: dict = {}

    def build():
        result.update(PF.run_measured(cmd, work / "synthesize.log"))
    thread = threading.Thread(target=build, daemon=True)
    thread.start()
    return data, thread, result


def finish_synthesize(thread, result: dict, timeout_s: float) -> dict:
    thread.join(max(1.0, timeout_s))
    if thread.is_alive():
        return {"returncode": None, "error": f"still running after the {timeout_s:.0f} s left"}
    return result


def run_predict(args, data: Path, work: Path, env: dict) -> dict:
    """predict_full_scale's pieces: a random checkpoint written by its own script, then the timed
    ``imaginejax --no-compile-cache predict`` (run_measured: wall, peak RSS), its predict_log.json and
    trajectories."""
    size = "smoke" if args.smoke else "full"
    ckpt = work / f"duet_{size}_random.pt"
    r = PF.run_measured([sys.executable, str(HERE / "predict_full_scale.py"), "--data-dir", str(data), "--seed", "0",
                         "--write-checkpoint", str(ckpt), "--checkpoint-size", size], work / "checkpoint.log")
    if r["returncode"] != 0:
        return {"error": f"writing the checkpoint failed, see {r['log']}"}
    out = {"checkpoint": json.loads(Path(str(ckpt) + ".json").read_text()), "runs": {}}
    out["features"] = PF.features_size(data, VAL_UNSEEN)
    heads = ["--num-heads", str(PF.checkpoint_config(size).num_attention_heads)]
    for b in args.predict_batch_sizes:
        dest = work / f"predict_b{b}"
        cmd = [sys.executable, "-m", "imaginejax.cli", "--no-compile-cache", "predict", "--checkpoint", str(ckpt),
               "--task", "r2r", "--split", VAL_UNSEEN, "--data-dir", str(data), "--batch-size", str(b),
               "--out", str(dest), "--no-progress"] + heads
        r = PF.run_measured(cmd, work / f"predict_b{b}.log", args.run_timeout_s)
        log = dest / "predict_log.json"
        if log.is_file():
            r["predict_log"] = json.loads(log.read_text())
        if r["returncode"] == 0:
            traj, r["prediction_files"] = PF.load_trajectories(dest, f"trajectories_{VAL_UNSEEN}.json")
            r["episodes"] = len(traj)
            r["episodes_per_s_whole_command"] = round(len(traj) / r["wall_s"], 3) if traj else None
            pl = r.get("predict_log", {})
            r["compile_s"], r["predict_wall_s"] = pl.get("compile_s"), pl.get("wall_s")
        out["runs"][str(b)] = r
    return out


def targets(runs: dict, predict: dict | None, smoke: bool) -> dict:
    """Each target met (True), not met (False) or not measured (None), with the figure it was judged on."""
    def fig(key, field):
        r = runs.get(key, {})
        return None if "error" in r else r.get(field)

    res = {}
    train8 = fig("train_float32_b8", "ms_per_batch")
    res["train_ms_at_batch_8"] = {"target": TARGETS["train_ms_at_batch_8"], "value": train8,
                                  "met": None if train8 is None else train8 < TARGETS["train_ms_at_batch_8"]}
    bf16 = [r.get("peak_device_gb") for k, r in runs.items() if k.startswith("train_bfloat16") and "error" not in r]
    bf16 = [x for x in bf16 if x is not None]
    res["bf16_train_device_gb"] = {"target": TARGETS["bf16_train_device_gb"], "value": max(bf16) if bf16 else None,
                                   "met": None if not bf16 else max(bf16) <= TARGETS["bf16_train_device_gb"],
                                   "note": "the largest peak of the bf16 train runs (no memory_stats on CPU)"}
    p = (predict or {}).get("runs", {}).get("8", {})
    wall = p.get("predict_wall_s") if p.get("returncode") == 0 else None
    res["predict_val_unseen_s"] = {"target": TARGETS["predict_val_unseen_s"], "value": wall,
                                   "whole_command_s": p.get("wall_s"), "episodes": p.get("episodes"),
                                   "met": None if wall is None or smoke else wall < TARGETS["predict_val_unseen_s"],
                                   "note": "predict's own wall time (loading, compiling, rolling out, writing) at "
                                           "batch 8; the whole command (Python start, imports) beside it"}
    if smoke:
        for t in res.values():
            t["met"] = None
            t["note"] = "smoke mode (tiny configs on this machine): not judged. " + t.get("note", "")
    return res


def print_table(runs: dict) -> None:
    head = f"{'run':<24}{'ms/batch':>10}{'compile s':>11}{'dev GB':>8}{'RSS MB':>8}{'GFLOP':>9}{'XLA/ana':>9}" \
           f"{'GFLOP/s':>10}{'peak':>9}{'frac':>7}"
    print(head)
    print("-" * len(head))
    for name, r in runs.items():
        if "error" in r or "skipped" in r:
            print(f"{name:<24}  " + (f"ERROR: {r['error']}" if "error" in r else f"skipped: {r['skipped']}"))
            continue
        print(f"{name:<24}{DS.fmt(r['ms_per_batch'], 1):>10}{DS.fmt(r['compile_s'], 1):>11}{DS.fmt(r['peak_device_gb'], 2):>8}"
              f"{DS.fmt(r['peak_rss_mb']):>8}{DS.fmt(r['gflop_per_call'], 2):>9}{DS.fmt(r['xla_over_analytic'], 3):>9}"
              f"{DS.fmt(r['achieved_gflops'], 0):>10}{DS.fmt(r['peak_gflops'], 0):>9}{DS.fmt(r['fraction_of_peak'], 3):>7}")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--smoke", action="store_true", help="tiny configs, small data: the same code paths on a CPU (minutes, mostly compiling)")
    p.add_argument("--large-batch", type=int, default=None, help="the second batch size (default 32; --smoke 16)")
    p.add_argument("--dtypes", default="float32,bfloat16", help="compute dtypes of the train runs")
    p.add_argument("--kinds", default="argmax,teacher,train", help="which runs (argmax, teacher, train)")
    p.add_argument("--repeats", type=int, default=None, help="timed calls per run (default 5; --smoke 2)")
    p.add_argument("--warmup", type=int, default=2, help="untimed calls per run, the first compiles")
    p.add_argument("--peak-s", type=float, default=None, help="seconds of each run's matmul-peak loop (default 1; --smoke 0.2)")
    p.add_argument("--source", default=None,
                   help="the real graphs + R2R files `imaginejax data synthesize` builds from (default: its own "
                        "default; --smoke: the bundled sample world)")
    p.add_argument("--data-dir", default=None, help="a synthesized folder to use (built there when it is absent)")
    p.add_argument("--predict-batch-sizes", default="8", help="comma-separated batch sizes of the predict runs")
    p.add_argument("--no-predict", action="store_true", help="skip synthesize + predict")
    p.add_argument("--run-timeout-s", type=float, default=None,
                   help="kill a run after this many seconds (default 240; --smoke 300)")
    p.add_argument("--budget-s", type=float, default=None,
                   help="start no new benchmark run after this many seconds (default 360, so that a run begun "
                        "before it ends inside the 8-minute slot; skipped runs are recorded as such)")
    p.add_argument("--workdir", default=None, help="where data, checkpoint and predict outputs go (default: a temp folder)")
    p.add_argument("--out", default=None,
                   help="the JSON record (default: benchmarks/results/<host>-device-check-<time>.json; --smoke: "
                        "a temp file)")
    args = p.parse_args(argv)
    args.large_batch = args.large_batch or (16 if args.smoke else 32)
    args.repeats = args.repeats or (2 if args.smoke else 5)
    args.peak_s = args.peak_s if args.peak_s is not None else (0.2 if args.smoke else 1.0)
    args.run_timeout_s = args.run_timeout_s or (300.0 if args.smoke else 240.0)
    args.budget_s = args.budget_s or (3600.0 if args.smoke else 360.0)
    args.dtypes = [d.strip() for d in args.dtypes.split(",") if d.strip()]
    args.kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    bad = [k for k in args.kinds if k not in RUN_IDS] + [d for d in args.dtypes if d not in ("float32", "bfloat16")]
    if bad:
        p.error(f"unknown kind / dtype: {bad}")
    args.predict_batch_sizes = [int(b) for b in args.predict_batch_sizes.split(",") if b.strip()]
    return args


def main(argv=None) -> int:
    if argv is None:
        DS.reexec_with_jemalloc()   # XLA:CPU on jemalloc when installed; the children inherit it
    args = parse_args(argv)
    started = _dt.datetime.now(_dt.timezone.utc)
    t_start = time.perf_counter()
    if args.smoke:   # every child (benchmark runs, synthesize, predict) inherits it
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + SMOKE_XLA_FLAGS).strip()
    env = child_env()
    work = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="device_check."))
    work.mkdir(parents=True, exist_ok=True)
    record = {"schema": SCHEMA, "smoke": args.smoke, "created_utc": started.isoformat(timespec="seconds"),
              "git": DS.git_info(("imaginejax", "train", "checkpoints_convert", "benchmarks")),
              "command": " ".join([Path(sys.argv[0]).name] + (sys.argv[1:] if argv is None else list(argv))),
              "options": {k: v for k, v in vars(args).items()}, "targets_asked": TARGETS,
              "load_avg_start": DS.load_average()}
    data, synth_job, synth_result = (None, None, None) if args.no_predict else start_synthesize(args, work, env)
    record["machine"] = machine(env)

    size = 1 if args.smoke else 0
    plan = []
    for batch in (8, args.large_batch):
        for kind in args.kinds:
            for dtype in (args.dtypes if kind == "train" else ["float32"]):
                if args.smoke and (batch == 8) != (dtype == "float32"):
                    continue
                plan.append((f"{kind}_{dtype}_b{batch}", RUN_IDS[kind][size], batch, dtype))
    record["not_supported"] = {f"{k}_bfloat16": "the rollouts (predict, evaluation) have no dtype switch: float32 only"
                               for k in args.kinds if k != "train" and "bfloat16" in args.dtypes}
    runs, full = {}, {}

    def bench(items):
        for name, rid, batch, dtype in items:
            if time.perf_counter() - t_start > args.budget_s:
                runs[name] = {"skipped": f"past the {args.budget_s:.0f} s budget", "batch": batch, "dtype": dtype}
                continue
            print(f"[{_dt.datetime.now(_dt.timezone.utc):%H:%M:%S}] {name} (duet_speed run {DS.RUNS[rid].name})",
                  file=sys.stderr, flush=True)
            rec = DS.run_isolated(rid, bench_args(rid, args, batch, dtype), timeout_s=args.run_timeout_s, env=env)
            full[name] = rec
            runs[name] = summarise_run(rec)
            runs[name].update({"run": DS.RUNS[rid].name, "batch": batch, "dtype": dtype})

    # batch 8 first, then predict (its data were built meanwhile), then the large batch in the time left
    bench([p for p in plan if p[2] == 8])
    if not args.no_predict:
        left = max(args.budget_s + 120 - (time.perf_counter() - t_start), 60.0)
        record["synthesize"] = {"reused": str(data)} if synth_job is None else \
            finish_synthesize(synth_job, synth_result, left)
        if synth_job is None or record["synthesize"]["returncode"] == 0:
            m = data / "manifest.json"
            if m.is_file():
                man = json.loads(m.read_text())
                record["data"] = {"synthetic": man.get("synthetic"), "config": man.get("config"),
                                  "counts": man.get("counts"), "size": man.get("size")}
            print(f"[{_dt.datetime.now(_dt.timezone.utc):%H:%M:%S}] predict {VAL_UNSEEN}", file=sys.stderr, flush=True)
            record["predict"] = run_predict(args, data, work, env)
        else:
            record["predict"] = {"error": f"synthesize failed, see {record['synthesize'].get('log')}"}
    bench([p for p in plan if p[2] != 8])
    record["runs"] = {name: runs[name] for name, *_ in plan}
    record["run_records"] = full   # duet_speed's whole record of each run (setup, timing, flops, rollout)
    record["targets"] = targets(record["runs"], record.get("predict"), args.smoke)
    record["load_avg_end"] = DS.load_average()
    record["wall_s"] = round(time.perf_counter() - t_start, 1)
    record["finished_utc"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")

    print_table(record["runs"])
    for name, t in record["targets"].items():
        print(f"target {name}: {t['value']} (asked {t['target']}): "
              f"{ {True: 'met', False: 'NOT met', None: 'not judged'}[t['met']] }")
    if args.out:
        out = Path(args.out)
    elif args.smoke:
        out = work / "device_check_smoke.json"
    else:
        out = DS.RESULTS_DIR / f"{socket.gethostname()}-device-check-{started:%Y-%m-%d-%H%M%S}.json"
    DS.write_json_atomic(out, record)
    print(f"JSON record: {out} ({record['wall_s']} s)")
    ok = all("error" not in r for r in runs.values())
    if not args.no_predict:
        ok = ok and all(r.get("returncode") == 0 for r in record.get("predict", {}).get("runs", {}).values()) \
            and "error" not in record.get("predict", {})
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
