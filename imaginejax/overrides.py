"""Typed ``key=value`` overrides of (nested) frozen dataclasses: the one parser every command and
benchmark uses (`imaginejax train --override`, `benchmarks/duet_speed.py --agent-set / --full-set /
--tiny-set`).

A key is a dotted path of field names into a dataclass (``train.optimizer.lr``); its value is read by
the field's declared type:

  bool                    True | False (Python spelling; 'true', 'yes', 1 are refused)
  int / float             a Python number (1e-5, 100_000; a float field takes an int, 'inf' / 'nan')
  str                     the text as written ('quoted' for a text with leading or trailing spaces)
  Literal['a', 'b']       one of the choices, written as they are
  X | None                None, or an X
  tuple[X, ...]           a,b,c or (a, b) or [a, b]; () or [] is empty; one value is a 1-tuple
  Mapping[K, V]           a Python dict literal: {'train': 'v2'}
  Any                     a Python literal, else the text

A value that does not read as the field's type is a ConfigError of one line, naming the key, the
expected type and the value: ``settings.teacher_plan: 'fast' is not True|False``. `check` is the same
test for a value given in code (the experiment settings run it on every field at construction), so
the command line and the code refuse a value with the same words.
"""
from __future__ import annotations

import ast
import collections.abc
import dataclasses
import functools
import types
import typing
from typing import Any, Literal, Mapping, Sequence, Union

from imaginejax.errors import ConfigError

NoneType = type(None)
_UNREAD = object()   # the text is no Python literal


# ----------------------------------------------------------------------------------------------------
# Types


@functools.cache
def field_types(cls: type) -> dict[str, Any]:
    """The declared type of each field of a dataclass (string annotations resolved)."""
    return typing.get_type_hints(cls)


def _is_union(tp) -> bool:
    return typing.get_origin(tp) in (Union, types.UnionType)


def _choices(tp) -> tuple | None:
    """The values of an enumerable type (bool, Literal, None, unions of them), else None."""
    if tp is bool:
        return (True, False)
    if tp is NoneType:
        return (None,)
    if typing.get_origin(tp) is Literal:
        return typing.get_args(tp)
    if _is_union(tp):
        out = []
        for arm in typing.get_args(tp):
            sub = _choices(arm)
            if sub is None:
                return None
            out += [c for c in sub if not any(_same(c, o) for o in out)]
        return tuple(out)
    return None


def _same(a, b) -> bool:
    return type(a) is type(b) and a == b   # True == 1 must not pass for a choice


def _article(name: str) -> str:
    return f"an {name}" if name[:1].lower() in "aeiou" else f"a {name}"


def type_name(tp) -> str:
    """The type as `--show` prints it: int, str | None, tuple[str, ...], normal|null|wrong, ..."""
    choices = _choices(tp)
    if choices is not None:
        return "|".join(map(str, choices))
    if _is_union(tp):
        return " | ".join(type_name(a) for a in typing.get_args(tp))
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"tuple[{type_name(args[0])}, ...]"
        return f"tuple[{', '.join(type_name(a) for a in args)}]"
    if origin in (dict, collections.abc.Mapping):
        return f"Mapping[{type_name(args[0])}, {type_name(args[1])}]" if args else "Mapping"
    if tp is Any:
        return "Any"
    return getattr(tp, "__name__", str(tp))


def describe(tp) -> str:
    """What a value of the type is, for an error: 'True|False', 'one of a|b', 'an int or None', ..."""
    choices = _choices(tp)
    if choices is not None:
        text = "|".join(map(str, choices))
        return text if all(c is None or isinstance(c, bool) for c in choices) else f"one of {text}"
    if _is_union(tp):
        arms = typing.get_args(tp)
        return " or ".join([describe(a) for a in arms if a is not NoneType] + ["None"] * (NoneType in arms))
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a tuple of {type_name(args[0])}"
        return f"a tuple ({', '.join(type_name(a) for a in args)})"
    if origin in (dict, collections.abc.Mapping):
        return f"a mapping of {type_name(args[0])} to {type_name(args[1])}" if args else "a mapping"
    if tp is Any:
        return "any value"
    return _article(type_name(tp))


