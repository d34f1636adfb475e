"""HAMT (History Aware Multimodal Transformer, `NavCMT` + `VLNBertCMT` + `Critic`) and HAMT-Imagine.

Pure functions over plain dict params; fixed shapes + masks, so everything jits and vmaps. Every
tensor is one row of `param_table(config)` (init, the PyTorch name map and the shape checks come from it).

params = {
  'text_embeddings', 'text_encoder':    the language stream (shared `text_encoder` module); the
                                        observation tokens reuse token-type row 1 of this table.
  'observation_embeddings': {'image', 'image_norm', 'angle', 'angle_norm', 'nav_type', 'norm'},
  'history_embeddings': {'cls_token' (1, 1, H), 'image', 'image_norm', 'angle', 'angle_norm',
                         'position' (max_action_steps, H), 'type' (1, H), 'norm',
                         'pano_image', 'pano_image_norm', 'pano_angle', 'pano_angle_norm',
                         'pano_encoder': [bert_layer, ...]},
  'cross_modal_encoder': [{'cross_attention': attention (ONE module, both directions),
                           'language_layer': bert_layer, 'visual_layer': bert_layer}, ...],
  'action_head': {'dense', 'norm', 'out'},          # next_action: Linear-ReLU-LN-Dropout-Linear
  # VLN-Imagine (config.imagine):
  'imagination_type_embedding', 'imagination_mlp',  # shared `imagination` module
  'imagination_encoder': {...}                      # only without bypass_imag_encoder (ablation)
}
critic_params = {'hidden': dense (critic_input_size, 512), 'value': dense (512, 1)}

Dropout: `rng=None` is evaluation mode (`model.eval()`); with a key, every dropout of the original
runs, including `VLNBertCMT.drop_env` (feat_dropout) on image features only (never on angles).
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from imaginejax.errors import ConfigError, DataError
from imaginejax.models import imagination, layers, text_encoder
from imaginejax.models import param_table as PT
from imaginejax.models.layers import Params

ACT_PRED_TOKENS = ("ob_txt", "ob", "ob_hist", "ob_txt_hist", "ob_imagine_text")
CONCAT_IMAGINE_WITH = ("language", "visual")
AUX_LOSS_TYPES = ("cosine",)
PANO_VIEWS = 36


@dataclasses.dataclass(frozen=True)
class HAMTConfig:
    """HAMT / HAMT-Imagine sizes and switches (names follow the original `PretrainedConfig` fields)."""

    hidden_size: int = 768
    num_attention_heads: int = 12
    intermediate_size: int = 3072
    vocab_size: int = 30522
    max_position_embeddings: int = 512
    type_vocab_size: int = 2
    image_feat_size: int = 768
    angle_feat_size: int = 4
    num_l_layers: int = 9
    num_x_layers: int = 4
    hist_enc_pano: bool = True
    num_h_pano_layers: int = 2
    # The base code ends up with 100, VLN-Imagine uses 50: the converter reads it from the checkpoint.
    max_action_steps: int = 100
    hidden_dropout_prob: float = 0.1
    attention_probs_dropout_prob: float = 0.1
    pred_head_dropout_prob: float = 0.1
    feat_dropout: float = 0.4          # VLNBertCMT.drop_env, image features only
    critic_dropout: float = 0.5        # args.dropout
    critic_input_size: int = 768       # hard-coded Linear(768, 512) in the original Critic
    critic_hidden_size: int = 512
    fix_lang_embedding: bool = True    # text output detached
    fix_hist_embedding: bool = True    # history embeddings detached
    fix_obs_embedding: bool = False
    act_pred_token: str = "ob_txt"
    # ---- VLN-Imagine
    imagine: bool = False              # imagine_enc_pano: imagination modules exist
    bypass_imag_encoder: bool = True   # paper: imagination token = feature + type embedding
    max_imagination_len: int = 20      # only used by the (non-bypass) imagination encoder
    alignment: bool = True             # contrastive_alignment_model (MLP) exists (use_cosine_aux_loss)
    imagine_feat_size: int = 768       # MLP input (hard-coded 768 in the original)
    mlp_hidden_size: int = 512
    aux_loss_type: str = "cosine"
    concat_imagine_with: str = "language"
    fix_imagine_embeds: bool = False

    def __post_init__(self):
        if self.hidden_size % self.num_attention_heads:
            raise ConfigError(
                f"hidden_size {self.hidden_size} is not a multiple of num_attention_heads {self.num_attention_heads}"
            )
        if self.act_pred_token not in ACT_PRED_TOKENS:
            raise ConfigError(f"act_pred_token {self.act_pred_token!r} is not one of {ACT_PRED_TOKENS}")
        if self.concat_imagine_with not in CONCAT_IMAGINE_WITH:
            raise ConfigError(f"concat_imagine_with {self.concat_imagine_with!r} is not one of {CONCAT_IMAGINE_WITH}")
        if self.aux_loss_type not in AUX_LOSS_TYPES:
            # HAMT's InfoNCE / margin variants use per-noun-phrase negatives, which the shared loss
            # (per-sub-instruction anchors) does not express.
            raise ConfigError(f"aux_loss_type {self.aux_loss_type!r}: only {AUX_LOSS_TYPES} is implemented for HAMT")
        if self.type_vocab_size < 2:
            raise ConfigError("type_vocab_size must be >= 2: observation tokens use token type 1")
        for name in ("num_l_layers", "num_x_layers", "num_h_pano_layers", "max_action_steps"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.imagine and not self.bypass_imag_encoder and self.image_feat_size != self.hidden_size:
            # ImagineEmbeddings adds position/type embeddings (H) to the raw features before pano_img_linear.
            raise ConfigError("the non-bypass imagination encoder needs image_feat_size == hidden_size")

    @classmethod
    def r2r(cls, **overrides: Any) -> "HAMTConfig":
        """The released R2R HAMT (scripts/run_r2r.sh)."""
        return cls(**overrides)

    @classmethod
    def imagine_r2r(cls, **overrides: Any) -> "HAMTConfig":
        """The paper's HAMT-Imagine (bypass encoder, cosine loss, concat with language, 50 steps)."""
        return cls(**{"imagine": True, "max_action_steps": 50, **overrides})


