"""Imaginations as pivots between language and observations (paper §5, Figures 4-6), for DUET.

DUET's cross-modal ("x-") layers update only the visual stream (``use_lang2visn_attn=False``): in each
layer the visual tokens (the viewpoint's [stop] + panorama views for the fine scale, the GraphMap nodes
for the coarse scale) attend to the episode context cat(text tokens, imagination tokens), then to each
other. The text and imagination tokens are never queries. This module recomputes, for given params and
navigation inputs, the attention probabilities of these layers and derives the two relations the paper
inspects. Everything returns arrays; the notebook ``notebooks/04_attention_pivots.py`` and the
``imaginejax analyze attention`` command are thin wrappers.

Recomputed attention (real, what the model computes)
  ``CrossModalAttention.cross`` (layers, B, heads, Lq, L + K): softmax over the context of the
  cross-attention of every visual query; columns [0, L) are the text tokens, [L, L + K) the imaginations.
  ``CrossModalAttention.self_attention`` (layers, B, heads, Lq, Lq): the visual self-attention that follows.
  The layer loop is re-implemented here from the shared primitives of ``imaginejax.models.layers``
  (``dense``, ``split_heads``, ``attention_kv``, ``attention_probs``, ``merge_heads``, ``layer_norm``,
  ``bert_ffn``) in evaluation mode; its output equals ``duet.encode_viewpoint`` /
  ``duet.encode_graph_map`` exactly (tested).

Relation 1, sub-instruction <-> its imagination: ``imagination_text_attention``
  Since the text stream is fixed, the text <-> imagination relation is measured through each x-layer's
  cross-attention projections: imagination token k is used as a query with that layer's query projection
  and attends over the TEXT keys (the layer's key projection of the text tokens), per head:

      P[l, b, h, k, t] = softmax_t( <W_q^{l,h} imag_k + b_q, W_k^{l,h} txt_t + b_k> / sqrt(d_head)
                                    + (1 - txt_mask_t) * -10000 )

  i.e. the distribution a visual token equal to imagination k would put on the words in layer l, head h
  (in layer 0 exactly its real cross-attention restricted to the text columns and renormalised; tested).
  ``sub_instruction_attention`` sums P over the tokens of sub-instruction k (its inclusive FG-R2R span):
  "how strongly a sub-instruction's tokens are attended by its imagination" (``mass``), and divides by the
  share of valid text tokens the span holds (``lift``: 1 = no preference, > 1 = the imagination prefers
  its own sub-instruction).

Relation 2, imagination <-> observation views: ``imagination_view_attention``
  The real cross-attention column of imagination k: how much attention each visual token pays to
  imagination k (``received``, (layers, B, heads, K, Lq), 0 on padded queries), and the same column
  normalised over the valid visual tokens (``share``: which views attend to that imagination, summing to
  1 over views). DUET's imaginations are never queries, so "the views an imagination attends to" is read
  as the views that attend to it. Evaluated at the step the imagination's referent is first visible, its
  top-k views answer "which observation views that imagination attends to". The referent of
  sub-instruction k is the last viewpoint of its FG-R2R ``chunk_view`` span (``referent_viewpoints``);
  it is first visible at the first step it is a navigable candidate of the panorama
  (``first_visible_step``). The same column of the coarse-scale encoder gives the GraphMap nodes.

Whole runs: ``analyze_pivots`` evaluates both relations on a ``recorded.RecordedRun`` (both scales,
every imagination, its referent step) and ``pivot_tables`` turns the result into JSON-ready top-k rows.

Ranking: ``top_k`` returns the k largest entries of the last axis among valid ones (values, indices,
valid), so a table of top tokens / views per head is one call.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from imaginejax.models import duet, layers
from imaginejax.models.layers import Params

__all__ = [
    "CrossModalAttention",
    "cross_modal_attention",
    "viewpoint_attention",
    "graph_map_attention",
    "imagination_text_attention",
    "sub_instruction_token_masks",
    "sub_instruction_attention",
    "imagination_view_attention",
    "top_k",
    "referent_viewpoints",
    "even_chunk_view",
    "first_visible_step",
    "Pivots",
    "analyze_pivots",
    "pivot_tables",
]


@dataclasses.dataclass(frozen=True)
class CrossModalAttention:
    """The attention of one cross-modal encoder (fine or coarse scale) for one navigation step."""

    output: jax.Array   # (B, Lq, H) the encoder output (= duet.encode_viewpoint / encode_graph_map)
    cross: jax.Array    # (layers, B, heads, Lq, L + K) visual queries over cat(text, imaginations)
    self_attention: jax.Array  # (layers, B, heads, Lq, Lq) visual self-attention (after the cross-attention)


jax.tree_util.register_dataclass(CrossModalAttention, data_fields=["output", "cross", "self_attention"], meta_fields=[])


def _attention_with_probs(p: Params, x, context, additive_mask, num_heads: int, eps: float):
    """``layers.bert_attention`` in evaluation mode, also returning the per-head probabilities."""
    q = layers.split_heads(layers.dense(p["query"], x), num_heads)
    k, v = layers.attention_kv(p, context, num_heads)
    probs = layers.attention_probs(q, k, additive_mask)
    ctx = layers.merge_heads(jnp.einsum("bnqk,bnkd->bnqd", probs, v))
    out = layers.layer_norm(p["output_norm"], layers.dense(p["output"], ctx) + x, eps)
    return out, probs


def cross_modal_attention(
    layer_params: Sequence[Params],
    visn: jax.Array,
    ctx: duet.EpisodeContext,
    visn_additive_mask: jax.Array,
    config: duet.DuetConfig,
) -> CrossModalAttention:
    """The x-layer loop of ``duet._cross_modal_encoder`` (evaluation mode) with every attention map.

    visn (B, Lq, H) the embedded visual tokens; ctx the episode context; visn_additive_mask the
    (B, 1 or heads, Lq or 1, Lq) additive mask of the visual self-attention (with graph sprels for the
    coarse scale).
    """
    heads = config.num_attention_heads
    eps = layers.BERT_LN_EPS
    cross, self_ = [], []
    for p in layer_params:
        h, c = _attention_with_probs(p["cross_attention"], visn, ctx.tokens, ctx.additive_mask, heads, eps)
        h, s = _attention_with_probs(p["self_attention"], h, h, visn_additive_mask, heads, eps)
        visn = layers.bert_ffn(p["ffn"], h)
        cross.append(c)
        self_.append(jnp.broadcast_to(s, (visn.shape[0], heads, visn.shape[1], visn.shape[1])))
    return CrossModalAttention(visn, jnp.stack(cross), jnp.stack(self_))


def viewpoint_attention(params: Params, ctx: duet.EpisodeContext, vp_img_embeds, vp_pos_fts, vp_masks,
                        config: duet.DuetConfig) -> CrossModalAttention:
    """Fine scale: the inputs of ``duet.encode_viewpoint`` -> its output and attention maps."""
    p = params["local_encoder"]
    x = vp_img_embeds + layers.layer_norm(p["vp_pos_norm"], layers.dense(p["vp_pos_linear"], vp_pos_fts))
    mask = layers.extended_attention_mask(vp_masks, x.dtype)
    return cross_modal_attention(p["layers"], x, ctx, mask, config)


def graph_map_attention(params: Params, ctx: duet.EpisodeContext, gmap_img_embeds, gmap_step_ids, gmap_pos_fts,
                        gmap_masks, gmap_pair_dists, config: duet.DuetConfig) -> CrossModalAttention:
    """Coarse scale: the inputs of ``duet.encode_graph_map`` -> its output and attention maps."""
    p = params["global_encoder"]
    x = (
        gmap_img_embeds
        + layers.embed(p["gmap_step"], gmap_step_ids)
        + layers.layer_norm(p["gmap_pos_norm"], layers.dense(p["gmap_pos_linear"], gmap_pos_fts))
    )
    mask = layers.extended_attention_mask(gmap_masks, x.dtype)
    if config.graph_sprels:
        mask = mask + layers.dense(p["sprel"], gmap_pair_dists[..., None])[..., 0][:, None]
    return cross_modal_attention(p["layers"], x, ctx, mask, config)


# ----------------------------------------------------------------------------- relation 1: text


def imagination_text_attention(
    layer_params: Sequence[Params],
    txt_embeds: jax.Array,
    txt_masks: jax.Array,
    imagine_embeds: jax.Array,
    config: duet.DuetConfig,
) -> jax.Array:
    """(layers, B, heads, K, L): imagination k as a query of layer l's cross-attention over the text keys.

    ``layer_params`` is an encoder's x-layer list (``params['local_encoder']['layers']`` or
    ``params['global_encoder']['layers']``); ``imagine_embeds`` the aligned imagination tokens of the
    episode context. Padded text tokens get the model's -10000 additive mask.
    """
    heads = config.num_attention_heads
    mask = layers.extended_attention_mask(txt_masks, txt_embeds.dtype)
    out = []
    for p in layer_params:
        att = p["cross_attention"]
        q = layers.split_heads(layers.dense(att["query"], imagine_embeds), heads)
        k = layers.split_heads(layers.dense(att["key"], txt_embeds), heads)
        out.append(layers.attention_probs(q, k, mask))
    return jnp.stack(out)


def sub_instruction_token_masks(sub_instr_segs: Sequence[Sequence[Sequence[int]]], num_tokens: int,
                                num_imaginations: int) -> np.ndarray:
    """Host-side: (B, K, L) bool, token t belongs to sub-instruction k (inclusive [start, end] spans).

    Imagination slot k is the imagination of sub-instruction k (the R2R-Imagine flags are per
    sub-instruction, and the imagination tensor is laid out in flag order). Spans past ``num_tokens``
    raise: a segmentation of another tokenisation would silently measure the wrong words.
    """
    masks = np.zeros((len(sub_instr_segs), num_imaginations, num_tokens), bool)
    for b, segs in enumerate(sub_instr_segs):
        for k, seg in enumerate(segs):
            if k >= num_imaginations:
                break
            start, end = int(seg[0]), int(seg[1])
            if not 0 <= start <= end < num_tokens:
                raise ValueError(f"sub_instr_segs[{b}][{k}] = {list(seg)} is outside the {num_tokens} text tokens")
            masks[b, k, start:end + 1] = True
    return masks


def sub_instruction_attention(probs: jax.Array, span_masks, txt_masks) -> dict[str, jax.Array]:
    """How strongly each sub-instruction's tokens are attended by its imagination, per layer and head.

    probs (layers, B, heads, K, L) from ``imagination_text_attention``; span_masks (B, K, L) from
    ``sub_instruction_token_masks``; txt_masks (B, L). Returns
      mass (layers, B, heads, K): attention mass of imagination k on the tokens of sub-instruction k;
      chance (B, K): the mass a uniform distribution over the valid tokens would put there;
      lift (layers, B, heads, K): mass / chance (0 where the span is empty).
    """
    span = jnp.asarray(span_masks) & jnp.asarray(txt_masks)[:, None, :]
    mass = jnp.einsum("nbhkl,bkl->nbhk", probs, span.astype(probs.dtype))
    n_valid = jnp.sum(jnp.asarray(txt_masks), axis=-1).astype(probs.dtype)            # (B,)
    chance = jnp.sum(span, axis=-1).astype(probs.dtype) / jnp.maximum(n_valid, 1.0)[:, None]
    c = chance[:, None, :]                                                           # (B, 1, K)
    lift = jnp.where(c > 0, mass / jnp.where(c > 0, c, 1.0), 0.0)
    return {"mass": mass, "chance": chance, "lift": lift}


# ----------------------------------------------------------------------------- relation 2: views


def imagination_view_attention(attn: CrossModalAttention, num_text_tokens: int, visn_masks) -> dict[str, jax.Array]:
    """Which visual tokens attend to each imagination, per layer and head.

    attn from ``viewpoint_attention`` / ``graph_map_attention``; num_text_tokens L (the imaginations are
    context columns L..L+K-1); visn_masks (B, Lq) valid visual tokens. Returns
      received (layers, B, heads, K, Lq): cross-attention probability of query q on imagination k;
      share (layers, B, heads, K, Lq): ``received`` normalised over the valid queries.
    """
    received = jnp.swapaxes(attn.cross[..., num_text_tokens:], -1, -2)                 # (n, B, h, K, Lq)
    valid = jnp.asarray(visn_masks)[None, :, None, None, :]
    received = jnp.where(valid, received, 0.0)
    total = jnp.sum(received, axis=-1, keepdims=True)
    share = received / jnp.where(total > 0, total, 1.0)
    return {"received": received, "share": share}


# ----------------------------------------------------------------------------- ranking and referents


def top_k(scores: jax.Array, k: int, valid=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The k largest entries of the last axis among the valid ones, best first.

    Returns (values, indices, ok) of shape scores.shape[:-1] + (k,); ``ok`` is False for ranks beyond the
    number of valid entries (their index is meaningless). Ties keep the lower index first.
    """
    s = np.asarray(scores, np.float64)
    if valid is None:
        valid = np.ones(s.shape, bool)
    valid = np.broadcast_to(np.asarray(valid, bool), s.shape)
    if k > s.shape[-1]:
        raise ValueError(f"top_k: k={k} is larger than the {s.shape[-1]} entries of the last axis")
    keyed = np.where(valid, s, -np.inf)
    order = np.argsort(-keyed, axis=-1, kind="stable")[..., :k]
    values = np.take_along_axis(keyed, order, axis=-1)
    ok = np.take_along_axis(valid, order, axis=-1)
    return values, order, ok


