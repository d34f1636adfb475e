"""Run an agent on a split and write what the original writes: trajectories, metrics, a test submission.

    imaginejax predict --checkpoint CKPT --task r2r|reverie --split SPLIT --data-dir DATA --out OUTDIR \\
        [--view-features FILE] [--imaginations FILE] [--noun-phrases FILE] [--object-features FILE] \\
        [--imaginations-mode normal|null|wrong|goal|none] [--batch-size N] [--devices N] \\
        [--batching continuous|static]

CKPT is an original PyTorch checkpoint of any supported family (DUET, DUET-Imagine, LAD, DUET(-Imagine)
REVERIE, HAMT, HAMT-Imagine; detected from its tensors, heads = hidden / 64 unless --num-heads), a
converted model folder (`checkpoints_convert import`), or a training run's workdir (--which best |
latest | ITER). DATA is laid out like the public data; predict reads only the files of its split (a
folder holding that split and the scans it uses is enough). Default stores (imaginejax/data/layout.py):

    view features   DATA/features/pth_vit_base_patch16_224_imagenet.hdf5 (DUET),
                    DATA/features/pth_vit_base_patch16_224_imagenet_r2r.e2e.ft.22k.hdf5 (HAMT)
    imaginations    DATA/features/vit-off-the-shelf-imagination-features-v2/
                    pth_vit_base_patch16_224_imagenet_imagine_SPLIT.hdf5
    noun phrases    DATA/FGR2R_nounphrase_segmentations/fgr2r_nounphrase_segmentation_data_SPLIT.json
                    (an imagination passes the MLP only when its sub-instruction has noun-phrase tokens,
                    so they change predictions too)
    objects         DATA/features/obj.avg.top3.min80_vit_base_patch16_224_imagenet.hdf5 (REVERIE)
    flags           DATA/R2R-Imagine/generated_flags_SPLIT.json

Writes OUTDIR/trajectories_SPLIT.json (DUET: [{"instr_id", "trajectory": [[vp], [vp, ...], ...]}], plus
"predObjId" for REVERIE; HAMT: its own [[vp, heading, elevation], ...] rows), for splits with ground
truth OUTDIR/metrics_SPLIT.json (the summary, x100 as the original prints) and
OUTDIR/per_episode_SPLIT.json (as `imaginejax evaluate --per-episode`), for a split without ground truth
(test) OUTDIR/submission_SPLIT.json in leaderboard format, validated as `imaginejax submission validate`
does, and OUTDIR/predict_log.json (checkpoint, data, timing: wall, compile, episodes/s). The data are
checked (`imaginejax data check`) before anything is compiled. The split's episodes are sharded over
every device (--devices N for the first N): global batch = --batch-size x devices. DUET and HAMT run them
with continuous batching (imaginejax/agents/continuous.py: the batch is a pool of slots, and a slot whose
episode stopped takes the next one, so no step is spent on stopped episodes; the trajectories are those
of --batching static, the original's schedule).
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import os
import pathlib
import platform
import sys
import time

from imaginejax import jsonio
from imaginejax.atomic import check_replaceable, is_temp_of, replacing_folder
from imaginejax.data import check as data_check, layout
from imaginejax.errors import ConfigError
from imaginejax.eval.evaluator import parse_predictions
from imaginejax.eval.submission import build_submission, load_submission_episodes, validate_records
from imaginejax.locking import output_lock

IMAGINATION_MODES = ("normal", "null", "wrong", "goal", "none")


def register(subparsers) -> None:
    p = subparsers.add_parser("predict", help="run an agent on a split: trajectories, metrics, test submission",
                              description=__doc__)
    add_arguments(p)
    p.set_defaults(func=run)



def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True,
                   help="original PyTorch checkpoint, converted model folder, or training run workdir")
    p.add_argument("--which", default="best", help="for a run workdir: best | latest | an iteration number")
    p.add_argument("--num-heads", type=int, default=None, help="attention heads (default: hidden / 64)")
    p.add_argument("--og-head", default=None, help="REVERIE: a separate og_head state dict merged into the checkpoint")
    p.add_argument("--task", choices=("r2r", "reverie"), default=None,
                   help="default: the checkpoint's (reverie when the model has object tokens)")
    p.add_argument("--split", required=True,
                   help="train, val_seen, val_unseen, test, or a split of your own in the same layout (R2R: "
                        "DATA/R2R/R2R_SPLIT.json and its FG-R2R, flags, noun-phrase and imagination files)")
    p.add_argument("--data-dir", required=True, help="folder laid out like the public data")
    p.add_argument("--view-features", default=None, help="view-feature HDF5 (default: the official name under DATA/features/)")
    p.add_argument("--imaginations", default=None, help="imagination HDF5 of the split (default: the official name)")
    p.add_argument("--noun-phrases", default=None, help="noun-phrase segmentation JSON of the split (default: the official name)")
    p.add_argument("--object-features", default=None, help="REVERIE object-feature HDF5 (default: the official name)")
    p.add_argument("--bbox-file", default=None, help="REVERIE BBoxes.json (default: DATA/REVERIE/BBoxes.json)")
    p.add_argument("--reverie-version", choices=("v1", "v2"), default="v1", help="REVERIE annotation release")
    p.add_argument("--imaginations-mode", choices=IMAGINATION_MODES, default=None,
                   help="test-time ablation: the instruction's own imaginations, all masked, another "
                        "instruction's, the goal's only, or none at all (default: normal for a model with "
                        "imaginations, none for one without)")
    p.add_argument("--batch-size", type=int, default=8, help="episodes per device and batch")
    p.add_argument("--devices", type=int, default=None, help="use the first N devices (default: all)")
    p.add_argument("--batching", choices=("continuous", "static"), default="continuous",
                   help="continuous: a finished episode's slot takes the next episode at once (the same "
                        "trajectories, fewer steps); static: one rollout per batch until its longest "
                        "episode stops, as the original (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the 'wrong' imaginations' derangement")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--overwrite", action="store_true",
                   help="replace this split's files in --out (together, at the end; the other files are kept)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--max-action-len", type=int, default=15,
                   help="decisions per episode before a forced stop (the original's --max_action_len)")
    # replaying a recording of a mock simulator (reference fixtures), never for real data
    p.add_argument("--start-heading", choices=("snapped", "unsnapped"), default="snapped",
                   help="the agent's heading at t = 0: the simulator's 30-degree snapped one; 'unsnapped' only "
                        "replays a fixture recorded by a mock simulator that kept it continuous")
    p.add_argument("--candidate-order", choices=("mattersim", "viewpoint_id"), default="mattersim",
                   help="order of a viewpoint's navigable candidates: the simulator's; 'viewpoint_id' only "
                        "replays a fixture whose mock simulator sorted them by id")


# ----------------------------------------------------------------------------------------------------
# What to run on: the checkpoint and the data, resolved and checked before anything compiles


@dataclasses.dataclass(frozen=True)
class PredictData:
    """The files one predict run reads (None: not used by this agent / mode)."""

    data_dir: str
    split: str
    task: str
    view_features: str
    imaginations: str | None
    noun_phrases: str | None
    object_features: str | None = None
    bbox_file: str | None = None
    reverie_version: str = "v1"


def has_imaginations(agent) -> bool:
    cfg = agent.config
    return bool(cfg.imagine if agent.model == "hamt" else cfg.use_imagination)


def resolve_mode(agent, mode: str | None) -> str:
    if mode is None:
        return "normal" if has_imaginations(agent) else "none"
    if mode not in IMAGINATION_MODES:
        raise ConfigError(f"--imaginations-mode must be one of {IMAGINATION_MODES}, got {mode!r}")
    if mode != "none" and not has_imaginations(agent):
        raise ConfigError(f"--imaginations-mode {mode}: the checkpoint ({agent.family}) has no imagination "
                          "parts; use --imaginations-mode none")
    return mode


def resolve_data(args, agent, task: str, mode: str) -> PredictData:
    d, split = args.data_dir, args.split
    if not os.path.isdir(d):
        raise ConfigError(f"--data-dir {d}: not a folder")
    imag = mode != "none"
    reverie = task == "reverie"
    return PredictData(
        data_dir=d, split=split, task=task,
        view_features=args.view_features or layout.view_features(d, agent.model),
        imaginations=(args.imaginations or layout.imaginations(d, split)) if imag else None,
        # REVERIE aligns its goal imagination with the whole instruction: no noun-phrase file
        noun_phrases=(args.noun_phrases or layout.noun_phrases(d, split)) if imag and not reverie else None,
        object_features=(args.object_features or layout.object_features(d)) if reverie else None,
        bbox_file=(args.bbox_file or os.path.join(d, layout.REVERIE_BBOXES)) if reverie else None,
        reverie_version=args.reverie_version)


def resolve_task(agent, task: str | None) -> str:
    if task is None:
        return agent.task
    if task != agent.task:
        raise ConfigError(f"--task {task}: the checkpoint ({agent.family}) is a {agent.task} model")
    return task


def check_data(data: PredictData, agent) -> None:
    """`imaginejax data check` of the split's files: every problem in one DataError, before compiling."""
    cfg = agent.config
    imag_dim = None
    if data.imaginations is not None:
        imag_dim = cfg.imagine_feat_size if agent.model == "hamt" else cfg.imagination_feat_size
    report = data_check.check_data(data.data_dir, task=data.task, splits=[data.split], model=agent.model,
                                     view_features=data.view_features,
                                     imaginations=data.imaginations if data.imaginations is not None else False,
                                     noun_phrases=data.noun_phrases if data.noun_phrases is not None else False,
                                     object_features=data.object_features, feat_dim=cfg.image_feat_size,
                                     imagination_dim=imag_dim, reverie_version=data.reverie_version,
                                     bbox_file=data.bbox_file)
    report.raise_if_problems()


