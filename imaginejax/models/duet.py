"""DUET-Imagine (Chen et al. 2022 + Perincherry et al. 2025) as pure functions.

The original `GlocalTextPathNavCMT.forward(mode, batch)` has one function per mode here:
  'language'                     -> `encode_language`   (imaginejax.models.text_encoder)
  'imagine'                      -> `embed_imaginations` (imaginejax.models.imagination)
  'align_with_contrastive_loss'  -> `align_imaginations` (imaginejax.models.imagination)
  'panorama'                     -> `encode_panorama`
  'navigation'                   -> `navigate` (coarse-scale GraphMap encoder, fine-scale local
                                     encoder, dynamic fusion, action + object heads)

Params (nested dicts, see imaginejax.models.layers for leaf layouts; every tensor is one row of
`param_table(config)`, from which init, the PyTorch name map and the shape checks are derived):
  text_embeddings, text_encoder                      the language BERT
  panorama_embeddings {img_linear, img_norm, loc_linear, loc_norm, nav_type, norm, [obj_linear, obj_norm]}
  panorama_encoder {layers: [{norm1, self_attn{query,key,value,out}, norm2, linear1, linear2}], norm}
  local_encoder  {vp_pos_linear, vp_pos_norm, layers: [cross_modal_layer]}       fine scale
  global_encoder {gmap_pos_linear, gmap_pos_norm, gmap_step, [sprel], layers: [...]}  coarse scale
    cross_modal_layer = {cross_attention, self_attention: attention, ffn}
  global_action_head, local_action_head, fusion_gate, [object_head]   ClsPrediction heads
  imagination_type_embedding, imagination_mlp                         the VLN-Imagine parts
  imagination_encoder    only with bypass_imag_encoder=False (the transformer-encoder ablation)

Ablations of the paper that change the model (DuetConfig):
  bypass_imag_encoder=False   the imagination tokens come from the original's `ImagineEmbeddings`
      (HAMT's transformer encoder, `imagination.encode_imaginations_transformer`: position + type
      embeddings on the raw features, pano_img_linear + LN, a BERT encoder of num_imagination_layers
      over the imaginations with their mask, LN) instead of feature + type embedding. The alignment
      MLP and loss still follow AgentConfig.align_imaginations (independent flags, as in the original).
  concat_imagine_with='visual'  the original DUET only implements 'language' (imaginations join the
      text context of both cross-modal encoders). 'visual' is designed like HAMT's 'visual' ablation:
      the aligned imagination tokens are appended to the VISUAL stream of both the coarse (GraphMap
      nodes) and the fine (viewpoint) cross-modal encoders, with their masks as extra keys of the
      visual self-attention; they are updated by every layer (cross-attention to the text,
      self-attention with the nodes / views, FFN) with the same weights, and split off before the
      heads, so the action heads, the fusion gate and the GraphMap see only node / view tokens. The
      imaginations get no position feature, and the graph's spatial relations (sprels) are 0 on every
      pair involving an imagination (they have no place on the map). The text context is then the text
      alone. Not combined with lad_fusion (LAD reads the imaginations from the text context).
"""
from __future__ import annotations

import dataclasses
import json
from typing import Any

import jax
import jax.numpy as jnp

from imaginejax.errors import ConfigError
from imaginejax.models import imagination, layers, text_encoder
from imaginejax.models import param_table as PT
from imaginejax.models.layers import Params

PANO_LN_EPS = 1e-5  # torch.nn.LayerNorm default inside the DETR-style panorama encoder layers


