"""Navigation inputs of a recorded rollout (the duet_tiny fixture format), ready for the attention analysis.

A recording directory holds ``inputs_outputs.npz`` with every model call of a run named
``<run>.<cc>.<mode>.<in|out|derived>.<name>`` and ``episodes.json`` with the python-side inputs (the
format of ``tests/data/reference/duet_tiny``, see its README and ``imaginejax.testing.duet_fixture``).
``load_recorded_run`` gathers, for one run, the episode context (text embeddings, aligned imaginations,
their masks, sub-instruction spans, flags) and the inputs of every navigation step, with the step's
candidate viewpoints; ``attention_run`` evaluates DUET's two cross-modal encoders on each recorded step
with ``return_attention=True`` (the model's own attention, without re-running the panorama or language
encoders) and gives the :class:`imaginejax.analysis.attention.AttentionRun` the statistics read. It is the
oracle of the rollout path (``imaginejax.analysis.rollout``), which must give the same statistics.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import pathlib
import re
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from imaginejax.analysis.attention import AttentionRun, Reading, imagination_view_attention
from imaginejax.errors import DataError
from imaginejax.models import duet

_KEY = re.compile(r"^(?P<run>.+)\.(?P<cc>\d+)\.(?P<mode>[a-z_]+)\.(?P<kind>in|out|derived)\.(?P<name>.+)$")

NAV_INPUTS = ("gmap_img_embeds", "gmap_step_ids", "gmap_pos_fts", "gmap_masks", "gmap_pair_dists",
              "gmap_visited_masks", "vp_pos_fts", "vp_masks", "vp_nav_masks")


@dataclasses.dataclass
class RecordedStep:
    step: int
    inputs: dict[str, np.ndarray]          # NAV_INPUTS + vp_img_embeds (B, 1 + V, H)
    outputs: dict[str, np.ndarray]         # recorded gmap_embeds, vp_embeds, logits
    vp_cand_vpids: list[list[Any]]         # per item: None ([stop]) then the candidate viewpoints
    gmap_vpids: list[list[Any]]            # per item: None ([stop]) then the map nodes


@dataclasses.dataclass
class RecordedRun:
    run: str
    txt_ids: np.ndarray                    # (B, L)
    txt_embeds: np.ndarray                 # (B, L, H)
    txt_masks: np.ndarray                  # (B, L) bool
    imagine_embeds: np.ndarray | None      # (B, K, H) aligned imagination tokens
    imagine_masks: np.ndarray | None       # (B, K) bool
    sub_instr_segs: list                   # per item: inclusive [start, end] token spans
    flags: list                            # per item: 'True' / 'False' per sub-instruction
    instr_ids: list[str]
    items: list[dict]                      # episodes.json items of the task, in batch order
    steps: list[RecordedStep]


def _task_and_name(run: str) -> tuple[str, str]:
    task, _, name = run.rpartition(".")
    return (task or "r2r"), name


def load_recorded_run(recording_dir, run: str) -> RecordedRun:
    d = pathlib.Path(recording_dir)
    npz_path, ep_path = d / "inputs_outputs.npz", d / "episodes.json"
    for f in (npz_path, ep_path):
        if not f.is_file():
            raise DataError(f"{d}: missing {f.name}")
    episodes = json.loads(ep_path.read_text())
    task, name = _task_and_name(run)
    try:
        ep_task = episodes[task]
        calls_meta = ep_task["runs"][name]["calls"]
    except KeyError as e:
        raise DataError(f"{ep_path}: no run {run!r} (task {task!r}, run {name!r}): missing key {e}") from None
    calls: dict[int, dict[str, dict[str, np.ndarray]]] = {}
    modes: dict[int, str] = {}
    with np.load(npz_path) as z:
        for key in z.files:
            m = _KEY.match(key)
            if not m:
                raise DataError(f"{npz_path}: unexpected array name {key!r}")
            if m["run"] != run:
                continue
            cc = int(m["cc"])
            modes[cc] = m["mode"]
            calls.setdefault(cc, {"in": {}, "out": {}, "derived": {}})[m["kind"]][m["name"]] = z[key]
    if not calls:
        raise DataError(f"{npz_path}: no calls of run {run!r}")

    txt_ids = txt_embeds = txt_masks = imag = imag_masks = pano = None
    segs = flags = instr_ids = None
    steps: list[RecordedStep] = []
    for cc in sorted(calls):
        mode, a = modes[cc], calls[cc]
        meta = calls_meta[cc] if cc < len(calls_meta) else {}
        if mode == "language":
            txt_ids, txt_masks = a["in"]["txt_ids"], a["in"]["txt_masks"].astype(bool)
            txt_embeds = a["out"]["txt_embeds"]
        elif mode == "align_with_contrastive_loss":
            imag = a["out"]["aligned_imagine_embeds"]
            imag_masks = a["in"]["imagine_masks"].astype(bool)
            segs, flags = meta.get("sub_instr_segs"), meta.get("sub_instr_imag_flag")
            instr_ids = meta.get("obs_instr_ids")
        elif mode == "panorama":
            pano = a["out"]["pano_embeds"]
        elif mode == "navigation":
            if txt_embeds is None or pano is None:
                raise DataError(f"{npz_path}: {run}.{cc:02d}.navigation comes before its language / panorama call")
            b, _, h = pano.shape
            inputs = {k: a["in"][k] for k in NAV_INPUTS}
            inputs["vp_img_embeds"] = np.concatenate([np.zeros((b, 1, h), pano.dtype), pano], axis=1)
            inputs["vp_cand_gmap_idx"] = a["derived"]["vp_cand_gmap_idx"]
            gmap_vpids = meta.get("gmap_vpids") or [[] for _ in range(b)]
            cands = meta.get("vp_cand_vpids") or [[] for _ in range(b)]
            steps.append(RecordedStep(
                step=int(meta.get("step", len(steps))), inputs=inputs, outputs=dict(a["out"]),
                vp_cand_vpids=cands, gmap_vpids=gmap_vpids,
            ))
    if txt_embeds is None:
        raise DataError(f"{npz_path}: run {run!r} has no language call")
    items = ep_task.get("items", [])
    if instr_ids is not None:
        by_id = {it.get("instr_id"): it for it in items}
        items = [by_id.get(i, {}) for i in instr_ids]
    if segs is None:
        segs = [it.get("sub_instr_segs", []) for it in items]
        flags = [it.get("flags", []) for it in items]
    return RecordedRun(run, txt_ids, txt_embeds, txt_masks, imag, imag_masks, segs, flags,
                       instr_ids or [it.get("instr_id") for it in items], items, steps)


def visible_viewpoints(run: RecordedRun) -> list[list[list[str]]]:
    """Per item, per step: the navigable viewpoints seen at the step (candidates of the panorama)."""
    out = [[] for _ in range(len(run.txt_ids))]
    for s in run.steps:
        for b in range(len(out)):
            cands = s.vp_cand_vpids[b] if b < len(s.vp_cand_vpids) else []
            out[b].append([c for c in cands if c is not None])
    return out


def view_labels(cands, width: int) -> list[str]:
    """Labels of DUET's viewpoint tokens: '[stop]', the candidates' viewpoints, 'view j' for the rest."""
    labels = ["[stop]"] + [str(c) for c in cands[1:]]
    n = len(labels)
    return labels + [f"view {j - n}" for j in range(n, width)]


@functools.partial(jax.jit, static_argnames="config")
def step_attention(params, ctx, inputs, config):
    """The cross-attention (layers, B, heads, Lq, L + K) of DUET's fine- and coarse-scale encoders on one
    recorded step's inputs (``duet.encode_viewpoint`` / ``encode_graph_map`` with ``return_attention``)."""
    _, v = duet.encode_viewpoint(params, ctx, inputs["vp_img_embeds"], inputs["vp_pos_fts"], inputs["vp_masks"],
                                 config, return_attention=True)
    _, g = duet.encode_graph_map(params, ctx, inputs["gmap_img_embeds"], inputs["gmap_step_ids"],
                                 inputs["gmap_pos_fts"], inputs["gmap_masks"], inputs["gmap_pair_dists"], config,
                                 return_attention=True)
    return v["cross"], g["cross"]


