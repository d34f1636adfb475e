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
# # 4. Imaginations as pivots between language and observations
#
# The paper's qualitative analysis (Figures 4-6) asks, for each cross-modal attention head, (1) how strongly a
# sub-instruction's tokens are attended by its imagination, and (2) which observation views that imagination
# is tied to at the step its referent is first visible. DUET's cross-modal layers update only the visual
# stream (views / map nodes attend to cat(text, imaginations); text and imaginations are never queries), so
# `imaginejax.analysis.attention` defines the two relations precisely:
#
# 1. **sub-instruction <- imagination** (`imagination_text_attention`, `sub_instruction_attention`): imagination
#    token k is used as a query of layer l's cross-attention (its query projection) over the text keys (its key
#    projection), per head; `mass` = the probability it puts on the tokens of sub-instruction k, `lift` = mass /
#    the share of the valid tokens the sub-instruction holds (1 = no preference).
# 2. **imagination <- views** (`imagination_view_attention`): the real cross-attention column of imagination
#    k in the fine-scale (viewpoint) encoder: how much attention each view pays to it, normalised over the
#    views (`share`), at the first step the referent viewpoint of sub-instruction k is a candidate view.
#
# Here the analysis runs on the duet_tiny fixture (random seeded weights: no head has learnt anything, so
# expect lifts near 1 and shares near uniform; on a trained checkpoint the same calls give the paper's
# pivots): the recorded teacher-forced run, whose agent follows the ground truth so the referents come into
# view. The fixture has no FG-R2R `chunk_view`, so each ground-truth path is split evenly among its
# sub-instructions (`even_chunk_view`). The same analysis runs from the command line:
# `imaginejax analyze attention --recording tests/data/reference/duet_tiny --run teacher --out pivots.json`.

# %%
import json
import pathlib
import sys

import matplotlib.pyplot as plt
import numpy as np

print("kernel python:", sys.executable)


def repo_root() -> pathlib.Path:
    here = pathlib.Path.cwd().resolve()
    for p in (here, *here.parents):
        if (p / "pyproject.toml").is_file() and (p / "tests" / "data").is_dir():
            return p
    raise FileNotFoundError("run this notebook inside the imaginejax repository")


ROOT = repo_root()
FIXTURE = ROOT / "tests" / "data" / "reference" / "duet_tiny"

from imaginejax.checkpoints_convert.duet import import_duet_checkpoint
from imaginejax.analysis import attention, recorded

heads = json.loads((FIXTURE / "config.json").read_text())["num_attention_heads"]
params, _, config = import_duet_checkpoint(FIXTURE / "state_dict.pt", num_heads=heads)
run = recorded.load_recorded_run(FIXTURE, "teacher")
pivots = attention.analyze_pivots(params, config, run)
n_layers, n_heads = config.num_x_layers, config.num_attention_heads
head_names = [f"L{n}H{h}" for n in range(n_layers) for h in range(n_heads)]
pairs = [(int(b), int(k)) for b, k in zip(*np.nonzero(run.imagine_masks))]
print(f"run {run.run!r}: {len(run.steps)} navigation steps, imaginations (item, sub-instruction): {pairs}")
for b, k in pairs:
    s, e = run.sub_instr_segs[b][k]
    t = pivots.referent_step[b, k]
    print(f"  item {b} ({run.instr_ids[b]}), sub-instruction {k} = tokens {s}..{e}: referent first a candidate "
          f"at step {t}" + (f", viewpoint token {pivots.referent_token[b, k]}" if t >= 0 else " (never)"))

# %% [markdown]
# ## (1) How strongly each sub-instruction's tokens are attended by its imagination, per head

# %%
fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), sharey=True)
for ax, scale in zip(axes, attention.SCALES):
    lift = np.stack([pivots.lift[scale][:, b, :, k].reshape(-1) for b, k in pairs], axis=1)   # (layers*heads, pairs)
    im = ax.imshow(lift, cmap="RdBu_r", vmin=0, vmax=2, aspect="auto")
    for (i, j), v in np.ndenumerate(lift):
        ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=7)
    ax.set_xticks(range(len(pairs)))
    ax.set_xticklabels([f"item {b}\nsub {k}" for b, k in pairs], fontsize=8)
    ax.set_yticks(range(len(head_names)))
    ax.set_yticklabels(head_names, fontsize=8)
    ax.set_title(f"{scale} encoder", fontsize=9)
fig.colorbar(im, ax=axes, label="mass / chance")
fig.suptitle("lift of imagination k on the tokens of sub-instruction k, per head")
plt.show()

# %%
# one imagination in detail: its distribution over the text tokens, per head (fine-scale encoder)
b, k = pairs[0]
probs = pivots.text_probs["viewpoint"][:, b, :, k].reshape(n_layers * n_heads, -1)
valid = run.txt_masks[b]
n_tok = int(valid.sum())
s, e = run.sub_instr_segs[b][k]
fig, ax = plt.subplots(figsize=(11, 3))
im = ax.imshow(probs[:, :n_tok], cmap="viridis", aspect="auto")
ax.add_patch(plt.Rectangle((s - 0.5, -0.5), e - s + 1, len(head_names), fill=False, ec="red", lw=2))
ax.set_xticks(range(n_tok))
ax.set_xticklabels([f"{i}\n{run.txt_ids[b, i]}" for i in range(n_tok)], fontsize=7)
ax.set_yticks(range(len(head_names)))
ax.set_yticklabels(head_names, fontsize=8)
ax.set_xlabel("text token (index / id); red: sub-instruction %d" % k)
ax.set_title(f"item {b}: imagination {k} as a query over the text (fine-scale cross-attention projections)")
fig.colorbar(im, ax=ax, label="probability")
plt.show()