def split_scans(data: PredictData) -> list[str]:
    """The scans the split's episodes are in: the world is built from these only, so only their view
    features are read (a whole R2R view store is 2.7 GB; val_unseen needs 11 of its 90 scans)."""
    path = (layout.reverie_annotations(data.data_dir, data.split, data.reverie_version) if data.task == "reverie"
            else layout.r2r_annotations(data.data_dir, data.split))
    return sorted({str(r["scan"]) for r in jsonio.read_json(path, "annotation file")})


def build_task(agent, data: PredictData, *, batch_size: int, seed: int, start_heading: str = "snapped",
               candidate_order: str = "mattersim", max_action_len: int = 15):
    """The DuetTask / HamtTask of one split with the checkpoint's model and an evaluation agent config."""
    split = data.split
    scans = split_scans(data)
    imag_files = None if data.imaginations is None else {split: data.imaginations}
    np_files = None if data.noun_phrases is None else {split: data.noun_phrases}
    settings = agent.settings or {}
    if agent.model == "hamt":
        # lazy, heavy: jax (the agents, the tasks), kept out of `imaginejax --help`, which imports this module
        from imaginejax.agents import hamt_agent as H
        from imaginejax.train.hamt_task import HamtTask

        agent_config = H.HamtAgentConfig(imagination=imag_files is not None, start_heading=start_heading,
                                         max_action_len=max_action_len)
        return HamtTask.from_data_dir(
            data.data_dir, agent.config, agent_config, view_features=data.view_features,
            imagination_files=imag_files, noun_phrase_files=np_files, splits=(split,), batch_size=batch_size,
            seed=seed, max_instr_len=None if agent.config.imagine else settings.get("max_instr_len", 60),
            candidate_order=candidate_order, scans=scans)
    # lazy, heavy: jax (as above)
    from imaginejax.agents import duet_agent as A
    from imaginejax.train.duet_task import DuetTask

    agent_config = A.AgentConfig(start_heading=start_heading, max_action_len=max_action_len,
                                 sub_instruction_text=bool(settings.get("sub_instruction_text", False)))
    if data.task == "reverie":
        return DuetTask.from_reverie_data_dir(
            data.data_dir, agent.config, dataclasses.replace(agent_config, detach_text=False),
            view_features=data.view_features, object_features=data.object_features,
            imagination_files=imag_files, splits=(split,), versions={split: data.reverie_version},
            bbox_file=data.bbox_file, batch_size=batch_size, seed=seed, candidate_order=candidate_order,
            scans=scans)
    return DuetTask.from_data_dir(
        data.data_dir, agent.config, agent_config, view_features=data.view_features,
        imagination_files=imag_files, noun_phrase_files=np_files, splits=(split,), batch_size=batch_size,
        seed=seed, candidate_order=candidate_order, scans=scans)