@dataclasses.dataclass(frozen=True)
class DuetConfig:
    hidden_size: int = 768
    num_attention_heads: int = 12
    intermediate_size: int = 3072
    num_l_layers: int = 9
    num_pano_layers: int = 2
    num_x_layers: int = 4
    vocab_size: int = 30522
    max_position_embeddings: int = 512
    type_vocab_size: int = 2
    image_feat_size: int = 768
    angle_feat_size: int = 4
    obj_feat_size: int = 0          # 0: R2R; > 0: REVERIE (object tokens + object-grounding head)
    max_action_steps: int = 100     # rows of the GraphMap step embedding
    layer_norm_eps: float = 1e-12
    hidden_dropout_prob: float = 0.1
    attention_probs_dropout_prob: float = 0.1
    graph_sprels: bool = True
    fusion: str = "dynamic"         # dynamic | avg | global | local
    # VLN-Imagine
    use_imagination: bool = True
    imagination_feat_size: int = 768   # must equal hidden_size (type embedding is added to it)
    imagination_mlp_hidden: int = 512
    project_all_imaginations: bool = False
    # LAD-style late fusion (branch `aperinch-imagine-reverie-LAD-fusion`): a map-node ->
    # imagination cross-attention head whose logits are added to the fused logits.
    lad_fusion: bool = False
    # The transformer imagination encoder ablation (`--bypass_imag_encoder` off; HAMT_SPEC d).
    bypass_imag_encoder: bool = True
    max_imagination_len: int = 20      # rows of its position table; the original asserts K < this
    num_imagination_layers: int = 2    # BERT layers of its encoder (HAMT: num_h_pano_layers = 2)
    # Where the imagination tokens go: 'language' (paper, the original DUET) | 'visual' (ablation).
    concat_imagine_with: str = "language"
    has_object_head: bool | None = None   # default: obj_feat_size > 0

    def __post_init__(self):
        if self.hidden_size % self.num_attention_heads:
            raise ConfigError(
                f"hidden_size {self.hidden_size} is not divisible by num_attention_heads {self.num_attention_heads}"
            )
        if self.fusion not in ("dynamic", "avg", "global", "local"):
            raise ConfigError(f"fusion must be dynamic | avg | global | local, got {self.fusion!r}")
        if self.concat_imagine_with not in ("language", "visual"):
            raise ConfigError(f"concat_imagine_with must be 'language' | 'visual', got {self.concat_imagine_with!r}")
        if self.lad_fusion and self.concat_imagine_with == "visual":
            raise ConfigError("lad_fusion reads the imaginations from the text context: it needs "
                              "concat_imagine_with='language'")
        if not self.bypass_imag_encoder and (self.max_imagination_len < 1 or self.num_imagination_layers < 0):
            raise ConfigError("the imagination encoder needs max_imagination_len >= 1 and num_imagination_layers >= 0")
        if self.lad_fusion and not self.use_imagination:
            raise ConfigError("lad_fusion needs use_imagination (it attends from map nodes to imaginations)")
        if self.use_imagination and self.imagination_feat_size != self.hidden_size:
            raise ConfigError(
                "imagination_feat_size must equal hidden_size: the official model adds a hidden-size type "
                f"embedding to the raw imagination feature (got {self.imagination_feat_size} vs {self.hidden_size})"
            )

    @property
    def object_head(self) -> bool:
        return self.obj_feat_size > 0 if self.has_object_head is None else self.has_object_head

    @property
    def separate_object_linear(self) -> bool:
        # The original creates obj_linear only when obj_feat_size > 0 and != image_feat_size.
        return self.obj_feat_size > 0 and self.obj_feat_size != self.image_feat_size

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "DuetConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigError(f"unknown DuetConfig field(s): {unknown}")
        return cls(**d)

    @classmethod
    def tiny(cls, **overrides) -> "DuetConfig":
        """The duet_tiny fixture's configuration (H64, 4 heads, 2/1/2 layers, image features 32)."""
        base = dict(
            hidden_size=64, num_attention_heads=4, intermediate_size=128, num_l_layers=2,
            num_pano_layers=1, num_x_layers=2, vocab_size=1000, image_feat_size=32,
            imagination_feat_size=64,
        )
        base.update(overrides)
        return cls(**base)


def _drop(config: DuetConfig) -> dict[str, float]:
    return dict(hidden_dropout=config.hidden_dropout_prob, attn_dropout=config.attention_probs_dropout_prob)


# ----------------------------------------------------------------------------- language


def encode_language(
    params: Params, txt_ids: jax.Array, txt_masks: jax.Array, config: DuetConfig, *, rng=None
) -> jax.Array:
    """'language' mode: (B, L) ids -> (B, L, H)."""
    return text_encoder.encode_text(
        params, txt_ids, txt_masks, num_heads=config.num_attention_heads, rng=rng, **_drop(config)
    )


def embed_imaginations(params: Params, imagine_feats: jax.Array, imagine_masks: jax.Array, config: DuetConfig,
                       *, rng=None) -> jax.Array:
    """'imagine' mode: (B, K, D) features -> (B, K, H) imagination tokens.

    Paper (`BypassImagineEmbeddings`): feature + type embedding, no LN, dropout or mask.
    bypass_imag_encoder=False: the transformer encoder (`ImagineEmbeddings`), masked by imagine_masks.
    """
    if config.bypass_imag_encoder:
        return imagination.embed_imaginations(params, imagine_feats)
    return imagination.encode_imaginations_transformer(
        params, imagine_feats, imagine_masks, num_heads=config.num_attention_heads,
        max_len=config.max_imagination_len, rng=rng, **_drop(config))


# ----------------------------------------------------------------------------- panorama


