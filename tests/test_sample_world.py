"""The bundled sample world (loader imaginejax/data/sample_world.py, builder imaginejax/builders/sample_world.py,
imaginejax/data/assets/sample_world/).

The artefact is loaded through the real loaders (r2r.py, features.py, env/graphs.py); the feature stage is
rebuilt from the artefact's own files and compared array for array and byte for byte; the full build from
shared/data (when present) must reproduce every committed file.
"""
from __future__ import annotations

import filecmp
import json
import math
import pathlib
import shutil

import h5py
import numpy as np
import pytest

from imaginejax.builders import sample_world as swb
from imaginejax.data import sample_world as sw
from imaginejax.data.features import write_h5_atomic
from imaginejax.data.r2r import load_r2r_split, required_viewpoints
from imaginejax.errors import ConfigError, DataError

SHARED = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="module")
def world():
    return sw.load_sample_world()


@pytest.fixture(scope="module")
def episodes(world):
    return {sp: world.episodes(sp) for sp in sw.SPLITS}


# ---- deterministic word vectors -------------------------------------------------------------------
def test_word_vector_is_deterministic_unit_and_pinned():
    v = swb.word_vector("chair", 64, 0)
    assert v.shape == (64,) and v.dtype == np.float64
    assert math.isclose(float(np.linalg.norm(v)), 1.0, rel_tol=0, abs_tol=1e-12)
    np.testing.assert_array_equal(v, swb.word_vector("chair", 64, 0))
    np.testing.assert_array_equal(v, swb.word_vector("Chairs", 64, 0))  # case and plural folded
    # Pinned values: a change here means every bundled feature changed (NumPy stream or hashing).
    np.testing.assert_allclose(v[:3], [-0.10071582556178932, -0.3091587517228206, -0.0495478523373838],
                               rtol=0, atol=1e-15)
    np.testing.assert_allclose(swb.word_vector("stairs", 64, 0)[:2], [-0.012232999302176136, -0.17755278690382773],
                               rtol=0, atol=1e-15)
    w1 = swb.word_vector("chair", 64, 1)
    assert abs(float(v @ w1)) < 0.5  # another seed, another vector
    assert abs(float(v @ swb.word_vector("table", 64, 0))) < 0.5
    assert swb.word_vector("chair", 16, 0).shape == (16,)
    with pytest.raises(ConfigError):
        swb.word_vector("chair", 0, 0)
    with pytest.raises(DataError):
        swb.word_vector("", 64, 0)


@pytest.mark.parametrize("word,folded", [("stairs", "stair"), ("couches", "couch"), ("shelves", "shelf"),
                                         ("libraries", "library"), ("glass", "glass"), ("bus", "bus"),
                                         ("is", "is"), ("Boxes", "box"), ("stair", "stair")])
def test_fold_word(word, folded):
    assert swb.fold_word(word) == folded


def test_name_words_split_matterport_names():
    assert swb.name_words("dining#chair") == ["dining", "chair"]
    assert swb.name_words("wall#\\other#room") == ["wall", "other", "room"]
    assert swb.name_words("#42") == []


