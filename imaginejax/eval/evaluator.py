"""The R2R and REVERIE evaluators: ground truth, prediction files, per-episode metrics, summaries.

Two modes (EVAL_SPEC §3):
* ``official=False`` (DUET/HAMT ``eval_metrics``): scores exactly the predictions given, every
  prediction must match a ground-truth episode; jumps between non-adjacent viewpoints are allowed
  (DUET moves along its map's shortest paths and the distance matrix is used).
* ``official=True`` (Matterport3DSimulator ``tasks/R2R/eval.py`` / REVERIE ``eval_release.py``):
  every instruction id of the split must be present (R2R: ``{path_id}_{j}``, j = 0, 1, 2; REVERIE:
  every j), every move between distinct viewpoints must be a graph edge (R2R eval.py raises; REVERIE's
  script does not check, we do, as its leaderboard needs valid moves), TL is accumulated left to
  right, and the official summary (fractions) is returned as well.

Both modes refuse duplicate ids, unknown ids, unknown viewpoints and a trajectory that does not
start at the gt start, with a DataError naming the file and the record.
"""
from __future__ import annotations

import numbers
import os
import re
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence


from imaginejax.data.reverie import load_obj2vps
from imaginejax.env.graphs import load_graphs
from imaginejax.errors import DataError
from imaginejax.jsonio import read_json
from imaginejax.eval import metrics as M

R2R_SPLITS = ("train", "val_seen", "val_unseen", "test")
_SPLIT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
REVERIE_SPLITS = ("train", "val_seen", "val_unseen", "test")
R2R_INSTRUCTIONS_PER_PATH = 3  # the official Evaluation builds '%d_%d' % (path_id, i) for i in range(3)

DUET_FORMAT = "duet"  # trajectory = list of per-step viewpoint lists
LEADERBOARD_FORMAT = "leaderboard"  # trajectory = [[viewpoint, heading, elevation], ...]


# ---------------------------------------------------------------------------------------------
# JSON reading


# ---------------------------------------------------------------------------------------------
# Ground truth


@dataclass(frozen=True)
class GroundTruth:
    """One evaluated instruction: its scan, gt viewpoint path and (REVERIE) target object."""

    instr_id: str
    scan: str
    path: tuple[str, ...]
    heading: float = 0.0
    obj_id: str | None = None  # REVERIE target object id (as a string, the original compares str())
    goal_viewpoints: tuple[str, ...] = ()  # REVERIE: viewpoints where the target is visible
    source: str = ""


def _record_error(source: str, k: int, msg: str) -> DataError:
    return DataError(f"{source}: record {k}: {msg}")


def _check_str_list(source, k, item, key, min_len=1):
    value = item.get(key)
    if not isinstance(value, list) or len(value) < min_len or not all(isinstance(v, str) for v in value):
        raise _record_error(source, k, f"{key!r} must be a list of >= {min_len} strings, got {value!r:.80}")
    return value


def _heading(source, k, item) -> float:
    heading = item.get("heading", 0.0)
    if not is_real_number(heading):
        raise _record_error(source, k, f"'heading' must be a number, got {heading!r}")
    return float(heading)


def r2r_annotation_file(data_dir, split: str) -> str:
    """DATA/R2R/R2R_{split}.json: a public split (R2R_SPLITS) or one of your own in the same layout (new
    instructions); a missing file is a DataError naming it when it is read."""
    if not isinstance(split, str) or not _SPLIT_NAME.fullmatch(split):
        raise DataError(f"R2R split {split!r}: a split name is a file-name part (letters, digits, '_', '.', '-'), "
                        f"e.g. one of {R2R_SPLITS}")
    return os.path.join(os.fspath(data_dir), "R2R", f"R2R_{split}.json")


