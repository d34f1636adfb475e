"""``imaginejax analyze attention``: the paper's attention-pivot analysis (imaginations as pivots between
the sub-instructions and the observation views) of a checkpoint's own argmax rollout, DUET or HAMT.

    imaginejax analyze attention --checkpoint CKPT --data-dir DATA --split val_unseen --out DIR \\
        [--view-features FILE] [--imaginations FILE] [--noun-phrases FILE] [--imaginations-mode MODE] \\
        [--num-heads N] [--batch-size N] [--devices N] [--instr-id ID,...] [--top-k 3] [--scale SCALE]
    imaginejax analyze attention --recording tests/data/reference/duet_tiny --run teacher --out DIR \\
        [--checkpoint RECORDING/state_dict.pt] [--num-heads 4] [--chunk-views FILE.json]

The checkpoint is run as `imaginejax predict` runs it (same options and data check; an argmax rollout,
static batching) with the cross-modal encoders' attention as an extra output; a recording (the duet_tiny
fixture format, ``imaginejax.analysis.recorded``) is analysed on its recorded navigation inputs instead.
DIR gets, for the split (or run) NAME:

  pivots_NAME.json     {"summary": the per-head statistics (attention.pivot_summary), "rows": one row per
                       (episode, imagination, layer, head): the attention mass and lift of the imagination
                       on its sub-instruction's tokens, its top-k text tokens and, at the step its referent
                       is first a candidate view, the referent's token and the top-k tokens of each reading
                       (DUET: viewpoint tokens, GraphMap nodes; HAMT: observation slots both ways)}
  relation1_NAME.png   per text probe and head: the mean lift of the imaginations on their sub-instructions
  relation2_NAME.png   per reading and head: how often the referent is among the top-k tokens

The referent of a sub-instruction is the last viewpoint of its FG-R2R chunk_view (a recording without
them: --chunk-views, else the ground-truth path split evenly); the sub-instruction token spans come from
the split's noun-phrase segmentation file. A NAME's files already in DIR are replaced only with --overwrite.
"""
from __future__ import annotations

import argparse
import pathlib

from imaginejax import jsonio
from imaginejax.data.segmentation import load_sub_instruction_spans
from imaginejax.errors import ConfigError
from imaginejax.locking import output_lock
from imaginejax.train import predict as P
from imaginejax.viz.cli import parse_ids


