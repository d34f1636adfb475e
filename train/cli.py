"""`imaginejax train --config NAME [--override k=v ...] [--workdir DIR]`: run or resume an experiment.

The run uses every device (`--devices N` for the first N); a workdir that holds checkpoints is resumed
from its latest one unless `--no-resume`; the resume is refused when the experiment changed (any
TrainConfig field or setting; `--force-resume-with-changes` records the changes and goes on). SIGTERM or
Ctrl-C: the current iteration finishes, a checkpoint is written, the command exits with status 75 and
the same command resumes it. Multi-host: start the same command in every process with
JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and JAX_PROCESS_ID set (or `--distributed` on a cluster JAX
detects itself); see `imaginejax.parallel.initialize_distributed`.
"""
from __future__ import annotations

import argparse
import contextlib
import inspect
import json
import pathlib

from imaginejax.locking import output_lock


def register(subparsers) -> None:
    p = subparsers.add_parser("train", help="train (or resume) an experiment config",
                              description=__doc__.splitlines()[0])
    p.add_argument("--config", help="experiment name (see --list)")
    p.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                   help="override a TrainConfig field, optimizer.<field>, sweep.seeds / sweep.learning_rates or "
                        "settings.<key> (the value is read by the field's type; --show lists the settings); "
                        "repeatable (values may also be given space-separated after one flag)",
                   nargs="+")
    p.add_argument("--workdir", help="run directory (default: runs/<config>)")
    p.add_argument("--no-resume", action="store_true", help="refuse to resume; the workdir must hold no checkpoints")
    p.add_argument("--force-resume-with-changes", action="store_true",
                   help="resume although the experiment differs from the one the checkpoint recorded (the "
                        "changes are listed and kept in WORKDIR/resume_changes.jsonl); without it such a resume "
                        "is refused")
    p.add_argument("--devices", type=int, default=None, help="use the first N devices (default: all)")
    p.add_argument("--distributed", action="store_true",
                   help="initialise jax.distributed from the cluster environment (SLURM, TPU pod, ...)")
    p.add_argument("--list", action="store_true", help="list the configs with the first line of their docstring")
    p.add_argument("--show", action="store_true",
                   help="print the config's whole docstring, its settings (type, doc) and its resolved values "
                        "(overrides applied), then exit")
    p.set_defaults(func=run)


def _flatten(overrides):
    out = []
    for group in overrides:
        out.extend(group if isinstance(group, list) else [group])
    return out


def run(args: argparse.Namespace) -> int:
    # heavy (jax, the task modules): imported when the command runs, so `imaginejax --help` stays fast
    from imaginejax import parallel

    parallel.initialize_distributed(auto_detect=args.distributed)

    # also lazy (jax), and after initialize_distributed: jax.distributed must start before any device is used
    import jax

    from imaginejax.train import configs, wiring
    from imaginejax.train.experiment import show_settings
    from imaginejax.train.loop import train

    if args.list:
        for name, fn in configs.CONFIGS.items():
            print(f"{name}: {(fn.__doc__ or '').strip().splitlines()[0]}")
        return 0
    if not args.config:
        raise SystemExit("imaginejax train: --config NAME is required (see --list)")
    experiment = configs.get_experiment(args.config, _flatten(args.override))
    if args.show:
        print(inspect.cleandoc(configs.CONFIGS[experiment.name].__doc__ or ""))
        print()
        print(f"task: {experiment.task}")
        print("\n".join(show_settings(experiment.settings, configs.CONFIGS[experiment.name]().settings)))
        print()
        print(json.dumps(experiment.to_dict(), indent=1, sort_keys=True, default=str))
        return 0
    workdir = pathlib.Path(args.workdir or pathlib.Path("runs") / experiment.name)
    # one writer per run: the lock is taken before the data are read or anything compiles (in a
    # multi-host run by process 0, which writes the checkpoints and logs)
    lock = output_lock(workdir, "train --workdir") if jax.process_index() == 0 else contextlib.nullcontext()
    with lock:
        mesh = parallel.data_mesh(args.devices)
        # a setup that trains something itself (the REVERIE sample's base DUET) takes the run's mesh, so
        # --devices N holds for the whole command
        setup = wiring.setup(experiment, mesh=mesh)
        result = train(experiment.train, loss_fn=setup.loss_fn, data=setup.data, init_params=setup.init_params,
                       workdir=workdir, eval_fn=setup.eval_fn, mesh=mesh, device_inputs=setup.device_inputs,
                       sweep=experiment.sweep, resume=not args.no_resume,
                       force_resume_with_changes=args.force_resume_with_changes,
                       model_meta={"experiment": experiment.name, "settings": experiment.settings.to_dict(),
                                   **dict(setup.model_meta or {})})
    summary = {"config": experiment.name, "workdir": str(result.workdir), "iteration": result.iteration,
               "best_iteration": result.best_iteration}
    if result.train_log:
        summary["train"] = {k: v for k, v in result.train_log[-1].items()
                            if k not in ("time", "split", "iteration") and not k.endswith("_members")}
    if result.eval_log:
        last = result.eval_log[-1]["iteration"]
        summary["validation"] = {r["split"]: {k: v for k, v in r.items()
                                              if k not in ("time", "split", "iteration") and not k.endswith("_members")}
                                 for r in result.eval_log if r["iteration"] == last}
    if result.members is not None:
        summary["members"] = result.members
        summary["mean_std"] = result.summary()
    print(json.dumps(summary, indent=1, sort_keys=True, ensure_ascii=False))
    return 0
