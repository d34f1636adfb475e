"""HAMT model properties: jit / vmap, padding invariance, dropout, what is detached, input checks."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imaginejax.checkpoints_convert.hamt import import_hamt_checkpoint
from imaginejax.errors import ConfigError, DataError
from imaginejax.models import hamt

from cheap_compile import CHEAP_COMPILE

VISUAL_INPUTS = ("txt_embeds", "txt_masks", "hist_embeds", "hist_lens", "ob_img_feats", "ob_ang_feats",
                 "ob_nav_types", "ob_masks", "imagine_embeds", "imagine_masks")


@pytest.fixture(scope="module")
def model(reference_dir):
    params, critic, config = import_hamt_checkpoint(reference_dir / "hamt_tiny" / "state_dict.pt")
    return params, critic, config


@pytest.fixture(scope="module")
def arrays(reference_dir):
    with np.load(reference_dir / "hamt_tiny" / "inputs_outputs.npz") as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def navigate_jit():
    return jax.jit(hamt.navigate, static_argnames=("config", "return_hooks"))


def _visual(arrays, call):
    return [arrays[f"{call}/in/{k}"] for k in VISUAL_INPUTS]


def _finite_close(a, b, atol):
    a, b = np.asarray(a), np.asarray(b)
    assert np.array_equal(np.isneginf(a), np.isneginf(b))
    f = np.isfinite(b)
    assert np.max(np.abs(a[f] - b[f])) <= atol


def test_jit_and_vmap(model, arrays, navigate_jit):
    params, _, config = model
    calls = ["tf/04_visual", "argmax/04_visual"]  # same shapes (T=1, O=38), different inputs
    # (eager parity: test_hamt_fixture.test_unpadded_visual_step_equals_padded)
    jitted = [navigate_jit(params, *_visual(arrays, c), config=config)["act_logits"] for c in calls]
    for j, c in zip(jitted, calls):
        _finite_close(j, arrays[f"{c}/out/act_logits"], 1e-4)
    stacked = [np.stack(x) for x in zip(*(_visual(arrays, c) for c in calls))]
    batched = jax.jit(jax.vmap(lambda *xs: hamt.navigate(params, *xs, config=config)["act_logits"]))(*stacked)
    for i, c in enumerate(calls):
        _finite_close(batched[i], arrays[f"{c}/out/act_logits"], 1e-4)


def test_padding_invariance(model, arrays, navigate_jit):
    """Extra masked history tokens and masked nav-type-0 observations change nothing."""
    params, _, config = model
    x = dict(zip(VISUAL_INPUTS, _visual(arrays, "tf/06_visual")))
    ref = navigate_jit(params, *x.values(), config=config)
    pad = dict(x)
    pad["hist_embeds"] = np.concatenate([x["hist_embeds"], np.random.default_rng(0).normal(size=(3, 3, 64)).astype(np.float32)], 1)
    for k in ("ob_img_feats", "ob_ang_feats", "ob_nav_types", "ob_masks"):
        pad[k] = np.pad(x[k], [(0, 0), (0, 5)] + [(0, 0)] * (x[k].ndim - 2))
    out = navigate_jit(params, *pad.values(), config=config)
    o = x["ob_img_feats"].shape[1]
    _finite_close(out["act_logits"][:, :o], ref["act_logits"], 1e-5)
    assert np.all(np.isneginf(np.asarray(out["act_logits"][:, o:])))
    np.testing.assert_allclose(out["states"], ref["states"], atol=1e-5)
    np.testing.assert_allclose(out["hist_embeds"][:, :2], ref["hist_embeds"], atol=1e-5)


def test_dropout_only_with_rng(model, arrays, navigate_jit):
    params, _, config = model
    x = _visual(arrays, "tf/04_visual")
    a = navigate_jit(params, *x, config=config)["act_logits"]
    b = navigate_jit(params, *x, config=config)["act_logits"]
    assert np.array_equal(np.asarray(a), np.asarray(b))
    key = jax.random.PRNGKey(3)
    c = navigate_jit(params, *x, config=config, rng=key)["act_logits"]
    d = navigate_jit(params, *x, config=config, rng=key)["act_logits"]
    assert np.array_equal(np.asarray(c), np.asarray(d))
    finite = np.isfinite(np.asarray(a))
    assert np.max(np.abs(np.asarray(c)[finite] - np.asarray(a)[finite])) > 1e-3
    assert np.array_equal(np.isneginf(np.asarray(c)), np.isneginf(np.asarray(a)))  # -inf pattern kept


@pytest.mark.slow   # a gradient compile of the HAMT model (~15 s)
def test_what_is_trained(model, arrays):
    """Text and history paths are detached; the ob tokens train the shared token-type table."""
    params, critic, config = model
    lang = [arrays[f"tf/00_language/in/{k}"] for k in ("txt_ids", "txt_masks")]
    h = [arrays[f"tf/05_history/in/{k}"] for k in
         ("hist_img_feats", "hist_ang_feats", "hist_pano_img_feats", "hist_pano_ang_feats")]
    x = dict(zip(VISUAL_INPUTS, _visual(arrays, "tf/06_visual")))

    def loss(p):
        txt = hamt.encode_language(p, *lang, config=config)
        cls = jnp.broadcast_to(hamt.history_cls(p, config=config), (3, 64))
        step = hamt.embed_history_step(p, *h, 0, config=config)
        out = hamt.navigate(p, txt, x["txt_masks"], jnp.stack([cls, step], 1), x["hist_lens"],
                            x["ob_img_feats"], x["ob_ang_feats"], x["ob_nav_types"], x["ob_masks"],
                            x["imagine_embeds"], x["imagine_masks"], config=config)
        logits = jnp.where(jnp.isfinite(out["act_logits"]), out["act_logits"], 0.0)
        return jnp.sum(logits) + jnp.sum(hamt.critic(critic, out["states"], config=config))

    # run once, and zero or not is all it checks: tests/cheap_compile.py's cheap build
    g = jax.jit(jax.grad(loss), compiler_options=CHEAP_COMPILE)(params)
    norm = lambda t: float(sum(jnp.sum(jnp.abs(v)) for v in jax.tree_util.tree_leaves(t)))
    assert norm(g["text_encoder"]) == 0.0
    assert norm(g["history_embeddings"]) == 0.0
    assert norm(g["text_embeddings"]["word"]) == 0.0
    assert float(jnp.sum(jnp.abs(g["text_embeddings"]["token_type"]["embedding"][1]))) > 0.0
    for name in ("observation_embeddings", "cross_modal_encoder", "action_head"):
        assert norm(g[name]) > 0.0, name


def test_noun_phrase_counts_guard():
    masks = np.array([[1, 1, 1, 1, 1, 1], [1, 1, 1, 1, 0, 0]], bool)
    segs = [[[1, 3], [4, 8]], [[1, 3]]]
    flags = [["True", "True"], ["True"]]
    nps = [[[[1, 2], [2, 3]], [[5, 7], [6, 6], [7, 8]]], [[[1, 1]]]]
    counts = hamt.hamt_noun_phrase_token_counts(nps, segs, flags, masks, 2)
    assert counts.shape == (2, 2, 6)
    assert counts[0, 0].tolist() == [0, 1, 2, 1, 0, 0]           # duplicates counted
    assert counts[0, 1].tolist() == [0, 0, 0, 0, 0, 1]           # [5,7] clipped to 5; [6,6], [7,8] skipped
    assert counts[1, 0].tolist() == [0, 1, 0, 0, 0, 0] and not counts[1, 1].any()
    with pytest.raises(DataError, match="not .*inside its sub-instruction"):
        hamt.hamt_noun_phrase_token_counts([[[[0, 2]], []], [[]]], segs, flags, masks, 2)
    with pytest.raises(DataError, match="padded text tokens"):
        hamt.hamt_noun_phrase_token_counts([[[], []], [[[4, 4]]]], [[[1, 3], [4, 8]], [[1, 4]]], flags, masks, 2)
    with pytest.raises(DataError, match="item 1"):
        hamt.hamt_noun_phrase_token_counts(nps, segs, [["True", "True"], ["True", "False"]], masks, 2)
    with pytest.raises(DataError, match="imagine_mask is False"):
        hamt.hamt_noun_phrase_token_counts(nps, segs, flags, masks, 2, imagine_masks=np.array([[1, 0], [1, 0]], bool))
    with pytest.raises(DataError, match="'yes'"):
        hamt.hamt_noun_phrase_token_counts(nps, segs, [["True", "yes"], ["True"]], masks, 2)


def test_history_step_outside_position_table(model, arrays):
    params, _, config = model
    h = [arrays[f"tf/05_history/in/{k}"] for k in
         ("hist_img_feats", "hist_ang_feats", "hist_pano_img_feats", "hist_pano_ang_feats")]
    with pytest.raises(DataError, match="max_action_steps 50"):
        hamt.embed_history_step(params, *h, 50, config=config)


def test_base_model_refuses_imagination_calls(model, arrays):
    params, _, config = model
    base = dataclasses.replace(config, imagine=False)
    with pytest.raises(ConfigError):
        hamt.embed_imagination(params, arrays["tf/01_imagine/in/imagine_pano_img_feats"], config=base)


def test_config_validation():
    with pytest.raises(ConfigError, match="act_pred_token"):
        hamt.HAMTConfig(act_pred_token="cls")
    with pytest.raises(ConfigError, match="concat_imagine_with"):
        hamt.HAMTConfig(concat_imagine_with="history")
    with pytest.raises(ConfigError, match="aux_loss_type"):
        hamt.HAMTConfig(aux_loss_type="contrastive-InfoNCE")
    with pytest.raises(ConfigError, match="multiple"):
        hamt.HAMTConfig(num_attention_heads=7)


def test_imagination_encoder_ablation():
    """Non-bypass encoder: masked imagination slots do not change the valid ones; I < max_imagination_len."""
    config = hamt.HAMTConfig(hidden_size=16, num_attention_heads=2, intermediate_size=24, vocab_size=10,
                             image_feat_size=16, num_l_layers=0, num_x_layers=1, num_h_pano_layers=1,
                             max_action_steps=5, imagine=True, bypass_imag_encoder=False, max_imagination_len=4,
                             imagine_feat_size=16, mlp_hidden_size=8)
    params = hamt.init_hamt(jax.random.PRNGKey(0), config)
    feats = np.random.default_rng(0).normal(size=(2, 3, 16)).astype(np.float32)
    masks = np.array([[True, False, True], [True, True, False]])
    out = np.asarray(hamt.embed_imagination(params, feats, masks, config=config))
    changed = feats.copy()
    changed[0, 1] += 5.0
    changed[1, 2] -= 3.0
    out2 = np.asarray(hamt.embed_imagination(params, changed, masks, config=config))
    np.testing.assert_allclose(out2[masks], out[masks], atol=1e-5)
    assert np.abs(out2[~masks] - out[~masks]).max() > 1e-2
    with pytest.raises(DataError, match="< 4"):
        hamt.embed_imagination(params, np.zeros((1, 4, 16), np.float32), np.ones((1, 4), bool), config=config)


@pytest.mark.slow   # eager, op by op (~8 s on 2 busy cores)
def test_cross_modal_layer_attention_and_the_text_probe(model, arrays):
    """cross_modal_layer with return_attention (eager, op by op): the same streams bit for bit, both
    directions' probabilities (summing to 1, exactly 0 on masked tokens); and the analysis' text probe
    (imaginejax.analysis.attention) is what it says for HAMT: an observation token equal to imagination k
    puts on the words, in layer 0, the probe's distribution (visn_to_lang restricted to the text and
    renormalised)."""
    from imaginejax.analysis.attention import imagination_text_attention, probe_layers
    from imaginejax.models import layers

    params, _, config = model
    x = dict(zip(VISUAL_INPUTS, (jnp.asarray(a) for a in _visual(arrays, "tf/06_visual"))))
    txt, tm, imag, im = x["txt_embeds"], x["txt_masks"].astype(bool), x["imagine_embeds"], x["imagine_masks"].astype(bool)
    L = txt.shape[1]
    lang = jnp.concatenate([txt, imag], 1)
    lang_mask = jnp.concatenate([tm, im], 1)
    visn = imag                                           # observation tokens equal to the imaginations
    visn_mask = jnp.ones(imag.shape[:2], bool).at[:, -1].set(False)
    args = (params["cross_modal_encoder"][0], lang, layers.extended_attention_mask(lang_mask),
            visn, layers.extended_attention_mask(visn_mask))
    plain = hamt.cross_modal_layer(*args, config=config)
    lang_out, visn_out, att = hamt.cross_modal_layer(*args, config=config, return_attention=True)
    np.testing.assert_array_equal(np.asarray(lang_out), np.asarray(plain[0]))
    np.testing.assert_array_equal(np.asarray(visn_out), np.asarray(plain[1]))
    v2l, l2v = np.asarray(att["visn_to_lang"]), np.asarray(att["lang_to_visn"])
    b, heads, lv, ll = v2l.shape
    assert (lv, ll) == (imag.shape[1], lang.shape[1]) and l2v.shape == (b, heads, ll, lv)
    np.testing.assert_allclose(v2l.sum(-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(l2v.sum(-1), 1.0, atol=1e-5)
    assert np.all(v2l[..., ~np.asarray(lang_mask)[:, None, None, :].repeat(heads, 1).repeat(lv, 2)] == 0.0)
    assert np.all(l2v[..., -1] == 0.0)                    # the masked visual token
    probe = np.asarray(imagination_text_attention(probe_layers(params, "hamt")["cross_modal"], txt, tm, imag,
                                                  config))[0]              # (B, heads, K, L)
    real = v2l[..., :L] / v2l[..., :L].sum(-1, keepdims=True)
    np.testing.assert_allclose(probe, real, rtol=1e-4, atol=1e-6)
