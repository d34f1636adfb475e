"""Pure-function building blocks shared by DUET, HAMT and the imagination encoder.

Every function takes a params dict and arrays and returns arrays. Parameter layouts:
  dense       {'kernel': (in, out), 'bias': (out,)}   ('bias' absent for bias-free layers)
  layer_norm  {'scale': (d,), 'bias': (d,)}
  embedding   {'embedding': (n, d)}
  attention   {'query', 'key', 'value': dense, 'output': dense, 'output_norm': layer_norm}   (BERT)
  ffn         {'intermediate': dense, 'output': dense, 'output_norm': layer_norm}             (BERT)

Dropout: every function takes an optional `rng`. With `rng=None` the function is deterministic
(evaluation mode, as `model.eval()` in the original code); with a key, dropout is applied as in
training. Branching on `rng is None` is Python-level (static), never on array values.
"""
from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp

Params = dict[str, Any]

BERT_LN_EPS = 1e-12
# The original BERT code adds (1 - mask) * -10000 to the attention scores, not -inf.
BERT_MASK_VALUE = -10000.0


# ----------------------------------------------------------------------------- randomness


def split_rng(rng: jax.Array | None, n: int) -> list[jax.Array | None]:
    """`n` independent keys, or `n` Nones in deterministic mode."""
    if rng is None:
        return [None] * n
    return list(jax.random.split(rng, n))


