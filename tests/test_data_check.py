"""``imaginejax data check``: every fault of a table of broken copies of the sample world, one line each."""
import json
import os
import shutil

import h5py
import numpy as np
import pytest

from imaginejax.cli import main
from imaginejax.data import layout
from imaginejax.data.check import check_data
from imaginejax.data.sample_world import DEFAULT_OUT as SAMPLE_WORLD
from imaginejax.data.tokenizer import load_bert_tokenizer
from imaginejax.errors import DataError

SPLIT = "val_seen"
SCAN = "jh4fc5c5qoQ"  # the scan of path 1188, the first record of the sample's val_seen


def _stores(root):
    """The sample world's stores (non-official names) as the CLI options that name them."""
    return ["--view-features", str(root / "features" / "view_features.hdf5"),
            "--imaginations", str(root / "features" / "imaginations_{split}.hdf5"),
            "--noun-phrases", str(root / "noun_phrases" / "noun_phrases_{split}.json")]


def _reverie_stores(root):
    return ["--task", "reverie", "--bbox-file", str(root / "REVERIE" / "BBoxes_sample.json"),
            "--view-features", str(root / "features" / "view_features.hdf5"),
            "--object-features", str(root / "features" / "object_features.hdf5"),
            "--imaginations", str(root / "features" / "reverie_imaginations_{split}.hdf5"),
            "--noun-phrases", str(root / "noun_phrases" / "reverie_noun_phrases_{split}.json")]


def _cli(root, capsys, *extra, stores=_stores, split=SPLIT):
    args = ["data", "check", "--data-dir", str(root), "--feat-dim", "64", *stores(root), *extra]
    if split:
        args += ["--split", split]
    rc = main(args)
    out = capsys.readouterr().out.splitlines()
    return rc, out, [line for line in out if line.startswith("problem: ")]


def _edit_json(path, edit):
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def _np_record(data, iid):
    return next(r for r in data if r["instruction_id"] == iid)


def _h5(path, edit):
    with h5py.File(path, "r+") as f:
        edit(f)


def _shrink_rows(f, key):
    x = f[key][()]
    del f[key]
    f.create_dataset(key, data=x[:-1])


def _set(f, key, index, value):
    x = f[key][()]
    x[index] = value
    f[key][...] = x


def _wrong_encoding(root):
    tok = load_bert_tokenizer()

    def edit(data):
        for rec in data:
            rec["instr_encodings"] = [tok.encode(t) for t in rec["instructions"]]
        data[0]["instr_encodings"][1][3] += 1  # 1188_1, token 3

    _edit_json(root / "R2R" / f"R2R_{SPLIT}.json", edit)


def _drop_flag(root):
    def edit(data):
        assert data["1188_1"][-1] == "True" and data["1188_1"][3] == "False"
        del data["1188_1"][3]

    _edit_json(root / "R2R-Imagine" / f"generated_flags_{SPLIT}.json", edit)


VIEWS = "features/view_features.hdf5"
IMAGINE = f"features/imaginations_{SPLIT}.hdf5"
NPS = f"noun_phrases/noun_phrases_{SPLIT}.json"


NP = f"problem: {SPLIT}: {NPS}"


def _np_edit(iid, edit, field="noun_phrase_indices"):
    """A break of the noun-phrase file: ``edit`` applied to one record's field."""
    return lambda root: _edit_json(root / NPS, lambda data: edit(_np_record(data, iid)[field]))


def _first_vp(root):
    """The first view-store key of SCAN (every key of the store is a graph node)."""
    with h5py.File(root / VIEWS, "r") as f:
        return next(k for k in f.keys() if k.startswith(SCAN + "_"))


