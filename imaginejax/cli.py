"""The `imaginejax` command line: one entry point, one sub-command per part of the method.

Each sub-command lives next to the code it drives and registers itself through a
`register(subparsers)` function; modules are imported lazily so `imaginejax --help` stays fast
and a missing optional dependency only affects its own sub-command.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from imaginejax.errors import ConfigError, ImagineJaxError
from imaginejax.runtime import reexec_with_jemalloc, set_cpu_devices, use_compile_cache

# sub-command name -> module defining `register(subparsers)`; the module's parser sets `func`.
SUBCOMMANDS = {
    "evaluate": "imaginejax.eval.cli",
    "submission": "imaginejax.eval.cli_submission",
    "imagine": "imaginejax.imagine.cli",
    "analyze": "imaginejax.analysis.cli",
    "train": "imaginejax.train.cli",
    "predict": "imaginejax.train.predict",
    "export": "imaginejax.train.export",
    "data": "imaginejax.data.cli",
    "demo": "imaginejax.train.demo",
    "show": "imaginejax.viz.cli",
}


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions as written (they hold example commands); every option's default shown once (not for
    flags, unset options, or a help text that already states it)."""

    def _get_help_string(self, action):
        text = action.help or ""
        # identity, not equality: a default of 0 (== False) or 0.0 is shown like any other value
        if (not action.option_strings or any(action.default is d for d in (None, False, argparse.SUPPRESS))
                or "default" in text.lower()):
            return text
        return f"{text} (default: %(default)s)"


def _uniform_help(parser: argparse.ArgumentParser) -> None:
    """Every sub-command's --help in one style: a description (its one-line help when it has none) and
    the defaults (HelpFormatter), whatever module defined the sub-command."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, sub in action.choices.items():
                sub.formatter_class = HelpFormatter
                if not sub.description:
                    sub.description = helps.get(name)
                _uniform_help(sub)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="imaginejax", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of a project error (also: IMAGINEJAX_DEBUG=1)")
    parser.add_argument("--no-compile-cache", action="store_true",
                        help="do not use JAX's persistent compilation cache (by default compiled programs are "
                             "kept in $IMAGINEJAX_CACHE_DIR, else $XDG_CACHE_HOME/imaginejax/jax, else "
                             "~/.cache/imaginejax/jax, or in a set JAX_COMPILATION_CACHE_DIR, so a second run "
                             "of the same config starts warm)")
    parser.add_argument("--cpu-devices", type=int, default=None, metavar="N",
                        help="on a CPU: split it into N XLA devices, so a command's data mesh (every device unless "
                             "--devices) runs N shards of each batch at once: on 2 cores with 2, small models' "
                             "rollouts ~1.4x faster, full-size ones no faster, and the params and feature table "
                             "held once per device (default: one CPU device)")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in SUBCOMMANDS.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            # A part that is not installed (or not written yet) must not break the others.
            if exc.name and (exc.name == module_name or module_name.startswith(exc.name + ".")):
                continue
            raise
        module.register(subparsers)
    _uniform_help(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        # the command itself (not a call from Python): XLA:CPU on jemalloc when installed (runtime.py)
        try:
            reexec_with_jemalloc()
        except ConfigError as e:
            print(f"imaginejax: error: {e}", file=sys.stderr)
            return 2
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    debug = args.debug or os.environ.get("IMAGINEJAX_DEBUG", "") not in ("", "0")
    # before anything compiles: JAX's persistent compilation cache in the per-user folder (runtime.py)
    use_compile_cache(not args.no_compile_cache)
    try:
        if args.cpu_devices is not None:
            set_cpu_devices(args.cpu_devices)
        return int(args.func(args) or 0)
    except ImagineJaxError as exc:
        # a project error names the file, key, record or setting: one line is the whole message (a
        # preempted training run says where its checkpoint is and exits with its own status)
        if debug:
            raise
        print(f"{getattr(exc, 'prefix', 'error')}: {exc}", file=sys.stderr)
        return int(getattr(exc, "exit_status", 2))
    except OSError as exc:
        # an I/O error on a path the user gave (unwritable output, full disk, missing folder): one line
        # naming it; an OSError without a file name is no user path, and keeps its traceback
        if debug or not exc.filename:
            raise
        print(f"error: {exc.filename}: {exc.strerror or exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
