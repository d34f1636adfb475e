"""REVERIE on the bundled sample world: the data (real REVERIE records, synthetic object features and goal
imaginations), the REVERIE alignment (one imagination per instruction, anchored on every valid text
token), and the `duet_imagine_reverie_sample` config end to end through the CLI (slow: the DAgger train
steps of the base and of the finetune each compile for most of a minute on a 2-core CPU).

Measured on the project machine (2 shared cores): the fast tests 75 s (load 7-12); the slow ones: the CLI
run 7.2 min (load ~5) to 17.7 min (load 7-12) on 4 devices, 2.3-4.3 min (load 3.7-6.5) on one (`--devices 1`:
two train steps and one set of argmax programs, which the untrained evaluation reuses), 2.0 min quiet with
the cheap build it now uses, the real-data wiring 40 s. The CLI run's figures (3 base + 2 finetune
iterations, val_seen, 56 instructions): untrained SR 0 / SPL 0 / RGS 0 / RGSPL 0 / NE 10.53 / TL 0.53;
trained, on one device with XLA's default build and with the cheap one alike, SR 14.29 / SPL 9.29 /
RGS 5.36 / RGSPL 5.36 / NE 6.78 / TL 14.85 (earlier versions of the code gave SR 14.29 / SPL 9.29 / RGS
3.57 / RGSPL 3.57 / NE 6.70 / TL 15.06 on 1 and 4 devices, and before that SR 30.36 / SPL 25.08 / RGS
14.29 / RGSPL 12.27 / NE 5.90 / TL 17.36).
"""
from __future__ import annotations

import json
import pathlib
import shutil

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imaginejax.agents import batching as BT
from imaginejax.builders import sample_world as swb
from imaginejax.data import sample_world as sw
from imaginejax.data.features import write_h5_atomic
from imaginejax.data.reverie import ObjectFeatureStore, load_obj2vps
from imaginejax.errors import DataError
from imaginejax.models import imagination, param_table
from imaginejax.train import wiring
from imaginejax.train.configs import get_experiment

SHARED = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="module")
def world():
    return sw.load_sample_world()


@pytest.fixture(scope="module")
def episodes(world):
    return {sp: world.reverie_episodes(sp) for sp in sw.SPLITS}


# ---- data ---------------------------------------------------------------------------------------------
def test_reverie_part_loads_and_validates(world, episodes):
    assert world.validate_reverie() == world.manifest["reverie_counts"]
    seen, unseen = set(world.config.seen_scans), set(world.config.unseen_scans)
    assert {e.scan for e in episodes["train"]} == seen and {e.scan for e in episodes["val_seen"]} <= seen
    assert {e.scan for e in episodes["val_unseen"]} == unseen
    assert 300 <= len(episodes["train"]) <= 500 and 40 <= len(episodes["val_unseen"]) <= 150
    ids = [e.instr_id for sp in sw.SPLITS for e in episodes[sp]]
    assert len(ids) == len(set(ids))
    assert not {e.path_id for e in episodes["train"]} & {e.path_id for e in episodes["val_seen"]}
    # goal viewpoints = every node that lists the target with a non-empty visible_pos (independent recount)
    boxes = json.loads(world.bbox_path.read_text())
    goals: dict[str, list[str]] = {}
    for key, objs in boxes.items():
        scan, vp = key.split("_")
        for oid, o in objs.items():
            if o["visible_pos"]:
                goals.setdefault(f"{scan}_{oid}", []).append(vp)
    graphs = world.graphs()
    for sp in sw.SPLITS:
        for e in episodes[sp]:
            path_id, obj_id, j = e.instr_id.split("_")
            assert (int(path_id), int(obj_id), int(j)) == (e.path_id, e.obj_id, e.instr_index)
            assert e.goal_viewpoints == tuple(goals[f"{e.scan}_{e.obj_id}"])
            assert all(v in graphs[e.scan].index for v in e.goal_viewpoints)
            assert e.imagine_flags == (True,) and e.num_imaginations == 1
        ends = sum(e.path[-1] in e.goal_viewpoints for e in episodes[sp])
        assert ends == len(episodes[sp]) if sp != "train" else ends >= len(episodes[sp]) - 3  # v2 train: 1 of 638 ends off-goal
    # the target object has features at every goal viewpoint; ids are the BBoxes ids
    with world.object_store() as store:
        for e in episodes["val_unseen"]:
            for vp in e.goal_viewpoints:
                o = store.get(e.scan, vp)
                assert e.obj_id in o["obj_ids"].tolist()
                assert set(o["obj_ids"].tolist()) == {int(k) for k, v in boxes[f"{e.scan}_{vp}"].items() if v["visible_pos"]}
    assert load_obj2vps(world.bbox_path) == {k: tuple(v) for k, v in goals.items()}


