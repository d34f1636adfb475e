"""Checks shared by the attention-analysis tests (imported by them, not collected)."""
from __future__ import annotations

import numpy as np
from PIL import Image


def assert_not_blank(png, size):
    """The PNG has this (width, height) and is a picture: some ink, many colours."""
    img = Image.open(png)
    assert img.size == tuple(size), (png, img.size)
    px = np.asarray(img.convert("RGB")).astype(int)
    assert (px < 245).any(-1).mean() > 0.02 and len(np.unique(px.reshape(-1, 3), axis=0)) > 50, png


# reading -> (the rows' referent key, top-k key)
ROW_KEYS = {"viewpoint": ("referent_token", "top_views"), "graph_map": ("referent_node", "top_nodes"),
            "observation": ("referent_token", "top_views"),
            "imagination_query": ("referent_token", "top_attended_views")}


def summary_from_rows(rows, k: int) -> dict:
    """The summary's per-head tables recomputed from the rows alone (an independent reference): the mean
    lift, and per reading the fraction of rows with a referent token whose top-k tokens hold it."""
    n_layers = 1 + max(r["layer"] for r in rows)
    heads = 1 + max(r["head"] for r in rows)
    out = {}
    for key in ("lift", *ROW_KEYS):
        total, count = np.zeros((n_layers, heads)), np.zeros((n_layers, heads))
        for r in rows:
            if key == "lift":
                total[r["layer"], r["head"]] += r["lift"]
                count[r["layer"], r["head"]] += 1
                continue
            ref_key, top_key = ROW_KEYS[key]
            if top_key in r and r[ref_key] >= 0:
                total[r["layer"], r["head"]] += any(v["index"] == r[ref_key] for v in r[top_key][:k])
                count[r["layer"], r["head"]] += 1
        if count.any():
            out[key] = total / np.maximum(count, 1)
    return out


def figure_px(n_panels: int) -> tuple[int, int]:
    """The pixel size of a pivot figure of n panels (imaginejax.analysis.figures)."""
    from imaginejax.analysis.figures import DPI, figure_size

    w, h = figure_size(n_panels)
    return round(w * DPI), round(h * DPI)