def load_r2r_ground_truth(data_dir, split: str, *, official: bool = False) -> list[GroundTruth]:
    """R2R episodes of ``split`` that the evaluator scores.

    DUET mode: instructions j <= 2 of paths with ``len(path) > 1`` (``construct_instrs`` +
    ``_get_gt_trajs``). Official mode: ``{path_id}_{j}`` for j in 0..2 of every path; a path without a
    gt trajectory (the test split) cannot be evaluated locally and is an error.
    """
    source = r2r_annotation_file(data_dir, split)
    data = read_json(source, "R2R annotation file")
    if not isinstance(data, list):
        raise DataError(f"{source}: expected a JSON list of R2R paths")
    out: list[GroundTruth] = []
    seen: dict[str, int] = {}
    for k, item in enumerate(data):
        if not isinstance(item, dict):
            raise _record_error(source, k, "not a JSON object")
        path_id = item.get("path_id")
        if not isinstance(path_id, int) or isinstance(path_id, bool):
            raise _record_error(source, k, f"'path_id' must be an int, got {path_id!r}")
        scan = item.get("scan")
        if not isinstance(scan, str):
            raise _record_error(source, k, f"'scan' must be a string (path_id {path_id})")
        path = _check_str_list(source, k, item, "path")
        instructions = item.get("instructions")
        if not isinstance(instructions, list):
            raise _record_error(source, k, f"'instructions' must be a list (path_id {path_id})")
        heading = _heading(source, k, item)
        if official:
            if len(path) < 2:
                raise _record_error(
                    source, k, f"path_id {path_id} has no ground-truth trajectory (only the start "
                    f"viewpoint): split {split!r} cannot be scored locally; validate a submission instead")
            n_instr = R2R_INSTRUCTIONS_PER_PATH
        else:
            if len(path) <= 1:  # DUET _get_gt_trajs keeps only len(path) > 1
                continue
            n_instr = min(len(instructions), R2R_INSTRUCTIONS_PER_PATH)
        for j in range(n_instr):
            instr_id = f"{path_id}_{j}"
            if instr_id in seen:
                raise _record_error(source, k, f"duplicate instruction id {instr_id!r} (also record {seen[instr_id]})")
            seen[instr_id] = k
            out.append(GroundTruth(instr_id, scan, tuple(path), heading, source=source))
    if not out:
        raise DataError(f"{source}: no episode with a ground-truth path to evaluate")
    return out


def reverie_annotation_file(data_dir, split: str, version: str = "v1") -> str:
    if split not in REVERIE_SPLITS:
        raise DataError(f"unknown REVERIE split {split!r}; expected one of {REVERIE_SPLITS}")
    if version not in ("v1", "v2"):
        raise DataError(f"unknown REVERIE version {version!r}; expected 'v1' or 'v2'")
    return os.path.join(os.fspath(data_dir), "REVERIE", f"data_{version}", f"REVERIE_{split}.json")


def load_reverie_ground_truth(
    data_dir, split: str, *, version: str = "v1", bbox_file=None, obj2vps=None,
) -> list[GroundTruth]:
    """REVERIE episodes: ``instr_id = f"{id}_{j}"`` for every instruction j (``id`` =
    ``"{path_id}_{objId}"``), goal viewpoints from BBoxes.json. Items without ``objId`` (test)
    cannot be scored locally."""
    source = reverie_annotation_file(data_dir, split, version)
    data = read_json(source, "REVERIE annotation file")
    if not isinstance(data, list):
        raise DataError(f"{source}: expected a JSON list of REVERIE items")
    if obj2vps is None:
        bbox_file = bbox_file or os.path.join(os.fspath(data_dir), "REVERIE", "BBoxes.json")
        obj2vps = load_obj2vps(bbox_file)
    out: list[GroundTruth] = []
    seen: dict[str, int] = {}
    for k, item in enumerate(data):
        if not isinstance(item, dict):
            raise _record_error(source, k, "not a JSON object")
        scan = item.get("scan")
        if not isinstance(scan, str):
            raise _record_error(source, k, "'scan' must be a string")
        if item.get("objId") is None:
            raise _record_error(
                source, k, f"item {item.get('id')!r} has no 'objId': split {split!r} cannot be scored "
                "locally; validate a submission instead")
        obj_id = str(item["objId"])
        item_id = item.get("id", f"{item.get('path_id')}_{obj_id}")
        path = _check_str_list(source, k, item, "path")
        goals = obj2vps.get(f"{scan}_{obj_id}")
        if not goals:  # DUET asserts len(goal_viewpoints) > 0
            raise _record_error(source, k, f"item {item_id!r}: object {obj_id} of scan {scan} is visible "
                                "from no viewpoint in BBoxes.json")
        instructions = item.get("instructions")
        if not isinstance(instructions, list) or not instructions:
            raise _record_error(source, k, f"item {item_id!r}: 'instructions' must be a non-empty list")
        for j in range(len(instructions)):
            instr_id = f"{item_id}_{j}"
            if instr_id in seen:
                raise _record_error(source, k, f"duplicate instruction id {instr_id!r} (also record {seen[instr_id]})")
            seen[instr_id] = k
            out.append(GroundTruth(instr_id, scan, tuple(path), _heading(source, k, item),
                                   obj_id, tuple(dict.fromkeys(goals)), source))
    return out


