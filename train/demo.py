"""`imaginejax demo`: the whole VLN-Imagine recipe on the bundled sample world, in minutes on a CPU.

    imaginejax demo [--workdir runs/demo] [--imagine-iters 150] [--train-base --base-iters 400]
                    [--models duet,hamt] [--hamt-imagine-iters N]

  1. the sample world (real Matterport graphs, real R2R / FG-R2R episodes and the paper's
     imagination flags; synthetic view and imagination features that carry real landmark signal,
     see imaginejax/data/assets/sample_world/README.md) is loaded and validated through the real loaders;
  2. a small DUET-Imagine (hidden 64) is initialised (N(0, 0.02)) and the base DUET, a checkpoint in
     the ORIGINAL PyTorch layout bundled with the package (standing in for the released DUET checkpoint
     the paper starts from), is converted with checkpoints_convert into it; the imagination MLP and
     type embedding it lacks keep their N(0, 0.02) init, as in the official finetuning;
  3. (--train-base) instead, the base DUET is trained here with DAgger (teacher rollout x 0.2 + sampled
     rollout), WITHOUT imaginations, and exported to the PyTorch layout: this is how the bundled
     checkpoint was made (`imaginejax demo --train-base --base-iters 400 --seed 0`);
  4. DUET-Imagine is finetuned from it with the three-stage schedule (stage 1: only the imagination MLP
     and type embedding at 10 x lr; stage 2: new parts 5 x lr, the rest 0.1 x lr; stage 3: all 0.1 x lr),
     DAgger + 0.5 x cosine alignment loss per rollout;
  5. every agent is evaluated on the unseen scans with the original R2R metrics: untrained, the
     no-imagination baseline, and DUET-Imagine with its imaginations, null imaginations (masks zeroed)
     and wrong imaginations (another instruction's);
  6. the same for HAMT (`--models hamt`, on by default): the bundled base HAMT (original PyTorch
     layout, trained here by `--train-base` with the original's 'sample' feedback: 0.2 x teacher IL +
     A2C) is converted, HAMT-Imagine is finetuned from it with the three-stage schedule (the critic at
     its own rate in every stage) + 0.5 x cosine alignment per rollout, and both are evaluated;
  7. the table is printed; results.json, training logs (JSONL + TensorBoard), Orbax checkpoints and
     plots (results.png) are written under the work directory.

Hardware: runs on the 2-core CPU of the project machines; `--base-iters/--imagine-iters` (and
`--hamt-imagine-iters`) trade time for agent quality; `--models duet` skips HAMT. Measured (2-core CPU,
fresh work directory, empty compilation cache, quiet, jax 0.10.2): both models 4 min 15 s wall (150
DUET-Imagine iterations 142 s, 30 HAMT-Imagine iterations 71 s, both incl. compiling; 5 min 37 s on a slower
day); 12.6 min with other jobs on the machine (measured before the dropout hash and the panorama width cap). Compiled programs are kept in the
`imaginejax` command's per-user compilation cache (imaginejax/runtime.py: $IMAGINEJAX_CACHE_DIR, else
$XDG_CACHE_HOME/imaginejax/jax, else ~/.cache/imaginejax/jax), so a second run, in any work directory,
starts warm; `imaginejax --no-compile-cache demo` compiles everything again and writes no cache.
"""
from __future__ import annotations

import argparse
import dataclasses
import pathlib
import shutil
import sys
import time

import imaginejax
from imaginejax import jsonio
from imaginejax.atomic import atomic_path
from imaginejax.errors import CheckpointError, ConfigError

