"""REVERIE (v1 and v2) episodes and the object -> goal-viewpoint map from ``BBoxes.json``.

* ``BBoxes.json`` maps ``"<scan>_<vp>"`` to ``{objId: {"name", "visible_pos": [view ix...], ...}}``:
  the objects within 3 m of the viewpoint. As DUET's ``load_obj2vps``, an object's goal viewpoints are
  all viewpoints that list it with a non-empty ``visible_pos`` (EVAL_SPEC §3.4).
* Records: ``{"id": "<path_id>_<objId>", "path_id", "objId", "scan", "path", "heading", "instructions",
  ["distance", "ix", "instructions_l"] (v1)}``; test records have no ``objId`` / ``path_id`` (only the
  start viewpoint in ``path``). Instruction ids are ``f"{id}_{j}"`` for every j (no cap at 3).
* Object features (:class:`ObjectFeatureStore`, :func:`write_object_features_atomic`): DUET's
  ``ObjectFeatureDB`` layout, ``"<scan>_<vp>"`` -> (n_obj, D) with ``obj_ids`` / ``directions`` / ``sizes``
  attributes; the input of ``imaginejax.agents.duet_agent.object_table``.
* REVERIE-Imagine has exactly one goal imagination per instruction (:func:`with_goal_imagination`).
"""
from __future__ import annotations

import os
from dataclasses import replace

import numpy as np

from imaginejax.atomic import atomic_path
from imaginejax.data.r2r import Episode, _check_path_field, _require, check_unique_ids, encode_instructions, read_json
from imaginejax.data.features import H5Store
from imaginejax.errors import DataError


def load_obj2vps(bbox_file) -> dict[str, tuple[str, ...]]:
    """``{"<scan>_<objId>": (vp, ...)}``: viewpoints where the object is visible (non-empty visible_pos),
    in file order."""
    bbox_file = os.fspath(bbox_file)
    data = read_json(bbox_file, "REVERIE BBoxes file")
    if not isinstance(data, dict):
        raise DataError(f"{bbox_file}: expected a JSON object keyed by '<scan>_<viewpoint>'")
    out: dict[str, list[str]] = {}
    for scanvp, objs in data.items():
        parts = scanvp.split("_")
        if len(parts) != 2 or not isinstance(objs, dict):
            raise DataError(f"{bbox_file}: key {scanvp!r} is not '<scan>_<viewpoint>' with an object dict")
        scan, vp = parts
        for obj_id, info in objs.items():
            if not isinstance(info, dict) or "visible_pos" not in info:
                raise DataError(f"{bbox_file}: {scanvp} object {obj_id} has no visible_pos")
            if info["visible_pos"]:
                out.setdefault(f"{scan}_{obj_id}", []).append(vp)
    return {k: tuple(v) for k, v in out.items()}


def _reverie_record_episodes(rec, path, k, obj2vps, max_instructions) -> list[Episode]:
    """The episodes of record ``k`` of a REVERIE file (DataError naming the file and record)."""
    rid = str(_require(rec, "id", (str, int), path, k))
    scan = _require(rec, "scan", str, path, k)
    vps = _check_path_field(rec, path, k)
    heading = float(_require(rec, "heading", (int, float), path, k))
    instrs = _require(rec, "instructions", list, path, k)
    obj_id = rec.get("objId")
    if obj_id is not None and (not isinstance(obj_id, int) or isinstance(obj_id, bool)):
        raise DataError(f"{path}: record {k} (id {rid}) objId must be an integer")
    path_id = rec.get("path_id", rid.split("_")[0])
    goals = None
    if obj_id is not None and obj2vps is not None:
        goals = obj2vps.get(f"{scan}_{obj_id}")
        if not goals:
            raise DataError(f"{path}: record {k} (id {rid}): object {obj_id} of scan {scan} is visible from no "
                            f"viewpoint in the BBoxes file")
    distance = rec.get("distance")
    out = []
    for j, instr in enumerate(instrs):
        if max_instructions is not None and j >= max_instructions:
            break
        if not isinstance(instr, str):
            raise DataError(f"{path}: record {k} (id {rid}) instruction {j} is not a string")
        out.append(Episode(f"{rid}_{j}", path_id, scan, vps, heading, instr, j,
                           None if distance is None else float(distance), path, obj_id=obj_id,
                           goal_viewpoints=goals))
    return out


