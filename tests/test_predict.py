"""`imaginejax predict` end to end on the bundled sample world (tiny random DUET-Imagine / HAMT-Imagine in
the original PyTorch layout): the files it writes, their agreement with `imaginejax evaluate`, sharding
over 1 vs 4 devices (identical trajectories, metrics equal to 1e-12), a test split's
validated submission, and one-line errors for a wrong setting.

The argmax programs are shared: the DUET runs here compile two programs (a batch of 8 on one device, and
split over four), and later calls in the module reuse them.
"""
import dataclasses
import json
import pathlib
import shutil

import jax
import numpy as np
import pytest

from imaginejax.checkpoints_convert.duet import export_duet_checkpoint
from imaginejax.checkpoints_convert.hamt import export_hamt_checkpoint
from imaginejax import cli
from imaginejax.agents import hamt_agent as H
from imaginejax.data.sample_world import load_sample_world
from imaginejax.errors import ConfigError
from imaginejax.train import hamt_task as HT
from imaginejax.train.duet_task import DuetTask, tiny_model_config
from numpy_params import duet_params, hamt_agent_params


SPLIT = "val_unseen"


@pytest.fixture(scope="module")
def world():
    return load_sample_world()


def _stores(world, split=SPLIT):
    return ["--view-features", str(world.view_features_path), "--imaginations", str(world.imagination_path(split)),
            "--noun-phrases", str(world.noun_phrases_path(split))]


@pytest.fixture(scope="module")
def duet_ckpt(tmp_path_factory, world):
    # one language and one cross-modal layer (the demo's model has two of each): what is checked here
    # holds for any weights and depth, and the argmax programs compile in about half the time; the
    # weights are init_duet's shapes and inits drawn with numpy (jax.random compiles one program per shape)
    cfg = tiny_model_config(world.feat_dim, num_l_layers=1, num_x_layers=1)
    params = duet_params(cfg, 3)
    path = tmp_path_factory.mktemp("duet") / "best_val_unseen"
    export_duet_checkpoint(path, params, cfg)
    return path


def _predict(ckpt, world, out, *extra, split=SPLIT, data_dir=None, stores=None):
    # the tiny models have 4 heads of 16 (a file alone says hidden 64: 1 head by the hidden / 64 rule)
    argv = ["predict", "--checkpoint", str(ckpt), "--num-heads", "4", "--split", split,
            "--data-dir", str(data_dir or world.root),
            *(stores if stores is not None else _stores(world, split)), "--out", str(out), "--no-progress", *extra]
    return cli.main(argv)


def _read(path):
    return json.loads(pathlib.Path(path).read_text())


def _assert_same_metrics(got, want):
    """Equal to 1e-12: the same per-episode values, averaged in another episode order."""
    assert got.keys() == want.keys()
    for k in got:
        assert abs(got[k] - want[k]) <= 1e-12, (k, got[k], want[k])


@pytest.fixture(scope="module")
def duet_run(tmp_path_factory, duet_ckpt, world):
    out = tmp_path_factory.mktemp("pred1")
    assert _predict(duet_ckpt, world, out, "--devices", "1", "--batch-size", "8") == 0
    return out


def test_predict_writes_the_three_files_and_evaluate_agrees(duet_run, world, tmp_path, capsys):
    traj = _read(duet_run / f"trajectories_{SPLIT}.json")
    metrics = _read(duet_run / f"metrics_{SPLIT}.json")
    per_ep = _read(duet_run / f"per_episode_{SPLIT}.json")
    log = _read(duet_run / "predict_log.json")
    eps = world.episodes(SPLIT)
    assert sorted(r["instr_id"] for r in traj) == sorted(e.instr_id for e in eps)
    # DUET format: a list of per-step viewpoint lists, starting at the start viewpoint
    start = {e.instr_id: e.path[0] for e in eps}
    for r in traj:
        assert set(r) == {"instr_id", "trajectory"}
        assert r["trajectory"][0] == [start[r["instr_id"]]]
        assert all(isinstance(seg, list) and seg for seg in r["trajectory"])
    assert log["episodes"] == len(eps) and log["global_batch"] == 8 and log["devices"] == 1
    assert log["checkpoint"]["family"] == "duet_imagine" and log["imaginations_mode"] == "normal"
    assert sorted(per_ep["instr_id"]) == sorted(e.instr_id for e in eps)
    # the same numbers from the evaluator command on the written trajectories
    capsys.readouterr()
    out = tmp_path / "per_episode.json"
    assert cli.main(["evaluate", "--task", "r2r", "--split", SPLIT, "--preds", str(duet_run / f"trajectories_{SPLIT}.json"),
                     "--data-dir", str(world.root), "--per-episode", str(out)]) == 0
    assert _read(out) == per_ep
    printed = capsys.readouterr().out
    summary = json.loads(printed[printed.index("{"):printed.index("}") + 1])
    assert summary == metrics