def test_goal_imaginations_exactly_one_row_per_instruction(world, episodes):
    for sp in sw.SPLITS:
        with h5py.File(world.reverie_imagination_path(sp), "r") as f:
            assert set(f.keys()) == {e.instr_id for e in episodes[sp]}
            assert all(f[k].shape == (1, world.feat_dim) and f[k].dtype == np.float32 for k in f.keys())


def test_two_goal_imagination_rows_are_refused(world, episodes, tmp_path):
    root = tmp_path / "w"
    shutil.copytree(world.root, root)
    path = root / "features" / "reverie_imaginations_val_seen.hdf5"
    with h5py.File(path, "r") as f:
        arrays = {k: f[k][()] for k in f.keys()}
    victim = sorted(arrays)[3]
    arrays[victim] = np.concatenate([arrays[victim], arrays[victim]])
    write_h5_atomic(path, arrays)
    with pytest.raises(DataError, match=victim):
        sw.load_sample_world(root).validate_reverie()
    # and make_batch refuses an R2R-style multi-flag instruction in a REVERIE batch
    env, _ = world.environment(as_jax=False)
    from dataclasses import replace

    from imaginejax.data.r2r import encode_instructions

    e = encode_instructions([episodes["val_seen"][0]])[0]
    two = replace(e, imagine_flags=(True, True))
    with pytest.raises(DataError, match="one goal imagination"):
        BT.make_batch([two], env, BT.BucketConfig(batch_size=2, text_lengths=(64,), imagination_counts=(2,)),
                      imaginations={e.instr_id: np.zeros((2, world.feat_dim), np.float32)},
                      imagination_dim=world.feat_dim, task="reverie")


def test_object_features_formula_and_layout(world):
    boxes = json.loads(world.bbox_path.read_text())
    key = next(k for k, v in sorted(boxes.items()) if sum(bool(o["visible_pos"]) for o in v.values()) >= 3)
    want = swb.object_features_for(key, boxes[key], world.config)
    with h5py.File(world.object_features_path, "r") as f:
        ds = f[key]
        assert set(ds.attrs) == {"obj_ids", "directions", "sizes"}  # DUET's ObjectFeatureDB attributes
        np.testing.assert_array_equal(ds[()], want["feats"])
        np.testing.assert_array_equal(ds.attrs["obj_ids"], want["obj_ids"])
        # a node without a visible object has no key (the original's "no objects")
        empty = [k for k, v in boxes.items() if not any(o["visible_pos"] for o in v.values())]
        assert empty and not any(k in f for k in empty)
    # feature = unit name vector + small noise
    oid = str(int(want["obj_ids"][0]))
    name_vec = swb.phrase_vector(swb.name_words(boxes[key][oid]["name"]), world.feat_dim, world.config.seed)
    assert float(np.linalg.norm(want["feats"][0] - name_vec)) < 4 * world.config.object_noise * np.sqrt(world.feat_dim)
    # direction: a box centred in view 12 (heading 0, horizon) points at (0, 0); view 25 is 30 deg right, up
    h, e = swb.object_direction(12, [270, 190, 100, 100])
    assert abs(h) < 1e-9 and abs(e) < 1e-9
    h, e = swb.object_direction(25, [270, 190, 100, 100])
    assert np.isclose(h, np.radians(30)) and np.isclose(e, np.radians(30))
    scan, vp = key.split("_")
    with ObjectFeatureStore(world.object_features_path, world.feat_dim) as store:
        o = store.get(scan, vp)
        assert o["feats"].shape == (len(want["obj_ids"]), world.feat_dim)
        np.testing.assert_allclose(o["sizes"], want["sizes"])
        assert store.get(scan, "not_a_viewpoint")["feats"].shape == (0, world.feat_dim)


