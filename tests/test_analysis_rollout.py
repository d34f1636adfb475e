"""The attention-pivot analysis of a checkpoint's own argmax rollout (imaginejax/analysis/rollout.py and
`imaginejax analyze attention --checkpoint`).

* duet_tiny: the rollout with ``attention=True`` (predict's argmax program with the cross-attention as an
  extra output) decodes to the recorded argmax trajectories, and its statistics equal the recorded path's
  (the fixture's recorded navigation inputs through the model's encoders: tests/test_analysis_attention.py)
  at 1e-4, the referents, their steps and tokens exactly.
* the sample world: the command on the bundled base DUET lifted to DUET-Imagine (the imagination parts at
  the finetuning's N(0, 0.02) start) and on a one-layer random HAMT-Imagine, against what the test
  derives alone (the chance masses from the noun-phrase file, the referents from FG-R2R, the summary from
  the rows), the figures opened.

Each rollout compiles its own program (slow); the errors below compile nothing.
"""
import dataclasses
import json

import jax
import numpy as np
import pytest

from fixture_worlds import duet_tiny_task
from imaginejax import cli, parallel
from imaginejax.agents import duet_agent as DA
from imaginejax.analysis import attention as A
from imaginejax.analysis import recorded as R
from imaginejax.analysis import rollout as AR
from imaginejax.data.sample_world import load_sample_world
from pivot_checks import ROW_KEYS, assert_not_blank, figure_px as _px, summary_from_rows

FIXTURE_SPLIT = "fixture"
SPLIT = "val_unseen"
TOL = 1e-4


# ------------------------------------------------------------------------------------------ duet_tiny


@pytest.fixture(scope="module")
def tiny(data_dir):
    pytest.importorskip("torch")
    from imaginejax.train.agent_checkpoint import load_agent

    agent = load_agent(data_dir / "reference" / "duet_tiny" / "state_dict.pt")
    task, w = duet_tiny_task(data_dir, agent, FIXTURE_SPLIT)
    run = R.load_recorded_run(data_dir / "reference" / "duet_tiny", "argmax")
    recorded = A.analyze_pivots(R.attention_run(agent.params, agent.config, run), agent.params, agent.config)
    spans = dict(zip(run.instr_ids, run.sub_instr_segs))   # the fixture's sub-instruction spans
    return dict(agent=agent, task=task, w=w, run=run, recorded=recorded, spans=spans)


def _by_item(pv):
    return {iid: i for i, iid in enumerate(pv.instr_ids)}


def _assert_same_pivots(got, want):
    """Statistics of the same episodes (any batch order and padding): text relation on the valid tokens,
    referents exactly, each reading's shares by token label at 1e-4."""
    gi, wi = _by_item(got), _by_item(want)
    assert sorted(gi) == sorted(wi)
    n_compared = 0
    for iid, w in wi.items():
        g = gi[iid]
        wm = want.imagine_masks[w]
        kk = len(wm)
        np.testing.assert_array_equal(got.imagine_masks[g, :kk], wm)
        assert not got.imagine_masks[g, kk:].any()
        valid = want.txt_masks[w]
        n = int(valid.sum())
        assert got.txt_masks[g, :n].all() and not got.txt_masks[g, n:].any() and valid[:n].all()
        np.testing.assert_array_equal(got.txt_ids[g, :n], want.txt_ids[w, :n])
        np.testing.assert_array_equal(got.span_masks[g, :kk, :n], want.span_masks[w, :, :n])
        np.testing.assert_allclose(got.chance[g, :kk][wm], want.chance[w][wm], atol=1e-7)
        for scale in A.SCALES["duet"]:
            np.testing.assert_allclose(got.text_probs[scale][:, g, :, :kk][..., wm, :n],
                                       want.text_probs[scale][:, w][..., wm, :n], atol=TOL)
            for key in ("mass", "lift"):
                np.testing.assert_allclose(getattr(got, key)[scale][:, g, :, :kk][..., wm],
                                           getattr(want, key)[scale][:, w][..., wm], atol=TOL)
        np.testing.assert_array_equal(got.referent_step[g, :kk], want.referent_step[w])
        assert got.referents[g][:kk] == want.referents[w]
        for name, wv in want.visual.items():
            gv = got.visual[name]
            for k in np.flatnonzero(want.referent_step[w] >= 0):
                wl = [lab for lab, ok in zip(wv.labels[w][k], wv.valid[w, k]) if ok]
                gl = [lab for lab, ok in zip(gv.labels[g][k], gv.valid[g, k]) if ok]
                assert gl == wl, (iid, k, name)
                np.testing.assert_allclose(gv.share[:, g, :, k][..., gv.valid[g, k]],
                                           wv.share[:, w, :, k][..., wv.valid[w, k]], atol=TOL)
                assert gv.labels[g][k][gv.referent[g, k]] == wv.labels[w][k][wv.referent[w, k]]
                n_compared += 1
    return n_compared