def _fmix32(h: jax.Array) -> jax.Array:
    """MurmurHash3's 32-bit finalizer: a bijection of uint32 with full avalanche."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def keyed_bits(rng: jax.Array, shape: Sequence[int]) -> jax.Array:
    """32 pseudo-random bits per element of ``shape`` from a PRNG key: a counter hash keyed by the
    key's two words (Weyl step + fmix32, xor the second word, fmix32).

    An element's bits depend on its coordinates, not on the shape: the last two axes enter as
    ``row * 2**16 + column`` and the leading axes' flat index is hashed into the key. So a prefix
    crop along the last two axes keeps the kept elements' bits: a cropped GraphMap encoder in training
    draws the full-width encoder's dropout masks (agents/duet_agent.py, ``map_width_cap``).

    Why not ``jax.random.bits``: threefry costs 11-18 ns per element on XLA:CPU and dropout draws
    ~90 M of them per full-size DUET train rollout (seconds per step); this costs about
    1 ns. The bits are only used for dropout masks (Bernoulli at a fixed rate), where a keyed hash
    of the element index is as good as a cipher; keys still come from ``jax.random.split`` / fold_in,
    so streams of different keys are independent and everything stays a pure function of the key.
    """
    shape = tuple(int(d) for d in shape)
    data = jax.random.key_data(rng) if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key) else rng
    words = jnp.asarray(data).astype(jnp.uint32).reshape(-1)
    k0, k1 = words[0], words[-1] ^ jnp.uint32(0x5BD1E995)
    if len(shape) < 2:
        if shape and shape[0] >= 2**32:
            raise ValueError(f"keyed_bits: {shape[0]} elements exceed the 32-bit counter")
        counter = jax.lax.iota(jnp.uint32, shape[0]) if shape else jnp.zeros((), jnp.uint32)
    else:
        if shape[-2] > 2**16 or shape[-1] > 2**16:
            raise ValueError(f"keyed_bits: the last two axes of {shape} must each be <= 65536")
        lead = shape[:-2]
        n_lead = 1
        for d in lead:
            n_lead *= d
        if n_lead >= 2**32:
            raise ValueError(f"keyed_bits: the leading axes of {shape} exceed the 32-bit counter")
        rows = jax.lax.broadcasted_iota(jnp.uint32, shape, len(shape) - 2)
        cols = jax.lax.broadcasted_iota(jnp.uint32, shape, len(shape) - 1)
        counter = (rows << 16) | cols
        if lead:
            slab = jax.lax.iota(jnp.uint32, n_lead).reshape(lead + (1, 1))
            k0 = _fmix32(slab * jnp.uint32(0x27D4EB2F) + k0)
    return _fmix32(_fmix32(counter * jnp.uint32(0x9E3779B9) + k0) ^ k1)


def dropout(x: jax.Array, rate: float, rng: jax.Array | None) -> jax.Array:
    """Inverted dropout as torch.nn.Dropout; identity when `rng` is None or rate is 0.

    Each element is kept with probability 1 - rate (to 2^-32) from :func:`keyed_bits`."""
    if rng is None or rate <= 0.0:
        return x
    if not 0.0 < rate < 1.0:
        raise ValueError(f"dropout rate must be in [0, 1), got {rate}")
    threshold = jnp.uint32(min(int(round((1.0 - rate) * 2.0**32)), 2**32 - 1))
    keep = keyed_bits(rng, x.shape) < threshold
    return jnp.where(keep, x / (1.0 - rate), jnp.zeros_like(x))


# ----------------------------------------------------------------------------- primitives


@jax.custom_vjp
def _matmul(x: jax.Array, w: jax.Array) -> jax.Array:
    """``x @ w`` (x: (..., K), w: (K, N)) whose backward first materializes the output cotangent.

    Why: under a gradient XLA:CPU otherwise fuses the sum of an activation's cotangents (every use
    of it, plus the layer-norm / dropout backward it passes through) into the transposed copy that
    feeds the weight-gradient matmul; that fusion reads a dozen (T, H) arrays column-wise, cache miss
    after cache miss (25-65 ms for one 320 x 768 panorama cotangent in the full-size DUET train
    step, ~1.5 s per step in all). The optimization barrier makes XLA write the sum row-wise first;
    the transpose of the finished array is then cheap. Values are those of autodiff's ``x @ w``; as
    autodiff, nothing is computed for an input without a gradient (symbolic zeros: the view
    features entering the first layers)."""
    return jnp.matmul(x, w)


def _matmul_fwd(x, w):
    # each residual only where the other input's cotangent needs it (None: no gradient wanted)
    return jnp.matmul(x.value, w.value), (x.value if w.perturbed else None, w.value if x.perturbed else None)


def _matmul_bwd(res, g):
    x, w = res
    g = jax.lax.optimization_barrier(g)
    dx = None if w is None else jnp.matmul(g, w.T)
    dw = None if x is None else jnp.matmul(x.reshape(-1, x.shape[-1]).T, g.reshape(-1, g.shape[-1]))
    return dx, dw


_matmul.defvjp(_matmul_fwd, _matmul_bwd, symbolic_zeros=True)


def dense(p: Params, x: jax.Array) -> jax.Array:
    kernel = p["kernel"]
    # the matmul runs in the weights' dtype (mixed precision: bf16 weights multiply a float32 activation
    # in bf16 instead of promoting the product to float32); a no-op when they agree, as in float32 runs.
    # One dtype is also what the custom backward needs: its cotangents then have the primals' dtypes
    if x.dtype != kernel.dtype and jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(kernel.dtype)
    custom = x.ndim >= 2 and kernel.ndim == 2 and x.dtype == kernel.dtype
    y = _matmul(x, kernel) if custom else jnp.matmul(x, kernel)
    if "bias" in p:
        y = y + p["bias"]
    return y


def layer_norm(p: Params, x: jax.Array, eps: float = BERT_LN_EPS) -> jax.Array:
    """torch.nn.LayerNorm over the last axis (biased variance)."""
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + eps) * p["scale"] + p["bias"]


def embed(p: Params, ids: jax.Array) -> jax.Array:
    return jnp.take(p["embedding"], ids, axis=0)


def gelu(x: jax.Array) -> jax.Array:
    """The exact (erf) GELU that BERT, DUET and HAMT use."""
    return jax.nn.gelu(x, approximate=False)


def extended_attention_mask(mask: jax.Array, dtype=jnp.float32) -> jax.Array:
    """(B, L) validity mask -> (B, 1, 1, L) additive mask (1 - m) * -10000."""
    return (1.0 - mask.astype(dtype))[:, None, None, :] * BERT_MASK_VALUE


def key_padding_mask(mask: jax.Array, dtype=jnp.float32) -> jax.Array:
    """(B, L) validity mask -> (B, 1, 1, L) additive mask with -inf on padded keys (torch MHA)."""
    return jnp.where(mask, 0.0, -jnp.inf).astype(dtype)[:, None, None, :]


# ----------------------------------------------------------------------------- attention


def split_heads(x: jax.Array, num_heads: int) -> jax.Array:
    """(B, L, H) -> (B, heads, L, H / heads)."""
    b, l, h = x.shape
    return x.reshape(b, l, num_heads, h // num_heads).transpose(0, 2, 1, 3)


def merge_heads(x: jax.Array) -> jax.Array:
    """(B, heads, L, d) -> (B, L, heads * d)."""
    b, n, l, d = x.shape
    return x.transpose(0, 2, 1, 3).reshape(b, l, n * d)


def attention_probs(
    q: jax.Array, k: jax.Array, additive_mask: jax.Array | None
) -> jax.Array:
    """softmax(q k^T / sqrt(d) + mask) for per-head q (B, n, Lq, d), k (B, n, Lk, d)."""
    scores = jnp.einsum("bnqd,bnkd->bnqk", q, k) / jnp.sqrt(jnp.asarray(q.shape[-1], q.dtype))
    if additive_mask is not None:
        scores = scores + additive_mask
    return jax.nn.softmax(scores, axis=-1)


def multi_head_context(
    p: Params,
    x: jax.Array,
    context: jax.Array,
    additive_mask: jax.Array | None,
    num_heads: int,
    *,
    attn_dropout: float = 0.0,
    rng: jax.Array | None = None,
    kv: tuple[jax.Array, jax.Array] | None = None,
    return_probs: bool = False,
):
    """BERT self/cross attention core: returns the merged context layer (B, Lq, H).

    `kv` lets a caller pass keys/values already split into heads (they depend only on the
    context, which DUET keeps fixed through an episode). `return_probs` (static): also return the
    attention probabilities (B, heads, Lq, Lk), the softmax before attention dropout; without it the
    traced computation is exactly the one returning the context alone.
    """
    q = split_heads(dense(p["query"], x), num_heads)
    if kv is None:
        kv = attention_kv(p, context, num_heads)
    k, v = kv
    probs = attention_probs(q, k, additive_mask)
    # the probabilities in the values' dtype (a float32 mask promotes the scores; no-op in float32 runs)
    weights = dropout(probs, attn_dropout, rng).astype(v.dtype)
    out = merge_heads(jnp.einsum("bnqk,bnkd->bnqd", weights, v))
    return (out, probs) if return_probs else out


def attention_kv(p: Params, context: jax.Array, num_heads: int) -> tuple[jax.Array, jax.Array]:
    return split_heads(dense(p["key"], context), num_heads), split_heads(
        dense(p["value"], context), num_heads
    )


def bert_attention(
    p: Params,
    x: jax.Array,
    context: jax.Array,
    additive_mask: jax.Array | None,
    num_heads: int,
    *,
    hidden_dropout: float = 0.0,
    attn_dropout: float = 0.0,
    rng: jax.Array | None = None,
    eps: float = BERT_LN_EPS,
    kv: tuple[jax.Array, jax.Array] | None = None,
    return_probs: bool = False,
):
    """BertAttention / BertXAttention: LN(dense(attn(x, context)) + x), post-LN.

    `return_probs` (static): (output, attention probabilities (B, heads, Lq, Lk)) instead of the output."""
    r_attn, r_out = split_rng(rng, 2)
    ctx = multi_head_context(
        p, x, context, additive_mask, num_heads, attn_dropout=attn_dropout, rng=r_attn, kv=kv,
        return_probs=return_probs,
    )
    if return_probs:
        ctx, probs = ctx
    out = layer_norm(p["output_norm"], dropout(dense(p["output"], ctx), hidden_dropout, r_out) + x, eps)
    return (out, probs) if return_probs else out


def bert_ffn(
    p: Params,
    x: jax.Array,
    *,
    hidden_dropout: float = 0.0,
    rng: jax.Array | None = None,
    eps: float = BERT_LN_EPS,
) -> jax.Array:
    """BertIntermediate + BertOutput: LN(dense(gelu(dense(x))) + x)."""
    h = gelu(dense(p["intermediate"], x))
    return layer_norm(p["output_norm"], dropout(dense(p["output"], h), hidden_dropout, rng) + x, eps)


def bert_layer(
    p: Params,
    x: jax.Array,
    additive_mask: jax.Array | None,
    num_heads: int,
    *,
    hidden_dropout: float = 0.0,
    attn_dropout: float = 0.0,
    rng: jax.Array | None = None,
) -> jax.Array:
    """One post-LN BERT layer: {'attention': attention, 'ffn': ffn}."""
    r_att, r_ffn = split_rng(rng, 2)
    h = bert_attention(
        p["attention"], x, x, additive_mask, num_heads,
        hidden_dropout=hidden_dropout, attn_dropout=attn_dropout, rng=r_att,
    )
    return bert_ffn(p["ffn"], h, hidden_dropout=hidden_dropout, rng=r_ffn)


def bert_encoder(
    layers: Sequence[Params],
    x: jax.Array,
    mask: jax.Array,
    num_heads: int,
    *,
    hidden_dropout: float = 0.0,
    attn_dropout: float = 0.0,
    rng: jax.Array | None = None,
) -> jax.Array:
    """A stack of BERT layers with the (1 - m) * -10000 mask of a (B, L) validity mask."""
    additive = extended_attention_mask(mask, x.dtype)
    for p, r in zip(layers, split_rng(rng, len(layers))):
        x = bert_layer(
            p, x, additive, num_heads, hidden_dropout=hidden_dropout, attn_dropout=attn_dropout, rng=r
        )
    return x


def classification_head(p: Params, x: jax.Array, eps: float = BERT_LN_EPS) -> jax.Array:
    """ClsPrediction: Linear(H, H) -> ReLU -> LayerNorm -> Linear(H, 1); returns (..., 1)."""
    h = layer_norm(p["norm"], jax.nn.relu(dense(p["dense"], x)), eps)
    return dense(p["out"], h)