@pytest.mark.slow   # compiles the continuous programs for a 4-device mesh (~100 s on 2 cores)
def test_one_and_four_devices_give_identical_trajectories_and_metrics(duet_run, duet_ckpt, world, tmp_path):
    assert len(jax.devices()) == 4
    want = {r["instr_id"]: r["trajectory"] for r in _read(duet_run / f"trajectories_{SPLIT}.json")}
    want_metrics = _read(duet_run / f"metrics_{SPLIT}.json")
    want_per_ep = _read(duet_run / f"per_episode_{SPLIT}.json")
    # 4 devices x 2 episodes: the global batch of the 1-device run, split over the mesh (other batch sizes
    # and device counts against recorded trajectories: tests/test_predict_fixtures.py)
    for extra, batch in ((["--devices", "4", "--batch-size", "2"], 8),):
        out = tmp_path / f"b{batch}"
        assert _predict(duet_ckpt, world, out, *extra) == 0
        got = {r["instr_id"]: r["trajectory"] for r in _read(out / f"trajectories_{SPLIT}.json")}
        assert got == want
        assert _read(out / "predict_log.json")["global_batch"] == batch
        _assert_same_metrics(_read(out / f"metrics_{SPLIT}.json"), want_metrics)
        per_ep = _read(out / f"per_episode_{SPLIT}.json")
        order = [per_ep["instr_id"].index(i) for i in want_per_ep["instr_id"]]
        for k, values in want_per_ep.items():
            if k != "instr_id":
                np.testing.assert_allclose(np.asarray(per_ep[k], float)[order], np.asarray(values, float),
                                           rtol=0, atol=1e-12)


@pytest.mark.slow
def test_static_batching_gives_the_continuous_trajectories(duet_run, duet_ckpt, world, tmp_path):
    """--batching static (one rollout per batch until its longest episode stops, as the original) and the
    default continuous batching (a stopped episode's slot takes the next one) write the same file: the
    same trajectories, in the same order, and the same metrics."""
    out = tmp_path / "static"
    assert _predict(duet_ckpt, world, out, "--devices", "1", "--batch-size", "8", "--batching", "static") == 0
    for name in (f"trajectories_{SPLIT}.json", f"metrics_{SPLIT}.json", f"per_episode_{SPLIT}.json"):
        assert (out / name).read_bytes() == (duet_run / name).read_bytes(), name
    assert _read(out / "predict_log.json")["batching"] == "static"
    assert _read(duet_run / "predict_log.json")["batching"] == "continuous"


@pytest.fixture(scope="module")
def test_split_dir(tmp_path_factory, world):
    """The sample world with a 'test' split: val_unseen's annotations with the paths cut to the start
    viewpoint (as the public R2R test file), its flags, noun phrases and imaginations."""
    root = tmp_path_factory.mktemp("with_test") / "data"
    shutil.copytree(world.root, root)
    for sub, name in (("R2R", "R2R_{}.json"), ("FGR2R", "FGR2R_{}.json")):
        recs = _read(root / sub / name.format(SPLIT))
        for r in recs:
            r["path"] = r["path"][:1]
            r.pop("chunk_view", None)   # the public FG-R2R test file has no sub-paths
        (root / sub / name.format("test")).write_text(json.dumps(recs))
    shutil.copy(root / "R2R-Imagine" / f"generated_flags_{SPLIT}.json", root / "R2R-Imagine" / "generated_flags_test.json")
    return root