def test_goal_imagination_formula(world, episodes):
    from imaginejax.imagine.landmarks import NOUN_PHRASE_EXCLUDED

    lexicon = swb.load_lexicon(world.root)
    rows = {r["instruction_id"]: r for r in json.loads(world.reverie_noun_phrases_path("val_unseen").read_text())}
    with world.reverie_imagination_store("val_unseen") as store:
        for e in episodes["val_unseen"][:5]:
            words = swb.noun_phrase_words(swb._tokens_of(e.instruction), rows[e.instr_id]["noun_phrase_indices"][0],
                                         NOUN_PHRASE_EXCLUDED)
            assert words
            v = swb.imagination_vector(words, lexicon, world.config)
            noise = swb._seeded_rng(world.config.seed, "reverie_imagination", e.instr_id).standard_normal(world.feat_dim)
            want = world.config.imagination_scale * v + world.config.imagination_noise * noise
            np.testing.assert_allclose(store.get(e.instr_id, 1)[0], want, rtol=0, atol=1e-6)
    # the goal imagination carries its target: closer to the target's object feature than to other objects
    assert all(world.manifest["reverie_signal"][sp]["win_rate"] > 0.75 for sp in sw.SPLITS)


@pytest.mark.skipif(not (SHARED / "REVERIE" / "BBoxes.json").is_file(), reason="needs ../shared/data")
def test_records_are_unchanged_copies_of_shared_data(world):
    for sp in sw.SPLITS:
        rel = world.reverie_path(sp).relative_to(world.root)
        src = {r["id"]: r for r in json.loads((SHARED / rel).read_text())}
        mine = json.loads(world.reverie_path(sp).read_text())
        assert mine and all(src[r["id"]] == r for r in mine)
        order = [r["id"] for r in json.loads((SHARED / rel).read_text()) if r["id"] in {m["id"] for m in mine}]
        assert order == [r["id"] for r in mine]  # file order kept


# ---- the REVERIE alignment -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def reverie_task(world):
    from imaginejax.agents import duet_agent as A
    from imaginejax.train.duet_task import DuetTask, tiny_model_config

    cfg = tiny_model_config(world.feat_dim, obj_feat_size=world.feat_dim)
    return DuetTask.from_sample_world(world, cfg, A.AgentConfig(n_max=48, detach_text=False),
                                      splits=("train", "val_seen"), task="reverie")


def test_reverie_task_batches_and_alignment_anchor_on_all_text_tokens(reverie_task, world):
    task = reverie_task
    assert task.task == "reverie" and task.agent_config.detach_text is False
    eps = task.episodes["val_seen"][:8]
    batch, meta = task.make_batch(eps, task.imaginations["val_seen"], "val_seen")
    n = len(eps)
    assert batch.imagine_feats.shape[1] == 1 and batch.imagine_masks[:n, 0].all()
    # one anchor per instruction = every valid token ([CLS] ... [SEP]) once
    np.testing.assert_array_equal(batch.np_token_counts[:n, 0], batch.txt_masks[:n].astype(np.int32))
    assert (batch.obj_id[:n] == [e.obj_id for e in eps]).all()
    with world.reverie_imagination_store("val_seen") as store:
        np.testing.assert_array_equal(batch.imagine_feats[0, 0], store.get(eps[0].instr_id, 1)[0])
    # the loss is 1 - cos(MLP(imagination), mean of all valid text embeddings), and the text gets a gradient
    rng = np.random.default_rng(0)
    H = world.feat_dim
    params = param_table.init_params(jax.random.PRNGKey(0), imagination.param_table(H, H, 128))
    txt = jnp.asarray(rng.standard_normal((batch.txt_ids.shape[0], batch.txt_ids.shape[1], H)), jnp.float32)
    imag = imagination.embed_imaginations(params, jnp.asarray(batch.imagine_feats))
    masks, counts = jnp.asarray(batch.imagine_masks), jnp.asarray(batch.np_token_counts)
    _, loss = imagination.align_imaginations(params, txt, imag, masks, counts, detach_text=False)
    proj = np.asarray(imagination.imagination_mlp(params["imagination_mlp"], imag))[:n, 0]
    t = np.asarray(txt)[:n]
    m = batch.txt_masks[:n, :, None]
    anchor = (t * m).sum(1) / m.sum(1)
    cos = (proj * anchor).sum(-1) / np.linalg.norm(proj, axis=-1) / np.linalg.norm(anchor, axis=-1)
    np.testing.assert_allclose(float(loss), float(np.mean(1 - cos)), rtol=1e-5)
    grad = jax.grad(lambda x: imagination.align_imaginations(params, x, imag, masks, counts, detach_text=False)[1])(txt)
    g = np.abs(np.asarray(grad))
    assert (g[:n].sum(-1)[batch.txt_masks[:n]] > 0).all() and (g.sum(-1)[~batch.txt_masks] == 0).all()
    grad_detached = jax.grad(lambda x: imagination.align_imaginations(params, x, imag, masks, counts)[1])(txt)
    assert float(jnp.abs(grad_detached).sum()) == 0.0  # R2R's --fix_lang_inside_cosine_model