# ----------------------------------------------------------------------------------------------------
# Values


def _fits(value, tp):
    """(True, the value normalised to tp: int -> float, list -> tuple) or (False, None)."""
    if tp is Any:
        return True, value
    choices = _choices(tp)
    if choices is not None:
        for c in choices:
            if _same(value, c):
                return True, c
        return False, None
    if _is_union(tp):
        for arm in typing.get_args(tp):
            ok, v = _fits(value, arm)
            if ok:
                return True, v
        return False, None
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple:
        if not isinstance(value, (tuple, list)):
            return False, None
        arms = [args[0]] * len(value) if len(args) == 2 and args[1] is Ellipsis else list(args)
        if len(arms) != len(value):
            return False, None
        out = []
        for v, arm in zip(value, arms):
            ok, v = _fits(v, arm)
            if not ok:
                return False, None
            out.append(v)
        return True, tuple(out)
    if origin in (dict, collections.abc.Mapping):
        if not isinstance(value, Mapping):
            return False, None
        kt, vt = args if args else (Any, Any)
        out = {}
        for k, v in value.items():
            (ok_k, k), (ok_v, v) = _fits(k, kt), _fits(v, vt)
            if not (ok_k and ok_v):
                return False, None
            out[k] = v
        return True, out
    if tp is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        return (True, float(value)) if ok else (False, None)
    if tp is int:
        return (True, value) if isinstance(value, int) and not isinstance(value, bool) else (False, None)
    if isinstance(tp, type):
        return (True, value) if isinstance(value, tp) else (False, None)
    return True, value   # a type this module does not know: taken as given


def _why(why, value) -> str:
    if isinstance(why, str):
        return why
    try:
        return why.get(value, why.get("*", ""))
    except TypeError:   # an unhashable value
        return why.get("*", "")


def check(value, tp, key: str, why: str | Mapping = "") -> Any:
    """The value normalised to the type (int -> float, list -> tuple), or a ConfigError of one line:
    ``KEY: VALUE is not EXPECTED[WHY]``. why: a suffix for the message, or ``{value: suffix, '*': other}``."""
    ok, out = _fits(value, tp)
    if not ok:
        raise ConfigError(f"{key}: {value!r} is not {describe(tp)}{_why(why, value)}")
    return out


def _literal(text: str):
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
        return _UNREAD


def _read(text: str, tp):
    """The value the text stands for under tp (not yet checked): the value an error shows."""
    lit = _literal(text)
    shown = text if lit is _UNREAD else lit
    if tp is Any:
        return shown
    choices = _choices(tp)
    if choices is not None:
        for c in choices:
            if text == str(c) or (lit is not _UNREAD and _same(lit, c)):
                return c
        return shown
    if _is_union(tp):
        arms = typing.get_args(tp)
        if text == "None" and NoneType in arms:
            return None
        reads = [(_read(text, arm), arm) for arm in arms if arm is not NoneType]
        for v, arm in reads:
            if _fits(v, arm)[0]:
                return v
        return reads[0][0] if len(reads) == 1 else shown   # X | None: the value as X reads it
    if tp is str:
        return lit if isinstance(lit, str) else text
    if tp is float and lit is _UNREAD:
        try:
            return float(text)   # inf, nan
        except ValueError:
            return text
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple:
        if isinstance(lit, (tuple, list)):
            return tuple(lit)
        if lit is not _UNREAD:
            return (lit,)
        parts = [p.strip() for p in text.split(",")] if text.strip() else []
        arms = [args[0]] * len(parts) if len(args) == 2 and args[1] is Ellipsis else list(args)
        if len(arms) != len(parts):
            return tuple(parts)
        return tuple(_read(p, arm) for p, arm in zip(parts, arms))
    return shown


