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
# # 3. Navigation: trajectories on the top-down graph, with and without imaginations
#
# * The **recorded** runs of the original PyTorch DUET-Imagine (`tests/data/reference/duet_tiny/episodes.json`:
#   a teacher-forced and an argmax rollout of the random-weight duet_tiny model over three synthetic
#   episodes on two real Matterport scans), drawn on the navigation graph next to the ground truth.
# * The **compiled JAX rollout** (`imaginejax.agents.duet_agent.jit_rollout`, one XLA program for the whole
#   episode) of the converted duet_tiny checkpoint on the same episodes, once with the imaginations and once
#   with every imagination masked out ("null" imaginations), and its per-step action distributions.
#
# The duet_tiny weights are random (seeded), so the agent is not a navigator: these pictures show the
# machinery. The rollout needs a (viewpoint, 36 views) feature table; the fixture's features were seeded
# N(0, 1) noise, so here the table is freshly drawn N(0, 1) noise too (same law, other draws), and the JAX
# trajectories therefore differ from the recorded ones.
# (`tests/test_agent_duet_rollout.py` rebuilds the recorded table and checks that the rollout reproduces the
# recorded runs exactly.)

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
CONNECTIVITY = ROOT / "tests" / "data" / "connectivity"

from imaginejax.env.graphs import list_scans, load_scan_graph

record = json.loads((FIXTURE / "episodes.json").read_text())["r2r"]
items = record["items"]
graphs = {scan: load_scan_graph(CONNECTIVITY, scan) for scan in list_scans(CONNECTIVITY)}
for it in items:
    print(f"{it['instr_id']}: scan {it['scan']}, ground truth {len(it['path'])} viewpoints, flags {it['flags']}")


# %%
# The drawing pieces of `imaginejax show episode` (imaginejax/viz/episode.py): the graph from above, paths,
# start / goal, and a DUET trajectory (per-step viewpoint segments) flattened to the viewpoints stood on.
from imaginejax.viz.episode import draw_graph, draw_path, flatten_trajectory as flatten, mark_start_goal


# %% [markdown]
# ## The recorded PyTorch runs

# %%
fig, axes = plt.subplots(1, len(items), figsize=(4.2 * len(items), 4.2))
runs = record["runs"]
for ax, b in zip(axes, range(len(items))):
    it = items[b]
    g = graphs[it["scan"]]
    draw_graph(ax, g)
    draw_path(ax, g, it["path"], color="tab:green", label="ground truth", lw=4)
    draw_path(ax, g, flatten(runs["teacher"]["trajectories"][b]["path"]), color="tab:blue",
              label="teacher-forced", offset=0.08, ls="--")
    draw_path(ax, g, flatten(runs["argmax"]["trajectories"][b]["path"]), color="tab:red", label="argmax agent",
              offset=-0.08)
    mark_start_goal(ax, g, it["path"])
    m = runs["argmax"]["metrics"][it["instr_id"]]
    ax.set_title(f"{it['instr_id']} ({it['scan'][:6]})\nargmax: nav error {m['nav_error']:.2f} m, "
                 f"nDTW {m['nDTW']:.2f}", fontsize=9)
axes[0].legend(fontsize=7, loc="best")
fig.suptitle("recorded runs of the original code (duet_tiny, random weights)")
fig.tight_layout()
plt.show()

# %% [markdown]
# ## The compiled JAX rollout, with and without imaginations

# %%
import jax
import jax.numpy as jnp

from imaginejax.checkpoints_convert.duet import import_duet_checkpoint
from imaginejax.agents import batching, duet_agent
from imaginejax.data.r2r import Episode
from imaginejax.env import environment

heads = json.loads((FIXTURE / "config.json").read_text())["num_attention_heads"]
params, _, config = import_duet_checkpoint(FIXTURE / "state_dict.pt", num_heads=heads)
with np.load(FIXTURE / "inputs_outputs.npz") as z:
    imagine_feats = z["teacher.01.imagine.in.imagine_feats"]     # (B, K, H) the fixture's imagination features

world = environment.build_world(graphs, candidate_order="viewpoint_id")   # the fixture env sorted candidates
episodes, imaginations, noun_phrases = [], {}, {}
for b, it in enumerate(items):
    flags = tuple(f == "True" for f in it["flags"])
    episodes.append(Episode(it["instr_id"], it["path_id"], it["scan"], tuple(it["path"]), float(it["heading"]),
                            it["instruction"], int(it["instr_id"].rsplit("_", 1)[1]), source="duet_tiny",
                            instr_encoding=tuple(it["instr_encoding"]), imagine_flags=flags))
    imaginations[it["instr_id"]] = imagine_feats[b, [k for k, f in enumerate(flags) if f]]
    noun_phrases[it["instr_id"]] = it["noun_phrase_segs"]
buckets = batching.BucketConfig(batch_size=len(items), text_lengths=(24,), imagination_counts=(4,), max_path_len=8)
batch, meta = batching.make_batch(episodes, world, buckets, imaginations=imaginations,
                                  noun_phrase_segs=noun_phrases, imagination_dim=config.imagination_feat_size)
# null imaginations: the same batch with every imagination slot masked (same shapes: no recompilation)
null_batch = batch._replace(imagine_masks=np.zeros_like(batch.imagine_masks),
                            np_token_counts=np.zeros_like(batch.np_token_counts))

view_table = np.random.default_rng(0).standard_normal(
    (len(world.feature_keys), 36, config.image_feat_size)).astype(np.float32)
