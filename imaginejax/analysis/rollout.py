"""The attention-pivot analysis of a checkpoint's own argmax rollout, DUET or HAMT.

    pivots = analyze_split(task, "duet", params, "val_unseen", "normal", sub_instr_spans=spans)

``task`` is what ``imaginejax predict`` builds (``imaginejax.train.predict.r2r_checkpoint_task``: checkpoint, data
files, data check, episodes); its ``argmax_pass(split, mode, attention=True)`` is predict's argmax
rollout compiled with the cross-attention as an extra output (``duet_agent.ATTENTION_FIELDS`` /
``hamt_agent.ATTENTION_FIELDS``; the same trajectories, a program of its own: predict's is unchanged), run
with static batching through ``imaginejax.train.evaluation.predict_episodes``, every batch of the split padded to
one shape (its longest text bucket, its largest imagination count: one compiled program; padding changes
no value). Each batch's output is decoded
(``duet_attention_run`` / ``hamt_attention_run``) into an :class:`imaginejax.analysis.attention.AttentionRun`
and analysed (``attention.analyze_pivots``): one :class:`~imaginejax.analysis.attention.Pivots` per batch.
An item's steps after it ended are not read (its candidates there are stale).

Sub-instruction token spans come from the split's noun-phrase segmentation file
(``instr_segmentation_indices``, ``batching.load_sub_instruction_spans``), the referents from the
episodes' FG-R2R ``chunk_view`` (an episode without one: the path split evenly).
"""
from __future__ import annotations

import dataclasses
from typing import Mapping, Sequence

import numpy as np

from imaginejax.agents import batching as BT, duet_agent as DA, hamt_agent as HA
from imaginejax.analysis import attention as A
from imaginejax.errors import ConfigError, DataError
from imaginejax.train.evaluation import predict_episodes


def _episode_columns(meta, episodes: Mapping, sub_instr_spans: Mapping, text_len: int, where: str):
    """Per item of the batch: the text ids, sub-instruction spans, path, chunk_view, flags count."""
    txt_ids = np.zeros((meta.size, text_len), np.int64)
    segs, paths, chunks, n_sub = [], [], [], []
    for b, iid in enumerate(meta.instr_ids):
        e = episodes[iid]
        enc = list(e.instr_encoding or ())
        txt_ids[b, :len(enc)] = enc[:text_len]
        if iid not in sub_instr_spans:
            raise DataError(f"{where}: no sub-instruction spans for {iid} (the noun-phrase segmentation file's "
                            "instr_segmentation_indices)")
        segs.append(sub_instr_spans[iid])
        paths.append(list(e.path))
        chunks.append(None if e.chunk_view is None else [list(c) for c in e.chunk_view])
        n_sub.append(len(e.imagine_flags or ()))
    return txt_ids, segs, paths, chunks, n_sub


