"""Leaderboard submissions: writer from DUET trajectories, validator refusing bad files by record."""
import json
import math

import pytest

from imaginejax.cli import main as cli_main
from imaginejax.errors import DataError
from imaginejax.eval.evaluator import (
    R2REvaluator, ReverieEvaluator, load_predictions, parse_predictions, shortest_path_predictions)
from imaginejax.eval.submission import (
    build_submission, load_submission_episodes, validate_records, validate_submission, write_submission)


@pytest.fixture(scope="module")
def eval_dir(data_dir):
    return data_dir / "eval"


@pytest.fixture(scope="module")
def r2r_setup(eval_dir):
    ev = R2REvaluator.from_data_dir(eval_dir, "val_unseen")
    episodes = load_submission_episodes(eval_dir, "r2r", "val_unseen")
    preds = shortest_path_predictions(ev)
    # DUET trajectories: the last two moves as one jump along the path
    duet = []
    for p in preds:
        steps = [[v] for v in p.path]
        if len(steps) > 3:
            steps = steps[:-2] + [steps[-2] + steps[-1]]
        duet.append({"instr_id": p.instr_id, "trajectory": steps})
    return ev, episodes, duet


@pytest.fixture(scope="module")
def reverie_setup(eval_dir):
    ev = ReverieEvaluator.from_data_dir(eval_dir, "val_unseen")
    episodes = load_submission_episodes(eval_dir, "reverie", "val_unseen")
    duet = [{"instr_id": p.instr_id, "trajectory": [[v] for v in p.path], "pred_objid": int(p.pred_objid)}
            for p in shortest_path_predictions(ev)]
    return ev, episodes, duet


def test_expected_ids(r2r_setup, reverie_setup):
    _, episodes, _ = r2r_setup
    assert len(episodes) == 90
    _, rev, _ = reverie_setup
    assert len(rev) == 95 and all(i.count("_") == 2 for i in rev)  # <path_id>_<objId>_<j>


def test_a_split_of_your_own_expects_the_instructions_it_has(tmp_path, eval_dir):
    """New instructions without ground truth (README "Real data" (c)): a path with 2 instructions expects
    2 ids (the public test split has 3 everywhere, so its 4,173 ids are unchanged); none is refused."""
    import os

    recs = json.loads((eval_dir / "R2R" / "R2R_val_unseen.json").read_text())[:2]
    for r in recs:
        r["path"], r["instructions"] = r["path"][:1], r["instructions"][:2]
    (tmp_path / "R2R").mkdir()
    (tmp_path / "R2R" / "R2R_mine.json").write_text(json.dumps(recs))
    os.symlink(eval_dir / "connectivity", tmp_path / "connectivity")
    episodes = load_submission_episodes(tmp_path, "r2r", "mine")
    assert sorted(episodes) == sorted(f"{r['path_id']}_{j}" for r in recs for j in (0, 1))
    recs[0]["instructions"] = []
    (tmp_path / "R2R" / "R2R_mine.json").write_text(json.dumps(recs))
    with pytest.raises(DataError, match="record 0: needs a non-empty 'instructions' list"):
        load_submission_episodes(tmp_path, "r2r", "mine")


def test_r2r_roundtrip(tmp_path, eval_dir, r2r_setup):
    ev, episodes, duet = r2r_setup
    src = tmp_path / "duet.json"
    src.write_text(json.dumps(duet))
    out = tmp_path / "submit.json"
    info = write_submission(src, out, "r2r", "val_unseen", eval_dir, graphs=ev.graphs)
    assert info["records"] == 90
    records = json.loads(out.read_text())
    for rec, d in zip(records, duet):
        assert [row[0] for row in rec["trajectory"]] == sum(d["trajectory"], [])
        assert all(len(row) == 3 and 0 <= row[1] < 2 * math.pi + 1e-9 and row[2] == 0.0
                   for row in rec["trajectory"][1:])
        assert rec["trajectory"][0][1] == episodes[rec["instr_id"]].heading
    assert validate_submission(out, "r2r", "val_unseen", eval_dir)["records"] == 90
    # the written file passes the official rules and scores SR 100 / SPL 1
    official = R2REvaluator(ev.gt.values(), ev.graphs, official=True)
    res = official.evaluate(load_predictions(out))
    assert res.official_summary["spl"] == 1.0
    assert res.format == "leaderboard" and res.summary["sr"] == 100.0 and res.summary["spl"] == 100.0


