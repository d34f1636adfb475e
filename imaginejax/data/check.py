"""``imaginejax data check``: one report of what is present, missing or inconsistent in a data folder.

    imaginejax data check --data-dir DATA [--task r2r|reverie] [--split SPLIT ...] [stores ...]

For each task and split it checks, and reports every fault it finds (it does not stop at the first):

* the annotation files (R2R / FG-R2R / R2R-Imagine flags, or REVERIE + BBoxes): present, parseable,
  every record well formed, the flags one per FG-R2R sub-instruction (a missing FG-R2R file, as train
  in the public data, is noted, not a problem: the flags are then checked against the noun phrases);
* a connectivity file for every scan the episodes use, every path (and goal) viewpoint a graph node and
  every move a graph edge;
* every viewpoint of every graph used in the view-feature store, each (36, >= feat_dim), all finite;
* imaginations: one row per "True" flag of each instruction (REVERIE: one per instruction), at least
  imagination_dim wide, all finite;
* noun phrases (R2R): one list of spans per sub-instruction flag, each span an inclusive [start, end]
  with start <= end inside the instruction's real tokens ([CLS] = 0 ... [SEP] = n - 1, not the
  padding after them), in order; the sub-instruction spans (instr_segmentation_indices) likewise;
* stored instruction encodings (``instr_encodings`` of DUET's annotation records, ``instr_encoding`` of
  a noun-phrase record): equal to the bundled bert-base-uncased tokenizer's, token for token;
* REVERIE: the object-feature store has the target object at every goal viewpoint, all finite.

Stores default to the official file names of ``imaginejax.data.layout``; a store given explicitly is
read as given (relative to the working directory; ``{split}`` in a name is replaced by the split). A
store is required when its check runs: a missing file is a problem. ``--skip KIND`` leaves a kind out
(e.g. ``--skip imaginations`` for a model without imagination). REVERIE imaginations and noun phrases
have no official names: they are checked only when given.

Exit status 0 when nothing is wrong, 1 when any problem was found (one ``problem:`` line each).
``predict`` and ``train`` run the same checks (``check_data(...).raise_if_problems()``) before compiling.
"""
from __future__ import annotations

import argparse
import os
import re
from dataclasses import dataclass, field, replace
from typing import Mapping

from imaginejax.data import layout
from imaginejax.data.features import NUM_VIEWS, ImaginationStore, ViewFeatureStore
from imaginejax.data.r2r import attach_imagine_flags, check_episodes_on_graphs, episodes_of_records, imagine_flags_of
from imaginejax.data.reverie import ObjectFeatureStore, load_obj2vps, reverie_episodes_of, with_goal_imagination
from imaginejax.data.segmentation import check_noun_phrase_spans, sub_instruction_masks
from imaginejax.data.tokenizer import load_bert_tokenizer
from imaginejax.env.graphs import load_scan_graph
from imaginejax.errors import ConfigError, DataError
from imaginejax.jsonio import read_json

TASKS = ("r2r", "reverie")
MODELS = ("duet", "hamt")
DEFAULT_FEAT_DIM = 768  # ViT-B/16 features, the size DUET / HAMT read
STORE_KINDS = ("view-features", "imaginations", "noun-phrases", "object-features")


@dataclass(frozen=True)
class Problem:
    """One fault: the split(s) it concerns, the file (shown relative to the data folder) and what is wrong."""

    split: str
    file: str
    what: str

    def __str__(self) -> str:
        return f"{self.split}: {self.file}: {self.what}"


@dataclass(frozen=True)
class Checked:
    """One item that was found and checked (or, ``what`` starting 'not checked', left out), with counts."""

    split: str
    file: str
    what: str

    def __str__(self) -> str:
        return f"{self.split}: {self.file}: {self.what}"