def test_test_split_writes_a_validated_submission(duet_ckpt, world, test_split_dir, tmp_path):
    stores = ["--view-features", str(world.view_features_path), "--imaginations", str(world.imagination_path(SPLIT)),
              "--noun-phrases", str(world.noun_phrases_path(SPLIT))]
    out = tmp_path / "test"
    assert _predict(duet_ckpt, world, out, "--devices", "1", split="test", data_dir=test_split_dir, stores=stores) == 0
    assert not (out / "metrics_test.json").exists()
    sub = out / "submission_test.json"
    assert cli.main(["submission", "validate", "--task", "r2r", "--split", "test", "--submission", str(sub),
                     "--data-dir", str(test_split_dir)]) == 0
    records = _read(sub)
    # leaderboard rows [viewpoint, heading, elevation] with the same viewpoints as the DUET trajectories
    traj = {r["instr_id"]: [vp for seg in r["trajectory"] for vp in seg] for r in _read(out / "trajectories_test.json")}
    assert {r["instr_id"]: [row[0] for row in r["trajectory"]] for r in records} == traj


def test_predict_errors_are_one_line(duet_ckpt, duet_run, world, tmp_path, capsys):
    capsys.readouterr()
    # the output exists: refused without --overwrite, naming the file
    assert _predict(duet_ckpt, world, duet_run, "--devices", "1") == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --out") and "--overwrite" in err and len(err.splitlines()) == 1
    # a REVERIE task for an R2R checkpoint
    assert _predict(duet_ckpt, world, tmp_path / "x", "--task", "reverie") == 2
    err = capsys.readouterr().err.strip()
    assert err == "error: --task reverie: the checkpoint (duet_imagine) is a r2r model"
    # a missing imagination store is found by the data check before anything compiles
    stores = _stores(world)
    stores[3] = str(tmp_path / "missing.hdf5")
    assert _predict(duet_ckpt, world, tmp_path / "y", stores=stores) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "missing.hdf5" in err
    assert not (tmp_path / "y").exists()


def test_overwrite_replaces_the_splits_files_together_and_keeps_the_rest(duet_ckpt, duet_run, world, tmp_path,
                                                                        monkeypatch):
    """--overwrite: the split's files are the new run's (a stale file of the split is gone), every other
    file stays the same file, nothing is left beside the folder, and a failing run leaves it untouched."""
    out = tmp_path / "out"
    shutil.copytree(duet_run, out)
    (out / f"submission_{SPLIT}.json").write_text("[]")          # stale: this split has ground truth
    (out / f".trajectories_{SPLIT}.json.99.0123abcd.tmp").write_text("[")   # a killed writer's temp file
    (out / "trajectories_val_seen.json").write_text("[1]")       # another split's: kept
    (out / "notes").mkdir()
    (out / "notes" / "a.txt").write_text("mine")
    kept = {p: p.stat().st_ino for p in (out / "trajectories_val_seen.json", out / "notes" / "a.txt")}
    want = {name: (duet_run / name).read_bytes() for name in
            (f"trajectories_{SPLIT}.json", f"metrics_{SPLIT}.json", f"per_episode_{SPLIT}.json")}
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    # a run that fails after the rollout, while writing (here: scoring): nothing changes
    def broken_score(self, *a, **k):
        raise ConfigError("scoring failed")
    with monkeypatch.context() as m:
        m.setattr(DuetTask, "score", broken_score)
        assert _predict(duet_ckpt, world, out, "--devices", "1", "--batch-size", "8", "--overwrite") == 2
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert _predict(duet_ckpt, world, out, "--devices", "1", "--batch-size", "8", "--overwrite") == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [".imaginejax.lock", "notes", "predict_log.json", "trajectories_val_seen.json", *want])
    assert {name: (out / name).read_bytes() for name in want} == want
    assert {p: p.stat().st_ino for p in kept} == kept and (out / "trajectories_val_seen.json").read_text() == "[1]"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