def r2r_checkpoint_task(args, why: str, check=None):
    """predict's pieces for a command that rolls a checkpoint out on one R2R split as predict does:
    (agent, data, imagination mode, task). ``args`` carries predict's options (checkpoint, which,
    num_heads, split, data_dir, view_features, imaginations, noun_phrases, imaginations_mode,
    batch_size, seed, max_action_len); the data are checked before anything compiles. ``why``: the
    reason a REVERIE checkpoint is refused, for the error; ``check(agent, mode)``: the command's own
    refusals, before any data file is read."""
    from imaginejax.train.agent_checkpoint import load_agent   # lazy, heavy: jax, kept out of `imaginejax --help`

    agent = load_agent(args.checkpoint, which=args.which, num_heads=args.num_heads)
    task_name = resolve_task(agent, None)
    if task_name != "r2r":
        raise ConfigError(f"--checkpoint {args.checkpoint}: a {task_name} model ({agent.family}); {why}")
    mode = resolve_mode(agent, args.imaginations_mode)
    if check is not None:
        check(agent, mode)
    for name in ("object_features", "bbox_file"):
        setattr(args, name, None)
    args.reverie_version = "v1"
    data = resolve_data(args, agent, task_name, mode)
    check_data(data, agent)
    task = build_task(agent, data, batch_size=args.batch_size, seed=args.seed, max_action_len=args.max_action_len)
    return agent, data, mode, task


