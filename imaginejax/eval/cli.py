"""``imaginejax evaluate``: score a prediction file with the original R2R / REVERIE metrics.

    imaginejax evaluate --task r2r --split val_unseen --preds preds.json --data-dir DATA \
        --per-episode per_episode.json [--official]

DATA has the layout of shared/data (connectivity/, R2R/, REVERIE/). The prediction file may be in
DUET format (trajectory = list of per-step viewpoint lists) or leaderboard format
([viewpoint, heading, elevation] rows); the format is detected. The per-episode file is
``{metric: [value per episode]}`` with an ``instr_id`` list, original key names, values not x100.
"""
from __future__ import annotations

import argparse
import json
import time

from imaginejax.errors import ConfigError
from imaginejax.eval.evaluator import R2REvaluator, ReverieEvaluator, load_predictions
from imaginejax.jsonio import write_json_atomic


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate", help="evaluate predictions with the original R2R / REVERIE metrics",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", choices=("r2r", "reverie"), required=True, help="which evaluator: R2R or REVERIE")
    p.add_argument("--split", required=True, help="val_seen, val_unseen, train (test has no gt)")
    p.add_argument("--preds", required=True, help="prediction JSON (DUET or leaderboard format)")
    p.add_argument("--data-dir", required=True, help="folder with connectivity/, R2R/, REVERIE/")
    p.add_argument("--per-episode", metavar="OUT.json", help="write {metric: [per-episode values]} here")
    p.add_argument("--official", action="store_true",
                   help="official eval.py rules: every instruction id required, every move a graph edge")
    p.add_argument("--allow-subset", action="store_true",
                   help="DUET mode only: score the predictions given without requiring every episode")
    p.add_argument("--reverie-version", choices=("v1", "v2"), default="v1",
                   help="REVERIE annotation release (DUET / VLN-Imagine report v1)")
    p.set_defaults(func=run)


def run(args) -> int:
    # bad input is a project error: one `error:` line and exit 2 (imaginejax.cli)
    if args.official and args.allow_subset:
        raise ConfigError("--allow-subset cannot be combined with --official "
                          "(the official evaluation requires every instruction id)")
    t0 = time.perf_counter()
    if args.task == "r2r":
        evaluator = R2REvaluator.from_data_dir(args.data_dir, args.split, official=args.official)
    else:
        evaluator = ReverieEvaluator.from_data_dir(args.data_dir, args.split, official=args.official,
                                                   version=args.reverie_version)
    preds = load_predictions(args.preds)
    result = evaluator.evaluate(preds, require_all=not args.allow_subset)
    elapsed = time.perf_counter() - t0
    if args.per_episode:
        write_json_atomic(args.per_episode, result.per_episode)
    mode = "official" if args.official else "DUET/HAMT"
    print(f"{args.task} {args.split}: {len(preds)} episodes ({result.format} format, {mode} rules), "
          f"{elapsed:.2f} s")
    # DUET's validation log line, then the full-precision values
    print(f"Env name: {args.split}" + "".join(f", {k}: {v:.2f}" for k, v in result.summary.items()))
    print(json.dumps(result.summary, indent=2))
    if result.official_summary is not None:
        print("official eval.py score_summary:" if args.task == "r2r" else
              "official eval_release.py score_summary (+ rgs, rgspl):")
        print(json.dumps(result.official_summary, indent=2))
    if args.per_episode:
        print(f"per-episode metrics written to {args.per_episode}")
    return 0
