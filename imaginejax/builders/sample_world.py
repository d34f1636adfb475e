"""Builder of the bundled sample world: a few real Matterport3D scans with real R2R / FG-R2R / R2R-Imagine data and
synthetic view / imagination features that carry real landmark signal.

What is real (copied from ``shared/data``, see the artefact's README.md for licences):
the navigation graphs (connectivity JSONs), the R2R episodes, the FG-R2R sub-instructions
(``new_instructions``, ``chunk_view``), the paper's R2R-Imagine flags, and the Matterport object names,
view indices and 2-D boxes of REVERIE's ``BBoxes.json``, and the REVERIE records of the sample's scans
(v2 train, v1 val_seen / val_unseen: ``REVERIE_VERSIONS``; v1 train is not public).

What is synthetic (this module): the features.

* **Word vectors.** ``word_vector(word, dim, seed)``: the SHA-256 of ``"{seed}:{word}"`` seeds a NumPy
  PCG64 generator, which draws ``dim`` standard normals; the vector is scaled to unit length. Words are
  folded first (``fold_word``: lower case, a plain English plural ``s`` / ``es`` / ``ies`` removed), so
  "stairs" and FG-R2R's lemmatised "stair" are the same word.
* **View features** ``"{scan}_{vp}"`` -> (36, D): for view ``ix``, the sum over the objects whose
  ``visible_pos`` contains ``ix`` of ``area ** area_power * name_vector(name)``, where ``area`` is the
  object's box area in that view as a fraction of the 640x480 image (``area_power`` 0.5 by default, so
  small objects still count) and ``name_vector`` is the unit-length sum of the
  word vectors of the name's words (``"dining#chair"`` -> dining + chair); plus Gaussian noise
  (``view_noise`` per dimension) from a generator seeded by the key. A view with no object is noise only.
* **Imagination features** ``"{path_id}_{j}"`` -> (n_true, D), one row per "True" flag in
  sub-instruction order (a stand-in for the ViT feature of an SDXL image of the sub-instruction). The
  words are the content words of the sub-instruction's noun phrases (the spans of
  :class:`imaginejax.imagine.landmarks.LandmarkFilter`, determiners and the filter's excluded words
  removed); when the filter finds no noun phrase in a sub-instruction the paper flagged "True", the
  content words of the FG-R2R sub-instruction are used. Each word contributes
  ``lexicon_word_weight * v(word)`` plus its *visual lexicon* entry ``sum_o weight(word, o) * v(o)``:
  the object words that the word's sub-instructions see at their ``chunk_view`` viewpoints beyond the
  base rate, learned from the FG-R2R val records of the scans that are NOT in the sample world
  (``build_lexicon``; it plays the part of SDXL's prior: "bedroom" -> bed, nightstand, pillow...).
  The sum is scaled to unit length times ``imagination_scale``, plus noise (``imagination_noise`` per
  dimension, seeded by the instr_id and the sub-instruction index). A "True" sub-instruction with no
  word at all gets a noise-only row (counted in the manifest).
* **REVERIE object features** ``"{scan}_{vp}"`` -> (n_obj, D) in DUET's object-feature layout (attributes
  ``obj_ids``, ``directions``, ``sizes``; :func:`object_features_for`): per visible object, its unit name
  vector + noise (``object_noise``), the direction and size of its largest box.
* **REVERIE goal imaginations** ``"{path_id}_{objId}_{j}"`` -> (1, D), one per instruction
  (:func:`compute_reverie_imaginations`): the R2R imagination formula over the content words of the whole
  instruction's noun phrases (the target's Matterport name when there are none).

The builder is deterministic (same inputs, same options -> identical files):

    python -m imaginejax.builders.sample_world --data-dir ../shared/data --out imaginejax/data/assets/sample_world

It runs in four stages: ``select`` copies the chosen scans' source data into the artefact (so the
artefact is self-contained), ``lexicon`` learns the visual lexicon from the other scans, ``annotate``
computes the noun-phrase spans (spaCy), ``features`` writes the HDF5 stores from the artefact's own files. ``--stage features`` alone rebuilds the stores of an existing
artefact without ``shared/data`` (what the tests do).

Load it with ``imaginejax.data.sample_world.load_sample_world`` (the loader, apart from this builder: the
builder is what needs the imagination pipeline's landmark filter and segmenter and the evaluator).
"""
from __future__ import annotations

import argparse
import ast
import hashlib
import re
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from imaginejax.atomic import atomic_copy, atomic_write_bytes, atomic_write_json
from imaginejax.data.features import write_h5_atomic
from imaginejax.data.r2r import load_fgr2r, load_imagine_flags
from imaginejax.data.reverie import load_obj2vps, load_reverie, write_object_features_atomic
from imaginejax.data.sample_world import (
    DEFAULT_OUT, REVERIE_VERSIONS, SPLITS, BuildConfig, SampleWorld, artefact_sizes,
    check_hashes, file_hashes, load_sample_world, reverie_file)
from imaginejax.data.tokenizer import load_bert_tokenizer
from imaginejax.env.graphs import list_scans, load_scan_graph
from imaginejax.errors import ConfigError, DataError
from imaginejax.imagine.landmarks import NOUN_PHRASE_EXCLUDED, LandmarkFilter, agreement
from imaginejax.imagine.segment import SubInstructions, segment_fgr2r_file
from imaginejax.jsonio import read_json

NUM_VIEWS = 36
IMAGE_WIDTH, IMAGE_HEIGHT = 640, 480  # MatterSim camera; REVERIE boxes are in these pixels

STOP_WORDS = frozenset(
    "the a an this that these those your you its his her their my our of and to in on at into onto with "
    "by for from up down over under through across toward towards some any each every all another other "
    "which what past near around behind beside between along outside inside until before after then "
    "just once again also very".split())



# Motion verbs (FG-R2R lemmas) that name no landmark; the sample world's own list, so that edits to the
# segmenter's word lists do not silently change the bundled features.
MOTION_WORDS = frozenset(
    "walk go turn take exit enter stop wait continue head move proceed climb descend pass make veer follow "
    "cross keep stand leave travel step bear hang face pause get come reach arrive approach".split())


# ------------------------------------------------------------------------------------------------
# Deterministic word vectors
# ------------------------------------------------------------------------------------------------
def _seeded_rng(seed: int, *parts: str) -> np.random.Generator:
    digest = hashlib.sha256(":".join([str(seed), *parts]).encode("utf-8")).digest()
    return np.random.Generator(np.random.PCG64(int.from_bytes(digest[:16], "little")))


def fold_word(word: str) -> str:
    """Lower case and a plain plural folded: "stairs" -> "stair", "couches" -> "couch",
    "shelves" -> "shelf", "libraries" -> "library"; "glass", "bus", "is" unchanged."""
    w = word.lower()
    if len(w) > 4 and w.endswith("ies"):
        return w[:-3] + "y"
    if len(w) > 4 and w.endswith("ves"):
        return w[:-3] + "f"
    if len(w) > 4 and w.endswith(("ches", "shes", "xes", "sses")):
        return w[:-2]
    if len(w) > 3 and w.endswith("s") and not w.endswith(("ss", "us", "is")):
        return w[:-1]
    return w


def word_vector(word: str, dim: int = 64, seed: int = 0) -> np.ndarray:
    """Unit-length float64 vector of ``dim`` seeded by SHA-256 of ``"{seed}:word:{fold_word(word)}"``."""
    if dim <= 0:
        raise ConfigError(f"dim must be positive, got {dim}")
    w = fold_word(word)
    if not w:
        raise DataError("word_vector: empty word")
    v = _seeded_rng(seed, "word", w).standard_normal(dim)
    return v / np.linalg.norm(v)


_WORD_RE = re.compile(r"[a-z]+")


def name_words(name: str) -> list[str]:
    """Words of a Matterport object name (``"dining#chair"``, ``"wall#\\other#room"``)."""
    return _WORD_RE.findall(name.lower())


def phrase_vector(words: Sequence[str], dim: int, seed: int) -> np.ndarray | None:
    """Unit-length sum of the words' vectors; None for no words."""
    if not words:
        return None
    v = np.sum([word_vector(w, dim, seed) for w in words], axis=0)
    n = np.linalg.norm(v)
    return v / n if n > 0 else None