# ----------------------------------------------------------------------------- embeddings


def _drop_env(x: jax.Array, config: HAMTConfig, rng: jax.Array | None) -> jax.Array:
    return layers.dropout(x, config.feat_dropout, rng)


def _maybe_detach(x: jax.Array, flag: bool) -> jax.Array:
    return jax.lax.stop_gradient(x) if flag else x


def text_input_embeddings(params: Params, txt_ids: jax.Array, *, config: HAMTConfig,
                          rng: jax.Array | None = None) -> jax.Array:
    """BertEmbeddings: word + position(0..L-1) + token type 0, LayerNorm (the language input)."""
    return text_encoder.text_embeddings(
        params["text_embeddings"], txt_ids, hidden_dropout=config.hidden_dropout_prob, rng=rng
    )


def encode_language(
    params: Params,
    txt_ids: jax.Array,
    txt_masks: jax.Array,
    *,
    config: HAMTConfig,
    rng: jax.Array | None = None,
    return_layers: bool = False,
):
    """mode='language': (B, L) ids + mask -> (B, L, H) output of the num_l_layers text BERT layers.

    With `return_layers`, returns (output, [input embeddings, layer 0 output, ...]).
    """
    if not return_layers:
        out = text_encoder.encode_text(
            params, txt_ids, txt_masks, num_heads=config.num_attention_heads,
            hidden_dropout=config.hidden_dropout_prob, attn_dropout=config.attention_probs_dropout_prob,
            rng=rng,
        )
        return _maybe_detach(out, config.fix_lang_embedding)
    r_emb, r_enc = layers.split_rng(rng, 2)
    x = text_input_embeddings(params, txt_ids, config=config, rng=r_emb)
    trace = [x]
    additive = layers.extended_attention_mask(txt_masks, x.dtype)
    for p, r in zip(params["text_encoder"], layers.split_rng(r_enc, len(params["text_encoder"]))):
        x = layers.bert_layer(
            p, x, additive, config.num_attention_heads, hidden_dropout=config.hidden_dropout_prob,
            attn_dropout=config.attention_probs_dropout_prob, rng=r,
        )
        trace.append(x)
    return _maybe_detach(x, config.fix_lang_embedding), trace