@pytest.fixture(scope="module")
def hamt_ckpt(tmp_path_factory, world):
    cfg = HT.tiny_hamt_config(world.feat_dim)
    # init_params' layout, shapes and inits drawn with numpy (as duet_ckpt's)
    vln_bert, critic = H.split_agent_params(hamt_agent_params(cfg, 4))
    path = tmp_path_factory.mktemp("hamt") / "best_val_unseen"
    export_hamt_checkpoint(vln_bert, critic, cfg, path)
    return path


@pytest.mark.slow   # a second model family's compile (~50 s)
def test_hamt_imagine_predict_matches_the_task_rollout(hamt_ckpt, world, tmp_path):
    """The command on an original-layout HAMT-Imagine file (continuous batching, the default) = the
    HamtTask's own argmax evaluation of the parameters it was written from with static batching, the
    original's schedule (the critic never applied): the same trajectories and metrics."""
    out = tmp_path / "hamt"
    assert _predict(hamt_ckpt, world, out, "--devices", "1") == 0
    traj = _read(out / f"trajectories_{SPLIT}.json")
    log = _read(out / "predict_log.json")
    assert log["checkpoint"]["family"] == "hamt_imagine" and log["episodes"] == len(world.episodes(SPLIT))
    cfg = HT.tiny_hamt_config(world.feat_dim)
    task = HT.HamtTask.from_sample_world(world, cfg, splits=(SPLIT,))
    params = hamt_agent_params(cfg, 4)   # what hamt_ckpt wrote
    want = task.predict(params, SPLIT, batching="static")
    assert log["batching"] == "continuous"
    assert sorted(traj, key=lambda r: r["instr_id"]) == sorted(want, key=lambda r: r["instr_id"])
    _assert_same_metrics(_read(out / f"metrics_{SPLIT}.json"), task.score(want, SPLIT)[0])


def test_continuous_pools_one_per_split_when_contexts_pad_else_one_per_shape(world, monkeypatch):
    """ContinuousArgmax.run's pools (no compile: the pool itself is recorded): the paper's model pads every
    text bucket's contexts into one pool; LAD fusion and visual concatenation, which cannot pad, get one
    pool per run of same-shape batches, in order."""
    from imaginejax.agents import continuous as C
    from imaginejax.agents.batching import AgentBatch, BatchMeta

    def batch(L, K, name):
        z = np.zeros
        b = AgentBatch(z((2, L), np.int32), z((2, L), bool), z((2, K, 4), np.float32), z((2, K), bool),
                       z((2, K, L), np.int32), z(2, np.int32), z(2, np.int32), z(2, np.float32), z((2, 3), np.int32),
                       z(2, np.int32), np.ones(2, bool))
        return b, BatchMeta((name,), ("s",), ("v",), L, K)

    batches = [batch(48, 4, "a"), batch(48, 4, "b"), batch(64, 4, "c"), batch(96, 8, "d")]
    pools = []
    monkeypatch.setattr(C.ContinuousArgmax, "_run_pool", lambda self, params, bs, width: pools.append(
        (width, [m.instr_ids[0] for _, m in bs])) or iter(()))
    cfg = tiny_model_config(world.feat_dim)
    agent = C.A.AgentConfig(n_max=8)
    for model, width, want in ((cfg, 104, [(104, ["a", "b", "c", "d"])]),
                               (dataclasses.replace(cfg, lad_fusion=True), 104,
                                [(None, ["a", "b"]), (None, ["c"]), (None, ["d"])]),
                               (dataclasses.replace(cfg, concat_imagine_with="visual"), 104,
                                [(None, ["a", "b"]), (None, ["c"]), (None, ["d"])]),
                               (cfg, None, [(None, ["a", "b"]), (None, ["c"]), (None, ["d"])])):
        pools.clear()
        list(C.ContinuousArgmax(env=None, model_config=model, agent_config=agent).run(None, iter(batches), width))
        assert pools == want, (model.lad_fusion, model.concat_imagine_with, width)
