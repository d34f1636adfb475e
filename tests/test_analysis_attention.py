"""The attention-pivot analysis (imaginejax.analysis): hand-built models whose attention is known, a numpy
re-derivation, the models' own attention outputs (``return_attention``: the same outputs, the PyTorch
recording's encoders at 1e-4), the recorded duet_tiny runs' statistics and the command on a recording.

The checkpoint path (a rollout with ``attention=True``) is in tests/test_analysis_rollout.py."""
import json

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from imaginejax import cli
from imaginejax.analysis import attention as A
from imaginejax.analysis import recorded as R
from imaginejax.models import duet
from pivot_checks import assert_not_blank, figure_px as _px, summary_from_rows

HIDDEN, HEADS = 8, 2
D_HEAD = HIDDEN // HEADS


def _tiny_config(**kw):
    base = dict(hidden_size=HIDDEN, num_attention_heads=HEADS, intermediate_size=16, num_l_layers=1,
                num_pano_layers=1, num_x_layers=1, vocab_size=50, image_feat_size=8,
                imagination_feat_size=HIDDEN, imagination_mlp_hidden=8, max_action_steps=10)
    base.update(kw)
    return duet.DuetConfig(**base)


def _identity_attention(scale: float):
    """query = scale * identity, key = identity, no biases: score(q, k) = scale * <x_q, x_k> / sqrt(d)."""
    eye = jnp.eye(HIDDEN, dtype=jnp.float32)
    z = jnp.zeros((HIDDEN,), jnp.float32)
    return {
        "query": {"kernel": scale * eye, "bias": z},
        "key": {"kernel": eye, "bias": z},
        "value": {"kernel": eye, "bias": z},
        "output": {"kernel": eye, "bias": z},
        "output_norm": _layer_norm(HIDDEN),
    }


def _layer_norm(d):
    return {"scale": jnp.ones((d,), jnp.float32), "bias": jnp.zeros((d,), jnp.float32)}


def _np_dense(rng, d_in, d_out):
    return {"kernel": jnp.asarray(rng.normal(0, 0.3, (d_in, d_out)).astype(np.float32)),
            "bias": jnp.asarray(rng.normal(0, 0.1, d_out).astype(np.float32))}


def _np_layer(seed, config):
    """A random cross-modal layer built with numpy (no per-op compilation of jax.random initialisers)."""
    rng = np.random.default_rng(seed)
    h, i = config.hidden_size, config.intermediate_size

    def att():
        return {"query": _np_dense(rng, h, h), "key": _np_dense(rng, h, h), "value": _np_dense(rng, h, h),
                "output": _np_dense(rng, h, h), "output_norm": _layer_norm(h)}

    return {"cross_attention": att(), "self_attention": att(),
            "ffn": {"intermediate": _np_dense(rng, h, i), "output": _np_dense(rng, i, h),
                    "output_norm": _layer_norm(h)}}


def _known_layer(seed, config, scale=20.0):
    p = _np_layer(seed, config)
    p["cross_attention"] = _identity_attention(scale)
    return p


VP_POS = 14   # 2 * angle_feat_size + 6


def _viewpoint_params(layer_list, hidden=HIDDEN):
    """A fine-scale encoder whose position term is exactly 0 (zero kernel and bias; LayerNorm(0) = its
    bias = 0), so the viewpoint tokens enter the x-layers as given."""
    return {"local_encoder": {"vp_pos_linear": {"kernel": jnp.zeros((VP_POS, hidden)), "bias": jnp.zeros((hidden,))},
                              "vp_pos_norm": _layer_norm(hidden), "layers": list(layer_list)}}


def _e(i):
    v = np.zeros(HIDDEN, np.float32)
    v[i] = 1.0
    return v


# ----------------------------------------------------------------------------- hand-built rankings