# ----------------------------------------------------------------------------------------------------
# Outputs


def output_files(out: pathlib.Path, split: str) -> dict[str, pathlib.Path]:
    return {"trajectories": out / f"trajectories_{split}.json", "metrics": out / f"metrics_{split}.json",
            "per_episode": out / f"per_episode_{split}.json", "submission": out / f"submission_{split}.json"}


def submission_records(records, task_obj, data: PredictData, model: str) -> list[dict]:
    """Leaderboard records of the predictions, validated as `imaginejax submission validate` does."""
    episodes = load_submission_episodes(data.data_dir, data.task, data.split, version=data.reverie_version)
    graphs = task_obj.world.graphs
    if model == "hamt":  # HAMT's rows already are [viewpoint, heading, elevation]
        validate_records(records, data.task, episodes, graphs, source="<submission being written>")
        return records
    preds = parse_predictions(records, source=f"{data.split} predictions")
    return build_submission(preds, data.task, episodes, graphs)


def print_summary(summary: dict, split: str, mode: str, stats) -> None:
    names = list(summary)
    print(f"{split} ({mode} imaginations): {stats.episodes} episodes")
    print("  ".join(f"{n:>10}" for n in names))
    print("  ".join(f"{summary[n]:>10.2f}" for n in names))


def run(args) -> int:
    # jax and the checkpoint readers are imported when the command runs, so `imaginejax --help` stays fast
    from imaginejax import parallel
    from imaginejax.train.agent_checkpoint import load_agent

    t_start = time.perf_counter()
    if args.batch_size < 1:
        raise ConfigError(f"--batch-size must be >= 1, got {args.batch_size}")
    out = pathlib.Path(args.out)
    files = output_files(out, args.split)
    existing = [str(f) for f in files.values() if f.exists()]
    if existing and not args.overwrite:
        raise ConfigError(f"--out {out}: already holds {', '.join(existing)} (use --overwrite)")
    check_replaceable(out)   # (the files are swapped in at the end: refuse now, not after the rollout)
    agent = load_agent(args.checkpoint, which=args.which, num_heads=args.num_heads, og_head=args.og_head)
    task_name = resolve_task(agent, args.task)
    mode = resolve_mode(agent, args.imaginations_mode)
    data = resolve_data(args, agent, task_name, mode)
    check_data(data, agent)
    if parallel.jax.process_index() != 0:
        return _predict(args, agent, data, mode, out, files, t_start)
    with output_lock(out, "predict --out"):
        return _predict(args, agent, data, mode, out, files, t_start)


