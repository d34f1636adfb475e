"""Evaluator on the in-repo R2R / REVERIE excerpt: shortest-path agent, formats, bad input, CLI."""
import json
import os
import pathlib
import time

import pytest

from imaginejax.cli import main as cli_main
from imaginejax.errors import DataError
from imaginejax.eval.evaluator import (
    LEADERBOARD_FORMAT, Prediction, R2REvaluator, ReverieEvaluator, load_predictions, load_r2r_ground_truth,
    parse_predictions, shortest_path_predictions)

SHARED_DATA = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data"  # ../shared/data beside the repo


@pytest.fixture(scope="module")
def eval_dir(data_dir):
    return data_dir / "eval"


@pytest.fixture(scope="module")
def r2r(eval_dir):
    return R2REvaluator.from_data_dir(eval_dir, "val_unseen")


@pytest.fixture(scope="module")
def r2r_official(eval_dir):
    return R2REvaluator.from_data_dir(eval_dir, "val_unseen", official=True)


@pytest.fixture(scope="module")
def reverie(eval_dir):
    return ReverieEvaluator.from_data_dir(eval_dir, "val_unseen")


def _duet_records(preds):
    # DUET style: start step, then one step per move except that the last three moves are one jump
    out = []
    for p in preds:
        steps = [[p.path[0]]] + [[v] for v in p.path[1:]]
        if len(steps) > 4:
            steps = steps[:-3] + [sum(steps[-3:], [])]
        rec = {"instr_id": p.instr_id, "trajectory": steps}
        if p.has_objid:
            rec["pred_objid"] = int(p.pred_objid)
        out.append(rec)
    return out


def _leaderboard_records(preds):
    return [{"instr_id": p.instr_id, "trajectory": [[v, 0.5, 0.0] for v in p.path]} for p in preds]


def test_ground_truth_ids(eval_dir, r2r):
    gt = load_r2r_ground_truth(eval_dir, "val_unseen")
    assert len(gt) == 90 and len(r2r.gt) == 90  # 30 paths x instructions 0..2
    assert {g.instr_id.rsplit("_", 1)[1] for g in gt} == {"0", "1", "2"}


def test_shortest_path_agent_scores_sr100_spl1(r2r, r2r_official):
    for ev in (r2r, r2r_official):
        res = ev.evaluate(shortest_path_predictions(ev))
        assert res.summary["sr"] == 100.0 and res.summary["spl"] == 100.0
        assert res.summary["nav_error"] == 0.0 and res.summary["oracle_sr"] == 100.0
        assert all(v == 1.0 for v in res.per_episode["spl_official"])
    assert res.official_summary["success_rate"] == 1.0 and res.official_summary["spl"] == 1.0


def test_gt_following_agent_separates_the_two_spl(r2r_official):
    """Paths 5476 and 1404 (X7HyMhZNoso) have a gt path longer than the shortest path: walking it
    gives DUET SPL 1 but official SPL = shortest / gt length < 1."""
    preds = [Prediction(g.instr_id, g.path, len(g.path) - 1) for g in r2r_official.gt.values()]
    res = r2r_official.evaluate(preds)
    below = {i for i, s in zip(res.per_episode["instr_id"], res.per_episode["spl_official"]) if s < 1.0}
    assert {i.split("_")[0] for i in below} == {"5476", "1404"} and len(below) == 6
    assert all(s == 1.0 for s in res.per_episode["spl"])
    assert res.official_summary["spl"] < res.official_summary["success_rate"] == 1.0