@dataclass
class DataReport:
    data_dir: str
    task: str
    splits: tuple[str, ...]
    present: list[Checked] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        n = len(self.problems)
        state = "no problems" if not n else f"{n} problem{'s' if n != 1 else ''}"
        return f"data check of {self.data_dir} (task {self.task}, splits {', '.join(self.splits) or 'none'}): {state}"

    def lines(self) -> list[str]:
        """The report: the summary, one ``checked:`` line per item, one ``problem:`` line per fault."""
        return ([self.summary()] + [f"checked: {c}" for c in self.present]
                + [f"problem: {p}" for p in self.problems])

    def raise_if_problems(self) -> None:
        """DataError listing every problem (first line: the summary), so a run stops before compiling."""
        if self.problems:
            raise DataError("\n".join([self.summary()] + [str(p) for p in self.problems]))


class _Checker:
    def __init__(self, data_dir, task, model, feat_dim, imagination_dim, reverie_version, bbox_file):
        self.d = os.fspath(data_dir)
        self.task, self.model = task, model
        self.feat_dim, self.imagination_dim = feat_dim, imagination_dim
        self.reverie_version, self.bbox_file = reverie_version, bbox_file
        self.present: list[Checked] = []
        self.problems: list[Problem] = []
        self._tok = None
        self._enc_cache: dict[str, list[int]] = {}

    # -- reporting -----------------------------------------------------------------------------
    def show(self, path) -> str:
        """``path`` relative to the data folder when inside it, else as given."""
        path = os.fspath(path)
        rel = os.path.relpath(os.path.abspath(path), os.path.abspath(self.d))
        return path if rel == os.pardir or rel.startswith(os.pardir + os.sep) else rel

    def problem(self, split, path, what) -> None:
        self.problems.append(Problem(split, self.show(path), what))

    def error(self, split, path, err: Exception) -> None:
        """A loader's DataError as a problem: its leading file name dropped, other full paths shortened."""
        msg, path = str(err), os.fspath(path)
        if msg.startswith(path + ": "):
            msg = msg[len(path) + 2:]
        # other files the message names (an episode's source) relative to the data folder, as the report
        msg = re.sub(r"(?<![^\s('\"])" + re.escape(os.path.join(self.d, "")), "", msg)
        self.problem(split, path, msg)

    def checked(self, split, path, what) -> None:
        self.present.append(Checked(split, self.show(path), what))

    def read(self, split, path, what):
        """Parsed JSON, or None with a problem when missing / malformed."""
        try:
            return read_json(path, what)
        except DataError as err:
            self.error(split, path, f"not found ({what})" if not os.path.isfile(path) else err)
            return None

    def encode(self, text: str) -> list[int]:
        if self._tok is None:
            self._tok = load_bert_tokenizer()
        ids = self._enc_cache.get(text)
        if ids is None:
            ids = self._enc_cache[text] = self._tok.encode(text)
        return ids

    # -- annotation files ----------------------------------------------------------------------
    def episodes(self, split, path, loader, what):
        """Episodes of an annotation file, every faulty record reported (None when unreadable)."""
        data = self.read(split, path, what)
        if data is None:
            return None, None
        faults: list = []
        eps = loader(data, path, faults)
        for err in faults:
            self.error(split, path, err)
        return data, eps

    def encodings(self, split, path, data, id_field: str) -> None:
        """Stored instruction encodings equal the tokenizer's (DUET's ``instr_encodings`` per record)."""
        if not isinstance(data, list):
            return
        n = 0
        for k, rec in enumerate(data):
            if not isinstance(rec, dict) or not isinstance(rec.get("instructions"), list):
                continue  # reported by the loader
            stored = rec.get("instr_encodings")
            if stored is None:
                continue
            if not isinstance(stored, list):
                self.problem(split, path, f"record {k} ({rec.get(id_field, '?')}): instr_encodings is not a list")
                continue
            for j, (instr, enc) in enumerate(zip(rec["instructions"], stored)):
                if isinstance(instr, str):
                    n += 1
                    self._compare_encoding(split, path, f"record {k} ({rec.get(id_field, '?')}_{j})", instr, enc)
            if len(stored) != len(rec["instructions"]):
                self.problem(split, path, f"record {k} ({rec.get(id_field, '?')}): {len(stored)} instr_encodings "
                                          f"for {len(rec['instructions'])} instructions")
        if n:
            self.checked(split, path, f"{n} stored instruction encodings compared with the tokenizer's")

    def _compare_encoding(self, split, path, where, text, enc) -> None:
        want = self.encode(text)
        if not isinstance(enc, list) or list(enc) != want:
            got = enc if isinstance(enc, list) else []
            i = next((i for i, (a, b) in enumerate(zip(got, want)) if a != b), min(len(got), len(want)))
            self.problem(split, path, f"{where}: instr_encoding differs from the bert-base-uncased tokenizer's "
                                      f"at token {i} ({len(got)} stored tokens, the tokenizer gives {len(want)})")

    # -- graphs --------------------------------------------------------------------------------
    def graphs(self, episodes_by_split: Mapping[str, list]) -> dict:
        users: dict[str, list[str]] = {}
        for split, eps in episodes_by_split.items():
            for s in dict.fromkeys(e.scan for e in eps):
                users.setdefault(s, []).append(split)
        conn = layout.connectivity(self.d)
        graphs = {}
        for scan, splits in users.items():
            path = layout.connectivity(self.d, scan)
            try:
                graphs[scan] = load_scan_graph(conn, scan)
            except DataError as err:
                self.error(",".join(splits), path, "not found (no navigation graph for the scan "
                                                   f"{scan!r} the episodes use)" if not os.path.isfile(path) else err)
        if graphs:
            n = sum(len(g) for g in graphs.values())
            self.checked(",".join(episodes_by_split), conn, f"{len(graphs)} of {len(users)} scans loaded "
                                                            f"({n} viewpoints)")
        self._scan_users = users
        return graphs

    def on_graphs(self, split, eps, graphs) -> None:
        n = 0
        for e in eps:
            if e.scan not in graphs:
                continue  # its missing connectivity is reported once
            n += 1
            try:
                check_episodes_on_graphs([e], graphs)
            except DataError as err:
                self.error(split, e.source, err)
        if eps:
            self.checked(split, eps[0].source, f"{n} episodes on their navigation graphs")

    # -- view features -------------------------------------------------------------------------
    def view_store(self, path, graphs) -> None:
        def label(scans):
            return ",".join(dict.fromkeys(s for sc in scans for s in self._scan_users[sc]))

        if not os.path.isfile(path):
            self.problem(label(graphs), path, f"not found (view features of the {self.model} model)")
            return
        try:
            store = ViewFeatureStore(path, self.feat_dim)
        except DataError as err:
            self.error(label(graphs), path, err)
            return
        with store:
            good, bad_shape = [], {}
            for scan, g in graphs.items():
                keys = [f"{scan}_{vp}" for vp in g.viewpoints]
                missing = [k for k in keys if k not in store]
                if missing and len(missing) == len(keys):
                    self.problem(label([scan]), path, f"no view features for any of the {len(keys)} viewpoints "
                                                      f"of scan {scan}")
                elif missing:
                    self.problem(label([scan]), path, f"no view features for {len(missing)} of the {len(keys)} "
                                                      f"viewpoints of scan {scan}: {', '.join(missing)}")
                for k in keys:
                    if k in store:
                        shape = store.shape(k)
                        if len(shape) != 2 or shape[0] != NUM_VIEWS or shape[1] < self.feat_dim:
                            bad_shape.setdefault(shape, []).append(k)
                        else:
                            good.append(k)
            n_keys = len(good) + sum(len(v) for v in bad_shape.values())
            for shape, keys in bad_shape.items():
                which = (f"all {len(keys)} keys read have" if len(keys) == n_keys
                         else f"{len(keys)} key(s) have")
                self.problem(label([k.split('_', 1)[0] for k in keys]), path,
                             f"{which} shape {shape}, expected ({NUM_VIEWS}, >= feat_dim {self.feat_dim})"
                             + ("" if len(keys) == n_keys else f": {', '.join(keys)}"))
            n_bad = self._nonfinite(store, good, self.feat_dim, lambda k: label([k.split("_", 1)[0]]), path)
            self.checked(label(graphs), path, f"{n_keys} viewpoints of {len(graphs)} scans read, "
                                              f"{len(good) - n_bad} of shape ({NUM_VIEWS}, >= {self.feat_dim}) "
                                              "and finite")

    def _nonfinite(self, store, keys, columns, split_of, path) -> int:
        """Report every key holding NaN / inf in the columns a model reads; one dataset in memory at a time."""
        n_bad = 0
        for k in keys:
            n = store.count_nonfinite(k, columns)
            if n:
                n_bad += 1
                self.problem(split_of(k), path, f"key {k!r} has {n} non-finite value(s) (NaN / inf)")
        return n_bad

    # -- imaginations --------------------------------------------------------------------------
    def imaginations(self, split, path, eps) -> None:
        eps = [e for e in eps if e.imagine_flags is not None]  # the others' missing flags are reported
        if not os.path.isfile(path):
            self.problem(split, path, "not found (imagination features)")
            return
        try:
            store = ImaginationStore(path, self.imagination_dim)
        except DataError as err:
            self.error(split, path, err)
            return
        with store:
            read = [e.instr_id for e in eps if e.instr_id in store and e.num_imaginations
                    and len(store.shape(e.instr_id)) == 2]
            narrow = [k for k in read if store.shape(k)[1] < self.imagination_dim]
            narrow_set = set(narrow)
            if narrow:
                # a store of the wrong width: one line, not one per instruction
                widths = sorted({store.shape(k)[1] for k in narrow})
                self.problem(split, path, f"{'all ' if len(narrow) == len(read) else ''}{len(narrow)} of {len(read)} "
                                          f"keys read are {'/'.join(map(str, widths))} wide, narrower than "
                                          f"imagination_dim {self.imagination_dim}"
                             + ("" if len(narrow) == len(read) else f": {', '.join(narrow)}"))
            only_narrow = {e.instr_id for e in eps if e.instr_id in narrow_set
                           and store.shape(e.instr_id)[0] == e.num_imaginations}
            for err in store.problems([e for e in eps if e.instr_id not in only_narrow]):
                self.error(split, path, err)
            wide = [k for k in read if k not in narrow_set]
            n_bad = self._nonfinite(store, wide, self.imagination_dim, lambda k: split, path)
            rows = sum(e.num_imaginations for e in eps)
            self.checked(split, path, f"{len(read)} instructions with imaginations ({rows} 'True' flags), "
                                      f"{len(wide) - n_bad} of them >= {self.imagination_dim} wide and finite")

    # -- noun phrases --------------------------------------------------------------------------
    def noun_phrases(self, split, path, eps) -> None:
        data = self.read(split, path, "noun-phrase segmentation file")
        if data is None:
            return
        if not isinstance(data, list):
            self.problem(split, path, "expected a JSON list of segmentation records")
            return
        records: dict[str, tuple[int, dict]] = {}
        for k, rec in enumerate(data):
            if not isinstance(rec, dict) or "instruction_id" not in rec or "noun_phrase_indices" not in rec:
                self.problem(split, path, f"record {k} needs 'instruction_id' and 'noun_phrase_indices'")
                continue
            iid = str(rec["instruction_id"])
            try:
                check_noun_phrase_spans(rec["noun_phrase_indices"], f"record {k} ({iid})")
            except DataError as err:
                self.problem(split, path, str(err))
                continue
            if iid in records:
                self.problem(split, path, f"duplicate instruction_id {iid!r} (records {records[iid][0]} and {k})")
                continue
            records[iid] = (k, rec)
        n_spans = n_encodings = 0
        for e in eps:
            flags = e.imagine_flags
            if flags is None:
                continue  # its missing flags are reported
            got = records.get(e.instr_id)
            if got is None:
                if any(flags):
                    self.problem(split, path, f"no record for instruction {e.instr_id!r} "
                                              f"({sum(flags)} 'True' flags need noun phrases)")
                continue
            k, rec = got
            where = f"record {k} ({e.instr_id})"
            tokens = self.encode(e.instruction)
            n = len(tokens)
            nps = rec["noun_phrase_indices"]
            if len(nps) != len(flags):
                self.problem(split, path, f"{where}: {len(nps)} noun-phrase lists for {len(flags)} "
                                          "sub-instruction flags")
            for j, spans in enumerate(nps):
                prev = None
                for s in spans:
                    n_spans += 1
                    what = _span_fault(s, n)
                    if what is None and prev is not None and s[0] < prev[0]:
                        what = f"comes after {list(prev)} (spans out of order)"
                    if what:
                        self.problem(split, path, f"{where}: sub-instruction {j}: noun-phrase span {list(s)} {what}")
                    prev = s
            if "instr_segmentation_indices" in rec:
                e_tok = _with_encoding(e, tokens)
                try:
                    sub_instruction_masks([e_tok], {e.instr_id: rec["instr_segmentation_indices"]}, n,
                                          max(len(rec["instr_segmentation_indices"]), 1)
                                          if isinstance(rec["instr_segmentation_indices"], list) else 1)
                except (DataError, TypeError, ValueError) as err:
                    msg = str(err)
                    msg = msg.split(f"record {e.instr_id}: ", 1)[-1]
                    self.problem(split, path, f"{where}: instr_segmentation_indices: {msg}")
            if "instr_encoding" in rec:
                n_encodings += 1
                self._compare_encoding(split, path, where, e.instruction, rec["instr_encoding"])
        self.checked(split, path, f"{len(records)} records, {n_spans} noun-phrase spans checked against "
                                  f"{sum(e.imagine_flags is not None for e in eps)} instructions' tokens"
                     + (f", {n_encodings} instr_encodings" if n_encodings else ""))

    # -- REVERIE object features ---------------------------------------------------------------
    def object_store(self, path, episodes_by_split, graphs) -> None:
        all_splits = ",".join(episodes_by_split)
        if not os.path.isfile(path):
            self.problem(all_splits, path, "not found (REVERIE object features)")
            return
        try:
            store = ObjectFeatureStore(path, self.feat_dim)
        except DataError as err:
            self.error(all_splits, path, err)
            return
        with store:
            n_targets = 0
            for split, eps in episodes_by_split.items():
                eps = [e for e in eps if e.scan in graphs]
                n_targets += sum(len(e.goal_viewpoints or ()) for e in eps if e.obj_id is not None)
                for err in store.target_problems(eps):
                    self.error(split, path, err)
            keys = [k for k in store.keys() if k.split("_", 1)[0] in graphs]
            wide = [k for k in keys if len(store.shape(k)) == 2 and store.shape(k)[1] >= self.feat_dim]
            wide_set = set(wide)
            narrow = [k for k in keys if k not in wide_set]
            if narrow:
                self.problem(all_splits, path, f"{'all ' if len(narrow) == len(keys) else ''}{len(narrow)} of "
                                               f"{len(keys)} keys are not (n_objects, >= feat_dim {self.feat_dim})"
                             + ("" if len(narrow) == len(keys) else f": {', '.join(narrow)}"))
            n_bad = self._nonfinite(store, wide, self.feat_dim, lambda k: all_splits, path)
            self.checked(all_splits, path, f"{n_targets} goal viewpoints checked for their target object; {len(keys)} "
                                           f"viewpoint keys of the scans used, {len(wide) - n_bad} finite")