def register(subparsers) -> None:
    p = subparsers.add_parser("analyze", help="analyses of trained agents (attention pivots)")
    sub = p.add_subparsers(dest="analysis", metavar="ANALYSIS")
    a = sub.add_parser("attention", help="imagination <-> sub-instruction / view attention per head",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(a)
    a.set_defaults(func=run_attention)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def add_arguments(a: argparse.ArgumentParser) -> None:
    a.add_argument("--checkpoint", help="original PyTorch checkpoint, converted model folder or run workdir (as "
                                        "`imaginejax predict --checkpoint`); with --recording: the recording's "
                                        "checkpoint (default RECORDING/state_dict.pt)")
    a.add_argument("--data-dir", help="folder laid out like the public data (with --checkpoint)")
    a.add_argument("--split", help="train, val_seen or val_unseen (with --checkpoint)")
    a.add_argument("--recording", help="instead of a rollout: a folder with inputs_outputs.npz + episodes.json")
    a.add_argument("--run", help="with --recording: the run name, e.g. teacher, argmax")
    a.add_argument("--out", required=True, help="output folder")
    a.add_argument("--overwrite", action="store_true", help="replace this split's (run's) files in --out")
    a.add_argument("--top-k", type=int, default=3, help="text tokens and visual tokens kept per imagination")
    a.add_argument("--scale", default=None,
                   help="whose cross-attention projections define the rows' imagination -> text probe (DUET: "
                        "viewpoint | graph_map, default viewpoint; HAMT: cross_modal); the summary has all")
    a.add_argument("--chunk-views", help="with --recording: a JSON list, per item, of FG-R2R chunk_view spans")
    a.add_argument("--instr-id", action="append", default=None,
                   help="with --checkpoint: only these episodes (repeat it, or comma-separated ids)")
    # predict's options
    a.add_argument("--which", default="best", help="for a run workdir: best | latest | an iteration number")
    a.add_argument("--num-heads", type=int, default=None,
                   help="attention heads (default: a config.json beside the checkpoint, else hidden / 64)")
    a.add_argument("--view-features", default=None, help="view-feature HDF5 (default: the official name under DATA/features/)")
    a.add_argument("--imaginations", default=None, help="imagination HDF5 of the split (default: the official name)")
    a.add_argument("--noun-phrases", default=None, help="noun-phrase segmentation JSON of the split (default: the official name)")
    a.add_argument("--imaginations-mode", choices=("normal", "wrong", "goal"), default=None,
                   help="test-time ablation as in `imaginejax predict` (default: normal)")
    a.add_argument("--batch-size", type=int, default=8, help="episodes per device and batch")
    a.add_argument("--devices", type=int, default=None, help="use the first N devices (default: all)")
    a.add_argument("--seed", type=int, default=0, help="seed of the 'wrong' imaginations' derangement")
    a.add_argument("--max-action-len", type=int, default=15, help="decisions per episode before a forced stop")


def _check_args(args) -> str:
    """'checkpoint' or 'recording': which source the arguments name (ConfigError when they mix)."""
    if args.top_k < 1:
        raise ConfigError(f"--top-k must be >= 1, got {args.top_k}")
    if args.batch_size < 1:
        raise ConfigError(f"--batch-size must be >= 1, got {args.batch_size}")
    if args.recording:
        extra = [f"--{n.replace('_', '-')}" for n in ("data_dir", "split", "instr_id", "view_features",
                                                       "imaginations", "noun_phrases") if getattr(args, n)]
        if extra:
            raise ConfigError(f"--recording analyses a recorded run: {', '.join(extra)} belong to a checkpoint's "
                              "rollout (--checkpoint --data-dir --split)")
        if not args.run:
            raise ConfigError("--recording needs --run (e.g. teacher or argmax)")
        return "recording"
    if args.run or args.chunk_views:
        raise ConfigError("--run and --chunk-views go with --recording")
    missing = [f"--{n.replace('_', '-')}" for n in ("checkpoint", "data_dir", "split") if not getattr(args, n)]
    if missing:
        raise ConfigError(f"give {' '.join(missing)} (a checkpoint's rollout) or --recording DIR --run NAME")
    return "checkpoint"


def _output_files(out: pathlib.Path, name: str) -> dict[str, pathlib.Path]:
    # lazy, heavy: figures.py imports matplotlib (~1 s), kept out of `imaginejax --help`
    from imaginejax.analysis.figures import figure_paths

    return {"pivots": out / f"pivots_{name}.json", **figure_paths(out, name)}


def _check_scale(args, model: str) -> None:
    from imaginejax.analysis.attention import SCALES   # lazy, heavy: jax, kept out of `imaginejax --help`

    if args.scale is not None and args.scale not in SCALES[model]:
        raise ConfigError(f"--scale {args.scale}: a {model} model has the text probes {list(SCALES[model])}")


def _pivots_of_recording(args):
    # lazy, heavy: jax (the analysis, the checkpoint reader), kept out of `imaginejax --help`
    from imaginejax.analysis import attention, recorded
    from imaginejax.train.agent_checkpoint import load_agent

    rec = pathlib.Path(args.recording)
    agent = load_agent(args.checkpoint or rec / "state_dict.pt", num_heads=args.num_heads)
    if agent.model != "duet":
        raise ConfigError(f"--recording {rec}: recordings are DUET runs, the checkpoint is a {agent.family}")
    _check_scale(args, agent.model)
    run = recorded.load_recorded_run(rec, args.run)
    chunk_views = None
    if args.chunk_views:
        chunk_views = jsonio.read_json(args.chunk_views, "chunk views file")
    pv = attention.analyze_pivots(recorded.attention_run(agent.params, agent.config, run, chunk_views),
                                  agent.params, agent.config)
    return [pv], {"recording": str(rec), "run": args.run, "checkpoint": agent.source, "family": agent.family}


def _pivots_of_checkpoint(args):
    # lazy, heavy: jax, kept out of `imaginejax --help`
    from imaginejax import parallel
    from imaginejax.analysis.rollout import analyze_split

    def check(agent, mode):
        if mode == "none":
            raise ConfigError(f"--checkpoint {args.checkpoint}: a {agent.family} model has no imaginations, so "
                              "there is nothing to analyse (a DUET-Imagine or HAMT-Imagine checkpoint)")
        _check_scale(args, agent.model)

    agent, data, mode, task = P.r2r_checkpoint_task(args, "the attention analysis runs R2R episodes", check)
    spans = load_sub_instruction_spans(data.noun_phrases)
    ids = parse_ids(args.instr_id)
    if ids:
        known = {e.instr_id for e in task.episodes[data.split]}
        missing = [i for i in ids if i not in known]
        if missing:
            raise ConfigError(f"--instr-id: {', '.join(missing)} not in split {data.split} of {data.data_dir}")
    pivots = analyze_split(task, agent.model, agent.params, data.split, mode, sub_instr_spans=spans,
                           instr_ids=ids, mesh=parallel.data_mesh(args.devices), per_device_batch=args.batch_size)
    return pivots, {"checkpoint": agent.source, "family": agent.family, "split": data.split,
                    "imaginations_mode": mode, "data": data.data_dir}


def run_attention(args) -> int:
    # lazy, heavy: matplotlib (~1 s), jax (the analysis) and the figures, kept out of `imaginejax --help`
    import matplotlib

    matplotlib.use("Agg")
    # lazy, heavy (as above)
    from imaginejax.analysis import attention
    from imaginejax.analysis.figures import save_pivot_figures

    source = _check_args(args)
    name = args.split if source == "checkpoint" else args.run
    out = pathlib.Path(args.out)
    files = _output_files(out, name)
    existing = [str(f) for f in files.values() if f.exists()]
    if existing and not args.overwrite:
        raise ConfigError(f"--out {out}: already holds {', '.join(existing)} (use --overwrite)")
    with output_lock(out, "analyze attention --out"):
        pivots, where = (_pivots_of_checkpoint if source == "checkpoint" else _pivots_of_recording)(args)
        if not pivots:
            raise ConfigError(f"{name}: no episode was analysed")
        model = pivots[0].model
        scale = args.scale or next(iter(attention.SCALES[model]))
        rows = [r for pv in pivots for r in attention.pivot_tables(pv, k=args.top_k, scale=scale)]
        summary = attention.pivot_summary(pivots, k=args.top_k)
        jsonio.write_json_atomic(files["pivots"], {
            **where, "model": model, "scale": scale, "top_k": args.top_k,
            "instr_ids": [i for pv in pivots for i in pv.instr_ids], "summary": summary, "rows": rows})
        save_pivot_figures(summary, out, name)
    print(f"{name}: {summary['imaginations']} imaginations ({summary['with_referent_seen']} referents seen), "
          f"{len(rows)} rows -> {', '.join(str(f) for f in files.values())}")
    return 0
