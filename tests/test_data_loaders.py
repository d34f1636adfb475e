"""R2R / FG-R2R / REVERIE loaders, R2R-Imagine flags, view-feature and imagination stores."""
import json
import pathlib
import shutil

import numpy as np
import pytest

from imaginejax.data import features as F
from imaginejax.data import r2r as R
from imaginejax.data import reverie as RV
from imaginejax.env import environment as E
from imaginejax.env import graphs as G
from imaginejax.errors import DataError

DATA = pathlib.Path(__file__).resolve().parent / "data"
EX = DATA / "r2r_excerpt"
IDS = [4332, 1622, 3965, 1416]


@pytest.fixture(scope="module")
def graphs():
    return G.load_graphs(DATA / "connectivity", ["8194nk5LbLH", "zsNo4HB9uLZ"])


def test_r2r_instruction_ids_and_fields():
    eps = R.load_r2r(EX / "R2R_val_unseen.json")
    raw = json.load(open(EX / "R2R_val_unseen.json"))
    assert [e.instr_id for e in eps] == [f"{p}_{j}" for p in IDS for j in range(3)]
    for e in eps:
        rec = raw[IDS.index(e.path_id)]
        assert e.scan == rec["scan"] and e.path == tuple(rec["path"]) and e.heading == rec["heading"]
        assert e.instruction == rec["instructions"][e.instr_index] and e.distance == rec["distance"]
        assert e.source.endswith("R2R_val_unseen.json")
    # path 757 has a 4th instruction: skipped by default (j < 3), kept on request
    assert [e.instr_id for e in R.load_r2r(EX / "R2R_val_seen.json")] == ["757_0", "757_1", "757_2"]
    assert R.load_r2r(EX / "R2R_val_seen.json", max_instructions=None)[-1].instr_id == "757_3"
    test = R.load_r2r(EX / "R2R_test.json")
    assert all(len(e.path) == 1 and e.distance is None for e in test)


def test_tokenization_uses_bert_ids():
    tok = pytest.importorskip("imaginejax.data.tokenizer").load_bert_tokenizer()
    eps = R.load_r2r(EX / "R2R_val_unseen.json", tokenize=True)
    for e in eps:
        assert list(e.instr_encoding) == tok.encode(e.instruction)
        assert e.instr_encoding[0] == 101 and e.instr_encoding[-1] == 102
    short = R.load_r2r(EX / "R2R_val_unseen.json", tokenize=True, max_instr_len=5)
    assert all(len(e.instr_encoding) == 5 and e.instr_encoding[0] == 101 for e in short)


def test_fgr2r_sub_instructions_chunk_view_and_flags():
    fg = R.load_fgr2r(EX / "FGR2R_val_unseen.json")
    r2r = R.load_r2r(EX / "R2R_val_unseen.json")
    assert [(e.instr_id, e.path, e.instruction) for e in fg] == [(e.instr_id, e.path, e.instruction) for e in r2r]
    first = fg[0]  # 4332_0: "Walk to the other end of the lobby and wait near the exit."
    assert first.sub_instructions == (("walk", "to", "the", "other", "end", "of", "the", "lobby"),
                                      ("and", "wait", "near", "the", "exit"))
    assert first.chunk_view == ((1, 4), (4, 4))
    for e in fg:
        assert len(e.chunk_view) == len(e.sub_instructions)
        assert all(1 <= a <= b <= len(e.path) for a, b in e.chunk_view)
    assert all(e.chunk_view is None and e.sub_instructions for e in R.load_fgr2r(EX / "FGR2R_test.json"))

    flags = R.load_imagine_flags(EX / "generated_flags_val_unseen.json")
    raw = json.load(open(EX / "generated_flags_val_unseen.json"))
    with_flags = R.attach_imagine_flags(fg, flags, "generated_flags_val_unseen.json")
    for e in with_flags:
        assert e.imagine_flags == tuple(f == "True" for f in raw[e.instr_id])
        assert e.num_imaginations == raw[e.instr_id].count("True")
    bad = dict(flags)
    bad["4332_0"] = bad["4332_0"] + (True,)
    with pytest.raises(DataError, match=r"generated_flags_val_unseen.json.*'4332_0' has 3 flags but 2"):
        R.attach_imagine_flags(fg, bad, "generated_flags_val_unseen.json")
    del bad["4332_0"]
    with pytest.raises(DataError, match="no imagination flags for instruction '4332_0'"):
        R.attach_imagine_flags(fg, bad, "flags.json")