def _span_fault(s, n_tokens: int) -> str | None:
    """Why an inclusive [start, end] token span is not inside an instruction of ``n_tokens`` tokens."""
    a, b = int(s[0]), int(s[1])
    if a > b:
        return "is reversed (start > end)"
    if a < 0:
        return f"is out of range (tokens are 0 .. {n_tokens - 1}, [CLS] = 0)"
    if b >= n_tokens:
        return (f"points past the instruction's {n_tokens} real tokens ([CLS] = 0 ... [SEP] = {n_tokens - 1}), "
                "into padding")
    return None


def _with_encoding(e, tokens):
    return replace(e, instr_encoding=tuple(tokens))


def _store_path(spec, split: str | None, default):
    """A store's path for ``split``: None -> the official default, False -> skipped (None returned),
    a {split: path} mapping, or a path (``{split}`` replaced)."""
    if spec is False:
        return None
    if spec is None:
        return default
    if isinstance(spec, Mapping):
        spec = spec.get(split)
        if spec is None:
            return None
    spec = os.fspath(spec)
    return spec.format(split=split) if split is not None and "{split}" in spec else spec


def _discover_splits(d: str, task: str, version: str) -> list[str]:
    if task == "reverie":
        return [s for s in layout.SPLITS if os.path.isfile(layout.reverie_annotations(d, s, version))]
    return [s for s in layout.SPLITS
            if any(os.path.isfile(f(d, s)) for f in (layout.r2r_annotations, layout.fgr2r_annotations,
                                                    layout.imagine_flags))]