def referent_viewpoints(path: Sequence[str], chunk_view: Sequence[Sequence[int]]) -> list[str]:
    """The viewpoint each sub-instruction leads to: FG-R2R ``chunk_view`` spans are 1-based inclusive
    [start, end] indices into the ground-truth path; the referent of sub-instruction k is path[end - 1]."""
    out = []
    for k, span in enumerate(chunk_view):
        end = int(span[1])
        if not 1 <= end <= len(path):
            raise ValueError(f"chunk_view[{k}] = {list(span)} is outside the {len(path)}-viewpoint path")
        out.append(path[end - 1])
    return out


def even_chunk_view(path_len: int, num_sub_instructions: int) -> list[list[int]]:
    """A ``chunk_view`` for data without FG-R2R's alignment (e.g. synthetic episodes): the path steps
    1..path_len split into ``num_sub_instructions`` consecutive, equally long (up to rounding) spans that
    share their boundary viewpoint, as FG-R2R's spans do. Sub-instruction k ends at viewpoint
    round((k + 1) * (path_len - 1) / n) + 1."""
    if path_len < 1 or num_sub_instructions < 1:
        raise ValueError(f"even_chunk_view: need path_len >= 1 and >= 1 sub-instruction, got {path_len}, "
                         f"{num_sub_instructions}")
    ends = [int(round((k + 1) * (path_len - 1) / num_sub_instructions)) + 1 for k in range(num_sub_instructions)]
    starts = [1] + ends[:-1]
    return [[s, e] for s, e in zip(starts, ends)]


