"""The imagination encoder and the alignment losses (paper §3.2, eq. 2), shared by DUET and HAMT.

params = {'imagination_type_embedding': {'embedding': (1, H)},
          'imagination_mlp': {'fc1': {'kernel': (D, 512)}, 'fc2': {'kernel': (512, 512)}, 'fc3': {'kernel': (512, H)}}}

The official code (DUET `BypassImagineEmbeddings` + `AlignWithContrastiveLoss`):
  1. imagination token = ViT feature + imagination type embedding (no LayerNorm, no dropout);
  2. for each 'True' imagination whose sub-instruction has >= 1 noun-phrase token, the token is
     REPLACED by MLP(token) (bias-free 3-layer MLP with input dropout 0.15), and the loss term
     1 - cos(MLP(token), mean of the text embeddings of the noun-phrase tokens) is added;
     a 'True' imagination without noun phrases stays unprojected (and unmasked).
  3. loss = mean of the terms (0 when there are none).

Ablations shared by DUET and HAMT:
  * `encode_imaginations_transformer`: the original's `ImagineEmbeddings` (`--bypass_imag_encoder`
    off): position + type embeddings on the raw features, `pano_img_linear` + LN, a BERT encoder over
    the imaginations with the imagination mask, LN.
      params['imagination_encoder'] = {'position': (max_len, H), 'pano_image': dense (D, H),
        'pano_image_norm', 'pano_encoder': [bert_layer, ...], 'norm'}
  * `sub_instruction_embeddings`: the mean language output over each sub-instruction's tokens, the
    text substitute of an imagination token.
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from imaginejax.errors import DataError
from imaginejax.models import layers
from imaginejax.models import param_table as PT
from imaginejax.models.layers import Params

MLP_INPUT_DROPOUT = 0.15
INFONCE_TEMPERATURE = 0.007
COSINE_WEIGHT = 0.5


def embed_imaginations(params: Params, imagine_feats: jax.Array) -> jax.Array:
    """(B, K, H) imagination features -> features + type embedding (the official `'imagine'` mode)."""
    return imagine_feats + params["imagination_type_embedding"]["embedding"][0]


def imagination_mlp(p: Params, x: jax.Array, *, rng: jax.Array | None = None) -> jax.Array:
    """MLPProjectionHead: Dropout(0.15) -> fc1 -> ReLU -> fc2 -> ReLU -> fc3, all bias-free."""
    x = layers.dropout(x, MLP_INPUT_DROPOUT, rng)
    x = jax.nn.relu(layers.dense(p["fc1"], x))
    x = jax.nn.relu(layers.dense(p["fc2"], x))
    return layers.dense(p["fc3"], x)


def _cosine(a: jax.Array, b: jax.Array, eps: float = 1e-8) -> jax.Array:
    """torch.nn.functional.cosine_similarity over the last axis: a.b / sqrt(max(|a|^2 |b|^2, eps^2)).

    Written without a norm so the gradient stays finite for all-zero rows (masked slots).
    """
    denom = jnp.sum(a * a, axis=-1) * jnp.sum(b * b, axis=-1)
    return jnp.sum(a * b, axis=-1) / jnp.sqrt(jnp.maximum(denom, eps * eps))


def _token_mean(txt_embeds: jax.Array, token_counts: jax.Array) -> jax.Array:
    """(B, L, H) text, (B, K, L) per-token weights -> (B, K, H) weighted means; rows with no token are 0."""
    counts = token_counts.astype(txt_embeds.dtype)
    total = jnp.sum(counts, axis=-1, keepdims=True)
    summed = jnp.einsum("bkl,blh->bkh", counts, txt_embeds)
    return summed / jnp.maximum(total, 1.0)


def noun_phrase_anchors(txt_embeds: jax.Array, np_token_counts: jax.Array) -> jax.Array:
    """Mean text embedding over every noun-phrase token of each sub-instruction (duplicates counted).

    txt_embeds (B, L, H), np_token_counts (B, K, L) -> (B, K, H); rows with no token are 0.
    """
    return _token_mean(txt_embeds, np_token_counts)


def sub_instruction_embeddings(txt_embeds: jax.Array, sub_instr_masks: jax.Array) -> jax.Array:
    """The sub-instruction text ablation: mean language output over the tokens of each sub-instruction.

    txt_embeds (B, L, H), sub_instr_masks (B, K, L) bool (token l lies in sub-instruction k's span)
    -> (B, K, H); a slot with no token (padding) is 0.
    """
    return _token_mean(txt_embeds, sub_instr_masks)


def encode_imaginations_transformer(
    params: Params,
    imagine_feats: jax.Array,
    imagine_masks: jax.Array,
    *,
    num_heads: int,
    max_len: int,
    hidden_dropout: float = 0.0,
    attn_dropout: float = 0.0,
    rng: jax.Array | None = None,
) -> jax.Array:
    """`ImagineEmbeddings` (no bypass): (B, K, D) features + (B, K) masks -> (B, K, H) tokens.

    x = feats + position[:K] + type[0]  (on the RAW features, so D must equal H), then
    dropout(LN(pano_img_linear(x))), a BERT encoder with the imagination mask (padded / 'False'
    slots are keys of weight ~0 but their rows are still computed), dropout(LN(x)).
    The original asserts K < max_imagination_len; K is a static shape here, so this is a Python check.
    """
    num = imagine_feats.shape[1]
    if num >= max_len:
        raise DataError(f"{num} imagination slots per instruction: the imagination encoder allows < {max_len} "
                        "(max_imagination_len)")
    p = params["imagination_encoder"]
    r1, r_enc, r2 = layers.split_rng(rng, 3)
    x = imagine_feats + p["position"]["embedding"][:num] + params["imagination_type_embedding"]["embedding"][0]
    x = layers.layer_norm(p["pano_image_norm"], layers.dense(p["pano_image"], x))
    x = layers.dropout(x, hidden_dropout, r1)
    x = layers.bert_encoder(p["pano_encoder"], x, imagine_masks, num_heads, hidden_dropout=hidden_dropout,
                            attn_dropout=attn_dropout, rng=r_enc)
    return layers.dropout(layers.layer_norm(p["norm"], x), hidden_dropout, r2)


def encoder_param_table(feat_size: int, hidden_size: int, intermediate_size: int, num_layers: int,
                        max_len: int) -> list[PT.Tensor]:
    """The rows of the original's `ImagineEmbeddings` encoder (the type embedding is `param_table`'s)."""
    ie, src = ("imagination_encoder",), "imagine_embeddings"
    rows = [
        *PT.embedding(f"{src}.position_embeddings", ie + ("position",), max_len, hidden_size),
        *PT.layer_norm(f"{src}.layer_norm", ie + ("norm",), hidden_size),
        *PT.linear(f"{src}.pano_img_linear", ie + ("pano_image",), feat_size, hidden_size),
        *PT.layer_norm(f"{src}.pano_img_layer_norm", ie + ("pano_image_norm",), hidden_size),
    ]
    for n in range(num_layers):
        rows += PT.bert_layer(f"{src}.pano_encoder.layer.{n}", ie + ("pano_encoder", n), hidden_size,
                              intermediate_size)
    return rows


def align_imaginations(
    params: Params,
    txt_embeds: jax.Array,
    imagine_embeds: jax.Array,
    imagine_masks: jax.Array,
    np_token_counts: jax.Array,
    *,
    loss_type: str = "cosine",
    detach_text: bool = True,
    project_all: bool = False,
    temperature: float = INFONCE_TEMPERATURE,
    rng: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """The official `'align_with_contrastive_loss'` mode.

    Args:
      txt_embeds: (B, L, H) language output.
      imagine_embeds: (B, K, H) output of `embed_imaginations`.
      imagine_masks: (B, K) bool, flag == 'True'.
      np_token_counts: (B, K, L) int, how often token l is gathered for imagination k
        (see `noun_phrase_token_counts`); all-zero rows for 'False' flags.
      loss_type: 'cosine' (paper eq. 2), 'infonce' (negatives: other items' noun-phrase means)
        or 'none' (project, no loss).
      detach_text: stop the gradient into the text (`--fix_lang_inside_cosine_model`, R2R).
      project_all: project every 'True' imagination, also those without noun phrases
        (the official code leaves those unprojected).
    Returns:
      aligned imagination embeddings (B, K, H) and the scalar loss (unweighted).
    """
    has_tokens = (jnp.sum(np_token_counts, axis=-1) > 0) & imagine_masks
    projected = imagine_masks if project_all else has_tokens
    b, k, h = imagine_embeds.shape
    # The original applies dropout per slot in a Python loop; independent masks per slot are the same law.
    proj = imagination_mlp(params["imagination_mlp"], imagine_embeds, rng=rng)
    aligned = jnp.where(projected[..., None], proj, imagine_embeds)

    text = jax.lax.stop_gradient(txt_embeds) if detach_text else txt_embeds
    anchors = noun_phrase_anchors(text, np_token_counts)
    n_terms = jnp.sum(has_tokens)
    if loss_type == "none":
        loss = jnp.zeros((), imagine_embeds.dtype)
    elif loss_type == "cosine":
        terms = 1.0 - _cosine(proj, anchors)
        loss = jnp.sum(jnp.where(has_tokens, terms, 0.0)) / jnp.maximum(n_terms, 1)
    elif loss_type == "infonce":
        loss = _infonce_loss(proj, anchors, has_tokens, temperature)
    else:
        raise ValueError(f"unknown alignment loss_type {loss_type!r} (cosine | infonce | none)")
    return aligned, loss


def _infonce_loss(
    proj: jax.Array, anchors: jax.Array, valid: jax.Array, temperature: float
) -> jax.Array:
    """CE over cos/τ of each projection against [its anchor] + the anchors of OTHER batch items."""
    b, k, h = proj.shape
    p = proj.reshape(b * k, h)
    a = anchors.reshape(b * k, h)
    v = valid.reshape(b * k)
    item = jnp.repeat(jnp.arange(b), k)
    sims = _cosine(p[:, None, :], a[None, :, :]) / temperature  # (BK, BK)
    positive = jnp.diagonal(sims)
    negative_ok = v[None, :] & (item[None, :] != item[:, None])
    neg = jnp.where(negative_ok, sims, -jnp.inf)
    logits = jnp.concatenate([positive[:, None], neg], axis=1)
    ce = -positive + jax.nn.logsumexp(logits, axis=1)
    return jnp.sum(jnp.where(v, ce, 0.0)) / jnp.maximum(jnp.sum(v), 1)


def reverie_token_counts(txt_masks: np.ndarray) -> np.ndarray:
    """REVERIE: one goal imagination per instruction, aligned to the mean of all valid tokens."""
    return np.asarray(txt_masks, dtype=np.int32)[:, None, :]


def noun_phrase_token_counts(
    noun_phrase_segs: Sequence[Sequence[Sequence[Sequence[int]]]],
    flags: Sequence[Sequence[str | bool]],
    num_tokens: int,
    num_imaginations: int,
) -> np.ndarray:
    """Host-side: (B, K, L) counts of noun-phrase tokens per sub-instruction, 'True' flags only.

    noun_phrase_segs[b][k] is a list of inclusive [start, end] token spans ([CLS] = 0).
    """
    counts = np.zeros((len(flags), num_imaginations, num_tokens), np.int32)
    for b, (segs_b, flags_b) in enumerate(zip(noun_phrase_segs, flags)):
        for k, (segs, flag) in enumerate(zip(segs_b, flags_b)):
            if k >= num_imaginations or not _flag_true(flag):
                continue
            for start, end in segs:
                if not (0 <= start <= end < num_tokens):
                    raise ValueError(
                        f"item {b}, sub-instruction {k}: noun-phrase span [{start}, {end}] is outside "
                        f"the {num_tokens} instruction tokens"
                    )
                counts[b, k, start : end + 1] += 1
    return counts


def _flag_true(flag: str | bool) -> bool:
    # The official flags are the strings 'True' / 'False'.
    if isinstance(flag, str):
        if flag not in ("True", "False"):
            raise ValueError(f"imagination flag must be 'True' or 'False', got {flag!r}")
        return flag == "True"
    return bool(flag)


def param_table(feat_size: int, hidden_size: int, mlp_hidden: int = 512, *, mlp: bool = True) -> list[PT.Tensor]:
    """The new parameters of VLN-Imagine (HF init N(0, 0.02), as in the official finetuning): the
    imagination type embedding and, with `mlp`, the bias-free 3-layer alignment MLP."""
    rows = PT.embedding("imagine_embeddings.type_embedding", ("imagination_type_embedding",), 1, hidden_size)
    if mlp:
        src, dst = "contrastive_alignment_model.image_proj", ("imagination_mlp",)
        rows += [
            *PT.linear(f"{src}.fc1", dst + ("fc1",), feat_size, mlp_hidden, bias=False),
            *PT.linear(f"{src}.fc2", dst + ("fc2",), mlp_hidden, mlp_hidden, bias=False),
            *PT.linear(f"{src}.fc3", dst + ("fc3",), mlp_hidden, hidden_size, bias=False),
        ]
    return rows