def test_duet_and_leaderboard_formats_agree(r2r):
    preds = shortest_path_predictions(r2r)
    duet = parse_predictions(_duet_records(preds), "duet.json")
    board = parse_predictions(_leaderboard_records(preds), "board.json")
    assert board[0].fmt == LEADERBOARD_FORMAT
    a, b = r2r.evaluate(duet), r2r.evaluate(board)
    assert a.format == "duet" and b.format == "leaderboard"
    for key in a.per_episode:
        if key != "action_steps":
            assert a.per_episode[key] == b.per_episode[key], key
    # DUET: a jump is one action step but several trajectory steps
    long_ = [i for i, p in enumerate(preds) if len(p.path) > 4]
    assert long_ and all(a.per_episode["action_steps"][i] == a.per_episode["trajectory_steps"][i] - 2
                         for i in long_)
    assert b.per_episode["action_steps"] == b.per_episode["trajectory_steps"]


def test_reverie_shortest_path_agent(reverie):
    assert len(reverie.gt) == 95
    res = reverie.evaluate(shortest_path_predictions(reverie))
    for key in ("sr", "oracle_sr", "spl", "rgs", "rgspl", "spl_official"):
        assert res.summary[key] == 100.0, key
    official = ReverieEvaluator(reverie.gt.values(), reverie.graphs, official=True)
    res = official.evaluate(shortest_path_predictions(official))
    assert res.official_summary == {"length": pytest.approx(res.summary["lengths"]), "nav_error": 0.0,
                                    "success_rate": 1.0, "oracle success_rate": 1.0, "spl": 1.0,
                                    "rgs": 1.0, "rgspl": 1.0}
    stay = [Prediction(g.instr_id, g.path[:1], 0, 0, True) for g in reverie.gt.values()]
    res = reverie.evaluate(stay)
    assert res.summary["sr"] == 0.0 and res.summary["rgs"] == 0.0 and res.summary["lengths"] == 0.0


# ---------------------------------------------------------------------------------------------
# Bad input names the file and the record


def _sp_records(ev):
    return _duet_records(shortest_path_predictions(ev))


def test_bad_predictions_are_refused(r2r, r2r_official):
    recs = _sp_records(r2r)
    with pytest.raises(DataError, match=r"preds\.json: record 3 .*duplicate instruction id \(also record 2\)"):
        r2r.evaluate(parse_predictions(recs[:3] + [recs[2]] + recs[3:], "preds.json"))
    with pytest.raises(DataError, match=r"preds\.json: trajectories not provided for 1 instruction ids"):
        r2r.evaluate(parse_predictions(recs[1:], "preds.json"))
    # DUET mode can score a subset on request; official mode never
    assert len(r2r.evaluate(parse_predictions(recs[1:], "p"), require_all=False).per_episode["instr_id"]) == 89
    with pytest.raises(DataError, match="trajectories not provided"):
        r2r_official.evaluate(parse_predictions(recs[1:], "p"), require_all=False)
    bad = json.loads(json.dumps(recs))
    bad[5]["instr_id"] = "999999_0"
    with pytest.raises(DataError, match=r"record 5 \(instr_id '999999_0'\): unknown instruction id"):
        r2r.evaluate(parse_predictions(bad, "preds.json"))
    bad = json.loads(json.dumps(recs))
    bad[7]["trajectory"][1] = ["not_a_viewpoint"]
    with pytest.raises(DataError, match=r"record 7 .*viewpoint 'not_a_viewpoint' is not in the navigation graph"):
        r2r.evaluate(parse_predictions(bad, "preds.json"))
    bad = json.loads(json.dumps(recs))
    bad[4]["trajectory"] = bad[4]["trajectory"][1:]
    with pytest.raises(DataError, match=r"record 4 .*must include the start position"):
        r2r.evaluate(parse_predictions(bad, "preds.json"))


def test_non_edge_move_only_refused_in_official_mode(r2r, r2r_official):
    recs = _sp_records(r2r)
    k = next(i for i, r in enumerate(recs) if len(sum(r["trajectory"], [])) >= 3)
    path = sum(recs[k]["trajectory"], [])
    recs[k]["trajectory"] = [[path[0]], [path[2]]]  # skip the middle node: usually not an edge
    g = r2r.graphs[r2r.gt[recs[k]["instr_id"]].scan]
    assert not g.is_edge(path[0], path[2])
    r2r.evaluate(parse_predictions(recs, "preds.json"))  # DUET: distance-matrix jump allowed
    with pytest.raises(DataError, match=rf"record {k} .*contains no edge between these viewpoints"):
        r2r_official.evaluate(parse_predictions(recs, "preds.json"))


