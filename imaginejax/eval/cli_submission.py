"""``imaginejax submission write|validate``: R2R / REVERIE leaderboard files.

    imaginejax submission write --task r2r --split test --preds duet_preds.json --data-dir DATA --out submit.json
    imaginejax submission validate --task r2r --split test --submission submit.json --data-dir DATA

``write`` converts DUET trajectories (per-step viewpoint lists) into [viewpoint, heading, elevation]
rows, checks the result like ``validate`` does, and writes it atomically. ``validate`` refuses a bad
file naming the offending record (exit status 1).
"""
from __future__ import annotations

import argparse

from imaginejax.eval.submission import validate_submission, write_submission



def _common(p) -> None:
    p.add_argument("--task", choices=("r2r", "reverie"), required=True, help="leaderboard: R2R or REVERIE")
    p.add_argument("--split", required=True, help="test, val_seen, val_unseen, train")
    p.add_argument("--data-dir", required=True, help="folder with connectivity/, R2R/, REVERIE/")
    p.add_argument("--reverie-version", choices=("v1", "v2"), default="v1", help="REVERIE annotation release")


def register(subparsers) -> None:
    p = subparsers.add_parser("submission", help="write or validate R2R / REVERIE leaderboard submissions",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="submission_command", metavar="ACTION", required=True)
    w = sub.add_parser("write", help="convert DUET predictions into a validated leaderboard file")
    _common(w)
    w.add_argument("--preds", required=True, help="DUET prediction JSON (trajectory = per-step viewpoint lists)")
    w.add_argument("--out", required=True, help="submission JSON to write")
    w.add_argument("--missing-obj-id", type=int, default=None,
                   help="REVERIE: predObjId to write where the agent predicted no object (default: refuse)")
    w.set_defaults(func=run_write)
    v = sub.add_parser("validate", help="check a leaderboard file locally")
    _common(v)
    v.add_argument("--submission", required=True, help="submission JSON to check")
    v.set_defaults(func=run_validate)


def run_write(args) -> int:
    # a bad file is a project error: one `error:` line and exit 2 (imaginejax.cli)
    info = write_submission(args.preds, args.out, args.task, args.split, args.data_dir,
                            version=args.reverie_version, missing_obj_id=args.missing_obj_id)
    print(f"wrote {args.out}: {info['records']} records ({args.task} {args.split}, {info['scans']} scans), valid")
    return 0


def run_validate(args) -> int:
    info = validate_submission(args.submission, args.task, args.split, args.data_dir, version=args.reverie_version)
    print(f"{args.submission}: valid {args.task} {args.split} submission, {info['records']} records, "
          f"{info['scans']} scans, at most {info['max_steps']} moves")
    return 0
