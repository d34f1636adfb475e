"""``imaginejax analyze attention``: the paper's attention-pivot analysis of a DUET-Imagine checkpoint on a
recorded run.

    imaginejax analyze attention --recording DIR --run teacher [--checkpoint DIR/state_dict.pt]
        [--num-heads 4] [--scale viewpoint|graph_map] [--top-k 3] [--chunk-views FILE.json] --out pivots.json

DIR is a recording in the duet_tiny fixture format (``inputs_outputs.npz`` + ``episodes.json``, see
``imaginejax.analysis.recorded``); the checkpoint defaults to ``DIR/state_dict.pt`` (the original agent
layout, converted with ``imaginejax.checkpoints_convert.duet.import_duet_checkpoint``). The output JSON has one row
per (item, imagination, layer, head): the attention mass and lift of the imagination on its
sub-instruction's tokens, its top-k text tokens and, at the step its referent is first a candidate view,
its top-k viewpoint tokens. ``--chunk-views`` gives FG-R2R ``chunk_view`` spans per item (a JSON list in
batch order); without it the ground-truth path is split evenly among the sub-instructions.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

from imaginejax import jsonio
from imaginejax.errors import ImagineJaxError


def register(subparsers) -> None:
    p = subparsers.add_parser("analyze", help="analyses of trained agents (attention pivots)")
    sub = p.add_subparsers(dest="analysis", metavar="ANALYSIS")
    a = sub.add_parser("attention", help="imagination <-> sub-instruction / view attention per head",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    a.add_argument("--recording", required=True, help="folder with inputs_outputs.npz + episodes.json")
    a.add_argument("--run", required=True, help="run name in the recording, e.g. teacher, argmax, reverie.teacher")
    a.add_argument("--checkpoint", help="original DUET-Imagine checkpoint (default: RECORDING/state_dict.pt)")
    a.add_argument("--num-heads", type=int, help="attention heads (default: RECORDING/config.json, or hidden/64)")
    a.add_argument("--scale", choices=("viewpoint", "graph_map"), default="viewpoint",
                   help="whose cross-attention projections define the imagination -> text probe")
    a.add_argument("--top-k", type=int, default=3, help="text and viewpoint tokens kept per imagination (its top-k)")
    a.add_argument("--chunk-views", help="JSON list, per item, of FG-R2R chunk_view spans")
    a.add_argument("--out", required=True, help="output JSON")
    a.set_defaults(func=run_attention)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def run_attention(args) -> int:
    from imaginejax.checkpoints_convert.duet import import_duet_checkpoint
    from imaginejax.analysis import attention, recorded

    try:
        rec = pathlib.Path(args.recording)
        ckpt = pathlib.Path(args.checkpoint) if args.checkpoint else rec / "state_dict.pt"
        heads = args.num_heads
        if heads is None and (rec / "config.json").is_file():
            heads = json.loads((rec / "config.json").read_text()).get("num_attention_heads")
        params, _, config = import_duet_checkpoint(ckpt, num_heads=heads)
        run = recorded.load_recorded_run(rec, args.run)
        chunk_views = json.loads(pathlib.Path(args.chunk_views).read_text()) if args.chunk_views else None
        pivots = attention.analyze_pivots(params, config, run, chunk_views=chunk_views)
        rows = attention.pivot_tables(pivots, k=args.top_k, scale=args.scale, txt_ids=run.txt_ids)
        jsonio.write_json_atomic(args.out, {"recording": str(rec), "run": args.run, "scale": args.scale,
                                      "instr_ids": list(run.instr_ids), "rows": rows})
    except (ImagineJaxError, ValueError, OSError) as e:
        print(f"imaginejax analyze attention: error: {e}", file=sys.stderr)
        return 1
    print(f"{len(rows)} rows ({args.scale} scale) -> {args.out}")
    return 0