def test_imagination_text_ranking_by_hand():
    """Imagination k's vector lies on token t's direction in head 0 and on another token's in head 1:
    the top token of each head is the constructed one, and the sub-instruction mass follows."""
    config = _tiny_config()
    layer = _known_layer(0, config)
    # 6 text tokens (the last padded): token t = e_t for t < HIDDEN; head 0 = dims 0..3, head 1 = dims 4..7.
    txt = np.stack([_e(0), _e(1), _e(2), _e(4), _e(5), _e(6)])[None]          # (1, 6, 8)
    txt_masks = np.array([[True, True, True, True, True, False]])
    # imagination 0: head 0 -> token 1, head 1 -> token 4 ; imagination 1: head 0 -> token 2, head 1 -> token 3
    imag = np.stack([_e(1) + _e(5), _e(2) + _e(4)])[None]                      # (1, 2, 8)
    probs = np.asarray(A.imagination_text_attention([layer], jnp.asarray(txt), jnp.asarray(txt_masks),
                                                    jnp.asarray(imag), config))
    assert probs.shape == (1, 1, HEADS, 2, 6)
    np.testing.assert_allclose(probs.sum(-1), 1.0, atol=1e-6)
    assert np.all(probs[..., 5] < 1e-6)                                         # padded token
    values, idx, ok = A.top_k(probs, 2, valid=txt_masks[:, None, None, :])
    assert ok.all()
    assert idx[0, 0, 0, 0, 0] == 1 and idx[0, 0, 1, 0, 0] == 4                  # imagination 0
    assert idx[0, 0, 0, 1, 0] == 2 and idx[0, 0, 1, 1, 0] == 3                  # imagination 1
    # score 20 * 1 / sqrt(4) = 10 on the constructed token, 0 on the other 4 valid tokens
    expected_top = np.exp(10.0) / (np.exp(10.0) + 4.0)
    np.testing.assert_allclose(values[..., 0], expected_top, rtol=1e-5)

    # sub-instruction 0 = tokens [1, 2], sub-instruction 1 = tokens [3, 4]
    spans = A.sub_instruction_token_masks([[[1, 2], [3, 4]]], 6, 2)
    res = {k: np.asarray(v) for k, v in A.sub_instruction_attention(jnp.asarray(probs), spans, txt_masks).items()}
    np.testing.assert_allclose(res["chance"], [[2 / 5, 2 / 5]])
    # head 0: imagination 0 looks at token 1 (inside its span), head 1 at token 4 (outside);
    # imagination 1: head 0 token 2 (outside), head 1 token 3 (inside).
    np.testing.assert_allclose(res["mass"][0, 0, 0], [expected_top + (1 - expected_top) / 4,
                                                       2 * (1 - expected_top) / 4], rtol=1e-5)
    assert res["lift"][0, 0, 0, 0] > 2.0 and res["lift"][0, 0, 0, 1] < 0.1
    assert res["lift"][0, 0, 1, 0] < 0.1 and res["lift"][0, 0, 1, 1] > 2.0
    np.testing.assert_allclose(res["lift"], res["mass"] / res["chance"][None, :, None], rtol=1e-6)


def test_imagination_view_ranking_by_hand():
    """View v is built to point at imagination k: the views ranked for imagination k put v first; padded
    views get nothing; the layer-0 cross-attention equals a numpy softmax."""
    config = _tiny_config()
    layer = _known_layer(1, config)
    n_txt = 3
    txt = np.stack([_e(0), _e(4), _e(0) + _e(4)])[None] * 0.0 + 0.01           # near-zero text keys
    imag = np.stack([_e(1) + _e(6), _e(2) + _e(7)])[None]
    ctx = duet.episode_context(jnp.asarray(txt), jnp.ones((1, n_txt), bool), jnp.asarray(imag),
                               jnp.ones((1, 2), bool))
    # 5 visual tokens: [stop]-like zero, view 1 -> imagination 1, view 2 -> imagination 0 (strong),
    # view 3 -> imagination 0 (weak), view 4 padded but pointing at imagination 0 strongly
    visn = np.stack([np.zeros(HIDDEN, np.float32), _e(2) + _e(7), _e(1) + _e(6), 0.3 * (_e(1) + _e(6)),
                     2 * (_e(1) + _e(6))])[None]
    visn_masks = np.array([[True, True, True, True, False]])
    _, att = duet.encode_viewpoint(_viewpoint_params([layer]), ctx, jnp.asarray(visn),
                                   jnp.zeros((1, 5, VP_POS), jnp.float32), jnp.asarray(visn_masks), config,
                                   return_attention=True)
    # numpy: per head, softmax over context of 20 <v, c> / 2
    tokens = np.asarray(ctx.tokens)[0]
    for h in range(HEADS):
        sl = slice(h * D_HEAD, (h + 1) * D_HEAD)
        s = 20.0 * visn[0][:, sl] @ tokens[:, sl].T / np.sqrt(D_HEAD)
        p = np.exp(s - s.max(-1, keepdims=True))
        p /= p.sum(-1, keepdims=True)
        np.testing.assert_allclose(np.asarray(att["cross"])[0, 0, h], p, rtol=1e-5, atol=1e-7)
    rel = {k: np.asarray(v) for k, v in A.imagination_view_attention(att["cross"], n_txt, visn_masks).items()}
    assert rel["received"].shape == (1, 1, HEADS, 2, 5)
    assert np.all(rel["received"][..., 4] == 0.0)                               # padded view
    np.testing.assert_allclose(rel["share"].sum(-1), 1.0, atol=1e-6)
    _, idx, _ = A.top_k(rel["share"], 3, valid=visn_masks[:, None, None, :])
    for h in range(HEADS):
        assert list(idx[0, 0, h, 0]) == [2, 3, 0]      # imagination 0: strong view, weak view, [stop]
        assert idx[0, 0, h, 1, 0] == 1                  # imagination 1: view 1


