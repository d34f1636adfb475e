"""`imaginejax predict` end to end at the real data's scale: wall time, compile time, episodes/s, peak RSS.

A script, not a test (about 10 to 20 minutes per batch size on 2 cores). It

1. writes a full-size DUET-Imagine (`DuetConfig()`: 768 hidden, 9 language / 2 panorama / 4 cross layers,
   imagination MLP) with random weights (`imaginejax.models.duet.init_duet`, seeded) in the original
   PyTorch layout (`imaginejax.checkpoints_convert.duet.export_duet_checkpoint`);
2. runs `imaginejax predict --checkpoint CKPT --task r2r --split val_unseen --data-dir DATA --batch-size B
   --out OUT_B` as a subprocess for every batch size B, one after the other, and measures the child's wall
   time and peak RSS (`os.wait4`'s rusage of that child: ru_maxrss, exact, the jemalloc re-exec included);
3. reads OUT_B/predict_log.json (episodes, batch_size, wall_s, compile_s, episodes_per_s) when predict
   writes it, and the trajectories predict wrote (every JSON file under OUT_B that is a list of
   {instr_id, trajectory} records: trajectories_<split>.json, or --predictions NAME); they must be identical at every
   batch size;
4. writes a JSON record to benchmarks/results/<host>-<date>-<time>.json: commit, dirty files, machine, load
   averages, options, the features' size, and per batch size the figures above, the speed-up over the
   original (1.85 episodes/s at batch 8 on this kind of CPU, about 21 minutes for val_unseen) and whether
   peak RSS stayed within the features' size + 2 GB.

DATA is a folder written by `imaginejax data synthesize` (all 90 scans, every split; --build-data writes it
when it is absent). Usage:

    python benchmarks/predict_full_scale.py --data-dir SYNTH                      # batch 8 and 32
    python benchmarks/predict_full_scale.py --data-dir SYNTH --batch-sizes 8,16,32,64
    python benchmarks/predict_full_scale.py --data-dir SYNTH --build-data         # synthesize SYNTH first
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import shlex
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS_DIR = Path(__file__).resolve().parent / "results"
ORIGINAL_EPISODES_PER_S = 1.85  # the original PyTorch DUET-Imagine, val_unseen at batch 8, this kind of CPU
TARGET_SPEEDUP = 2.0
RSS_HEADROOM_BYTES = 2 * 2**30  # peak RSS target: the features' size + 2 GB
VAL_UNSEEN_EPISODES = 2349

sys.path.insert(0, str(Path(__file__).resolve().parent))


CHECKPOINT_SIZES = ("full", "base", "smoke")


def checkpoint_config(size: str = "full"):
    """full: DuetConfig() (DUET-Imagine, 768); base: the plain DUET of that size (no imagination parts), the
    stand-in for the released base DUET that ``imaginejax train --config duet_imagine_r2r`` finetunes from
    (``settings.init_checkpoint``); smoke: a plain DUET (no imaginations: the synthetic folder's
    imaginations are 768-wide, DUET-Imagine's must equal its hidden size) of the tiny fixture's shape
    with one language and one cross-modal layer and the real bert-base vocabulary, which predicts a small synthetic split on a CPU in seconds (4 heads:
    predict needs ``--num-heads 4``)."""
    from imaginejax.models.duet import DuetConfig

    if size == "full":
        return DuetConfig()
    if size == "base":
        return DuetConfig(use_imagination=False)
    if size == "smoke":
        return DuetConfig.tiny(vocab_size=DuetConfig().vocab_size, use_imagination=False, num_l_layers=1, num_x_layers=1)
    raise ValueError(f"checkpoint size must be one of {CHECKPOINT_SIZES}, got {size!r}")


def write_checkpoint(path: Path, seed: int, size: str = "full") -> dict:
    """A DUET(-Imagine) of ``checkpoint_config(size)`` with random weights, in the original
    `Seq2SeqAgent.save` layout."""
    import jax

    from imaginejax.checkpoints_convert.duet import export_duet_checkpoint
    from imaginejax.models.duet import init_duet

    cfg = checkpoint_config(size)
    params = init_duet(jax.random.PRNGKey(seed), cfg)
    path.parent.mkdir(parents=True, exist_ok=True)
    export_duet_checkpoint(path, params, cfg)
    n = sum(int(x.size) for x in jax.tree_util.tree_leaves(params))
    return {"path": str(path), "bytes": path.stat().st_size, "parameters": n, "seed": seed, "size": size,
            "config": json.loads(cfg.to_json())}


def _status_kb(pid: int, field: str) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return None


def run_measured(cmd: list[str], log_path: Path, timeout_s: float | None = None) -> dict:
    """Run ``cmd``, stdout + stderr to ``log_path``; wall time, exit status and the child's peak RSS.

    Two figures: ``peak_rss_bytes`` = ``os.wait4``'s ru_maxrss of the child (Linux starts a child's
    high-water mark at this process's RSS when it is spawned, hence ``parent_rss_at_spawn_bytes``: this
    script keeps JAX out of its own process until every run is done, so that is ~50 MB), and
    ``peak_rss_polled_bytes`` = the largest VmHWM of /proc/<pid>/status read every 50 ms (a lower bound:
    growth after the last read is missed)."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    parent_rss = (_status_kb(os.getpid(), "VmRSS") or 0) * 1024
    polled = 0
    with open(log_path, "wb") as log:
        t0 = time.perf_counter()
        p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=str(REPO))
        deadline = None if timeout_s is None else t0 + timeout_s
        while True:
            hwm = _status_kb(p.pid, "VmHWM")
            polled = max(polled, hwm or 0)
            pid, status, usage = os.wait4(p.pid, os.WNOHANG)
            if pid:
                break
            if deadline is not None and time.perf_counter() > deadline:
                p.kill()
                pid, status, usage = os.wait4(p.pid, 0)
                break
            time.sleep(0.05)
        wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)  # wait4 reaped it; keep Popen from waiting again
    return {"command": " ".join(shlex.quote(c) for c in cmd), "returncode": p.returncode,
            "wall_s": round(wall, 2), "peak_rss_bytes": usage.ru_maxrss * 1024,
            "peak_rss_gb": round(usage.ru_maxrss / 2**20, 3), "peak_rss_polled_bytes": polled * 1024,
            "parent_rss_at_spawn_bytes": parent_rss, "user_s": round(usage.ru_utime, 1),
            "sys_s": round(usage.ru_stime, 1), "log": str(log_path)}