def test_reverie_task_object_tables(reverie_task, world):
    task = reverie_task
    # train env: DUET's max_objects = 20; evaluation: every object (24 at the busiest node of the sample)
    assert task.env.objects.feats.shape[1] == 20
    with world.object_store() as store:
        most = max(len(store.get(*k.split("_", 1))["obj_ids"]) for k in store.keys())
        key = sorted(store.keys())[0]
        n_first = len(store.get(*key.split("_", 1))["obj_ids"])
    assert task.eval_env.objects.feats.shape[1] == most > 20
    assert int(task.eval_env.objects.counts[task.world.feature_keys.index(key)]) == n_first >= 1


# ---- the config through the CLI (slow) -------------------------------------------------------------------
class _BaseReached(Exception):
    pass


def test_train_devices_reach_the_base_training(monkeypatch, tmp_path):
    """`--devices 1` holds for the base REVERIE DUET the setup trains too, not only for the finetune (stopped
    there: nothing compiles; the CLI run below is on one device)."""
    from imaginejax import parallel
    from imaginejax.cli import main
    from imaginejax.models import duet
    from imaginejax.train import reverie_base

    def base(task, init, cfg, **kw):
        raise _BaseReached(parallel.data_size(kw["mesh"]))

    monkeypatch.setattr(reverie_base, "reverie_base_params", base)
    monkeypatch.setattr(duet, "init_duet", lambda rng, cfg: {})
    with pytest.raises(_BaseReached) as e:
        main(["train", "--config", "duet_imagine_reverie_sample", "--workdir", str(tmp_path / "run"), "--devices", "1",
              "--override", "settings.eval_split=val_seen", "best_split=val_seen", "progress=False"])
    assert e.value.args == (1,) and jax.device_count() == 4


def _records(workdir, split):
    from imaginejax.train.metrics_log import METRICS_FILE, read_records

    return [r for r in read_records(workdir / METRICS_FILE) if r.get("split") == split]