def _pano_encoder_layer(p: Params, x: jax.Array, key_mask: jax.Array, config: DuetConfig, rng) -> jax.Array:
    """DETR TransformerEncoderLayer, normalize_before=True: x += MHA(LN1 x); x += W2 gelu(W1 LN2 x)."""
    r_attn, r1, r_ffn, r2 = layers.split_rng(rng, 4)
    h = layers.layer_norm(p["norm1"], x, PANO_LN_EPS)
    att = p["self_attn"]
    ctx = layers.multi_head_context(
        att, h, h, key_mask, config.num_attention_heads,
        attn_dropout=config.hidden_dropout_prob, rng=r_attn,
    )
    x = x + layers.dropout(layers.dense(att["out"], ctx), config.hidden_dropout_prob, r1)
    h = layers.layer_norm(p["norm2"], x, PANO_LN_EPS)
    h = layers.dense(p["linear2"], layers.dropout(layers.gelu(layers.dense(p["linear1"], h)), config.hidden_dropout_prob, r_ffn))
    return x + layers.dropout(h, config.hidden_dropout_prob, r2)


def _gather_views_and_objects(view_embeds, view_lens, obj_embeds, obj_lens, width):
    """Per item cat(view[:view_len], obj[:obj_len]) zero-padded to `width` (REVERIE token order)."""
    pos = jnp.arange(width)[None, :]                                   # (1, V)
    vl = view_lens[:, None]
    ol = obj_lens[:, None]
    is_view = pos < vl
    is_obj = (pos >= vl) & (pos < vl + ol)
    vi = jnp.clip(pos, 0, view_embeds.shape[1] - 1)
    oi = jnp.clip(pos - vl, 0, obj_embeds.shape[1] - 1)
    v = jnp.take_along_axis(view_embeds, jnp.broadcast_to(vi, view_lens.shape + (width,))[..., None], axis=1)
    o = jnp.take_along_axis(obj_embeds, jnp.broadcast_to(oi, obj_lens.shape + (width,))[..., None], axis=1)
    return jnp.where(is_view[..., None], v, jnp.where(is_obj[..., None], o, 0.0))


def encode_panorama(
    params: Params,
    view_img_fts: jax.Array,
    loc_fts: jax.Array,
    nav_types: jax.Array,
    view_lens: jax.Array,
    config: DuetConfig,
    *,
    obj_img_fts: jax.Array | None = None,
    obj_lens: jax.Array | None = None,
    rng=None,
) -> tuple[jax.Array, jax.Array]:
    """'panorama' mode: the views (+ objects) at the current viewpoint -> (pano_embeds, pano_masks).

    view_img_fts (B, Vv, D) [candidate views, then other views], loc_fts (B, V, angle+3),
    nav_types (B, V) (0 other view / pad, 1 candidate, 2 object), view_lens (B,);
    REVERIE: obj_img_fts (B, Vo, D_obj), obj_lens (B,). V = loc_fts.shape[1].
    Dropout of the view features (`drop_env`, feat_dropout) is the caller's (the agent's) job.
    """
    p = params["panorama_embeddings"]
    width = loc_fts.shape[1]
    img = layers.layer_norm(p["img_norm"], layers.dense(p["img_linear"], view_img_fts))
    if obj_img_fts is not None:
        if config.separate_object_linear:
            obj = layers.layer_norm(p["obj_norm"], layers.dense(p["obj_linear"], obj_img_fts))
        else:
            obj = layers.layer_norm(p["img_norm"], layers.dense(p["img_linear"], obj_img_fts))
        img = _gather_views_and_objects(img, view_lens, obj, obj_lens, width)
        lens = view_lens + obj_lens
    else:
        # R2R: padded view rows are LN(img_linear(0)) = LN(bias), exactly as the original.
        if img.shape[1] != width:
            raise ValueError(f"view_img_fts has {img.shape[1]} views but loc_fts {width}")
        lens = view_lens
    x = (
        img
        + layers.layer_norm(p["loc_norm"], layers.dense(p["loc_linear"], loc_fts))
        + layers.embed(p["nav_type"], nav_types)
        + params["text_embeddings"]["token_type"]["embedding"][1]   # the text table's row 1, reused
    )
    r_emb, r_enc = layers.split_rng(rng, 2)
    x = layers.dropout(layers.layer_norm(p["norm"], x), config.hidden_dropout_prob, r_emb)
    pano_masks = jnp.arange(width)[None, :] < lens[:, None]
    key_mask = layers.key_padding_mask(pano_masks, x.dtype)
    enc = params["panorama_encoder"]
    for lp, r in zip(enc["layers"], layers.split_rng(r_enc, len(enc["layers"]))):
        x = _pano_encoder_layer(lp, x, key_mask, config, r)
    x = layers.layer_norm(enc["norm"], x, config.layer_norm_eps)
    return x, pano_masks


# ----------------------------------------------------------------------------- cross-modal encoders