# ------------------------------------------------------------------------------------------------
# Synthetic features
# ------------------------------------------------------------------------------------------------
def view_features_for(key: str, objects: Mapping, config: BuildConfig, *, where: str = "") -> np.ndarray:
    """(36, D) float32 view features of one viewpoint from its REVERIE objects (BBoxes.json value)."""
    feats = np.zeros((NUM_VIEWS, config.dim), np.float64)
    if not isinstance(objects, Mapping):
        raise DataError(f"{where}: objects of {key!r} must be an object {{objId: {{name, visible_pos, bbox2d}}}}")
    for obj_id in sorted(objects, key=str):
        o = objects[obj_id]
        try:
            name, views, boxes = o["name"], o["visible_pos"], o["bbox2d"]
        except (KeyError, TypeError):
            raise DataError(f"{where}: {key!r} object {obj_id} lacks name / visible_pos / bbox2d") from None
        if not isinstance(name, str) or not isinstance(views, list) or not isinstance(boxes, list) or len(views) != len(boxes):
            raise DataError(f"{where}: {key!r} object {obj_id}: name must be a string and visible_pos / bbox2d "
                            f"lists of equal length ({len(views) if isinstance(views, list) else '?'} vs "
                            f"{len(boxes) if isinstance(boxes, list) else '?'})")
        vec = phrase_vector(name_words(name), config.dim, config.seed)
        if vec is None:
            continue  # a name with no letters carries no word; nothing to add
        for ix, box in zip(views, boxes):
            if not isinstance(ix, int) or not 0 <= ix < NUM_VIEWS:
                raise DataError(f"{where}: {key!r} object {obj_id}: view index {ix!r} not in 0..35")
            if not (isinstance(box, list) and len(box) == 4):
                raise DataError(f"{where}: {key!r} object {obj_id}: bbox2d entry {box!r} is not [x, y, w, h]")
            area = max(float(box[2]), 0.0) * max(float(box[3]), 0.0) / (IMAGE_WIDTH * IMAGE_HEIGHT)
            feats[ix] += area ** config.area_power * vec
    feats += config.view_noise * _seeded_rng(config.seed, "view", key).standard_normal((NUM_VIEWS, config.dim))
    return feats.astype(np.float32)


def noun_phrase_words(tokens: Sequence[str], spans: Sequence[Sequence[int]], excluded: Iterable[str]) -> list[str]:
    """Content words of inclusive BERT-token ``spans`` (word pieces merged; stop / excluded words dropped)."""
    excluded = frozenset(excluded)
    out = []
    for s, e in spans:
        words: list[str] = []
        for t in tokens[s:e + 1]:
            if t in ("[CLS]", "[SEP]"):
                continue
            if t.startswith("##") and words:
                words[-1] += t[2:]
            else:
                words.append(t[2:] if t.startswith("##") else t)
        for w in words:
            if w.isalpha() and w not in STOP_WORDS and w not in excluded and fold_word(w) not in excluded:
                out.append(w)
    return out


def content_words(words: Sequence[str], excluded: Iterable[str], verbs: Iterable[str]) -> list[str]:
    excluded, verbs = frozenset(excluded), frozenset(verbs)
    return [w for w in words if w.isalpha() and w not in STOP_WORDS and w not in excluded and w not in verbs]


def imagination_vector(words: Sequence[str], lexicon: Mapping[str, Mapping[str, float]],
                       config: BuildConfig) -> np.ndarray | None:
    """Unit-length sum over the words of ``lexicon_word_weight * v(word) + sum_o weight(word, o) * v(o)``
    (``o`` the word's lexicon objects); None for no words."""
    if not words:
        return None
    v = np.zeros(config.dim)
    for w in words:
        f = fold_word(w)
        v += config.lexicon_word_weight * word_vector(f, config.dim, config.seed)
        for o, weight in lexicon.get(f, {}).items():
            v += float(weight) * word_vector(o, config.dim, config.seed)
    n = np.linalg.norm(v)
    return v / n if n > 0 else None


def imagination_features_for(instr_id: str, flags: Sequence[bool], words_per_sub: Sequence[Sequence[str]],
                             lexicon: Mapping[str, Mapping[str, float]], config: BuildConfig) -> tuple[np.ndarray, int]:
    """(n_true, D) float32 rows for the "True" sub-instructions, and how many rows are noise only."""
    if len(words_per_sub) != len(flags):
        raise DataError(f"{instr_id}: {len(words_per_sub)} word lists for {len(flags)} flags")
    rows, n_noise_only = [], 0
    for k, (flag, words) in enumerate(zip(flags, words_per_sub)):
        if not flag:
            continue
        v = imagination_vector(list(words), lexicon, config)
        if v is None:
            v = np.zeros(config.dim)
            n_noise_only += 1
        noise = _seeded_rng(config.seed, "imagination", instr_id, str(k)).standard_normal(config.dim)
        rows.append(config.imagination_scale * v + config.imagination_noise * noise)
    arr = np.asarray(rows, np.float64).reshape(len(rows), config.dim)
    return arr.astype(np.float32), n_noise_only


# ------------------------------------------------------------------------------------------------
# File helpers
# ------------------------------------------------------------------------------------------------
def _write_json_atomic(path: Path, obj, indent: int | None = None) -> None:
    """The sample world's JSON style: UTF-8 as written (no escapes), one final newline."""
    atomic_write_json(path, obj, indent=indent, ensure_ascii=False, newline=True)


def _copy_atomic(src: Path, dst: Path) -> None:
    if not src.is_file():
        raise DataError(f"source file not found: {src}")
    atomic_copy(src, dst)


def _md5(path: Path) -> str:
    return hashlib.md5(path.read_bytes()).hexdigest()


def _write_h5_atomic(path: Path, arrays: Mapping[str, np.ndarray]) -> None:

    path.parent.mkdir(parents=True, exist_ok=True)
    write_h5_atomic(path, {k: arrays[k] for k in sorted(arrays)}, dtype=np.float32)


# ------------------------------------------------------------------------------------------------
# Stage 1: select and copy the real data
# ------------------------------------------------------------------------------------------------
def _records_by_scan(records: list[dict], scans: Sequence[str], where: str) -> dict[str, list[dict]]:
    out = {s: [] for s in scans}
    for k, r in enumerate(records):
        if not isinstance(r, dict) or "scan" not in r or "path_id" not in r:
            raise DataError(f"{where}: record {k} lacks 'scan' or 'path_id'")
        if r["scan"] in out:
            out[r["scan"]].append(r)
    for s, recs in out.items():
        if not recs:
            raise DataError(f"{where}: no record on scan {s!r}")
    return out


def select_episodes(fg_seen: list[dict], fg_unseen: list[dict], config: BuildConfig,
                    where_seen: str = "FGR2R_val_seen.json", where_unseen: str = "FGR2R_val_unseen.json"):
    """Split FG-R2R records into the sample's train / val_seen / val_unseen lists (file order kept)."""
    seen = _records_by_scan(fg_seen, config.seen_scans, where_seen)
    unseen = _records_by_scan(fg_unseen, config.unseen_scans, where_unseen)
    held, kept_unseen = set(), set()
    for s in config.seen_scans:
        recs = seen[s]
        if len(recs) >= config.heldout_min_paths:
            ids = sorted(str(r["path_id"]) for r in recs)
            held.add(ids[int(_seeded_rng(config.seed, "heldout", s).integers(len(ids)))])
    for s in config.unseen_scans:
        ids = sorted(str(r["path_id"]) for r in unseen[s])
        n = min(config.unseen_paths_per_scan, len(ids))
        pick = _seeded_rng(config.seed, "unseen", s).choice(len(ids), size=n, replace=False)
        kept_unseen.update(ids[i] for i in pick)
    seen_set = set(config.seen_scans)
    train = [r for r in fg_seen if r.get("scan") in seen_set and str(r["path_id"]) not in held]
    val_seen = [r for r in fg_seen if r.get("scan") in seen_set and str(r["path_id"]) in held]
    val_unseen = [r for r in fg_unseen if str(r.get("path_id")) in kept_unseen and r.get("scan") in set(config.unseen_scans)]
    ids = [str(r["path_id"]) for r in train + val_seen + val_unseen]
    if len(set(ids)) != len(ids):
        raise DataError("selected FG-R2R records share a path_id across splits")
    return {"train": train, "val_seen": val_seen, "val_unseen": val_unseen}


R2R_FIELDS = ("distance", "scan", "path_id", "path", "heading", "instructions")