def attention_run(params, config, run: RecordedRun, chunk_views=None) -> AttentionRun:
    """The :class:`AttentionRun` of a recorded DUET run: its episode context, and at every recorded step
    the fine- and coarse-scale encoders' cross-attention (``duet.encode_viewpoint`` /
    ``duet.encode_graph_map`` with ``return_attention=True``) read as imagination <-> token attention.

    chunk_views: per item FG-R2R ``chunk_view`` (1-based inclusive path spans per sub-instruction); None:
    ``even_chunk_view`` of the item's ground-truth path (for data without FG-R2R alignment)."""
    if run.imagine_embeds is None:
        raise DataError(f"run {run.run!r} has no imaginations: nothing to analyse")
    b = len(run.txt_ids)
    if chunk_views is not None and len(chunk_views) != b:
        raise DataError(f"chunk views: {len(chunk_views)} lists for the {b} items of run {run.run!r}")
    n_txt = run.txt_embeds.shape[1]
    ctx = duet.episode_context(jnp.asarray(run.txt_embeds), jnp.asarray(run.txt_masks),
                               jnp.asarray(run.imagine_embeds), jnp.asarray(run.imagine_masks, bool))
    readings = {name: Reading([], [], [], []) for name in ("viewpoint", "graph_map")}
    for s in run.steps:
        v, g = step_attention(params, ctx, {k: jnp.asarray(x) for k, x in s.inputs.items()}, config)
        for name, cross, masks in (("viewpoint", v, s.inputs["vp_masks"]), ("graph_map", g, s.inputs["gmap_masks"])):
            rd = readings[name]
            rd.received.append(imagination_view_attention(np.asarray(cross), n_txt, masks)["received"])
            rd.masks.append(np.asarray(masks, bool))
        w = s.inputs["vp_masks"].shape[1]
        cands = [s.vp_cand_vpids[i] if i < len(s.vp_cand_vpids) else [None] for i in range(b)]
        readings["viewpoint"].token_vps.append([list(c) + [None] * (w - len(c)) for c in cands])
        readings["viewpoint"].labels.append([view_labels(c, w) for c in cands])
        nodes = [list(s.gmap_vpids[i]) if i < len(s.gmap_vpids) else [] for i in range(b)]
        readings["graph_map"].token_vps.append(nodes)
        readings["graph_map"].labels.append([["[stop]" if v is None else str(v) for v in n] for n in nodes])
    paths = [it.get("path", []) if i < len(run.items) else [] for i, it in enumerate(run.items)]
    paths += [[] for _ in range(b - len(paths))]
    return AttentionRun(
        model="duet", instr_ids=list(run.instr_ids), txt_ids=np.asarray(run.txt_ids), txt_embeds=run.txt_embeds,
        txt_masks=np.asarray(run.txt_masks, bool), imagine_embeds=run.imagine_embeds,
        imagine_masks=np.asarray(run.imagine_masks, bool), sub_instr_segs=list(run.sub_instr_segs), paths=paths,
        chunk_views=list(chunk_views) if chunk_views is not None else [None] * b,
        num_sub=[len(f) if f is not None else 0 for f in (run.flags or [[]] * b)],
        visible=visible_viewpoints(run), readings=readings)