def test_reverie_v1_v2_goals_and_ids():
    obj2vps = RV.load_obj2vps(EX / "BBoxes.json")
    bb = json.load(open(EX / "BBoxes.json"))
    for version in ("v1", "v2"):
        raw = json.load(open(EX / f"REVERIE_{version}_val_unseen.json"))
        eps = RV.load_reverie(EX / f"REVERIE_{version}_val_unseen.json", obj2vps)
        assert [e.instr_id for e in eps] == [f"{r['id']}_{j}" for r in raw for j in range(len(r["instructions"]))]
        for e in eps:
            rec = next(r for r in raw if f"{r['id']}_{e.instr_index}" == e.instr_id)
            assert e.obj_id == rec["objId"] and e.path_id == rec["path_id"]
            assert e.path[-1] in e.goal_viewpoints  # every gt path ends where the object is visible
            for vp in e.goal_viewpoints:  # goal = the object listed with a non-empty visible_pos
                assert bb[f"{e.scan}_{vp}"][str(e.obj_id)]["visible_pos"]
            expected = sorted(k.split("_")[1] for k, objs in bb.items()
                              if k.startswith(e.scan + "_") and objs.get(str(e.obj_id), {}).get("visible_pos"))
            assert sorted(e.goal_viewpoints) == expected
    test = RV.load_reverie(EX / "REVERIE_v1_test.json", obj2vps)
    assert test[0].instr_id == "2021_0" and test[0].obj_id is None and test[0].goal_viewpoints is None
    with pytest.raises(DataError, match="visible from no viewpoint"):
        RV.load_reverie(EX / "REVERIE_v1_val_unseen.json", {})


def test_episodes_checked_against_graphs(graphs, tmp_path):
    eps = R.load_r2r(EX / "R2R_val_unseen.json")
    R.check_episodes_on_graphs(eps, graphs)
    rv = RV.load_reverie(EX / "REVERIE_v1_val_unseen.json", RV.load_obj2vps(EX / "BBoxes.json"))
    R.check_episodes_on_graphs(rv, graphs)
    raw = json.load(open(EX / "R2R_val_unseen.json"))
    cases = [("scan", "noSuchScan", "unknown scan 'noSuchScan'"), ("path", ["deadbeef"], "viewpoint 'deadbeef'")]
    for key, val, msg in cases:
        bad = [dict(raw[0], **{key: val})]
        (tmp_path / "bad.json").write_text(json.dumps(bad))
        with pytest.raises(DataError, match=rf"bad.json: record 4332_0: {msg}"):
            R.check_episodes_on_graphs(R.load_r2r(tmp_path / "bad.json"), graphs)
    g = graphs[raw[0]["scan"]]
    far = next(v for v in g.viewpoints if v not in g.neighbours(raw[0]["path"][0]) and v != raw[0]["path"][0])
    (tmp_path / "jump.json").write_text(json.dumps([dict(raw[0], path=[raw[0]["path"][0], far])]))
    with pytest.raises(DataError, match="jump.json: record 4332_0: move .* is not an edge"):
        R.check_episodes_on_graphs(R.load_r2r(tmp_path / "jump.json"), graphs)