def check_data(data_dir, *, task: str = "r2r", splits=None, model: str = "duet", view_features=None,
               imaginations=None, noun_phrases=None, object_features=None, feat_dim: int | None = None,
               imagination_dim: int | None = None, reverie_version: str = "v1", bbox_file=None) -> DataReport:
    """Check a data folder for ``task`` and report every problem (see the module docstring).

    splits: the splits to check (default: every split of ``layout.SPLITS`` with an annotation file).
    view_features / object_features: a path, None (the official file of ``model`` / REVERIE) or False (skip).
    imaginations / noun_phrases: a path (``{split}`` replaced), a ``{split: path}`` mapping (a split it
      lacks is skipped), None (the official R2R name; REVERIE: skipped, there is none) or False (skip).
    feat_dim: the view (and object) feature size the model reads (default 768); imagination_dim: the
      imagination size (default feat_dim). bbox_file: REVERIE's BBoxes file (default REVERIE/BBoxes.json).

    Raises DataError only when ``data_dir`` is not a folder, ConfigError for a bad setting; every fault in
    the data is a :class:`Problem` of the report.
    """
    if task not in TASKS:
        raise ConfigError(f"data check: task must be one of {TASKS}, got {task!r}")
    if model not in MODELS:
        raise ConfigError(f"data check: model must be one of {MODELS}, got {model!r}")
    if reverie_version not in ("v1", "v2"):
        raise ConfigError(f"data check: REVERIE version must be 'v1' or 'v2', got {reverie_version!r}")
    feat_dim = DEFAULT_FEAT_DIM if feat_dim is None else int(feat_dim)
    imagination_dim = feat_dim if imagination_dim is None else int(imagination_dim)
    if feat_dim <= 0 or imagination_dim <= 0:
        raise ConfigError(f"data check: feat_dim ({feat_dim}) and imagination_dim ({imagination_dim}) must be positive")
    d = os.fspath(data_dir)
    if not os.path.isdir(d):
        raise DataError(f"data folder not found: {d}")
    splits = list(dict.fromkeys(splits)) if splits else _discover_splits(d, task, reverie_version)
    c = _Checker(d, task, model, feat_dim, imagination_dim, reverie_version, bbox_file)
    report = DataReport(d, task, tuple(splits), c.present, c.problems)
    if not splits:
        c.problem("-", d, f"no annotation file of any split {layout.SPLITS} for task {task}")
        return report
    if task == "reverie":
        _check_reverie(c, splits, view_features, imaginations, noun_phrases, object_features)
    else:
        _check_r2r(c, splits, view_features, imaginations, noun_phrases)
    return report