@pytest.mark.slow
def test_cli_short_finetune_reports_reverie_metrics_and_beats_the_untrained_agent(tmp_path, cheap_xla_compile,
                                                                                  reverie_task):
    """`imaginejax train --config duet_imagine_reverie_sample` with a few iterations (base + finetune), its
    logged REVERIE metrics, and the saved agent evaluated again outside the run and against the untrained one.

    One test (not a fixture shared by several), so that the run is never repeated by a second pytest-xdist
    worker. Compiled by tests/cheap_compile.py's cheap build, the run and the evaluations it is compared
    with alike: training mechanics and the REVERIE metrics, not a replay of the original. Measured alone on
    a quiet 2-core machine: the run 170 s with XLA's default build (111 s of it compiling, the two DAgger
    steps 42 + 47 s), 118 s cheap (57 s compiling), the same validation figures. On one device
    (``--devices 1``, which the base training follows too): the validation's argmax programs are then the
    ones the untrained agent is evaluated with (one device, batch 8), so they compile once; the 1 vs 4
    device equality of the train loop is tests/test_train_loop.py's, of the evaluation tests/test_predict.py's."""
    from imaginejax.cli import main
    from imaginejax.models import duet
    from imaginejax.train.agent_checkpoint import load_agent

    workdir, base = tmp_path / "run", tmp_path / "base"
    assert main(["train", "--config", "duet_imagine_reverie_sample", "--workdir", str(workdir), "--devices", "1",
                 "--override",
                 "iters=2", "log_every=1", "eval_every=2", "checkpoint_every=2", "progress=False",
                 "best_split=val_seen", "settings.base_iters=3", f"settings.base_workdir={base}",
                 "settings.eval_split=val_seen"]) == 0
    assert (base / "duet_reverie_base.pt").is_file()  # the base REVERIE DUET, original PyTorch layout
    recs = _records(workdir, "val_seen")
    assert recs and recs[-1]["iteration"] == 2
    trained = recs[-1]
    for k in ("sr", "spl", "rgs", "rgspl", "nav_error", "lengths", "oracle_sr"):
        assert np.isfinite(trained[k]), k
    assert trained["rgs"] <= trained["sr"] and trained["rgspl"] <= trained["rgs"]
    train = [r for r in _records(workdir, "train") if "OG_loss" in r]
    assert train and all(np.isfinite(r["OG_loss"]) and np.isfinite(r["contrastive_loss"]) for r in train)
    assert any(r["contrastive_loss"] > 0 for r in train)  # the goal imagination is aligned

    # the logged validation is the saved checkpoint's own: its params evaluated again outside the run
    saved = load_agent(workdir, which="latest")
    assert saved.iteration == trained["iteration"] and saved.config == reverie_task.model_config
    direct = reverie_task.evaluate(saved.params, "val_seen")
    assert {k: trained[k] for k in direct} == pytest.approx(direct, rel=1e-12, abs=1e-12)

    untrained = reverie_task.evaluate(duet.init_duet(jax.random.PRNGKey(0), reverie_task.model_config), "val_seen")
    print({name: {k: round(m[k], 2) for k in ("sr", "spl", "rgs", "rgspl", "nav_error", "lengths")}
           for name, m in (("untrained", untrained), ("trained", trained))})
    assert trained["sr"] > untrained["sr"] or trained["rgs"] > untrained["rgs"], (trained, untrained)


@pytest.mark.slow
def test_real_data_config_wires_on_the_sample_layout(world, tmp_path):
    """`duet_imagine_reverie` (the paper's REVERIE setup) on the sample world, which has the public layout:
    setup only (loss, data, params, validation); a REVERIE DUET checkpoint in the original layout is made
    from random weights."""
    import dataclasses

    from imaginejax.checkpoints_convert.duet import export_duet_checkpoint
    from imaginejax.checkpoint import tree_to_numpy
    from imaginejax.models import duet
    from imaginejax.train.duet_task import tiny_model_config

    cfg = tiny_model_config(world.feat_dim, obj_feat_size=world.feat_dim)
    params = duet.init_duet(jax.random.PRNGKey(1), cfg)
    ckpt = tmp_path / "best_val_unseen"
    export_duet_checkpoint(ckpt, {k: v for k, v in tree_to_numpy(params).items() if not k.startswith("imagination_")},
                           dataclasses.replace(cfg, use_imagination=False))
    exp = get_experiment("duet_imagine_reverie", [
        f"settings.data_dir={world.root}", f"settings.view_features={world.view_features_path}",
        f"settings.object_features={world.object_features_path}", f"settings.imagination_dir={world.root / 'features'}",
        "settings.imagination_pattern=reverie_imaginations_{split}.hdf5", f"settings.bbox_file={world.bbox_path}",
        f"settings.init_checkpoint={ckpt}", "settings.num_heads=4", "settings.splits=('train', 'val_seen')",
        "settings.versions={'train': 'v2'}", "settings.eval_split=val_seen", "best_split=val_seen"])
    assert exp.settings.detach_text is False and exp.settings.max_objects == 20 and exp.train.iters == 100_000
    setup = wiring.setup(exp)
    assert setup.model_meta["task"] == "reverie" and setup.device_inputs.objects.feats.shape[1] == 20
    batch = setup.data.batch(0, 1)  # iterations count from 1
    assert batch.obj_id is not None and batch.imagine_masks[:, 0].all() and batch.imagine_feats.shape[1] == 1
    # the og head comes from the checkpoint (converted back exactly)
    np.testing.assert_array_equal(np.asarray(setup.init_params["object_head"]["dense"]["kernel"]),
                                  np.asarray(params["object_head"]["dense"]["kernel"]))