# ---- the feature formulas on hand-made input --------------------------------------------------------
def test_view_features_formula():
    cfg = sw.BuildConfig(view_noise=0.0, area_power=1.0, dim=8)
    objs = {"1": {"name": "dining#chair", "visible_pos": [0, 13], "bbox2d": [[0, 0, 320, 240], [0, 0, 64, 48]]},
            "2": {"name": "table", "visible_pos": [13], "bbox2d": [[10, 10, 640, 480]]}}
    f = swb.view_features_for("s_v", objs, cfg)
    assert f.shape == (36, 8) and f.dtype == np.float32
    chair = swb.word_vector("dining", 8) + swb.word_vector("chair", 8)
    chair /= np.linalg.norm(chair)
    np.testing.assert_allclose(f[0], 0.25 * chair, atol=1e-7)
    np.testing.assert_allclose(f[13], 0.01 * chair + 1.0 * swb.word_vector("table", 8), atol=1e-7)
    assert not f[[i for i in range(36) if i not in (0, 13)]].any()
    # the noise is seeded by the key: the same key, the same features; another key, other noise
    cfg_n = sw.BuildConfig(view_noise=0.1, dim=8)
    np.testing.assert_array_equal(swb.view_features_for("s_v", objs, cfg_n), swb.view_features_for("s_v", objs, cfg_n))
    assert not np.array_equal(swb.view_features_for("s_v", {}, cfg_n), swb.view_features_for("s_w", {}, cfg_n))
    with pytest.raises(DataError, match="view index"):
        swb.view_features_for("s_v", {"1": {"name": "x", "visible_pos": [36], "bbox2d": [[0, 0, 1, 1]]}}, cfg)
    with pytest.raises(DataError, match="equal length"):
        swb.view_features_for("s_v", {"1": {"name": "x", "visible_pos": [1, 2], "bbox2d": [[0, 0, 1, 1]]}}, cfg)
    with pytest.raises(DataError, match="lacks"):
        swb.view_features_for("s_v", {"1": {"name": "x"}}, cfg)


def test_imagination_formula_and_rows():
    cfg = sw.BuildConfig(imagination_noise=0.0, lexicon_word_weight=0.5, dim=8)
    lex = {"bedroom": {"bed": 0.75, "pillow": 0.25}}
    rows, noise_only = swb.imagination_features_for("1_0", [True, False, True, True],
                                                   [["bedroom"], ["hall"], ["table"], []], lex, cfg)
    assert rows.shape == (3, 8) and rows.dtype == np.float32 and noise_only == 1
    want = 0.5 * swb.word_vector("bedroom", 8) + 0.75 * swb.word_vector("bed", 8) + 0.25 * swb.word_vector("pillow", 8)
    np.testing.assert_allclose(rows[0], want / np.linalg.norm(want), atol=1e-7)
    np.testing.assert_allclose(rows[1], swb.word_vector("table", 8), atol=1e-7)
    assert not rows[2].any()  # no word and no noise: zeros
    with pytest.raises(DataError):
        swb.imagination_features_for("1_0", [True], [["a"], ["b"]], lex, cfg)


def test_noun_phrase_words_merge_pieces_and_drop_stop_words():
    tokens = ["[CLS]", "walk", "past", "the", "dining", "table", "and", "the", "arm", "##chair", "[SEP]"]
    assert swb.noun_phrase_words(tokens, [[3, 5], [7, 9]], {"left"}) == ["dining", "table", "armchair"]
    assert swb.noun_phrase_words(tokens, [[0, 2]], {"walk", "past"}) == []


def test_build_lexicon_on_a_tiny_corpus():
    recs = [{"path_id": 1, "scan": "S", "path": ["a", "b"], "instructions": ["x"],
             "new_instructions": "[[['go', 'to', 'the', 'bedroom'], ['turn', 'left']]]", "chunk_view": [[[2, 2], [1, 1]]]},
            {"path_id": 2, "scan": "S", "path": ["a", "b"], "instructions": ["x"],
             "new_instructions": "[[['enter', 'the', 'bedroom']]]", "chunk_view": [[[2, 2]]]},
            {"path_id": 3, "scan": "S", "path": ["a", "b"], "instructions": ["x"],
             "new_instructions": "[[['walk', 'past', 'the', 'sofa']]]", "chunk_view": [[[1, 1]]]}]
    flags = {"1_0": ["True", "False"], "2_0": ["True"], "3_0": ["True"]}
    boxes = {"S_a": {"1": {"name": "sofa", "visible_pos": [0], "bbox2d": [[0, 0, 1, 1]]}},
             "S_b": {"2": {"name": "bed", "visible_pos": [0], "bbox2d": [[0, 0, 1, 1]]},
                     "3": {"name": "picture", "visible_pos": [0], "bbox2d": [[0, 0, 1, 1]]}}}
    lex = swb.build_lexicon(recs, flags, boxes, min_count=1, shrinkage=0.0)
    # bedroom: seen twice, both times with bed + picture (base rate 2/3 each) -> equal weights
    assert lex["bedroom"] == {"bed": 0.5, "picture": 0.5}
    assert lex["sofa"] == {"sofa": 1.0}
    assert "left" not in lex and "turn" not in lex  # excluded / motion words
    with pytest.raises(DataError, match="no objects entry"):
        swb.build_lexicon(recs, flags, {"S_a": {}}, min_count=1)
    with pytest.raises(DataError, match="no 'True'"):
        swb.build_lexicon(recs, {k: ["False"] * len(v) for k, v in flags.items()}, boxes)


