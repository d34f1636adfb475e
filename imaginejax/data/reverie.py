"""REVERIE (v1 and v2) episodes and the object -> goal-viewpoint map from ``BBoxes.json``.

* ``BBoxes.json`` maps ``"<scan>_<vp>"`` to ``{objId: {"name", "visible_pos": [view ix...], ...}}``:
  the objects within 3 m of the viewpoint. As DUET's ``load_obj2vps``, an object's goal viewpoints are
  all viewpoints that list it with a non-empty ``visible_pos`` (EVAL_SPEC §3.4).
* Records: ``{"id": "<path_id>_<objId>", "path_id", "objId", "scan", "path", "heading", "instructions",
  ["distance", "ix", "instructions_l"] (v1)}``; test records have no ``objId`` / ``path_id`` (only the
  start viewpoint in ``path``). Instruction ids are ``f"{id}_{j}"`` for every j (no cap at 3).
"""
from __future__ import annotations

import os
from dataclasses import replace

from imaginejax.data.r2r import Episode, _check_path_field, _require, check_unique_ids, encode_instructions, read_json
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


def load_reverie(path, obj2vps: dict[str, tuple[str, ...]] | None = None, max_instructions: int | None = None, *,
                 tokenize: bool = False, max_instr_len: int | None = None) -> list[Episode]:
    """Episodes of a REVERIE v1 or v2 split file.

    With ``obj2vps`` (from :func:`load_obj2vps`), every episode with a target object gets
    ``goal_viewpoints``; a target with no goal viewpoint is a DataError (it could never succeed).
    """
    path = os.fspath(path)
    data = read_json(path, "REVERIE file")
    if not isinstance(data, list):
        raise DataError(f"{path}: expected a JSON list of records")
    out = []
    for k, rec in enumerate(data):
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
        for j, instr in enumerate(instrs):
            if max_instructions is not None and j >= max_instructions:
                break
            if not isinstance(instr, str):
                raise DataError(f"{path}: record {k} (id {rid}) instruction {j} is not a string")
            out.append(Episode(f"{rid}_{j}", path_id, scan, vps, heading, instr, j,
                               None if distance is None else float(distance), path, obj_id=obj_id,
                               goal_viewpoints=goals))
    check_unique_ids(out, path)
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
