"""One episode as a picture: where the agent went, what its GraphMap held, when it wanted to stop.

    fig = episode_figure(record, graph, images)          # a matplotlib Figure (no pyplot, any backend)
    layout = save_episode_figure(record, graph, "ep.png", images)

``record`` is an :class:`EpisodeRecord` (``imaginejax.viz.rollout`` builds them from a checkpoint's rollout
or from a predictions file), ``graph`` the scan's ``imaginejax.env.graphs.ScanGraph`` (node positions from
the connectivity file: the pose translation, x / y seen from above). The figure shows

* the navigation graph of the floors the episode is on (nodes within ``FLOOR_HEIGHT`` of its viewpoints),
  the ground-truth path (green), the agent's path (red, numbered by step), start and goal;
* DUET's GraphMap at every decision (small panels): visited nodes (blue), frontier nodes (orange rings),
  the node the agent stands on (black) and the node it chose (red), with the stop probability;
* the instruction, its sub-instructions with their imagination flags and noun phrases, the imagination
  images of the imagined ones (``imagine generate`` output), the per-step stop probability and decision,
  and the episode's metrics (``imaginejax.eval``).

The axes-level pieces (:func:`draw_graph`, :func:`draw_path`, :func:`mark_start_goal`, :func:`draw_gmap`,
:func:`draw_stop_probabilities`, :func:`flatten_trajectory`) are what the notebooks draw with.

:func:`save_episode_figure` writes the PNG atomically and records its map geometry in the PNG's text chunk
``imaginejax:map`` (JSON: the map axes' pixel box, its data limits, the path colours), so a reader can find
where any node was drawn (tests check the path's pixels there).
"""
from __future__ import annotations

import json
import os
import textwrap
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from imaginejax.atomic import atomic_path

GT_COLOR = "#2ca02c"
AGENT_COLOR = "#d62728"
VISITED_COLOR = "#1f77b4"
FRONTIER_COLOR = "#ff7f0e"
GRAPH_COLOR = "0.82"
FLOOR_HEIGHT = 1.5        # metres: nodes within this height of the episode's viewpoints are its floor(s)
MAP_KEY = "imaginejax:map"
DPI = 80
METRIC_LABELS = (("nav_error", "NE (m)", "{:.2f}"), ("success", "SR", "{:.0f}"), ("oracle_success", "OSR", "{:.0f}"),
                 ("spl", "SPL", "{:.2f}"), ("trajectory_lengths", "TL (m)", "{:.2f}"), ("nDTW", "nDTW", "{:.2f}"),
                 ("SDTW", "SDTW", "{:.2f}"), ("CLS", "CLS", "{:.2f}"), ("action_steps", "steps", "{:.0f}"))


@dataclass(frozen=True)
class Step:
    """One decision of the agent."""

    t: int
    node: str                                  # viewpoint the agent decides at
    decision: str                              # 'stop' | 'move' | 'move, then forced stop'
    segment: tuple[str, ...] = ()              # viewpoints walked through by the move (teleport path)
    jump: tuple[str, ...] = ()                 # DUET: the stop-time jump to the best stop node
    stop_prob: float | None = None             # softmax of the decision logits at [stop]
    target: str | None = None                  # the chosen GraphMap node (None: stop)
    target_prob: float | None = None           # its probability
    visited: tuple[str, ...] | None = None     # DUET GraphMap: visited nodes at this step (None: unknown)
    frontier: tuple[str, ...] | None = None    # DUET GraphMap: seen, not visited nodes


@dataclass
class EpisodeRecord:
    """Everything one episode figure draws."""

    instr_id: str
    scan: str
    instruction: str
    gt_path: tuple[str, ...]
    trajectory: list                           # DUET [[vp, ...], ...] segments or HAMT / leaderboard rows
    steps: list[Step]
    metrics: dict[str, float] = field(default_factory=dict)
    sub_instructions: list[str] = field(default_factory=list)
    flags: list[bool] | None = None
    noun_phrases: list[list[str]] | None = None  # per sub-instruction
    source: str = ""                           # 'checkpoint ... (family, mode)' / 'predictions FILE'

    @property
    def path(self) -> list[str]:
        return flatten_trajectory(self.trajectory)