def test_imagination_text_attention_matches_numpy_with_random_weights():
    config = _tiny_config(num_x_layers=2)
    lp = [_np_layer(2, config), _np_layer(3, config)]      # random kernels and non-zero biases
    rng = np.random.default_rng(0)
    txt = rng.normal(size=(2, 7, HIDDEN)).astype(np.float32)
    masks = np.array([[1] * 7, [1] * 4 + [0] * 3], bool)
    imag = rng.normal(size=(2, 3, HIDDEN)).astype(np.float32)
    got = np.asarray(A.imagination_text_attention(lp, jnp.asarray(txt), jnp.asarray(masks), jnp.asarray(imag), config))
    for n, p in enumerate(lp):
        ca = {k: {kk: np.asarray(vv, np.float64) for kk, vv in ca_.items()}
              for k, ca_ in p["cross_attention"].items() if k in ("query", "key")}
        q = imag @ ca["query"]["kernel"] + ca["query"]["bias"]
        k = txt @ ca["key"]["kernel"] + ca["key"]["bias"]
        for h in range(HEADS):
            sl = slice(h * D_HEAD, (h + 1) * D_HEAD)
            s = np.einsum("bkd,btd->bkt", q[..., sl], k[..., sl]) / np.sqrt(D_HEAD)
            s = s + (1.0 - masks[:, None, :]) * -10000.0
            e = np.exp(s - s.max(-1, keepdims=True))
            np.testing.assert_allclose(got[n, :, h], e / e.sum(-1, keepdims=True), rtol=2e-4, atol=1e-6)


# ----------------------------------------------------------------------------- helpers


def test_top_k_ties_invalid_and_errors():
    s = np.array([[0.1, 0.5, 0.5, 0.9]])
    v, i, ok = A.top_k(s, 3, valid=np.array([[True, True, True, False]]))
    assert i.tolist() == [[1, 2, 0]] and ok.all()
    np.testing.assert_allclose(v, [[0.5, 0.5, 0.1]])
    v, i, ok = A.top_k(s, 4, valid=np.array([[True, False, False, False]]))
    assert ok.tolist() == [[True, False, False, False]] and i[0, 0] == 0
    with pytest.raises(ValueError, match="larger"):
        A.top_k(s, 5)