def reverie_episodes_of(data, path, obj2vps=None, max_instructions: int | None = None,
                        problems: list | None = None) -> list[Episode]:
    """Episodes of the parsed JSON ``data`` of REVERIE file ``path``. ``problems=None``: the first fault
    raises; with a list, each faulty record's DataError is appended and the record skipped."""
    path = os.fspath(path)
    faults = [] if problems is None else problems
    out = []
    if not isinstance(data, list):
        faults.append(DataError(f"{path}: expected a JSON list of records"))
        data = []
    for k, rec in enumerate(data):
        try:
            out.extend(_reverie_record_episodes(rec, path, k, obj2vps, max_instructions))
        except DataError as err:
            if problems is None:
                raise
            faults.append(err)
    if problems is None:
        if faults:
            raise faults[0]
        check_unique_ids(out, path)
    else:
        seen = set()
        for e in out:
            if e.instr_id in seen:
                faults.append(DataError(f"{path}: duplicate instruction id {e.instr_id!r}"))
            seen.add(e.instr_id)
    return out


def load_reverie(path, obj2vps: dict[str, tuple[str, ...]] | None = None, max_instructions: int | None = None, *,
                 tokenize: bool = False, max_instr_len: int | None = None) -> list[Episode]:
    """Episodes of a REVERIE v1 or v2 split file.

    With ``obj2vps`` (from :func:`load_obj2vps`), every episode with a target object gets
    ``goal_viewpoints``; a target with no goal viewpoint is a DataError (it could never succeed).
    """
    path = os.fspath(path)
    out = reverie_episodes_of(read_json(path, "REVERIE file"), path, obj2vps, max_instructions)
    if tokenize:
        out = encode_instructions(out, max_instr_len)
    return out


def with_goals(episodes, obj2vps, bbox_file: str = "BBoxes.json") -> list[Episode]:
    """Attach goal viewpoints to already loaded episodes."""
    out = []
    for e in episodes:
        if e.obj_id is None:
            out.append(e)
            continue
        goals = obj2vps.get(f"{e.scan}_{e.obj_id}")
        if not goals:
            raise DataError(f"{bbox_file}: object {e.obj_id} of scan {e.scan} (episode {e.instr_id}) has no goal viewpoint")
        out.append(replace(e, goal_viewpoints=goals))
    return out


def load_reverie_split(data_dir, split: str, version: str = "v1", *, tokenize: bool = False,
                       max_instr_len: int | None = None, obj2vps=None) -> list[Episode]:
    """Episodes of ``split`` from ``<data_dir>/REVERIE/data_<version>/REVERIE_<split>.json`` with goals from
    ``<data_dir>/REVERIE/BBoxes.json`` (or the given ``obj2vps``)."""
    if version not in ("v1", "v2"):
        raise DataError(f"REVERIE version must be 'v1' or 'v2', got {version!r}")
    d = os.path.join(os.fspath(data_dir), "REVERIE")
    if obj2vps is None:
        obj2vps = load_obj2vps(os.path.join(d, "BBoxes.json"))
    return load_reverie(os.path.join(d, f"data_{version}", f"REVERIE_{split}.json"), obj2vps,
                        tokenize=tokenize, max_instr_len=max_instr_len)


# ------------------------------------------------------------------------------------------------
# Object features (DUET's ObjectFeatureDB layout)
# ------------------------------------------------------------------------------------------------
OBJECT_ATTRS = ("obj_ids", "directions", "sizes")


