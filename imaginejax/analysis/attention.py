"""Imaginations as pivots between language and observations (paper §5, Figures 4-6), for DUET and HAMT.

The attention probabilities come out of the models themselves: ``duet.encode_viewpoint`` /
``duet.encode_graph_map`` / ``duet.navigate`` and ``hamt.navigate`` with ``return_attention=True``, and
through a whole argmax rollout ``duet_agent.jit_rollout`` / ``hamt_agent.jit_rollout`` with
``attention=True`` (``imaginejax.analysis.rollout``; a recorded fixture run goes through
``imaginejax.analysis.recorded``). This module holds the statistics only: what a run's attention says
about the two relations the paper inspects. Everything returns arrays; the notebook
``notebooks/04_attention_pivots.py`` and the ``imaginejax analyze attention`` command are thin wrappers.

DUET. The cross-modal ("x-") layers update only the visual stream (``use_lang2visn_attn=False``): in
each layer the visual tokens (the viewpoint's [stop] + panorama views for the fine scale, the GraphMap
nodes for the coarse scale) attend to the episode context cat(text tokens, imagination tokens), then to
each other. The text and imagination tokens are never queries.

HAMT-Imagine. The imaginations are concatenated to the language stream (``concat_imagine_with=
'language'``); each x-layer's ONE cross-attention module runs both ways on the layer inputs: the
visual stream cat(history, observations) attends to cat(text, imaginations) (``visn_to_lang``) and the
language stream, imaginations included, attends to the visual stream (``lang_to_visn``). HAMT has no
GraphMap: its visual tokens are the history tokens and the step's observation slots (the navigable
candidates, [stop], then the other views); the analysis reads the observation slots.

Relation 1, sub-instruction <-> its imagination: ``imagination_text_attention``
  Measured through each x-layer's cross-attention projections: imagination token k is used as a query
  with that layer's query projection and attends over the TEXT keys (the layer's key projection of the
  text tokens), per head:

      P[l, b, h, k, t] = softmax_t( <W_q^{l,h} imag_k + b_q, W_k^{l,h} txt_t + b_k> / sqrt(d_head)
                                    + (1 - txt_mask_t) * -10000 )

  DUET: the text stream is fixed, so this is the distribution a visual token equal to imagination k would
  put on the words in layer l, head h (in layer 0 exactly its real cross-attention restricted to the
  text columns and renormalised; tested). One probe per encoder: scales 'viewpoint' (fine) and
  'graph_map' (coarse).
  HAMT: the same probe with each x-layer's shared cross-attention module (scale 'cross_modal') on the
  episode's language output and aligned imaginations (the inputs of the first x-layer): the distribution
  an observation token equal to imagination k would put on the words through layer l's projections (in
  layer 0 exactly the real ``visn_to_lang`` attention of such a token, restricted to the text and
  renormalised). It does not follow the language stream's per-step updates in the deeper layers.
  ``sub_instruction_attention`` sums P over the tokens of sub-instruction k (its inclusive FG-R2R span):
  "how strongly a sub-instruction's tokens are attended by its imagination" (``mass``), and divides by the
  share of valid text tokens the span holds (``lift``: 1 = no preference, > 1 = the imagination prefers
  its own sub-instruction).

Relation 2, imagination <-> observation views (``Pivots.visual``, one reading per way of looking):
  DUET 'viewpoint' / 'graph_map' (``imagination_view_attention``): the real cross-attention column of
  imagination k: how much attention each visual token pays to imagination k (``received``, 0 on padded
  queries), normalised over the valid visual tokens (``share``: which views / map nodes attend to that
  imagination, summing to 1). DUET's imaginations are never queries, so "the views an imagination
  attends to" is read as the views that attend to it.
  HAMT 'observation': the same reading of ``visn_to_lang``: the observation slots attending to
  imagination k. HAMT 'imagination_query' (``imagination_query_attention``): in HAMT the imagination IS
  a query, so this is the literal relation: imagination k's row of ``lang_to_visn`` over the
  observation slots (the history columns dropped), renormalised over the valid slots.
  Each is evaluated at the step the imagination's referent is first visible; its top-k tokens answer
  "which observation views that imagination attends to". The referent of sub-instruction k is the last
  viewpoint of its FG-R2R ``chunk_view`` span (``referent_viewpoints``); it is first visible at the
  first step it is a navigable candidate (``first_visible_step``). Its token is, per reading, the
  candidate's viewpoint token (DUET 1 + candidate slot), its GraphMap node, or its observation slot (HAMT
  candidate slot).

Whole runs: an :class:`AttentionRun` (one batch: the episode context, the candidates of every step and,
per reading, the imagination <-> token attention of every step) goes through ``analyze_pivots`` (both
relations, every imagination, its referent step); ``pivot_tables`` turns the result into JSON-ready
top-k rows and ``pivot_summary`` into the per-head statistics of a split (``imaginejax.analysis.figures``
draws them).

Ranking: ``top_k`` returns the k largest entries of the last axis among valid ones (values, indices,
valid), so a table of top tokens / views per head is one call.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from imaginejax.errors import ConfigError, DataError
from imaginejax.models import layers
from imaginejax.models.layers import Params

__all__ = [
    "SCALES",
    "READINGS",
    "probe_layers",
    "imagination_text_attention",
    "sub_instruction_token_masks",
    "sub_instruction_attention",
    "imagination_view_attention",
    "imagination_query_attention",
    "view_shares",
    "top_k",
    "referent_viewpoints",
    "even_chunk_view",
    "first_visible_step",
    "Reading",
    "AttentionRun",
    "VisualPivots",
    "Pivots",
    "analyze_pivots",
    "pivot_tables",
    "pivot_summary",
]

# The text probes (relation 1) of each model: scale -> where its x-layers are in the params.
SCALES = {"duet": {"viewpoint": ("local_encoder", "layers"), "graph_map": ("global_encoder", "layers")},
          "hamt": {"cross_modal": ("cross_modal_encoder",)}}
# The readings of relation 2 of each model, with the keys of their entries in ``pivot_tables`` rows.
READINGS = {"duet": {"viewpoint": ("referent_token", "top_views"), "graph_map": ("referent_node", "top_nodes")},
            "hamt": {"observation": ("referent_token", "top_views"),
                     "imagination_query": ("referent_token", "top_attended_views")}}


def probe_layers(params: Params, model: str) -> dict[str, Sequence[Params]]:
    """The x-layer lists whose cross-attention projections define the text probe, per scale."""
    if model not in SCALES:
        raise ConfigError(f"attention analysis: unknown model {model!r} (expected one of {sorted(SCALES)})")
    out = {}
    for scale, path in SCALES[model].items():
        node = params
        for key in path:
            node = node[key]
        out[scale] = node
    return out


# ----------------------------------------------------------------------------- relation 1: text


def imagination_text_attention(
    layer_params: Sequence[Params],
    txt_embeds: jax.Array,
    txt_masks: jax.Array,
    imagine_embeds: jax.Array,
    config,
) -> jax.Array:
    """(layers, B, heads, K, L): imagination k as a query of layer l's cross-attention over the text keys.

    ``layer_params`` is an x-layer list whose entries hold a ``cross_attention`` module (``probe_layers``:
    DUET ``params['local_encoder']['layers']`` / ``params['global_encoder']['layers']``, HAMT
    ``params['cross_modal_encoder']``); ``imagine_embeds`` the aligned imagination tokens; ``config``
    the model config (its ``num_attention_heads``). Padded text tokens get the model's -10000 additive mask.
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
                raise DataError(f"sub_instr_segs[{b}][{k}] = {list(seg)} is outside the {num_tokens} text tokens")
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