METRICS = (("sr", "SR"), ("spl", "SPL"), ("nav_error", "NE"), ("lengths", "TL"), ("nDTW", "nDTW"))
MODELS = ("duet", "hamt")
HAMT_BASE_ITERS = 100
HAMT_IMAGINE_ITERS = 30


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="the main job: train and evaluate DUET-Imagine and HAMT-Imagine on the bundled sample world",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=run)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workdir", default="runs/demo", help="where checkpoints, logs, plots and results go")
    p.add_argument("--train-base", action="store_true",
                   help="train the base DUET here instead of converting the bundled checkpoint")
    p.add_argument("--base-checkpoint", default=None,
                   help="base DUET checkpoint in the original PyTorch layout (default: the bundled one)")
    p.add_argument("--base-iters", type=int, default=400, help="--train-base: DAgger iterations (no imaginations)")
    p.add_argument("--imagine-iters", type=int, default=150, help="three-stage DUET-Imagine finetuning iterations")
    p.add_argument("--batch-size", type=int, default=8, help="episodes per training batch")
    p.add_argument("--base-lr", type=float, default=1e-3, help="AdamW lr of the base DUET and base HAMT (--train-base)")
    p.add_argument("--lr", type=float, default=1e-4,
                   help="base lr of the three-stage schedule (new parts 10x / 5x, the rest 0.1x)")
    p.add_argument("--seed", type=int, default=0, help="seed of initialisation, dropout and data order")
    p.add_argument("--train-map-nodes", type=int, default=48,
                   help="GraphMap node slots in training (the cost grows with it; overflowing episodes stop "
                        "adding nodes and are counted in the logs); evaluation always uses an overflow-free size")
    p.add_argument("--models", default="duet,hamt",
                   help="comma-separated agents to run: duet, hamt (default both)")
    p.add_argument("--hamt-base-iters", type=int, default=HAMT_BASE_ITERS,
                   help="--train-base: base HAMT iterations ('sample' feedback, no imaginations)")
    p.add_argument("--hamt-imagine-iters", type=int, default=HAMT_IMAGINE_ITERS,
                   help="three-stage HAMT-Imagine finetuning iterations")
    p.add_argument("--hamt-base-checkpoint", default=None,
                   help="base HAMT checkpoint in the original PyTorch layout (default: the bundled one)")
    p.add_argument("--eval-split", default="val_unseen", help="split the table is evaluated on")
    p.add_argument("--overwrite", action="store_true", help="start from scratch even if WORKDIR has a run")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _log(msg: str) -> None:
    print(msg, flush=True)


def run(args: argparse.Namespace) -> int:
    t_start = time.time()
    models = _parse_models(args.models)
    workdir = pathlib.Path(args.workdir).absolute()
    if args.overwrite and workdir.exists():
        shutil.rmtree(workdir)
    workdir.mkdir(parents=True, exist_ok=True)

    # lazy, heavy: jax (and the sample world's loader, which imports it), kept out of `imaginejax --help`;
    # the compilation cache is set up by the `imaginejax` command (cli.main), not here
    import jax

    from imaginejax.data.sample_world import load_sample_world

    world = load_sample_world()
    counts = world.validate()
    _log(f"[1/7] sample world {world.root} validated through the real loaders: "
         + ", ".join(f"{split} {c['instructions']} instructions / {c['true_flags']} imaginations"
                     for split, c in counts.items()) + f"; {len(world.scans)} scans; {jax.device_count()} device(s)")
    common = dict(batch_size=args.batch_size, seed=args.seed, progress=not args.no_progress,
                  async_checkpoints=False)
    results: dict[str, dict[str, float]] = {}
    out = {"split": args.eval_split, "results": results, "seed": args.seed, "models": list(models)}
    runs = []
    if "duet" in models:
        out.update(run_duet(args, world, workdir, common, results))
        runs += [workdir / "base_duet", workdir / "duet_imagine"]
    if "hamt" in models:
        out.update(run_hamt(args, world, workdir, common, results))
        runs += [workdir / "base_hamt", workdir / "hamt_imagine"]

    table = format_table(results, args.eval_split)
    out["seconds"] = time.time() - t_start
    jsonio.write_json_atomic(workdir / "results.json", out, indent=1, sort_keys=True)
    runs = [d for d in runs if d.is_dir()]
    plot = _plot(results, runs, workdir / "results.png")
    _log("[7/7] results\n" + table)
    if runs:
        _log("checkpoints: " + ", ".join(str(d / "checkpoints") for d in runs))
        _log("logs (JSONL + TensorBoard): " + ", ".join(str(d) for d in runs))
    _log(f"results: {workdir / 'results.json'}; plot: {plot}")
    _log(f"total {time.time() - t_start:.0f} s")
    return 0


def _parse_models(text: str) -> tuple[str, ...]:
    models = tuple(m.strip() for m in text.split(",") if m.strip())
    unknown = [m for m in models if m not in MODELS]
    if unknown or not models:
        raise ConfigError(f"--models {text!r}: expected a comma-separated subset of {list(MODELS)}")
    return models