# ---- the artefact through the real loaders ------------------------------------------------------------
def test_artefact_loads_and_validates(world, episodes):
    counts = world.validate()
    assert counts == world.manifest["counts"]
    n = {sp: len(episodes[sp]) for sp in sw.SPLITS}
    assert 150 <= n["train"] <= 400 and 50 <= n["val_unseen"] <= 150 and n["val_seen"] > 0
    # the same files through the shared/data-style loader, and the expected scans per split
    assert [e.instr_id for e in load_r2r_split(world.root, "train", imagine_flags=True)] == \
        [e.instr_id for e in episodes["train"]]
    assert {e.scan for e in episodes["train"]} == set(world.config.seen_scans)
    assert {e.scan for e in episodes["val_seen"]} <= set(world.config.seen_scans)
    assert {e.scan for e in episodes["val_unseen"]} == set(world.config.unseen_scans)
    paths = {sp: {e.path_id for e in episodes[sp]} for sp in sw.SPLITS}
    assert not (paths["train"] & paths["val_seen"]) and not (paths["train"] & paths["val_unseen"])
    for sp in sw.SPLITS:
        for e in episodes[sp]:
            assert len(e.imagine_flags) == len(e.sub_instructions) == len(e.chunk_view)
    # every graph node of every scan has view features, and nothing else is stored
    graphs = world.graphs()
    with world.view_store() as views:
        keys = set(views.keys())
        need = {f"{s}_{v}" for s, v in required_viewpoints([e for sp in sw.SPLITS for e in episodes[sp]], graphs)}
        assert keys == need == {f"{s}_{v}" for s, g in graphs.items() for v in g.viewpoints}
    # the flags are the paper's: identical to the R2R-Imagine entries copied into the artefact
    for sp in sw.SPLITS:
        raw = json.loads(world.flags_path(sp).read_text())
        for e in episodes[sp]:
            assert tuple(f == "True" for f in raw[e.instr_id]) == e.imagine_flags


def test_feature_shapes_and_rows(world, episodes):
    D = world.feat_dim
    with h5py.File(world.view_features_path, "r") as f:
        for k in list(f.keys())[:50]:
            assert f[k].shape == (36, D) and f[k].dtype == np.float32
    for sp in sw.SPLITS:
        with world.imagination_store(sp) as store, h5py.File(world.imagination_path(sp), "r") as f:
            assert set(f.keys()) == {e.instr_id for e in episodes[sp] if e.num_imaginations}
            for e in episodes[sp]:
                x = store.get(e.instr_id, e.num_imaginations)
                assert x.shape == (e.num_imaginations, D) and x.dtype == np.float32 and np.isfinite(x).all()
            assert f[next(iter(f.keys()))].dtype == np.float32
    nps = world.noun_phrases("val_unseen")
    e = episodes["val_unseen"][0]
    assert len(nps[e.instr_id]) == len(e.sub_instructions)


