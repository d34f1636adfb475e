"""A static page of many episode figures: DIR/index.html + DIR/episodes/<instr_id>.png, no server.

The page lists the episodes (id, scan, source, the metrics of each, their mean), links each to its
figure and shows the figures in order. A small inline script counts, once the page has loaded, the
images that decoded (``complete`` and ``naturalWidth > 0``) and writes the count into
``<p id="image-status" data-loaded=N data-total=M>``, so a headless browser can confirm that every
picture loads (tests do, with chromium --dump-dom).
"""
from __future__ import annotations

import html
import os
from pathlib import Path
from typing import Sequence

from imaginejax.atomic import atomic_write_text
from imaginejax.viz.episode import METRIC_LABELS, EpisodeRecord, save_episode_figure

FIGURES = "episodes"

_STYLE = """
body { font-family: sans-serif; margin: 1.5em; color: #222; background: #fff; }
table { border-collapse: collapse; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.6em; text-align: right; }
th:first-child, td:first-child, td.text { text-align: left; }
section { margin-top: 2em; }
img { max-width: 100%; border: 1px solid #ddd; }
.imagined { color: #6a1b9a; font-weight: bold; }
"""

_SCRIPT = """
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var ok = imgs.filter(function (i) { return i.complete && i.naturalWidth > 0; }).length;
  var s = document.getElementById('image-status');
  s.setAttribute('data-loaded', String(ok));
  s.setAttribute('data-total', String(imgs.length));
  s.textContent = ok + ' of ' + imgs.length + ' figures loaded';
});
"""


def figure_name(instr_id: str) -> str:
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in instr_id)
    return f"{FIGURES}/{safe}.png"


def _metric_cells(metrics: dict) -> str:
    return "".join(f"<td>{fmt.format(metrics[k])}</td>" if k in metrics else "<td>-</td>"
                   for k, _, fmt in METRIC_LABELS)


def page(records: Sequence[EpisodeRecord], *, title: str) -> str:
    """The HTML text of the page (figures at :func:`figure_name` relative to it)."""
    esc = html.escape
    head = "".join(f"<th>{esc(label)}</th>" for _, label, _ in METRIC_LABELS)
    rows = []
    for r in records:
        rows.append(f'<tr><td><a href="#ep-{esc(r.instr_id)}">{esc(r.instr_id)}</a></td>'
                    f'<td class="text">{esc(r.scan)}</td>{_metric_cells(r.metrics)}</tr>')
    scored = [r.metrics for r in records if r.metrics]
    if scored:
        mean = {k: sum(m[k] for m in scored) / len(scored) for k, _, _ in METRIC_LABELS if all(k in m for m in scored)}
        rows.append(f'<tr><th>mean ({len(scored)})</th><th></th>'
                    + "".join(f"<th>{fmt.format(mean[k])}</th>" if k in mean else "<th>-</th>"
                              for k, _, fmt in METRIC_LABELS) + "</tr>")
    sections = []
    for r in records:
        subs = []
        for k, text in enumerate(r.sub_instructions):
            imagined = bool(r.flags and k < len(r.flags) and r.flags[k])
            cls = ' class="imagined"' if imagined else ""
            subs.append(f"<li{cls}>{'[imagined] ' if imagined else ''}{esc(text)}</li>")
        sections.append(
            f'<section id="ep-{esc(r.instr_id)}"><h2>{esc(r.instr_id)} <small>scan {esc(r.scan)}</small></h2>'
            f"<p>{esc(r.instruction)}</p>" + (f"<ol start=\"0\">{''.join(subs)}</ol>" if subs else "")
            + f'<p><small>{esc(r.source)}</small></p>'
            f'<img src="{esc(figure_name(r.instr_id))}" alt="episode {esc(r.instr_id)}"></section>')
    return (f"<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>{esc(title)}</title>"
            f"<style>{_STYLE}</style></head><body><h1>{esc(title)}</h1>"
            f'<p id="image-status" data-loaded="" data-total="">figures loading</p>'
            f"<table><tr><th>episode</th><th>scan</th>{head}</tr>{''.join(rows)}</table>"
            f"{''.join(sections)}<script>{_SCRIPT}</script></body></html>\n")


def write_page(folder: str | os.PathLike, records: Sequence[EpisodeRecord], graphs: dict, images_of,
               *, title: str, dpi: int = 80) -> Path:
    """Draw every record's figure into ``folder``/episodes/ and write ``folder``/index.html (atomically).
    ``images_of(record)`` -> the record's {k: image} (or {})."""
    folder = Path(folder)
    for r in records:
        save_episode_figure(r, graphs[r.scan], folder / figure_name(r.instr_id), images_of(r), dpi=dpi)
    return atomic_write_text(folder / "index.html", page(records, title=title))