def history_cls(params: Params, *, config: HAMTConfig, rng: jax.Array | None = None) -> jax.Array:
    """mode='history' with no inputs: dropout(LN(cls_token + type_embedding[0])), shape (1, H).

    The agent broadcasts it to (B, H) as the first history token.
    """
    p = params["history_embeddings"]
    x = p["cls_token"][:, 0] + p["type"]["embedding"][0]
    x = layers.dropout(layers.layer_norm(p["norm"], x), config.hidden_dropout_prob, rng)
    return _maybe_detach(x, config.fix_hist_embedding)


def encode_panorama(
    params: Params,
    pano_img_feats: jax.Array,
    pano_ang_feats: jax.Array,
    *,
    config: HAMTConfig,
    rng: jax.Array | None = None,
) -> jax.Array:
    """The history panorama encoder (B, 36, D) -> (B, 36, H), before the mean over views.

    All views are valid (the original passes an all-zero additive mask), so no mask is applied.
    """
    p = params["history_embeddings"]
    r_drop, r_enc = layers.split_rng(rng, 2)
    x = layers.layer_norm(p["pano_image_norm"], layers.dense(p["pano_image"], pano_img_feats)) + layers.layer_norm(
        p["pano_angle_norm"], layers.dense(p["pano_angle"], pano_ang_feats)
    )
    x = layers.dropout(x, config.hidden_dropout_prob, r_drop)
    for lp, r in zip(p["pano_encoder"], layers.split_rng(r_enc, len(p["pano_encoder"]))):
        x = layers.bert_layer(
            lp, x, None, config.num_attention_heads, hidden_dropout=config.hidden_dropout_prob,
            attn_dropout=config.attention_probs_dropout_prob, rng=r,
        )
    return x


def _check_step(ob_step: Any, config: HAMTConfig) -> None:
    # Out-of-range ids would be clamped silently by jnp.take; torch raises. Check concrete values.
    if isinstance(ob_step, jax.core.Tracer):
        return
    steps = np.asarray(ob_step)
    if steps.size and (steps.min() < 0 or steps.max() >= config.max_action_steps):
        raise DataError(
            f"history step {steps.tolist()} is outside the position table (max_action_steps "
            f"{config.max_action_steps})"
        )


def embed_history_step(
    params: Params,
    hist_img_feats: jax.Array,
    hist_ang_feats: jax.Array,
    hist_pano_img_feats: jax.Array | None,
    hist_pano_ang_feats: jax.Array | None,
    ob_step: jax.Array | int,
    *,
    config: HAMTConfig,
    rng: jax.Array | None = None,
    return_panorama: bool = False,
):
    """mode='history' at step t: the history token of the action taken at step t, (B, H).

    e = LN(img_linear(f)) + LN(ang_linear(a_t)) + pos[t] + type[0]
        + mean_36(pano_encoder(LN(pano_img_linear(P)) + LN(pano_ang_linear(P_ang))));  out = dropout(LN(e)).
    `ob_step` is the step t (a scalar shared by the batch, as the original, or (B,) ids).
    With `return_panorama`, returns (token, pano encoder output (B, 36, H)).
    """
    _check_step(ob_step, config)
    p = params["history_embeddings"]
    r_env1, r_env2, r_pano, r_out = layers.split_rng(rng, 4)
    hist_img_feats = _drop_env(hist_img_feats, config, r_env1)
    x = (
        layers.layer_norm(p["image_norm"], layers.dense(p["image"], hist_img_feats))
        + layers.layer_norm(p["angle_norm"], layers.dense(p["angle"], hist_ang_feats))
        + jnp.take(p["position"]["embedding"], jnp.asarray(ob_step), axis=0)
        + p["type"]["embedding"][0]
    )
    pano = None
    if config.hist_enc_pano:
        if hist_pano_img_feats is None or hist_pano_ang_feats is None:
            raise DataError("history step: hist_enc_pano needs hist_pano_img_feats and hist_pano_ang_feats")
        pano = encode_panorama(
            params, _drop_env(hist_pano_img_feats, config, r_env2), hist_pano_ang_feats, config=config, rng=r_pano
        )
        x = x + jnp.mean(pano, axis=1)
    x = layers.dropout(layers.layer_norm(p["norm"], x), config.hidden_dropout_prob, r_out)
    x = _maybe_detach(x, config.fix_hist_embedding)
    return (x, pano) if return_panorama else x