# (name, break(root), extra CLI args, the one problem line's start, texts it must contain)
CASES = [
    ("missing annotation file", lambda r: (r / "R2R" / f"R2R_{SPLIT}.json").unlink(), [],
     f"problem: {SPLIT}: R2R/R2R_{SPLIT}.json: not found", []),
    ("malformed JSON", lambda r: (r / "FGR2R" / f"FGR2R_{SPLIT}.json").write_text('[{"path_id": 1'), [],
     f"problem: {SPLIT}: FGR2R/FGR2R_{SPLIT}.json: malformed JSON", []),
    ("bad record", lambda r: _edit_json(r / "R2R" / f"R2R_{SPLIT}.json", lambda d: d[2].pop("heading")), [],
     f"problem: {SPLIT}: R2R/R2R_{SPLIT}.json: record 2 (id 7047) has no 'heading'", []),
    ("flags fewer than sub-instructions", _drop_flag, [],
     f"problem: {SPLIT}: R2R-Imagine/generated_flags_{SPLIT}.json: '1188_1' has 6 flags but 7", []),
    ("connectivity missing", lambda r: (r / "connectivity" / f"{SCAN}_connectivity.json").unlink(), [],
     f"problem: {SPLIT}: connectivity/{SCAN}_connectivity.json: not found", [SCAN]),
    ("viewpoint missing from the view store", lambda r: _h5(r / VIEWS, lambda f: f.__delitem__(_first_vp(r))), [],
     f"problem: {SPLIT}: {VIEWS}: no view features for 1 of the", ["{first_vp}", f"scan {SCAN}"]),
    ("NaN view feature", lambda r: _h5(r / VIEWS, lambda f: _set(f, _first_vp(r), (5, 7), np.nan)), [],
     f"problem: {SPLIT}: {VIEWS}: key '{{first_vp}}' has 1 non-finite value", []),
    ("view store narrower than feat_dim", lambda r: None, ["--feat-dim", "128", "--imagination-dim", "64"],
     f"problem: {SPLIT}: {VIEWS}: all", ["shape (36, 64)", "feat_dim 128"]),
    ("imagination rows != flags", lambda r: _h5(r / IMAGINE, lambda f: _shrink_rows(f, "1188_0")), [],
     f"problem: {SPLIT}: {IMAGINE}: key '1188_0' has shape (4, 64), expected (5, >= 64) for its 5 'True' flags", []),
    ("NaN imagination", lambda r: _h5(r / IMAGINE, lambda f: _set(f, "1188_2", (1, 0), np.inf)), [],
     f"problem: {SPLIT}: {IMAGINE}: key '1188_2' has 1 non-finite value", []),
    ("missing imagination key", lambda r: _h5(r / IMAGINE, lambda f: f.__delitem__("2956_0")), [],
     f"problem: {SPLIT}: {IMAGINE}: no imaginations for instruction '2956_0' (3 flagged 'True')", []),
    ("imaginations narrower than imagination_dim", lambda r: None, ["--imagination-dim", "65"],
     f"problem: {SPLIT}: {IMAGINE}: all 21 of 21 keys read are 64 wide, narrower than imagination_dim 65", []),
    ("noun-phrase span out of range", _np_edit("1188_0", lambda nps: nps[1].__setitem__(0, [-1, 10])), [],
     f"{NP}: record 0 (1188_0): sub-instruction 1: noun-phrase span [-1, 10] is out of range", []),
    ("noun-phrase span reversed", _np_edit("1188_0", lambda nps: nps[1].__setitem__(0, [10, 8])), [],
     f"{NP}: record 0 (1188_0): sub-instruction 1: noun-phrase span [10, 8] is reversed", []),
    ("noun-phrase spans out of order", _np_edit("1188_0", lambda nps: nps.__setitem__(2, [[16, 16], [15, 15]])), [],
     f"{NP}: record 0 (1188_0): sub-instruction 2: noun-phrase span [15, 15] comes after [16, 16]", []),
    ("fewer noun-phrase lists than flags", _np_edit("1188_1", lambda nps: nps.pop()), [],
     f"{NP}: record 1 (1188_1): 6 noun-phrase lists for 7 sub-instruction flags", []),
    # 1188_2 has 30 tokens ([CLS] = 0 ... [SEP] = 29): [29, 30] ends in the padding after them
    ("noun-phrase span into padding", _np_edit("1188_2", lambda nps: nps[2].__setitem__(1, [29, 30])), [],
     f"{NP}: record 2 (1188_2): sub-instruction 2: noun-phrase span [29, 30] points past the instruction's 30 real "
     "tokens ([CLS] = 0 ... [SEP] = 29), into padding", []),
    ("sub-instruction span past the tokens",
     _np_edit("1188_0", lambda spans: spans.__setitem__(4, [22, 99]), field="instr_segmentation_indices"), [],
     f"{NP}: record 0 (1188_0): instr_segmentation_indices: sub-instruction 4: span [22, 99]", []),
    ("noun-phrase record missing", lambda r: _edit_json(r / NPS, lambda d: d.remove(_np_record(d, "2956_0"))), [],
     f"{NP}: no record for instruction '2956_0'", []),
    ("wrong instr_encoding of a noun-phrase record",
     lambda r: _edit_json(r / NPS, lambda d: _np_record(d, "1188_0").__setitem__("instr_encoding", [101, 102])), [],
     f"{NP}: record 0 (1188_0): instr_encoding differs from the bert-base-uncased tokenizer's at token 1 (2 stored "
     "tokens, the tokenizer gives 29)", []),
    ("wrong instr_encoding", _wrong_encoding, [],
     f"problem: {SPLIT}: R2R/R2R_{SPLIT}.json: record 0 (1188_1): instr_encoding differs from the bert-base-uncased "
     "tokenizer's at token 3", []),
]