def first_visible_step(referent: str, visible_per_step: Sequence[Sequence[str]]) -> int:
    """The first step whose visible viewpoints (e.g. the navigable candidates of the step's panorama,
    ``recorded.visible_viewpoints``) contain ``referent``; -1 when it is never visible."""
    for t, visible in enumerate(visible_per_step):
        if referent in visible:
            return t
    return -1


# ----------------------------------------------------------------------------- whole analysis of a run

SCALES = {"viewpoint": "local_encoder", "graph_map": "global_encoder"}


@dataclasses.dataclass
class Pivots:
    """The paper's pivot analysis of one recorded (or rolled-out) run, as numpy arrays.

    text_probs[scale]  (layers, B, heads, K, L)  imagination k over the text (``imagination_text_attention``)
    mass[scale], lift[scale]  (layers, B, heads, K)   on sub-instruction k's own tokens
    chance             (B, K)     uniform-attention mass of sub-instruction k's span
    txt_masks, imagine_masks, span_masks   (B, L), (B, K), (B, K, L) the inputs' masks
    referent_step      (B, K)     first step the referent of sub-instruction k is a candidate view; -1: never
                                  (or imagination k masked)
    referent_token     (B, K)     the referent's viewpoint-token index (1 + candidate slot) at that step; -1
    view_share         (layers, B, heads, K, Lq)  fine-scale ``share`` of imagination k at its referent step
                                  (0 where referent_step is -1)
    view_valid         (B, K, Lq) valid viewpoint tokens at that step
    view_labels        per (b, k): the labels of the viewpoint tokens at that step ('[stop]', candidate vpids,
                       'view j' for the other views)
    node_share         (layers, B, heads, K, N)  the same for the coarse scale: GraphMap nodes attending to
                       imagination k at its referent step
    node_valid         (B, K, N) valid map entries at that step
    referent_node      (B, K)    the referent's GraphMap entry at that step (-1 if it is not a map node)
    node_labels        per (b, k): '[stop]' and the node viewpoint ids of the map at that step
    """

    text_probs: dict
    mass: dict
    lift: dict
    chance: np.ndarray
    txt_masks: np.ndarray
    imagine_masks: np.ndarray
    span_masks: np.ndarray
    referent_step: np.ndarray
    referent_token: np.ndarray
    view_share: np.ndarray
    view_valid: np.ndarray
    view_labels: list
    node_share: np.ndarray
    node_valid: np.ndarray
    referent_node: np.ndarray
    node_labels: list


