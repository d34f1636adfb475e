"""Per-episode navigation metrics, exactly as the original evaluators compute them (EVAL_SPEC §3).

Every function works on a scan's all-pairs shortest-distance matrix ``distances`` (float64, (N, N))
and on paths given as integer row indices into it, so the metrics do not depend on how the graph
was built. Python floats / numpy reductions are used in the same order as the original code
(DUET ``r2r/env.py`` ``_eval_item``, ``utils/ops`` ``cal_dtw`` / ``cal_cls``; Matterport3DSimulator
``tasks/R2R/eval.py``), so results agree to the last few ulps.

Names:
* ``spl``          the DUET/HAMT definition: success * L_gt / max(TL, L_gt, 0.01), L_gt = length of the gt path.
* ``spl_official`` the official ``eval.py`` definition: sp / max(TL, sp) if NE < 3 else 0,
  sp = shortest distance from the gt start to the gt goal.
"""
from __future__ import annotations

from typing import Iterable, Mapping, Sequence

import numpy as np

ERROR_MARGIN = 3.0  # metres; every threshold of the original code, compared with a strict '<'

# Per-episode R2R keys in the order DUET's _eval_item fills them, then our extra official SPL.
R2R_EPISODE_KEYS = (
    "nav_error", "oracle_error", "action_steps", "trajectory_steps", "trajectory_lengths",
    "success", "spl", "oracle_success", "DTW", "nDTW", "SDTW", "CLS", "spl_official",
)
# DUET's REVERIE keys, then what REVERIE's official eval_release.py adds (errors w.r.t. the gt end, which
# it records but does not report) and the official-definition SPL / RGSPL.
REVERIE_EPISODE_KEYS = (
    "action_steps", "trajectory_steps", "trajectory_lengths", "success", "oracle_success", "spl",
    "rgs", "rgspl", "nav_error", "oracle_error", "spl_official", "rgspl_official",
)


def path_length(distances: np.ndarray, path: Sequence[int]) -> float:
    """Sum of d(path[k], path[k+1]) as ``np.sum`` of the list does it (DUET/HAMT ``trajectory_lengths``)."""
    p = np.asarray(path, dtype=np.int64)
    return float(np.sum(distances[p[:-1], p[1:]]))


def path_length_sequential(distances: np.ndarray, path: Sequence[int]) -> float:
    """The same sum accumulated left to right in Python floats, as the official ``eval.py`` does."""
    total = 0.0
    for a, b in zip(path[:-1], path[1:]):
        total += float(distances[a, b])
    return total


def nearest_index(distances: np.ndarray, goal: int, path: Sequence[int]) -> int:
    """First element of ``path`` with the smallest distance to ``goal`` (``_get_nearest``: strict '<')."""
    row = distances[np.asarray(path, dtype=np.int64), goal]
    return int(path[int(np.argmin(row))])  # argmin returns the first minimum, like the strict '<' loop


def dtw_scores(
    distances: np.ndarray,
    prediction: Sequence[int],
    reference: Sequence[int],
    success: float | None = None,
    threshold: float = ERROR_MARGIN,
) -> dict[str, float]:
    """DTW, nDTW = exp(-DTW / (threshold * len(reference))) and SDTW = success * nDTW (``cal_dtw``).

    ``len(reference)`` counts gt nodes, not metres. ``success`` is the episode's SR when given
    (DUET passes it); otherwise it is recomputed from the end points, as ``cal_dtw`` does.
    """
    n, m = len(prediction), len(reference)
    if n == 0 or m == 0:
        raise ValueError("DTW needs a non-empty prediction and reference")
    cost = distances[np.ix_(np.asarray(prediction, np.int64), np.asarray(reference, np.int64))].tolist()
    inf = float("inf")
    prev = [0.0] + [inf] * m  # row i-1 of the (n+1) x (m+1) matrix; DTW[0][0] = 0, other borders inf
    for i in range(1, n + 1):
        cur = [inf] * (m + 1)
        ci = cost[i - 1]
        for j in range(1, m + 1):
            cur[j] = ci[j - 1] + min(prev[j], cur[j - 1], prev[j - 1])
        prev = cur
    dtw = prev[m]
    ndtw = float(np.exp(-dtw / (threshold * m)))
    if success is None:
        success = float(distances[prediction[-1], reference[-1]] < threshold)
    return {"DTW": float(dtw), "nDTW": ndtw, "SDTW": float(success * ndtw)}