def test_spans_referents_and_visibility():
    m = A.sub_instruction_token_masks([[[1, 2], [3, 3]], [[1, 1]]], 5, 3)
    assert m.shape == (2, 3, 5)
    assert m[0, 0].tolist() == [False, True, True, False, False] and m[0, 1].tolist() == [False] * 3 + [True, False]
    assert not m[0, 2].any() and not m[1, 1:].any()
    with pytest.raises(ValueError, match=r"sub_instr_segs\[0\]\[0\]"):
        A.sub_instruction_token_masks([[[1, 9]]], 5, 1)
    path = ["a", "b", "c", "d"]
    assert A.referent_viewpoints(path, [[1, 2], [2, 4]]) == ["b", "d"]
    with pytest.raises(ValueError, match="chunk_view"):
        A.referent_viewpoints(path, [[1, 5]])
    assert A.even_chunk_view(4, 3) == [[1, 2], [2, 3], [3, 4]]
    assert A.even_chunk_view(1, 2) == [[1, 1], [1, 1]]
    assert A.first_visible_step("c", [["a", "b"], ["c"], ["c", "d"]]) == 1
    assert A.first_visible_step("z", [["a"]]) == -1


# ----------------------------------------------------------------------------- the models' own attention


@pytest.fixture(scope="module")
def duet_tiny(reference_dir):
    pytest.importorskip("torch")
    from imaginejax.train.agent_checkpoint import load_agent

    d = reference_dir / "duet_tiny"
    agent = load_agent(d / "state_dict.pt")          # 4 heads: the config.json beside it
    assert agent.config.num_attention_heads == 4
    return agent.params, agent.config, R.load_recorded_run(d, "argmax")


def _ctx(run):
    return duet.episode_context(jnp.asarray(run.txt_embeds), jnp.asarray(run.txt_masks),
                                jnp.asarray(run.imagine_embeds), jnp.asarray(run.imagine_masks))


def test_return_attention_is_the_forward_plus_its_probabilities(duet_tiny):
    """encode_viewpoint / encode_graph_map with return_attention: the same outputs bit for bit (eager, op by
    op), the recorded PyTorch outputs at 1e-4, probabilities summing to 1, exact zeros on masked
    imaginations; and the default trace is the flagged one minus the returned probabilities."""
    params, config, run = duet_tiny
    ctx = _ctx(run)
    step = run.steps[1]     # a step after the first move
    i = {k: jnp.asarray(v) for k, v in step.inputs.items()}
    vp_args = (params, ctx, i["vp_img_embeds"], i["vp_pos_fts"], i["vp_masks"], config)
    gm_args = (params, ctx, i["gmap_img_embeds"], i["gmap_step_ids"], i["gmap_pos_fts"], i["gmap_masks"],
               i["gmap_pair_dists"], config)
    vp, vp_att = duet.encode_viewpoint(*vp_args, return_attention=True)
    gm, gm_att = duet.encode_graph_map(*gm_args, return_attention=True)
    np.testing.assert_array_equal(np.asarray(vp), np.asarray(duet.encode_viewpoint(*vp_args)))
    np.testing.assert_array_equal(np.asarray(gm), np.asarray(duet.encode_graph_map(*gm_args)))
    vm, gmk = step.inputs["vp_masks"], step.inputs["gmap_masks"]
    np.testing.assert_allclose(np.asarray(vp)[vm], step.outputs["vp_embeds"][vm], atol=1e-4)
    np.testing.assert_allclose(np.asarray(gm)[gmk], step.outputs["gmap_embeds"][gmk], atol=1e-4)
    b, lq = vm.shape
    lc, n = ctx.tokens.shape[1], gmk.shape[1]
    heads, n_layers = config.num_attention_heads, config.num_x_layers
    assert vp_att["cross"].shape == (n_layers, b, heads, lq, lc) and vp_att["self"].shape == (n_layers, b, heads, lq, lq)
    assert gm_att["cross"].shape == (n_layers, b, heads, n, lc) and gm_att["self"].shape == (n_layers, b, heads, n, n)
    for att in (vp_att, gm_att):
        for key in ("cross", "self"):
            np.testing.assert_allclose(np.asarray(att[key]).sum(-1), 1.0, atol=1e-5)
        # masked (False-flag) imaginations receive exactly nothing: exp(-10000) underflows to 0
        cross = np.asarray(att["cross"])
        for bi, ki in zip(*np.nonzero(~run.imagine_masks)):
            assert np.all(cross[:, bi, :, :, run.txt_embeds.shape[1] + ki] == 0.0)

    # navigate: both encoders' attention, the recorded decision logits (and their -inf pattern)
    nav = duet.navigate(params, ctx, **i, config=config, return_attention=True)
    np.testing.assert_array_equal(np.asarray(nav["attention"]["viewpoint"]["cross"]), np.asarray(vp_att["cross"]))
    np.testing.assert_array_equal(np.asarray(nav["attention"]["graph_map"]["cross"]), np.asarray(gm_att["cross"]))
    fused = np.asarray(nav["fused_logits"])
    np.testing.assert_array_equal(np.isinf(fused), np.isinf(step.outputs["fused_logits"]))
    np.testing.assert_allclose(fused[np.isfinite(fused)], step.outputs["fused_logits"][np.isfinite(fused)], atol=1e-4)

    def prims(flag):
        jaxpr = jax.make_jaxpr(lambda *a: duet.encode_viewpoint(*a, config, return_attention=flag))(*vp_args[:-1])
        return [e.primitive.name for e in jaxpr.jaxpr.eqns]
    plain, flagged = prims(False), prims(True)
    extra = list(flagged)
    for name in plain:          # the plain trace is the flagged one minus the stacking of the probabilities
        extra.remove(name)
    assert extra and set(extra) <= {"stack", "broadcast_in_dim", "concatenate", "reshape", "expand_dims"}, extra