def flatten_trajectory(trajectory) -> list[str]:
    """A trajectory (DUET per-step viewpoint segments, or [viewpoint, heading, elevation] rows) -> the
    sequence of viewpoints the agent stood on, consecutive repeats merged."""
    path: list[str] = []
    for step in trajectory:
        vps = [step[0]] if len(step) == 3 and not isinstance(step[1], str) else list(step)
        for vp in vps:
            if not path or path[-1] != vp:
                path.append(vp)
    return path


# ------------------------------------------------------------------------------------------ axes pieces


def floor_nodes(graph, vps: Sequence[str], height: float = FLOOR_HEIGHT) -> np.ndarray:
    """Rows of the graph's nodes on the floors of ``vps`` (|z - z(vp)| < height for some vp)."""
    if not vps:
        return np.arange(len(graph))
    z = graph.positions[:, 2]
    zs = np.array([z[graph.row(v)] for v in vps])
    return np.flatnonzero(np.min(np.abs(z[:, None] - zs[None, :]), 1) < height)


def draw_graph(ax, graph, rows=None, *, node_size: float = 8.0):
    """The navigation graph from above (x, y of the connectivity poses): edges and nodes in grey."""
    rows = np.arange(len(graph)) if rows is None else np.asarray(rows)
    keep = np.zeros(len(graph), bool)
    keep[rows] = True
    xy = graph.positions[:, :2]
    ii, jj = np.nonzero(np.triu(graph.adjacency) & keep[:, None] & keep[None, :])
    if len(ii):
        ax.add_collection(LineCollection(np.stack([xy[ii], xy[jj]], 1), colors=GRAPH_COLOR, linewidths=0.8,
                                         zorder=1))
    ax.scatter(xy[rows, 0], xy[rows, 1], s=node_size, color="0.6", zorder=2, linewidths=0)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xticks([])
    ax.set_yticks([])


def positions(graph, path: Sequence[str]) -> np.ndarray:
    return np.array([graph.positions[graph.row(vp), :2] for vp in path]).reshape(-1, 2)


def draw_path(ax, graph, path: Sequence[str], *, color: str, label: str | None = None, lw: float = 2.0,
              offset: float = 0.0, ls: str = "-", marker_size: float = 0.0, numbers: bool = False,
              zorder: float = 3.0, end_marker: bool = True):
    """A viewpoint sequence as a line over the graph (``offset`` metres to tell overlapping paths apart);
    ``marker_size``: a dot on every node; ``numbers``: each node's index along the path."""
    xy = positions(graph, path) + offset
    (line,) = ax.plot(xy[:, 0], xy[:, 1], color=color, lw=lw, ls=ls, label=label, zorder=zorder,
                      marker="o" if marker_size else None, markersize=marker_size, markeredgewidth=0)
    if end_marker and len(xy):
        ax.scatter(xy[-1:, 0], xy[-1:, 1], color=color, s=40, marker="s", zorder=zorder + 0.1)
    if numbers:
        for i, (x, y) in enumerate(xy):
            ax.annotate(str(i), (x, y), xytext=(4, 4), textcoords="offset points", fontsize=7, color=color,
                        zorder=zorder + 0.2)
    return line


def mark_start_goal(ax, graph, gt_path: Sequence[str], *, zorder: float = 2.5):
    """Start (black ring) and goal (gold star) of the ground-truth path, below the paths."""
    s, g = positions(graph, [gt_path[0], gt_path[-1]])
    ax.scatter(*s, s=110, marker="o", facecolor="none", edgecolor="k", lw=1.5, zorder=zorder, label="start")
    ax.scatter(*g, s=170, marker="*", color="gold", edgecolor="k", lw=0.6, zorder=zorder, label="goal")


def focus(ax, graph, vps: Sequence[str], margin: float = 1.5, min_span: float = 8.0):
    """Limit the axes to the box around ``vps`` plus ``margin`` metres (at least ``min_span`` metres wide
    and high, centred)."""
    xy = positions(graph, list(dict.fromkeys(vps)))
    lo, hi = xy.min(0) - margin, xy.max(0) + margin
    grow = np.maximum(min_span - (hi - lo), 0.0) / 2
    lo, hi = lo - grow, hi + grow
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])