def test_environment_walks_every_gt_path(world, episodes):
    from imaginejax.env.environment import encode_episodes

    env, table = world.environment(as_jax=False)
    assert table.shape == (len(env.feature_keys), 36, world.feat_dim) and table.dtype == np.float32
    with world.view_store() as views:
        s, v = env.feature_keys[7].split("_", 1)
        np.testing.assert_array_equal(table[7], views.get(s, v))
    for sp in sw.SPLITS:
        scans, starts, heads, gt = encode_episodes(env, episodes[sp])
        assert gt.shape[0] == len(episodes[sp]) and (gt[:, 0] == starts).all()
        for e in episodes[sp]:
            for a, b in zip(e.path[:-1], e.path[1:]):
                assert b in env.candidates(e.scan, a), f"{e.instr_id}: {a} -> {b} is not a candidate"


def test_bad_artefact_and_bad_options_raise(world, tmp_path):
    with pytest.raises(DataError, match="manifest.json missing"):
        sw.load_sample_world(tmp_path)
    with pytest.raises(ConfigError, match="unknown sample-world split"):
        world.episodes("test")
    with pytest.raises(ConfigError):
        sw.BuildConfig(dim=0)
    with pytest.raises(ConfigError, match="both seen and unseen"):
        sw.BuildConfig(unseen_scans=(sw.SEEN_SCANS[0],))
    with pytest.raises(ConfigError):
        sw.BuildConfig(view_noise=-1.0)
    # a copy with one imagination row too few fails validation, naming the key
    root = tmp_path / "w"
    shutil.copytree(world.root, root)
    path = root / "features" / "imaginations_val_unseen.hdf5"
    with h5py.File(path, "r") as f:
        arrays = {k: f[k][()] for k in f.keys()}
    victim = next(k for k, v in arrays.items() if v.shape[0] > 1)
    arrays[victim] = arrays[victim][:-1]
    write_h5_atomic(path, arrays)
    with pytest.raises(DataError, match=victim):
        sw.load_sample_world(root).validate()
    # a view-feature store that lacks a graph node fails too
    vpath = root / "features" / "view_features.hdf5"
    with h5py.File(vpath, "r") as f:
        views = {k: f[k][()] for k in list(f.keys())[1:]}
    write_h5_atomic(vpath, views)
    with pytest.raises(DataError, match="lacks view features"):
        sw.load_sample_world(root).validate()


def test_cli_help():
    with pytest.raises(SystemExit) as exc:
        swb.main(["--help"])
    assert exc.value.code == 0


def test_cli_check_validates_without_writing(world, episodes, capsys):
    before = {p: p.stat().st_mtime_ns for p in world.root.rglob("*") if p.is_file()}
    assert swb.main(["--out", str(world.root), "--check"]) == 0
    out = capsys.readouterr().out
    assert f"val_unseen: {len(episodes['val_unseen'])} instructions" in out
    assert f"signal train: imagination closer to its chunk_view views than to random views in " \
           f"{world.manifest['signal']['train']['win_rate']:.3f}" in out
    assert before == {p: p.stat().st_mtime_ns for p in world.root.rglob("*") if p.is_file()}


def test_cli_select_without_data_dir_is_a_clear_error(tmp_path, capsys):
    assert swb.main(["--out", str(tmp_path / "x"), "--stage", "select"]) == 2
    assert "--data-dir" in capsys.readouterr().err


# ---- deterministic rebuild ----------------------------------------------------------------------------
def test_feature_stage_rebuilds_identical_stores(world, tmp_path):
    root = tmp_path / "w"
    shutil.copytree(world.root, root, ignore=shutil.ignore_patterns("*.hdf5"))
    m = swb.build(None, root, world.config, stages=("features",), log=lambda *_: None)
    assert m["signal"] == world.manifest["signal"] and m["counts"] == world.manifest["counts"]
    for name in ["view_features.hdf5"] + [f"imaginations_{sp}.hdf5" for sp in sw.SPLITS]:
        a, b = world.root / "features" / name, root / "features" / name
        with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
            assert sorted(fa.keys()) == sorted(fb.keys())
            for k in fa.keys():
                np.testing.assert_array_equal(fa[k][()], fb[k][()])
        assert filecmp.cmp(a, b, shallow=False), f"{name}: same arrays but different bytes"
    assert filecmp.cmp(world.root / "manifest.json", root / "manifest.json", shallow=False)
    assert filecmp.cmp(world.root / "README.md", root / "README.md", shallow=False)


