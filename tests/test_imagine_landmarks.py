"""The landmark filter against the paper's R2R-Imagine flags, noun-phrase spans, `imagine filter` CLI."""
import json
from pathlib import Path

import pytest

from imaginejax.imagine.landmarks import LandmarkFilter, agreement
from imaginejax.imagine.segment import rule_based_segment, segment_fgr2r_file

DATA = Path(__file__).parent / "data" / "imagine"
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"  # ../shared/data beside the repo


@pytest.fixture(scope="module")
def filt():
    return LandmarkFilter()


@pytest.fixture(scope="module")
def segs():
    return segment_fgr2r_file(DATA / "fgr2r_val_seen_first100.json")


def test_flag_rules(filt):
    cases = {
        "walk past the pool table": True, "go down the hallway": True, "enter the dining room": True,
        "wait by the counter top": True, "turn left": False, "exit the room": False, "wait there": False,
        "turn left into the next room": False, "take a left": False, "stop": False, "and turn right": False,
        "go up the stair": True, "turn 90 degree": False,
    }
    got = dict(zip(cases, filt.flags(list(cases))))
    assert got == cases


def test_agreement_on_val_seen_excerpt(filt, segs):
    ref = json.loads((DATA / "generated_flags_val_seen_first100.json").read_text())
    pred = filt.flag_segmentations(segs)
    assert set(pred) == set(ref) and all(len(pred[k]) == len(ref[k]) for k in ref)
    a = agreement(pred, ref)
    assert a["sub_instructions"] == 1149
    # measured: 0.9913 agreement, precision 0.9913, recall 0.9978 (val_seen is the tuning split)
    assert a["agreement"] >= 0.985 and a["precision"] >= 0.98 and a["recall"] >= 0.99


@pytest.mark.slow
@pytest.mark.skipif(not (SHARED / "FGR2R").is_dir(), reason="needs ../shared/data (full FG-R2R val_unseen)")
def test_agreement_on_val_unseen_held_out(filt):
    segs = segment_fgr2r_file(SHARED / "FGR2R" / "FGR2R_val_unseen.json")
    ref = json.loads((SHARED / "R2R-Imagine" / "generated_flags_val_unseen.json").read_text())
    a = agreement(filt.flag_segmentations(segs), ref)
    assert a["sub_instructions"] == 8481
    # measured: 0.9900 agreement, precision 0.9896, recall 0.9981
    assert a["agreement"] >= 0.985


def test_noun_phrase_spans(filt):
    s = rule_based_segment("Walk past the pool table and turn left into the dining room. Stop at the left.")
    spans = filt.noun_phrase_spans(s)
    texts = [[" ".join(s.tokens[a:b + 1]) for a, b in sp] for sp in spans]
    assert s.sub_instructions[0] == "walk past the pool table"
    assert texts[0] == ["the pool table"]
    assert "dining" in texts[1] and "room" in texts[1]  # compound room kept, word by word
    assert texts[2] == []  # "the left" is excluded
    for sp, (a, b) in zip(spans, s.spans):
        assert all(a <= x <= y <= b for x, y in sp)


def test_filter_cli(tmp_path, capsys):
    from imaginejax.cli import main

    out = tmp_path / "flags.json"
    seg_out = tmp_path / "seg.json"
    rc = main(["imagine", "filter", "--fgr2r", str(DATA / "fgr2r_val_seen_first100.json"), "--out", str(out),
               "--segments-out", str(seg_out), "--reference", str(DATA / "generated_flags_val_seen_first100.json")])
    assert rc == 0
    flags = json.loads(out.read_text())
    assert len(flags) == 300 and all(f in ("True", "False") for v in flags.values() for f in v)
    assert "agreement 0.99" in capsys.readouterr().out
    rows = json.loads(seg_out.read_text())
    assert rows[0]["instruction_id"] == "5593_0"
    assert rows[0]["instr_segmentation_indices"] == [[1, 3], [5, 10], [11, 20]]
    assert len(rows[0]["noun_phrase_indices"]) == 3


def test_filter_cli_reverie_and_new_text(tmp_path):
    from imaginejax.cli import main

    rev = tmp_path / "REVERIE_val_seen.json"
    rev.write_text(json.dumps([{"id": "4774_267", "instructions": ["Go to the bathroom and clean the sink",
                                                                     "Find the vase in the hall"]}]))
    out = tmp_path / "rev_flags.json"
    assert main(["imagine", "filter", "--reverie", str(rev), "--out", str(out)]) == 0
    assert json.loads(out.read_text()) == {"4774_267_0": ["True"], "4774_267_1": ["True"]}

    new = tmp_path / "texts.json"
    new.write_text(json.dumps({"a_0": "Walk past the sofa, then turn left and wait there."}))
    out2 = tmp_path / "new_flags.json"
    assert main(["imagine", "filter", "--instructions", str(new), "--out", str(out2)]) == 0
    # segments: "walk past the sofa" | "then turn left and wait there" (a bare manoeuvre is not split off)
    assert rule_based_segment("Walk past the sofa, then turn left and wait there.").sub_instructions == [
        "walk past the sofa", "then turn left and wait there"]
    assert json.loads(out2.read_text()) == {"a_0": ["True", "False"]}