@pytest.fixture
def world(tmp_path):
    root = tmp_path / "world"
    shutil.copytree(SAMPLE_WORLD, root)
    return root


def test_intact_sample_world_has_no_problem(capsys):
    rc, out, problems = _cli(SAMPLE_WORLD, capsys, split=None)
    assert (rc, problems) == (0, [])
    assert out[0].endswith("(task r2r, splits train, val_seen, val_unseen): no problems")
    # what was found, with the sample's counts (README: 150 / 21 / 120 instructions, 445 / 64 / 347 'True')
    assert f"checked: {SPLIT}: R2R/R2R_{SPLIT}.json: 7 paths, 21 instructions, 7 scans" in out
    assert f"checked: {SPLIT}: FGR2R/FGR2R_{SPLIT}.json: 21 instructions, 76 sub-instructions" in out
    assert "checked: train: R2R-Imagine/generated_flags_train.json: 150 of 150 instructions flagged, 445 'True'" in out
    assert ("checked: train,val_seen,val_unseen: features/view_features.hdf5: 609 viewpoints of 10 scans read, "
            "609 of shape (36, >= 64) and finite") in out
    assert ("checked: val_unseen: features/imaginations_val_unseen.hdf5: 120 instructions with imaginations "
            "(347 'True' flags), 120 of them >= 64 wide and finite") in out


def test_intact_reverie_sample_has_no_problem(capsys):
    rc, out, problems = _cli(SAMPLE_WORLD, capsys, stores=_reverie_stores, split=None)
    assert (rc, problems) == (0, [])
    assert out[0].endswith("(task reverie, splits val_seen, val_unseen): no problems")
    assert "checked: val_unseen: REVERIE/data_v1/REVERIE_val_unseen.json: 40 records, 104 instructions, 2 scans" in out


@pytest.mark.parametrize("name,breaks,extra,start,contains", CASES, ids=[c[0] for c in CASES])
def test_each_fault_is_one_problem_line(world, capsys, name, breaks, extra, start, contains):
    first_vp = _first_vp(world)
    breaks(world)
    rc, out, problems = _cli(world, capsys, *extra)
    assert rc == 1, out
    assert len(problems) == 1, problems
    assert problems[0].startswith(start.format(first_vp=first_vp)), problems[0]
    for text in contains:
        assert text.format(first_vp=first_vp) in problems[0]
    assert out[0].endswith(": 1 problem")