def _view_labels(cands: Sequence, width: int) -> list[str]:
    labels = ["[stop]"] + [str(c) for c in cands[1:]]
    n = len(labels)
    return labels + [f"view {j - n}" for j in range(n, width)]


# Compiled once per shape: op-by-op dispatch of the same functions compiles every primitive separately.
_text_attention_jit = jax.jit(imagination_text_attention, static_argnums=4)
_sub_instruction_jit = jax.jit(sub_instruction_attention)
_viewpoint_attention_jit = jax.jit(viewpoint_attention, static_argnums=5)
_view_attention_jit = jax.jit(imagination_view_attention, static_argnums=1)
_graph_map_attention_jit = jax.jit(graph_map_attention, static_argnums=7)


def analyze_pivots(params: Params, config: duet.DuetConfig, run, chunk_views=None) -> Pivots:
    """Relations 1 and 2 on a ``recorded.RecordedRun`` (fixture or rollout recording).

    chunk_views: per item FG-R2R ``chunk_view`` (1-based inclusive path spans per sub-instruction); None:
    ``even_chunk_view`` of the item's ground-truth path (for data without FG-R2R alignment).
    """
    if run.imagine_embeds is None:
        raise ValueError(f"run {run.run!r} has no imaginations: nothing to analyse")
    txt, tm = jnp.asarray(run.txt_embeds), jnp.asarray(run.txt_masks)
    imag, im = jnp.asarray(run.imagine_embeds), np.asarray(run.imagine_masks, bool)
    b, k = im.shape
    n_txt = txt.shape[1]
    spans = sub_instruction_token_masks(run.sub_instr_segs, n_txt, k)
    text_probs, mass, lift = {}, {}, {}
    chance = None
    for scale, enc in SCALES.items():
        probs = _text_attention_jit(params[enc]["layers"], txt, tm, imag, config)
        rel = _sub_instruction_jit(probs, jnp.asarray(spans), tm)
        text_probs[scale] = np.asarray(probs)
        mass[scale], lift[scale] = np.asarray(rel["mass"]), np.asarray(rel["lift"])
        chance = np.asarray(rel["chance"])

    ctx = duet.episode_context(txt, tm, imag, jnp.asarray(im))
    visible = [[[c for c in s.vp_cand_vpids[i][1:] if c is not None] for s in run.steps] for i in range(b)]
    ref_step = np.full((b, k), -1, np.int64)
    ref_tok = np.full((b, k), -1, np.int64)
    for i in range(b):
        path = run.items[i].get("path", []) if i < len(run.items) else []
        n_sub = len(run.flags[i]) if run.flags is not None else 0
        if not path or n_sub == 0:
            continue
        cv = chunk_views[i] if chunk_views is not None else even_chunk_view(len(path), n_sub)
        refs = referent_viewpoints(path, cv)
        for kk, ref in enumerate(refs[:k]):
            if not im[i, kk]:
                continue
            t = first_visible_step(ref, visible[i])
            if t >= 0:
                ref_step[i, kk] = t
                ref_tok[i, kk] = 1 + visible[i][t].index(ref)
    lq = max(s.inputs["vp_masks"].shape[1] for s in run.steps)
    n_layers = config.num_x_layers
    share = np.zeros((n_layers, b, config.num_attention_heads, k, lq), np.float32)
    valid = np.zeros((b, k, lq), bool)
    labels: list = [[[] for _ in range(k)] for _ in range(b)]
    n_nodes = max(s.inputs["gmap_masks"].shape[1] for s in run.steps)
    node_share = np.zeros((n_layers, b, config.num_attention_heads, k, n_nodes), np.float32)
    node_valid = np.zeros((b, k, n_nodes), bool)
    ref_node = np.full((b, k), -1, np.int64)
    node_labels: list = [[[] for _ in range(k)] for _ in range(b)]
    for t in sorted({int(x) for x in ref_step.ravel() if x >= 0}):
        s = run.steps[t]
        i_ = {n: jnp.asarray(v) for n, v in s.inputs.items()}
        att = _viewpoint_attention_jit(params, ctx, i_["vp_img_embeds"], i_["vp_pos_fts"], i_["vp_masks"], config)
        rel = np.asarray(_view_attention_jit(att, n_txt, i_["vp_masks"])["share"])
        g_att = _graph_map_attention_jit(params, ctx, i_["gmap_img_embeds"], i_["gmap_step_ids"], i_["gmap_pos_fts"],
                                         i_["gmap_masks"], i_["gmap_pair_dists"], config)
        g_rel = np.asarray(_view_attention_jit(g_att, n_txt, i_["gmap_masks"])["share"])
        w, n = rel.shape[-1], g_rel.shape[-1]
        for i, kk in zip(*np.nonzero(ref_step == t)):
            share[:, i, :, kk, :w] = rel[:, i, :, kk]
            valid[i, kk, :w] = s.inputs["vp_masks"][i]
            labels[i][kk] = _view_labels(s.vp_cand_vpids[i], w)
            node_share[:, i, :, kk, :n] = g_rel[:, i, :, kk]
            node_valid[i, kk, :n] = s.inputs["gmap_masks"][i]
            vpids = list(s.gmap_vpids[i]) if i < len(s.gmap_vpids) else []
            node_labels[i][kk] = ["[stop]" if v is None else str(v) for v in vpids]
            ref = run.steps[t].vp_cand_vpids[i][ref_tok[i, kk]]
            if ref in vpids:
                ref_node[i, kk] = vpids.index(ref)
    return Pivots(text_probs, mass, lift, chance, np.asarray(run.txt_masks, bool), im, spans, ref_step, ref_tok,
                  share, valid, labels, node_share, node_valid, ref_node, node_labels)


