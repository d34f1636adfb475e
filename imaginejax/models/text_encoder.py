"""The text encoder: BERT embeddings + N post-LN BERT layers (DUET `'language'` mode, HAMT's language stream).

params = {'text_embeddings': {'word', 'position', 'token_type': embedding, 'norm': layer_norm},
          'text_encoder': [bert_layer, ...]}
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from imaginejax.models import layers
from imaginejax.models import param_table as PT
from imaginejax.models.layers import Params


def text_embeddings(
    p: Params,
    txt_ids: jax.Array,
    *,
    token_type_ids: jax.Array | None = None,
    hidden_dropout: float = 0.0,
    rng: jax.Array | None = None,
) -> jax.Array:
    """word + position(arange L) + token type (0 unless given) -> LayerNorm(1e-12) -> dropout."""
    length = txt_ids.shape[-1]
    if token_type_ids is None:
        token_type_ids = jnp.zeros_like(txt_ids)
    x = (
        layers.embed(p["word"], txt_ids)
        + p["position"]["embedding"][:length]
        + layers.embed(p["token_type"], token_type_ids)
    )
    return layers.dropout(layers.layer_norm(p["norm"], x), hidden_dropout, rng)


def encode_text(
    params: Params,
    txt_ids: jax.Array,
    txt_masks: jax.Array,
    *,
    num_heads: int,
    hidden_dropout: float = 0.0,
    attn_dropout: float = 0.0,
    rng: jax.Array | None = None,
) -> jax.Array:
    """(B, L) token ids + validity mask -> (B, L, H) contextual text embeddings."""
    r_emb, r_enc = layers.split_rng(rng, 2)
    x = text_embeddings(params["text_embeddings"], txt_ids, hidden_dropout=hidden_dropout, rng=r_emb)
    return layers.bert_encoder(
        params["text_encoder"], x, txt_masks, num_heads,
        hidden_dropout=hidden_dropout, attn_dropout=attn_dropout, rng=r_enc,
    )


def param_table(layer_source: str, *, vocab_size: int, hidden_size: int, intermediate_size: int,
                num_layers: int, max_position_embeddings: int = 512, type_vocab_size: int = 2,
                padding_idx: int | None = None) -> list[PT.Tensor]:
    """The rows of the BERT embeddings (torch `embeddings.*`) and the N layers (`{layer_source}.{n}.*`)."""
    rows = PT.bert_embeddings("embeddings", ("text_embeddings",), vocab_size, max_position_embeddings,
                              type_vocab_size, hidden_size, padding_idx=padding_idx)
    for n in range(num_layers):
        rows += PT.bert_layer(f"{layer_source}.{n}", ("text_encoder", n), hidden_size, intermediate_size)
    return rows