def stage_select(data_dir: Path, out: Path, config: BuildConfig) -> dict:
    """Copy graphs, licences, R2R / FG-R2R / flags / object excerpts of the chosen scans into ``out``."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise DataError(f"data folder not found: {data_dir}")
    fg = {sp: read_json(data_dir / "FGR2R" / f"FGR2R_{sp}.json", "FG-R2R file") for sp in ("val_seen", "val_unseen")}
    r2r = {sp: read_json(data_dir / "R2R" / f"R2R_{sp}.json", "R2R file") for sp in ("val_seen", "val_unseen")}
    flags = {sp: read_json(data_dir / "R2R-Imagine" / f"generated_flags_{sp}.json", "flags file")
             for sp in ("val_seen", "val_unseen")}
    splits = select_episodes(fg["val_seen"], fg["val_unseen"], config,
                             str(data_dir / "FGR2R" / "FGR2R_val_seen.json"),
                             str(data_dir / "FGR2R" / "FGR2R_val_unseen.json"))
    source_split = {"train": "val_seen", "val_seen": "val_seen", "val_unseen": "val_unseen"}
    for sp, recs in splits.items():
        src = source_split[sp]
        r2r_by_id = {str(r["path_id"]): r for r in r2r[src]}
        r2r_recs = []
        for r in recs:
            base = r2r_by_id.get(str(r["path_id"]))
            if base is None:
                raise DataError(f"R2R_{src}.json has no path_id {r['path_id']} (in FGR2R_{src}.json)")
            for f in R2R_FIELDS:
                if base.get(f) != r.get(f):
                    raise DataError(f"path_id {r['path_id']}: field {f!r} differs between R2R_{src} and FGR2R_{src}")
            r2r_recs.append(base)
        _write_json_atomic(out / "R2R" / f"R2R_{sp}.json", r2r_recs)
        _write_json_atomic(out / "FGR2R" / f"FGR2R_{sp}.json", recs)
        fl = {}
        for r in recs:
            for j in range(min(3, len(r["instructions"]))):
                iid = f"{r['path_id']}_{j}"
                if iid not in flags[src]:
                    raise DataError(f"generated_flags_{src}.json has no flags for {iid}")
                fl[iid] = flags[src][iid]
        _write_json_atomic(out / "R2R-Imagine" / f"generated_flags_{sp}.json", fl)
    scans = list(config.seen_scans) + list(config.unseen_scans)
    conn = data_dir / "connectivity"
    for s in scans:
        _copy_atomic(conn / f"{s}_connectivity.json", out / "connectivity" / f"{s}_connectivity.json")
    atomic_write_bytes(out / "connectivity" / "scans.txt", ("\n".join(scans) + "\n").encode())
    for src, dst in ((conn / "LICENSE", out / "connectivity" / "LICENSE"),
                     (conn / "README_upstream.md", out / "connectivity" / "README_upstream.md"),
                     (data_dir / "FGR2R" / "LICENSE", out / "FGR2R" / "LICENSE"),
                     (data_dir / "R2R-Imagine" / "LICENSE", out / "R2R-Imagine" / "LICENSE")):
        _copy_atomic(src, dst)
    # Objects of every graph node of the chosen scans (the view features are built from these).

    bboxes = read_json(data_dir / "REVERIE" / "BBoxes.json", "REVERIE BBoxes file")
    excerpt = {}
    for s in scans:
        g = load_scan_graph(out / "connectivity", s)
        for vp in g.viewpoints:
            key = f"{s}_{vp}"
            if key not in bboxes:
                raise DataError(f"{data_dir / 'REVERIE' / 'BBoxes.json'}: no objects entry for graph node {key!r}")
            excerpt[key] = bboxes[key]
    _write_json_atomic(out / "REVERIE" / "BBoxes_sample.json", excerpt)
    sources = {p: _md5(data_dir / p) for p in (
        "FGR2R/FGR2R_val_seen.json", "FGR2R/FGR2R_val_unseen.json", "R2R/R2R_val_seen.json",
        "R2R/R2R_val_unseen.json", "R2R-Imagine/generated_flags_val_seen.json",
        "R2R-Imagine/generated_flags_val_unseen.json", "REVERIE/BBoxes.json")}
    return {"sources_md5": sources}


# ------------------------------------------------------------------------------------------------
# Stage 2: noun-phrase spans (spaCy, via the project's landmark filter)
# ------------------------------------------------------------------------------------------------
def stage_annotate(out: Path, config: BuildConfig) -> dict:
    """``noun_phrases/noun_phrases_{split}.json`` in the format of ``imaginejax imagine filter
    --segments-out``, plus the filter's own flags next to the paper's (agreement in the manifest)."""
    filt = LandmarkFilter()
    stats = {}
    for sp in SPLITS:
        fg_path = out / "FGR2R" / f"FGR2R_{sp}.json"
        segs = segment_fgr2r_file(fg_path)
        rows = filt.segmentation_rows(segs)
        _write_json_atomic(out / "noun_phrases" / f"noun_phrases_{sp}.json", rows, indent=None)
        predicted = filt.flag_segmentations(segs)
        paper = read_json(out / "R2R-Imagine" / f"generated_flags_{sp}.json", "flags file")
        a = agreement(predicted, paper)
        stats[sp] = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in a.items()}
    return {"filter_agreement_with_paper_flags": stats}


# ------------------------------------------------------------------------------------------------
# Stage 3: the visual lexicon (what a word looks like in Matterport, learned on other scans)
# ------------------------------------------------------------------------------------------------
def _fg_content_words(words: Sequence[str]) -> list[str]:

    return content_words(words, NOUN_PHRASE_EXCLUDED, MOTION_WORDS)


def build_lexicon(records: Sequence[dict], flags: Mapping[str, Sequence[str]], bboxes: Mapping[str, Mapping],
                  *, min_count: int = 3, shrinkage: float = 5.0, top_k: int = 10, where: str = "") -> dict:
    """Word -> {object word: weight}: which object words are visible at the viewpoints of the sub-instructions
    that use the word, beyond their base rate.

    Corpus: every "True" sub-instruction (paper flags) of ``records`` (FG-R2R), its content words (FG-R2R's
    lemmatised tokens, folded, stop / excluded / motion words removed) and the object-name words of all
    objects at the viewpoints of its ``chunk_view``. For word w seen n_w times and object word o:
    weight = max(0, c(w, o) / (n_w + shrinkage) - p0(o)), p0(o) = the fraction of all corpus sub-instructions
    whose viewpoints show o; the ``top_k`` positive weights of each word with n_w >= ``min_count`` are kept,
    scaled to sum to 1. It plays the part of SDXL's prior ("a bedroom shows a bed and pillows").
    """
    n_word: dict[str, int] = {}
    co: dict[str, dict[str, int]] = {}
    base: dict[str, int] = {}
    total = 0
    for n, rec in enumerate(records):
        try:
            subs_all = ast.literal_eval(rec["new_instructions"])
            chunks_all, path, scan = rec["chunk_view"], rec["path"], rec["scan"]
        except (KeyError, ValueError, SyntaxError, TypeError) as e:
            raise DataError(f"{where}: record {n} (path_id {rec.get('path_id')}): bad FG-R2R fields ({e})") from None
        for j in range(min(3, len(rec["instructions"]), len(subs_all))):
            iid = f"{rec['path_id']}_{j}"
            fl = flags.get(iid)
            if fl is None or len(fl) != len(subs_all[j]) or len(chunks_all[j]) != len(subs_all[j]):
                raise DataError(f"{where}: {iid}: flags / chunk_view do not match its {len(subs_all[j])} sub-instructions")
            for words, flag, (s, t) in zip(subs_all[j], fl, chunks_all[j]):
                if flag != "True":
                    continue
                objs = set()
                for vp in path[s - 1:t]:
                    key = f"{scan}_{vp}"
                    if key not in bboxes:
                        raise DataError(f"{where}: {iid}: no objects entry for viewpoint {key!r}")
                    for o in bboxes[key].values():
                        objs.update(fold_word(x) for x in name_words(o["name"]))
                total += 1
                for o in objs:
                    base[o] = base.get(o, 0) + 1
                for w in dict.fromkeys(fold_word(x) for x in _fg_content_words(words)):
                    n_word[w] = n_word.get(w, 0) + 1
                    row = co.setdefault(w, {})
                    for o in objs:
                        row[o] = row.get(o, 0) + 1
    if total == 0:
        raise DataError(f"{where}: no 'True' sub-instruction to learn the lexicon from")
    lexicon = {}
    for w in sorted(n_word):
        if n_word[w] < min_count:
            continue
        scored = [(c / (n_word[w] + shrinkage) - base[o] / total, o) for o, c in co[w].items()]
        scored = sorted(((sc, o) for sc, o in scored if sc > 0), key=lambda x: (-x[0], x[1]))[:top_k]
        if not scored:
            continue
        z = sum(sc for sc, _ in scored)
        lexicon[w] = {o: round(sc / z, 6) for sc, o in scored}
    return lexicon


def stage_lexicon(data_dir: Path, out: Path, config: BuildConfig) -> dict:
    """``lexicon/visual_lexicon.json`` from the FG-R2R val_seen + val_unseen records of every scan that is
    NOT in the sample world (so no sample episode, viewpoint or scan is used to build its imaginations)."""
    data_dir = Path(data_dir)
    sample = set(config.seen_scans) | set(config.unseen_scans)
    records, flags = [], {}
    for sp in ("val_seen", "val_unseen"):
        records += [r for r in read_json(data_dir / "FGR2R" / f"FGR2R_{sp}.json", "FG-R2R file") if r["scan"] not in sample]
        flags.update(read_json(data_dir / "R2R-Imagine" / f"generated_flags_{sp}.json", "flags file"))
    bboxes = read_json(data_dir / "REVERIE" / "BBoxes.json", "REVERIE BBoxes file")
    lexicon = build_lexicon(records, flags, bboxes, where=str(data_dir / "FGR2R"))
    _write_json_atomic(out / "lexicon" / "visual_lexicon.json", lexicon, indent=None)
    return {"lexicon": {"words": len(lexicon), "corpus_paths": len(records),
                        "corpus_scans": len({r["scan"] for r in records})}}


# ------------------------------------------------------------------------------------------------
# Stage 4: features
# ------------------------------------------------------------------------------------------------
def sub_instruction_words(row: Mapping, fg_words: Sequence[Sequence[str]], *, where: str) -> list[list[str]]:
    """Per sub-instruction, the words the imagination is built from (see the module docstring)."""
    nps = row["noun_phrase_indices"]
    if len(nps) != len(fg_words):
        raise DataError(f"{where}: {len(nps)} noun-phrase lists for {len(fg_words)} FG-R2R sub-instructions")
    tokens = _tokens_of(row["instruction"])
    out = []
    for k, spans in enumerate(nps):
        for sp in spans:
            if not (isinstance(sp, list) and len(sp) == 2 and 0 <= sp[0] <= sp[1] < len(tokens)):
                raise DataError(f"{where}: sub-instruction {k} noun-phrase span {sp} is outside the {len(tokens)} tokens")
        words = noun_phrase_words(tokens, spans, NOUN_PHRASE_EXCLUDED)
        if not words:
            words = content_words(fg_words[k], NOUN_PHRASE_EXCLUDED, MOTION_WORDS)
        out.append(words)
    return out


def _tokens_of(text: str) -> list[str]:

    tok = load_bert_tokenizer()
    return tok.convert_ids_to_tokens(tok.encode(text))


def compute_view_features(root: Path, config: BuildConfig) -> dict[str, np.ndarray]:
    """``"{scan}_{vp}"`` -> (36, D) for every graph node of every scan in ``root/connectivity/scans.txt``."""
    src = root / "REVERIE" / "BBoxes_sample.json"
    objects = read_json(src, "object excerpt")
    out = {}
    for s in list_scans(root / "connectivity"):
        g = load_scan_graph(root / "connectivity", s)
        for vp in g.viewpoints:
            key = f"{s}_{vp}"
            if key not in objects:
                raise DataError(f"{src}: no objects entry for graph node {key!r}")
            out[key] = view_features_for(key, objects[key], config, where=str(src))
    return out


def load_lexicon(root: Path) -> dict[str, dict[str, float]]:
    path = Path(root) / "lexicon" / "visual_lexicon.json"
    lex = read_json(path, "visual lexicon")
    if not isinstance(lex, dict) or not all(isinstance(v, dict) and all(isinstance(x, (int, float)) for x in v.values())
                                            for v in lex.values()):
        raise DataError(f"{path}: expected {{word: {{object word: weight}}}}")
    return lex


def compute_imagination_features(root: Path, split: str, config: BuildConfig,
                                 lexicon: Mapping | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """``instr_id`` -> (n_true, D) for every instruction of ``split`` with a "True" flag."""
    fg_path = root / "FGR2R" / f"FGR2R_{split}.json"
    np_path = root / "noun_phrases" / f"noun_phrases_{split}.json"
    flags_path = root / "R2R-Imagine" / f"generated_flags_{split}.json"
    lexicon = load_lexicon(root) if lexicon is None else lexicon
    episodes = {e.instr_id: e for e in load_fgr2r(fg_path)}
    flags = load_imagine_flags(flags_path)
    rows = read_json(np_path, "noun-phrase file")
    if not isinstance(rows, list):
        raise DataError(f"{np_path}: expected a JSON list of rows")
    by_id = {}
    for n, row in enumerate(rows):
        if not isinstance(row, dict) or "instruction_id" not in row or "noun_phrase_indices" not in row:
            raise DataError(f"{np_path}: row {n} lacks 'instruction_id' or 'noun_phrase_indices'")
        by_id[row["instruction_id"]] = row
    out, n_noise_only, n_fallback, n_true = {}, 0, 0, 0
    for iid, e in episodes.items():
        if iid not in flags:
            raise DataError(f"{flags_path}: no flags for {iid}")
        if iid not in by_id:
            raise DataError(f"{np_path}: no noun phrases for {iid}")
        fl = flags[iid]
        if len(fl) != len(e.sub_instructions):
            raise DataError(f"{flags_path}: {iid} has {len(fl)} flags for {len(e.sub_instructions)} sub-instructions")
        words = sub_instruction_words(by_id[iid], e.sub_instructions, where=f"{np_path}: {iid}")
        n_fallback += sum(1 for f, spans in zip(fl, by_id[iid]["noun_phrase_indices"]) if f and not spans)
        if not any(fl):
            continue
        arr, k = imagination_features_for(iid, fl, words, lexicon, config)
        out[iid] = arr
        n_noise_only += k
        n_true += arr.shape[0]
    return out, {"instructions": len(episodes), "with_imagination": len(out), "true_sub_instructions": n_true,
                 "true_without_noun_phrase_span": n_fallback, "noise_only_rows": n_noise_only}


def stage_features(root: Path, config: BuildConfig) -> dict:
    root = Path(root)
    views = compute_view_features(root, config)
    _write_h5_atomic(root / "features" / "view_features.hdf5", views)
    stats = {"view_feature_keys": len(views)}
    lexicon = load_lexicon(root)
    for sp in SPLITS:
        imag, st = compute_imagination_features(root, sp, config, lexicon)
        _write_h5_atomic(root / "features" / f"imaginations_{sp}.hdf5", imag)
        stats[sp] = st
    return stats


# ------------------------------------------------------------------------------------------------
# REVERIE (real episodes on the sample's scans; synthetic object and goal-imagination features)
# ------------------------------------------------------------------------------------------------
CAMERA_VFOV = np.radians(60.0)  # MatterSim camera of REVERIE's boxes (640x480, 60 degrees vertical)


def _seeded_subset(records: list[dict], n: int, seed: int, *parts: str) -> set[str]:
    ids = sorted(str(r["id"]) for r in records)
    pick = _seeded_rng(seed, *parts).choice(len(ids), size=min(n, len(ids)), replace=False)
    return {ids[i] for i in pick}


def select_reverie(train: list[dict], val_seen: list[dict], val_unseen: list[dict], config: BuildConfig,
                   where: Mapping[str, str] | None = None) -> dict[str, list[dict]]:
    """The sample's REVERIE records (file order kept): seeded choices of the v2 train and v1 val_seen items
    on the seen scans and of the v1 val_unseen items of every unseen scan."""
    where = where or {}
    for sp, recs in (("train", train), ("val_seen", val_seen), ("val_unseen", val_unseen)):
        for k, r in enumerate(recs):
            if not isinstance(r, dict) or not all(f in r for f in ("id", "scan", "path_id", "objId")):
                raise DataError(f"{where.get(sp, sp)}: record {k} lacks 'id' / 'scan' / 'path_id' / 'objId'")
    seen, unseen = set(config.seen_scans), set(config.unseen_scans)
    out = {}
    pool = [r for r in train if r["scan"] in seen]
    keep = _seeded_subset(pool, config.reverie_train_items, config.seed, "reverie", "train")
    out["train"] = [r for r in pool if str(r["id"]) in keep]
    pool = [r for r in val_seen if r["scan"] in seen]
    keep = _seeded_subset(pool, config.reverie_val_seen_items, config.seed, "reverie", "val_seen")
    out["val_seen"] = [r for r in pool if str(r["id"]) in keep]
    keep = set()
    for s in config.unseen_scans:
        pool = [r for r in val_unseen if r["scan"] == s]
        if not pool:
            raise DataError(f"{where.get('val_unseen', 'val_unseen')}: no REVERIE record on unseen scan {s!r}")
        keep |= _seeded_subset(pool, config.reverie_unseen_items_per_scan, config.seed, "reverie", "unseen", s)
    out["val_unseen"] = [r for r in val_unseen if r["scan"] in unseen and str(r["id"]) in keep]
    for sp, recs in out.items():
        if not recs:
            raise DataError(f"{where.get(sp, sp)}: no REVERIE record on the sample's scans")
    ids = [str(r["id"]) for recs in out.values() for r in recs]
    if len(set(ids)) != len(ids):
        raise DataError("selected REVERIE records share an id across splits")
    # REVERIE's val_seen paths are not train paths; keep it so in the sample
    shared = {r["path_id"] for r in out["train"]} & {r["path_id"] for r in out["val_seen"]}
    if shared:
        raise DataError(f"REVERIE train and val_seen share path_ids {sorted(shared)[:5]}")
    return out


def object_direction(view_ix: int, box: Sequence[float]) -> tuple[float, float]:
    """Absolute (heading, elevation) in radians of a box centre in view ``view_ix`` of the 36-view panorama
    (heading 30 deg x (ix % 12), elevation 30 deg x (ix // 12 - 1); pinhole camera, 60 deg vertical FOV)."""
    x, y, w, h = (float(v) for v in box)
    f = (IMAGE_HEIGHT / 2) / np.tan(CAMERA_VFOV / 2)
    heading = np.radians(30.0) * (view_ix % 12) + np.arctan((x + w / 2 - IMAGE_WIDTH / 2) / f)
    elevation = np.radians(30.0) * (view_ix // 12 - 1) + np.arctan((IMAGE_HEIGHT / 2 - (y + h / 2)) / f)
    return float(np.mod(heading, 2 * np.pi)), float(elevation)


def object_features_for(key: str, objects: Mapping, config: BuildConfig, *, where: str = "") -> dict | None:
    """The synthetic REVERIE object features of one viewpoint (DUET's object-feature layout), or None when
    no object is visible from it. Per object with a non-empty ``visible_pos`` (ids in increasing order):
    feature = the unit name vector (the crop shows the object alone) + N(0, object_noise^2) noise seeded by
    (key, objId); direction = the centre of its largest box; size = that box's [w, h]."""
    rows, ids, dirs, sizes = [], [], [], []
    for obj_id in sorted(objects, key=lambda o: int(o) if str(o).isdigit() else -1):
        o = objects[obj_id]
        if not str(obj_id).isdigit():
            raise DataError(f"{where}: {key!r}: object id {obj_id!r} is not an integer")
        views, boxes = o.get("visible_pos"), o.get("bbox2d")
        if not isinstance(views, list) or not isinstance(boxes, list) or len(views) != len(boxes):
            raise DataError(f"{where}: {key!r} object {obj_id}: visible_pos / bbox2d must be lists of equal length")
        if not views:
            continue  # listed but not visible: REVERIE's goal rule ignores it too
        areas = [max(float(b[2]), 0.0) * max(float(b[3]), 0.0) for b in boxes]
        best = int(np.argmax(areas))
        vec = phrase_vector(name_words(o.get("name", "")), config.dim, config.seed)
        vec = np.zeros(config.dim) if vec is None else vec
        noise = _seeded_rng(config.seed, "object", key, str(obj_id)).standard_normal(config.dim)
        rows.append(vec + config.object_noise * noise)
        ids.append(int(obj_id))
        dirs.append(object_direction(int(views[best]), boxes[best]))
        sizes.append([float(boxes[best][2]), float(boxes[best][3])])
    if not rows:
        return None
    return {"feats": np.asarray(rows, np.float32), "obj_ids": np.asarray(ids, np.int64),
            "directions": np.asarray(dirs, np.float32), "sizes": np.asarray(sizes, np.float32)}


def compute_object_features(root: Path, config: BuildConfig) -> dict[str, dict]:
    """``"{scan}_{vp}"`` -> object features for every graph node of the sample with a visible object."""
    src = Path(root) / "REVERIE" / "BBoxes_sample.json"
    objects = read_json(src, "object excerpt")
    out = {}
    for s in list_scans(Path(root) / "connectivity"):
        for vp in load_scan_graph(Path(root) / "connectivity", s).viewpoints:
            key = f"{s}_{vp}"
            if key not in objects:
                raise DataError(f"{src}: no objects entry for graph node {key!r}")
            o = object_features_for(key, objects[key], config, where=str(src))
            if o is not None:
                out[key] = o
    return out


def reverie_noun_phrase_rows(episodes, filt) -> list[dict]:
    """Rows in the noun-phrase segmentation format with the whole instruction as one sub-instruction
    (REVERIE instructions are one sentence; the goal imagination depicts all of it)."""
    rows = []
    for e in episodes:
        tokens = _tokens_of(e.instruction)
        seg = SubInstructions(e.instr_id, e.instruction, tokens, [e.instruction], [(1, len(tokens) - 2)])
        rows.append({"instruction_id": e.instr_id, "instruction": e.instruction, "sub_instructions": [e.instruction],
                     "instr_segmentation_indices": [[1, len(tokens) - 2]],
                     "noun_phrase_indices": filt.noun_phrase_spans(seg)})
    return rows


def compute_reverie_imaginations(root: Path, split: str, config: BuildConfig, lexicon: Mapping,
                                 objects: Mapping) -> tuple[dict[str, np.ndarray], dict]:
    """``"{path_id}_{objId}_{j}"`` -> (1, D): the goal imagination of every REVERIE instruction of ``split``
    (a stand-in for the ViT feature of an SDXL image of the whole instruction). Words: the content words of
    the instruction's noun phrases; when there are none, the target object's Matterport name. Vector: as
    an R2R imagination (``imagination_vector``) times ``imagination_scale`` + N(0, imagination_noise^2)
    noise seeded by the instr_id."""
    root = Path(root)
    obj2vps = load_obj2vps(root / "REVERIE" / "BBoxes_sample.json")
    episodes = load_reverie(reverie_file(root, split), obj2vps)
    np_path = root / "noun_phrases" / f"reverie_noun_phrases_{split}.json"
    rows = {r["instruction_id"]: r for r in read_json(np_path, "REVERIE noun-phrase file")}
    out, n_fallback = {}, 0
    for e in episodes:
        row = rows.get(e.instr_id)
        if row is None:
            raise DataError(f"{np_path}: no noun phrases for {e.instr_id}")
        words = noun_phrase_words(_tokens_of(e.instruction), row["noun_phrase_indices"][0], NOUN_PHRASE_EXCLUDED)
        if not words:
            obj = objects[f"{e.scan}_{e.goal_viewpoints[0]}"][str(e.obj_id)]
            words = name_words(obj["name"])
            n_fallback += 1
        v = imagination_vector(words, lexicon, config)
        v = np.zeros(config.dim) if v is None else v
        noise = _seeded_rng(config.seed, "reverie_imagination", e.instr_id).standard_normal(config.dim)
        out[e.instr_id] = (config.imagination_scale * v + config.imagination_noise * noise)[None].astype(np.float32)
    return out, {"instructions": len(episodes), "rows": len(out), "target_name_fallback": n_fallback}


def stage_select_reverie(data_dir: Path, out: Path, config: BuildConfig) -> dict:
    """Copy the chosen REVERIE records (fields unchanged) into ``out/REVERIE/data_{v1,v2}/``."""
    src = {sp: Path(data_dir) / "REVERIE" / f"data_{REVERIE_VERSIONS[sp]}" / f"REVERIE_{sp}.json" for sp in SPLITS}
    recs = {sp: read_json(p, "REVERIE file") for sp, p in src.items()}
    chosen = select_reverie(recs["train"], recs["val_seen"], recs["val_unseen"], config,
                            {sp: str(p) for sp, p in src.items()})
    for sp, rs in chosen.items():
        _write_json_atomic(reverie_file(out, sp), rs)
    return {"sources_md5": {f"REVERIE/data_{REVERIE_VERSIONS[sp]}/REVERIE_{sp}.json": _md5(p) for sp, p in src.items()}}


def stage_annotate_reverie(out: Path) -> None:

    filt = LandmarkFilter()
    for sp in SPLITS:
        rows = reverie_noun_phrase_rows(load_reverie(reverie_file(out, sp)), filt)
        _write_json_atomic(out / "noun_phrases" / f"reverie_noun_phrases_{sp}.json", rows, indent=None)


def stage_features_reverie(root: Path, config: BuildConfig, lexicon: Mapping) -> dict:

    objects = compute_object_features(root, config)
    write_object_features_atomic(root / "features" / "object_features.hdf5", objects)
    stats = {"object_feature_keys": len(objects), "objects": int(sum(len(o["obj_ids"]) for o in objects.values()))}
    excerpt = read_json(root / "REVERIE" / "BBoxes_sample.json", "object excerpt")
    for sp in SPLITS:
        imag, st = compute_reverie_imaginations(root, sp, config, lexicon, excerpt)
        _write_h5_atomic(root / "features" / f"reverie_imaginations_{sp}.hdf5", imag)
        stats[sp] = st
    return stats


def reverie_signal_measure(world: "SampleWorld", split: str, *, seed: int = 0) -> dict:
    """Is a goal imagination closer to its target object's feature (at a goal viewpoint) than to a random
    object of the same scan with another name? ``win_rate`` = P(closer) (ties 1/2; chance 0.5)."""
    objects = read_json(world.root / "REVERIE" / "BBoxes_sample.json", "object excerpt")
    rng = np.random.Generator(np.random.PCG64(seed))
    wins, n = 0.0, 0
    with world.object_store() as store, world.reverie_imagination_store(split) as imags:
        by_scan: dict[str, list[tuple[str, np.ndarray]]] = {}
        for key in store.keys():
            scan, vp = key.split("_", 1)
            o = store.get(scan, vp)
            for oid, f in zip(o["obj_ids"], o["feats"]):
                by_scan.setdefault(scan, []).append((objects[key][str(int(oid))]["name"], f))
        for e in world.reverie_episodes(split):
            x = _unit_rows(imags.get(e.instr_id, 1)[0].astype(np.float64))
            o = store.get(e.scan, e.goal_viewpoints[0])
            target = o["feats"][list(o["obj_ids"]).index(e.obj_id)]
            name = objects[f"{e.scan}_{e.goal_viewpoints[0]}"][str(e.obj_id)]["name"]
            others = [f for nm, f in by_scan[e.scan] if nm != name]
            if not others:
                continue
            other = others[int(rng.integers(len(others)))]
            a, b = float(_unit_rows(target.astype(np.float64)) @ x), float(_unit_rows(other.astype(np.float64)) @ x)
            wins += 1.0 if a > b else 0.5 if a == b else 0.0
            n += 1
    if n == 0:
        raise DataError(f"{world.root}: REVERIE split {split} has nothing to measure")
    return {"split": split, "instructions": n, "win_rate": round(wins / n, 4), "chance": 0.5}


# ------------------------------------------------------------------------------------------------
# The signal measure
# ------------------------------------------------------------------------------------------------
def _unit_rows(x: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return x / np.where(n > 0, n, 1.0)


def signal_measure(world: SampleWorld, split: str, *, seed: int = 0, oracle: bool = False) -> dict:
    """Is an imagination closer to the views of its chunk_view viewpoints than to random viewpoints?

    For every "True" sub-instruction k of ``split``: ``gt`` = the best cosine between its imagination and
    any of the 36 views of the viewpoints ``path[start-1:end]`` of its ``chunk_view``; ``random`` = the
    same with as many viewpoints drawn uniformly (seeded) from the scan's other graph nodes. Returns
    ``win_rate`` = P(gt > random) (ties count 1/2; chance 0.5), the mean cosines, and the mean-over-views
    variant (``win_rate_mean``: average cosine over all views instead of the best one).

    ``oracle=True`` replaces each imagination by the noise-free sum of the name vectors of every object at
    its chunk_view viewpoints (what a perfect imagination of those places would be): the measure of the
    landmark signal the *view features* carry. Sub-instructions whose viewpoints show no object are skipped.
    """
    graphs = world.graphs()
    objects = read_json(world.root / "REVERIE" / "BBoxes_sample.json", "object excerpt") if oracle else None
    rng = np.random.Generator(np.random.PCG64(seed))
    wins, wins_mean, gt_best, rnd_best, n = 0.0, 0.0, [], [], 0
    with world.view_store() as views, world.imagination_store(split) as store:
        cache: dict[str, np.ndarray] = {}

        def vf(scan, vp):
            k = f"{scan}_{vp}"
            if k not in cache:
                cache[k] = _unit_rows(views.get(scan, vp).astype(np.float64))
            return cache[k]

        for e in world.episodes(split):
            if not e.num_imaginations:
                continue
            imag = _unit_rows(store.get(e.instr_id, e.num_imaginations).astype(np.float64))
            row = 0
            g = graphs[e.scan]
            for k, flag in enumerate(e.imagine_flags):
                if not flag:
                    continue
                x = imag[row]
                row += 1
                s, t = e.chunk_view[k]
                gt_vps = list(dict.fromkeys(e.path[s - 1:t]))
                if oracle:
                    names = sorted({fold_word(w) for v in gt_vps for o in objects[f"{e.scan}_{v}"].values()
                                    for w in name_words(o["name"])})
                    if not names:
                        continue
                    x = _unit_rows(np.sum([word_vector(w, world.config.dim, world.config.seed) for w in names], axis=0))
                others = [v for v in g.viewpoints if v not in gt_vps]
                if not others:
                    continue  # the chunk covers the whole scan: no random viewpoint to compare with
                pick = rng.choice(len(others), size=min(len(gt_vps), len(others)), replace=False)
                rnd_vps = [others[i] for i in pick]
                cg = np.concatenate([vf(e.scan, v) @ x for v in gt_vps])
                cr = np.concatenate([vf(e.scan, v) @ x for v in rnd_vps])
                a, b = cg.max(), cr.max()
                wins += 1.0 if a > b else 0.5 if a == b else 0.0
                am, bm = cg.mean(), cr.mean()
                wins_mean += 1.0 if am > bm else 0.5 if am == bm else 0.0
                gt_best.append(a)
                rnd_best.append(b)
                n += 1
    if n == 0:
        raise DataError(f"{world.root}: split {split} has no 'True' sub-instruction to measure")
    return {"split": split, "oracle": oracle, "true_sub_instructions": n, "win_rate": wins / n, "win_rate_mean": wins_mean / n,
            "mean_best_cosine_gt": float(np.mean(gt_best)), "mean_best_cosine_random": float(np.mean(rnd_best)),
            "chance": 0.5}


# ------------------------------------------------------------------------------------------------
# Build + CLI
# ------------------------------------------------------------------------------------------------
README_TEMPLATE = """\
# The imaginejax sample world

Built by `python -m imaginejax.builders.sample_world` (imaginejax/builders/sample_world.py) from `shared/data`;
load it with `imaginejax.data.sample_world.load_sample_world()`. Everything below is for this build
(options in `manifest.json`, which also holds every count and figure quoted here).

**What is real**: the navigation graphs, the R2R episodes and instructions, the FG-R2R sub-instructions
and their `chunk_view` sub-paths, the paper's R2R-Imagine flags, and the Matterport object names, view
indices and boxes seen from every viewpoint (REVERIE `BBoxes.json`), and REVERIE episodes of the same scans.
**What is synthetic**: the view, object and imagination features (and so nothing here is a Matterport
image or a ViT feature).

## Scans and splits

| split | instructions | paths | scans | sub-instructions | "True" flags |
|---|---|---|---|---|---|
{split_rows}

* Seen scans ({n_seen}): {seen}. They are R2R train scans that appear in R2R val_seen. `FGR2R_train.json` is
  not public here, so the sample's **train** and **val_seen** episodes are both FG-R2R *val_seen* records of
  these scans: the sample's val_seen holds out one path (seeded) of every seen scan with at least
  {heldout_min_paths} paths, and train has the rest (disjoint paths, same scans). Their flags come from
  `generated_flags_val_seen.json`.
* Unseen scans ({n_unseen}): {unseen}, R2R val_unseen scans; {unseen_paths_per_scan} FG-R2R val_unseen paths
  per scan (seeded choice), flags from `generated_flags_val_unseen.json`.
* Instructions j = 0, 1, 2 of each path, `instr_id = "{{path_id}}_{{j}}"` (as DUET / VLN-Imagine).

## Files (laid out like `shared/data`, so `imaginejax.data.r2r.load_r2r_split(root, split, imagine_flags=True)` works)

* `connectivity/<scan>_connectivity.json`: byte copies of Matterport3DSimulator's graphs; `scans.txt` lists
  the sample's scans; `LICENSE` and `README_upstream.md` copied from Matterport3DSimulator.
* `R2R/R2R_<split>.json`: the original R2R records of the chosen paths (fields unchanged).
* `FGR2R/FGR2R_<split>.json`: the FG-R2R records of those paths (`new_instructions`, `chunk_view`), `LICENSE`.
* `R2R-Imagine/generated_flags_<split>.json`: the paper's flags of those instructions, `LICENSE`.
* `REVERIE/BBoxes_sample.json`: the `BBoxes.json` entries of every graph node of the sample's scans
  ({view_keys} viewpoints); the view features are computed from this file. REVERIE lists only the objects
  within 3 m of a viewpoint and few structural parts (doors, walls, floors are rare), so a view feature
  shows the nearby furniture and fittings, not the whole visible scene.
* `noun_phrases/noun_phrases_<split>.json`: rows as written by `imaginejax imagine filter --segments-out`:
  `instruction_id`, `instruction`, `sub_instructions`, `instr_segmentation_indices` (FG-R2R sub-instruction
  spans, inclusive, into the bert-base-uncased tokens, [CLS] = 0) and `noun_phrase_indices` (per
  sub-instruction, the spans of its noun phrases) from `imaginejax.imagine.landmarks.LandmarkFilter`.
  The filter's own flags agree with the paper's on {agree} of the sub-instructions (train / val_seen /
  val_unseen; it was fitted on val_seen flags, so train and val_seen are not a held-out check). The
  paper's flags stay the ground truth for the imagination masks.
* `lexicon/visual_lexicon.json`: word -> {{object word: weight}}, learned from the FG-R2R val_seen +
  val_unseen records of the {corpus_scans} scans that are *not* in the sample ({corpus_paths} paths).
* `features/view_features.hdf5`: `"{{scan}}_{{vp}}"` -> (36, {dim}) float32 for every graph node
  (`imaginejax.data.features.ViewFeatureStore`).
* `features/imaginations_<split>.hdf5`: `"{{path_id}}_{{j}}"` -> (n_true, {dim}) float32, one row per "True"
  flag in sub-instruction order (`imaginejax.data.features.ImaginationStore`).

## How the synthetic features are made (see the module docstring for the exact formulas)

* Word vectors: SHA-256 of `"seed:word:<word>"` seeds NumPy's PCG64, {dim} standard normals, unit length
  (bit-stable for a given NumPy; `tests/test_sample_world.py` pins a few values). Plural `s` folded.
* View feature of view ix = sum over the objects visible in ix of (box area / image area) ** {area_power} times
  the unit sum of the name's word vectors (`dining#chair` -> dining + chair), plus N(0, {view_noise}^2) noise.
* Imagination of a "True" sub-instruction (a stand-in for the ViT feature of an SDXL image of it): its
  noun-phrase words, each as {lexicon_word_weight} x its own vector + its lexicon objects' vectors; unit sum
  times {imagination_scale}, plus N(0, {imagination_noise}^2) noise. The real pipeline (`imaginejax imagine
  generate` + `encode`) can replace these stores file for file.

## Signal (computed by `signal_measure`, seeded)

For each "True" sub-instruction: is the best cosine between its imagination and the 36 views of its
`chunk_view` viewpoints higher than with as many random viewpoints of the same scan? (chance 0.5)

| split | "True" sub-instructions | imagination win rate | mean-over-views win rate | object-bag oracle win rate |
|---|---|---|---|---|
{signal_rows}

The oracle replaces each imagination by the noise-free sum of the names of all objects at its viewpoints:
it shows how much landmark signal the view features carry; the gap to the imagination column is what text
alone (plus the lexicon) cannot predict about a particular room.

## REVERIE

**Real**: the REVERIE records (fields unchanged) of the sample's scans, and their goal viewpoints (every
graph node whose `BBoxes.json` entry lists the target object with a non-empty `visible_pos`, as DUET's
`load_obj2vps`). **Synthetic**: the object features and the goal imaginations.

| split | source | items | instructions | scans | goal viewpoints (max / mean) | imagination closer to its target object than to a random other object |
|---|---|---|---|---|---|---|
{reverie_rows}

* `REVERIE/data_v2/REVERIE_train.json`: {reverie_train_items} items (seeded choice) of REVERIE **v2** train on the
  seen scans. REVERIE v1 train (the version DUET and VLN-Imagine report on) is not public here, v2 train is
  the only train split (it lacks `distance`, `ix`, `instructions_l`).
* `REVERIE/data_v1/REVERIE_val_seen.json`: {reverie_val_seen_items} items of v1 val_seen on the seen scans;
  `REVERIE/data_v1/REVERIE_val_unseen.json`: {reverie_unseen_items_per_scan} items of v1 val_unseen per unseen scan.
  Instruction ids are `"{{path_id}}_{{objId}}_{{j}}"` for every instruction j (REVERIE has no cap at 3).
  REVERIE paths are R2R paths, so a REVERIE `path_id` can also be an R2R `path_id` of the sample (other ids).
* `noun_phrases/reverie_noun_phrases_<split>.json`: the segmentation format above with the whole instruction
  as its one sub-instruction, noun phrases from the landmark filter (used only to build the imaginations;
  the REVERIE alignment anchors on all text tokens).
* `features/object_features.hdf5` (DUET's object-feature layout, `imaginejax.data.reverie.ObjectFeatureStore`):
  `"{{scan}}_{{vp}}"` -> (n, 64) float32 for the {object_keys} graph nodes with a visible object ({n_objects} objects;
  a node without a key has none), attributes `obj_ids` (n,), `directions` (n, 2) absolute [heading, elevation]
  in radians, `sizes` (n, 2) box [w, h] in pixels. Feature = the unit sum of the name's word vectors (the
  crop shows the object alone, in the same space as the view features) + N(0, {object_noise}^2) noise seeded by
  (key, objId); direction = the centre of the object's largest box (view ix: heading 30 deg x (ix % 12),
  elevation 30 deg x (ix // 12 - 1), plus the pinhole offset of the box centre, 60 deg vertical FOV);
  size = that box's [w, h].
* `features/reverie_imaginations_<split>.hdf5`: `"{{path_id}}_{{objId}}_{{j}}"` -> (1, 64), exactly one goal
  imagination per instruction (VLN-Imagine's `AlignWithContrastiveLossReverie`): a stand-in for the ViT
  feature of an SDXL image of the whole instruction, built like an R2R imagination from the content words of
  the instruction's noun phrases (the target object's Matterport name when there are none), unit length times
  {imagination_scale}, plus N(0, {imagination_noise}^2) noise seeded by the instr_id.

## Licences and attribution

* Matterport3D data and everything derived from it (graphs, R2R, FG-R2R, REVERIE boxes, R2R-Imagine flags,
  this sample) are under the **Matterport3D Terms of Use** (academic, non-commercial research use):
  https://kaldir.vc.in.tum.de/matterport/MP_TOS.pdf. Chang et al., "Matterport3D: Learning from RGB-D Data
  in Indoor Environments", 3DV 2017.
* Graphs: Matterport3DSimulator (Anderson et al., CVPR 2018), MIT, `connectivity/LICENSE`.
* R2R (Anderson et al., CVPR 2018) and FG-R2R (Hong et al., EMNLP 2020), from `YicongHong/Fine-Grained-R2R`,
  MIT, `FGR2R/LICENSE`.
* R2R-Imagine flags (Perincherry, Krantz, Lee, CVPR 2025), MIT, `R2R-Imagine/LICENSE`.
* REVERIE records and boxes (Qi et al., "REVERIE: Remote Embodied Visual Referring Expression in Real Indoor
  Environments", CVPR 2020), `YuankaiQi/REVERIE` commit 0fe0955705c4c998729c33f59b1a4e965ab86e27,
  `tasks/REVERIE/data/` (v1) and `tasks/REVERIE/data_v2/` (the repository has no licence file; research use
  with citation; Matterport3D Terms of Use).
"""


def write_readme(out: Path, manifest: Mapping) -> None:
    c = manifest["config"]
    counts = manifest["counts"]
    split_rows = "\n".join(f"| {sp} | {counts[sp]['instructions']} | {counts[sp]['paths']} | {len(counts[sp]['scans'])} | "
                           f"{counts[sp]['sub_instructions']} | {counts[sp]['true_flags']} |" for sp in SPLITS)
    sig, orc = manifest["signal"], manifest["signal_oracle"]
    signal_rows = "\n".join(f"| {sp} | {sig[sp]['true_sub_instructions']} | {sig[sp]['win_rate']:.3f} | "
                            f"{sig[sp]['win_rate_mean']:.3f} | {orc[sp]['win_rate']:.3f} |" for sp in SPLITS)
    agree = " / ".join(f"{manifest['filter_agreement_with_paper_flags'][sp]['agreement']:.1%}" for sp in SPLITS) \
        if "filter_agreement_with_paper_flags" in manifest else "(not computed)"
    lex = manifest.get("lexicon", {})
    rc, rs, rf = manifest.get("reverie_counts", {}), manifest.get("reverie_signal", {}), manifest.get("reverie_features", {})
    reverie_rows = "\n".join(
        f"| {sp} | {rc[sp]['version']} | {rc[sp]['items']} | {rc[sp]['instructions']} | {len(rc[sp]['scans'])} | "
        f"{rc[sp]['goal_viewpoints_max']} / {rc[sp]['goal_viewpoints_mean']:.2f} | {rs[sp]['win_rate']:.3f} |"
        for sp in SPLITS if sp in rc and sp in rs)
    text = README_TEMPLATE.format(
        reverie_rows=reverie_rows, object_keys=rf.get("object_feature_keys", "?"), n_objects=rf.get("objects", "?"),
        split_rows=split_rows, signal_rows=signal_rows, agree=agree, n_seen=len(c["seen_scans"]),
        seen=", ".join(c["seen_scans"]), n_unseen=len(c["unseen_scans"]), unseen=", ".join(c["unseen_scans"]),
        view_keys=manifest.get("features", {}).get("view_feature_keys", "?"),
        corpus_scans=lex.get("corpus_scans", "?"), corpus_paths=lex.get("corpus_paths", "?"),
        **{k: c[k] for k in ("heldout_min_paths", "unseen_paths_per_scan", "dim", "area_power", "view_noise",
                             "lexicon_word_weight", "imagination_scale", "imagination_noise", "object_noise",
                             "reverie_train_items", "reverie_val_seen_items", "reverie_unseen_items_per_scan")})
    atomic_write_bytes(Path(out) / "README.md", text.encode("utf-8"))


STAGES = ("select", "annotate", "lexicon", "features")


def build(data_dir, out, config: BuildConfig = BuildConfig(), stages: Sequence[str] = STAGES,
          log=print) -> dict:
    """Run the build stages into ``out``; writes ``manifest.json`` and returns it."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / "manifest.json"
    manifest = read_json(manifest_path, "manifest") if manifest_path.is_file() else {}
    manifest["config"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(config).items()}
    if "select" in stages:
        if data_dir is None:
            raise ConfigError("the select stage needs --data-dir (a shared/data folder)")
        log(f"select: copying {len(config.seen_scans)} seen + {len(config.unseen_scans)} unseen scans from {data_dir}")
        manifest.update(stage_select(Path(data_dir), out, config))
        log("select: REVERIE records of the sample's scans")
        manifest["sources_md5"].update(stage_select_reverie(Path(data_dir), out, config)["sources_md5"])
    if "lexicon" in stages:
        if data_dir is None:
            raise ConfigError("the lexicon stage needs --data-dir (a shared/data folder)")
        log("lexicon: object words per instruction word, from the FG-R2R val records of the other scans")
        manifest.update(stage_lexicon(Path(data_dir), out, config))
    if "annotate" in stages:
        log("annotate: noun-phrase spans with the landmark filter (spaCy)")
        manifest.update(stage_annotate(out, config))
        stage_annotate_reverie(out)
    if "features" in stages:
        log(f"features: synthetic view / imagination features, D={config.dim}")
        manifest["features"] = stage_features(out, config)
        log("features: synthetic REVERIE object features and goal imaginations")
        manifest["reverie_features"] = stage_features_reverie(out, config, load_lexicon(out))
    world = SampleWorld(root=out, config=config, manifest=manifest)
    manifest["counts"] = world.validate()
    manifest["signal"] = {sp: {k: (round(v, 4) if isinstance(v, float) else v) for k, v in signal_measure(world, sp).items()}
                          for sp in SPLITS}
    manifest["signal_oracle"] = {sp: {k: (round(v, 4) if isinstance(v, float) else v)
                                      for k, v in signal_measure(world, sp, oracle=True).items()} for sp in SPLITS}
    manifest["reverie_counts"] = world.validate_reverie()
    manifest["reverie_signal"] = {sp: reverie_signal_measure(world, sp) for sp in SPLITS}
    manifest["files_sha256"] = file_hashes(out)
    _write_json_atomic(manifest_path, manifest, indent=1)
    write_readme(out, manifest)
    manifest["size"] = artefact_sizes(out)
    return manifest


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m imaginejax.builders.sample_world",
        description="Build the bundled sample world (real scans, episodes, flags; synthetic features).")
    p.add_argument("--data-dir", help="a shared/data folder (R2R/, FGR2R/, R2R-Imagine/, REVERIE/, connectivity/); "
                                      "needed by the select stage")
    p.add_argument("--out", default=str(DEFAULT_OUT), help="artefact folder (default: the bundled one)")
    p.add_argument("--stage", choices=("all",) + STAGES, default="all",
                   help="run one stage only ('features' rebuilds the HDF5 stores from the artefact itself)")
    d = BuildConfig()
    p.add_argument("--seen-scans", nargs="+", default=list(d.seen_scans))
    p.add_argument("--unseen-scans", nargs="+", default=list(d.unseen_scans))
    p.add_argument("--unseen-paths-per-scan", type=int, default=d.unseen_paths_per_scan)
    p.add_argument("--heldout-min-paths", type=int, default=d.heldout_min_paths)
    p.add_argument("--dim", type=int, default=d.dim, help="feature size D")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--view-noise", type=float, default=d.view_noise)
    p.add_argument("--imagination-scale", type=float, default=d.imagination_scale)
    p.add_argument("--imagination-noise", type=float, default=d.imagination_noise)
    p.add_argument("--lexicon-word-weight", type=float, default=d.lexicon_word_weight)
    p.add_argument("--area-power", type=float, default=d.area_power)
    p.add_argument("--reverie-train-items", type=int, default=d.reverie_train_items)
    p.add_argument("--reverie-val-seen-items", type=int, default=d.reverie_val_seen_items)
    p.add_argument("--reverie-unseen-items-per-scan", type=int, default=d.reverie_unseen_items_per_scan)
    p.add_argument("--object-noise", type=float, default=d.object_noise)
    p.add_argument("--check", action="store_true",
                   help="only validate the artefact at --out through the real loaders and print its signal")
    p.add_argument("--use-manifest-config", action="store_true",
                   help="take every option from the artefact's manifest.json (rebuild exactly)")
    args = p.parse_args(argv)
    try:
        if args.check:
            world = load_sample_world(args.out)
            m = {"counts": world.validate(), "signal": {sp: signal_measure(world, sp) for sp in SPLITS},
                 "reverie_counts": world.validate_reverie(), "size": artefact_sizes(world.root)}
            check_hashes(world)
        elif args.use_manifest_config:
            config = load_sample_world(args.out).config
        else:
            config = BuildConfig(tuple(args.seen_scans), tuple(args.unseen_scans), args.unseen_paths_per_scan,
                                 args.heldout_min_paths, args.dim, args.seed, args.view_noise,
                                 args.imagination_scale, args.imagination_noise, args.lexicon_word_weight,
                                 args.area_power, reverie_train_items=args.reverie_train_items,
                                 reverie_val_seen_items=args.reverie_val_seen_items,
                                 reverie_unseen_items_per_scan=args.reverie_unseen_items_per_scan,
                                 object_noise=args.object_noise)
        if not args.check:
            stages = STAGES if args.stage == "all" else (args.stage,)
            m = build(args.data_dir, args.out, config, stages)
    except (DataError, ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for sp, c in m["counts"].items():
        print(f"{sp}: {c['instructions']} instructions / {c['paths']} paths on {len(c['scans'])} scans, "
              f"{c['sub_instructions']} sub-instructions, {c['true_flags']} 'True'")
    for sp, c in m.get("reverie_counts", {}).items():
        print(f"REVERIE {sp} ({c['version']}): {c['instructions']} instructions / {c['items']} items on "
              f"{len(c['scans'])} scans, up to {c['goal_viewpoints_max']} goal viewpoints")
    for sp, s in m["signal"].items():
        print(f"signal {sp}: imagination closer to its chunk_view views than to random views in "
              f"{s['win_rate']:.3f} of {s['true_sub_instructions']} (chance 0.5)")
    print(f"{m['size']['files']} files, {m['size']['bytes'] / 1e6:.2f} MB -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