# ---------------------------------------------------------------------------------------------
# Predictions


@dataclass(frozen=True)
class Prediction:
    """One predicted trajectory, flattened to the viewpoint list the evaluators use."""

    instr_id: str
    path: tuple[str, ...]  # DUET: sum(trajectory, []); leaderboard: first column of the rows
    action_steps: int  # DUET: len(trajectory) - 1; leaderboard: len(rows) - 1
    pred_objid: object = None  # REVERIE (DUET 'pred_objid' or leaderboard 'predObjId')
    has_objid: bool = False
    record: int = -1
    source: str = "<predictions>"
    fmt: str = DUET_FORMAT
    rows: tuple = field(default=(), repr=False)  # leaderboard rows (viewpoint, heading, elevation)

    def where(self) -> str:
        return f"{self.source}: record {self.record} (instr_id {self.instr_id!r})"


def is_real_number(x) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def _step_format(step) -> str | None:
    """'leaderboard' for a [viewpoint, heading, elevation] row, 'duet' for a viewpoint list."""
    if not isinstance(step, (list, tuple)) or not step:
        return None
    if len(step) == 3 and isinstance(step[0], str) and is_real_number(step[1]) and is_real_number(step[2]):
        return LEADERBOARD_FORMAT
    if all(isinstance(v, str) for v in step):
        return DUET_FORMAT
    return None


def parse_predictions(records, source: str = "<predictions>", fmt: str | None = None) -> list[Prediction]:
    """Parse a prediction list in DUET or leaderboard format (auto-detected; one format per file).

    Each record: ``{"instr_id": str, "trajectory": [...]}`` (DUET's rollout dicts with ``"path"``
    instead of ``"trajectory"`` are accepted too), REVERIE adds ``"pred_objid"`` / ``"predObjId"``.
    """
    if not isinstance(records, list):
        raise DataError(f"{source}: expected a JSON list of {{'instr_id', 'trajectory'}} records")
    if fmt not in (None, DUET_FORMAT, LEADERBOARD_FORMAT):
        raise ValueError(f"unknown prediction format {fmt!r}")
    preds: list[Prediction] = []
    forced = fmt is not None
    for k, item in enumerate(records):
        if not isinstance(item, dict):
            raise _record_error(source, k, "not a JSON object")
        instr_id = item.get("instr_id")
        if not isinstance(instr_id, str) or not instr_id:
            raise _record_error(source, k, f"'instr_id' must be a non-empty string, got {instr_id!r}")
        keys = [key for key in ("trajectory", "path") if key in item]
        if len(keys) != 1:
            raise _record_error(source, k, f"instr_id {instr_id!r}: needs exactly one of 'trajectory' "
                                f"or 'path', found {keys}")
        traj = item[keys[0]]
        if not isinstance(traj, list) or not traj:
            raise _record_error(source, k, f"instr_id {instr_id!r}: {keys[0]!r} must be a non-empty list")
        step_fmts = [_step_format(s) for s in traj]
        for t, sf in enumerate(step_fmts):
            if sf is None:
                raise _record_error(source, k, f"instr_id {instr_id!r}: step {t} is neither a list of "
                                    f"viewpoint ids nor a [viewpoint, heading, elevation] row: {traj[t]!r:.120}")
        rec_fmt = step_fmts[0]
        if any(sf != rec_fmt for sf in step_fmts):
            raise _record_error(source, k, f"instr_id {instr_id!r}: mixes viewpoint-list steps and "
                                "[viewpoint, heading, elevation] rows")
        if fmt is None:
            fmt = rec_fmt
        elif rec_fmt != fmt:
            raise _record_error(source, k, f"instr_id {instr_id!r} is in {rec_fmt} format, expected "
                                f"{fmt} format (" + ("forced by the caller" if forced else "that of record 0") + ")")
        if fmt == DUET_FORMAT:
            path = tuple(v for step in traj for v in step)
            rows = ()
        else:
            path = tuple(row[0] for row in traj)
            rows = tuple((row[0], float(row[1]), float(row[2])) for row in traj)
        obj_keys = [key for key in ("pred_objid", "predObjId") if key in item]
        if len(obj_keys) > 1:
            raise _record_error(source, k, f"instr_id {instr_id!r}: both 'pred_objid' and 'predObjId'")
        has_obj = bool(obj_keys)
        pred_obj = item[obj_keys[0]] if has_obj else None
        preds.append(Prediction(instr_id, path, len(traj) - 1, pred_obj, has_obj, k, source, fmt, rows))
    return preds


