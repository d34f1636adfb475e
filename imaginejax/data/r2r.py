"""R2R (original JSON), FG-R2R and R2R-Imagine flag loaders.

* R2R: one record per path; ``instr_id = f"{path_id}_{j}"`` with j < 3 by default (DUET / VLN-Imagine
  ``construct_instrs`` skip j > 2 and the official evaluation builds exactly ``range(3)``).
* FG-R2R adds ``new_instructions`` (a Python-literal string -> ``ast.literal_eval``: per instruction, per
  sub-instruction, lemmatized tokens) and ``chunk_view`` (per instruction, per sub-instruction,
  1-based inclusive ``[start, end]`` indices into ``path``; absent on the test split).
* R2R-Imagine flags: ``{instr_id: ["True" | "False", ...]}``, one per FG-R2R sub-instruction.

Every loader names the file and the record at fault (``DataError``); nothing is silently dropped.
"""
from __future__ import annotations

import ast
import os
from dataclasses import dataclass, replace
from typing import Iterable, Sequence

from imaginejax.data.tokenizer import load_bert_tokenizer
from imaginejax.errors import DataError
from imaginejax.jsonio import read_json  # noqa: F401  (the loaders' reader; re-exported)

DEFAULT_MAX_INSTRUCTIONS = 3


@dataclass(frozen=True)
class Episode:
    """One instruction-following episode (one instruction of one annotated path)."""

    instr_id: str
    path_id: int | str
    scan: str
    path: tuple[str, ...]  # the annotated path (test split: the start viewpoint only)
    heading: float
    instruction: str
    instr_index: int  # j, the instruction's index within its record
    distance: float | None = None
    source: str = ""  # the file the record came from (named in errors)
    instr_encoding: tuple[int, ...] | None = None  # bert-base-uncased ids incl. [CLS]=101 / [SEP]=102
    sub_instructions: tuple[tuple[str, ...], ...] | None = None  # FG-R2R lemmatized tokens
    chunk_view: tuple[tuple[int, int], ...] | None = None  # FG-R2R, 1-based inclusive into path
    imagine_flags: tuple[bool, ...] | None = None  # R2R-Imagine: an imagination exists per sub-instruction
    obj_id: int | None = None  # REVERIE target object
    goal_viewpoints: tuple[str, ...] | None = None  # REVERIE: viewpoints where the object is visible

    @property
    def start(self) -> str:
        return self.path[0]

    @property
    def where(self) -> str:
        """The record as errors name it: its file and instr_id."""
        return f"{self.source or '<episodes>'}: record {self.instr_id}"

    @property
    def num_imaginations(self) -> int:
        return sum(self.imagine_flags) if self.imagine_flags else 0


def _require(rec, key, types, path, k):
    if not isinstance(rec, dict):
        raise DataError(f"{path}: record {k} is not an object")
    if key not in rec:
        name = rec.get("path_id", rec.get("id", "?"))
        raise DataError(f"{path}: record {k} (id {name}) has no {key!r}")
    val = rec[key]
    types = types if isinstance(types, tuple) else (types,)
    # JSON true/false are Python bools, which isinstance(..., int) would accept
    if not isinstance(val, types) or (isinstance(val, bool) and bool not in types):
        name = rec.get("path_id", rec.get("id", "?"))
        raise DataError(f"{path}: record {k} (id {name}) field {key!r} has type {type(val).__name__}")
    return val


def _check_path_field(rec, path, k):
    p = _require(rec, "path", list, path, k)
    if not p or not all(isinstance(v, str) for v in p):
        raise DataError(f"{path}: record {k} (id {rec.get('path_id', rec.get('id', '?'))}) path must be a non-empty list of viewpoint ids")
    return tuple(p)


def check_unique_ids(episodes: Sequence[Episode], path: str = "") -> None:
    seen = {}
    for e in episodes:
        if e.instr_id in seen:
            raise DataError(f"{path or e.source}: duplicate instruction id {e.instr_id!r}")
        seen[e.instr_id] = e


def _r2r_record_episodes(rec, path, k, max_instructions) -> list[Episode]:
    """The episodes of record ``k`` of an R2R file (DataError naming the file and record)."""
    path_id = _require(rec, "path_id", (int, str), path, k)
    scan = _require(rec, "scan", str, path, k)
    vps = _check_path_field(rec, path, k)
    heading = float(_require(rec, "heading", (int, float), path, k))
    instrs = _require(rec, "instructions", list, path, k)
    distance = rec.get("distance")
    out = []
    for j, instr in enumerate(instrs):
        if max_instructions is not None and j >= max_instructions:
            break
        if not isinstance(instr, str):
            raise DataError(f"{path}: record {k} (path_id {path_id}) instruction {j} is not a string")
        out.append(Episode(f"{path_id}_{j}", path_id, scan, vps, heading, instr, j,
                           None if distance is None else float(distance), path))
    return out