# ----------------------------------------------------------------------------- a recorded run's pivots


@pytest.fixture(scope="module")
def teacher_pivots(duet_tiny, reference_dir):
    params, config, _ = duet_tiny
    run = R.load_recorded_run(reference_dir / "duet_tiny", "teacher")
    return run, A.analyze_pivots(R.attention_run(params, config, run), params, config)


def test_analyze_pivots_referents_and_view_shares(duet_tiny, teacher_pivots):
    params, config, _ = duet_tiny
    run, pv = teacher_pivots
    im = run.imagine_masks
    assert np.all(pv.referent_step[~im] == -1)
    ctx = _ctx(run)
    n_txt = run.txt_embeds.shape[1]
    found = 0
    vis, nodes = pv.visual["viewpoint"], pv.visual["graph_map"]
    for b, k in zip(*np.nonzero(pv.referent_step >= 0)):
        t = pv.referent_step[b, k]
        path = run.items[b]["path"]
        ref = A.referent_viewpoints(path, A.even_chunk_view(len(path), len(run.flags[b])))[k]
        # the referent is the labelled candidate token at step t and no candidate before t
        assert vis.labels[b][k][vis.referent[b, k]] == ref
        assert run.steps[t].vp_cand_vpids[b][vis.referent[b, k]] == ref
        assert all(ref not in s.vp_cand_vpids[b] for s in run.steps[:t])
        # the stored shares are the fine-scale cross-attention column of imagination k at step t
        # (the encoders' attention of the step, as the run computed it: tested against the forward above)
        att, g = R.step_attention(params, ctx, {n: jnp.asarray(v) for n, v in run.steps[t].inputs.items()}, config)
        col = np.asarray(att)[:, b, :, :, n_txt + k]            # (layers, heads, Lq)
        col = np.where(run.steps[t].inputs["vp_masks"][b], col, 0.0)
        w = col.shape[-1]
        np.testing.assert_allclose(vis.share[:, b, :, k, :w], col / col.sum(-1, keepdims=True), rtol=1e-5)
        # coarse scale: the referent is a GraphMap node at step t, and the node shares are its encoder's column
        assert nodes.labels[b][k][nodes.referent[b, k]] == ref
        gcol = np.asarray(g)[:, b, :, :, n_txt + k]
        gcol = np.where(run.steps[t].inputs["gmap_masks"][b], gcol, 0.0)
        n = gcol.shape[-1]
        np.testing.assert_allclose(nodes.share[:, b, :, k, :n], gcol / gcol.sum(-1, keepdims=True), rtol=1e-5)
        assert not nodes.share[:, b, :, k, n:].any()
        found += 1
    assert found >= 3      # the teacher run sees the referents of several imaginations
    # sub-instruction mass == sum of the probe over the span
    for scale in A.SCALES["duet"]:
        probs = pv.text_probs[scale]
        np.testing.assert_allclose(pv.mass[scale], np.einsum("nbhkl,bkl->nbhk", probs, pv.span_masks & run.txt_masks[:, None]),
                                   rtol=1e-5)