# %% [markdown]
# ### Top-k tokens per head

# %%
rows = attention.pivot_tables(pivots, k=3, scale="viewpoint", txt_ids=run.txt_ids)
print(f"{'item':>4} {'imag':>4} {'head':>5} {'mass':>6} {'lift':>5}  top-3 tokens (index: prob, * = in the sub-instruction)")
for r in rows:
    span = set(r["sub_instruction_tokens"])
    toks = ", ".join(f"{t['index']}{'*' if t['index'] in span else ''}: {t['prob']:.3f}" for t in r["top_tokens"])
    print(f"{r['item']:4d} {r['imagination']:4d}  L{r['layer']}H{r['head']} {r['mass']:6.3f} {r['lift']:5.2f}  {toks}")

# %% [markdown]
# ## (2) Which views each imagination is attended by, at the step its referent is first visible
# Viewpoint tokens: 0 = [stop], then the navigable candidates, then the other views of the panorama.

# %%
seen = [(b, k) for b, k in pairs if pivots.referent_step[b, k] >= 0]
fig, axes = plt.subplots(len(seen), 1, figsize=(11, 2.3 * len(seen)), squeeze=False)
for ax, (b, k) in zip(axes[:, 0], seen):
    share = pivots.view_share[:, b, :, k].reshape(n_layers * n_heads, -1)
    width = int(pivots.view_valid[b, k].sum())
    im = ax.imshow(share[:, :width], cmap="viridis", aspect="auto")
    ref = pivots.referent_token[b, k]
    ax.add_patch(plt.Rectangle((ref - 0.5, -0.5), 1, len(head_names), fill=False, ec="red", lw=2))
    labels = pivots.view_labels[b][k][:width]
    ax.set_xticks(range(width))
    ax.set_xticklabels([lab[:5] if not lab.startswith("view") else lab[5:] for lab in labels], fontsize=6,
                       rotation=90)
    ax.set_yticks(range(len(head_names)))
    ax.set_yticklabels(head_names, fontsize=7)
    ax.set_title(f"item {b}, imagination {k}, step {pivots.referent_step[b, k]} (red: the referent's candidate view)",
                 fontsize=9)
    fig.colorbar(im, ax=ax, label="share")
fig.tight_layout()
plt.show()

# %% [markdown]
# ### Top-k views per head, and how often the referent view is among them

# %%
hits = np.zeros(len(head_names))
for r in rows:
    if "top_views" not in r:
        continue
    views = ", ".join(f"{v['index']} ({v['label'] if v['label'].startswith('view') else v['label'][:6]}): "
                      f"{v['share']:.3f}" for v in r["top_views"])
    mark = "  <- referent in top-3" if any(v["index"] == r["referent_token"] for v in r["top_views"]) else ""
    print(f"item {r['item']} imag {r['imagination']} L{r['layer']}H{r['head']}: {views}{mark}")
    hits[r["layer"] * n_heads + r["head"]] += any(v["index"] == r["referent_token"] for v in r["top_views"])

fig, ax = plt.subplots(figsize=(7, 2.8))
ax.bar(head_names, hits / max(len(seen), 1), color="tab:purple")
chance = np.mean([3 / pivots.view_valid[b, k].sum() for b, k in seen])
ax.axhline(chance, color="k", ls="--", label=f"chance ({chance:.2f})")
ax.set_ylim(0, 1)
ax.set_ylabel("referent view in top-3")
ax.set_title("per head: fraction of imaginations whose referent view is a top-3 view")
ax.legend(fontsize=8)
fig.tight_layout()
plt.show()

# %% [markdown]
# ## The coarse scale: GraphMap nodes attending to each imagination at the referent step
# The global encoder's tokens are the map nodes (0 = [stop]); the referent viewpoint is a node of the map as
# soon as it is a candidate.

# %%
fig, axes = plt.subplots(1, len(seen), figsize=(3.2 * len(seen), 3.4), squeeze=False)
vmax = max(float(pivots.node_share[:, b, :, k].max()) for b, k in seen)   # one colour scale for every panel
for ax, (b, k) in zip(axes[0], seen):
    n = int(pivots.node_valid[b, k].sum())
    share = pivots.node_share[:, b, :, k, :n].reshape(n_layers * n_heads, n)
    im = ax.imshow(share, cmap="viridis", vmin=0, vmax=vmax, aspect="auto")
    ref = pivots.referent_node[b, k]
    if ref >= 0:
        ax.add_patch(plt.Rectangle((ref - 0.5, -0.5), 1, len(head_names), fill=False, ec="red", lw=2))
    ax.set_xticks(range(n))
    ax.set_xticklabels([lab[:5] for lab in pivots.node_labels[b][k][:n]], rotation=90, fontsize=7)
    ax.set_yticks(range(len(head_names)))
    ax.set_yticklabels(head_names if ax is axes[0, 0] else [], fontsize=7)
    ax.set_title(f"item {b}, imag. {k}, step {pivots.referent_step[b, k]}", fontsize=9)
fig.colorbar(im, ax=axes, label="share over map nodes")
fig.suptitle("GraphMap nodes attending to the imagination (red: the referent node)", fontsize=10)
plt.show()