def _predict(args, agent, data, mode, out, files, t_start) -> int:
    from imaginejax import parallel   # lazy, heavy: jax, kept out of `imaginejax --help`

    task = build_task(agent, data, batch_size=args.batch_size, seed=args.seed, start_heading=args.start_heading,
                      candidate_order=args.candidate_order, max_action_len=args.max_action_len)
    mesh = parallel.data_mesh(args.devices)
    records, stats = task.predict(agent.params, args.split, mode, mesh=mesh, per_device_batch=args.batch_size,
                                  progress=not args.no_progress, with_stats=True, batching=args.batching)
    main_process = parallel.jax.process_index() == 0
    written = {}
    summary = None
    if main_process:
        # this split's files are replaced together: --out is rebuilt beside it with every other entry
        # (and its lock) carried over, then swapped in whole, so a crash leaves the old files or the new
        # ones and no stale file of this split survives (imaginejax.atomic.replacing_folder)
        replaced = {f.name for f in files.values()} | {"predict_log.json"}

        def carry(name):   # every other entry, not this split's files nor a killed writer's temp files of them
            return name not in replaced and not any(is_temp_of(name, r) for r in replaced)
        with replacing_folder(out, carry=carry) as stage:
            jsonio.write_json_atomic(stage / files["trajectories"].name, records)
            written["trajectories"] = str(files["trajectories"])
            if args.split in task.evaluators:
                summary, result = task.score(records, args.split, mode)
                jsonio.write_json_atomic(stage / files["metrics"].name, summary, indent=1)
                jsonio.write_json_atomic(stage / files["per_episode"].name, result.per_episode)
                written.update(metrics=str(files["metrics"]), per_episode=str(files["per_episode"]))
            else:
                sub = submission_records(records, task, data, agent.model)
                jsonio.write_json_atomic(stage / files["submission"].name, sub, indent=1)
                written["submission"] = str(files["submission"])
            log = {
                "command": "imaginejax predict", "argv": sys.argv[1:],
                "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                "checkpoint": {"path": str(args.checkpoint), "family": agent.family, "model": agent.model,
                               "iteration": agent.iteration, "source": agent.source},
                "data": dataclasses.asdict(data), "imaginations_mode": mode, "split": args.split,
                "batching": args.batching,
                "batch_size": args.batch_size, **stats.as_dict(),
                "total_wall_s": round(time.perf_counter() - t_start, 3),
                "machine": {"host": platform.node(), "backend": parallel.jax.default_backend(),
                            "devices": [str(d) for d in parallel.jax.devices()]},
                "summary": summary, "files": written,
            }
            jsonio.write_json_atomic(stage / "predict_log.json", log, indent=1)
        if summary is not None:
            print_summary(summary, args.split, mode, stats)
        print(f"{stats.episodes} episodes in {stats.wall_s:.1f} s ({stats.episodes_per_s:.2f} episodes/s, "
              f"compile {stats.compile_s:.1f} s, global batch {stats.global_batch} on {stats.devices} device(s)); "
              f"wrote {', '.join(written.values())}")
    return 0