def _fgr2r_record_episodes(rec, path, k, max_instructions) -> list[Episode]:
    """The episodes of record ``k`` of an FG-R2R file: the R2R fields plus sub-instructions / chunk_view."""
    base = _r2r_record_episodes(rec, path, k, max_instructions)  # same record fields and checks
    path_id = rec["path_id"]
    raw = _require(rec, "new_instructions", str, path, k)
    try:
        subs = ast.literal_eval(raw)
    except (ValueError, SyntaxError) as e:
        raise DataError(f"{path}: record {k} (path_id {path_id}) new_instructions is not a Python literal ({e})") from None
    # FG-R2R may segment fewer instructions than the record has (val_seen path 757 has 4
    # instructions, 3 segmented); a missing segmentation is an error only for a loaded instruction.
    if not isinstance(subs, list):
        raise DataError(f"{path}: record {k} (path_id {path_id}) new_instructions is not a list")
    chunks = rec.get("chunk_view")
    if chunks is not None and (not isinstance(chunks, list) or len(chunks) != len(subs)):
        raise DataError(f"{path}: record {k} (path_id {path_id}) chunk_view does not have one entry per "
                        f"segmented instruction ({len(subs)})")
    n_vps = len(rec["path"])
    out = []
    for e in base:
        if e.instr_index >= len(subs):
            raise DataError(f"{path}: record {k} ({e.instr_id}) has no sub-instructions in new_instructions "
                            f"(it segments {len(subs)} instructions)")
        sub = subs[e.instr_index]
        if not isinstance(sub, list) or not all(isinstance(s, list) and all(isinstance(w, str) for w in s) for s in sub):
            raise DataError(f"{path}: record {k} ({e.instr_id}) sub-instructions must be lists of token strings")
        cv = None
        if chunks is not None:
            cv = chunks[e.instr_index]
            if len(cv) != len(sub):
                raise DataError(f"{path}: record {k} ({e.instr_id}) chunk_view has {len(cv)} spans for {len(sub)} sub-instructions")
            for span in cv:
                if not (isinstance(span, list) and len(span) == 2 and 1 <= span[0] <= span[1] <= n_vps):
                    raise DataError(f"{path}: record {k} ({e.instr_id}) chunk_view span {span} is not a 1-based inclusive range into a path of {n_vps}")
            cv = tuple((int(a), int(b)) for a, b in cv)
        out.append(replace(e, sub_instructions=tuple(tuple(s) for s in sub), chunk_view=cv))
    return out


def episodes_of_records(data, path, *, fine_grained: bool = False,
                        max_instructions: int | None = DEFAULT_MAX_INSTRUCTIONS,
                        problems: list | None = None) -> list[Episode]:
    """Episodes of the parsed JSON ``data`` of an R2R (or, ``fine_grained``, FG-R2R) file ``path``.

    ``problems=None``: the first fault raises a DataError. With a list, every faulty record's DataError is
    appended to it and the record skipped, so a check can report all of them (``imaginejax data check``).
    """
    path = os.fspath(path)
    if not isinstance(data, list):
        err = DataError(f"{path}: expected a JSON list of path records")
        if problems is None:
            raise err
        problems.append(err)
        return []
    one = _fgr2r_record_episodes if fine_grained else _r2r_record_episodes
    out = []
    for k, rec in enumerate(data):
        try:
            out.extend(one(rec, path, k, max_instructions))
        except DataError as err:
            if problems is None:
                raise
            problems.append(err)
    if problems is None:
        check_unique_ids(out, path)
    else:
        seen = set()
        for e in out:
            if e.instr_id in seen:
                problems.append(DataError(f"{path}: duplicate instruction id {e.instr_id!r}"))
            seen.add(e.instr_id)
    return out


def load_r2r(path, max_instructions: int | None = DEFAULT_MAX_INSTRUCTIONS, *, tokenize: bool = False,
             max_instr_len: int | None = None) -> list[Episode]:
    """Episodes of an original R2R JSON file (``R2R_<split>.json``), in file order.

    ``tokenize`` adds ``instr_encoding`` with the bundled bert-base-uncased tokenizer (truncated to
    ``max_instr_len`` tokens when given, as DUET's ``construct_instrs``).
    """
    path = os.fspath(path)
    out = episodes_of_records(read_json(path, "R2R file"), path, max_instructions=max_instructions)
    if tokenize:
        out = encode_instructions(out, max_instr_len)
    return out


def encode_instructions(episodes: Sequence[Episode], max_instr_len: int | None = None) -> list[Episode]:
    """Add bert-base-uncased ``instr_encoding`` ([CLS] ... [SEP]) to every episode."""
    tok = load_bert_tokenizer()
    out = []
    for e in episodes:
        ids = tok.encode(e.instruction)
        if max_instr_len is not None:
            ids = ids[:max_instr_len]
        out.append(replace(e, instr_encoding=tuple(int(i) for i in ids)))
    return out


def load_fgr2r(path, max_instructions: int | None = DEFAULT_MAX_INSTRUCTIONS, *, tokenize: bool = False,
               max_instr_len: int | None = None) -> list[Episode]:
    """FG-R2R episodes: the R2R fields plus ``sub_instructions`` and (train/val) ``chunk_view``."""
    path = os.fspath(path)
    out = episodes_of_records(read_json(path, "FG-R2R file"), path, fine_grained=True,
                              max_instructions=max_instructions)
    if tokenize:
        out = encode_instructions(out, max_instr_len)
    return out