def test_reverie_roundtrip(tmp_path, eval_dir, reverie_setup):
    ev, episodes, duet = reverie_setup
    records = build_submission(parse_predictions(duet, "duet.json"), "reverie", episodes, ev.graphs)
    assert all(isinstance(r["predObjId"], int) for r in records)
    assert validate_records(records, "reverie", episodes, ev.graphs)["records"] == 95
    nulls = [dict(d, pred_objid=None) for d in duet]
    with pytest.raises(DataError, match=r"duet\.json: record 0 .*no predicted object id"):
        build_submission(parse_predictions(nulls, "duet.json"), "reverie", episodes, ev.graphs)
    filled = build_submission(parse_predictions(nulls, "duet.json"), "reverie", episodes, ev.graphs,
                              missing_obj_id=-1)
    assert {r["predObjId"] for r in filled} == {-1}
    no_obj = json.loads(json.dumps(records))
    del no_obj[3]["predObjId"]
    with pytest.raises(DataError, match=r"record 3 .*integer 'predObjId'"):
        validate_records(no_obj, "reverie", episodes, ev.graphs, source="sub.json")


def _records(r2r_setup):
    ev, episodes, duet = r2r_setup
    return ev, episodes, build_submission(parse_predictions(duet, "duet.json"), "r2r", episodes, ev.graphs)


def test_validator_refuses_bad_records(r2r_setup):
    ev, episodes, good = _records(r2r_setup)
    g = ev.graphs

    def check(mutate, msg):
        recs = json.loads(json.dumps(good))
        recs = mutate(recs) or recs
        with pytest.raises(DataError, match=msg):
            validate_records(recs, "r2r", episodes, g, source="sub.json")

    check(lambda r: r.pop(10) and None, r"sub\.json: trajectories not provided for 1 instruction ids")
    check(lambda r: r + [r[4]], r"sub\.json: record 90 \(instr_id '.*'\): duplicate instruction id \(also record 4\)")
    check(lambda r: r[2].update(instr_id="123456_0"), r"record 2 \(instr_id '123456_0'\): unknown instruction id")
    check(lambda r: r[6].update(trajectory=r[6]["trajectory"][1:]), r"record 6 .*must start at the start viewpoint")
    check(lambda r: r[8]["trajectory"].append(["nowhere", 0.0, 0.0]), r"record 8 .*'nowhere' is not in the navigation")
    check(lambda r: r[1]["trajectory"][0].__setitem__(1, float("nan")), r"record 1 .*non-finite")
    check(lambda r: r[1].update(trajectory=[[v[0]] for v in r[1]["trajectory"]]),
          r"record 1 .*not \[viewpoint, heading, elevation\].*submission write")
    check(lambda r: r[0].pop("trajectory") and None, r"record 0 .*'trajectory' must be")

    # a move along a non-edge: skip the middle viewpoint of a 3+ viewpoint trajectory
    k = next(i for i, r in enumerate(good) if len(r["trajectory"]) >= 3
             and not g[episodes[r["instr_id"]].scan].is_edge(r["trajectory"][0][0], r["trajectory"][2][0]))
    check(lambda r: r[k]["trajectory"].pop(1) and None, rf"record {k} .*entries 0->1 .*has no edge between them")
    # turning in place (a repeated viewpoint) is allowed
    recs = json.loads(json.dumps(good))
    recs[0]["trajectory"].insert(1, [recs[0]["trajectory"][0][0], 1.0, 0.5])
    validate_records(recs, "r2r", episodes, g)


def test_writer_refuses_non_edge_jump(r2r_setup):
    ev, episodes, duet = r2r_setup
    bad = json.loads(json.dumps(duet))
    k = next(i for i, d in enumerate(bad) if len(sum(d["trajectory"], [])) >= 3)
    path = sum(bad[k]["trajectory"], [])
    assert not ev.graphs[episodes[bad[k]["instr_id"]].scan].is_edge(path[0], path[2])
    bad[k]["trajectory"] = [[path[0]], [path[2]]]
    with pytest.raises(DataError, match=r"record .*has no edge between them"):
        build_submission(parse_predictions(bad, "duet.json"), "r2r", episodes, ev.graphs)


def test_cli_write_and_validate(tmp_path, eval_dir, r2r_setup, capsys):
    _, _, duet = r2r_setup
    src = tmp_path / "duet.json"
    src.write_text(json.dumps(duet))
    out = tmp_path / "submit.json"
    rc = cli_main(["submission", "write", "--task", "r2r", "--split", "val_unseen", "--preds", str(src),
                   "--data-dir", str(eval_dir), "--out", str(out)])
    assert rc == 0 and "90 records" in capsys.readouterr().out
    rc = cli_main(["submission", "validate", "--task", "r2r", "--split", "val_unseen", "--submission", str(out),
                   "--data-dir", str(eval_dir)])
    assert rc == 0 and "valid r2r val_unseen submission" in capsys.readouterr().out
    out.write_text(out.read_text()[:-5])  # truncated file
    rc = cli_main(["submission", "validate", "--task", "r2r", "--split", "val_unseen", "--submission", str(out),
                   "--data-dir", str(eval_dir)])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith(f"error: {out}: malformed JSON") and len(err.strip().splitlines()) == 1
    assert not list(tmp_path.glob(".*tmp*"))  # atomic write left no temp file