def _check_r2r(c: _Checker, splits, view_features, imaginations, noun_phrases) -> None:
    d = c.d
    episodes = {}
    for split in splits:
        r2r_path = layout.r2r_annotations(d, split)
        data, eps = c.episodes(split, r2r_path, lambda x, p, f: episodes_of_records(x, p, problems=f), "R2R file")
        if eps is not None:
            c.checked(split, r2r_path, f"{len(data)} paths, {len(eps)} instructions, "
                                       f"{len({e.scan for e in eps})} scans")
            c.encodings(split, r2r_path, data, "path_id")
        # the imagination inputs are per FG-R2R sub-instruction: FG-R2R and the flags are needed for them
        if _store_path(imaginations, split, "") is None and _store_path(noun_phrases, split, "") is None:
            episodes[split] = eps or []
            continue
        fg_path = layout.fgr2r_annotations(d, split)
        fg_data = fg = None
        if not os.path.isfile(fg_path):
            # FG-R2R train is not public: the flags are then checked against the noun-phrase lists only
            c.checked(split, fg_path, "not found: flags not checked against FG-R2R sub-instructions")
        else:
            fg_data, fg = c.episodes(split, fg_path, lambda x, p, f: episodes_of_records(x, p, fine_grained=True,
                                                                                          problems=f),
                                     "FG-R2R file")
        if fg is not None:
            c.checked(split, fg_path, f"{len(fg)} instructions, "
                                      f"{sum(len(e.sub_instructions) for e in fg)} sub-instructions")
            c.encodings(split, fg_path, fg_data, "path_id")
            if eps is not None:
                lacking = sorted({e.instr_id for e in eps} - {e.instr_id for e in fg})
                if lacking:
                    c.problem(split, fg_path, f"lacks {len(lacking)} instruction(s) of {c.show(r2r_path)}: "
                                              f"{', '.join(lacking)}")
            eps = fg
        flags_path = layout.imagine_flags(d, split)
        raw = c.read(split, flags_path, "imagination flags file")
        if raw is not None and eps is not None:
            faults: list = []
            flags = imagine_flags_of(raw, flags_path, faults)
            for err in faults:
                c.error(split, flags_path, err)
            attached = []
            for e in eps:
                try:
                    attached.extend(attach_imagine_flags([e], flags, flags_path))
                except DataError as err:
                    c.error(split, flags_path, err)
                    attached.append(e)
            eps = attached
            with_flags = [e for e in eps if e.imagine_flags is not None]
            c.checked(split, flags_path, f"{len(with_flags)} of {len(eps)} instructions flagged, "
                                         f"{sum(e.num_imaginations for e in with_flags)} 'True'")
        episodes[split] = eps or []
    graphs = c.graphs(episodes)
    for split in splits:
        c.on_graphs(split, episodes[split], graphs)
    _view_check(c, view_features, graphs)
    for split in splits:
        # without FG-R2R (not public for train) the flags still give the rows and noun-phrase lists expected
        eps = [e for e in episodes[split] if e.imagine_flags is not None]
        if not eps:
            continue
        path = _store_path(imaginations, split, layout.imaginations(d, split))
        if path is not None:
            c.imaginations(split, path, eps)
        else:
            c.checked(split, "imaginations", "not checked (skipped)")
        path = _store_path(noun_phrases, split, layout.noun_phrases(d, split))
        if path is not None:
            c.noun_phrases(split, path, eps)
        else:
            c.checked(split, "noun phrases", "not checked (skipped)")