def duet_attention_run(out, meta, episodes: Mapping, sub_instr_spans: Mapping, world, *,
                       where: str = "rollout") -> A.AttentionRun:
    """One batch of a DUET rollout with ``attention=True`` (host arrays) -> its :class:`AttentionRun`
    (readings 'viewpoint' and 'graph_map')."""
    att = out.attention
    if att is None:
        raise ConfigError(f"{where}: the rollout has no attention outputs (run it with attention=True)")
    n = meta.size
    ctx, ctx_masks = np.asarray(att["context_tokens"])[:n], np.asarray(att["context_masks"], bool)[:n]
    L = meta.text_len
    active = np.asarray(out.active)[:, :n]
    T = active.shape[0]
    vp_cand = np.asarray(att["vp_cand_ids"])[:, :n]
    vp_masks, gmap_masks = np.asarray(att["vp_masks"], bool)[:, :n], np.asarray(att["gmap_masks"], bool)[:, :n]
    gmap_ids = np.asarray(out.gmap_vp_ids)[:, :n]
    fine, coarse = np.asarray(att["viewpoint"])[:, :, :n], np.asarray(att["graph_map"])[:, :, :n]
    rows = [world.scan_index[s] for s in meta.scans]
    vp_of = [lambda node, s=s: world.viewpoint(s, node) for s in rows]
    readings = {name: A.Reading([], [], [], []) for name in ("viewpoint", "graph_map")}
    for t in range(T):
        # an item's steps after it ended are never read (visible lists stop there), so any value serves
        for name, cross, masks in (("viewpoint", fine[t], vp_masks[t]), ("graph_map", coarse[t], gmap_masks[t])):
            rd = readings[name]
            rd.received.append(A.imagination_view_attention(cross, L, masks)["received"])
            rd.masks.append(masks)
        vps, labels = [], []
        for b in range(n):
            # token 0 is [stop], then the candidates' views, then the other views of the panorama
            cand = [None] + [None if int(c) < 0 else vp_of[b](int(c)) for c in vp_cand[t, b, 1:]]
            first_view = 1 + sum(c is not None for c in cand)
            vps.append(cand)
            labels.append(["[stop]"] + [c if c is not None else f"view {j - first_view}"
                                        for j, c in enumerate(cand) if j > 0])
        readings["viewpoint"].token_vps.append(vps)
        readings["viewpoint"].labels.append(labels)
        nodes = [[None] + [vp_of[b](int(g)) if int(g) >= 0 else None for g in gmap_ids[t, b, 1:]] for b in range(n)]
        readings["graph_map"].token_vps.append(nodes)
        readings["graph_map"].labels.append([["[stop]"] + [v or "" for v in nd[1:]] for nd in nodes])
    txt_ids, segs, paths, chunks, n_sub = _episode_columns(meta, episodes, sub_instr_spans, L, where)
    visible = [[[vp_of[b](int(c)) for c in vp_cand[t, b] if int(c) >= 0] for t in range(T) if active[t, b]]
               for b in range(n)]
    return A.AttentionRun(
        model="duet", instr_ids=list(meta.instr_ids), txt_ids=txt_ids, txt_embeds=ctx[:, :L],
        txt_masks=ctx_masks[:, :L], imagine_embeds=ctx[:, L:], imagine_masks=ctx_masks[:, L:],
        sub_instr_segs=segs, paths=paths, chunk_views=chunks, num_sub=n_sub, visible=visible, readings=readings)


def hamt_attention_run(out, meta, episodes: Mapping, sub_instr_spans: Mapping, world, *,
                       where: str = "rollout") -> A.AttentionRun:
    """One batch of a HAMT rollout with ``attention=True`` (host arrays) -> its :class:`AttentionRun`
    (readings 'observation': observation slots attending to imagination k; 'imagination_query':
    imagination k attending to the observation slots). Observation slot c < count is candidate c, slot
    count is [stop], the later ones the other views."""
    att = out.attention
    if att is None:
        raise ConfigError(f"{where}: the rollout has no attention outputs (run it with attention=True)")
    if att["imagine_embeds"] is None:
        raise ConfigError(f"{where}: the HAMT rollout ran without imaginations: nothing to analyse")
    n = meta.size
    L = meta.text_len
    K = np.shape(att["imagine_embeds"])[1]
    active = np.asarray(out.active)[:, :n]
    T = active.shape[0]
    n_hist = np.shape(out.history)[1]                       # the history tokens [CLS, h_0, ..., h_{T-1}]
    v2l, l2v = np.asarray(att["visn_to_lang"])[:, :, :n], np.asarray(att["lang_to_visn"])[:, :, :n]
    ob_masks = np.asarray(att["ob_masks"], bool)[:, :n]
    cands, counts = np.asarray(att["cand_nodes"])[:, :n], np.asarray(att["cand_count"])[:, :n]
    rows = [world.scan_index[s] for s in meta.scans]
    vp_of = [lambda node, s=s: world.viewpoint(s, node) for s in rows]
    obs = slice(n_hist, None)
    readings = {name: A.Reading([], [], [], []) for name in ("observation", "imagination_query")}
    for t in range(T):
        masks = ob_masks[t]
        O = masks.shape[1]
        got = {"observation": A.imagination_view_attention(v2l[t][:, :, :, obs], L, masks)["received"],
               "imagination_query": A.imagination_query_attention(l2v[t], L, K, obs, masks)["received"]}
        vps, labels = [], []
        for b in range(n):
            c = int(counts[t, b])
            vp = [vp_of[b](int(x)) for x in cands[t, b, :c]]
            vps.append(vp + [None] * (O - c))
            labels.append(vp + ["[stop]"] + [f"view {j}" for j in range(O - c - 1)])
        for name, rd in readings.items():
            rd.received.append(got[name])
            rd.masks.append(masks)
            rd.token_vps.append(vps)
            rd.labels.append(labels)
    txt_ids, segs, paths, chunks, n_sub = _episode_columns(meta, episodes, sub_instr_spans, L, where)
    visible = [[[vp_of[b](int(x)) for x in cands[t, b, :int(counts[t, b])]] for t in range(T) if active[t, b]]
               for b in range(n)]
    return A.AttentionRun(
        model="hamt", instr_ids=list(meta.instr_ids), txt_ids=txt_ids,
        txt_embeds=np.asarray(att["txt_embeds"])[:n], txt_masks=np.asarray(att["txt_masks"], bool)[:n],
        imagine_embeds=np.asarray(att["imagine_embeds"])[:n], imagine_masks=np.asarray(att["imagine_masks"], bool)[:n],
        sub_instr_segs=segs, paths=paths, chunk_views=chunks, num_sub=n_sub, visible=visible, readings=readings)