def load_trajectories(out_dir: Path, name: str | None = None) -> tuple[dict, list[str]]:
    """{instr_id: trajectory} from the predictions under ``out_dir`` (the file ``name``, else every JSON file
    that is a list of {instr_id, trajectory} records), and the files read."""
    files = [out_dir / name] if name else sorted(p for p in out_dir.rglob("*.json") if p.name != "predict_log.json")
    out, used = {}, []
    for f in files:
        try:
            data = json.loads(f.read_text())
        except (OSError, json.JSONDecodeError):
            if name:
                raise
            continue
        if not (isinstance(data, list) and data and all(isinstance(r, dict) and "instr_id" in r and "trajectory" in r
                                                        for r in data)):
            if name:
                raise ValueError(f"{f}: not a list of {{instr_id, trajectory}} records")
            continue
        used.append(str(f.relative_to(out_dir)))
        for r in data:
            out[str(r["instr_id"])] = r["trajectory"]
    return out, used


def compare_trajectories(runs: dict[int, dict]) -> dict:
    """Are the trajectories of every batch size identical to those of the first?"""
    sizes = list(runs)
    if not sizes:
        return {"identical": None}
    base = runs[sizes[0]]
    if not base:
        return {"identical": None, "note": f"no trajectories found in the output of batch size {sizes[0]}"}
    res = {"reference_batch_size": sizes[0], "episodes": len(base), "identical": True, "differences": {}}
    for b in sizes[1:]:
        other = runs[b]
        diff = sorted(k for k in set(base) | set(other) if base.get(k) != other.get(k))
        if diff:
            res["identical"] = False
            res["differences"][str(b)] = {"count": len(diff), "first": diff[:5]}
    return res