def _view_check(c: _Checker, view_features, graphs) -> None:
    path = _store_path(view_features, None, layout.view_features(c.d, c.model))
    if path is None:
        c.checked("-", "view features", "not checked (skipped)")
    elif graphs:
        c.view_store(path, graphs)


def _check_reverie(c: _Checker, splits, view_features, imaginations, noun_phrases, object_features) -> None:
    d = c.d
    all_splits = ",".join(splits)
    bbox = os.fspath(c.bbox_file) if c.bbox_file is not None else os.path.join(d, layout.REVERIE_BBOXES)
    obj2vps = None
    if not os.path.isfile(bbox):
        c.problem(all_splits, bbox, "not found (REVERIE object boxes: the goal viewpoints)")
    else:
        try:
            obj2vps = load_obj2vps(bbox)
            c.checked(all_splits, bbox, f"{len(obj2vps)} objects visible from at least one viewpoint")
        except DataError as err:
            c.error(all_splits, bbox, err)
    episodes = {}
    for split in splits:
        path = layout.reverie_annotations(d, split, c.reverie_version)
        data, eps = c.episodes(split, path, lambda x, p, f: reverie_episodes_of(x, p, obj2vps, problems=f),
                               "REVERIE file")
        if eps is not None:
            c.checked(split, path, f"{len(data)} records, {len(eps)} instructions, {len({e.scan for e in eps})} scans")
            c.encodings(split, path, data, "id")
        episodes[split] = with_goal_imagination(eps or [])
    graphs = c.graphs(episodes)
    for split in splits:
        c.on_graphs(split, episodes[split], graphs)
    _view_check(c, view_features, graphs)
    for split in splits:
        # REVERIE-Imagine files have no official names: checked only when given
        path = _store_path(imaginations or False, split, None)
        if path is not None:
            c.imaginations(split, path, episodes[split])
        path = _store_path(noun_phrases or False, split, None)
        if path is not None:
            c.noun_phrases(split, path, [e for e in episodes[split]])
    path = _store_path(object_features, None, layout.object_features(d))
    if path is None:
        c.checked(all_splits, "object features", "not checked (skipped)")
    elif graphs:
        c.object_store(path, episodes, graphs)