@dataclasses.dataclass(frozen=True)
class EpisodeContext:
    """What every navigation step attends to: text + imagination tokens (fixed through an episode).

    `kv` optionally caches, per cross-modal layer of each encoder, the cross-attention keys and
    values of `tokens` (`cache_context_kv`). DUET never updates the text stream, so they are the same
    at every step; the original recomputes them each step.
    """

    tokens: jax.Array      # (B, L + K, H) cat(txt_embeds, aligned imagine_embeds)
    additive_mask: jax.Array  # (B, 1, 1, L + K)
    kv: Any = None         # {'global_encoder': [(k, v), ...], 'local_encoder': [...]} or None
    # concat_imagine_with='visual': the imagination tokens (B, K, H) and masks (B, K) that join the
    # visual streams (tokens / additive_mask are then the text alone); None for 'language'.
    imagine_tokens: Any = None
    imagine_masks: Any = None


jax.tree_util.register_dataclass(
    EpisodeContext, data_fields=["tokens", "additive_mask", "kv", "imagine_tokens", "imagine_masks"], meta_fields=[])


def episode_context(
    txt_embeds: jax.Array,
    txt_masks: jax.Array,
    imagine_embeds: jax.Array | None = None,
    imagine_masks: jax.Array | None = None,
    concat_imagine_with: str = "language",
) -> EpisodeContext:
    """The cross-attention context of BOTH encoders: cat(text, imaginations) (concat_imagine_with='language');
    with 'visual', the text alone, the imaginations kept aside for the visual streams (see the module doc)."""
    if imagine_embeds is not None and concat_imagine_with == "visual":
        return EpisodeContext(txt_embeds, layers.extended_attention_mask(txt_masks, txt_embeds.dtype),
                              imagine_tokens=imagine_embeds, imagine_masks=jnp.asarray(imagine_masks, bool))
    if concat_imagine_with not in ("language", "visual"):
        raise ConfigError(f"concat_imagine_with must be 'language' | 'visual', got {concat_imagine_with!r}")
    if imagine_embeds is not None:
        tokens = jnp.concatenate([txt_embeds, imagine_embeds], axis=1)
        mask = jnp.concatenate([txt_masks, imagine_masks], axis=1)
    else:
        tokens, mask = txt_embeds, txt_masks
    return EpisodeContext(tokens, layers.extended_attention_mask(mask, txt_embeds.dtype))


def cache_context_kv(params: Params, ctx: EpisodeContext, config: DuetConfig) -> EpisodeContext:
    """Compute the context keys / values of all 2 x num_x_layers cross-attentions once per episode."""
    kv = {
        enc: [layers.attention_kv(lp["cross_attention"], ctx.tokens, config.num_attention_heads)
              for lp in params[enc]["layers"]]
        for enc in ("global_encoder", "local_encoder")
    }
    return dataclasses.replace(ctx, kv=kv)


def _cross_modal_layer(p, visn, ctx: EpisodeContext, visn_mask, config: DuetConfig, rng, kv=None,
                       return_attention: bool = False):
    """GraphLXRTXLayer with use_lang2visn_attn=False: only the visual stream is updated.
    With ``return_attention`` (static): (output, cross-attention probs, self-attention probs)."""
    r1, r2, r3 = layers.split_rng(rng, 3)
    h = layers.bert_attention(p["cross_attention"], visn, ctx.tokens, ctx.additive_mask,
                              config.num_attention_heads, rng=r1, kv=kv, return_probs=return_attention,
                              **_drop(config))
    if return_attention:
        h, cross = h
    h = layers.bert_attention(p["self_attention"], h, h, visn_mask,
                              config.num_attention_heads, rng=r2, return_probs=return_attention, **_drop(config))
    if return_attention:
        h, self_ = h
    out = layers.bert_ffn(p["ffn"], h, hidden_dropout=config.hidden_dropout_prob, rng=r3)
    return (out, cross, self_) if return_attention else out


def _cross_modal_encoder(layer_params, visn, ctx, visn_mask, config, rng, kv=None, return_attention=False):
    kv = kv if kv is not None else [None] * len(layer_params)
    cross, self_ = [], []
    for p, r, lkv in zip(layer_params, layers.split_rng(rng, len(layer_params)), kv):
        visn = _cross_modal_layer(p, visn, ctx, visn_mask, config, r, lkv, return_attention)
        if return_attention:
            visn, c, s = visn
            cross.append(c)
            self_.append(s)
    if not return_attention:
        return visn
    return visn, {"cross": jnp.stack(cross), "self": jnp.stack(self_)}


def _encoder_output(out, width: int, return_attention: bool):
    """The visual tokens of an encoder's output (the 'visual' ablation's imaginations split off); its
    attention maps, when asked for, cover every query token (imaginations included)."""
    if return_attention:
        out, attention = out
        return out[:, :width], attention
    return out[:, :width]