def view_shares(received, visn_masks) -> dict[str, np.ndarray]:
    """received (layers, B, heads, K, Lq): attention between imagination k and visual token q (either
    way); visn_masks (B, Lq). Returns ``received`` (0 on invalid tokens) and ``share``: normalised over
    the valid tokens (sums to 1 where anything is received)."""
    received = np.where(np.asarray(visn_masks, bool)[None, :, None, None, :], np.asarray(received), 0.0)
    total = np.sum(received, axis=-1, keepdims=True)
    return {"received": received, "share": received / np.where(total > 0, total, 1.0)}


def imagination_view_attention(cross, num_text_tokens: int, visn_masks) -> dict[str, np.ndarray]:
    """Which visual tokens attend to each imagination, per layer and head.

    cross (layers, B, heads, Lq, L + K): the visual queries' cross-attention over cat(text, imaginations)
    (DUET's ``encode_viewpoint`` / ``encode_graph_map`` ``attention['cross']``, HAMT's ``visn_to_lang``
    restricted to the queries of interest); num_text_tokens L (the imaginations are context columns
    L..L+K-1); visn_masks (B, Lq) valid visual tokens. Returns (``view_shares``)
      received (layers, B, heads, K, Lq): cross-attention probability of query q on imagination k;
      share (layers, B, heads, K, Lq): ``received`` normalised over the valid queries.
    """
    return view_shares(np.swapaxes(np.asarray(cross)[..., num_text_tokens:], -1, -2), visn_masks)