def test_malformed_files(tmp_path, eval_dir):
    p = tmp_path / "preds.json"
    p.write_text('[{"instr_id": "1_0", "trajectory": [["a"]]')
    with pytest.raises(DataError, match=r"preds\.json: malformed JSON"):
        load_predictions(p)
    with pytest.raises(DataError, match="prediction file not found"):
        load_predictions(tmp_path / "missing.json")
    for recs, msg in [
        ({"instr_id": "x"}, "expected a JSON list"),
        ([{"trajectory": [["a"]]}], r"record 0: 'instr_id'"),
        ([{"instr_id": "1_0", "trajectory": []}], r"record 0: .*non-empty list"),
        ([{"instr_id": "1_0", "trajectory": [["a"], ["b", 1.0]]}], r"record 0: .*step 1 is neither"),
        ([{"instr_id": "1_0", "trajectory": [["a", 0.0, 0.0], ["b"]]}], "mixes"),
        ([{"instr_id": "1_0", "trajectory": [["a"]]}, {"instr_id": "1_1", "trajectory": [["a", 0, 0]]}],
         r"record 1: .*leaderboard format, expected duet"),
    ]:
        with pytest.raises(DataError, match=msg):
            parse_predictions(recs, "preds.json")


def test_unknown_scan_in_ground_truth(tmp_path, eval_dir):
    (tmp_path / "R2R").mkdir()
    (tmp_path / "R2R" / "R2R_val_seen.json").write_text(json.dumps(
        [{"path_id": 1, "scan": "NoSuchScan", "path": ["a", "b"], "heading": 0.0, "instructions": ["x"] * 3}]))
    os.symlink(eval_dir / "connectivity", tmp_path / "connectivity")
    with pytest.raises(DataError, match="unknown scan 'NoSuchScan'"):
        R2REvaluator.from_data_dir(tmp_path, "val_seen")


def test_a_split_of_your_own_is_scored_like_a_public_one(tmp_path, eval_dir, r2r):
    """New instructions in DATA/R2R/R2R_<name>.json (README "Real data" (c)) are a split like val_unseen;
    a name that is no file-name part, or a file that is not there, is one DataError naming it."""
    (tmp_path / "R2R").mkdir()
    (tmp_path / "R2R" / "R2R_my-new.split_1.json").write_text((eval_dir / "R2R" / "R2R_val_unseen.json").read_text())
    os.symlink(eval_dir / "connectivity", tmp_path / "connectivity")
    mine = R2REvaluator.from_data_dir(tmp_path, "my-new.split_1")
    preds = shortest_path_predictions(r2r)
    assert mine.evaluate(preds).summary == r2r.evaluate(preds).summary
    for bad in ("../val_unseen", "a/b", "", ".hidden"):
        with pytest.raises(DataError, match="a split name is a file-name part"):
            load_r2r_ground_truth(tmp_path, bad)
    with pytest.raises(DataError, match=r"R2R annotation file not found: .*R2R_val_new\.json"):
        load_r2r_ground_truth(tmp_path, "val_new")


# ---------------------------------------------------------------------------------------------
# CLI