@pytest.mark.slow   # compiles the fixture's argmax rollout with the attention outputs (~20-30 s)
def test_rollout_with_attention_gives_the_recorded_trajectories_and_statistics(tiny):
    task, params = tiny["task"], tiny["agent"].params
    eps, feats, _, rollout, where = task.argmax_pass(FIXTURE_SPLIT, "normal", attention=True)
    # one batch of the fixture's 3 episodes, placed as predict_episodes places it on one device (so that
    # analyze_split below finds the compiled program)
    batch, meta = task.make_batch(eps, feats, FIXTURE_SPLIT, dataclasses.replace(task.buckets, batch_size=3))
    mesh = parallel.data_mesh(1)
    out = parallel.to_host(rollout(parallel.replicate(params, mesh), parallel.shard_batch(batch, mesh),
                                   parallel.replicate(task.eval_env or task.env, mesh)))
    assert set(out.attention) == set(DA.ATTENTION_FIELDS)
    # the extra outputs do not change the rollout: the recorded argmax trajectories
    recorded = tiny["w"]["r2r"]["runs"]["argmax"]["trajectories"]
    assert [r["trajectory"] for r in DA.predictions(out, task.world, meta)] == [r["path"] for r in recorded]
    fine, coarse = out.attention["viewpoint"], out.attention["graph_map"]
    T, B = out.active.shape
    assert fine.shape[:3] == coarse.shape[:3] == (T, tiny["agent"].config.num_x_layers, B)
    on = out.active[:, None, :, None, None] & out.attention["vp_masks"][:, None, :, None, :]
    np.testing.assert_allclose(np.where(on, fine.sum(-1), 1.0), 1.0, atol=1e-5)
    # the statistics equal the recorded path's
    run = AR.duet_attention_run(out, meta, {e.instr_id: e for e in eps}, tiny["spans"], task.world, where=where)
    got = A.analyze_pivots(run, params, tiny["agent"].config)
    assert _assert_same_pivots(got, tiny["recorded"]) >= 2 * 2          # 2 referents seen, 2 readings
    # the whole split through analyze_split (predict_episodes: the same program, from the jit cache)
    (whole,) = AR.analyze_split(task, "duet", params, FIXTURE_SPLIT, sub_instr_spans=tiny["spans"], mesh=mesh,
                                per_device_batch=3)
    _assert_same_pivots(whole, tiny["recorded"])
    assert A.pivot_tables(whole, k=2) == A.pivot_tables(got, k=2)


# ------------------------------------------------------------------------------------------ sample world


@pytest.fixture(scope="module")
def world():
    return load_sample_world()


def _stores(world):
    return ["--view-features", str(world.view_features_path), "--imaginations", str(world.imagination_path(SPLIT)),
            "--noun-phrases", str(world.noun_phrases_path(SPLIT))]


