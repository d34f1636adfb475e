"""Leaderboard submissions for R2R and REVERIE: a writer from DUET trajectories and a local validator.

Format (EVAL_SPEC §3.2): ``[{"instr_id": "<path_id>_<j>", "trajectory": [[viewpoint, heading_rad,
elevation_rad], ...]}]``; REVERIE ids are ``"<id>_<j>"`` (``id`` = ``"<path_id>_<objId>"`` on
val, the item id on test) and each record adds ``"predObjId": int``.

The validator checks what the leaderboards assert: every expected instruction id present exactly
once (R2R: j = 0, 1, 2 of every path; REVERIE: every instruction of every item), no unknown ids,
the start viewpoint first, every viewpoint a node of the scan's graph, every move between distinct
viewpoints a graph edge, finite heading / elevation, and an integer ``predObjId`` for REVERIE.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Mapping, Sequence

from imaginejax.env.graphs import load_graphs
from imaginejax.errors import DataError
from imaginejax.eval.evaluator import (
    DUET_FORMAT, R2R_INSTRUCTIONS_PER_PATH, Prediction, _heading, is_real_number, parse_predictions,
    r2r_annotation_file, reverie_annotation_file)
from imaginejax.jsonio import read_json, write_json_atomic

TASKS = ("r2r", "reverie")


@dataclass(frozen=True)
class SubmissionEpisode:
    """What a submission record must agree with: scan, start viewpoint, initial heading."""

    instr_id: str
    scan: str
    start: str
    heading: float
    source: str = ""


def load_submission_episodes(data_dir, task: str, split: str, *, version: str = "v1") -> dict[str, SubmissionEpisode]:
    """Every instruction id a leaderboard submission of ``task`` / ``split`` must contain."""
    if task not in TASKS:
        raise DataError(f"unknown task {task!r}; expected one of {TASKS}")
    source = (r2r_annotation_file(data_dir, split) if task == "r2r"
              else reverie_annotation_file(data_dir, split, version))
    data = read_json(source, f"{task} annotation file")
    if not isinstance(data, list):
        raise DataError(f"{source}: expected a JSON list")
    out: dict[str, SubmissionEpisode] = {}
    for k, item in enumerate(data):
        if not isinstance(item, dict):
            raise DataError(f"{source}: record {k}: not a JSON object")
        scan, path = item.get("scan"), item.get("path")
        if not isinstance(scan, str) or not isinstance(path, list) or not path or not isinstance(path[0], str):
            raise DataError(f"{source}: record {k}: needs 'scan' (str) and 'path' (non-empty viewpoint list)")
        if task == "r2r":
            if not isinstance(item.get("path_id"), int):
                raise DataError(f"{source}: record {k}: 'path_id' must be an int")
            instructions = item.get("instructions")
            if not isinstance(instructions, list) or not instructions:
                raise DataError(f"{source}: record {k}: needs a non-empty 'instructions' list")
            # the leaderboard's '%d_%d' % (path_id, j), j < 3: every public test path has 3 instructions; a
            # split of your own may have fewer (the episodes predict runs: the first 3 of each path)
            ids = [f"{item['path_id']}_{j}" for j in range(min(len(instructions), R2R_INSTRUCTIONS_PER_PATH))]
        else:
            item_id = item.get("id")
            instructions = item.get("instructions")
            if item_id is None or not isinstance(instructions, list) or not instructions:
                raise DataError(f"{source}: record {k}: needs 'id' and a non-empty 'instructions' list")
            ids = [f"{item_id}_{j}" for j in range(len(instructions))]
        for instr_id in ids:
            if instr_id in out:
                raise DataError(f"{source}: record {k}: duplicate instruction id {instr_id!r}")
            out[instr_id] = SubmissionEpisode(instr_id, scan, path[0], _heading(source, k, item), source)
    return out


def _graphs_for(episodes: Mapping[str, SubmissionEpisode], data_dir=None, graphs=None):
    if graphs is not None:
        return graphs
    return load_graphs(os.path.join(os.fspath(data_dir), "connectivity"),
                       sorted({e.scan for e in episodes.values()}))


def validate_records(
    records, task: str, episodes: Mapping[str, SubmissionEpisode], graphs: Mapping, *,
    source: str = "<submission>",
) -> dict:
    """Validate parsed submission ``records``; raise DataError naming the first bad record.

    Returns counts: ``{"records", "scans", "max_steps"}``.
    """
    if task not in TASKS:
        raise DataError(f"unknown task {task!r}; expected one of {TASKS}")
    if not isinstance(records, list):
        raise DataError(f"{source}: a submission is a JSON list of {{'instr_id', 'trajectory'}} records")
    seen: dict[str, int] = {}
    max_steps = 0
    for k, item in enumerate(records):
        where = f"{source}: record {k}"
        if not isinstance(item, dict):
            raise DataError(f"{where}: not a JSON object")
        instr_id = item.get("instr_id")
        if not isinstance(instr_id, str):
            raise DataError(f"{where}: 'instr_id' must be a string, got {instr_id!r}")
        where = f"{where} (instr_id {instr_id!r})"
        if instr_id in seen:
            raise DataError(f"{where}: duplicate instruction id (also record {seen[instr_id]})")
        seen[instr_id] = k
        ep = episodes.get(instr_id)
        if ep is None:
            raise DataError(f"{where}: unknown instruction id for this {task} split")
        traj = item.get("trajectory")
        if not isinstance(traj, list) or not traj:
            raise DataError(f"{where}: 'trajectory' must be a non-empty list of [viewpoint, heading, elevation]")
        graph = graphs.get(ep.scan)
        if graph is None:
            raise DataError(f"{where}: unknown scan {ep.scan!r} (no navigation graph loaded)")
        prev = None
        for t, row in enumerate(traj):
            if not (isinstance(row, (list, tuple)) and len(row) == 3 and isinstance(row[0], str)
                    and is_real_number(row[1]) and is_real_number(row[2])):
                hint = (" (a DUET viewpoint-list trajectory? convert it with `imaginejax submission write`)"
                        if isinstance(row, list) and row and all(isinstance(v, str) for v in row) else "")
                raise DataError(f"{where}: trajectory entry {t} is not [viewpoint, heading, elevation]: "
                                f"{row!r:.120}{hint}")
            if not (math.isfinite(row[1]) and math.isfinite(row[2])):
                raise DataError(f"{where}: trajectory entry {t} has a non-finite heading or elevation")
            vp = row[0]
            r = graph.index.get(vp)
            if r is None:
                raise DataError(f"{where}: trajectory entry {t}: viewpoint {vp!r} is not in the navigation "
                                f"graph of scan {ep.scan!r}")
            if t == 0 and vp != ep.start:
                raise DataError(f"{where}: the trajectory must start at the start viewpoint {ep.start}, "
                                f"found {vp}")
            if prev is not None and r != prev and not graph.adjacency[prev, r]:
                raise DataError(f"{where}: trajectory entries {t - 1}->{t} move from {graph.viewpoints[prev]} "
                                f"to {vp} but the navigation graph of scan {ep.scan} has no edge between them")
            prev = r
        max_steps = max(max_steps, len(traj) - 1)
        if task == "reverie":
            obj = item.get("predObjId")
            if not isinstance(obj, int) or isinstance(obj, bool):
                raise DataError(f"{where}: REVERIE records need an integer 'predObjId', got {obj!r}")
    missing = [i for i in episodes if i not in seen]
    if missing:
        raise DataError(f"{source}: trajectories not provided for {len(missing)} instruction ids, "
                        f"e.g. {missing[:5]}")
    return {"records": len(records), "scans": len({episodes[i].scan for i in seen}), "max_steps": max_steps}


def validate_submission(path, task: str, split: str, data_dir, *, version: str = "v1", graphs=None) -> dict:
    """Validate the submission file ``path`` for ``task`` / ``split`` against ``data_dir``."""
    source = os.fspath(path)
    records = read_json(source, "submission file")
    episodes = load_submission_episodes(data_dir, task, split, version=version)
    return validate_records(records, task, episodes, _graphs_for(episodes, data_dir, graphs), source=source)


def _move_heading(graph, a: int, b: int) -> float:
    """Absolute heading (from +y, clockwise) of the move a -> b, in [0, 2 pi)."""
    dx, dy = (graph.positions[b, :2] - graph.positions[a, :2]).tolist()
    return math.atan2(dx, dy) % (2 * math.pi)


def trajectory_rows(pred: Prediction, episode: SubmissionEpisode, graph) -> list[list]:
    """[viewpoint, heading, elevation] rows of a flattened DUET trajectory.

    The evaluators read only the viewpoints. The angles are informative: the start row carries the
    episode's initial heading, each move the heading of the displacement, elevation 0.
    """
    rows = []
    heading = episode.heading
    prev = None
    for t, vp in enumerate(pred.path):
        r = graph.index.get(vp)
        if r is None:
            raise DataError(f"{pred.where()}: position {t}: viewpoint {vp!r} is not in the navigation graph "
                            f"of scan {episode.scan!r}")
        if prev is not None and r != prev:
            heading = _move_heading(graph, prev, r)
        rows.append([vp, float(heading), 0.0])
        prev = r
    return rows


def build_submission(
    predictions: Sequence[Prediction], task: str, episodes: Mapping[str, SubmissionEpisode], graphs: Mapping,
    *, missing_obj_id: int | None = None,
) -> list[dict]:
    """Leaderboard records from DUET predictions, validated before they are returned."""
    records = []
    for p in predictions:
        if p.fmt != DUET_FORMAT:
            raise DataError(f"{p.where()}: already in leaderboard format; validate it instead")
        ep = episodes.get(p.instr_id)
        if ep is None:
            raise DataError(f"{p.where()}: unknown instruction id for this {task} split")
        graph = graphs.get(ep.scan)
        if graph is None:
            raise DataError(f"{p.where()}: unknown scan {ep.scan!r} (no navigation graph loaded)")
        rec = {"instr_id": p.instr_id, "trajectory": trajectory_rows(p, ep, graph)}
        if task == "reverie":
            obj = p.pred_objid
            if obj is None:
                if missing_obj_id is None:
                    raise DataError(f"{p.where()}: no predicted object id (pred_objid is missing or null); "
                                    "pass missing_obj_id / --missing-obj-id to fill one in")
                obj = missing_obj_id
            try:
                obj_int = int(obj)
            except (TypeError, ValueError):
                raise DataError(f"{p.where()}: pred_objid {obj!r} is not an integer") from None
            if isinstance(obj, bool) or str(obj_int) != str(obj).strip():
                raise DataError(f"{p.where()}: pred_objid {obj!r} is not an integer")
            rec["predObjId"] = obj_int
        records.append(rec)
    validate_records(records, task, episodes, graphs, source="<submission being written>")
    return records


def write_submission(
    preds_path, out_path, task: str, split: str, data_dir, *, version: str = "v1",
    missing_obj_id: int | None = None, graphs=None,
) -> dict:
    """Convert the DUET prediction file ``preds_path`` into a validated leaderboard file ``out_path``."""
    source = os.fspath(preds_path)
    preds = parse_predictions(read_json(source, "prediction file"), source, fmt=DUET_FORMAT)
    episodes = load_submission_episodes(data_dir, task, split, version=version)
    graphs = _graphs_for(episodes, data_dir, graphs)
    records = build_submission(preds, task, episodes, graphs, missing_obj_id=missing_obj_id)
    write_json_atomic(out_path, records, indent=1)
    return {"records": len(records), "scans": len({episodes[r["instr_id"]].scan for r in records})}