def test_cli_evaluate(tmp_path, eval_dir, r2r, capsys):
    preds = tmp_path / "preds.json"
    preds.write_text(json.dumps(_sp_records(r2r)))
    out = tmp_path / "per_episode.json"
    rc = cli_main(["evaluate", "--task", "r2r", "--split", "val_unseen", "--preds", str(preds),
                   "--data-dir", str(eval_dir), "--per-episode", str(out)])
    printed = capsys.readouterr().out
    assert rc == 0 and '"sr": 100.0' in printed and '"spl": 100.0' in printed
    assert "Env name: val_unseen, action_steps: " in printed and ", sr: 100.00, oracle_sr: 100.00" in printed
    per = json.loads(out.read_text())
    expected_keys = {"instr_id", "nav_error", "oracle_error", "success", "oracle_success", "spl",
                     "trajectory_lengths", "trajectory_steps", "action_steps", "DTW", "nDTW", "SDTW", "CLS",
                     "spl_official"}
    assert set(per) == expected_keys and all(len(v) == 90 for v in per.values())
    assert per["success"] == [1.0] * 90 and per["nDTW"][0] <= 1.0  # fractions, not x100

    rc = cli_main(["evaluate", "--task", "r2r", "--split", "val_unseen", "--preds", str(preds),
                   "--data-dir", str(eval_dir), "--official"])
    assert rc == 0 and "official eval.py score_summary" in capsys.readouterr().out

    bad = json.loads(preds.read_text())
    bad.append(dict(bad[0]))
    preds.write_text(json.dumps(bad))
    rc = cli_main(["evaluate", "--task", "r2r", "--split", "val_unseen", "--preds", str(preds),
                   "--data-dir", str(eval_dir)])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith(f"error: {preds}: record 90") and "duplicate instruction id" in err
    assert len(err.strip().splitlines()) == 1


def test_cli_evaluate_reverie(tmp_path, eval_dir, reverie, capsys):
    preds = tmp_path / "preds.json"
    preds.write_text(json.dumps(_duet_records(shortest_path_predictions(reverie))))
    out = tmp_path / "per.json"
    rc = cli_main(["evaluate", "--task", "reverie", "--split", "val_unseen", "--preds", str(preds),
                   "--data-dir", str(eval_dir), "--per-episode", str(out)])
    assert rc == 0 and '"rgspl": 100.0' in capsys.readouterr().out
    per = json.loads(out.read_text())
    assert per["rgs"] == [1.0] * 95 and len(per["instr_id"]) == 95


@pytest.mark.skipif(not (SHARED_DATA / "R2R" / "R2R_val_unseen.json").is_file(),
                    reason="needs the full shared/data")
def test_full_val_splits_shortest_path_agent():
    """All 1,020 val_seen and 2,349 val_unseen episodes: SR 100, SPL 100 (both definitions); the
    gt-following agent has official SPL < 1 on exactly 24 val_unseen instructions (EVAL_SPEC §3.3)."""
    t0 = time.perf_counter()
    ev = R2REvaluator.from_data_dir(SHARED_DATA, "val_unseen", official=True)
    res = ev.evaluate(shortest_path_predictions(ev))
    elapsed = time.perf_counter() - t0
    assert len(res.per_episode["instr_id"]) == 2349
    assert res.summary["sr"] == 100.0 and res.summary["spl"] == 100.0 and res.official_summary["spl"] == 1.0
    assert elapsed < 30.0  # seconds, not minutes (about 0.5 s here)
    gt_walk = ev.evaluate([Prediction(g.instr_id, g.path, len(g.path) - 1) for g in ev.gt.values()])
    assert sum(s < 1.0 for s in gt_walk.per_episode["spl_official"]) == 24
    ev = R2REvaluator.from_data_dir(SHARED_DATA, "val_seen")
    res = ev.evaluate(shortest_path_predictions(ev))
    assert len(res.per_episode["instr_id"]) == 1020 and res.summary["sr"] == 100.0 and res.summary["spl"] == 100.0


