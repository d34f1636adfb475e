"""``imaginejax data``: check a data folder before a long run, or write a synthetic one at full scale.

    imaginejax data check --data-dir DATA [--task r2r|reverie] [--split SPLIT ...] [stores ...]
    imaginejax data synthesize --source DATA --out SYNTH [--seed 0]

Each sub-command's options are defined next to its code (``imaginejax.data.check``,
``imaginejax.builders.synthetic``); the table below names the modules, imported when the parser is built
(the builders sit above the loaders: nothing in ``imaginejax.data`` imports them).
"""
from __future__ import annotations

import argparse
import importlib

# sub-command -> module with add_arguments(parser) and run(args)
_SUBCOMMANDS = {
    "check": ("imaginejax.data.check",
              "report what is present, missing or inconsistent in a data folder (exit 1 on any problem)"),
    "synthesize": ("imaginejax.builders.synthetic",
                   "write a synthetic data folder in the public layout at the real data's scale"),
}


def register(subparsers) -> None:
    p = subparsers.add_parser("data", help="check a data folder, or write a synthetic full-scale one",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="data_command", metavar="SUBCOMMAND", required=True)
    for name, (module_name, help_text) in _SUBCOMMANDS.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:
                continue
            raise
        q = sub.add_parser(name, help=help_text, description=(module.__doc__ or help_text),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        module.add_arguments(q)
        q.set_defaults(func=module.run)