def features_size(data_dir: Path, split: str) -> dict:
    from imaginejax.data import layout

    view = Path(layout.view_features(data_dir))
    imag = Path(layout.imaginations(data_dir, split))
    out = {"view_store": str(view), "view_store_bytes": view.stat().st_size if view.is_file() else None,
           "imagination_store": str(imag), "imagination_store_bytes": imag.stat().st_size if imag.is_file() else None}
    try:  # the part predict reads: the first 768 columns of every key
        import h5py

        with h5py.File(view, "r") as f:
            keys = list(f.keys())
            out["view_keys"] = len(keys)
            out["view_shape"] = list(f[keys[0]].shape)
            out["view_bytes_768_float32"] = len(keys) * 36 * 768 * 4
    except (OSError, ImportError, IndexError):
        pass
    total = (out["view_store_bytes"] or 0) + (out["imagination_store_bytes"] or 0)
    out["features_bytes"] = total
    out["rss_limit_bytes"] = total + RSS_HEADROOM_BYTES
    return out


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-dir", help="a folder written by `imaginejax data synthesize` (required unless "
                                      "--write-checkpoint)")
    p.add_argument("--build-data", action="store_true",
                   help="run `imaginejax data synthesize --out DATA` first when DATA is absent (timed, recorded)")
    p.add_argument("--batch-sizes", default="8,32", help="comma-separated batch sizes, run one after the other")
    p.add_argument("--split", default="val_unseen", help="the split predict runs on")
    p.add_argument("--seed", type=int, default=0, help="seed of the random weights")
    p.add_argument("--workdir", default=None,
                   help="where the checkpoint and predict's outputs go (default: a new folder in the temp dir)")
    p.add_argument("--checkpoint", default=None, help="use this checkpoint instead of writing a random one")
    p.add_argument("--predictions", default=None,
                   help="predict's trajectory file under its --out (default: trajectories_<split>.json, "
                        "else every JSON list of {instr_id, trajectory} records there)")
    p.add_argument("--predict-command", default="imaginejax predict",
                   help="the command to time (a stand-in can be given to check this script quickly)")
    p.add_argument("--extra", default="", help="more options for predict, given with '=': --extra='--no-progress'")
    p.add_argument("--timeout-s", type=float, default=None, help="kill a predict run after this many seconds")
    p.add_argument("--out", default=None, help="JSON record path (default: benchmarks/results/<host>-<date>-<time>.json)")
    p.add_argument("--no-write", action="store_true", help="print the record, do not write it")
    p.add_argument("--checkpoint-size", choices=CHECKPOINT_SIZES, default="full",
                   help="with --write-checkpoint: the model written (see checkpoint_config)")
    p.add_argument("--write-checkpoint", default=None, metavar="PATH",
                   help="only write the random full-size checkpoint to PATH (+ PATH.json) and exit (the script "
                        "runs itself so to keep JAX out of the measuring process)")
    args = p.parse_args(argv)
    if args.data_dir is None and not args.write_checkpoint:
        p.error("--data-dir is required (unless --write-checkpoint)")
    try:
        args.batch_sizes = [int(b) for b in args.batch_sizes.split(",") if b.strip()]
    except ValueError:
        p.error(f"--batch-sizes must be comma-separated integers, got {args.batch_sizes!r}")
    if not args.batch_sizes or min(args.batch_sizes) <= 0:
        p.error("--batch-sizes needs positive integers")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.write_checkpoint:
        info = write_checkpoint(Path(args.write_checkpoint), args.seed, args.checkpoint_size)
        Path(args.write_checkpoint + ".json").write_text(json.dumps(info))
        return 0
    from duet_speed import git_info, load_average, machine_info, write_json_atomic

    started = _dt.datetime.now(_dt.timezone.utc)
    load_start = load_average()
    data_dir = Path(args.data_dir)
    record: dict = {"schema": "imaginejax.benchmarks.predict_full_scale/1",
                    "created_utc": started.isoformat(timespec="seconds"),
                    "git": git_info(("imaginejax", "train", "checkpoints_convert", "benchmarks/predict_full_scale.py")),
                    "command": " ".join([Path(sys.argv[0]).name] + (sys.argv[1:] if argv is None else list(argv))),
                    "options": {k: v for k, v in vars(args).items()},
                    "original_pytorch": {"episodes_per_s": ORIGINAL_EPISODES_PER_S, "batch_size": 8,
                                         "val_unseen_wall_s": round(VAL_UNSEEN_EPISODES / ORIGINAL_EPISODES_PER_S)},
                    "targets": {"speedup": TARGET_SPEEDUP, "rss": "peak RSS <= features' size + 2 GB",
                                "trajectories": "identical at every batch size"}}
    if not data_dir.is_dir():
        if not args.build_data:
            print(f"error: {data_dir} is not a folder (write it with `imaginejax data synthesize --out {data_dir}`, "
                  "or pass --build-data)", file=sys.stderr)
            return 2
        print(f"synthesizing {data_dir} ...", file=sys.stderr, flush=True)
        record["synthesize"] = run_measured(["imaginejax", "data", "synthesize", "--out", str(data_dir), "--no-progress"],
                                            data_dir.parent / f"{data_dir.name}.synthesize.log")
        if record["synthesize"]["returncode"] != 0:
            print(f"error: synthesize failed, see {record['synthesize']['log']}", file=sys.stderr)
            return 1
    manifest = data_dir / "manifest.json"
    if manifest.is_file():
        m = json.loads(manifest.read_text())
        record["data"] = {"synthetic": m.get("synthetic"), "config": m.get("config"), "counts": m.get("counts"),
                          "scans": m.get("scans"), "viewpoints": m.get("viewpoints"), "size": m.get("size")}
    record["features"] = features_size(data_dir, args.split)
    work = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="predict_full_scale."))
    work.mkdir(parents=True, exist_ok=True)
    if args.checkpoint:
        record["checkpoint"] = {"path": args.checkpoint, "random_weights": False}
        ckpt = args.checkpoint
    else:
        ckpt = work / "duet_imagine_random.pt"
        r = run_measured([sys.executable, str(Path(__file__).resolve()), "--data-dir", str(data_dir),
                          "--seed", str(args.seed), "--write-checkpoint", str(ckpt)], work / "checkpoint.log")
        if r["returncode"] != 0:
            print(f"error: writing the checkpoint failed, see {r['log']}", file=sys.stderr)
            return 1
        record["checkpoint"] = {**json.loads(Path(str(ckpt) + ".json").read_text()), "random_weights": True,
                                "write_s": r["wall_s"]}
    runs, trajectories = {}, {}
    for b in args.batch_sizes:
        out = work / f"predict_b{b}"
        cmd = shlex.split(args.predict_command) + [
            "--checkpoint", str(ckpt), "--task", "r2r", "--split", args.split, "--data-dir", str(data_dir),
            "--batch-size", str(b), "--out", str(out)] + shlex.split(args.extra)
        print(f"[{_dt.datetime.now(_dt.timezone.utc):%H:%M:%S}] batch {b}: {' '.join(cmd)} (load {load_average()})",
              file=sys.stderr, flush=True)
        r = run_measured(cmd, work / f"predict_b{b}.log", args.timeout_s)
        r["load_avg_end"] = load_average()
        log = out / "predict_log.json"
        if log.is_file():
            r["predict_log"] = json.loads(log.read_text())
        if r["returncode"] == 0:
            name = args.predictions or (f"trajectories_{args.split}.json"
                                        if (out / f"trajectories_{args.split}.json").is_file() else None)
            trajectories[b], r["prediction_files"] = load_trajectories(out, name)
            episodes = len(trajectories[b]) or r.get("predict_log", {}).get("episodes")
            r["episodes"] = episodes
            if episodes:
                eps = episodes / r["wall_s"]
                r["episodes_per_s_whole_command"] = round(eps, 3)
                r["speedup_vs_original"] = round(eps / ORIGINAL_EPISODES_PER_S, 3)
                r["meets_speedup_target"] = eps >= TARGET_SPEEDUP * ORIGINAL_EPISODES_PER_S
            r["compile_s"] = r.get("predict_log", {}).get("compile_s")
        r["rss_within_limit"] = r["peak_rss_bytes"] <= record["features"]["rss_limit_bytes"]
        runs[str(b)] = r
        print(f"    -> rc {r['returncode']}, wall {r['wall_s']} s, {r.get('episodes_per_s_whole_command')} episodes/s "
              f"(x{r.get('speedup_vs_original')} the original), compile {r.get('compile_s')} s, peak RSS "
              f"{r['peak_rss_gb']} GB (limit {record['features']['rss_limit_bytes'] / 2**30:.2f} GB)",
              file=sys.stderr, flush=True)
    record["runs"] = runs
    record["trajectories"] = compare_trajectories(trajectories)
    ok = [r for r in runs.values() if r["returncode"] == 0 and r.get("episodes_per_s_whole_command")]
    if ok:
        best = max(ok, key=lambda r: r["episodes_per_s_whole_command"])
        record["best"] = {"batch_size": int(next(k for k, v in runs.items() if v is best)),
                          "episodes_per_s_whole_command": best["episodes_per_s_whole_command"],
                          "speedup_vs_original": best["speedup_vs_original"], "wall_s": best["wall_s"],
                          "peak_rss_gb": best["peak_rss_gb"]}
    record["machine"] = machine_info()
    record["load_avg_start"], record["load_avg_end"] = load_start, load_average()
    record["finished_utc"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    text = json.dumps(record, indent=1)
    if args.no_write:
        print(text)
    else:
        path = Path(args.out) if args.out else RESULTS_DIR / f"{socket.gethostname()}-{started:%Y-%m-%d-%H%M%S}.json"
        write_json_atomic(path, record)
        print(f"JSON record: {path}", file=sys.stderr)
    print(json.dumps({"best": record.get("best"), "trajectories_identical": record["trajectories"]["identical"]}))
    return 0 if runs and all(r["returncode"] == 0 for r in runs.values()) and record["trajectories"]["identical"] else 1


if __name__ == "__main__":
    sys.exit(main())