def encode_graph_map(
    params: Params, ctx: EpisodeContext, gmap_img_embeds, gmap_step_ids, gmap_pos_fts, gmap_masks,
    gmap_pair_dists, config: DuetConfig, *, rng=None, return_attention: bool = False,
):
    """Coarse scale: every GraphMap node, with graph spatial relations added to self-attention.

    ``return_attention`` (static): (output, attention) where attention holds, per x-layer, the map nodes'
    attention probabilities (before attention dropout): ``cross`` (layers, B, heads, N, L + K) over the
    episode context cat(text, imaginations) and ``self`` (layers, B, heads, N, N), the node self-attention
    that follows. Off, the traced program is the one without it."""
    p = params["global_encoder"]
    x = (
        gmap_img_embeds
        + layers.embed(p["gmap_step"], gmap_step_ids)
        + layers.layer_norm(p["gmap_pos_norm"], layers.dense(p["gmap_pos_linear"], gmap_pos_fts))
    )
    x, masks = _with_visual_imaginations(x, gmap_masks, ctx)
    mask = layers.extended_attention_mask(masks, x.dtype)
    if config.graph_sprels:
        # sprel_linear(d) = w d + b per node pair (also for [stop] and pads, whose distance is 0).
        sprels = layers.dense(p["sprel"], gmap_pair_dists[..., None])[..., 0]
        if ctx.imagine_tokens is not None:
            # 'visual': no spatial relation to or from an imagination token
            k = ctx.imagine_tokens.shape[1]
            sprels = jnp.pad(sprels, ((0, 0), (0, k), (0, k)))
        mask = mask + sprels[:, None]
    kv = None if ctx.kv is None else ctx.kv["global_encoder"]
    out = _cross_modal_encoder(p["layers"], x, ctx, mask, config, rng, kv, return_attention)
    return _encoder_output(out, gmap_img_embeds.shape[1], return_attention)


def encode_viewpoint(params: Params, ctx: EpisodeContext, vp_img_embeds, vp_pos_fts, vp_masks,
                     config: DuetConfig, *, rng=None, return_attention: bool = False):
    """Fine scale: [stop] + the panorama tokens of the current viewpoint.

    ``return_attention`` (static): (output, attention) as :func:`encode_graph_map`'s, the queries being the
    viewpoint tokens ([stop], then the panorama's): ``cross`` (layers, B, heads, 1 + V, L + K), ``self``
    (layers, B, heads, 1 + V, 1 + V)."""
    p = params["local_encoder"]
    x = vp_img_embeds + layers.layer_norm(p["vp_pos_norm"], layers.dense(p["vp_pos_linear"], vp_pos_fts))
    x, masks = _with_visual_imaginations(x, vp_masks, ctx)
    mask = layers.extended_attention_mask(masks, x.dtype)
    kv = None if ctx.kv is None else ctx.kv["local_encoder"]
    out = _cross_modal_encoder(p["layers"], x, ctx, mask, config, rng, kv, return_attention)
    return _encoder_output(out, vp_img_embeds.shape[1], return_attention)


def _with_visual_imaginations(x: jax.Array, masks: jax.Array, ctx: EpisodeContext):
    """concat_imagine_with='visual': append the imagination tokens and masks to a visual stream
    (the callers split them off again after the encoder); identity for 'language'."""
    if ctx.imagine_tokens is None:
        return x, masks
    tokens = ctx.imagine_tokens.astype(x.dtype)
    return (jnp.concatenate([x, tokens], axis=1),
            jnp.concatenate([jnp.asarray(masks, bool), ctx.imagine_masks], axis=1))


# ----------------------------------------------------------------------------- fusion


def fuse_logits(
    global_logits: jax.Array,
    local_logits: jax.Array,
    gmap_masks: jax.Array,
    gmap_visited_masks: jax.Array,
    vp_cand_gmap_idx: jax.Array,
) -> jax.Array:
    """Dynamic fusion of the fine-scale logits into the GraphMap's action space.

    fused = global; fused[0] += local[0] (stop). Each unvisited map node gets + local[slot] when it
    is a candidate of the current viewpoint, otherwise + bw, where bw (a backtracking proxy) is the
    SUM of local logits over candidate slots whose viewpoint is already visited. Visited nodes and
    pads stay -inf. `vp_cand_gmap_idx` (B, 1+V): gmap index of local slot j's candidate, -1 otherwise.
    """
    b, n = global_logits.shape
    slots = jnp.arange(vp_cand_gmap_idx.shape[1])[None, :]
    is_cand = (vp_cand_gmap_idx > 0) & (slots > 0)
    safe_idx = jnp.where(is_cand, vp_cand_gmap_idx, 0)
    cand_visited = is_cand & jnp.take_along_axis(gmap_visited_masks, safe_idx, axis=1)
    local_finite = jnp.where(is_cand, local_logits, 0.0)
    bw = jnp.sum(jnp.where(cand_visited, local_finite, 0.0), axis=1)            # (B,)
    # one-hot (B, 1+V, N): local slot j -> gmap node
    onehot = is_cand[..., None] & (safe_idx[..., None] == jnp.arange(n)[None, None, :])
    node_is_cand = jnp.any(onehot, axis=1)                                        # (B, N)
    node_cand_logit = jnp.einsum("bj,bjn->bn", local_finite, onehot.astype(local_finite.dtype))
    add = jnp.where(node_is_cand, node_cand_logit, bw[:, None])
    node = jnp.arange(n)[None, :]
    unvisited = gmap_masks & ~gmap_visited_masks & (node > 0)
    fused = jnp.where(unvisited, global_logits + add, global_logits)
    stop = global_logits[:, 0] + local_logits[:, 0]
    return fused.at[:, 0].set(stop)


