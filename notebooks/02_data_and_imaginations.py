# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 2. Data and imaginations
#
# VLN-Imagine splits an R2R instruction into sub-instructions (FG-R2R), keeps those that name a visual
# landmark (the "True" flags), draws each kept sub-instruction with SDXL and encodes the picture with
# ViT-B/16; the cosine loss aligns each imagination with the text of its noun phrases.
#
# This notebook walks one episode of the bundled **sample world** (`imaginejax.data.sample_world`: real
# scans, R2R / FG-R2R text and the paper's flags; synthetic view and imagination features that carry the
# landmark words): instruction, sub-instructions and their BERT token spans, flags (the paper's and our
# spaCy filter's), noun phrases, imaginations drawn by the tiny offline random-weight SDXL pipeline (so the
# pictures are noise: the point is the pipeline, not the art), and the nearest views of each imagination
# feature along the ground-truth path.

# %%
import sys

import matplotlib.pyplot as plt
import numpy as np

print("kernel python:", sys.executable)

from imaginejax.data.sample_world import load_sample_world
from imaginejax.data.tokenizer import load_bert_tokenizer
from imaginejax.imagine import segment

world = load_sample_world()
episodes = world.episodes("val_seen", tokenize=True)
noun_phrases = world.noun_phrases("val_seen")
tokenizer = load_bert_tokenizer()
print(f"sample world at {world.root.name}: {len(world.scans)} scans, {len(episodes)} val_seen instructions")

# the episode with the most sub-instructions flagged "True"
episode = max(episodes, key=lambda e: (e.num_imaginations, len(e.sub_instructions)))
tokens = tokenizer.convert_ids_to_tokens(list(episode.instr_encoding))
spans, scores = segment.fgr2r_spans(tokens, [list(s) for s in episode.sub_instructions], tokenizer,
                                    where=episode.instr_id)
print(f"{episode.instr_id} (scan {episode.scan}, {len(episode.path)} viewpoints)")
print(episode.instruction)

# %% [markdown]
# ## Sub-instructions, flags and noun phrases
# Spans are inclusive indices into the BERT encoding (`[CLS]` = 0), as in VLN-Imagine's segmentation files.
# "paper" is the R2R-Imagine flag; "filter" is `LandmarkFilter` (spaCy + the landmark blacklist) on the
# FG-R2R sub-instruction text.

# %%
from imaginejax.imagine.landmarks import LandmarkFilter

landmarks = LandmarkFilter()
texts = [" ".join(s) for s in episode.sub_instructions]
our_flags = landmarks.flags(texts)
nps = noun_phrases[episode.instr_id]
print(f"{'k':>2} {'span':>9} {'paper':>6} {'filter':>6}  sub-instruction  |  noun phrases")
for k, (text, span) in enumerate(zip(texts, spans)):
    phrases = [" ".join(tokens[s:e + 1]) for s, e in nps[k]]
    print(f"{k:2d} {str(list(span)):>9} {str(episode.imagine_flags[k]):>6} {str(our_flags[k]):>6}  {text}  |  {phrases}")

seg = segment.rule_based_segment(episode.instruction, instr_id=episode.instr_id, tokenizer=tokenizer)
print("\nrule-based segmentation of the raw text (for new instructions):")
for text, span in zip(seg.sub_instructions, seg.spans):
    print(f"  {str(list(span)):>9}  {text}")