def _spacy_filter_or_skip():
    pytest.importorskip("spacy")
    from imaginejax.imagine.landmarks import LandmarkFilter

    filt = LandmarkFilter()
    try:
        filt.nlp
    except ConfigError as e:
        pytest.skip(f"no spaCy English model: {e}")
    return filt


def test_noun_phrase_spans_match_the_landmark_filter(world):
    """A few stored spans recomputed with the project's filter. If this fails after a change to
    imagine/landmarks.py or imagine/segment.py, rebuild the sample world (see sample_world.py)."""
    from imaginejax.imagine.segment import segment_fgr2r_records

    filt = _spacy_filter_or_skip()
    records = json.loads(world.fgr2r_path("val_seen").read_text())[:3]
    segs = segment_fgr2r_records(records, source="sample")
    stored = {r["instruction_id"]: r for r in json.loads(world.noun_phrases_path("val_seen").read_text())}
    for s in segs:
        assert [list(x) for x in s.spans] == stored[s.instr_id]["instr_segmentation_indices"]
        assert filt.noun_phrase_spans(s) == stored[s.instr_id]["noun_phrase_indices"]


@pytest.mark.slow
@pytest.mark.skipif(not (SHARED / "REVERIE" / "BBoxes.json").is_file(), reason="needs ../shared/data")
def test_full_build_reproduces_the_committed_artefact(world, tmp_path):
    _spacy_filter_or_skip()
    out = tmp_path / "sample_world"
    swb.build(SHARED, out, world.config, log=lambda *_: None)
    committed = sorted(p.relative_to(world.root) for p in world.root.rglob("*") if p.is_file())
    built = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    assert built == committed
    for rel in committed:
        assert filecmp.cmp(world.root / rel, out / rel, shallow=False), f"{rel} differs from a fresh build"
    # connectivity graphs and licences are byte copies of shared/data
    for s in world.scans:
        assert filecmp.cmp(SHARED / "connectivity" / f"{s}_connectivity.json",
                           world.connectivity_dir / f"{s}_connectivity.json", shallow=False)
    assert filecmp.cmp(SHARED / "connectivity" / "LICENSE", world.connectivity_dir / "LICENSE", shallow=False)


REVERIE_ADDITIONS = ("REVERIE/data_v1/", "REVERIE/data_v2/", "features/object_features.hdf5",
                     "features/reverie_imaginations_", "noun_phrases/reverie_noun_phrases_")


def test_artefact_size_is_lean(world):
    sizes = {p.relative_to(world.root).as_posix(): p.stat().st_size for p in world.root.rglob("*") if p.is_file()}
    reverie = sum(n for k, n in sizes.items() if k.startswith(REVERIE_ADDITIONS))
    assert sum(sizes.values()) - reverie < 8_400_000  # the R2R part
    assert 0 < reverie < 3_000_000  # the REVERIE additions


# ---- the signal ---------------------------------------------------------------------------------------
def _win_rate(world, episodes, split, imagination_of, seed=0):
    """Independent re-implementation of the measure; ``imagination_of(e, row)`` gives the query vector."""
    graphs = world.graphs()
    rng = np.random.Generator(np.random.PCG64(seed))
    wins = n = 0
    with world.view_store() as views:
        for e in episodes[split]:
            if not e.num_imaginations:
                continue
            row = 0
            for k, flag in enumerate(e.imagine_flags):
                if not flag:
                    continue
                x = imagination_of(e, row)
                x = x / np.linalg.norm(x)
                row += 1
                s, t = e.chunk_view[k]
                gt = list(dict.fromkeys(e.path[s - 1:t]))
                others = [v for v in graphs[e.scan].viewpoints if v not in gt]
                rnd = [others[i] for i in rng.choice(len(others), size=min(len(gt), len(others)), replace=False)]

                def best(vps):
                    m = np.concatenate([views.get(e.scan, v).astype(np.float64) for v in vps])
                    return float((m / np.linalg.norm(m, axis=1, keepdims=True) @ x).max())

                a, b = best(gt), best(rnd)
                wins += 1.0 if a > b else 0.5 if a == b else 0.0
                n += 1
    return wins / n, n