def embed_observations(
    params: Params,
    ob_img_feats: jax.Array,
    ob_ang_feats: jax.Array,
    ob_nav_types: jax.Array,
    *,
    config: HAMTConfig,
    rng: jax.Array | None = None,
) -> jax.Array:
    """ImageEmbeddings: dropout(LN(LN(img) + LN(ang) + text token_type[1] + nav_type[n])), (B, O, H).

    nav types: 0 = not navigable / padding, 1 = candidate, 2 = stop. The token type table is the
    TEXT one (`embeddings.token_type_embeddings`), shared with the language stream.
    """
    p = params["observation_embeddings"]
    r_env, r_out = layers.split_rng(rng, 2)
    ob_img_feats = _drop_env(ob_img_feats, config, r_env)
    x = (
        layers.layer_norm(p["image_norm"], layers.dense(p["image"], ob_img_feats))
        + layers.layer_norm(p["angle_norm"], layers.dense(p["angle"], ob_ang_feats))
        + params["text_embeddings"]["token_type"]["embedding"][1]
        + layers.embed(p["nav_type"], ob_nav_types)
    )
    x = layers.dropout(layers.layer_norm(p["norm"], x), config.hidden_dropout_prob, r_out)
    return _maybe_detach(x, config.fix_obs_embedding)


# ----------------------------------------------------------------------------- imaginations


def embed_imagination(
    params: Params,
    imagine_feats: jax.Array,
    imagine_masks: jax.Array | None = None,
    *,
    config: HAMTConfig,
    rng: jax.Array | None = None,
) -> jax.Array:
    """mode='imagine': (B, I, D) imagination features -> (B, I, H) imagination tokens.

    Paper (bypass): drop_env(feats) + type embedding, on every slot (padded ones too).
    Ablation (no bypass): + position + type, then LN(pano_img_linear), BERT encoder with the
    imagination mask, LN, dropout.
    """
    if not config.imagine:
        raise ConfigError("embed_imagination: the model has no imagination modules (config.imagine is False)")
    r_env, r_enc = layers.split_rng(rng, 2)
    feats = _drop_env(imagine_feats, config, r_env)
    if config.bypass_imag_encoder:
        out = imagination.embed_imaginations(params, feats)
    else:
        out = _imagination_encoder(params, feats, imagine_masks, config=config, rng=r_enc)
    return _maybe_detach(out, config.fix_imagine_embeds)


def _imagination_encoder(params, feats, masks, *, config, rng):
    if masks is None:
        raise DataError("the imagination encoder (no bypass) needs imagine_masks")
    return imagination.encode_imaginations_transformer(
        params, feats, masks, num_heads=config.num_attention_heads, max_len=config.max_imagination_len,
        hidden_dropout=config.hidden_dropout_prob, attn_dropout=config.attention_probs_dropout_prob, rng=rng,
    )