def cls_score(
    distances: np.ndarray, prediction: Sequence[int], reference: Sequence[int],
    threshold: float = ERROR_MARGIN,
) -> float:
    """Coverage weighted by length score (``cal_cls``)."""
    pred = np.asarray(prediction, np.int64)
    ref = np.asarray(reference, np.int64)
    # coverage = mean over gt nodes u of exp(-min_v d(u, v) / threshold)
    nearest = distances[np.ix_(ref, pred)].min(axis=1)
    coverage = np.mean([np.exp(-float(x) / threshold) for x in nearest])
    expected = coverage * path_length(distances, ref)
    score = expected / (expected + np.abs(expected - path_length(distances, pred)))
    return float(coverage * score)


def r2r_episode_scores(
    distances: np.ndarray,
    path: Sequence[int],
    gt_path: Sequence[int],
    action_steps: int | None = None,
    *,
    official_length: bool = False,
) -> dict[str, float]:
    """All R2R metrics of one episode; keys as the original (``R2R_EPISODE_KEYS``).

    ``path`` is the flat predicted viewpoint list (DUET: ``sum(trajectory, [])``; leaderboard/HAMT:
    the first column), ``action_steps`` the number of agent actions (DUET: ``len(trajectory) - 1``;
    defaults to ``len(path) - 1``). ``official_length`` accumulates TL left to right as ``eval.py``.
    The caller guarantees ``path[0] == gt_path[0]`` (the original asserts it).
    """
    path = [int(p) for p in path]
    gt_path = [int(g) for g in gt_path]
    goal = gt_path[-1]
    scores: dict[str, float] = {}
    scores["nav_error"] = float(distances[path[-1], goal])
    scores["oracle_error"] = float(distances[nearest_index(distances, goal, path), goal])
    scores["action_steps"] = int(len(path) - 1 if action_steps is None else action_steps)
    scores["trajectory_steps"] = len(path) - 1
    tl = path_length_sequential(distances, path) if official_length else path_length(distances, path)
    scores["trajectory_lengths"] = tl
    gt_length = path_length(distances, gt_path)
    success = float(scores["nav_error"] < ERROR_MARGIN)
    scores["success"] = success
    scores["spl"] = success * gt_length / max(tl, gt_length, 0.01)
    scores["oracle_success"] = float(scores["oracle_error"] < ERROR_MARGIN)
    scores.update(dtw_scores(distances, path, gt_path, success, ERROR_MARGIN))
    scores["CLS"] = cls_score(distances, path, gt_path, ERROR_MARGIN)
    scores["spl_official"] = official_spl(success, tl, float(distances[gt_path[0], goal]))
    return scores


def official_spl(success: float, trajectory_length: float, shortest: float) -> float:
    """``eval.py``: sp / max(length, sp) on success, else 0."""
    if not success:
        return 0.0
    denom = max(trajectory_length, shortest)
    if denom == 0.0:
        # start == goal and the agent never moved: eval.py would divide 0 by 0. No R2R/REVERIE
        # val episode has this; refuse rather than invent a value.
        raise ValueError("SPL undefined: the shortest path and the trajectory both have length 0")
    return shortest / denom


def reverie_episode_scores(
    distances: np.ndarray,
    path: Sequence[int],
    gt_path: Sequence[int],
    goal_rows: Iterable[int],
    pred_objid,
    gt_objid,
    action_steps: int | None = None,
    *,
    official_length: bool = False,
) -> dict[str, float]:
    """REVERIE metrics of one episode (DUET ``reverie/env.py`` ``_eval_item``).

    Success = stopping at a goal viewpoint (one where the target object is visible, ``goal_rows``);
    RGS = ``str(pred_objid) == str(gt_objid)``; RGSPL = RGS x the SPL path-length factor.
    ``spl_official`` is REVERIE ``eval_release.py``'s sp / max(TL, sp) on success (sp = d(start, gt end));
    that script has no RGS, ``rgspl_official`` applies the same factor to RGS.
    """
    path = [int(p) for p in path]
    gt_path = [int(g) for g in gt_path]
    goals = set(int(g) for g in goal_rows)
    if not goals:
        raise ValueError("REVERIE episode without goal viewpoints")
    scores: dict[str, float] = {}
    scores["action_steps"] = int(len(path) - 1 if action_steps is None else action_steps)
    scores["trajectory_steps"] = len(path) - 1
    tl = path_length_sequential(distances, path) if official_length else path_length(distances, path)
    scores["trajectory_lengths"] = tl
    gt_length = path_length(distances, gt_path)
    success = float(path[-1] in goals)
    scores["success"] = success
    scores["oracle_success"] = float(any(p in goals for p in path))
    factor = gt_length / max(tl, gt_length, 0.01)
    scores["spl"] = success * factor
    rgs = float(str(pred_objid) == str(gt_objid))
    scores["rgs"] = rgs
    scores["rgspl"] = rgs * factor
    scores["nav_error"] = float(distances[path[-1], gt_path[-1]])
    scores["oracle_error"] = float(distances[nearest_index(distances, gt_path[-1], path), gt_path[-1]])
    shortest = float(distances[gt_path[0], gt_path[-1]])
    scores["spl_official"] = official_spl(success, tl, shortest)
    scores["rgspl_official"] = official_spl(rgs, tl, shortest)
    return scores