def test_bad_files(tmp_path):
    raw = json.load(open(EX / "R2R_val_unseen.json"))
    (tmp_path / "dup.json").write_text(json.dumps([raw[0], raw[0]]))
    with pytest.raises(DataError, match="dup.json: duplicate instruction id '4332_0'"):
        R.load_r2r(tmp_path / "dup.json")
    (tmp_path / "trunc.json").write_text(json.dumps(raw)[:-20])
    with pytest.raises(DataError, match="trunc.json: malformed JSON"):
        R.load_r2r(tmp_path / "trunc.json")
    rec = dict(raw[1])
    del rec["heading"]
    (tmp_path / "nohead.json").write_text(json.dumps([raw[0], rec]))
    with pytest.raises(DataError, match=r"nohead.json: record 1 \(id 1622\) has no 'heading'"):
        R.load_r2r(tmp_path / "nohead.json")
    (tmp_path / "boolid.json").write_text(json.dumps([dict(raw[0], path_id=True)]))
    with pytest.raises(DataError, match="field 'path_id'"):
        R.load_r2r(tmp_path / "boolid.json")
    with pytest.raises(DataError, match="not found"):
        R.load_r2r(tmp_path / "absent.json")
    fg = json.load(open(EX / "FGR2R_val_unseen.json"))
    (tmp_path / "fg.json").write_text(json.dumps([dict(fg[0], new_instructions="[[['a'], ")]))
    with pytest.raises(DataError, match=r"fg.json: record 0 \(path_id 4332\) new_instructions is not a Python literal"):
        R.load_fgr2r(tmp_path / "fg.json")
    (tmp_path / "fg2.json").write_text(json.dumps([dict(fg[0], chunk_view=[[[0, 2], [2, 4]]] * 3)]))
    with pytest.raises(DataError, match="fg2.json: record 0 \\(4332_0\\) chunk_view span \\[0, 2\\]"):
        R.load_fgr2r(tmp_path / "fg2.json")
    (tmp_path / "flags.json").write_text(json.dumps({"4332_0": ["True", "yes"]}))
    with pytest.raises(DataError, match="flags.json: flags of '4332_0'"):
        R.load_imagine_flags(tmp_path / "flags.json")
    (tmp_path / "bb.json").write_text(json.dumps({"scanonly": {}}))
    with pytest.raises(DataError, match="bb.json: key 'scanonly'"):
        RV.load_obj2vps(tmp_path / "bb.json")


# ----------------------------------------------------------------------------------------------
# Feature stores


def test_view_feature_store_and_device_table(graphs, tmp_path):
    world = E.build_world({"zsNo4HB9uLZ": graphs["zsNo4HB9uLZ"]})
    rng = np.random.default_rng(0)
    D = 6
    stored = {k: rng.normal(size=(36, D + 4)) for k in world.feature_keys}  # float64, extra "logit" columns
    path = tmp_path / "feats.hdf5"
    F.write_h5_atomic(path, stored)
    with F.ViewFeatureStore(path, D) as store:
        eps = [e for e in R.load_r2r(EX / "R2R_val_unseen.json") if e.scan == "zsNo4HB9uLZ"]
        store.check(R.required_viewpoints(eps, graphs))
        table = store.table(world.feature_keys)
        assert table.dtype == np.float32 and table.shape == (len(world.feature_keys), 36, D)
        for i, k in enumerate(world.feature_keys):
            np.testing.assert_array_equal(table[i], stored[k][:, :D].astype(np.float32))
        scan, vp = world.feature_keys[3].split("_")
        np.testing.assert_array_equal(store.get(scan, vp), table[3])
    # a store without one viewpoint of the episodes' scans: DataError naming key and file
    missing = world.feature_keys[5]
    F.write_h5_atomic(tmp_path / "partial.hdf5", {k: v for k, v in stored.items() if k != missing})
    with F.ViewFeatureStore(tmp_path / "partial.hdf5", D) as store:
        with pytest.raises(DataError, match=rf"partial.hdf5: lacks view features for 1 viewpoint.*'{missing}'"):
            store.check(R.required_viewpoints(eps, graphs))
    F.write_h5_atomic(tmp_path / "narrow.hdf5", {k: v[:, :3] for k, v in stored.items()})
    with F.ViewFeatureStore(tmp_path / "narrow.hdf5", D) as store:
        with pytest.raises(DataError, match=r"narrow.hdf5: key .* has shape \(36, 3\)"):
            store.table(world.feature_keys)
    (tmp_path / "junk.hdf5").write_text("not hdf5")
    with pytest.raises(DataError, match="junk.hdf5: not a readable HDF5"):
        F.ViewFeatureStore(tmp_path / "junk.hdf5", D)
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]  # atomic writes leave nothing