@pytest.fixture(scope="module")
def duet_imagine_ckpt(tmp_path_factory):
    """The bundled base DUET with the VLN-Imagine parts at the finetuning's start (N(0, 0.02), numpy)."""
    from imaginejax.checkpoints_convert.duet import export_duet_checkpoint, import_duet_checkpoint
    from imaginejax.train.demo import bundled_base_checkpoint

    base, _, base_cfg = import_duet_checkpoint(bundled_base_checkpoint(), num_heads=4)
    cfg = dataclasses.replace(base_cfg, use_imagination=True, imagination_feat_size=base_cfg.hidden_size)
    rng = np.random.default_rng(0)
    h, m = cfg.hidden_size, cfg.imagination_mlp_hidden
    params = dict(base)
    params["imagination_type_embedding"] = {"embedding": rng.normal(0, 0.02, (1, h)).astype(np.float32)}
    params["imagination_mlp"] = {name: {"kernel": rng.normal(0, 0.02, shape).astype(np.float32)}
                                 for name, shape in (("fc1", (h, m)), ("fc2", (m, m)), ("fc3", (m, h)))}
    path = tmp_path_factory.mktemp("duet_imagine") / "best_val_unseen"
    export_duet_checkpoint(path, params, cfg)
    return path


@pytest.fixture(scope="module")
def hamt_imagine_ckpt(tmp_path_factory, world):
    """A one-layer random HAMT-Imagine in the original layout (as tests/test_predict.py makes them)."""
    from imaginejax.checkpoints_convert.hamt import export_hamt_checkpoint
    from imaginejax.agents import hamt_agent as H
    from imaginejax.train import hamt_task as HT

    cfg = HT.tiny_hamt_config(world.feat_dim, num_l_layers=1, num_x_layers=1)
    rng = np.random.default_rng(5)

    def init(path, leaf):   # numpy, at init_params' shapes: LayerNorms 1 / 0, biases 0, the rest N(0, 0.02)
        name = path[-1].key
        if name in ("scale", "bias"):
            return np.full(leaf.shape, 1.0 if name == "scale" else 0.0, np.float32)
        return rng.normal(0, 0.02, leaf.shape).astype(np.float32)
    shapes = jax.eval_shape(lambda: HT.init_params(jax.random.PRNGKey(5), cfg))
    vln_bert, critic = H.split_agent_params(jax.tree_util.tree_map_with_path(init, shapes))
    path = tmp_path_factory.mktemp("hamt_imagine") / "best_val_unseen"
    export_hamt_checkpoint(vln_bert, critic, cfg, path)
    return path


def _analyze(ckpt, world, out, *extra):
    return cli.main(["analyze", "attention", "--checkpoint", str(ckpt), "--num-heads", "4", "--data-dir",
                     str(world.root), "--split", SPLIT, *_stores(world), "--devices", "1", "--out", str(out), *extra])


def _check_against_the_data(world, got, model, readings, k=3):
    """What the test derives from the data files alone: each row's chance mass (its sub-instruction's
    tokens over the instruction's), its referent (FG-R2R chunk_view), the summary (from the rows)."""
    from imaginejax.data.segmentation import load_sub_instruction_spans
    from imaginejax.data.r2r import load_r2r_split

    eps = {e.instr_id: e for e in load_r2r_split(world.root, SPLIT, imagine_flags=True, tokenize=True)}
    spans = load_sub_instruction_spans(world.noun_phrases_path(SPLIT))
    rows, summary = got["rows"], got["summary"]
    assert got["model"] == model and summary["model"] == model and set(summary["visual"]) == set(readings)
    assert sorted(got["instr_ids"]) == sorted(eps)
    n_imag = sum(sum(e.imagine_flags) for e in eps.values())
    assert summary["imaginations"] == n_imag and rows
    per_head = len(rows) // n_imag
    assert per_head * n_imag == len(rows)
    seen = 0
    for r in rows:
        e, j = eps[r["instr_id"]], r["imagination"]
        assert e.imagine_flags[j]
        s, t = spans[r["instr_id"]][j]
        assert r["sub_instruction_tokens"] == list(range(s, t + 1))
        np.testing.assert_allclose(r["chance"], (t - s + 1) / len(e.instr_encoding), rtol=1e-6)
        np.testing.assert_allclose(r["lift"], r["mass"] / r["chance"], rtol=1e-4)
        assert 0.0 <= r["mass"] <= 1.0 + 1e-6
        assert r["referent"] == e.path[e.chunk_view[j][1] - 1]
        probs = [x["prob"] for x in r["top_tokens"]]
        assert probs == sorted(probs, reverse=True) and len(probs) == k
        assert all(x["id"] == e.instr_encoding[x["index"]] for x in r["top_tokens"])
        if r["referent_step"] < 0:
            assert not any(ROW_KEYS[name][1] in r for name in readings)
            continue
        seen += r["layer"] == 0 and r["head"] == 0
        for name in readings:
            ref_key, top_key = ROW_KEYS[name]
            shares = [x["share"] for x in r[top_key]]
            assert shares == sorted(shares, reverse=True) and 0.0 < sum(shares) <= 1.0 + 1e-5
            for x in r[top_key]:
                if x["index"] == r[ref_key]:
                    assert x["label"] == r["referent"]
    assert summary["with_referent_seen"] == seen > 0
    ref = summary_from_rows(rows, k)
    np.testing.assert_allclose(summary["text"][got["scale"]]["lift"], ref["lift"], atol=1e-5)
    for name in readings:
        if summary["visual"][name]["top_k_hits"] is not None:
            np.testing.assert_allclose(summary["visual"][name]["top_k_hits"], ref[name], atol=1e-6)  # rounded to 6