# ------------------------------------------------------------------------------------------------
# Command line
# ------------------------------------------------------------------------------------------------
class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The module docstring as written; every option's default in its help (when it has one to show)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if action.default not in (None, argparse.SUPPRESS, []) and "%(default)" not in text and action.option_strings:
            text += " (default: %(default)s)"
        return text


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = _HelpFormatter
    p.add_argument("--data-dir", required=True,
                   help="data folder laid out like the released data (e.g. ../shared/data)")
    p.add_argument("--task", choices=TASKS, default="r2r", help="which task's files to check")
    p.add_argument("--model", choices=MODELS, default="duet",
                   help="whose official view-feature store to check (when --view-features is not given)")
    p.add_argument("--split", action="append", dest="splits", metavar="SPLIT",
                   help="a split to check (repeatable; default: every split with an annotation file)")
    p.add_argument("--view-features", default=None,
                   help="view-feature HDF5 (default: the official store of --model under DATA/features)")
    p.add_argument("--imaginations", default=None,
                   help="imagination HDF5, a file or a pattern with {split} (default R2R: the official "
                        "DATA/features/vit-off-the-shelf-imagination-features-v2 files; REVERIE: not checked)")
    p.add_argument("--noun-phrases", default=None,
                   help="noun-phrase segmentation JSON, a file or a pattern with {split} (default R2R: the "
                        "official DATA/FGR2R_nounphrase_segmentations files; REVERIE: not checked)")
    p.add_argument("--object-features", default=None,
                   help="REVERIE object-feature HDF5 (default: the official file under DATA/features)")
    p.add_argument("--bbox-file", default=None, help="REVERIE BBoxes JSON (default: DATA/REVERIE/BBoxes.json)")
    p.add_argument("--feat-dim", type=int, default=DEFAULT_FEAT_DIM,
                   help="view / object feature size the model reads (the stores must be at least this wide)")
    p.add_argument("--imagination-dim", type=int, default=None,
                   help="imagination feature size (default: --feat-dim)")
    p.add_argument("--reverie-version", choices=("v1", "v2"), default="v1", help="REVERIE annotation version")
    p.add_argument("--skip", action="append", choices=STORE_KINDS, default=[], metavar="KIND",
                   help=f"leave a store out of the check (repeatable; one of {', '.join(STORE_KINDS)})")


def run(args) -> int:
    skip = set(args.skip or ())

    def spec(kind, value):
        return False if kind in skip else value

    report = check_data(
        args.data_dir, task=args.task, splits=args.splits, model=args.model,
        view_features=spec("view-features", args.view_features),
        imaginations=spec("imaginations", args.imaginations),
        noun_phrases=spec("noun-phrases", args.noun_phrases),
        object_features=spec("object-features", args.object_features),
        feat_dim=args.feat_dim, imagination_dim=args.imagination_dim,
        reverie_version=args.reverie_version, bbox_file=args.bbox_file)
    for line in report.lines():
        print(line)
    return 0 if report.ok else 1