def align_imagination(
    params: Params,
    txt_embeds: jax.Array,
    imagine_embeds: jax.Array,
    imagine_masks: jax.Array,
    np_token_counts: jax.Array,
    *,
    config: HAMTConfig,
    rng: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """mode='align_with_contrastive_loss': the shared alignment (paper eq. 2), HAMT settings.

    `np_token_counts` comes from `hamt_noun_phrase_token_counts` (HAMT's guard on spans past the
    text length). Returns (aligned imagination tokens (B, I, H), unweighted cosine loss).
    """
    if not (config.imagine and config.alignment):
        raise ConfigError("align_imagination: the model has no contrastive_alignment_model")
    return imagination.align_imaginations(
        params, txt_embeds, imagine_embeds, imagine_masks, np_token_counts,
        loss_type="cosine", detach_text=config.fix_lang_embedding, rng=rng,
    )


def hamt_noun_phrase_token_counts(
    noun_phrase_segs: Any,
    sub_instr_segs: Any,
    flags: Any,
    txt_masks: np.ndarray,
    num_imaginations: int,
    *,
    imagine_masks: np.ndarray | None = None,
    where: str = "alignment inputs",
) -> np.ndarray:
    """Host-side (B, I, L) counts of the text tokens each 'True' imagination is aligned to.

    HAMT's `AlignWithContrastiveLoss` (moonshuo copy): a noun-phrase span [s, e] (inclusive,
    [CLS] = 0) starting at or beyond the batch text length L is skipped, and its end is clipped to
    L - 1. The original's asserts become DataErrors: one flag / segment / noun-phrase list per
    sub-instruction, spans inside their sub-instruction, gathered tokens valid in `txt_masks`, and
    (when `imagine_masks` is given) every 'True' imagination valid in `imagine_masks`.
    """
    txt_masks = np.asarray(txt_masks, dtype=bool)
    batch, length = txt_masks.shape
    if not (len(flags) == len(sub_instr_segs) == len(noun_phrase_segs) == batch):
        raise DataError(
            f"{where}: {len(flags)} flag lists, {len(sub_instr_segs)} segment lists and "
            f"{len(noun_phrase_segs)} noun-phrase lists for a batch of {batch}"
        )
    counts = np.zeros((batch, num_imaginations, length), np.int32)
    for b in range(batch):
        flags_b, segs_b, nps_b = flags[b], sub_instr_segs[b], noun_phrase_segs[b]
        if not (len(flags_b) == len(segs_b) == len(nps_b)):
            raise DataError(
                f"{where}, item {b}: {len(flags_b)} flags, {len(segs_b)} sub-instruction spans, "
                f"{len(nps_b)} noun-phrase lists (must be equal)"
            )
        for k, flag in enumerate(flags_b):
            if flag not in ("True", "False", True, False):
                raise DataError(f"{where}, item {b}, sub-instruction {k}: flag {flag!r} is not 'True'/'False'")
            if flag not in ("True", True):
                continue
            if k >= num_imaginations:
                raise DataError(
                    f"{where}, item {b}: sub-instruction {k} is flagged 'True' but there are only "
                    f"{num_imaginations} imagination slots"
                )
            if imagine_masks is not None and not bool(np.asarray(imagine_masks)[b, k]):
                raise DataError(f"{where}, item {b}: sub-instruction {k} is flagged 'True' but its imagine_mask is False")
            seg_start, seg_end = segs_b[k]
            for span in nps_b[k]:
                start, end = int(span[0]), int(span[1])
                if start > end or start < seg_start or end > seg_end:
                    raise DataError(
                        f"{where}, item {b}, sub-instruction {k}: noun-phrase span [{start}, {end}] is not "
                        f"inside its sub-instruction [{seg_start}, {seg_end}]"
                    )
                if start >= length:
                    continue
                end = min(end, length - 1)
                if not txt_masks[b, start : end + 1].all():
                    raise DataError(
                        f"{where}, item {b}, sub-instruction {k}: noun-phrase span [{start}, {end}] covers "
                        f"padded text tokens"
                    )
                counts[b, k, start : end + 1] += 1
    return counts


# ----------------------------------------------------------------------------- cross-modal encoder


def cross_modal_layer(
    p: Params,
    lang: jax.Array,
    lang_additive: jax.Array,
    visn: jax.Array,
    visn_additive: jax.Array,
    *,
    config: HAMTConfig,
    rng: jax.Array | None = None,
    return_attention: bool = False,
):
    """LXRTXLayer: one cross-attention module used in BOTH directions, both reading the layer
    inputs; then self-attention + FFN per stream (= a BERT layer per stream).

    ``return_attention`` (static): (lang_out, visn_out, attention) with the layer's cross-attention
    probabilities (before attention dropout): ``lang_to_visn`` (B, heads, Ll, Lv), the language stream's
    tokens as queries over the visual stream, and ``visn_to_lang`` (B, heads, Lv, Ll), the other way."""
    r_lx, r_vx, r_l, r_v = layers.split_rng(rng, 4)
    kw = dict(hidden_dropout=config.hidden_dropout_prob, attn_dropout=config.attention_probs_dropout_prob)
    heads = config.num_attention_heads
    lang_x = layers.bert_attention(p["cross_attention"], lang, visn, visn_additive, heads, rng=r_lx,
                                   return_probs=return_attention, **kw)
    visn_x = layers.bert_attention(p["cross_attention"], visn, lang, lang_additive, heads, rng=r_vx,
                                   return_probs=return_attention, **kw)
    if return_attention:
        (lang_x, l2v), (visn_x, v2l) = lang_x, visn_x
    lang_out = layers.bert_layer(p["language_layer"], lang_x, lang_additive, heads, rng=r_l, **kw)
    visn_out = layers.bert_layer(p["visual_layer"], visn_x, visn_additive, heads, rng=r_v, **kw)
    if return_attention:
        return lang_out, visn_out, {"lang_to_visn": l2v, "visn_to_lang": v2l}
    return lang_out, visn_out


def history_masks(hist_lens: jax.Array, num_tokens: int) -> jax.Array:
    """(B,) lengths -> (B, T) bool, arange(T) < length (`length2mask(...).logical_not()`)."""
    return jnp.arange(num_tokens)[None, :] < jnp.asarray(hist_lens)[:, None]


def action_head(p: Params, x: jax.Array, *, config: HAMTConfig, rng: jax.Array | None = None) -> jax.Array:
    """NextActionPrediction: Linear -> ReLU -> LayerNorm(1e-12) -> Dropout -> Linear(H, 1); (..., 1)."""
    h = layers.layer_norm(p["norm"], jax.nn.relu(layers.dense(p["dense"], x)))
    return layers.dense(p["out"], layers.dropout(h, config.pred_head_dropout_prob, rng))


def navigate(
    params: Params,
    txt_embeds: jax.Array,
    txt_masks: jax.Array,
    hist_embeds: jax.Array,
    hist_lens: jax.Array,
    ob_img_feats: jax.Array,
    ob_ang_feats: jax.Array,
    ob_nav_types: jax.Array,
    ob_masks: jax.Array,
    imagine_embeds: jax.Array | None = None,
    imagine_masks: jax.Array | None = None,
    *,
    config: HAMTConfig,
    rng: jax.Array | None = None,
    return_hooks: bool = False,
    return_attention: bool = False,
) -> dict[str, Any]:
    """mode='visual': one navigation step.

    Args:
      txt_embeds (B, L, H), txt_masks (B, L): the language output.
      hist_embeds (B, T, H): [CLS, h_0, ..., h_{t-1}] stacked; hist_lens (B,): valid history tokens.
      ob_img_feats (B, O, D), ob_ang_feats (B, O, A), ob_nav_types (B, O) int, ob_masks (B, O).
      imagine_embeds (B, I, H), imagine_masks (B, I): aligned imagination tokens, or None (base
        HAMT). They join the language stream (config.concat_imagine_with='language', paper) or the
        history+observation stream ('visual', ablation) of every cross-modal layer.
    Returns a dict: act_logits (B, O) with -inf where nav type is 0; states (B, H) = txt[:, 0] *
      hist[:, 0] (critic input); txt_embeds, hist_embeds, ob_embeds, imagine_embeds (None without)
      after the cross-modal layers. With `return_hooks`: ob_input_embeds and the per-layer streams
      x_layer_lang / x_layer_visn (lists). With `return_attention` (static): ``attention`` =
      {'visn_to_lang': (layers, B, heads, Lv, Ll), 'lang_to_visn': (layers, B, heads, Ll, Lv)}, every
      x-layer's cross-attention probabilities (``cross_modal_layer``); the language stream is
      cat(text, imaginations) with 'language' concatenation, the visual one cat(history, observations)
      (+ imaginations with 'visual').
    """
    r_ob, r_x, r_head = layers.split_rng(rng, 3)
    num_hist = hist_embeds.shape[1]
    num_obs = ob_img_feats.shape[1]
    txt_len = txt_embeds.shape[1]
    ob_embeds = embed_observations(params, ob_img_feats, ob_ang_feats, ob_nav_types, config=config, rng=r_ob)
    ob_input_embeds = ob_embeds

    lang, lang_mask = txt_embeds, txt_masks.astype(bool)
    visn = jnp.concatenate([hist_embeds, ob_embeds], axis=1)
    visn_mask = jnp.concatenate([history_masks(hist_lens, num_hist), ob_masks.astype(bool)], axis=1)
    with_imagination = imagine_embeds is not None
    if with_imagination:
        if imagine_masks is None:
            raise DataError("navigate: imagine_embeds given without imagine_masks")
        imask = imagine_masks.astype(bool)
        if config.concat_imagine_with == "language":
            lang = jnp.concatenate([lang, imagine_embeds], axis=1)
            lang_mask = jnp.concatenate([lang_mask, imask], axis=1)
        else:
            visn = jnp.concatenate([visn, imagine_embeds], axis=1)
            visn_mask = jnp.concatenate([visn_mask, imask], axis=1)

    lang_additive = layers.extended_attention_mask(lang_mask, lang.dtype)
    visn_additive = layers.extended_attention_mask(visn_mask, visn.dtype)
    x_lang, x_visn, x_att = [], [], []
    for p, r in zip(params["cross_modal_encoder"], layers.split_rng(r_x, len(params["cross_modal_encoder"]))):
        res = cross_modal_layer(p, lang, lang_additive, visn, visn_additive, config=config, rng=r,
                                return_attention=return_attention)
        lang, visn = res[:2]
        if return_attention:
            x_att.append(res[2])
        x_lang.append(lang)
        x_visn.append(visn)

    hist_out = visn[:, :num_hist]
    ob_out = visn[:, num_hist : num_hist + num_obs]
    txt_out = lang[:, :txt_len]
    imagine_out = None
    if with_imagination:
        imagine_out = lang[:, txt_len:] if config.concat_imagine_with == "language" else visn[:, num_hist + num_obs :]

    token = config.act_pred_token
    if token == "ob_txt":
        head_in = ob_out * txt_out[:, :1]
    elif token == "ob":
        head_in = ob_out
    elif token == "ob_hist":
        head_in = ob_out * hist_out[:, :1]
    elif token == "ob_txt_hist":
        head_in = ob_out * (txt_out[:, :1] + hist_out[:, :1])
    else:  # ob_imagine_text: the plain mean over all imagination slots, as the original
        if imagine_out is None:
            raise DataError("act_pred_token 'ob_imagine_text' needs imagination tokens")
        head_in = ob_out * (txt_out[:, :1] + jnp.mean(imagine_out, axis=1, keepdims=True))
    logits = action_head(params["action_head"], head_in, config=config, rng=r_head)[..., 0]
    act_logits = jnp.where(ob_nav_types == 0, -jnp.inf, logits)

    out = {
        "act_logits": act_logits,
        "states": txt_out[:, 0] * hist_out[:, 0],
        "txt_embeds": txt_out,
        "hist_embeds": hist_out,
        "ob_embeds": ob_out,
        "imagine_embeds": imagine_out,
    }
    if return_hooks:
        out.update(ob_input_embeds=ob_input_embeds, x_layer_lang=x_lang, x_layer_visn=x_visn)
    if return_attention:
        out["attention"] = {k: jnp.stack([a[k] for a in x_att]) for k in ("visn_to_lang", "lang_to_visn")}
    return out


def critic(critic_params: Params, state: jax.Array, *, config: HAMTConfig, rng: jax.Array | None = None) -> jax.Array:
    """Critic.state2value: Linear -> ReLU -> Dropout(args.dropout) -> Linear(512, 1); (B, H) -> (B,).

    (The original `.squeeze()`s, which also drops the batch axis when B = 1; this always keeps it.)
    """
    h = layers.dropout(jax.nn.relu(layers.dense(critic_params["hidden"], state)), config.critic_dropout, rng)
    return layers.dense(critic_params["value"], h)[..., 0]


# ----------------------------------------------------------------------------- parameters (defined once)


def _image_angle(src: str, dst: tuple, c: HAMTConfig, src_pre: str = "", dst_pre: str = "") -> list[PT.Tensor]:
    h = c.hidden_size
    return [
        *PT.linear(f"{src}.{src_pre}img_linear", dst + (f"{dst_pre}image",), c.image_feat_size, h),
        *PT.layer_norm(f"{src}.{src_pre}img_layer_norm", dst + (f"{dst_pre}image_norm",), h),
        *PT.linear(f"{src}.{src_pre}ang_linear", dst + (f"{dst_pre}angle",), c.angle_feat_size, h),
        *PT.layer_norm(f"{src}.{src_pre}ang_layer_norm", dst + (f"{dst_pre}angle_norm",), h),
    ]


def param_table(config: HAMTConfig) -> list[PT.Tensor]:
    """Every tensor of the model: its params path, its `NavCMT` state-dict name (no `vln_bert.`
    prefix), the transform and its init (HF `BertPreTrainedModel._init_weights`: Linear / Embedding
    N(0, 0.02), biases 0, LayerNorm 1 / 0, the word embedding's padding row 0 zeroed; `cls_token`
    zeros, a raw Parameter HF does not touch). `init_hamt`, the converters
    (imaginejax.checkpoints_convert.hamt) and the shape checks all read this table."""
    c = config
    h, inter = c.hidden_size, c.intermediate_size
    rows = text_encoder.param_table("encoder.layer", vocab_size=c.vocab_size, hidden_size=h,
                                    intermediate_size=inter, num_layers=c.num_l_layers,
                                    max_position_embeddings=c.max_position_embeddings,
                                    type_vocab_size=c.type_vocab_size, padding_idx=0)
    ob = ("observation_embeddings",)
    rows += _image_angle("img_embeddings", ob, c)
    rows += PT.embedding("img_embeddings.nav_type_embedding", ob + ("nav_type",), 3, h)
    rows += PT.layer_norm("img_embeddings.layer_norm", ob + ("norm",), h)

    he = ("history_embeddings",)
    rows.append(PT.Tensor("hist_embeddings.cls_token", he + ("cls_token",), (1, 1, h), "copy", PT.ZEROS))
    rows += _image_angle("hist_embeddings", he, c)
    rows += PT.embedding("hist_embeddings.position_embeddings", he + ("position",), c.max_action_steps, h)
    rows += PT.embedding("hist_embeddings.type_embedding", he + ("type",), 1, h)
    rows += PT.layer_norm("hist_embeddings.layer_norm", he + ("norm",), h)
    if c.hist_enc_pano:
        rows += _image_angle("hist_embeddings", he, c, src_pre="pano_", dst_pre="pano_")
        for n in range(c.num_h_pano_layers):
            rows += PT.bert_layer(f"hist_embeddings.pano_encoder.layer.{n}", he + ("pano_encoder", n), h, inter)

    for n in range(c.num_x_layers):
        src, dst = f"encoder.x_layers.{n}", ("cross_modal_encoder", n)
        rows += PT.bert_attention(f"{src}.visual_attention.att", f"{src}.visual_attention.output",
                                  dst + ("cross_attention",), h)
        for stream, name in (("lang", "language_layer"), ("visn", "visual_layer")):
            rows += PT.bert_attention(f"{src}.{stream}_self_att.self", f"{src}.{stream}_self_att.output",
                                      dst + (name, "attention"), h)
            rows += PT.bert_ffn(f"{src}.{stream}_inter", f"{src}.{stream}_output", dst + (name, "ffn"), h, inter)

    # NextActionPrediction.net = [0] Linear, [1] ReLU, [2] LayerNorm, [3] Dropout, [4] Linear(H, 1)
    rows += PT.linear("next_action.net.0", ("action_head", "dense"), h, h)
    rows += PT.layer_norm("next_action.net.2", ("action_head", "norm"), h)
    rows += PT.linear("next_action.net.4", ("action_head", "out"), h, 1)

    if c.imagine:
        rows += imagination.param_table(c.imagine_feat_size, h, c.mlp_hidden_size, mlp=c.alignment)
        if not c.bypass_imag_encoder:
            rows += imagination.encoder_param_table(c.image_feat_size, h, inter, c.num_h_pano_layers,
                                                    c.max_imagination_len)
    return rows


def init_hamt(rng: jax.Array, config: HAMTConfig) -> Params:
    """Random HAMT(-Imagine) params: `param_table`'s inits, each tensor from its own key."""
    return PT.init_params(rng, param_table(config))


def critic_param_table(config: HAMTConfig) -> list[PT.Tensor]:
    """Critic.state2value = [0] Linear(768, 512), [1] ReLU, [2] Dropout, [3] Linear(512, 1); a plain torch
    module, so torch's default Linear init U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    return [
        *PT.torch_default_linear("state2value.0", ("hidden",), config.critic_input_size, config.critic_hidden_size),
        *PT.torch_default_linear("state2value.3", ("value",), config.critic_hidden_size, 1),
    ]


def init_critic(rng: jax.Array, config: HAMTConfig) -> Params:
    return PT.init_params(rng, critic_param_table(config))
