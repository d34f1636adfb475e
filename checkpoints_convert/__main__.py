"""`python -m imaginejax.checkpoints_convert` (also the `imaginejax-convert` console script).

  import        original PyTorch DUET / HAMT checkpoint -> imaginejax model dir (Orbax + config.json)
  export        imaginejax model dir -> original PyTorch layout (loadable by the original code)
  check-fixture replay a reference fixture (duet_tiny / hamt_tiny format) and compare every output
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

from imaginejax.cli import HelpFormatter
from imaginejax.errors import ImagineJaxError
from imaginejax.locking import output_lock


def _detect_model(path: pathlib.Path, forced: str | None, loaded) -> str:
    if forced:
        return forced
    # lazy: torch_io imports numpy (~160 ms of CPU), which `imaginejax-convert --help` does not load
    from imaginejax.checkpoints_convert import torch_io

    sd = torch_io.split_agent_checkpoint(loaded, path=path)["vln_bert"]
    return torch_io.detect_model(sd, where=str(path))


def cmd_import(args) -> int:
    # lazy, heavy: jax and orbax (the checkpoint writer, the converters), kept out of `imaginejax-convert --help`
    from imaginejax.checkpoint import save_model, tree_to_numpy
    from imaginejax.checkpoints_convert import torch_io   # lazy: numpy (see _detect_model)

    src = pathlib.Path(args.checkpoint)
    t0 = time.time()
    loaded = torch_io.load_torch_file(src)
    model = _detect_model(src, args.model, loaded)
    if model == "duet":
        from imaginejax.checkpoints_convert.duet import import_duet_checkpoint   # lazy, heavy: jax (as above)

        params, critic, config = import_duet_checkpoint(src, num_heads=args.num_heads, og_head_path=args.og_head,
                                                        loaded=loaded)
    else:
        from imaginejax.checkpoints_convert.hamt import import_hamt_checkpoint   # lazy, heavy: jax (as above)

        params, critic, config = import_hamt_checkpoint(src, num_heads=args.num_heads, loaded=loaded)
    # one writer per model folder; the lock sits beside it (--overwrite swaps the whole folder)
    with output_lock(args.out, "checkpoints_convert import --out", inside=False):
        out = save_model(args.out, tree_to_numpy(params), model=model, config=dataclasses.asdict(config),
                         critic=None if critic is None else tree_to_numpy(critic), source=str(src),
                         overwrite=args.overwrite)
    import jax   # lazy, heavy (as above)

    n = sum(x.size for x in jax.tree_util.tree_leaves(params))
    print(f"{model}: {n:,} parameters ({len(jax.tree_util.tree_leaves(params))} tensors"
          f"{', critic' if critic is not None else ', no critic'}) -> {out} [{time.time() - t0:.1f} s]")
    print(json.dumps(dataclasses.asdict(config), sort_keys=True))
    return 0


def cmd_export(args) -> int:
    # lazy, heavy: jax and orbax (the checkpoint reader, the converters), kept out of `imaginejax-convert --help`
    from imaginejax.checkpoint import load_model

    params, critic, meta = load_model(args.model_dir)
    if meta["model"] == "duet":
        # lazy, heavy: jax (as above)
        from imaginejax.checkpoints_convert.duet import export_duet_checkpoint
        from imaginejax.models.duet import DuetConfig

        export_duet_checkpoint(args.out, params, DuetConfig.from_dict(meta["config"]), critic)
    elif meta["model"] == "hamt":
        from imaginejax.checkpoints_convert import hamt   # lazy, heavy: jax (as above)

        hamt.export_hamt_checkpoint(params, critic, hamt.config_from_dict(meta["config"]), args.out)
    else:
        raise ImagineJaxError(f"{args.model_dir}: unknown model kind {meta['model']!r}")
    print(f"wrote {args.out}")
    return 0


def cmd_check_fixture(args) -> int:
    # the replay harnesses (imaginejax.testing) take converted parameters: convert here, then replay; they and
    # the converters import jax, so they are imported here, not when `imaginejax-convert --help` starts
    from imaginejax.testing.duet_fixture import (fixture_num_heads, is_duet_fixture, replay_duet_fixture,
                                                 uses_object_inputs)
    from imaginejax.testing.hamt_fixture import is_hamt_fixture, replay_hamt_fixture, replay_hamt_rollouts

    d = pathlib.Path(args.fixture_dir)
    t0 = time.time()
    if is_hamt_fixture(d):
        # lazy, heavy: jax (as above)
        from imaginejax.checkpoints_convert.hamt import import_hamt_checkpoint
        from imaginejax.testing.hamt_fixture import load_recording

        recording = load_recording(d)
        converted = import_hamt_checkpoint(d / "state_dict.pt", config_json=recording[0])
        # every recorded call, then every run as one compiled agent rollout (imaginejax.agents.hamt_agent)
        results = (replay_hamt_fixture(d, *converted, recording=recording)
                   + replay_hamt_rollouts(d, *converted, recording=recording))
    elif is_duet_fixture(d):
        from imaginejax.checkpoints_convert.duet import import_duet_checkpoint   # lazy, heavy: jax (as above)

        heads = fixture_num_heads(d, args.num_heads)
        params, _, config = import_duet_checkpoint(d / "state_dict.pt", num_heads=heads)
        og = d / "reverie_og_head.pt"
        reverie = None
        if og.is_file() and uses_object_inputs(d):
            p, _, c = import_duet_checkpoint(d / "state_dict.pt", num_heads=heads, og_head_path=og)
            reverie = (p, c)
        results = replay_duet_fixture(d, params, config, reverie=reverie)
    else:
        raise ImagineJaxError(f"{d}: not a fixture of the duet_tiny format (inputs_outputs.npz with panorama / "
                              "navigation calls) nor of the hamt_tiny format (config.json with navcmt_config)")
    for r in results:
        if args.verbose or not r.ok:
            print(r.line())
    bad = [r for r in results if not r.ok]
    worst = max((r.max_abs_diff for r in results), default=0.0)
    print(f"{d}: {len(results)} outputs compared, {len(bad)} failed, max |diff| {worst:.3e} "
          f"(tolerance 1e-4, masks and -inf patterns exact) [{time.time() - t0:.1f} s]")
    return 1 if bad or not results else 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m imaginejax.checkpoints_convert", description=__doc__,
                                formatter_class=HelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    q = sub.add_parser("import", help="PyTorch checkpoint -> imaginejax model directory", formatter_class=HelpFormatter,
                       description="An original PyTorch DUET / HAMT checkpoint (any released family; the config\n"
                                   "read off the tensor shapes) -> an imaginejax model folder (config.json + Orbax\n"
                                   "params/, the critic when the file has one), which `imaginejax predict --checkpoint`\n"
                                   "and `imaginejax export` read.")
    q.add_argument("checkpoint", help="original checkpoint file (e.g. best_val_unseen)")
    q.add_argument("--out", required=True, help="output model directory")
    q.add_argument("--model", choices=("duet", "hamt"), help="default: detected from the tensor names")
    q.add_argument("--num-heads", type=int, help="attention heads (default: config.json beside the "
                   "checkpoint, else hidden / 64)")
    q.add_argument("--og-head", help="extra state dict merged in (e.g. a REVERIE og_head)")
    q.add_argument("--overwrite", action="store_true",
                   help="replace an existing output directory as a whole (nothing of the old one is kept)")
    q.set_defaults(func=cmd_import)

    e = sub.add_parser("export", help="imaginejax model directory -> original PyTorch layout",
                       formatter_class=HelpFormatter,
                       description="An imaginejax model folder (`import --out`) -> one file in the original PyTorch\n"
                                   "layout ({'vln_bert': {'state_dict', ...}, 'critic': ...}); `import` gives the same\n"
                                   "tensors back bit for bit. A training run's workdir is exported by\n"
                                   "`imaginejax export RUN --which best|latest|ITER`.")
    e.add_argument("model_dir", help="imaginejax model directory (config.json + params/)")
    e.add_argument("--out", required=True, help="output checkpoint file")
    e.set_defaults(func=cmd_export)

    c = sub.add_parser("check-fixture", help="replay a reference fixture and compare every output",
                       formatter_class=HelpFormatter,
                       description="Replay a reference recording of the original code (duet_tiny / hamt_tiny format,\n"
                                   "e.g. tests/data/reference/duet_tiny) through the converted model and compare every\n"
                                   "recorded output (tolerance 1e-4, masks and -inf patterns exact); exit status 1\n"
                                   "when any differs.")
    c.add_argument("fixture_dir", help="the recording's folder")
    c.add_argument("--num-heads", type=int, help="attention heads (default: the fixture's config.json)")
    c.add_argument("-v", "--verbose", action="store_true", help="print every comparison, not only failures")
    c.set_defaults(func=cmd_check_fixture)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ImagineJaxError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