@pytest.mark.slow   # compiles the sample world's DUET argmax rollout with the attention outputs (~30 s)
def test_the_command_on_the_bundled_base_duet_with_imaginations(duet_imagine_ckpt, world, tmp_path):
    out = tmp_path / "duet"
    assert _analyze(duet_imagine_ckpt, world, out) == 0
    got = json.loads((out / f"pivots_{SPLIT}.json").read_text())
    assert got["family"] == "duet_imagine" and got["split"] == SPLIT and got["imaginations_mode"] == "normal"
    _check_against_the_data(world, got, "duet", ("viewpoint", "graph_map"))
    for name in ("relation1", "relation2"):
        assert_not_blank(out / f"{name}_{SPLIT}.png", _px(2))


@pytest.mark.slow   # compiles the sample world's HAMT argmax rollout with the attention outputs (~30 s)
def test_the_command_on_a_hamt_imagine_checkpoint(hamt_imagine_ckpt, world, tmp_path):
    out = tmp_path / "hamt"
    assert _analyze(hamt_imagine_ckpt, world, out, "--top-k", "2") == 0
    got = json.loads((out / f"pivots_{SPLIT}.json").read_text())
    assert got["family"] == "hamt_imagine" and got["scale"] == "cross_modal"
    _check_against_the_data(world, got, "hamt", ("observation", "imagination_query"), k=2)
    for r in got["rows"]:
        if r["referent_step"] >= 0:    # the observation slots: candidates, [stop], the other views
            labels = [x["label"] for x in r["top_views"] + r["top_attended_views"]]
            assert all(lab == "[stop]" or lab.startswith("view ") or len(lab) == 32 for lab in labels)
    assert_not_blank(out / f"relation1_{SPLIT}.png", _px(1))
    assert_not_blank(out / f"relation2_{SPLIT}.png", _px(2))


# ------------------------------------------------------------------------------------------ errors (no compile)


def test_a_checkpoint_without_imaginations_is_one_error_line(world, tmp_path, capsys):
    from imaginejax.train.demo import bundled_base_checkpoint

    out = tmp_path / "x"
    cases = [
        (["--checkpoint", str(bundled_base_checkpoint()), "--num-heads", "4", "--data-dir", str(world.root),
          "--split", SPLIT, "--view-features", str(world.view_features_path)], "nothing to analyse"),
        (["--checkpoint", str(bundled_base_checkpoint()), "--split", SPLIT], "--data-dir"),
        (["--recording", str(tmp_path)], "--run"),
        (["--checkpoint", str(tmp_path / "missing.pt"), "--data-dir", str(world.root), "--split", SPLIT], "missing.pt"),
    ]
    for argv, says in cases:
        capsys.readouterr()
        assert cli.main(["analyze", "attention", *argv, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and len(err.splitlines()) == 1 and says in err, err
        assert not any(out.glob("*.json")) and not any(out.glob("*.png"))
