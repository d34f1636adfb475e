"""imaginejax/overrides.py: the typed key=value parser every command and benchmark uses. Each declared
type reads its spellings and refuses the rest with one exact line (key, expected type, value); a
nested dataclass is rebuilt once with all its changes. No JAX, no compile."""
from __future__ import annotations

import dataclasses
from typing import Any, Literal, Mapping

import pytest

from imaginejax import overrides as O
from imaginejax.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class Inner:
    lr: float = 1e-5
    name: str = "a"

    def __post_init__(self):
        if self.lr <= 0:
            raise ConfigError(f"Inner.lr must be > 0, got {self.lr}")


@dataclasses.dataclass(frozen=True)
class Config:
    flag: bool = False
    n: int = 1
    x: float = 0.5
    s: str = "a"
    mode: Literal["cosine", "infonce", "none"] = "cosine"
    opt_n: int | None = None
    opt_flag: bool | None = None
    opt_mode: Literal["a-b", "c"] | None = None
    widths: tuple[int, ...] = ()
    names: tuple[str, ...] = ("train",)
    rates: tuple[float, ...] = (1.0,)
    pair: tuple[int, str] = (1, "a")
    versions: Mapping[str, str] = dataclasses.field(default_factory=dict)
    maybe_widths: tuple[int, ...] | None = None
    anything: Any = None
    inner: Inner = Inner()
    maybe_inner: Inner | None = None


READS = [
    # (key=value, field, the value it gives)
    ("flag=True", "flag", True), ("flag=False", "flag", False),
    ("n=3", "n", 3), ("n=100_000", "n", 100_000), ("n=-2", "n", -2),
    ("x=1e-5", "x", 1e-5), ("x=2", "x", 2.0), ("x=inf", "x", float("inf")),
    ("s=hello world", "s", "hello world"), ("s='  padded '", "s", "  padded "), ("s=1e-5", "s", "1e-5"),
    ("s=NAME_{split}.hdf5", "s", "NAME_{split}.hdf5"), ("s=", "s", ""), ("s=a=b", "s", "a=b"),
    ("mode=infonce", "mode", "infonce"), ("mode='none'", "mode", "none"),
    ("opt_n=None", "opt_n", None), ("opt_n=4", "opt_n", 4),
    ("opt_flag=None", "opt_flag", None), ("opt_flag=True", "opt_flag", True),
    ("opt_mode=a-b", "opt_mode", "a-b"), ("opt_mode=None", "opt_mode", None),
    ("widths=16,24,40", "widths", (16, 24, 40)), ("widths=[16, 24]", "widths", (16, 24)),
    ("widths=(3,)", "widths", (3,)), ("widths=3", "widths", (3,)), ("widths=[]", "widths", ()),
    ("widths=()", "widths", ()), ("widths=", "widths", ()),
    ("names=train,val_unseen", "names", ("train", "val_unseen")),
    ("names=('train', 'val_seen')", "names", ("train", "val_seen")), ("names=val_seen", "names", ("val_seen",)),
    ("rates=1e-5,2e-5", "rates", (1e-5, 2e-5)), ("rates=1,2", "rates", (1.0, 2.0)),
    ("pair=2,b", "pair", (2, "b")), ("pair=(3, 'c')", "pair", (3, "c")),
    ("versions={'train': 'v2'}", "versions", {"train": "v2"}), ("versions={}", "versions", {}),
    ("maybe_widths=None", "maybe_widths", None), ("maybe_widths=[8, 9]", "maybe_widths", (8, 9)),
    ("anything=[1, 'a']", "anything", [1, "a"]), ("anything=some text", "anything", "some text"),
    (" n = 5 ", "n", 5),
]


@pytest.mark.parametrize("item, field, value", READS, ids=[r[0] for r in READS])
def test_each_type_reads_its_spellings(item, field, value):
    out = O.apply_overrides(Config(), [item])
    got = getattr(out, field)
    assert got == value and type(got) is type(value), (got, value)