def imagination_query_attention(lang_to_visn, num_text_tokens: int, num_imaginations: int, visual: slice,
                                visn_masks) -> dict[str, np.ndarray]:
    """HAMT: which visual tokens each imagination attends to, per layer and head.

    lang_to_visn (layers, B, heads, L + K, Lv) (``hamt.navigate`` ``attention['lang_to_visn']``): rows
    L..L+K-1 are the imagination queries; ``visual`` the columns kept (the observation slots);
    visn_masks (B, len of those columns). Returns ``view_shares`` of those rows and columns (renormalised
    over the valid kept columns)."""
    rows = np.asarray(lang_to_visn)[..., num_text_tokens:num_text_tokens + num_imaginations, visual]
    return view_shares(rows, visn_masks)


# ----------------------------------------------------------------------------- ranking and referents


def top_k(scores, k: int, valid=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
            raise DataError(f"chunk_view[{k}] = {list(span)} is outside the {len(path)}-viewpoint path")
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
    """The first step whose visible viewpoints (the navigable candidates of the step) contain
    ``referent``; -1 when it is never visible."""
    for t, visible in enumerate(visible_per_step):
        if referent in visible:
            return t
    return -1


# ----------------------------------------------------------------------------- a run's attention


@dataclasses.dataclass
class Reading:
    """One reading of relation 2 over every step of a run (one batch of B items).

    received[t]  (layers, B, heads, K, Lq_t) attention between imagination k and visual token q at step t
    masks[t]     (B, Lq_t) valid visual tokens
    token_vps[t][b]   the viewpoint of each token (a candidate's, a map node's; None for [stop] and
                      views that are no candidate): the referent's token is looked up here
    labels[t][b]      a label per token ('[stop]', the viewpoint id, 'view j' for the other views)
    """

    received: list
    masks: list
    token_vps: list
    labels: list


@dataclasses.dataclass
class AttentionRun:
    """What the analysis needs of one batch's run, from a recording or a rollout (items in batch order).

    model 'duet' | 'hamt'; txt_ids / txt_embeds / txt_masks (B, L); imagine_embeds (B, K, H) aligned
    imagination tokens, imagine_masks (B, K); sub_instr_segs: per item the inclusive [start, end] token
    span of each sub-instruction; paths: per item the ground-truth viewpoints; chunk_views: per item the
    FG-R2R ``chunk_view`` (None: ``even_chunk_view``); num_sub: per item the number of sub-instructions
    (flags); visible[b][t]: the navigable candidates of item b at step t (its steps before it ended);
    readings: name -> :class:`Reading`.
    """

    model: str
    instr_ids: list
    txt_ids: np.ndarray
    txt_embeds: np.ndarray
    txt_masks: np.ndarray
    imagine_embeds: np.ndarray
    imagine_masks: np.ndarray
    sub_instr_segs: list
    paths: list
    chunk_views: list
    num_sub: list
    visible: list
    readings: dict


@dataclasses.dataclass
class VisualPivots:
    """One reading of relation 2 at each imagination's referent step.

    share    (layers, B, heads, K, Lq)  ``share`` of imagination k at its referent step (0 where it has none)
    valid    (B, K, Lq) valid tokens at that step
    labels   per (b, k): the labels of the tokens at that step
    referent (B, K) the referent's token at that step (-1: none, or not a token of this reading)
    """

    share: np.ndarray
    valid: np.ndarray
    labels: list
    referent: np.ndarray


@dataclasses.dataclass
class Pivots:
    """The paper's pivot analysis of one run (one batch), as numpy arrays.

    model, instr_ids  the run's model and items
    text_probs[scale]  (layers, B, heads, K, L)  imagination k over the text (``imagination_text_attention``)
    mass[scale], lift[scale]  (layers, B, heads, K)   on sub-instruction k's own tokens
    chance             (B, K)     uniform-attention mass of sub-instruction k's span
    txt_ids, txt_masks, imagine_masks, span_masks   (B, L), (B, L), (B, K), (B, K, L)
    referent_step      (B, K)     first step the referent of sub-instruction k is a candidate; -1: never
                                  (or imagination k masked)
    referents          per (b, k): the referent viewpoint of sub-instruction k (None: no path / masked)
    visual[reading]    :class:`VisualPivots` (``READINGS[model]``)
    """

    model: str
    instr_ids: list
    text_probs: dict
    mass: dict
    lift: dict
    chance: np.ndarray
    txt_ids: np.ndarray
    txt_masks: np.ndarray
    imagine_masks: np.ndarray
    span_masks: np.ndarray
    referent_step: np.ndarray
    referents: list
    visual: dict


# Compiled once per shape: op-by-op dispatch of the same functions compiles every primitive separately.
_text_attention_jit = jax.jit(imagination_text_attention, static_argnums=4)
_sub_instruction_jit = jax.jit(sub_instruction_attention)


def analyze_pivots(run: AttentionRun, params: Params, config) -> Pivots:
    """Relations 1 and 2 on an :class:`AttentionRun`; ``params`` / ``config`` the model's (the text probes)."""
    if run.imagine_embeds is None or run.imagine_masks is None:
        raise ConfigError(f"{run.model} run of {len(run.instr_ids)} episodes has no imaginations: nothing to analyse")
    txt, tm = jnp.asarray(run.txt_embeds), jnp.asarray(run.txt_masks, bool)
    imag, im = jnp.asarray(run.imagine_embeds), np.asarray(run.imagine_masks, bool)
    b, k = im.shape
    n_txt = txt.shape[1]
    spans = sub_instruction_token_masks(run.sub_instr_segs, n_txt, k)
    text_probs, mass, lift = {}, {}, {}
    chance = None
    for scale, lp in probe_layers(params, run.model).items():
        probs = _text_attention_jit(lp, txt, tm, imag, config)
        rel = _sub_instruction_jit(probs, jnp.asarray(spans), tm)
        text_probs[scale] = np.asarray(probs)
        mass[scale], lift[scale] = np.asarray(rel["mass"]), np.asarray(rel["lift"])
        chance = np.asarray(rel["chance"])

    ref_step = np.full((b, k), -1, np.int64)
    referents: list = [[None] * k for _ in range(b)]
    for i in range(b):
        path, n_sub = list(run.paths[i] or ()), int(run.num_sub[i] or 0)
        if not path or n_sub == 0:
            continue
        cv = run.chunk_views[i] if run.chunk_views[i] is not None else even_chunk_view(len(path), n_sub)
        for kk, ref in enumerate(referent_viewpoints(path, cv)[:k]):
            if not im[i, kk]:
                continue
            referents[i][kk] = ref
            ref_step[i, kk] = first_visible_step(ref, run.visible[i])
    n_layers, heads = text_probs[next(iter(text_probs))].shape[0], text_probs[next(iter(text_probs))].shape[2]
    visual = {}
    for name, rd in run.readings.items():
        lq = max(np.shape(m)[1] for m in rd.masks)
        share = np.zeros((n_layers, b, heads, k, lq), np.float32)
        valid = np.zeros((b, k, lq), bool)
        labels: list = [[[] for _ in range(k)] for _ in range(b)]
        referent = np.full((b, k), -1, np.int64)
        for t in sorted({int(x) for x in ref_step.ravel() if x >= 0}):
            rel = view_shares(rd.received[t], rd.masks[t])["share"]
            w = rel.shape[-1]
            for i, kk in zip(*np.nonzero(ref_step == t)):
                share[:, i, :, kk, :w] = rel[:, i, :, kk]
                valid[i, kk, :w] = np.asarray(rd.masks[t][i], bool)
                labels[i][kk] = list(rd.labels[t][i])
                vps = list(rd.token_vps[t][i])
                ref = referents[i][kk]
                referent[i, kk] = vps.index(ref) if ref in vps else -1
        visual[name] = VisualPivots(share, valid, labels, referent)
    return Pivots(run.model, list(run.instr_ids), text_probs, mass, lift, chance, np.asarray(run.txt_ids),
                  np.asarray(run.txt_masks, bool), im, spans, ref_step, referents, visual)


def _top(vis: VisualPivots, kv: int):
    return top_k(vis.share, kv, valid=vis.valid[None, :, None])


def pivot_tables(pivots: Pivots, *, k: int = 3, scale: str | None = None) -> list[dict]:
    """JSON-ready rows, one per (item, imagination, layer, head) of a valid imagination: the mass / lift on
    its sub-instruction (through ``scale``'s probe; default the model's first), its top-k text tokens
    (index, probability, id), its referent viewpoint and the step it is first visible (-1: never) and,
    at that step, per reading of relation 2 the referent's token and its top-k tokens (index, share,
    label), under the reading's ``READINGS`` keys."""
    scales = list(SCALES[pivots.model])
    scale = scales[0] if scale is None else scale
    if scale not in pivots.text_probs:
        raise ConfigError(f"--scale {scale}: a {pivots.model} run has the text probes {scales}")
    probs = pivots.text_probs[scale]
    n_layers, b, heads, kk, n_txt = probs.shape
    rows = []
    kt = min(k, n_txt)
    tv, ti, tok = top_k(probs, kt, valid=pivots.txt_masks[None, :, None, None, :])
    tops = {}
    for name, vis in pivots.visual.items():
        kv = min(k, vis.share.shape[-1])
        tops[name] = (kv, *_top(vis, kv))
    for i in range(b):
        for j in range(kk):
            if not pivots.imagine_masks[i, j]:
                continue
            for n in range(n_layers):
                for h in range(heads):
                    row = {
                        "instr_id": pivots.instr_ids[i], "item": i, "imagination": j, "layer": n, "head": h,
                        "sub_instruction_tokens": np.nonzero(pivots.span_masks[i, j])[0].tolist(),
                        "mass": float(pivots.mass[scale][n, i, h, j]),
                        "chance": float(pivots.chance[i, j]),
                        "lift": float(pivots.lift[scale][n, i, h, j]),
                        "top_tokens": [
                            {"index": int(ti[n, i, h, j, r]), "prob": float(tv[n, i, h, j, r]),
                             "id": int(pivots.txt_ids[i][int(ti[n, i, h, j, r])])}
                            for r in range(kt) if tok[n, i, h, j, r]
                        ],
                        "referent": pivots.referents[i][j],
                        "referent_step": int(pivots.referent_step[i, j]),
                    }
                    if pivots.referent_step[i, j] >= 0:
                        for name, vis in pivots.visual.items():
                            ref_key, top_key = READINGS[pivots.model][name]
                            kv, vv, vi, vok = tops[name]
                            labels = vis.labels[i][j]
                            row[ref_key] = int(vis.referent[i, j])
                            row[top_key] = [
                                {"index": int(vi[n, i, h, j, r]), "share": float(vv[n, i, h, j, r]),
                                 "label": labels[int(vi[n, i, h, j, r])] if int(vi[n, i, h, j, r]) < len(labels)
                                 else ""}
                                for r in range(kv) if vok[n, i, h, j, r]
                            ]
                    rows.append(row)
    return rows


def pivot_summary(runs: Sequence[Pivots], *, k: int = 3) -> dict:
    """The per-head statistics of a split's runs (JSON-ready; every table (layers, heads), one mean over
    the imaginations that count):

    text[scale]: ``mass`` and ``lift`` of every valid imagination on its sub-instruction's tokens, and
    the mean ``chance`` mass (a uniform distribution's); visual[reading]: over the imaginations whose
    referent was seen and is a token of the reading, ``referent_share`` (the referent token's share),
    ``top_k_hits`` (the fraction with the referent among the top-k tokens) and ``top_k_chance`` (that
    fraction for a uniformly random ranking: the mean of min(k, valid tokens) / valid tokens)."""
    if not runs:
        raise ConfigError("pivot_summary: no runs")
    model = runs[0].model
    text: dict = {s: {"mass": [], "lift": []} for s in runs[0].text_probs}
    chance = []
    visual: dict = {r: {"share": [], "hits": [], "chance": []} for r in runs[0].visual}
    n_imag = n_seen = 0
    for pv in runs:
        sel = np.nonzero(pv.imagine_masks)
        n_imag += len(sel[0])
        chance += pv.chance[sel].tolist()
        for s in text:
            text[s]["mass"].append(_pick(pv.mass[s], sel))
            text[s]["lift"].append(_pick(pv.lift[s], sel))
        seen = np.nonzero(pv.referent_step >= 0)
        n_seen += len(seen[0])
        for r, vis in pv.visual.items():
            ok = vis.referent[seen] >= 0
            at = (seen[0][ok], seen[1][ok])
            if not len(at[0]):
                continue
            ref = vis.referent[at]                                               # (n,)
            share = vis.share[:, at[0], :, at[1]]                                # (n, layers, heads, Lq)
            ref_share = np.take_along_axis(share, ref[:, None, None, None], -1)[..., 0]
            kv = min(k, vis.share.shape[-1])
            _, idx, okk = top_k(share, kv, valid=vis.valid[at][:, None, None, :])
            hits = np.any((idx == ref[:, None, None, None]) & okk, -1)
            n_valid = vis.valid[at].sum(-1)
            visual[r]["share"].append(ref_share)
            visual[r]["hits"].append(hits.astype(np.float64))
            visual[r]["chance"] += (np.minimum(kv, n_valid) / np.maximum(n_valid, 1)).tolist()

    def mean(parts):
        parts = [p for p in parts if len(p)]
        return np.concatenate(parts).astype(np.float64).mean(0).round(6).tolist() if parts else None

    return {
        "model": model, "k": k, "imaginations": n_imag, "with_referent_seen": n_seen,
        "text": {s: {"mass": mean(v["mass"]), "lift": mean(v["lift"]),
                     "chance": float(np.mean(chance)) if chance else None} for s, v in text.items()},
        "visual": {r: {"imaginations": int(sum(len(x) for x in v["share"])),
                       "referent_share": mean(v["share"]), "top_k_hits": mean(v["hits"]),
                       "top_k_chance": float(np.mean(v["chance"])) if v["chance"] else None}
                   for r, v in visual.items()},
    }


def _pick(x: np.ndarray, sel) -> np.ndarray:
    """(layers, B, heads, K) at the (b, k) pairs of ``sel`` -> (n, layers, heads) (numpy puts the two
    advanced indices' axis first)."""
    return x[:, sel[0], :, sel[1]]