def parse(text: str, tp, key: str, why: str | Mapping = "") -> Any:
    """The value of ``key=text`` for a field of type tp (the module docstring's rules), or a one-line
    ConfigError naming the key, the expected type and the value."""
    return check(_read(text, tp), tp, key, why)


# ----------------------------------------------------------------------------------------------------
# Keys and dataclass trees


def split_assignment(item: str) -> tuple[str, str]:
    """``'key=value'`` -> (key, value), both stripped."""
    if "=" not in item:
        raise ConfigError(f"override {item!r} is not key=value")
    key, text = item.split("=", 1)
    return key.strip(), text.strip()


def _dataclass_of(tp):
    """The dataclass a field of type tp holds (``X | None`` included), else None."""
    if dataclasses.is_dataclass(tp):
        return tp
    if _is_union(tp):
        found = [a for a in typing.get_args(tp) if dataclasses.is_dataclass(a)]
        return found[0] if len(found) == 1 else None
    return None


def resolve(cls: type, path: Sequence[str], item: str, prefix: str = "") -> tuple[Any, Any]:
    """(declared type, the field's ``why`` metadata) of the field at ``path`` inside dataclass cls (itself
    at ``prefix`` of the key, for the messages); an unknown name is a ConfigError naming the item, the
    class and its fields."""
    tp, why = cls, ""
    for depth, name in enumerate(path):
        owner = _dataclass_of(tp)
        if owner is None:
            where = ".".join(([prefix] if prefix else []) + list(path[:depth]))
            raise ConfigError(f"override {item!r}: {where} is {describe(tp)}, it has no field {name!r}")
        fields = {f.name: f for f in dataclasses.fields(owner)}
        if name not in fields:
            raise ConfigError(f"override {item!r}: {owner.__name__} has no field {name!r} "
                              f"(fields: {sorted(fields)})")
        tp, why = field_types(owner)[name], fields[name].metadata.get("why", "")
    nested = _dataclass_of(tp)
    if nested is not None:
        where = ".".join(([prefix] if prefix else []) + list(path))
        raise ConfigError(f"override {item!r}: {where} is {_article(nested.__name__)}; set its fields "
                          f"({where}.<field>)")
    return tp, why


def replace_paths(obj, changes: Mapping[tuple[str, ...], Any]):
    """obj with every ``{path: value}`` set, each dataclass on the way rebuilt once (``dataclasses.replace``:
    its ``__post_init__`` sees all its changes together). A nested dataclass that is None starts from
    its defaults."""
    direct = {path[0]: v for path, v in changes.items() if len(path) == 1}
    nested: dict[str, dict] = {}
    for path, v in changes.items():
        if len(path) > 1:
            nested.setdefault(path[0], {})[path[1:]] = v
    for name, sub in nested.items():
        current = getattr(obj, name)
        if current is None:
            current = _dataclass_of(field_types(type(obj))[name])()
        direct[name] = replace_paths(current, sub)
    return dataclasses.replace(obj, **direct) if direct else obj


def parse_overrides(cls: type, items: Sequence[str]) -> dict[tuple[str, ...], Any]:
    """``{path: typed value}`` of ``key=value`` items whose keys are dotted paths into dataclass cls (a
    later item wins over an earlier one with the same key)."""
    out = {}
    for item in items:
        key, text = split_assignment(item)
        path = tuple(key.split("."))
        tp, why = resolve(cls, path, item)
        out[path] = parse(text, tp, key, why)
    return out


def apply_overrides(obj, items: Sequence[str] | None):
    """obj (a dataclass instance) with the ``key=value`` items applied, each value read by its field's
    declared type; nothing given: obj itself."""
    if not items:
        return obj
    return replace_paths(obj, parse_overrides(type(obj), items))