def draw_gmap(ax, graph, step: Step, *, node_size: float = 30.0):
    """DUET's GraphMap at one step: visited (blue), frontier (orange rings), the current node (black),
    the chosen node (red cross)."""
    if step.visited:
        xy = positions(graph, step.visited)
        ax.scatter(xy[:, 0], xy[:, 1], s=node_size, color=VISITED_COLOR, zorder=4, linewidths=0)
    if step.frontier:
        xy = positions(graph, step.frontier)
        ax.scatter(xy[:, 0], xy[:, 1], s=node_size, facecolor="none", edgecolor=FRONTIER_COLOR, lw=1.4, zorder=4)
    cur = positions(graph, [step.node])
    ax.scatter(cur[:, 0], cur[:, 1], s=node_size * 0.6, color="k", zorder=5, linewidths=0)
    if step.target is not None:
        tgt = positions(graph, [step.target])
        ax.scatter(tgt[:, 0], tgt[:, 1], s=node_size * 1.6, marker="x", color=AGENT_COLOR, lw=1.8, zorder=6)


def step_title(step: Step) -> str:
    head = f"t={step.t}"
    if step.stop_prob is not None:
        head += f"  p(stop)={step.stop_prob:.2f}"
    if step.decision == "stop":
        return head + "\nSTOP"
    tail = f"go {step.target[:6]}" if step.target else "go"
    if step.target_prob is not None:
        tail += f" ({step.target_prob:.2f})"
    if step.decision != "move":
        tail += ", forced stop"
    return head + "\n" + tail


