"""Per-episode metrics: the original code's recorded outputs (duet_tiny) and hand-computed toy cases."""
import json
import math

import numpy as np
import pytest

from imaginejax.eval import metrics as M
from imaginejax.eval.evaluator import GroundTruth, R2REvaluator, ReverieEvaluator, parse_predictions

TOL = 1e-9


@pytest.fixture(scope="module")
def tiny(data_dir):
    with open(data_dir / "eval" / "duet_tiny_metrics.json") as f:
        return json.load(f)


@pytest.fixture(scope="module")
def tiny_graphs(data_dir):
    from imaginejax.env.graphs import load_graphs

    return load_graphs(data_dir / "eval" / "connectivity", ["8194nk5LbLH", "zsNo4HB9uLZ"])


@pytest.mark.parametrize("run", ["teacher", "argmax"])
def test_recorded_eval_item_outputs(tiny, tiny_graphs, run):
    """Every metric of the real R2RNavBatch._eval_item on the recorded rollouts, to <= 1e-9."""
    gt = [GroundTruth(it["instr_id"], it["scan"], tuple(it["path"])) for it in tiny["r2r"]["items"]]
    evaluator = R2REvaluator(gt, tiny_graphs)
    recorded = tiny["r2r"]["runs"][run]
    result = evaluator.evaluate(parse_predictions(recorded["trajectories"], run))
    assert result.per_episode["instr_id"] == [t["instr_id"] for t in recorded["trajectories"]]
    n_checked = 0
    for i, instr_id in enumerate(result.per_episode["instr_id"]):
        expected = recorded["metrics"][instr_id]
        assert set(expected) <= set(result.per_episode)
        for key, value in expected.items():
            assert abs(result.per_episode[key][i] - value) <= TOL, (run, instr_id, key)
            n_checked += 1
    assert n_checked == 3 * 12
    # DUET's summary from these per-episode values (sr etc. x100)
    s = result.summary
    assert s["sr"] == pytest.approx(100 * np.mean([m["success"] for m in recorded["metrics"].values()]), abs=TOL)
    assert s["steps"] == pytest.approx(np.mean([m["trajectory_steps"] for m in recorded["metrics"].values()]),
                                       abs=TOL)


def test_metric_cases(tiny, tiny_graphs):
    """The hand-made metric cases of the fixture (exact, stop at start, overshoot, detour via a jump)."""
    assert [c["name"] for c in tiny["metric_cases"]] == ["exact", "stop_at_start", "overshoot_back", "detour"]
    for case in tiny["metric_cases"]:
        evaluator = R2REvaluator([GroundTruth("case_0", case["scan"], tuple(case["gt_path"]))], tiny_graphs)
        preds = parse_predictions([{"instr_id": "case_0", "trajectory": case["pred_trajectory"]}], case["name"])
        result = evaluator.evaluate(preds)
        for key, value in case["scores"].items():
            assert abs(result.per_episode[key][0] - value) <= TOL, (case["name"], key)


def test_reverie_recorded_rollout(tiny, tiny_graphs):
    """REVERIE teacher rollout of the fixture: the goal set is the item's end_vps. The teacher follows
    the gt path (item 0: success; items 1, 2 overshoot and come back to the start), the grounding
    head's random predictions never name the target."""
    items = tiny["reverie"]["items"]
    gt = [GroundTruth(it["instr_id"], it["scan"], tuple(it["path"]), obj_id=str(it["objId"]),
                      goal_viewpoints=tuple(it["end_vps"])) for it in items]
    evaluator = ReverieEvaluator(gt, tiny_graphs)
    trajs = tiny["reverie"]["runs"]["teacher"]["trajectories"]
    res = evaluator.evaluate(parse_predictions(trajs, "reverie.teacher")).per_episode
    for i, (it, traj) in enumerate(zip(items, trajs)):
        g = tiny_graphs[it["scan"]]
        path = [v for step in traj["path"] for v in step]
        success = float(path[-1] in it["end_vps"])
        tl = sum(g.distance(a, b) for a, b in zip(path[:-1], path[1:]))
        gt_len = sum(g.distance(a, b) for a, b in zip(it["path"][:-1], it["path"][1:]))
        assert res["success"][i] == success
        assert res["oracle_success"][i] == 1.0  # every teacher path passes the gt end
        assert res["trajectory_lengths"][i] == pytest.approx(tl, abs=TOL)
        assert res["spl"][i] == pytest.approx(success * gt_len / max(tl, gt_len, 0.01), abs=TOL)
        assert res["rgs"][i] == float(str(traj["pred_objid"]) == str(it["objId"])) == 0.0
        assert res["action_steps"][i] == len(traj["path"]) - 1
        assert res["trajectory_steps"][i] == len(path) - 1
    assert res["success"] == [1.0, 0.0, 0.0]


# ---------------------------------------------------------------------------------------------
# Hand-computed cases on a toy metric space

LINE = np.array([[0.0, 1.0, 3.0], [1.0, 0.0, 2.0], [3.0, 2.0, 0.0]])  # path graph 0 -1- 1 -2- 2