def analyze_split(task, model: str, params, split: str, mode: str = "normal", *, sub_instr_spans: Mapping,
                  instr_ids: Sequence[str] | None = None, mesh=None,
                  per_device_batch: int | None = None) -> list[A.Pivots]:
    """The pivots of ``task``'s argmax rollout of ``split`` (all episodes, or ``instr_ids``), one
    :class:`Pivots` per batch in predict's batch order. ``model``: 'duet' (a ``DuetTask``) or 'hamt' (a
    ``HamtTask``); ``params`` the checkpoint's (HAMT: with or without the critic, never applied)."""
    if mode in ("none", "null"):
        raise ConfigError(f"--imaginations-mode {mode}: no imagination takes part, so there is nothing to analyse")
    if model == "duet":
        if task.model_config.concat_imagine_with != "language":
            raise ConfigError("attention analysis: the imaginations of this DUET join the visual streams "
                              "(concat_imagine_with='visual'); the analysis reads them in the text context")
        eps, feats, _, rollout, where = task.argmax_pass(split, mode, attention=True)

        def make_batch(group, buckets):
            return task.make_batch(group, feats, split, buckets)
        device_inputs, decode_run, check = task.eval_env or task.env, duet_attention_run, DA.check_output
    elif model == "hamt":
        if task.model_config.concat_imagine_with != "language":
            raise ConfigError("attention analysis: the imaginations of this HAMT join the visual stream "
                              "(concat_imagine_with='visual'); the analysis reads them in the language stream")
        eps, make_batch, rollout, where = task.argmax_pass(split, mode, attention=True)
        params = task.vln_bert(params)
        device_inputs, decode_run, check = task.env, hamt_attention_run, HA.check_output
    else:
        raise ConfigError(f"attention analysis: unknown model {model!r} (duet or hamt)")
    if instr_ids is not None:
        wanted = set(instr_ids)
        eps = [e for e in eps if e.instr_id in wanted]
    if not eps:
        raise ConfigError(f"attention analysis: no episode of split {split} to analyse")
    episodes = {e.instr_id: e for e in eps}
    config = task.model_config
    # one program for the split: every batch padded to its longest text bucket and its largest
    # imagination count (padding is exact: masked tokens get zero attention)
    one_shape = dataclasses.replace(
        task.buckets, text_lengths=(BT.pick_bucket(max(len(e.instr_encoding) for e in eps),
                                                   task.buckets.text_lengths, "instruction length"),),
        imagination_counts=(BT.imagination_bucket(eps, task.buckets),))
    per_batch = make_batch

    def make_batch(group, buckets):
        return per_batch(group, dataclasses.replace(one_shape, batch_size=buckets.batch_size))

    def decode(out, meta):
        check(out, meta, where=where)
        run = decode_run(out, meta, episodes, sub_instr_spans, task.world, where=where)
        return [A.analyze_pivots(run, params, config)]

    pivots, _ = predict_episodes(eps, task.buckets, make_batch=make_batch, rollout=rollout, decode=decode,
                                 params=params, device_inputs=device_inputs, mesh=mesh,
                                 per_device_batch=per_device_batch, progress=False, desc=f"analyze {split}")
    return pivots