def draw_stop_probabilities(ax, steps: Sequence[Step]):
    """Per step: the stop probability (bars) and the decision (STOP / the chosen node's probability)."""
    ts = [s.t for s in steps]
    probs = [np.nan if s.stop_prob is None else s.stop_prob for s in steps]
    known = not all(np.isnan(probs))
    if known:
        ax.bar(ts, np.nan_to_num(probs), color=["#444" if s.decision == "stop" else "#999" for s in steps], width=0.6)
        ax.plot(ts, [np.nan if s.target_prob is None else s.target_prob for s in steps], "o", color=AGENT_COLOR,
                ms=4, label="p(chosen node)")
        ax.set_ylim(0, 1.18)
        ax.axhline(0.5, color="0.8", lw=0.6, zorder=0)
        ax.legend(fontsize=7, loc="upper left", frameon=False)
    else:
        ax.set_ylim(0, 1.18)
        ax.text(0.5, 0.5, "no decision scores in a predictions file", transform=ax.transAxes, ha="center",
                va="center", fontsize=8, color="0.4")
    for s in steps:
        ax.text(s.t, 1.05, "STOP" if s.decision == "stop" else ("go+stop" if s.decision != "move" else "go"),
                ha="center", fontsize=6.5, color="k" if s.decision == "stop" else "0.35")
    ax.set_xticks(ts)
    ax.set_xlim(min(ts, default=0) - 0.6, max(ts, default=0) + 0.6)
    ax.set_xlabel("step", fontsize=8)
    ax.set_ylabel("p(stop)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.set_title("stop probability and decision per step", fontsize=9)


def instruction_lines(record: EpisodeRecord, width: int = 95) -> list[tuple[str, dict]]:
    """(text, style) lines: the instruction, then each sub-instruction with its flag and noun phrases."""
    lines = [(ln, {"fontsize": 8.5}) for ln in textwrap.wrap(record.instruction, width)]
    if record.sub_instructions:
        lines.append(("", {}))
        for k, text in enumerate(record.sub_instructions):
            imagined = bool(record.flags and k < len(record.flags) and record.flags[k])
            tag = "[imagined]" if imagined else "[no image]" if record.flags is not None else ""
            nps = record.noun_phrases[k] if record.noun_phrases and k < len(record.noun_phrases) else []
            body = f"{k}. {tag} {text}" + (f"   | NP: {', '.join(nps)}" if nps else "")
            style = {"fontsize": 8, "color": "#6a1b9a" if imagined else "0.25",
                     "fontweight": "bold" if imagined else "normal"}
            for j, ln in enumerate(textwrap.wrap(body, width, subsequent_indent="     ")):
                lines.append((ln, style))
    return lines


def metrics_text(metrics: dict) -> str:
    parts = [f"{label} {fmt.format(metrics[key])}" for key, label, fmt in METRIC_LABELS if key in metrics]
    return "   ".join(parts)


# ------------------------------------------------------------------------------------------ the figure


def episode_figure(record: EpisodeRecord, graph, images: dict[int, np.ndarray | None] | None = None,
                   *, gmap_columns: int = 6, dpi: int = DPI):
    """The episode's figure (a matplotlib Figure on the Agg canvas; nothing is shown or kept by pyplot)."""
    images = images or {}
    steps = record.steps
    gmap_steps = [s for s in steps if s.visited is not None]
    n_gmap_rows = -(-len(gmap_steps) // gmap_columns) if gmap_steps else 0
    text_lines = instruction_lines(record)
    text_h = 0.17 * len(text_lines) + 0.5
    img_h = 1.9 if images else 0.0
    map_h = 6.2
    gmap_h = 2.25 * n_gmap_rows
    height = map_h + text_h + img_h + gmap_h + 0.6
    fig = Figure(figsize=(14, height), dpi=dpi)
    FigureCanvasAgg(fig)
    heights = [text_h, img_h, map_h, gmap_h]
    keep = [h > 0 for h in heights]
    outer = fig.add_gridspec(sum(keep), 1, height_ratios=[h for h, k in zip(heights, keep) if k],
                             left=0.03, right=0.985, top=1 - 0.45 / height, bottom=0.15 / height, hspace=0.25)
    rows = iter(range(sum(keep)))
    mode = f"   ({record.source})" if record.source else ""
    fig.suptitle(f"{record.instr_id}  scan {record.scan}{mode}", fontsize=11, fontweight="bold",
                 y=1 - 0.12 / height, va="top")

    # instruction and sub-instructions
    ax_text = fig.add_subplot(outer[next(rows)])
    ax_text.axis("off")
    step_y = 1.0 / max(len(text_lines), 1)
    for i, (line, style) in enumerate(text_lines):
        ax_text.text(0.0, 1 - (i + 0.5) * step_y, line, transform=ax_text.transAxes, va="center", ha="left",
                     family="DejaVu Sans", **style)

    # imagination images
    if images:
        cells = outer[next(rows)].subgridspec(1, max(len(images), 6), wspace=0.08)
        for j, (k, img) in enumerate(sorted(images.items())):
            ax = fig.add_subplot(cells[0, j])
            ax.set_xticks([])
            ax.set_yticks([])
            if img is None:
                ax.text(0.5, 0.5, "no image\nin the folder", ha="center", va="center", fontsize=7, color="0.4",
                        transform=ax.transAxes)
            else:
                ax.imshow(img, interpolation="nearest")
            text = record.sub_instructions[k] if k < len(record.sub_instructions) else ""
            ax.set_title(f"{k}. " + textwrap.shorten(text, 34, placeholder="..."), fontsize=7)

    # the map, the stop probabilities and the metrics
    mid = outer[next(rows)].subgridspec(1, 2, width_ratios=[1.35, 1.0], wspace=0.08)
    ax_map = fig.add_subplot(mid[0, 0])
    path = record.path
    seen = set(path) | set(record.gt_path)
    for s in gmap_steps:
        seen |= set(s.frontier or ()) | set(s.visited or ())
    draw_graph(ax_map, graph, floor_nodes(graph, sorted(seen)))
    final = gmap_steps[-1] if gmap_steps else None
    if final is not None and final.frontier:
        xy = positions(graph, final.frontier)
        ax_map.scatter(xy[:, 0], xy[:, 1], s=40, facecolor="none", edgecolor=FRONTIER_COLOR, lw=1.2, zorder=2.6,
                       label="GraphMap frontier (last step)")
    mark_start_goal(ax_map, graph, record.gt_path)
    draw_path(ax_map, graph, record.gt_path, color=GT_COLOR, label="ground truth", lw=5, marker_size=9,
              zorder=3, end_marker=False)
    draw_path(ax_map, graph, path, color=AGENT_COLOR, label="agent", lw=2, marker_size=6, numbers=True,
              zorder=4)
    focus(ax_map, graph, sorted(seen))
    # below the map, so that no node hides behind it
    ax_map.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.005), ncol=6, frameon=False)
    ax_map.set_title("navigation graph from above (x, y in metres; agent nodes numbered along its path)",
                     fontsize=9)

    right = mid[0, 1].subgridspec(2, 1, height_ratios=[1.0, 0.32], hspace=0.35)
    draw_stop_probabilities(fig.add_subplot(right[0, 0]), steps)
    ax_m = fig.add_subplot(right[1, 0])
    ax_m.axis("off")
    ax_m.set_title("episode metrics", fontsize=9)
    metric_str = metrics_text(record.metrics) or "no ground truth: no metrics"
    ax_m.text(0.0, 0.5, "\n".join(textwrap.wrap(metric_str, 60)), transform=ax_m.transAxes, va="center",
              ha="left", fontsize=9, family="DejaVu Sans Mono")

    # the GraphMap, step by step
    if gmap_steps:
        grid = outer[next(rows)].subgridspec(n_gmap_rows, gmap_columns, wspace=0.06, hspace=0.45)
        rows_on_floor = floor_nodes(graph, sorted(seen))
        for i, step in enumerate(gmap_steps):
            ax = fig.add_subplot(grid[i // gmap_columns, i % gmap_columns])
            draw_graph(ax, graph, rows_on_floor, node_size=3)
            draw_path(ax, graph, record.gt_path, color=GT_COLOR, lw=3, zorder=3, end_marker=False)
            draw_gmap(ax, graph, step)
            focus(ax, graph, sorted(seen))
            ax.set_title(step_title(step), fontsize=7)
    fig._imaginejax_map_axes = ax_map
    return fig


def map_geometry(fig) -> dict:
    """Where the map was drawn, in PNG pixels (origin top left): its axes box and data limits, with the
    figure drawn first (equal aspect settles the limits at draw time)."""
    fig.canvas.draw()
    ax = fig._imaginejax_map_axes
    w, h = fig.canvas.get_width_height()
    x0, y0, x1, y1 = ax.get_window_extent().extents
    return {"size": [int(w), int(h)], "axes_px": [float(x0), float(h - y1), float(x1), float(h - y0)],
            "xlim": [float(v) for v in ax.get_xlim()], "ylim": [float(v) for v in ax.get_ylim()],
            "agent_color": AGENT_COLOR, "gt_color": GT_COLOR}


def project(geometry: dict, xy: np.ndarray) -> np.ndarray:
    """Graph x, y (metres) -> PNG pixel (column, row) of the map recorded by :func:`map_geometry`."""
    (x0, top, x1, bottom), (a, b), (c, d) = geometry["axes_px"], geometry["xlim"], geometry["ylim"]
    xy = np.asarray(xy, float)
    col = x0 + (xy[..., 0] - a) / (b - a) * (x1 - x0)
    row = bottom - (xy[..., 1] - c) / (d - c) * (bottom - top)
    return np.stack([col, row], -1)


def save_figure(fig, out: str | os.PathLike, metadata: dict | None = None) -> None:
    """PNG, written atomically (``imaginejax.atomic``)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", dpi=fig.dpi, metadata=metadata or {})


def save_episode_figure(record: EpisodeRecord, graph, out: str | os.PathLike,
                        images: dict[int, np.ndarray | None] | None = None, *, dpi: int = DPI) -> dict:
    """Draw and write the episode's PNG; returns the map geometry (also in the PNG's ``imaginejax:map``)."""
    fig = episode_figure(record, graph, images, dpi=dpi)
    geometry = map_geometry(fig)
    save_figure(fig, out, {MAP_KEY: json.dumps(geometry), "Software": "imaginejax show episode"})
    return geometry