def test_reverie_target_missing_from_object_features(world, capsys):
    # the first goal viewpoint of the first val_seen record loses its target object's row
    rec = json.loads((world / "REVERIE" / "data_v1" / "REVERIE_val_seen.json").read_text())[0]
    bboxes = json.loads((world / "REVERIE" / "BBoxes_sample.json").read_text())
    key = next(k for k, objs in bboxes.items() if k.startswith(rec["scan"] + "_")
               and objs.get(str(rec["objId"]), {}).get("visible_pos"))

    def drop(f):
        ds = f[key]
        keep = np.asarray(ds.attrs["obj_ids"]) != rec["objId"]
        attrs = {a: np.asarray(ds.attrs[a])[keep] for a in ("obj_ids", "directions", "sizes")}
        x = ds[()][keep]
        del f[key]
        new = f.create_dataset(key, data=x)
        for a, v in attrs.items():
            new.attrs[a] = v

    _h5(world / "features" / "object_features.hdf5", drop)
    rc, out, problems = _cli(world, capsys, stores=_reverie_stores)
    assert rc == 1 and len(problems) == 1, problems
    assert problems[0] == (f"problem: {SPLIT}: features/object_features.hdf5: {key} has no features for object "
                           f"{rec['objId']}, the target of REVERIE/data_v1/REVERIE_{SPLIT}.json: record {rec['id']}_0")


def test_report_collects_every_problem_and_raises_them_all(world):
    """Several faults at once: all reported (none stops the check), and raise_if_problems lists them."""
    (world / "connectivity" / f"{SCAN}_connectivity.json").unlink()
    _h5(world / IMAGINE, lambda f: f.__delitem__("2956_0"))
    _edit_json(world / NPS, lambda d: _np_record(d, "1188_1")["noun_phrase_indices"].pop())
    report = check_data(world, splits=[SPLIT], view_features=world / VIEWS,
                        imaginations={SPLIT: world / IMAGINE}, noun_phrases=world / NPS, feat_dim=64)
    assert not report.ok
    assert [p.file for p in report.problems] == [f"connectivity/{SCAN}_connectivity.json", IMAGINE, NPS]
    with pytest.raises(DataError) as err:
        report.raise_if_problems()
    lines = str(err.value).splitlines()
    assert lines[0] == f"data check of {world} (task r2r, splits {SPLIT}): 3 problems"
    assert lines[1:] == [str(p) for p in report.problems]
    # False skips a store: without imaginations and noun phrases only the graph is missing
    report = check_data(world, splits=[SPLIT], view_features=world / VIEWS, imaginations=False,
                        noun_phrases=False, feat_dim=64)
    assert [p.file for p in report.problems] == [f"connectivity/{SCAN}_connectivity.json"]


def test_official_names_are_the_defaults(tmp_path, capsys):
    """A folder with the official layout needs no store option; a missing default store is a problem."""
    root = tmp_path / "official"
    shutil.copytree(SAMPLE_WORLD, root, ignore=shutil.ignore_patterns("features", "noun_phrases", "REVERIE",
                                                                     "lexicon"))
    for src, dst in ((VIEWS, layout.view_features(root, "duet")), (IMAGINE, layout.imaginations(root, SPLIT)),
                     (NPS, layout.noun_phrases(root, SPLIT))):
        os.makedirs(os.path.dirname(dst), exist_ok=True)
        shutil.copy(SAMPLE_WORLD / src, dst)
    rc, out, problems = _cli(root, capsys, stores=lambda r: [])
    assert (rc, problems) == (0, []), out
    rc, out, problems = _cli(root, capsys, "--model", "hamt", stores=lambda r: [])
    hamt = os.path.relpath(layout.view_features(root, "hamt"), root)
    assert rc == 1 and problems == [f"problem: {SPLIT}: {hamt}: not found (view features of the hamt model)"]
    rc, out, problems = _cli(root, capsys, "--model", "hamt", "--skip", "view-features", stores=lambda r: [])
    assert (rc, problems) == (0, [])


def test_missing_data_folder_is_an_error_line(tmp_path, capsys):
    assert main(["data", "check", "--data-dir", str(tmp_path / "nowhere")]) == 2
    assert capsys.readouterr().err.strip() == f"error: data folder not found: {tmp_path / 'nowhere'}"
