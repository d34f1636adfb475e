"""`imaginejax data synthesize`: a small synthetic folder from the bundled sample world (laid out like the
public data), its layout and formats, seeded reproducibility, resume / refusal rules, and the loaders."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from imaginejax.data import layout
from imaginejax.builders import synthetic as S
from imaginejax.errors import ConfigError

SAMPLE = Path(__file__).resolve().parents[1] / "imaginejax" / "data" / "assets" / "sample_world"
SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SPLITS = ("train", "val_seen", "val_unseen")
OPTS = ["--splits", *SPLITS, "--scans", "2", "--paths-per-split", "4", "--no-progress"]


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    """The sample world without FGR2R_train.json and without the val_seen flags, so that the build derives
    both (as it derives the real data's missing FG-R2R train and test flags)."""
    src = tmp_path_factory.mktemp("source")
    for d in ("connectivity", "R2R", "FGR2R", "R2R-Imagine"):
        shutil.copytree(SAMPLE / d, src / d)
    (src / "FGR2R" / "FGR2R_train.json").unlink()
    (src / "R2R-Imagine" / "generated_flags_val_seen.json").unlink()
    return src


@pytest.fixture(scope="module")
def built(source, tmp_path_factory) -> Path:
    """Build A through the `imaginejax data` command's parser (imaginejax.data.cli)."""
    import argparse

    from imaginejax.data import cli

    parser = argparse.ArgumentParser(prog="imaginejax")
    cli.register(parser.add_subparsers(dest="command"))
    out = tmp_path_factory.mktemp("synth") / "a"
    args = parser.parse_args(["data", "synthesize", "--source", str(source), "--out", str(out), "--seed", "0", *OPTS])
    assert args.func(args) == 0
    return out


@pytest.fixture(scope="module")
def built_again(source, tmp_path_factory) -> Path:
    """Build B: same seed, noun phrases without spaCy (the features do not depend on them)."""
    out = tmp_path_factory.mktemp("synth") / "b"
    S.synthesize(source, out, S.SynthConfig(seed=0, splits=SPLITS, scans=2, paths_per_split=4,
                                            noun_phrases="sub-instruction"), progress=False, log=lambda *_: None)
    return out


def _h5(path):
    with h5py.File(path, "r") as f:
        return {k: f[k][()] for k in f.keys()}


def test_pinned_feature_values():
    # the generator's first values for a key: a build with seed 0 writes exactly these (any NumPy with PCG64)
    v = S.view_feature("17DRP5sb8fy_abc", 0)
    assert v.shape == (36, 1768) and v.dtype == np.float32
    np.testing.assert_array_equal(v[0, :3], np.array(REF_VIEW, np.float32))
    im = S.imagination_feature("123_0", 2, 0)
    assert im.shape == (2, 768) and im.dtype == np.float32
    np.testing.assert_array_equal(im[1, :3], np.array(REF_IMAG, np.float32))
    assert not np.array_equal(S.view_feature("17DRP5sb8fy_abc", 1)[0, :3], v[0, :3])


REF_VIEW = [1.516802430152893, -0.9214273691177368, -1.756104826927185]
REF_IMAG = [0.12538377940654755, -0.12193041294813156, 0.7721130847930908]


def test_fit_pieces_and_even_chunk_view():
    pieces = [["walk", "past", "the", "chair"], ["turn", "left"], ["stop"]]
    assert S.fit_pieces(pieces, 2, where="t") == [["walk", "past", "the", "chair"], ["turn", "left", "stop"]]
    assert S.fit_pieces(pieces, 4, where="t") == [["walk", "past"], ["the", "chair"], ["turn", "left"], ["stop"]]
    assert S.fit_pieces(pieces, 3, where="t") == pieces
    assert S.even_chunk_view(6, 3) == [[1, 3], [3, 4], [4, 6]]
    assert S.even_chunk_view(2, 3) == [[1, 1], [1, 2], [2, 2]]


def test_choose_scans():
    split_scans = {"train": {"a", "b"}, "val_seen": {"b"}, "val_unseen": {"c"}}
    assert S.choose_scans(["a", "b", "c", "d"], split_scans, None) == ["a", "b", "c", "d"]
    assert S.choose_scans(["a", "b", "c", "d"], split_scans, 2) == ["b", "c"]
    assert S.choose_scans(["a", "b", "c", "d"], split_scans, 3) == ["a", "b", "c"]
    with pytest.raises(ConfigError, match="at least 2 scans"):
        S.choose_scans(["a", "b", "c", "d"], split_scans, 1)


def test_layout_and_copies(built, source):
    m = json.loads((built / "manifest.json").read_text())
    assert m["synthetic"] is True and m["scans"] == 2
    assert "SYNTHETIC" in (built / "README.md").read_text()
    for sp in SPLITS:
        for p in (layout.r2r_annotations(built, sp), layout.fgr2r_annotations(built, sp), layout.imagine_flags(built, sp),
                  layout.noun_phrases(built, sp), layout.imaginations(built, sp)):
            assert os.path.isfile(p), p
    for d in ("connectivity", "R2R", "FGR2R", "R2R-Imagine"):
        assert (built / d / "LICENSE").read_bytes() == ((source / "FGR2R" / "LICENSE") if d == "R2R" else (source / d / "LICENSE")).read_bytes()
    scans = (built / "connectivity" / "scans.txt").read_text().split()
    assert len(scans) == 2
    for s in scans:
        assert Path(layout.connectivity(built, s)).read_bytes() == Path(layout.connectivity(source, s)).read_bytes()
    # R2R records of the chosen scans, fields unchanged, first 4 paths per split
    for sp in SPLITS:
        src = [r for r in json.loads(Path(layout.r2r_annotations(source, sp)).read_text()) if r["scan"] in scans][:4]
        assert json.loads(Path(layout.r2r_annotations(built, sp)).read_text()) == src
    # what was derived says so
    assert set(m["derived"]) == {"FGR2R/FGR2R_train.json", "R2R-Imagine/generated_flags_val_seen.json"}
    assert m["noun_phrase_method"] == "spacy"


def test_features_format(built):
    from imaginejax.env.graphs import list_scans

    views = _h5(layout.view_features(built))
    want = []
    for s in list_scans(built / "connectivity"):
        data = json.loads(Path(layout.connectivity(built, s)).read_text())
        want += [f"{s}_{r['image_id']}" for r in data if r["included"]]
    assert sorted(views) == sorted(want)
    for k, v in views.items():
        assert v.shape == (36, 1768) and v.dtype == np.float32
        np.testing.assert_array_equal(v, S.view_feature(k, 0))
    for sp in SPLITS:
        flags = json.loads(Path(layout.imagine_flags(built, sp)).read_text())
        imag = _h5(layout.imaginations(built, sp))
        assert set(imag) == {i for i, f in flags.items() if "True" in f}
        for iid, x in imag.items():
            assert x.shape == (flags[iid].count("True"), 768) and x.dtype == np.float32


def test_noun_phrases_valid(built):
    from imaginejax.data.r2r import load_r2r_split

    for sp in SPLITS:
        eps = {e.instr_id: e for e in load_r2r_split(built, sp, imagine_flags=True, tokenize=True)}
        rows = json.loads(Path(layout.noun_phrases(built, sp)).read_text())
        assert sorted(r["instruction_id"] for r in rows) == sorted(eps)
        for r in rows:
            e = eps[r["instruction_id"]]
            n_tok = len(e.instr_encoding)
            assert len(r["instr_segmentation_indices"]) == len(r["noun_phrase_indices"]) == len(e.imagine_flags)
            for a, b in r["instr_segmentation_indices"] + [s for lst in r["noun_phrase_indices"] for s in lst]:
                assert 0 <= a <= b < n_tok
    assert S.verify_folder(built, SPLITS)["val_unseen"]["instructions"] == 12


def test_derived_train_fits_real_flags(built, source):
    from imaginejax.data.r2r import load_r2r_split

    eps = load_r2r_split(built, "train", imagine_flags=True)  # one flag per derived sub-instruction
    real = json.loads((source / "R2R-Imagine" / "generated_flags_train.json").read_text())
    assert [list(map(str, e.imagine_flags)) for e in eps] == [real[e.instr_id] for e in eps]
    assert all(e.chunk_view[0][0] == 1 and e.chunk_view[-1][1] == len(e.path) for e in eps)


def test_loads_for_predict(built):
    from imaginejax.data.r2r import load_r2r_split

    eps = load_r2r_split(built, "val_unseen", imagine_flags=True, tokenize=True)
    assert len(eps) == 12 and all(e.instr_encoding[0] == 101 for e in eps)


def test_reproducible(built, built_again):
    for path in [layout.view_features] + [lambda d, sp=sp: layout.imaginations(d, sp) for sp in SPLITS]:
        a, b = _h5(path(built)), _h5(path(built_again))
        assert sorted(a) == sorted(b)
        for k in a:
            assert a[k].tobytes() == b[k].tobytes()
    rows = json.loads(Path(layout.noun_phrases(built_again, "val_unseen")).read_text())
    flags = json.loads(Path(layout.imagine_flags(built_again, "val_unseen")).read_text())
    r = rows[0]
    assert r["noun_phrase_indices"] == [[s] if f == "True" else [] for f, s in
                                        zip(flags[r["instruction_id"]], r["instr_segmentation_indices"])]


def test_refuses_and_resumes(built, source, tmp_path):
    cfg = S.SynthConfig(seed=0, splits=SPLITS, scans=2, paths_per_split=4, noun_phrases="sub-instruction")
    quiet = dict(progress=False, log=lambda *_: None)
    with pytest.raises(ConfigError, match="not empty"):
        S.synthesize(source, built, cfg, **quiet)
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    with pytest.raises(ConfigError, match="not written by"):
        S.synthesize(source, other, cfg, overwrite=True, **quiet)
    out = tmp_path / "r"
    S.synthesize(source, out, cfg, **quiet)
    store = Path(layout.imaginations(out, "val_seen"))
    before = store.read_bytes()
    store.unlink()  # as if the run had been killed before this store
    (store.parent / ".half.hdf5.tmp").write_bytes(b"partial")
    with pytest.raises(ConfigError, match="other options"):
        S.synthesize(source, out, S.SynthConfig(seed=1, splits=SPLITS, scans=2, paths_per_split=4,
                                                noun_phrases="sub-instruction"), resume=True, **quiet)
    S.synthesize(source, out, cfg, resume=True, **quiet)
    assert store.read_bytes() == before and not (store.parent / ".half.hdf5.tmp").exists()
    (out / "stale.txt").write_text("not in the new build")
    S.synthesize(source, out, cfg, overwrite=True, **quiet)
    assert store.read_bytes() == before
    # rebuilt beside and swapped in whole: nothing of the old folder, nothing left beside it but the lock
    assert not (out / "stale.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.imaginejax.lock", ".r.imaginejax.lock", "other", "r"]


@pytest.mark.skipif(not (SHARED / "R2R" / "R2R_test.json").is_file(), reason="needs ../shared/data")
def test_real_source_every_split(tmp_path):
    m = S.synthesize(SHARED, tmp_path / "s", S.SynthConfig(scans=3, paths_per_split=3), progress=False,
                     log=lambda *_: None)
    assert set(m["derived"]) == {"FGR2R/FGR2R_train.json", "R2R-Imagine/generated_flags_test.json"}
    scans = set((tmp_path / "s" / "connectivity" / "scans.txt").read_text().split())
    want = {}
    for sp in layout.SPLITS:
        recs = [r for r in json.loads(Path(layout.r2r_annotations(SHARED, sp)).read_text()) if r["scan"] in scans][:3]
        want[sp] = sum(min(3, len(r["instructions"])) for r in recs)
    assert {sp: c["instructions"] for sp, c in m["counts"].items()} == want
    assert want["test"] == 9 and len(scans) == 3