def _hamt_fixture():
    z = np.load(DATA / "reference" / "hamt_tiny" / "inputs_outputs.npz")
    im = json.loads(str(z["world/imagination"]))
    feats = {k.split("/")[-1]: z[k] for k in z.files if k.startswith("world/imagine_feats/")}
    return z, im, feats


def test_imagination_store_and_arrays_match_hamt_fixture(tmp_path):
    z, im, feats = _hamt_fixture()
    path = tmp_path / "imaginations.hdf5"
    F.write_h5_atomic(path, feats)
    eps = [R.Episode(iid, iid.split("_")[0], "scanA", ("vp00",), 0.0, "", int(iid.split("_")[1]),
                     imagine_flags=tuple(f == "True" for f in fl), source="hamt_tiny")
           for iid, fl in im["flags"].items()]
    with F.ImaginationStore(path, 64) as store:
        store.check(eps)
        rows = [store.get(e.instr_id, e.num_imaginations) for e in eps]
        with pytest.raises(DataError, match=r"'100_0' has 2 imaginations but 3 'True' flags"):
            store.get("100_0", 3)
    x, m = F.imagination_arrays([e.imagine_flags for e in eps], rows)
    for run in ("tf", "argmax", "rl"):
        np.testing.assert_array_equal(x, z[f"{run}/01_imagine/in/imagine_pano_img_feats"])
        np.testing.assert_array_equal(m, z[f"{run}/02_align_with_contrastive_loss/in/imagine_masks"])
    xp, mp = F.imagination_arrays([e.imagine_flags for e in eps], rows, pad_to=20)
    assert xp.shape == (3, 20, 64) and (xp[:, :3] == x).all() and not xp[:, 3:].any() and not mp[:, 3:].any()
    # an instruction flagged True without its features in the store
    F.write_h5_atomic(tmp_path / "less.hdf5", {k: v for k, v in feats.items() if k != "101_1"})
    with F.ImaginationStore(tmp_path / "less.hdf5", 64) as store:
        with pytest.raises(DataError, match=r"less.hdf5: no imaginations for instruction '101_1' \(2 flagged"):
            store.check(eps)


def test_imagination_arrays_match_duet_fixture():
    """duet_tiny: K = most sub-instructions among items with a True flag; all-False items get none."""
    ep = json.load(open(DATA / "reference" / "duet_tiny" / "episodes.json"))
    z = np.load(DATA / "reference" / "duet_tiny" / "inputs_outputs.npz")
    flags = [tuple(f == "True" for f in it["flags"]) for it in ep["r2r"]["items"]]
    ref = z["teacher.01.imagine.in.imagine_feats"]
    rows = [ref[b, [i for i, f in enumerate(fl) if f]] for b, fl in enumerate(flags)]
    x, m = F.imagination_arrays(flags, rows)
    np.testing.assert_array_equal(x, ref)
    np.testing.assert_array_equal(m, z["teacher.02.align_with_contrastive_loss.in.imagine_masks"])
    with pytest.raises(DataError, match="item 0 has 1 imaginations for 2 'True' flags"):
        F.imagination_arrays(flags, [rows[0][:1]] + rows[1:])


