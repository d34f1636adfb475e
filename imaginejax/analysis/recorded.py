"""Navigation inputs of a recorded rollout (the duet_tiny fixture format), ready for the attention analysis.

A recording directory holds ``inputs_outputs.npz`` with every model call of a run named
``<run>.<cc>.<mode>.<in|out|derived>.<name>`` and ``episodes.json`` with the python-side inputs (the
format of ``tests/data/reference/duet_tiny``, see its README and ``imaginejax.checkpoints_convert.duet_fixture``).
``load_recorded_run`` gathers, for one run, the episode context (text embeddings, aligned imaginations,
their masks, sub-instruction spans, flags) and the inputs of every navigation step, with the step's
candidate viewpoints, so that ``imaginejax.analysis.attention`` can be
evaluated on them without re-running the panorama or language encoders.
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
import re
from typing import Any

import numpy as np

from imaginejax.errors import DataError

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
