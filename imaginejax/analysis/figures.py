"""The attention-pivot figures of one split (or recorded run): one PNG per relation.

    save_pivot_figures(summary, out_dir, name)   # -> {'relation1': path, 'relation2': path}

``summary`` is ``attention.pivot_summary``'s. relation1_NAME.png: per text probe (DUET: the fine- and
coarse-scale encoders' projections; HAMT: its cross-modal encoder's) the mean lift of every imagination on
its own sub-instruction's tokens, per layer (rows) and head (columns): 1 = no preference. relation2_NAME.png:
per reading of relation 2 the fraction of imaginations whose referent is among the top-k tokens at the
step it is first visible, per layer and head, next to its chance value. matplotlib on the Agg canvas
(no pyplot state), written atomically (``imaginejax.atomic.atomic_path``).
"""
from __future__ import annotations

import pathlib
import textwrap

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from imaginejax.atomic import atomic_path

DPI = 80
TITLES = {"viewpoint": "fine scale (viewpoint tokens)", "graph_map": "coarse scale (GraphMap nodes)",
          "cross_modal": "cross-modal encoder", "observation": "observation slots attending to the imagination",
          "imagination_query": "the imagination attending to the observation slots"}


def figure_paths(out_dir, name: str) -> dict[str, pathlib.Path]:
    d = pathlib.Path(out_dir)
    return {"relation1": d / f"relation1_{name}.png", "relation2": d / f"relation2_{name}.png"}


def _heatmap(fig, ax, table, *, title: str, vmin: float, vmax: float, cmap: str, label: str, fmt: str = "{:.2f}"):
    if table is None:
        ax.text(0.5, 0.5, "nothing to show\n(no imagination counted)", ha="center", va="center",
                transform=ax.transAxes, fontsize=9, color="0.35")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(title, fontsize=9)
        return
    t = np.asarray(table, np.float64)
    im = ax.imshow(t, cmap=cmap, vmin=vmin, vmax=vmax, aspect="auto")
    for (i, j), v in np.ndenumerate(t):
        r, g, b, _ = im.cmap(im.norm(v))
        dark = 0.299 * r + 0.587 * g + 0.114 * b < 0.5
        ax.text(j, i, fmt.format(v), ha="center", va="center", fontsize=8, color="white" if dark else "black")
    ax.set_xticks(range(t.shape[1]))
    ax.set_xticklabels([f"H{h}" for h in range(t.shape[1])], fontsize=8)
    ax.set_yticks(range(t.shape[0]))
    ax.set_yticklabels([f"L{n}" for n in range(t.shape[0])], fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, label=label, shrink=0.85)


PANEL_WIDTH, MIN_WIDTH, HEIGHT = 5.2, 8.0, 3.8   # inches


def figure_size(n_panels: int) -> tuple[float, float]:
    return max(PANEL_WIDTH * n_panels, MIN_WIDTH), HEIGHT


def _figure(n_panels: int):
    fig = Figure(figsize=figure_size(n_panels), dpi=DPI)
    FigureCanvasAgg(fig)
    axes = [fig.add_subplot(1, n_panels, i + 1) for i in range(n_panels)]
    return fig, axes


def _suptitle(fig, text: str):
    width = fig.get_size_inches()[0]
    fig.suptitle(textwrap.fill(text, int(width * 13)), fontsize=10)


def relation1_figure(summary: dict, name: str):
    text = summary["text"]
    fig, axes = _figure(len(text))
    for ax, (scale, t) in zip(axes, text.items()):
        lift = t["lift"]
        top = max(2.0, float(np.max(lift)) if lift is not None else 2.0)
        chance = "" if t["chance"] is None else f", chance mass {t['chance']:.2f}"
        _heatmap(fig, ax, lift, title=f"{TITLES.get(scale, scale)}{chance}", vmin=0.0, vmax=top, cmap="RdBu_r",
                 label="mean lift (mass / chance)")
    _suptitle(fig, f"{name}: how strongly each imagination attends to its own sub-instruction's tokens "
                   f"({summary['imaginations']} imaginations, {summary['model']})")
    fig.subplots_adjust(top=0.82, bottom=0.1, left=0.06, right=0.97, wspace=0.3)
    return fig


def relation2_figure(summary: dict, name: str):
    visual = summary["visual"]
    fig, axes = _figure(len(visual))
    k = summary["k"]
    for ax, (reading, v) in zip(axes, visual.items()):
        chance = "" if v["top_k_chance"] is None else f", chance {v['top_k_chance']:.2f}"
        _heatmap(fig, ax, v["top_k_hits"], title=f"{TITLES.get(reading, reading)}\n{v['imaginations']} "
                 f"imaginations{chance}", vmin=0.0, vmax=1.0, cmap="viridis", label=f"referent in top-{k}")
    _suptitle(fig, f"{name}: is the referent's view among the top-{k} at the step it is first visible "
                   f"({summary['with_referent_seen']} of {summary['imaginations']} referents seen, {summary['model']})")
    fig.subplots_adjust(top=0.78, bottom=0.1, left=0.06, right=0.97, wspace=0.3)
    return fig


def save_pivot_figures(summary: dict, out_dir, name: str, *, dpi: int = DPI) -> dict[str, pathlib.Path]:
    """Write relation1_NAME.png and relation2_NAME.png into ``out_dir`` (atomically); returns their paths."""
    paths = figure_paths(out_dir, name)
    for key, make in (("relation1", relation1_figure), ("relation2", relation2_figure)):
        fig = make(summary, name)
        with atomic_path(paths[key]) as tmp:
            fig.savefig(tmp, format="png", dpi=dpi)
    return paths