REFUSED = [
    ("flag=true", "flag: 'true' is not True|False"),
    ("flag=yes", "flag: 'yes' is not True|False"),
    ("flag=1", "flag: 1 is not True|False"),
    ("flag=None", "flag: None is not True|False"),
    ("n=1.5", "n: 1.5 is not an int"),
    ("n=True", "n: True is not an int"),
    ("n=three", "n: 'three' is not an int"),
    ("x=fast", "x: 'fast' is not a float"),
    ("x=False", "x: False is not a float"),
    ("mode=l2", "mode: 'l2' is not one of cosine|infonce|none"),
    ("mode=True", "mode: True is not one of cosine|infonce|none"),
    ("opt_n=four", "opt_n: 'four' is not an int or None"),
    ("opt_flag=maybe", "opt_flag: 'maybe' is not True|False|None"),
    ("opt_mode=d", "opt_mode: 'd' is not one of a-b|c|None"),
    ("widths=a,b", "widths: ('a', 'b') is not a tuple of int"),
    ("widths=[1, 2.5]", "widths: (1, 2.5) is not a tuple of int"),
    ("rates=1e-5,fast", "rates: (1e-05, 'fast') is not a tuple of float"),
    ("pair=1,2,3", "pair: (1, 2, 3) is not a tuple (int, str)"),
    ("pair=a,b,c", "pair: ('a', 'b', 'c') is not a tuple (int, str)"),
    ("versions=train:v2", "versions: 'train:v2' is not a mapping of str to str"),
    ("versions={'train': 2}", "versions: {'train': 2} is not a mapping of str to str"),
    ("maybe_widths=null", "maybe_widths: ('null',) is not a tuple of int or None"),
    ("inner.lr=big", "inner.lr: 'big' is not a float"),
]


@pytest.mark.parametrize("item, message", REFUSED, ids=[r[0] for r in REFUSED])
def test_a_value_of_another_type_is_one_exact_line(item, message):
    with pytest.raises(ConfigError) as err:
        O.apply_overrides(Config(), [item])
    assert str(err.value) == message


@pytest.mark.parametrize("item, message", [
    ("n", "override 'n' is not key=value"),
    ("nope=1", "override 'nope=1': Config has no field 'nope' (fields: ['anything', 'flag', 'inner', 'maybe_inner', "
               "'maybe_widths', 'mode', 'n', 'names', 'opt_flag', 'opt_mode', 'opt_n', 'pair', 'rates', 's', "
               "'versions', 'widths', 'x'])"),
    ("inner.nope=1", "override 'inner.nope=1': Inner has no field 'nope' (fields: ['lr', 'name'])"),
    ("n.x=1", "override 'n.x=1': n is an int, it has no field 'x'"),
    ("inner=1", "override 'inner=1': inner is an Inner; set its fields (inner.<field>)"),
])
def test_an_unknown_key_names_the_fields(item, message):
    with pytest.raises(ConfigError) as err:
        O.apply_overrides(Config(), [item])
    assert str(err.value) == message


def test_nested_dataclasses_are_rebuilt_once_and_none_starts_from_defaults():
    out = O.apply_overrides(Config(), ["inner.lr=2e-5", "inner.name=b", "maybe_inner.name=c", "n=2", "n=4"])
    assert out.inner == Inner(2e-5, "b") and out.maybe_inner == Inner(name="c") and out.n == 4   # the last n wins
    # the nested __post_init__ runs on the rebuilt object, with its message
    with pytest.raises(ConfigError, match=r"^Inner.lr must be > 0, got -1.0$"):
        O.apply_overrides(Config(), ["inner.lr=-1"])
    assert O.apply_overrides(Config(), []) == Config()


def test_check_is_the_parsers_test_for_values_given_in_code():
    assert O.check([1, 2], tuple[int, ...], "k") == (1, 2) and O.check(3, float, "k") == 3.0
    why = {"goal": " (goal is normal here)", "*": " (test-time only)"}
    mode = Literal["normal", "none"]
    for value, message in (("goal", "k: 'goal' is not one of normal|none (goal is normal here)"),
                           ("null", "k: 'null' is not one of normal|none (test-time only)"),
                           (["x"], "k: ['x'] is not one of normal|none (test-time only)")):
        with pytest.raises(ConfigError) as err:
            O.check(value, mode, "k", why)
        assert str(err.value) == message
        with pytest.raises(ConfigError) as err:   # the parser gives the same line
            O.parse(repr(value) if isinstance(value, list) else value, mode, "k", why)
        assert str(err.value) == message


def test_type_names_for_show():
    assert [O.type_name(t) for t in (int, str | None, tuple[str, ...], Literal["a", "b"], bool, Mapping[str, str],
                                     Literal["x"] | None)] == [
        "int", "str | None", "tuple[str, ...]", "a|b", "True|False", "Mapping[str, str]", "x|None"]