def navigate(
    params: Params,
    ctx: EpisodeContext,
    *,
    gmap_img_embeds, gmap_step_ids, gmap_pos_fts, gmap_masks, gmap_pair_dists, gmap_visited_masks,
    vp_img_embeds, vp_pos_fts, vp_masks, vp_nav_masks, vp_cand_gmap_idx,
    vp_obj_masks=None,
    imagine_embeds=None,
    config: DuetConfig,
    rng=None,
    return_attention: bool = False,
) -> dict[str, Any]:
    """'navigation' mode: one decision step over the GraphMap (coarse) and the viewpoint (fine).

    `imagine_embeds` (the aligned imagination tokens) is only read by the LAD late-fusion ablation.
    `return_attention` (static): the output also holds ``attention`` = {'graph_map': ..., 'viewpoint': ...},
    each encoder's attention maps (:func:`encode_graph_map`, :func:`encode_viewpoint`).
    """
    r_g, r_l = layers.split_rng(rng, 2)
    gmap_embeds = encode_graph_map(params, ctx, gmap_img_embeds, gmap_step_ids, gmap_pos_fts, gmap_masks,
                                   gmap_pair_dists, config, rng=r_g, return_attention=return_attention)
    vp_embeds = encode_viewpoint(params, ctx, vp_img_embeds, vp_pos_fts, vp_masks, config, rng=r_l,
                                 return_attention=return_attention)
    if return_attention:
        (gmap_embeds, g_att), (vp_embeds, v_att) = gmap_embeds, vp_embeds
    out = navigation_heads(params, gmap_embeds, vp_embeds, gmap_masks=gmap_masks,
                           gmap_visited_masks=gmap_visited_masks, vp_nav_masks=vp_nav_masks,
                           vp_cand_gmap_idx=vp_cand_gmap_idx, vp_obj_masks=vp_obj_masks,
                           imagine_embeds=imagine_embeds, config=config)
    if return_attention:
        out["attention"] = {"graph_map": g_att, "viewpoint": v_att}
    return out


def navigation_heads(
    params: Params, gmap_embeds: jax.Array, vp_embeds: jax.Array, *, gmap_masks, gmap_visited_masks,
    vp_nav_masks, vp_cand_gmap_idx, vp_obj_masks=None, imagine_embeds=None, config: DuetConfig,
) -> dict[str, jax.Array]:
    """The rest of :func:`navigate` after the two encoders: fusion gate, action heads, masking,
    dynamic fusion (+ LAD, object head). Rows outside the masks may hold anything (the rollout pads
    cropped encoder outputs with zeros): every one of them ends as -inf."""
    if config.fusion == "dynamic":
        gate_in = jnp.concatenate([gmap_embeds[:, 0], vp_embeds[:, 0]], axis=-1)
        w = jax.nn.sigmoid(layers.classification_head(params["fusion_gate"], gate_in))   # (B, 1)
    else:
        w = jnp.full((gmap_embeds.shape[0], 1), 0.5, gmap_embeds.dtype)
    neg_inf = jnp.array(-jnp.inf, gmap_embeds.dtype)
    # The fusion weight scales the logits BEFORE masking, in the original order: a masked slot is -inf
    # whatever the weight (masking first would make a zero weight 0 * -inf = NaN).
    global_logits = layers.classification_head(params["global_action_head"], gmap_embeds)[..., 0] * w
    global_logits = jnp.where(gmap_visited_masks | ~gmap_masks, neg_inf, global_logits)
    local_logits = layers.classification_head(params["local_action_head"], vp_embeds)[..., 0] * (1.0 - w)
    local_logits = jnp.where(vp_nav_masks, local_logits, neg_inf)
    fused = fuse_logits(global_logits, local_logits, gmap_masks, gmap_visited_masks, vp_cand_gmap_idx)
    if config.lad_fusion:
        if imagine_embeds is None:
            raise ValueError("navigate: lad_fusion needs imagine_embeds (the aligned imagination tokens)")
        lad = lad_logits(params, gmap_embeds, imagine_embeds, config)
        fused = fused + jnp.where(gmap_visited_masks | ~gmap_masks, neg_inf, lad)
    out = {
        "gmap_embeds": gmap_embeds,
        "vp_embeds": vp_embeds,
        "global_logits": global_logits,
        "local_logits": local_logits,
        "fused_logits": fused,
    }
    if config.object_head and vp_obj_masks is not None:
        obj = layers.classification_head(params["object_head"], vp_embeds)[..., 0]
        out["obj_logits"] = jnp.where(vp_obj_masks, obj, neg_inf)
    return out