class ObjectFeatureStore(H5Store):
    """REVERIE object features in the layout DUET reads (``obj.avg.top3.min80_vit_base_patch16_224_imagenet
    .hdf5``): key ``"{scan}_{vp}"`` -> dataset (n_obj, >= D) with attributes ``obj_ids`` (n,),
    ``directions`` (n, 2) = absolute [heading, elevation] in radians and ``sizes`` (n, 2) = box [w, h] in
    640x480 pixels. A viewpoint without a key has no objects (as the original)."""

    def __init__(self, path, feat_dim: int):
        super().__init__(path, feat_dim, what="object feature")

    def get(self, scan: str, vp: str) -> dict:
        """``{'feats': (n, D) float32, 'obj_ids': (n,) int64, 'headings', 'elevations': (n,), 'sizes': (n, 2)}``."""
        key = f"{scan}_{vp}"
        if key not in self._f:
            return {"feats": np.zeros((0, self.feat_dim), np.float32), "obj_ids": np.zeros((0,), np.int64),
                    "headings": np.zeros((0,)), "elevations": np.zeros((0,)), "sizes": np.zeros((0, 2))}
        ds = self._f[key]
        if ds.ndim != 2 or ds.shape[1] < self.feat_dim:
            raise DataError(f"{self.path}: {key} has shape {ds.shape}, expected (n_objects, >= {self.feat_dim})")
        n = ds.shape[0]
        missing = [a for a in OBJECT_ATTRS if a not in ds.attrs]
        if missing:
            raise DataError(f"{self.path}: {key} lacks attribute(s) {missing} (DUET's obj_ids / directions / sizes)")
        try:
            ids = np.asarray([int(x) for x in np.asarray(ds.attrs["obj_ids"]).reshape(-1)], np.int64)
        except (TypeError, ValueError):
            raise DataError(f"{self.path}: {key} attribute obj_ids is not a list of integer ids") from None
        dirs = np.asarray(ds.attrs["directions"], np.float64).reshape(-1, 2) if n else np.zeros((0, 2))
        sizes = np.asarray(ds.attrs["sizes"], np.float64).reshape(-1, 2) if n else np.zeros((0, 2))
        if not (len(ids) == len(dirs) == len(sizes) == n):
            raise DataError(f"{self.path}: {key}: {n} feature rows but {len(ids)} obj_ids, {len(dirs)} directions, "
                            f"{len(sizes)} sizes")
        return {"feats": np.asarray(ds[:, : self.feat_dim], np.float32), "obj_ids": ids,
                "headings": dirs[:, 0], "elevations": dirs[:, 1], "sizes": sizes}

    def objects(self, feature_keys) -> dict:
        """``{key: get(...)}`` for the keys of ``feature_keys`` (``World.feature_keys``) this file has:
        the input of ``imaginejax.agents.duet_agent.object_table``."""
        out = {}
        for key in feature_keys:
            if key in self._f:
                scan, vp = key.split("_", 1)
                out[key] = self.get(scan, vp)
        return out

    def check_targets(self, episodes) -> None:
        """Every goal viewpoint of every episode lists the episode's target object (else the grounding
        target could never be found: a DataError naming the record)."""
        for err in self.target_problems(episodes):
            raise err

    def target_problems(self, episodes):
        """Yield a DataError for every (goal viewpoint, target object) :meth:`check_targets` would reject,
        naming the first record that needs it, and one per unreadable key (all of them, not the first)."""
        cache: dict[str, set | None] = {}
        reported = set()  # one fault per (viewpoint, object), not once more per instruction of the record
        for e in episodes:
            if e.obj_id is None:
                continue
            for vp in e.goal_viewpoints or ():
                key = f"{e.scan}_{vp}"
                if key not in cache:
                    try:
                        cache[key] = set(self.get(e.scan, vp)["obj_ids"].tolist())
                    except DataError as err:
                        cache[key] = None
                        yield err
                if cache[key] is not None and e.obj_id not in cache[key] and (key, e.obj_id) not in reported:
                    reported.add((key, e.obj_id))
                    yield DataError(f"{self.path}: {key} has no features for object {e.obj_id}, the target of "
                                    f"{e.source}: record {e.instr_id}")


def write_object_features_atomic(path, objects: dict) -> None:
    """Write ``{key: {'feats': (n, D), 'obj_ids': (n,), 'directions': (n, 2), 'sizes': (n, 2)}}`` in the
    :class:`ObjectFeatureStore` layout (keys sorted; atomically, ``imaginejax.atomic``)."""
    import h5py   # lazy: ~50 ms, and the evaluator (so `imaginejax --help`) imports this module (features._open_h5)

    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            for key in sorted(objects):
                o = objects[key]
                ds = f.create_dataset(key, data=np.asarray(o["feats"], np.float32))
                ds.attrs["obj_ids"] = np.asarray(o["obj_ids"], np.int64)
                ds.attrs["directions"] = np.asarray(o["directions"], np.float32).reshape(-1, 2)
                ds.attrs["sizes"] = np.asarray(o["sizes"], np.float32).reshape(-1, 2)


def with_goal_imagination(episodes) -> list[Episode]:
    """REVERIE-Imagine: every instruction has exactly one goal imagination (``AlignWithContrastiveLossReverie``),
    so its flags are ``(True,)``; the rows live under ``instr_id = "{path_id}_{objId}_{j}"``."""
    return [replace(e, imagine_flags=(True,)) for e in episodes]
