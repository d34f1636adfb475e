"""The imagination grid: for each instruction, its sub-instructions with their noun phrases next to the
images that were drawn for them.

    entries = grid_entries(segmentations, flags, images=ImageFolder(DIR), noun_phrases=...)
    fig = imagination_grid(entries)             # a matplotlib Figure on the Agg canvas
    save_imagination_grid(entries, "grid.png")

One row per instruction: a text cell (the instruction id, every sub-instruction with its flag; an imagined
one names the column of its image) and one cell per imagined ('True') sub-instruction: its image (a grey
"no image" cell when the folder has none), the sub-instruction and its noun phrases under it.
"""
from __future__ import annotations

import textwrap
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from imaginejax.data.segmentation import phrase_text
from imaginejax.errors import DataError
from imaginejax.viz.episode import save_figure

IMAGINED_COLOR = "#6a1b9a"


@dataclass
class GridEntry:
    instr_id: str
    instruction: str
    sub_instructions: list[str]
    flags: list[bool]
    noun_phrases: list[list[str]] = field(default_factory=list)   # per sub-instruction ([] when unknown)
    images: dict[int, np.ndarray | None] = field(default_factory=dict)  # imagined k -> image (None: none)

    @property
    def imagined(self) -> list[int]:
        return [k for k, f in enumerate(self.flags) if f]


def grid_entries(segmentations, flags: Mapping[str, Sequence], *, images=None,
                 noun_phrases: Mapping[str, list] | None = None, flags_source: str = "flags") -> list[GridEntry]:
    """GridEntries of ``segmentations`` (``imaginejax.imagine.segment.SubInstructions``) with their flags
    ('True' / 'False' strings or bools), images from an :class:`imaginejax.imagine.images.ImageFolder` and noun
    phrases: ``noun_phrases`` {instr_id: per sub-instruction inclusive BERT-token spans} (the official
    segmentation file's ``noun_phrase_indices``), or None for none."""
    out = []
    for seg in segmentations:
        if seg.instr_id not in flags:
            raise DataError(f"{flags_source}: no flags for instruction {seg.instr_id}")
        f = [x if isinstance(x, bool) else _flag(x, seg.instr_id, flags_source) for x in flags[seg.instr_id]]
        if len(f) != len(seg.sub_instructions):
            raise DataError(f"{flags_source}: instruction {seg.instr_id} has {len(f)} flags but "
                            f"{len(seg.sub_instructions)} sub-instructions")
        nps: list[list[str]] = []
        if noun_phrases is not None:
            spans = noun_phrases.get(seg.instr_id)
            if spans is None:
                raise DataError(f"noun phrases: no record for instruction {seg.instr_id}")
            nps = [[phrase_text(seg.tokens, sp) for sp in (spans[k] if k < len(spans) else [])]
                   for k in range(len(seg.sub_instructions))]
        imgs = {} if images is None else {k: images.load(seg.instr_id, k) for k, x in enumerate(f) if x}
        out.append(GridEntry(seg.instr_id, seg.instruction, list(seg.sub_instructions), f, nps, imgs))
    return out


def _flag(value, instr_id, source) -> bool:
    if value not in ("True", "False"):
        raise DataError(f"{source}: instruction {instr_id}: flag {value!r} is not 'True' / 'False'")
    return value == "True"


def imagination_grid(entries: Sequence[GridEntry], *, cell: float = 2.1, text_width: float = 4.6, dpi: int = 80,
                     title: str | None = None):
    """The grid as a Figure (see the module docstring)."""
    if not entries:
        raise DataError("imagination grid: no instructions to draw")
    cols = max([len(e.imagined) for e in entries] + [1])
    row_h = cell + 1.05
    width = text_width + cols * cell + 0.4
    height = row_h * len(entries) + (0.5 if title else 0.15)
    fig = Figure(figsize=(width, height), dpi=dpi)
    FigureCanvasAgg(fig)
    top = 1 - (0.5 if title else 0.15) / height
    gs = fig.add_gridspec(len(entries), cols + 1, width_ratios=[text_width] + [cell] * cols, left=0.01,
                          right=0.995, top=top, bottom=0.02, wspace=0.06, hspace=0.12)
    if title:
        fig.suptitle(title, fontsize=11, fontweight="bold", y=1 - 0.08 / height, va="top")
    for r, e in enumerate(entries):
        ax = fig.add_subplot(gs[r, 0])
        ax.axis("off")
        lines = [(e.instr_id, dict(fontweight="bold", fontsize=8.5, color="k"))]
        col_of = {k: j + 1 for j, k in enumerate(e.imagined)}
        for k, text in enumerate(e.sub_instructions):
            mark = f"[img {col_of[k]}]" if k in col_of else "[no img]"
            style = dict(fontsize=7.2, color=IMAGINED_COLOR if k in col_of else "0.35",
                         fontweight="bold" if k in col_of else "normal")
            for j, ln in enumerate(textwrap.wrap(f"{k}. {mark} {text}", 62, subsequent_indent="    ")):
                lines.append((ln, style))
        dy = min(1.0 / max(len(lines), 1), 0.11)
        for i, (ln, style) in enumerate(lines):
            ax.text(0.0, 1 - (i + 0.5) * dy, ln, transform=ax.transAxes, ha="left", va="center", **style)
        for j, k in enumerate(e.imagined):
            axi = fig.add_subplot(gs[r, j + 1])
            axi.set_xticks([])
            axi.set_yticks([])
            img = e.images.get(k)
            if img is None:
                axi.set_facecolor("0.92")
                axi.text(0.5, 0.5, "no image", ha="center", va="center", fontsize=8, color="0.4",
                         transform=axi.transAxes)
            else:
                axi.imshow(img, interpolation="nearest")
            nps = e.noun_phrases[k] if k < len(e.noun_phrases) else []
            caption = textwrap.fill(f"{j + 1} ({k}). {e.sub_instructions[k]}", 30, max_lines=2, placeholder="...")
            if nps:
                caption += "\n" + textwrap.fill("NP: " + ", ".join(nps), 30, max_lines=2, placeholder="...")
            axi.set_xlabel(caption, fontsize=6.5, color=IMAGINED_COLOR, labelpad=2)
    return fig


def save_imagination_grid(entries: Sequence[GridEntry], out, **kwargs) -> tuple[int, int]:
    """Write the grid's PNG atomically; returns its (width, height) in pixels."""
    fig = imagination_grid(entries, **kwargs)
    save_figure(fig, out, {"Software": "imaginejax imagine show"})
    return fig.canvas.get_width_height()