def lad_logits(params: Params, gmap_embeds: jax.Array, imagine_embeds: jax.Array, config: DuetConfig) -> jax.Array:
    """LAD late fusion (the original's `node_dis_reg_head` + `global_distsap_head`), unmasked logits.

    att = BertXAttention(q = map nodes after the coarse encoder, kv = aligned imaginations, NO mask);
    w2 = sigmoid(dreamer_fuse(cat(g[:, 0], att[:, 0]))); logits = dist_head(att) (1 - w2) + distsap(g) w2.
    """
    p = params["lad_head"]
    att = layers.bert_attention(p["cross_attention"], gmap_embeds, imagine_embeds, None, config.num_attention_heads)
    w2 = jax.nn.sigmoid(layers.classification_head(p["fusion_gate"], jnp.concatenate([gmap_embeds[:, 0], att[:, 0]], -1)))
    dist = layers.classification_head(p["distance_head"], att)[..., 0]
    node = layers.classification_head(params["lad_node_head"], gmap_embeds)[..., 0]
    return dist * (1.0 - w2) + node * w2


_DECISION = {"dynamic": "fused_logits", "avg": "fused_logits", "global": "global_logits", "local": "local_logits"}


def decision_logits(out: dict[str, jax.Array], config: DuetConfig) -> jax.Array:
    """The logits the agent decides on: fused (dynamic / avg), global or local."""
    return out[_DECISION[config.fusion]]


# ----------------------------------------------------------------------------- parameters (defined once)