# ---------------------------------------------------------------------------------------------
# Aggregates


def _mean(values) -> float:
    return float(np.mean(values))


def r2r_summary(metrics: Mapping[str, Sequence[float]]) -> dict[str, float]:
    """DUET's ``eval_metrics`` averages: sr, oracle_sr, spl, nDTW, SDTW, CLS are x100."""
    return {
        "action_steps": _mean(metrics["action_steps"]),
        "steps": _mean(metrics["trajectory_steps"]),
        "lengths": _mean(metrics["trajectory_lengths"]),
        "nav_error": _mean(metrics["nav_error"]),
        "oracle_error": _mean(metrics["oracle_error"]),
        "sr": _mean(metrics["success"]) * 100,
        "oracle_sr": _mean(metrics["oracle_success"]) * 100,
        "spl": _mean(metrics["spl"]) * 100,
        "nDTW": _mean(metrics["nDTW"]) * 100,
        "SDTW": _mean(metrics["SDTW"]) * 100,
        "CLS": _mean(metrics["CLS"]) * 100,
    }


def r2r_official_summary(metrics: Mapping[str, Sequence[float]]) -> dict[str, float]:
    """The official ``eval.py`` ``score_summary`` (fractions, not x100)."""
    n = len(metrics["nav_error"])
    summary = {
        "length": float(np.average(metrics["trajectory_lengths"])),
        "nav_error": float(np.average(metrics["nav_error"])),
        "oracle success_rate": sum(1 for e in metrics["oracle_error"] if e < ERROR_MARGIN) / n,
        "success_rate": sum(1 for e in metrics["nav_error"] if e < ERROR_MARGIN) / n,
        "spl": float(np.average(metrics["spl_official"])),
    }
    if not summary["spl"] <= summary["success_rate"]:  # eval.py asserts this
        raise AssertionError(f"spl {summary['spl']} > success_rate {summary['success_rate']}")
    return summary


def reverie_summary(metrics: Mapping[str, Sequence[float]]) -> dict[str, float]:
    """DUET REVERIE ``eval_metrics`` averages (sr, oracle_sr, spl, rgs, rgspl x100), plus the
    official-definition SPL / RGSPL under distinct names."""
    return {
        "action_steps": _mean(metrics["action_steps"]),
        "steps": _mean(metrics["trajectory_steps"]),
        "lengths": _mean(metrics["trajectory_lengths"]),
        "sr": _mean(metrics["success"]) * 100,
        "oracle_sr": _mean(metrics["oracle_success"]) * 100,
        "spl": _mean(metrics["spl"]) * 100,
        "rgs": _mean(metrics["rgs"]) * 100,
        "rgspl": _mean(metrics["rgspl"]) * 100,
        "spl_official": _mean(metrics["spl_official"]) * 100,
        "rgspl_official": _mean(metrics["rgspl_official"]) * 100,
    }


def reverie_official_summary(metrics: Mapping[str, Sequence[float]]) -> dict[str, float]:
    """REVERIE ``eval_release.py`` ``score_summary`` (fractions), plus RGS / RGSPL, which it leaves out."""
    n = len(metrics["success"])
    return {
        "length": float(np.average(metrics["trajectory_lengths"])),
        "nav_error": float(np.average(metrics["nav_error"])),
        "success_rate": float(sum(metrics["success"])) / n,
        "oracle success_rate": float(sum(metrics["oracle_success"])) / n,
        "spl": float(np.average(metrics["spl_official"])),
        "rgs": float(sum(metrics["rgs"])) / n,
        "rgspl": float(np.average(metrics["rgspl_official"])),
    }