def test_signal_exceeds_chance_and_vanishes_with_wrong_imaginations(world, episodes):
    stores = {sp: world.imagination_store(sp) for sp in ("train", "val_unseen")}
    try:
        total_w = total_n = 0.0
        for sp, store in stores.items():
            rate, n = _win_rate(world, episodes, sp, lambda e, r: store.get(e.instr_id, e.num_imaginations)[r].astype(np.float64))
            measured = swb.signal_measure(world, sp)
            assert measured["true_sub_instructions"] == n
            assert math.isclose(measured["win_rate"], rate, abs_tol=1e-12)
            total_w += rate * n
            total_n += n
        pooled = total_w / total_n
        sd = math.sqrt(0.25 / total_n)
        assert pooled > 0.5 + 2 * sd, f"pooled win rate {pooled:.3f} over {int(total_n)} is not above chance"
        # control: each sub-instruction gets the imagination of an instruction of another scan
        store = stores["val_unseen"]
        eps = [e for e in episodes["val_unseen"] if e.num_imaginations]
        rows = [(e, r) for e in eps for r in range(e.num_imaginations)]
        other = {}
        half = len(rows) // 2
        for i, (e, r) in enumerate(rows):
            j = (i + half) % len(rows)
            while rows[j][0].scan == e.scan:
                j = (j + 1) % len(rows)
            other[(e.instr_id, r)] = rows[j]
        def wrong(e, r):
            e2, r2 = other[(e.instr_id, r)]
            return store.get(e2.instr_id, e2.num_imaginations)[r2].astype(np.float64)
        rate_wrong, n = _win_rate(world, episodes, "val_unseen", wrong)
        assert abs(rate_wrong - 0.5) < 3 * math.sqrt(0.25 / n), rate_wrong
    finally:
        for s in stores.values():
            s.close()


def test_view_features_carry_landmark_signal(world):
    """A perfect imagination (the names of the objects really at the chunk's viewpoints) finds its views."""
    oracle = swb.signal_measure(world, "val_unseen", oracle=True)
    assert oracle["oracle"] is True and oracle["true_sub_instructions"] > 300
    assert oracle["win_rate"] > 0.8
    assert oracle["win_rate"] > swb.signal_measure(world, "val_unseen")["win_rate"]
    assert round(oracle["win_rate"], 4) == world.manifest["signal_oracle"]["val_unseen"]["win_rate"]


# ---- REVERIE additions: the manifest pins every file ------------------------------------------------
def test_manifest_hashes_match_every_file(world, tmp_path):
    sw.check_hashes(world)
    hashes = world.manifest["files_sha256"]
    assert set(hashes) == {p.relative_to(world.root).as_posix() for p in world.root.rglob("*")
                           if p.is_file()} - set(sw.HASH_EXCLUDED)
    # the R2R part predates the REVERIE additions and stayed byte-identical (hashes of the R2R-only build)
    before = {"features/view_features.hdf5": "84b42bd31108ac42f382756c663c2429c9c3cfc9b061d1d1982b9c7b1861787c",
              "features/imaginations_val_unseen.hdf5": "17f0577210b78a048651f73a1ab48554d19d694c1b544d2276fa151810fa2ff2",
              "R2R/R2R_train.json": "5c4dbd3a19a8a4d691a386b0851fec5d92d8187301b8a63491ce593c977ad31d"}
    assert {k: hashes[k] for k in before} == before
    root = tmp_path / "w"
    shutil.copytree(world.root, root)
    (root / "REVERIE" / "data_v1" / "REVERIE_val_seen.json").write_text("[]\n")
    with pytest.raises(DataError, match="REVERIE_val_seen.json"):
        sw.check_hashes(sw.load_sample_world(root))