def pivot_tables(pivots: Pivots, *, k: int = 3, scale: str = "viewpoint", txt_ids=None) -> list[dict]:
    """JSON-ready rows, one per (item, imagination, layer, head) of a valid imagination: the mass / lift on
    its sub-instruction, its top-k text tokens (index, probability, id) and, at its referent step, its
    top-k viewpoint tokens and GraphMap nodes (index, share, label)."""
    probs = pivots.text_probs[scale]
    n_layers, b, heads, kk, n_txt = probs.shape
    rows = []
    kt = min(k, n_txt)
    tv, ti, tok = top_k(probs, kt, valid=pivots.txt_masks[None, :, None, None, :])
    kv = min(k, pivots.view_share.shape[-1])
    vv, vi, vok = top_k(pivots.view_share, kv, valid=pivots.view_valid[None, :, None])
    kn = min(k, pivots.node_share.shape[-1])
    nv, ni, nok = top_k(pivots.node_share, kn, valid=pivots.node_valid[None, :, None])
    for i in range(b):
        for j in range(kk):
            if not pivots.imagine_masks[i, j]:
                continue
            for n in range(n_layers):
                for h in range(heads):
                    row = {
                        "item": i, "imagination": j, "layer": n, "head": h,
                        "sub_instruction_tokens": np.nonzero(pivots.span_masks[i, j])[0].tolist(),
                        "mass": float(pivots.mass[scale][n, i, h, j]),
                        "chance": float(pivots.chance[i, j]),
                        "lift": float(pivots.lift[scale][n, i, h, j]),
                        "top_tokens": [
                            {"index": int(ti[n, i, h, j, r]), "prob": float(tv[n, i, h, j, r]),
                             **({"id": int(txt_ids[i][int(ti[n, i, h, j, r])])} if txt_ids is not None else {})}
                            for r in range(kt) if tok[n, i, h, j, r]
                        ],
                        "referent_step": int(pivots.referent_step[i, j]),
                    }
                    if pivots.referent_step[i, j] >= 0:
                        labels = pivots.view_labels[i][j]
                        row["referent_token"] = int(pivots.referent_token[i, j])
                        row["top_views"] = [
                            {"index": int(vi[n, i, h, j, r]), "share": float(vv[n, i, h, j, r]),
                             "label": labels[int(vi[n, i, h, j, r])]}
                            for r in range(kv) if vok[n, i, h, j, r]
                        ]
                        nlabels = pivots.node_labels[i][j]
                        row["referent_node"] = int(pivots.referent_node[i, j])
                        row["top_nodes"] = [
                            {"index": int(ni[n, i, h, j, r]), "share": float(nv[n, i, h, j, r]),
                             "label": nlabels[int(ni[n, i, h, j, r])] if int(ni[n, i, h, j, r]) < len(nlabels) else ""}
                            for r in range(kn) if nok[n, i, h, j, r]
                        ]
                    rows.append(row)
    return rows