def imagine_flags_of(data, path, problems: list | None = None) -> dict[str, tuple[bool, ...]]:
    """The parsed JSON ``data`` of a flags file -> ``{instr_id: bools}``; ``problems`` as
    :func:`episodes_of_records` (a faulty entry is reported there and left out)."""
    path = os.fspath(path)
    faults = [] if problems is None else problems
    out = {}
    if not isinstance(data, dict):
        faults.append(DataError(f"{path}: expected a JSON object {{instr_id: [flags]}}"))
        data = {}
    for iid, flags in data.items():
        if not isinstance(flags, list) or not all(f in ("True", "False") for f in flags):
            faults.append(DataError(f"{path}: flags of {iid!r} must be a list of 'True' / 'False' strings"))
            if problems is None:
                break
            continue
        out[iid] = tuple(f == "True" for f in flags)
    if problems is None and faults:
        raise faults[0]
    return out


def load_imagine_flags(path) -> dict[str, tuple[bool, ...]]:
    """R2R-Imagine ``generated_flags_<split>.json``: ``{instr_id: ("True"|"False", ...)}`` -> bools."""
    path = os.fspath(path)
    return imagine_flags_of(read_json(path, "imagination flags file"), path)


def attach_imagine_flags(episodes: Iterable[Episode], flags: dict[str, tuple[bool, ...]], flags_file: str = "flags",
                         require_all: bool = True) -> list[Episode]:
    """Set ``imagine_flags``; with FG-R2R sub-instructions the flag count must equal their number."""
    out = []
    for e in episodes:
        f = flags.get(e.instr_id)
        if f is None:
            if require_all:
                raise DataError(f"{flags_file}: no imagination flags for instruction {e.instr_id!r} ({e.source})")
            out.append(e)
            continue
        if e.sub_instructions is not None and len(f) != len(e.sub_instructions):
            raise DataError(f"{flags_file}: {e.instr_id!r} has {len(f)} flags but {len(e.sub_instructions)} "
                            f"FG-R2R sub-instructions ({e.source})")
        out.append(replace(e, imagine_flags=tuple(f)))
    return out


def check_episodes_on_graphs(episodes: Iterable[Episode], graphs, check_edges: bool = True) -> None:
    """Every scan known, every path viewpoint a graph node and (optionally) every move a graph edge."""
    for e in episodes:
        g = graphs.get(e.scan)
        if g is None:
            raise DataError(f"{e.source}: record {e.instr_id}: unknown scan {e.scan!r} (no navigation graph)")
        for vp in e.path:
            if vp not in g.index:
                raise DataError(f"{e.source}: record {e.instr_id}: viewpoint {vp!r} is not in the graph of scan {e.scan}")
        if check_edges:
            for a, b in zip(e.path[:-1], e.path[1:]):
                if a != b and not g.adjacency[g.index[a], g.index[b]]:
                    raise DataError(f"{e.source}: record {e.instr_id}: move {a} -> {b} is not an edge of scan {e.scan}")
        for vp in e.goal_viewpoints or ():
            if vp not in g.index:
                raise DataError(f"{e.source}: record {e.instr_id}: goal viewpoint {vp!r} is not in the graph of scan {e.scan}")


def required_viewpoints(episodes: Iterable[Episode], graphs) -> list[tuple[str, str]]:
    """(scan, vp) pairs whose view features a run over ``episodes`` can need: every node of every
    scan the episodes use (an agent may walk anywhere in its scan)."""
    scans = dict.fromkeys(e.scan for e in episodes)
    out = []
    for s in scans:
        if s not in graphs:
            raise DataError(f"unknown scan {s!r}: no navigation graph")
        out.extend((s, vp) for vp in graphs[s].viewpoints)
    return out


def load_r2r_split(data_dir, split: str, *, fine_grained: bool = False, imagine_flags: bool = False,
                   tokenize: bool = False, max_instr_len: int | None = None,
                   max_instructions: int | None = DEFAULT_MAX_INSTRUCTIONS) -> list[Episode]:
    """Episodes of ``split`` from a data folder laid out like ``shared/data``:
    ``R2R/R2R_<split>.json``, ``FGR2R/FGR2R_<split>.json`` (``fine_grained`` or ``imagine_flags``) and
    ``R2R-Imagine/generated_flags_<split>.json`` (``imagine_flags``)."""
    d = os.fspath(data_dir)
    if fine_grained or imagine_flags:
        eps = load_fgr2r(os.path.join(d, "FGR2R", f"FGR2R_{split}.json"), max_instructions)
    else:
        eps = load_r2r(os.path.join(d, "R2R", f"R2R_{split}.json"), max_instructions)
    if imagine_flags:
        flags_file = os.path.join(d, "R2R-Imagine", f"generated_flags_{split}.json")
        eps = attach_imagine_flags(eps, load_imagine_flags(flags_file), flags_file)
    if tokenize:
        eps = encode_instructions(eps, max_instr_len)
    return eps