def run_duet(args, world, workdir, common, results) -> dict:
    """Steps 2-5: base DUET, three-stage DUET-Imagine, evaluation; rows added to `results`."""
    # lazy, heavy: jax, the models, the optimizer and the train loop, kept out of `imaginejax --help`
    import jax

    from imaginejax.agents.duet_agent import AgentConfig
    from imaginejax.models import duet
    from imaginejax.optim.three_stage import ThreeStageConfig
    from imaginejax.train import loop
    from imaginejax.train.duet_task import DuetTask, tiny_model_config

    cfg = tiny_model_config(world.feat_dim)
    task = DuetTask.from_sample_world(world, cfg, AgentConfig(n_max=args.train_map_nodes),
                                      splits=("train", args.eval_split), batch_size=args.batch_size, seed=args.seed)
    n_train = len(task.episodes["train"])
    n_eval = len(task.episodes[args.eval_split])
    init = duet.init_duet(jax.random.PRNGKey(args.seed), cfg)
    n_params = sum(x.size for x in jax.tree_util.tree_leaves(init))
    _log(f"[2/7] DUET-Imagine hidden {cfg.hidden_size}, {cfg.num_l_layers}/{cfg.num_pano_layers}/{cfg.num_x_layers} "
         f"layers, {n_params:,} parameters; {n_train} train / {n_eval} {args.eval_split} instructions")

    t = time.time()
    results["untrained"] = task.evaluate(init, args.eval_split, "none")
    _log(f"      untrained agent: SR {results['untrained']['sr']:.1f} ({time.time() - t:.0f} s incl. compile)")

    if args.train_base:
        base_params = train_base(args, task, init, cfg, workdir, common)
    else:
        base_params = convert_base(args, init, cfg)
    results["DUET (no imaginations)"] = task.evaluate(base_params, args.eval_split, "none")
    _log(f"      base DUET: SR {results['DUET (no imaginations)']['sr']:.1f}")
    info = {"base_iters": args.base_iters, "imagine_iters": args.imagine_iters, "model_config": _asdict(cfg)}
    if args.imagine_iters == 0:
        return info

    im_opt = ThreeStageConfig(iters=args.imagine_iters, lr=args.lr)
    im_cfg = loop.TrainConfig(iters=args.imagine_iters, optimizer=im_opt, log_every=max(1, args.imagine_iters // 10),
                              checkpoint_every=args.imagine_iters, **common)
    _log(f"[4/7] DUET-Imagine: {args.imagine_iters} three-stage iterations from the base DUET (lr {args.lr:g}; "
         f"new parts {10 * args.lr:g} then {5 * args.lr:g}, the rest {0.1 * args.lr:g})")
    t = time.time()
    imagine = loop.train(im_cfg, loss_fn=task.loss_fn, data=task.batches("train", "normal"),
                         init_params=base_params, device_inputs=task.env, workdir=workdir / "duet_imagine",
                         model_meta={"model": "duet", "config": _asdict(cfg)})
    _log(f"      done in {time.time() - t:.0f} s; final loss {_last_loss(imagine):.3f}; {_overflow(imagine)}")

    _log(f"[5/7] evaluating DUET-Imagine on {args.eval_split} ({n_eval} instructions)")
    for mode, name in (("normal", "DUET-Imagine"), ("null", "DUET-Imagine, null imaginations"),
                       ("wrong", "DUET-Imagine, wrong imaginations")):
        results[name] = task.evaluate(imagine.params, args.eval_split, mode)
    return info


def run_hamt(args, world, workdir, common, results) -> dict:
    """Step 6: base HAMT (bundled, or trained with --train-base), three-stage HAMT-Imagine, evaluation.

    The base HAMT has no imagination parts (as the released HAMT the paper starts from); HAMT-Imagine
    adds them at N(0, 0.02). 'null' imaginations are not a row: with the paper's 'language'
    concatenation a masked imagination token has attention weight exactly 0, so they navigate as the
    base path without imagination tokens (HamtTask's docstring)."""
    # lazy, heavy: jax, the HAMT task and the train loop, kept out of `imaginejax --help`
    import jax

    from imaginejax.train import hamt_task as HT
    from imaginejax.train import loop

    cfg = HT.tiny_hamt_config(world.feat_dim)
    task = HT.HamtTask.from_sample_world(world, cfg, splits=("train", args.eval_split), batch_size=args.batch_size,
                                         seed=args.seed)
    base_task = task.base_task()
    if args.train_base:
        init = base_task.init_params(jax.random.PRNGKey(args.seed))
        n_params = sum(x.size for x in jax.tree_util.tree_leaves(init))
        _log(f"[6/7] base HAMT: hidden {cfg.hidden_size}, {cfg.num_l_layers}/{cfg.num_h_pano_layers}/"
             f"{cfg.num_x_layers} text/history-panorama/cross-modal layers, {n_params:,} parameters; "
             f"{args.hamt_base_iters} iterations of 'sample' feedback (0.2 x teacher IL + A2C), no imaginations, "
             f"lr {args.base_lr:g} (critic too)")
        opt = HT.hamt_base_optimizer(args.hamt_base_iters, args.base_lr, base_task.model_config)
        tcfg = loop.TrainConfig(iters=args.hamt_base_iters, optimizer=opt,
                                log_every=max(1, args.hamt_base_iters // 20), checkpoint_every=args.hamt_base_iters,
                                **common)
        t = time.time()
        base = loop.train(tcfg, loss_fn=base_task.loss_fn, data=base_task.batches("train", "none"), init_params=init,
                          device_inputs=base_task.env, workdir=workdir / "base_hamt",
                          model_meta={"model": "hamt", "config": _asdict(base_task.model_config)})
        _log(f"      done in {time.time() - t:.0f} s; final loss {_last_loss(base):.3f}")
        path = workdir / HT.BUNDLED_BASE
        HT.export_base_checkpoint(base.params, base_task.model_config, path)
        _log(f"      exported the base HAMT in the original PyTorch layout: {path}")
    else:
        path = pathlib.Path(args.hamt_base_checkpoint) if args.hamt_base_checkpoint else HT.bundled_base_checkpoint()
        _log(f"[6/7] converting the base HAMT {path} (original PyTorch layout) with checkpoints_convert")
    base_params, _ = HT.import_base_checkpoint(path, base_task.model_config)
    t = time.time()
    results["HAMT (no imaginations)"] = base_task.evaluate(base_params, args.eval_split, "none")
    _log(f"      base HAMT: SR {results['HAMT (no imaginations)']['sr']:.1f} ({time.time() - t:.0f} s incl. compile)")
    info = {"hamt_base_iters": args.hamt_base_iters, "hamt_imagine_iters": args.hamt_imagine_iters,
            "hamt_model_config": _asdict(cfg)}
    if args.hamt_imagine_iters == 0:
        return info

    params, fresh = HT.imagine_params_from_base(jax.random.PRNGKey(args.seed), cfg, base_params)
    opt = HT.hamt_imagine_optimizer(args.hamt_imagine_iters, args.lr, cfg, critic_lr=args.lr)
    tcfg = loop.TrainConfig(iters=args.hamt_imagine_iters, optimizer=opt,
                            log_every=max(1, args.hamt_imagine_iters // 10), checkpoint_every=args.hamt_imagine_iters,
                            **common)
    _log(f"      HAMT-Imagine: {len(fresh)} imagination tensors from N(0, 0.02); {args.hamt_imagine_iters} three-stage "
         f"iterations (new parts {10 * args.lr:g} then {5 * args.lr:g}, the rest {0.1 * args.lr:g}, the critic "
         f"{args.lr:g} throughout)")
    t = time.time()
    imagine = loop.train(tcfg, loss_fn=task.loss_fn, data=task.batches("train", "normal"), init_params=params,
                         device_inputs=task.env, workdir=workdir / "hamt_imagine",
                         model_meta={"model": "hamt", "config": _asdict(cfg)})
    _log(f"      done in {time.time() - t:.0f} s; final loss {_last_loss(imagine):.3f}")
    for mode, name in (("normal", "HAMT-Imagine"), ("wrong", "HAMT-Imagine, wrong imaginations")):
        results[name] = task.evaluate(imagine.params, args.eval_split, mode)
    return info


BUNDLED_BASE = "sample_world_duet_base.pt"


def bundled_base_checkpoint() -> pathlib.Path:
    return pathlib.Path(imaginejax.__file__).parent / "data" / "assets" / BUNDLED_BASE


def convert_base(args, init, cfg):
    """The bundled base DUET (original PyTorch layout) -> params; imagination parts from `init`."""
    # lazy, heavy: the converter and the train loop import jax, kept out of `imaginejax --help`
    from imaginejax.checkpoints_convert.duet import import_duet_checkpoint
    from imaginejax.train.loop import initial_params

    path = pathlib.Path(args.base_checkpoint) if args.base_checkpoint else bundled_base_checkpoint()
    params, _, base_cfg = import_duet_checkpoint(path, num_heads=cfg.num_attention_heads)
    mismatch = {k: (getattr(base_cfg, k), getattr(cfg, k)) for k in
                ("hidden_size", "num_l_layers", "num_pano_layers", "num_x_layers", "image_feat_size", "vocab_size")
                if getattr(base_cfg, k) != getattr(cfg, k)}
    if mismatch:
        raise CheckpointError(f"{path}: base checkpoint does not fit the demo model: {mismatch}")
    merged, from_init = initial_params(None, lambda _: init, params,
                                       new_prefixes=("imagination_mlp", "imagination_type_embedding",
                                                     "lad_head", "lad_node_head", "imagination_encoder"))
    _log(f"[3/7] converted the base DUET {path} (original PyTorch layout) with checkpoints_convert; "
         f"{len(from_init)} imagination tensors start from N(0, 0.02)")
    return merged


def train_base(args, task, init, cfg, workdir, common):
    """Base DUET: one stage, every base parameter at base_lr; the imagination parts get no gradient
    (no imagination tokens) and are kept out of the optimizer entirely so they stay at their init."""
    # lazy, heavy: jax (the converter, the checkpoint writer, the optimizer, the loop), kept out of `--help`
    from imaginejax.checkpoints_convert.duet import export_duet_checkpoint
    from imaginejax.checkpoint import tree_to_numpy
    from imaginejax.optim.three_stage import ThreeStageConfig
    from imaginejax.train import loop

    base_opt = ThreeStageConfig(iters=args.base_iters, lr=args.base_lr, stage1_fraction=0.0, stage2_fraction=0.0,
                                stage3_multiplier=1.0,
                                never_trained_patterns=(r"^imagination_mlp/", r"^imagination_type_embedding/"))
    base_cfg = loop.TrainConfig(iters=args.base_iters, optimizer=base_opt, log_every=max(1, args.base_iters // 20),
                                checkpoint_every=args.base_iters, **common)
    _log(f"[3/7] base DUET: {args.base_iters} DAgger iterations without imaginations (lr {args.base_lr:g})")
    t = time.time()
    base = loop.train(base_cfg, loss_fn=task.loss_fn, data=task.batches("train", "none"), init_params=init,
                      device_inputs=task.env, workdir=workdir / "base_duet",
                      model_meta={"model": "duet", "config": _asdict(cfg)})
    _log(f"      done in {time.time() - t:.0f} s; final loss {_last_loss(base):.3f}; {_overflow(base)}")
    params = tree_to_numpy(base.params)
    plain = dataclasses.replace(cfg, use_imagination=False)
    base_only = {k: v for k, v in params.items() if not k.startswith("imagination_")}
    export_duet_checkpoint(workdir / BUNDLED_BASE, base_only, plain)
    _log(f"      exported the base DUET in the original PyTorch layout: {workdir / BUNDLED_BASE}")
    return base.params


def format_table(results: dict[str, dict[str, float]], split: str) -> str:
    head = f"{'agent (' + split + ')':<36}" + "".join(f"{label:>8}" for _, label in METRICS)
    lines = [head, "-" * len(head)]
    for name, m in results.items():
        lines.append(f"{name:<36}" + "".join(f"{m[key]:>8.2f}" for key, _ in METRICS))
    return "\n".join(lines)


def _asdict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def _last_loss(result) -> float:
    if not result.losses:
        return float("nan")
    return float(result.losses[max(result.losses)])


def _overflow(result) -> str:
    rows = [r for r in result.train_log if "overflow" in r]
    if not rows:
        return "map overflow: not logged"
    frac = sum(float(r["overflow"]) for r in rows) / len(rows)
    return f"batches whose GraphMap overflowed: {100 * frac:.1f}%"


def _plot(results, run_dirs, path: pathlib.Path):
    # lazy: metrics_log imports tqdm.auto (~75 ms of CPU), kept out of `imaginejax --help`
    from imaginejax.train.metrics_log import METRICS_FILE, read_records

    import matplotlib   # lazy, heavy (~1 s with pyplot): only the results plot needs it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt   # lazy (as above), after choosing the Agg backend
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.2))
    offset = 0
    for run_dir in run_dirs:
        log = run_dir / METRICS_FILE
        rows = [r for r in (read_records(log) if log.is_file() else [])
                if r.get("split") == "train" and "loss" in r and "iteration" in r]
        if rows:
            ax1.plot([offset + r["iteration"] for r in rows], [r["loss"] for r in rows], marker="o",
                     label=run_dir.name)
            offset += rows[-1]["iteration"]
    ax1.set_xlabel("iteration")
    ax1.set_ylabel("training loss (DAgger / IL + A2C)")
    ax1.set_title("training")
    ax1.legend()
    names = list(results)
    x = range(len(names))
    ax2.bar([i - 0.2 for i in x], [results[n]["sr"] for n in names], 0.4, label="SR")
    ax2.bar([i + 0.2 for i in x], [results[n]["spl"] for n in names], 0.4, label="SPL")
    ax2.set_xticks(list(x))
    ax2.set_xticklabels(names, rotation=25, ha="right", fontsize=8)
    ax2.set_title("unseen sample scans")
    ax2.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="imaginejax demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