def _reference_scores(sd, path, gt, official):
    """The original formulas transcribed over networkx distance dicts (DUET _eval_item, cal_dtw,
    cal_cls; eval.py's left-to-right TL and SPL)."""
    import numpy as np

    goal = gt[-1]
    near, near_d = path[0], sd[path[0]][goal]
    for x in path:
        if sd[x][goal] < near_d:
            near, near_d = x, sd[x][goal]
    s = {"nav_error": sd[path[-1]][goal], "oracle_error": sd[near][goal], "trajectory_steps": len(path) - 1}
    if official:
        tl = 0
        for a, b in zip(path[:-1], path[1:]):
            tl += sd[a][b]
    else:
        tl = np.sum([sd[a][b] for a, b in zip(path[:-1], path[1:])])
    s["trajectory_lengths"] = tl
    gl = np.sum([sd[a][b] for a, b in zip(gt[:-1], gt[1:])])
    s["success"] = float(s["nav_error"] < 3.0)
    s["oracle_success"] = float(s["oracle_error"] < 3.0)
    s["spl"] = s["success"] * gl / max(tl, gl, 0.01)
    m = np.inf * np.ones((len(path) + 1, len(gt) + 1))
    m[0][0] = 0
    for i in range(1, len(path) + 1):
        for j in range(1, len(gt) + 1):
            m[i][j] = sd[path[i - 1]][gt[j - 1]] + min(m[i - 1][j], m[i][j - 1], m[i - 1][j - 1])
    s["DTW"] = m[len(path)][len(gt)]
    s["nDTW"] = np.exp(-s["DTW"] / (3.0 * len(gt)))
    s["SDTW"] = s["success"] * s["nDTW"]
    cov = np.mean([np.exp(-np.min([sd[u][v] for v in path]) / 3.0) for u in gt])
    expected = cov * gl
    pl = np.sum([sd[a][b] for a, b in zip(path[:-1], path[1:])])
    s["CLS"] = cov * expected / (expected + np.abs(expected - pl))
    sp = sd[gt[0]][goal]
    s["spl_official"] = sp / max(tl, sp) if s["nav_error"] < 3.0 else 0
    return s


@pytest.mark.parametrize("official", [False, True])
def test_random_walks_against_networkx_transcription(eval_dir, r2r, r2r_official, official):
    """Random walks (with turns in place) scored by the evaluator and by the original formulas over
    networkx.all_pairs_dijkstra_path_length of graphs built as load_nav_graphs does: <= 1e-9."""
    nx = pytest.importorskip("networkx")
    import random

    ev = r2r_official if official else r2r
    dists = {}
    for scan in {g.scan for g in ev.gt.values()}:
        data = json.loads((eval_dir / "connectivity" / f"{scan}_connectivity.json").read_text())
        graph = nx.Graph()
        for it in data:
            if not it["included"]:
                continue
            for j, conn in enumerate(it["unobstructed"]):
                if conn and data[j]["included"]:
                    p, q = it["pose"], data[j]["pose"]
                    w = ((p[3] - q[3]) ** 2 + (p[7] - q[7]) ** 2 + (p[11] - q[11]) ** 2) ** 0.5
                    graph.add_edge(it["image_id"], data[j]["image_id"], weight=w)
        dists[scan] = (graph, dict(nx.all_pairs_dijkstra_path_length(graph)))
    rng = random.Random(0)
    recs = []
    for g in ev.gt.values():
        graph = dists[g.scan][0]
        vp, steps = g.path[0], [[g.path[0]]]
        for _ in range(rng.randint(0, 8)):
            if rng.random() >= 0.15:  # else: turn in place (repeat the viewpoint)
                vp = rng.choice(sorted(graph.neighbors(vp)))
            steps.append([vp])
        recs.append({"instr_id": g.instr_id, "trajectory": steps})
    res = ev.evaluate(parse_predictions(recs, "random_walks"))
    n_success = 0
    for k, instr_id in enumerate(res.per_episode["instr_id"]):
        g = ev.gt[instr_id]
        ref = _reference_scores(dists[g.scan][1], sum(recs[k]["trajectory"], []), list(g.path), official)
        for key, value in ref.items():
            assert abs(res.per_episode[key][k] - value) <= 1e-9, (instr_id, key)
        n_success += ref["success"]
    assert 0 < n_success < len(recs)  # the walks exercise both outcomes
