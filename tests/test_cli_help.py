"""Every `imaginejax` and `python -m imaginejax.checkpoints_convert` sub-command's --help has a description, a help
text for every option, and shows the defaults (imaginejax.cli.HelpFormatter)."""
import argparse

import pytest

from imaginejax.checkpoints_convert.__main__ import build_parser as convert_parser
from imaginejax.cli import build_parser


def _parsers(parser, path=("imaginejax",)):
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, path + (name,))


@pytest.mark.parametrize("which", ["imaginejax", "checkpoints_convert"])
def test_every_subcommand_has_a_description_help_texts_and_defaults(which):
    if which == "imaginejax":
        parsers = dict(_parsers(build_parser()))
        musts = (("imaginejax", "predict"), ("imaginejax", "export"), ("imaginejax", "data", "check"),
                 ("imaginejax", "data", "synthesize"), ("imaginejax", "train"), ("imaginejax", "evaluate"))
    else:
        parsers = dict(_parsers(convert_parser(), ("checkpoints_convert",)))
        musts = tuple(("checkpoints_convert", c) for c in ("import", "export", "check-fixture"))
    for must in musts:
        assert must in parsers, must
    for path, parser in parsers.items():
        assert (parser.description or "").strip(), path
        text = parser.format_help()
        for action in parser._actions:
            if not action.option_strings or action.dest == "help" or isinstance(action, argparse._SubParsersAction):
                continue
            assert action.help, (path, action.option_strings)
            # identity: a default of 0 (== False) must be shown too
            if not any(action.default is d for d in (None, False, argparse.SUPPRESS)):
                # the default appears in the option's help (once, stated by the text or by the formatter)
                shown = " ".join(parser._get_formatter()._format_action(action).split())
                assert "default" in shown.lower(), (path, action.option_strings, shown)
        assert "(default: None)" not in text, path


def test_predict_help_shows_its_defaults():
    parsers = dict(_parsers(build_parser()))
    text = " ".join(parsers[("imaginejax", "predict")].format_help().split())
    assert "episodes per device and batch (default: 8)" in text
    assert "for a run workdir: best | latest | an iteration number (default: best)" in text


def test_a_zero_default_is_shown():
    parsers = dict(_parsers(build_parser()))
    text = " ".join(parsers[("imaginejax", "predict")].format_help().split())
    assert "seed of the 'wrong' imaginations' derangement (default: 0)" in text