SHARED = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data"  # ../shared/data beside the repo


@pytest.mark.slow
@pytest.mark.skipif(not SHARED.is_dir(), reason="needs the full annotation files of ../shared/data")
def test_full_splits_counts():
    """Split sizes of EVAL_SPEC §3.2 / shared/data/README, every path on the graphs, flags aligned."""
    gs = G.load_graphs(SHARED / "connectivity")
    sizes = {"train": 14025, "val_seen": 1020, "val_unseen": 2349, "test": 4173}
    for split, n in sizes.items():
        eps = R.load_r2r(SHARED / "R2R" / f"R2R_{split}.json")
        assert len(eps) == n
        R.check_episodes_on_graphs(eps, gs)
    for split, (n_sub, n_true) in {"val_seen": (3775, 3055), "val_unseen": (8481, 6857)}.items():
        fg = R.load_fgr2r(SHARED / "FGR2R" / f"FGR2R_{split}.json")
        fg = R.attach_imagine_flags(fg, R.load_imagine_flags(SHARED / "R2R-Imagine" / f"generated_flags_{split}.json"))
        assert sum(len(e.sub_instructions) for e in fg) == n_sub and sum(e.num_imaginations for e in fg) == n_true
    obj2vps = RV.load_obj2vps(SHARED / "REVERIE" / "BBoxes.json")
    for split, n in {"val_seen": 1423, "val_unseen": 3521}.items():
        eps = RV.load_reverie(SHARED / "REVERIE" / "data_v1" / f"REVERIE_{split}.json", obj2vps)
        assert len(eps) == n and all(e.path[-1] in e.goal_viewpoints for e in eps)
        R.check_episodes_on_graphs(eps, gs)


def test_fgr2r_record_with_unsegmented_fourth_instruction():
    """val_seen path 757: 4 instructions, FG-R2R segments 3; j < 3 loads, j = 3 is an error naming it."""
    eps = R.load_fgr2r(EX / "FGR2R_val_seen.json")
    assert [e.instr_id for e in eps] == ["757_0", "757_1", "757_2"] and all(e.sub_instructions for e in eps)
    with pytest.raises(DataError, match=r"FGR2R_val_seen.json: record 0 \(757_3\) has no sub-instructions"):
        R.load_fgr2r(EX / "FGR2R_val_seen.json", max_instructions=None)


def test_split_loaders_on_a_data_folder(tmp_path):
    """The shared/data folder layout, built from the excerpts."""
    for sub, src, dst in [("R2R", "R2R_val_unseen.json", "R2R_val_unseen.json"),
                          ("FGR2R", "FGR2R_val_unseen.json", "FGR2R_val_unseen.json"),
                          ("R2R-Imagine", "generated_flags_val_unseen.json", "generated_flags_val_unseen.json"),
                          ("REVERIE/data_v1", "REVERIE_v1_val_unseen.json", "REVERIE_val_unseen.json"),
                          ("REVERIE", "BBoxes.json", "BBoxes.json")]:
        (tmp_path / sub).mkdir(parents=True, exist_ok=True)
        shutil.copy(EX / src, tmp_path / sub / dst)
    plain = R.load_r2r_split(tmp_path, "val_unseen")
    assert len(plain) == 12 and plain[0].sub_instructions is None
    full = R.load_r2r_split(tmp_path, "val_unseen", imagine_flags=True)
    assert all(len(e.imagine_flags) == len(e.sub_instructions) for e in full)
    rv = RV.load_reverie_split(tmp_path, "val_unseen")
    assert len(rv) == 9 and all(e.goal_viewpoints for e in rv)
    with pytest.raises(DataError, match="REVERIE_val_seen.json"):
        RV.load_reverie_split(tmp_path, "val_seen")
    with pytest.raises(DataError, match="version"):
        RV.load_reverie_split(tmp_path, "val_unseen", version="v3")