def load_predictions(path) -> list[Prediction]:
    """Read and parse a prediction file (see :func:`parse_predictions`)."""
    source = os.fspath(path)
    return parse_predictions(read_json(source, "prediction file"), source)


# ---------------------------------------------------------------------------------------------
# Evaluators


@dataclass
class EvalResult:
    summary: dict[str, float]  # as the original prints it (DUET: sr, spl ... x100)
    per_episode: dict[str, list]  # {metric: [value per episode]} in prediction order, plus 'instr_id'
    official_summary: dict[str, float] | None = None  # official eval.py score_summary (R2R official mode)
    format: str = DUET_FORMAT


class _Evaluator:
    task = ""
    episode_keys: tuple[str, ...] = ()

    def __init__(self, ground_truth: Iterable[GroundTruth], graphs: Mapping, *, official: bool = False):
        self.gt: dict[str, GroundTruth] = {}
        for g in ground_truth:
            if g.instr_id in self.gt:
                raise DataError(f"{g.source or 'ground truth'}: duplicate instruction id {g.instr_id!r}")
            self.gt[g.instr_id] = g
        self.graphs = graphs
        self.official = official
        # gt paths as rows, checked once: a gt viewpoint missing from the graph is a data error
        self._gt_rows: dict[str, list[int]] = {}
        for g in self.gt.values():
            graph = self._graph(g.scan, g.source or "ground truth", g.instr_id)
            self._gt_rows[g.instr_id] = self._rows(graph, g.path, f"{g.source}: gt of {g.instr_id!r}")

    def _graph(self, scan: str, source: str, instr_id: str):
        graph = self.graphs.get(scan)
        if graph is None:
            raise DataError(f"{source}: instr_id {instr_id!r}: unknown scan {scan!r} (no navigation graph loaded)")
        return graph

    @staticmethod
    def _rows(graph, vps: Sequence[str], where: str) -> list[int]:
        rows = []
        index = graph.index
        for t, vp in enumerate(vps):
            r = index.get(vp)
            if r is None:
                raise DataError(f"{where}: position {t}: viewpoint {vp!r} is not in the navigation graph "
                                f"of scan {graph.scan!r}")
            rows.append(r)
        return rows

    def _check_moves(self, graph, rows: list[int], pred: Prediction) -> None:
        """Official eval.py: consecutive distinct viewpoints must be joined by a graph edge."""
        adj = graph.adjacency
        for t in range(1, len(rows)):
            a, b = rows[t - 1], rows[t]
            if a != b and not adj[a, b]:
                raise DataError(
                    f"{pred.where()}: the trajectory moves from {graph.viewpoints[a]} to "
                    f"{graph.viewpoints[b]} (entries {t - 1}->{t}) but the navigation graph of scan "
                    f"{graph.scan} contains no edge between these viewpoints")

    def _score(self, g: GroundTruth, graph, rows, gt_rows, pred: Prediction) -> dict:
        raise NotImplementedError

    def _summaries(self, per_episode) -> tuple[dict, dict | None]:
        raise NotImplementedError

    def prediction_rows(self, pred: Prediction) -> tuple[GroundTruth, object, list[int]]:
        g = self.gt.get(pred.instr_id)
        if g is None:
            raise DataError(f"{pred.where()}: unknown instruction id (not an evaluated {self.task} episode)")
        graph = self._graph(g.scan, pred.source, pred.instr_id)
        rows = self._rows(graph, pred.path, pred.where())
        if pred.path[0] != g.path[0]:
            raise DataError(f"{pred.where()}: the trajectory starts at {pred.path[0]} but the episode "
                            f"starts at {g.path[0]} (trajectories must include the start position)")
        if self.official:
            self._check_moves(graph, rows, pred)
        return g, graph, rows

    def evaluate(self, predictions: Sequence[Prediction], *, require_all: bool | None = None) -> EvalResult:
        """Score ``predictions``. ``require_all`` (default: True) makes a missing instruction id an
        error; the official mode always requires all of them."""
        if require_all is None:
            require_all = True
        if self.official:
            require_all = True
        seen: dict[str, Prediction] = {}
        for p in predictions:  # record-level id errors first, then completeness
            if p.instr_id in seen:
                raise DataError(f"{p.where()}: duplicate instruction id (also record {seen[p.instr_id].record})")
            if p.instr_id not in self.gt:
                raise DataError(f"{p.where()}: unknown instruction id (not an evaluated {self.task} episode)")
            seen[p.instr_id] = p
        if require_all:
            missing = [i for i in self.gt if i not in seen]
            if missing:
                src = predictions[0].source if predictions else "<predictions>"
                raise DataError(f"{src}: trajectories not provided for {len(missing)} instruction ids, "
                                f"e.g. {missing[:5]}")
        if not predictions:
            raise DataError("no predictions to evaluate")
        per_episode: dict[str, list] = {"instr_id": []}
        for key in self.episode_keys:
            per_episode[key] = []
        for p in predictions:
            g, graph, rows = self.prediction_rows(p)
            try:
                scores = self._score(g, graph, rows, self._gt_rows[p.instr_id], p)
            except ValueError as e:
                raise DataError(f"{p.where()}: {e}") from None
            per_episode["instr_id"].append(p.instr_id)
            for key in self.episode_keys:
                per_episode[key].append(scores[key])
        summary, official_summary = self._summaries(per_episode)
        fmts = {p.fmt for p in predictions}
        return EvalResult(summary, per_episode, official_summary, fmts.pop() if len(fmts) == 1 else "mixed")


