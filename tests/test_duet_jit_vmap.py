"""Every DUET-Imagine function jits and vmaps: fixed shapes + masks, no Python control flow on values."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imaginejax.models import duet, imagination
from cheap_compile import SMALL_JIT
from numpy_params import duet_params

CFG = duet.DuetConfig.tiny(num_l_layers=1, num_x_layers=1, obj_feat_size=32)
# The whole-model programs (compared with the eager reference, which runs op by op) are compiled with
# tests/cheap_compile.py's SMALL_JIT: what is checked is that the functions trace, jit and vmap to the
# eager results.
B, L, K, V, N = 2, 7, 3, 9, 5


@pytest.fixture(scope="module")
def params():
    # init_duet's shapes and inits drawn with numpy: jax.random would compile one program per tensor
    # shape, and what is checked here holds for any weights
    return duet_params(CFG, 0)


def inputs(seed):
    r = np.random.default_rng(seed)
    txt_masks = np.arange(L)[None] < np.array([[L], [4]])[:, 0, None]
    gmap_masks = np.arange(N)[None] < np.array([N, 3])[:, None]
    visited = np.zeros((B, N), bool)
    visited[:, 1] = True
    cand = -np.ones((B, 1 + V), np.int64)
    cand[:, 1], cand[:, 2] = 2, 1  # slot 2 sees a visited node: the backtracking term
    vp_nav = np.zeros((B, 1 + V), bool)
    vp_nav[:, :3] = True
    return dict(
        txt_ids=r.integers(103, CFG.vocab_size, (B, L)), txt_masks=txt_masks,
        imagine_feats=r.standard_normal((B, K, CFG.hidden_size), np.float32),
        imagine_masks=np.array([[True, False, True], [False, False, False]]),
        counts=imagination.noun_phrase_token_counts([[[[1, 2]], [], [[3, 3], [3, 4]]], [[], [], []]],
                                                    [["True", "False", "True"], ["False"] * 3], L, K),
        view_img_fts=r.standard_normal((B, V, CFG.image_feat_size), np.float32),
        obj_img_fts=r.standard_normal((B, 2, CFG.obj_feat_size), np.float32),
        loc_fts=r.standard_normal((B, V, 7), np.float32), nav_types=r.integers(0, 2, (B, V)),
        view_lens=np.array([V - 2, 5]), obj_lens=np.array([2, 1]),
        gmap_img_embeds=r.standard_normal((B, N, CFG.hidden_size), np.float32),
        gmap_step_ids=r.integers(0, 4, (B, N)), gmap_pos_fts=r.standard_normal((B, N, 7), np.float32),
        gmap_masks=gmap_masks, gmap_pair_dists=np.abs(r.standard_normal((B, N, N), np.float32)),
        gmap_visited_masks=visited, vp_pos_fts=r.standard_normal((B, 1 + V, 14), np.float32),
        vp_masks=np.ones((B, 1 + V), bool), vp_nav_masks=vp_nav, vp_cand_gmap_idx=cand,
        vp_obj_masks=np.arange(1 + V)[None].repeat(B, 0) > V - 2,
    )


def episode(params, x):
    txt = duet.encode_language(params, x["txt_ids"], x["txt_masks"], CFG)
    imag = imagination.embed_imaginations(params, x["imagine_feats"])
    aligned, loss = imagination.align_imaginations(params, txt, imag, x["imagine_masks"], x["counts"])
    pano, pano_masks = duet.encode_panorama(params, x["view_img_fts"], x["loc_fts"], x["nav_types"],
                                            x["view_lens"], CFG)
    ctx = duet.episode_context(txt, x["txt_masks"], aligned, x["imagine_masks"])
    vp_img = jnp.concatenate([jnp.zeros_like(pano[:, :1]), pano], axis=1)
    nav = duet.navigate(params, ctx, **{k: x[k] for k in (
        "gmap_img_embeds", "gmap_step_ids", "gmap_pos_fts", "gmap_masks", "gmap_pair_dists",
        "gmap_visited_masks", "vp_pos_fts", "vp_masks", "vp_nav_masks", "vp_cand_gmap_idx", "vp_obj_masks")},
        vp_img_embeds=vp_img, config=CFG)
    obj_pano, obj_masks = duet.encode_panorama(
        params, x["view_img_fts"], jnp.concatenate([x["loc_fts"], x["loc_fts"][:, :2]], 1),
        jnp.concatenate([x["nav_types"], jnp.full((B, 2), 2)], 1), x["view_lens"], CFG,
        obj_img_fts=x["obj_img_fts"], obj_lens=x["obj_lens"])
    return dict(txt=txt, aligned=aligned, loss=loss, pano=pano, obj_pano=obj_pano, obj_masks=obj_masks, **nav)


@pytest.fixture(scope="module")
def eager(params):
    return jax.tree_util.tree_map(np.asarray, episode(params, inputs(0)))


def test_jit_equals_eager(params, eager):
    jitted = jax.jit(episode, **SMALL_JIT)(params, inputs(0))
    for k, v in eager.items():
        np.testing.assert_allclose(np.asarray(jitted[k]), v, atol=1e-5, rtol=0, err_msg=k)
        assert np.array_equal(np.isneginf(np.asarray(jitted[k])), np.isneginf(v)), k


@pytest.mark.slow   # two more vmapped compiles (~20 s)
def test_vmap_over_batches_and_over_params(params, eager):
    stacked = jax.tree_util.tree_map(lambda a, b: np.stack([a, b]), inputs(0), inputs(1))
    over_inputs = jax.jit(jax.vmap(episode, in_axes=(None, 0)), **SMALL_JIT)(params, stacked)
    for k, v in eager.items():
        np.testing.assert_allclose(np.asarray(over_inputs[k][0]), v, atol=1e-5, rtol=0, err_msg=k)
    # vmap over a leading params axis (seed sweeps): the same params twice give the same outputs twice
    two = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), params)
    over_params = jax.jit(jax.vmap(episode, in_axes=(0, None)), **SMALL_JIT)(two, inputs(0))
    np.testing.assert_allclose(np.asarray(over_params["fused_logits"][1]), eager["fused_logits"], atol=1e-5, rtol=0)


def test_masks_and_fusion_semantics(eager):
    x = inputs(0)
    fused, glob, local = eager["fused_logits"], eager["global_logits"], eager["local_logits"]
    assert np.isneginf(glob[:, 1]).all() and np.isneginf(fused[:, 1]).all()       # visited node
    assert np.isneginf(glob[1, 3:]).all()                                          # pads of item 1
    np.testing.assert_allclose(fused[:, 0], glob[:, 0] + local[:, 0], rtol=1e-6)   # stop
    np.testing.assert_allclose(fused[:, 2], glob[:, 2] + local[:, 1], rtol=1e-6)   # candidate node
    # a non-candidate unvisited node gets the backtracking sum over visited candidates (slot 2 -> node 1)
    np.testing.assert_allclose(fused[0, 3], glob[0, 3] + local[0, 2], rtol=1e-6)
    assert np.isneginf(local[:, 3:]).all()
    assert np.isneginf(eager["obj_logits"][:, : V - 1]).all()
    assert eager["obj_masks"].sum(1).tolist() == [V, 6]
    # the imagination with no noun phrase (item 0, k=1 False flag) stays feature + type embedding
    assert x["counts"][1].sum() == 0


def test_dropout_is_active_only_with_rng(params):
    x = inputs(0)
    a = duet.encode_language(params, x["txt_ids"], x["txt_masks"], CFG)
    b = duet.encode_language(params, x["txt_ids"], x["txt_masks"], CFG, rng=jax.random.PRNGKey(1))
    c = duet.encode_language(params, x["txt_ids"], x["txt_masks"], CFG, rng=jax.random.PRNGKey(1))
    assert not np.allclose(a, b) and np.array_equal(b, c)


def test_alignment_losses_and_gradients(params):
    x = inputs(0)
    txt = duet.encode_language(params, x["txt_ids"], x["txt_masks"], CFG)
    imag = imagination.embed_imaginations(params, x["imagine_feats"])

    def loss(p, kind, detach):
        t = duet.encode_language(p, x["txt_ids"], x["txt_masks"], CFG)
        return imagination.align_imaginations(p, t, imag, x["imagine_masks"], x["counts"],
                                              loss_type=kind, detach_text=detach)[1]

    cos = float(loss(params, "cosine", True))
    # by hand: two projected imaginations (item 0, k = 0 and 2)
    proj = imagination.imagination_mlp(params["imagination_mlp"], imag)
    anchors = imagination.noun_phrase_anchors(txt, x["counts"])
    terms = [1 - float(jnp.dot(proj[0, k], anchors[0, k]) / jnp.linalg.norm(proj[0, k]) / jnp.linalg.norm(anchors[0, k]))
             for k in (0, 2)]
    assert cos == pytest.approx(np.mean(terms), abs=1e-6)
    # InfoNCE with no other item carrying imaginations: only the positive -> loss 0
    assert float(loss(params, "infonce", True)) == pytest.approx(0.0, abs=1e-6)
    g = jax.grad(lambda p: loss(p, "cosine", True))(params)
    assert float(jnp.abs(g["imagination_mlp"]["fc1"]["kernel"]).sum()) > 0
    assert float(jnp.abs(g["text_embeddings"]["word"]["embedding"]).sum()) == 0  # text detached (R2R)
    g = jax.grad(lambda p: loss(p, "cosine", False))(params)
    assert float(jnp.abs(g["text_embeddings"]["word"]["embedding"]).sum()) > 0   # not detached (REVERIE)


def test_batch_without_any_imagination(params):
    """K = 0 (every item's flags all 'False'): the context is the text alone, as the original."""
    x = inputs(0)
    txt = duet.encode_language(params, x["txt_ids"], x["txt_masks"], CFG)
    empty = jnp.zeros((B, 0, CFG.hidden_size))
    aligned, loss = imagination.align_imaginations(params, txt, imagination.embed_imaginations(params, empty),
                                                   jnp.zeros((B, 0), bool), jnp.zeros((B, 0, L), jnp.int32))
    assert aligned.shape == (B, 0, CFG.hidden_size) and float(loss) == 0.0
    ctx = duet.episode_context(txt, x["txt_masks"], aligned, jnp.zeros((B, 0), bool))
    ref = duet.episode_context(txt, x["txt_masks"])
    np.testing.assert_array_equal(np.asarray(ctx.tokens), np.asarray(ref.tokens))


def test_cached_context_keys_values_give_the_same_step(params, eager):
    """The per-episode K/V cache of the text + imagination context changes nothing but the cost."""
    x = inputs(0)

    def step(p, cached):
        txt = duet.encode_language(p, x["txt_ids"], x["txt_masks"], CFG)
        imag = imagination.embed_imaginations(p, x["imagine_feats"])
        aligned, _ = imagination.align_imaginations(p, txt, imag, x["imagine_masks"], x["counts"])
        ctx = duet.episode_context(txt, x["txt_masks"], aligned, x["imagine_masks"])
        if cached:
            ctx = duet.cache_context_kv(p, ctx, CFG)
        pano, _ = duet.encode_panorama(p, x["view_img_fts"], x["loc_fts"], x["nav_types"], x["view_lens"], CFG)
        vp_img = jnp.concatenate([jnp.zeros_like(pano[:, :1]), pano], axis=1)
        return duet.navigate(p, ctx, **{k: x[k] for k in (
            "gmap_img_embeds", "gmap_step_ids", "gmap_pos_fts", "gmap_masks", "gmap_pair_dists",
            "gmap_visited_masks", "vp_pos_fts", "vp_masks", "vp_nav_masks", "vp_cand_gmap_idx", "vp_obj_masks")},
            vp_img_embeds=vp_img, config=CFG)

    cached = jax.jit(step, static_argnums=1, **SMALL_JIT)(params, True)
    for k in ("gmap_embeds", "vp_embeds", "fused_logits", "obj_logits"):
        np.testing.assert_allclose(np.asarray(cached[k]), eager[k], atol=1e-5, rtol=0, err_msg=k)


@pytest.mark.slow   # eager encoders (~20 s alone); the fast tier is at its limit
def test_padded_context_gives_the_same_step(params):
    """continuous.pad_context (one prediction pool for a split's text buckets): extra zero keys / values
    under the -10000 mask change no output beyond float rounding, and no -inf pattern (eager, both)."""
    from imaginejax.agents.continuous import pad_context
    from imaginejax.errors import ConfigError

    x = inputs(1)
    txt = duet.encode_language(params, x["txt_ids"], x["txt_masks"], CFG)
    imag = imagination.embed_imaginations(params, x["imagine_feats"])
    aligned, _ = imagination.align_imaginations(params, txt, imag, x["imagine_masks"], x["counts"])
    ctx = duet.cache_context_kv(params, duet.episode_context(txt, x["txt_masks"], aligned, x["imagine_masks"]), CFG)
    padded = pad_context(ctx, L + K + 6)
    assert padded.tokens.shape[1] == L + K + 6 and padded.additive_mask.shape[-1] == L + K + 6
    assert pad_context(ctx, L + K) is ctx
    with pytest.raises(ConfigError, match="does not fit"):
        pad_context(ctx, L + K - 1)
    pano, _ = duet.encode_panorama(params, x["view_img_fts"], x["loc_fts"], x["nav_types"], x["view_lens"], CFG)
    vp_img = jnp.concatenate([jnp.zeros_like(pano[:, :1]), pano], axis=1)
    nav_inputs = {k: x[k] for k in ("gmap_img_embeds", "gmap_step_ids", "gmap_pos_fts", "gmap_masks", "gmap_pair_dists",
                                    "gmap_visited_masks", "vp_pos_fts", "vp_masks", "vp_nav_masks", "vp_cand_gmap_idx",
                                    "vp_obj_masks")}
    want = duet.navigate(params, ctx, **nav_inputs, vp_img_embeds=vp_img, config=CFG)
    got = duet.navigate(params, padded, **nav_inputs, vp_img_embeds=vp_img, config=CFG)
    for k in ("gmap_embeds", "vp_embeds", "fused_logits", "obj_logits"):
        a, b = np.asarray(got[k]), np.asarray(want[k])
        np.testing.assert_array_equal(np.isneginf(a), np.isneginf(b), err_msg=k)
        fin = np.isfinite(b)
        np.testing.assert_allclose(a[fin], b[fin], atol=1e-5, rtol=0, err_msg=k)


def test_lad_late_fusion_adds_masked_node_logits():
    cfg = duet.DuetConfig.tiny(num_l_layers=1, num_x_layers=1, lad_fusion=True)
    p = duet_params(cfg, 2)
    x = inputs(0)
    txt = duet.encode_language(p, x["txt_ids"], x["txt_masks"], cfg)
    imag = imagination.embed_imaginations(p, x["imagine_feats"])
    ctx = duet.episode_context(txt, x["txt_masks"], imag, x["imagine_masks"])
    pano, _ = duet.encode_panorama(p, x["view_img_fts"], x["loc_fts"], x["nav_types"], x["view_lens"], cfg)
    kw = {k: x[k] for k in ("gmap_img_embeds", "gmap_step_ids", "gmap_pos_fts", "gmap_masks", "gmap_pair_dists",
                            "gmap_visited_masks", "vp_pos_fts", "vp_masks", "vp_nav_masks", "vp_cand_gmap_idx")}
    vp_img = jnp.concatenate([jnp.zeros_like(pano[:, :1]), pano], axis=1)
    out = duet.navigate(p, ctx, **kw, vp_img_embeds=vp_img, imagine_embeds=imag, config=cfg)
    plain = duet.navigate(p, ctx, **kw, vp_img_embeds=vp_img, config=dataclasses_replace(cfg, lad_fusion=False))
    lad = duet.lad_logits(p, out["gmap_embeds"], imag, cfg)
    ok = x["gmap_masks"] & ~x["gmap_visited_masks"]
    np.testing.assert_allclose(np.asarray(out["fused_logits"])[ok], np.asarray(plain["fused_logits"] + lad)[ok], rtol=1e-5)
    assert np.array_equal(np.isneginf(np.asarray(out["fused_logits"])), np.isneginf(np.asarray(plain["fused_logits"])))
    with pytest.raises(ValueError, match="imagine_embeds"):
        duet.navigate(p, ctx, **kw, vp_img_embeds=vp_img, config=cfg)


def dataclasses_replace(cfg, **kw):
    import dataclasses
    return dataclasses.replace(cfg, **kw)


def test_dropout_masks_rate_independence_and_vmap():
    """layers.dropout's keyed counter hash: kept fraction = 1 - rate, inverted scaling, masks of
    different keys independent, no correlation between neighbours, same key = same mask, vmappable."""
    from imaginejax.models import layers

    x = jnp.ones((64, 4096))
    drop = jax.jit(layers.dropout, static_argnums=1)
    k1, k2 = jax.random.split(jax.random.PRNGKey(7))
    for rate in (0.1, 0.4, 0.5):
        y = np.asarray(drop(x, rate, k1))
        kept = y > 0
        # 262,144 Bernoulli draws: 5 standard deviations of the kept fraction
        assert abs(kept.mean() - (1 - rate)) < 5 * np.sqrt(rate * (1 - rate) / kept.size), rate
        np.testing.assert_allclose(y[kept], 1.0 / (1 - rate), rtol=1e-6)
    a = np.asarray(drop(x, 0.5, k1)) > 0
    b = np.asarray(drop(x, 0.5, k2)) > 0
    assert abs((a == b).mean() - 0.5) < 0.005                      # two keys: independent masks
    assert abs(np.corrcoef(a.ravel()[:-1], a.ravel()[1:])[0, 1]) < 0.01
    assert abs(np.corrcoef(a[:, :-1].ravel(), a[:, 1:].ravel())[0, 1]) < 0.01
    np.testing.assert_array_equal(np.asarray(drop(x, 0.5, k1)) > 0, a)
    batched = jax.vmap(lambda k: layers.dropout(x[:2], 0.5, k))(jnp.stack([k1, k2]))
    np.testing.assert_array_equal(np.asarray(batched[0]) > 0, a[:2])
    np.testing.assert_array_equal(np.asarray(batched[1]) > 0, b[:2])
    assert abs(np.corrcoef(a[:-1].ravel(), a[1:].ravel())[0, 1]) < 0.01   # vertical neighbours
    # an element's bits depend on its coordinates, not the shape: a prefix crop of the last two axes
    # keeps them (the cropped GraphMap encoder draws the full-width masks); the leading axes' slabs differ
    key = jax.random.PRNGKey(3)
    full, crop = layers.keyed_bits(key, (3, 45, 768)), layers.keyed_bits(key, (3, 16, 700))
    np.testing.assert_array_equal(np.asarray(full)[:, :16, :700], np.asarray(crop))
    att = np.asarray(layers.keyed_bits(key, (2, 3, 45, 45)))
    np.testing.assert_array_equal(att[..., :16, :16], np.asarray(layers.keyed_bits(key, (2, 3, 16, 16))))
    slabs = np.asarray(full) < 2**31
    assert abs((slabs[0] == slabs[1]).mean() - 0.5) < 0.01 and abs((slabs[1] == slabs[2]).mean() - 0.5) < 0.01
    assert not (att[0, 0] == att[1, 2]).any() and not (att[0, 1] == att[0, 2]).any()
    with pytest.raises(ValueError, match="65536"):
        layers.keyed_bits(key, (2, 70000))
    # typed keys work the same way; a rate of 1 is refused (torch allows it, it zeroes everything)
    assert np.asarray(layers.dropout(x, 0.5, jax.random.key(3)) > 0).mean() == pytest.approx(0.5, abs=0.01)
    with pytest.raises(ValueError, match="dropout rate"):
        layers.dropout(x, 1.0, k1)


def test_dense_custom_backward_equals_autodiff():
    """layers.dense's backward (output cotangent behind an optimization barrier) gives autodiff's
    gradients of x @ W + b, for batched inputs, under vmap and under jit."""
    from imaginejax.models import layers

    k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(2), 4)
    p = {"kernel": jax.random.normal(k1, (6, 5)), "bias": jax.random.normal(k2, (5,))}
    x = jax.random.normal(k3, (3, 4, 6))
    t = jax.random.normal(k4, (3, 4, 5))

    def loss(dense_fn, p, x):
        return jnp.sum(jnp.tanh(dense_fn(p, x)) * t)

    def plain(p, x):
        return jnp.matmul(x, p["kernel"]) + p["bias"]

    want = jax.grad(loss, argnums=(1, 2))(plain, p, x)
    got = jax.jit(jax.grad(loss, argnums=(1, 2)), static_argnums=0)(layers.dense, p, x)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    # the gradient with respect to the parameters alone: x gets no cotangent (a symbolic zero)
    only_p = jax.jit(jax.grad(lambda p: loss(layers.dense, p, x)))(p)
    for a, b in zip(jax.tree.leaves(only_p), jax.tree.leaves(want[0])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    per_item = jax.vmap(jax.grad(lambda x, tt: jnp.sum(jnp.tanh(layers.dense(p, x)) * tt)))(x, t)
    np.testing.assert_allclose(np.asarray(per_item), np.asarray(want[1]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(layers.dense(p, x)), np.asarray(plain(p, x)), rtol=1e-6, atol=1e-6)