agent = duet_agent.AgentConfig(max_action_len=10, n_max=duet_agent.safe_n_max(world, 10))
env = duet_agent.AgentEnv(world.arrays, jnp.asarray(view_table))
outputs = {}
for name, bt in (("with imaginations", batch), ("null imaginations", null_batch)):
    out = duet_agent.jit_rollout(params, bt, None, env=env, model_config=config, agent_config=agent, mode="argmax")
    outputs[name] = jax.tree.map(np.asarray, out)
trajectories = {name: duet_agent.trajectories(out, world, meta) for name, out in outputs.items()}

# %%
fig, axes = plt.subplots(1, len(items), figsize=(4.2 * len(items), 4.2))
styles = {"with imaginations": dict(color="tab:purple", offset=0.08),
          "null imaginations": dict(color="tab:orange", offset=-0.08, ls="--")}
for ax, b in zip(axes, range(len(items))):
    it = items[b]
    g = graphs[it["scan"]]
    draw_graph(ax, g)
    draw_path(ax, g, it["path"], color="tab:green", label="ground truth", lw=4)
    lines = []
    for name, style in styles.items():
        path = flatten(trajectories[name][b])
        draw_path(ax, g, path, label=name, **style)
        lines.append(f"{name}: {len(path) - 1} moves, {g.distance(path[-1], it['path'][-1]):.2f} m to goal")
    mark_start_goal(ax, g, it["path"])
    ax.set_title(f"{it['instr_id']}\n" + "\n".join(lines), fontsize=8)
axes[0].legend(fontsize=7, loc="best")
fig.suptitle("compiled JAX rollout of the converted checkpoint (random weights, noise view features)")
fig.tight_layout()
plt.show()

for name, trajs in trajectories.items():
    print(name)
    for it, traj in zip(items, trajs):
        print(f"  {it['instr_id']}: {' -> '.join(vp[:6] for vp in flatten(traj))}")

# %% [markdown]
# ## Per-step action distributions
# softmax of the fused (coarse + fine) decision logits over the GraphMap entries at every step the episode is
# active: entry 0 is [stop], the others are map nodes (visited nodes are -inf, i.e. probability 0).

# %%
# the longest episode among those with an imagination (an all-"False" episode, like 1002_2, is the same
# with and without imaginations by construction: its imagination slots are masked either way)
has_imagination = [any(f == "True" for f in it["flags"]) for it in items]
length = sum(out.active.sum(0)[: len(items)] for out in outputs.values())
b = max((i for i in range(len(items)) if has_imagination[i]), key=lambda i: length[i])
g = graphs[items[b]["scan"]]
fig, axes = plt.subplots(1, 2, figsize=(12, 3.6), sharey=False)
for ax, (name, out) in zip(axes, outputs.items()):
    steps = np.nonzero(out.active[:, b])[0]
    logits = out.logits[steps, b]                                     # (T, N)
    used = np.nonzero(np.isfinite(logits).any(0))[0]
    probs = np.asarray(jax.nn.softmax(jnp.asarray(logits[:, used]), axis=-1))
    im = ax.imshow(probs, cmap="magma", vmin=0, vmax=1, aspect="auto")
    labels = []
    for n in used:
        ids = out.gmap_vp_ids[steps, b, n]
        node = int(ids[ids >= 0][0]) if (ids >= 0).any() else -1
        labels.append("[stop]" if n == 0 else (g.viewpoints[node][:5] if node >= 0 else "-"))
    ax.set_xticks(range(len(used)))
    ax.set_xticklabels(labels, rotation=90, fontsize=7)
    ax.set_yticks(range(len(steps)))
    ax.set_yticklabels([f"t={t}" for t in steps], fontsize=8)
    chosen = out.actions[steps, b]
    ax.scatter([list(used).index(a) for a in chosen], range(len(steps)), marker="x", color="cyan", s=30,
               label="chosen")
    ax.set_title(f"{items[b]['instr_id']}: {name}", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
fig.colorbar(im, ax=axes, label="action probability")
plt.show()

# %% [markdown]
# ## One episode as `imaginejax show episode` draws it
# The same rollout decoded step by step (`imaginejax.viz.rollout.duet_steps`: the stop probability, the
# chosen GraphMap node, the map's visited and frontier nodes at every decision) and drawn by
# `imaginejax.viz.episode.episode_figure`, with the episode's metrics from `imaginejax.eval`.

# %%
from IPython.display import display

from imaginejax.eval.metrics import r2r_episode_scores
from imaginejax.viz.episode import EpisodeRecord, episode_figure
from imaginejax.viz.rollout import duet_steps

out = outputs["with imaginations"]
traj = trajectories["with imaginations"][b]
it = items[b]
path = [vp for seg in traj for vp in seg]
metrics = r2r_episode_scores(g.distances, [g.row(v) for v in path], [g.row(v) for v in it["path"]], len(traj) - 1)
shown = EpisodeRecord(instr_id=it["instr_id"], scan=it["scan"], instruction=it["instruction"], gt_path=tuple(it["path"]),
                      trajectory=traj, steps=duet_steps(out, b, g, it["path"][0]), metrics=metrics,
                      flags=[f == "True" for f in it["flags"]], source="duet_tiny, JAX rollout, with imaginations")
for s in shown.steps:
    print(f"t={s.t}: at {s.node[:6]} p(stop)={s.stop_prob:.3f} -> {s.decision} {s.target and s.target[:6]}; "
          f"GraphMap {len(s.visited)} visited, {len(s.frontier)} frontier")
display(episode_figure(shown, g))