class R2REvaluator(_Evaluator):
    """R2R: NE, OE, SR, OSR, TL, SPL (DUET) / spl_official (eval.py), DTW, nDTW, SDTW, CLS, steps."""

    task = "R2R"
    episode_keys = M.R2R_EPISODE_KEYS

    def _score(self, g, graph, rows, gt_rows, pred):
        return M.r2r_episode_scores(graph.distances, rows, gt_rows, pred.action_steps,
                                    official_length=self.official)

    def _summaries(self, per_episode):
        official = M.r2r_official_summary(per_episode) if self.official else None
        return M.r2r_summary(per_episode), official

    @classmethod
    def from_data_dir(cls, data_dir, split: str, *, official: bool = False, graphs=None):
        gt = load_r2r_ground_truth(data_dir, split, official=official)
        if graphs is None:
            graphs = load_graphs(os.path.join(os.fspath(data_dir), "connectivity"),
                                 sorted({g.scan for g in gt}))
        return cls(gt, graphs, official=official)


class ReverieEvaluator(_Evaluator):
    """REVERIE: SR, OSR, SPL, RGS, RGSPL (DUET definitions; *_official with the eval.py path factor)."""

    task = "REVERIE"
    episode_keys = M.REVERIE_EPISODE_KEYS

    def __init__(self, ground_truth, graphs, *, official: bool = False):
        super().__init__(ground_truth, graphs, official=official)
        self._goal_rows = {}
        for g in self.gt.values():
            graph = self.graphs[g.scan]
            # Predicted paths only hold graph nodes (anything else is refused), so a goal viewpoint
            # outside the graph can never be reached and comparing rows equals comparing ids.
            self._goal_rows[g.instr_id] = [graph.index[v] for v in g.goal_viewpoints if v in graph.index]

    def prediction_rows(self, pred):
        g, graph, rows = super().prediction_rows(pred)
        if self.official and not pred.has_objid:
            raise DataError(f"{pred.where()}: no 'predObjId'")
        return g, graph, rows

    def _score(self, g, graph, rows, gt_rows, pred):
        return M.reverie_episode_scores(graph.distances, rows, gt_rows, self._goal_rows[g.instr_id],
                                        pred.pred_objid, g.obj_id, pred.action_steps,
                                        official_length=self.official)

    def _summaries(self, per_episode):
        official = M.reverie_official_summary(per_episode) if self.official else None
        return M.reverie_summary(per_episode), official

    @classmethod
    def from_data_dir(cls, data_dir, split: str, *, official: bool = False, version: str = "v1",
                      graphs=None, bbox_file=None):
        gt = load_reverie_ground_truth(data_dir, split, version=version, bbox_file=bbox_file)
        if graphs is None:
            graphs = load_graphs(os.path.join(os.fspath(data_dir), "connectivity"),
                                 sorted({g.scan for g in gt}))
        return cls(gt, graphs, official=official)


def shortest_path_predictions(evaluator: _Evaluator, fmt: str = DUET_FORMAT) -> list[Prediction]:
    """The shortest-path agent: for every episode, the graph's shortest path from start to goal
    (REVERIE: to the gt path's end), stopping there and naming the target object."""
    preds = []
    for k, g in enumerate(evaluator.gt.values()):
        graph = evaluator.graphs[g.scan]
        vps = tuple(graph.shortest_path(g.path[0], g.path[-1]))
        steps = len(vps) - 1
        preds.append(Prediction(g.instr_id, vps, steps, g.obj_id, g.obj_id is not None, k,
                                "<shortest-path agent>", fmt))
    return preds