# %%
# the instruction's tokens coloured by sub-instruction, noun-phrase tokens in bold and underlined
PER_ROW = 12
n_rows = -(-len(tokens) // PER_ROW)
fig, ax = plt.subplots(figsize=(12, 0.7 * n_rows + 0.5))
colors = plt.cm.tab10(np.arange(len(spans)) % 10)
np_tokens = {t for k in range(len(nps)) for s, e in nps[k] for t in range(s, e + 1)}
for i, t in enumerate(tokens):
    row, col = divmod(i, PER_ROW)
    owner = [k for k, (s, e) in enumerate(spans) if s <= i <= e]
    c = colors[owner[0]] if owner else (0.85, 0.85, 0.85, 1)
    y = n_rows - 1 - row
    ax.add_patch(plt.Rectangle((col, y + 0.1), 0.95, 0.8, color=c, alpha=0.45))
    ax.text(col + 0.475, y + 0.5, t, ha="center", va="center", fontsize=9,
            fontweight="bold" if i in np_tokens else "normal")
    if i in np_tokens:
        ax.plot([col + 0.05, col + 0.9], [y + 0.18, y + 0.18], color="k", lw=1.5)
ax.set_xlim(0, PER_ROW)
ax.set_ylim(0, n_rows)
ax.axis("off")
ax.set_title("BERT tokens coloured by sub-instruction (bold, underlined: noun phrases)")
plt.show()

# %% [markdown]
# ## Imaginations as an image grid
# One prompt per "True" sub-instruction (`imaginejax.imagine.prompts.make_prompt`), drawn by the tiny
# offline SDXL pipeline of `imaginejax.imagine.testing` (random weights, 2 steps, 64x64). With the real
# SDXL weights, `imaginejax imagine generate` makes the 1024x1024 images the paper used.

# %%
import torch

from imaginejax.imagine.generate import item_seed
from imaginejax.imagine.prompts import make_prompt
from imaginejax.imagine.testing import build_tiny_sdxl

pipe = build_tiny_sdxl(seed=0)
pipe.set_progress_bar_config(disable=True)
true_k = [k for k, f in enumerate(episode.imagine_flags) if f]
prompts = [make_prompt(texts[k]) for k in true_k]
images = pipe(prompt=[p for p, _ in prompts], negative_prompt=[n for _, n in prompts], num_inference_steps=2,
              guidance_scale=5.0, height=64, width=64, output_type="np",
              generator=[torch.Generator().manual_seed(item_seed(episode.instr_id, k)) for k in true_k]).images

# drawn as `imaginejax imagine show` draws an `imagine generate` folder (imaginejax.viz.grid): the
# sub-instructions, their noun phrases, and the image of each imagined one
from IPython.display import display

from imaginejax.viz.grid import GridEntry, imagination_grid
from imaginejax.data.segmentation import phrase_text

entry = GridEntry(episode.instr_id, episode.instruction, texts, [bool(f) for f in episode.imagine_flags],
                  noun_phrases=[[phrase_text(tokens, sp) for sp in (nps[k] if k < len(nps) else [])] for k in range(len(texts))],
                  images={k: (img * 255).round().astype(np.uint8) for k, img in zip(true_k, images)})
display(imagination_grid([entry], title="imaginations (tiny random-weight SDXL)"))

# %% [markdown]
# ## The imagination features and their nearest views
# The sample world's imagination feature of sub-instruction k stands in for the ViT feature of its image
# (the word vectors of its noun phrases + noise); a view feature is the area-weighted sum of the vectors of
# the objects the view shows. For each imagination: cosine similarity with every view (36 per viewpoint) of
# every viewpoint on the ground-truth path. The white boxes mark the path step FG-R2R's `chunk_view` assigns
# to the sub-instruction (its end viewpoint).

# %%
with world.imagination_store("val_seen") as store:
    imag = store.get(episode.instr_id, episode.num_imaginations)          # (n_true, D)
with world.view_store() as views:
    path_views = np.stack([views.get(episode.scan, vp) for vp in episode.path])   # (P, 36, D)


def unit(x):
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-8)


cos = np.einsum("kd,pvd->kpv", unit(imag), unit(path_views))            # (n_true, P, 36)
best_per_vp = cos.max(-1)                                                 # (n_true, P)
referent = [int(episode.chunk_view[k][1]) - 1 for k in true_k]

fig, ax = plt.subplots(figsize=(1.0 + 0.9 * len(episode.path), 0.6 + 0.55 * len(true_k)))
im = ax.imshow(best_per_vp, cmap="viridis", aspect="auto")
for row, col in enumerate(referent):
    ax.add_patch(plt.Rectangle((col - 0.5, row - 0.5), 1, 1, fill=False, ec="white", lw=2))
ax.set_xticks(range(len(episode.path)))
ax.set_xticklabels([f"step {i}\n{vp[:6]}" for i, vp in enumerate(episode.path)], fontsize=7)
ax.set_yticks(range(len(true_k)))
ax.set_yticklabels([texts[k][:30] for k in true_k], fontsize=7)
fig.colorbar(im, ax=ax, label="max cosine over the 36 views")
ax.set_title("imagination vs. views along the ground-truth path")
fig.tight_layout()
plt.show()

print("top-3 views (path step, view index, cosine) of each imagination:")
for row, k in enumerate(true_k):
    flat = np.argsort(-cos[row].ravel(), kind="stable")[:3]
    best = [(int(i // 36), int(i % 36), round(float(cos[row].ravel()[i]), 3)) for i in flat]
    print(f"  {k}: {texts[k]!r:40s} referent step {referent[row]}  ->  {best}")