def test_pivot_tables_summary_and_the_command_on_a_recording(teacher_pivots, reference_dir, tmp_path, capsys):
    run, pv = teacher_pivots
    rows = A.pivot_tables(pv, k=2)
    n_valid = int(run.imagine_masks.sum())
    assert len(rows) == n_valid * pv.text_probs["viewpoint"].shape[0] * pv.text_probs["viewpoint"].shape[2]
    for r in rows:
        assert r["instr_id"] == run.instr_ids[r["item"]]
        assert len(r["top_tokens"]) == 2
        probs = [t["prob"] for t in r["top_tokens"]]
        assert probs == sorted(probs, reverse=True)
        assert all(run.txt_masks[r["item"], t["index"]] for t in r["top_tokens"])
        assert all(t["id"] == run.txt_ids[r["item"], t["index"]] for t in r["top_tokens"])
        assert ("top_views" in r) == (r["referent_step"] >= 0) == ("top_nodes" in r)
        if "top_nodes" in r:
            assert len(r["top_nodes"]) == 2 and all(n["label"] for n in r["top_nodes"])
        np.testing.assert_allclose(r["lift"], r["mass"] / r["chance"], rtol=1e-5)
    summary = A.pivot_summary([pv], k=2)
    ref = summary_from_rows(rows, 2)
    np.testing.assert_allclose(summary["text"]["viewpoint"]["lift"], ref["lift"], atol=1e-6)
    np.testing.assert_allclose(summary["visual"]["viewpoint"]["top_k_hits"], ref["viewpoint"], atol=1e-6)
    np.testing.assert_allclose(summary["visual"]["graph_map"]["top_k_hits"], ref["graph_map"], atol=1e-6)
    assert summary["imaginations"] == n_valid and summary["with_referent_seen"] == int((pv.referent_step >= 0).sum())

    out = tmp_path / "pivots"
    argv = ["analyze", "attention", "--recording", str(reference_dir / "duet_tiny"), "--run", "teacher",
            "--top-k", "2", "--out", str(out)]
    assert cli.main(argv) == 0
    got = json.loads((out / "pivots_teacher.json").read_text())
    assert got["run"] == "teacher" and got["rows"] == json.loads(json.dumps(rows))
    assert got["summary"] == json.loads(json.dumps(summary))
    for name in ("relation1", "relation2"):
        assert_not_blank(out / f"{name}_teacher.png", _px(2))
    # the files are there: a second run refuses, one error line; bad runs name themselves
    for extra, says in (([], "--overwrite"), (["--run", "nope", "--overwrite"], "nope"),
                        (["--split", "val_unseen"], "--split")):
        capsys.readouterr()
        assert cli.main(argv + extra) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and len(err.splitlines()) == 1 and says in err, err


def test_probe_equals_real_attention_of_a_view_equal_to_the_imagination(duet_tiny):
    """The documented meaning of the probe: a visual token equal to imagination k, in layer 0, puts on the
    text exactly the probe's distribution (the real cross-attention restricted to the text columns and
    renormalised)."""
    params, config, run = duet_tiny
    txt, tm = jnp.asarray(run.txt_embeds), jnp.asarray(run.txt_masks)
    imag, im = jnp.asarray(run.imagine_embeds), jnp.asarray(run.imagine_masks)
    ctx = duet.episode_context(txt, tm, imag, im)
    n_txt = txt.shape[1]
    for scale, lp in A.probe_layers(params, "duet").items():
        probe = np.asarray(A.imagination_text_attention(lp, txt, tm, imag, config))[0]       # (B, h, K, L)
        visn_masks = jnp.ones(imag.shape[:2], bool)
        _, att = duet.encode_viewpoint(_viewpoint_params(lp[:1], config.hidden_size), ctx, imag,
                                       jnp.zeros(imag.shape[:2] + (VP_POS,)), visn_masks, config, return_attention=True)
        real = np.asarray(att["cross"])[0][..., :n_txt]                                        # (B, h, K, L)
        real = real / real.sum(-1, keepdims=True)
        np.testing.assert_allclose(probe, real, rtol=1e-4, atol=1e-6)