def param_table(config: DuetConfig) -> list[PT.Tensor]:
    """Every tensor of the model: its params path, its name and shape in the original
    `GlocalTextPathNavCMT` state dict (no `vln_bert.` prefix), the transform and its init (HF BERT:
    N(0, 0.02) weights, zero biases, unit LayerNorms). `init_duet`, the converters
    (imaginejax.checkpoints_convert.duet) and the shape checks all read this table."""
    c = config
    h, i = c.hidden_size, c.intermediate_size
    rows = text_encoder.param_table("lang_encoder.layer", vocab_size=c.vocab_size, hidden_size=h,
                                    intermediate_size=i, num_layers=c.num_l_layers,
                                    max_position_embeddings=c.max_position_embeddings,
                                    type_vocab_size=c.type_vocab_size)
    pe = ("panorama_embeddings",)
    rows += [
        *PT.linear("img_embeddings.img_linear", pe + ("img_linear",), c.image_feat_size, h),
        *PT.layer_norm("img_embeddings.img_layer_norm", pe + ("img_norm",), h),
        *PT.linear("img_embeddings.loc_linear", pe + ("loc_linear",), c.angle_feat_size + 3, h),
        *PT.layer_norm("img_embeddings.loc_layer_norm", pe + ("loc_norm",), h),
        *PT.embedding("img_embeddings.nav_type_embedding", pe + ("nav_type",), 3, h),
        *PT.layer_norm("img_embeddings.layer_norm", pe + ("norm",), h),
    ]
    if c.separate_object_linear:
        rows += [
            *PT.linear("img_embeddings.obj_linear", pe + ("obj_linear",), c.obj_feat_size, h),
            *PT.layer_norm("img_embeddings.obj_layer_norm", pe + ("obj_norm",), h),
        ]
    for n in range(c.num_pano_layers):   # DETR-style torch TransformerEncoderLayer (packed in_proj)
        src, dst = f"img_embeddings.pano_encoder.layers.{n}", ("panorama_encoder", "layers", n)
        rows += [
            *PT.torch_mha(f"{src}.self_attn", dst + ("self_attn",), h),
            *PT.linear(f"{src}.linear1", dst + ("linear1",), h, i),
            *PT.linear(f"{src}.linear2", dst + ("linear2",), i, h),
            *PT.layer_norm(f"{src}.norm1", dst + ("norm1",), h),
            *PT.layer_norm(f"{src}.norm2", dst + ("norm2",), h),
        ]
    rows += PT.layer_norm("img_embeddings.pano_encoder.norm", ("panorama_encoder", "norm"), h)

    def cross_modal_layers(src_enc: str, dst_enc: tuple) -> list[PT.Tensor]:
        out = []
        for n in range(c.num_x_layers):
            src, dst = f"{src_enc}.encoder.x_layers.{n}", dst_enc + ("layers", n)
            out += PT.bert_attention(f"{src}.visual_attention.att", f"{src}.visual_attention.output",
                                     dst + ("cross_attention",), h)
            out += PT.bert_attention(f"{src}.visn_self_att.self", f"{src}.visn_self_att.output",
                                     dst + ("self_attention",), h)
            out += PT.bert_ffn(f"{src}.visn_inter", f"{src}.visn_output", dst + ("ffn",), h, i)
        return out

    rows += [   # fine scale (the current viewpoint), then coarse scale (the GraphMap)
        *PT.linear("local_encoder.vp_pos_embeddings.0", ("local_encoder", "vp_pos_linear"), 2 * c.angle_feat_size + 6, h),
        *PT.layer_norm("local_encoder.vp_pos_embeddings.1", ("local_encoder", "vp_pos_norm"), h),
        *cross_modal_layers("local_encoder", ("local_encoder",)),
        *PT.linear("global_encoder.gmap_pos_embeddings.0", ("global_encoder", "gmap_pos_linear"), c.angle_feat_size + 3, h),
        *PT.layer_norm("global_encoder.gmap_pos_embeddings.1", ("global_encoder", "gmap_pos_norm"), h),
        *PT.embedding("global_encoder.gmap_step_embeddings", ("global_encoder", "gmap_step"), c.max_action_steps, h),
        *cross_modal_layers("global_encoder", ("global_encoder",)),
        *PT.classification_head("global_sap_head", ("global_action_head",), h, h),
        *PT.classification_head("local_sap_head", ("local_action_head",), h, h),
    ]
    if c.graph_sprels:
        rows += PT.linear("global_encoder.sprel_linear", ("global_encoder", "sprel"), 1, 1)
    if c.fusion == "dynamic":
        rows += PT.classification_head("sap_fuse_linear", ("fusion_gate",), 2 * h, h)
    if c.object_head:
        rows += PT.classification_head("og_head", ("object_head",), h, h)
    if c.lad_fusion:
        rows += [
            *PT.bert_attention("node_dis_reg_head.cross_attn.att", "node_dis_reg_head.cross_attn.output",
                               ("lad_head", "cross_attention"), h),
            # score_net is a bare Sequential (no `.net`), unused by the original's forward
            *PT.linear("node_dis_reg_head.score_net.0", ("lad_head", "score_net", "dense"), h, h),
            *PT.layer_norm("node_dis_reg_head.score_net.2", ("lad_head", "score_net", "norm"), h),
            *PT.linear("node_dis_reg_head.score_net.3", ("lad_head", "score_net", "out"), h, 1),
            *PT.classification_head("node_dis_reg_head.dreamer_fuse_linear", ("lad_head", "fusion_gate"), 2 * h, h),
            *PT.classification_head("node_dis_reg_head.dist_sap_head", ("lad_head", "distance_head"), h, h),
            *PT.classification_head("global_distsap_head", ("lad_node_head",), h, h),
        ]
    if c.use_imagination:
        rows += imagination.param_table(c.imagination_feat_size, h, c.imagination_mlp_hidden)
        if not c.bypass_imag_encoder:
            # The transformer-encoder ablation: the tensors of the original's `ImagineEmbeddings` (HAMT's
            # class, which the DUET code would instantiate without --bypass_imag_encoder).
            rows += imagination.encoder_param_table(c.imagination_feat_size, h, i, c.num_imagination_layers,
                                                    c.max_imagination_len)
    return rows


def init_duet(rng: jax.Array, config: DuetConfig) -> Params:
    """Random DUET(-Imagine) params: `param_table`'s inits, each tensor from its own key."""
    return PT.init_params(rng, param_table(config))


def critic_param_table(hidden_size: int = 768, inner: int = 512) -> list[PT.Tensor]:
    """The agent's critic `state2value` = Seq(Linear(H, 512), ReLU, Dropout, Linear(512, 1)) (unused by
    DUET's IL training, kept for checkpoint round trips)."""
    return [
        *PT.linear("state2value.0", ("hidden",), hidden_size, inner),
        *PT.linear("state2value.3", ("value",), inner, 1),
    ]


def init_critic(rng: jax.Array, hidden_size: int = 768, inner: int = 512) -> Params:
    return PT.init_params(rng, critic_param_table(hidden_size, inner))