def test_toy_line_by_hand():
    s = M.r2r_episode_scores(LINE, [0, 1], [0, 1, 2])
    assert s["nav_error"] == 2.0 and s["oracle_error"] == 2.0 and s["success"] == 1.0
    assert s["trajectory_lengths"] == 1.0 and s["trajectory_steps"] == 1 and s["action_steps"] == 1
    # DTW matrix rows (p0: 0 1 4), (p1: 1 0 2)  -> DTW = 2
    assert s["DTW"] == 2.0
    assert s["nDTW"] == pytest.approx(math.exp(-2.0 / 9.0), abs=1e-15)
    assert s["SDTW"] == s["nDTW"]
    c = (2.0 + math.exp(-2.0 / 3.0)) / 3.0
    assert s["CLS"] == pytest.approx(c * (3 * c) / (3 * c + abs(3 * c - 1.0)), abs=1e-15)
    assert s["spl"] == 1.0 and s["spl_official"] == 1.0  # L_gt = 3 = TL bound, sp = 3


def test_spl_definitions_differ_only_off_shortest_gt():
    # triangle 0-1 (1), 1-2 (1), 0-2 (1.5): the gt path 0,1,2 (2 m) is not the shortest (1.5 m)
    d = np.array([[0.0, 1.0, 1.5], [1.0, 0.0, 1.0], [1.5, 1.0, 0.0]])
    along_gt = M.r2r_episode_scores(d, [0, 1, 2], [0, 1, 2])
    assert along_gt["spl"] == 1.0  # DUET/HAMT: L_gt / max(TL, L_gt)
    assert along_gt["spl_official"] == 0.75  # eval.py: sp / max(TL, sp) = 1.5 / 2
    shortcut = M.r2r_episode_scores(d, [0, 2], [0, 1, 2])
    assert shortcut["spl"] == 1.0 and shortcut["spl_official"] == 1.0
    failed = M.r2r_episode_scores(np.array([[0.0, 5.0], [5.0, 0.0]]), [0], [0, 1])
    assert failed["success"] == 0.0 and failed["spl"] == 0.0 and failed["spl_official"] == 0.0
    assert failed["trajectory_lengths"] == 0.0 and failed["CLS"] > 0


def test_threshold_is_strict_and_oracle_takes_first_minimum():
    d = np.array([[0.0, 3.0, 1.0], [3.0, 0.0, 3.0], [1.0, 3.0, 0.0]])
    s = M.r2r_episode_scores(d, [0, 2, 0], [0, 1])
    assert s["nav_error"] == 3.0 and s["success"] == 0.0  # 3.0 is not < 3.0
    assert s["oracle_error"] == 3.0 and s["oracle_success"] == 0.0
    assert M.nearest_index(d, 1, [2, 0, 2]) == 2  # ties: the first element of the path wins
    assert M.nearest_index(d, 0, [1, 2, 0, 0]) == 0


def test_official_length_is_a_left_to_right_sum():
    rng = np.random.default_rng(0)
    w = rng.uniform(0.1, 5.0, (12, 12))
    d = w + w.T
    np.fill_diagonal(d, 0)
    path = list(range(12)) + list(range(11, -1, -1))
    seq = 0.0
    for a, b in zip(path[:-1], path[1:]):
        seq += d[a, b]
    assert M.path_length_sequential(d, path) == seq
    assert M.path_length(d, path) == float(np.sum([d[a, b] for a, b in zip(path[:-1], path[1:])]))


def test_reverie_scores_by_hand():
    d = np.array([[0.0, 2.0, 4.0], [2.0, 0.0, 2.0], [4.0, 2.0, 0.0]])
    s = M.reverie_episode_scores(d, [0, 1, 2, 1], [0, 1, 2], [2], pred_objid=7, gt_objid="7")
    assert s["success"] == 0.0 and s["oracle_success"] == 1.0
    assert s["rgs"] == 1.0 and s["rgspl"] == pytest.approx(4.0 / 6.0)
    assert s["spl"] == 0.0 and s["spl_official"] == 0.0 and s["rgspl_official"] == pytest.approx(4.0 / 6.0)
    assert s["nav_error"] == 2.0 and s["oracle_error"] == 0.0  # w.r.t. the gt end (eval_release.py)
    s = M.reverie_episode_scores(d, [0, 1, 2], [0, 1, 2], [1, 2], pred_objid=None, gt_objid=7)
    assert s["success"] == 1.0 and s["spl"] == 1.0 and s["rgs"] == 0.0 and s["rgspl"] == 0.0


def test_summaries_scale_as_the_original_prints():
    per = {k: [] for k in M.R2R_EPISODE_KEYS}
    for s in (M.r2r_episode_scores(LINE, [0, 1], [0, 1, 2]), M.r2r_episode_scores(LINE, [0], [0, 1, 2])):
        for k in M.R2R_EPISODE_KEYS:
            per[k].append(s[k])
    duet = M.r2r_summary(per)
    assert duet["sr"] == 50.0 and duet["oracle_sr"] == 50.0 and duet["spl"] == 50.0
    assert duet["nav_error"] == 2.5 and duet["lengths"] == 0.5 and duet["steps"] == 0.5
    assert duet["nDTW"] == pytest.approx(100 * np.mean(per["nDTW"]))
    official = M.r2r_official_summary(per)
    assert official == {"length": 0.5, "nav_error": 2.5, "oracle success_rate": 0.5, "success_rate": 0.5,
                        "spl": 0.5}
