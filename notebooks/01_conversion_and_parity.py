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
# # 1. Checkpoint conversion and numerical parity
#
# The reference fixture `tests/data/reference/duet_tiny` holds a DUET-Imagine checkpoint in the original
# PyTorch layout (`state_dict.pt`, random seeded weights, hidden 64, 4 heads) and every model call of four
# rollouts run by the ORIGINAL code (`inputs_outputs.npz`). Here we
#
# 1. convert the checkpoint into imaginejax params (`imaginejax.checkpoints_convert.duet.import_duet_checkpoint`),
# 2. replay every recorded call through the JAX functions (`imaginejax.checkpoints_convert.duet_fixture.replay_duet_fixture`),
# 3. tabulate the differences and plot the largest |diff| per call type.
#
# The project's tolerance is 1e-4 in float32, with masks and -inf patterns exact.

# %%
import collections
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

# %% [markdown]
# ## Convert the checkpoint
# The configuration is read off the tensor shapes; the number of heads of a hidden-64 model is ambiguous,
# so it comes from the fixture's `config.json`.

# %%
import json

import jax

from imaginejax.checkpoints_convert.duet import import_duet_checkpoint

heads = json.loads((FIXTURE / "config.json").read_text())["num_attention_heads"]
params, critic, config = import_duet_checkpoint(FIXTURE / "state_dict.pt", num_heads=heads)
leaves = jax.tree_util.tree_leaves(params)
print(config)
print(f"{len(leaves)} arrays, {sum(x.size for x in leaves):,} parameters")
for group in sorted(params):
    n = sum(x.size for x in jax.tree_util.tree_leaves(params[group]))
    print(f"  {group:28s} {n:>9,}")

# %% [markdown]
# ## Replay every recorded call

# %%
from imaginejax.checkpoints_convert.compare import ATOL
from imaginejax.checkpoints_convert.duet_fixture import replay_duet_fixture

results = replay_duet_fixture(FIXTURE, num_heads=heads)
print(f"{len(results)} compared arrays, {sum(r.ok for r in results)} within {ATOL:g}")
failed = [r for r in results if not r.ok]
for r in failed:
    print(r.line())
assert not failed, "parity broken"

# %% [markdown]
# ## The diff table
# One row per (call type, output): how many recorded arrays were compared, the largest |diff| and whether
# every mask / -inf pattern matched.


# %%
def call_type(name: str) -> tuple[str, str]:
    # '<run>.<cc>.<mode>.<kind>.<output>' ; REVERIE runs have the task in front ('reverie.teacher')
    parts = name.split(".")
    i = next(j for j, p in enumerate(parts) if p.isdigit())
    task = "reverie" if parts[0] == "reverie" else "r2r"
    return f"{task}:{parts[i + 1]}", ".".join(parts[i + 3:])


table = collections.OrderedDict()
for r in results:
    key = call_type(r.name)
    row = table.setdefault(key, {"n": 0, "max": 0.0, "patterns": True})
    row["n"] += 1
    row["max"] = max(row["max"], r.max_abs_diff)
    row["patterns"] &= r.pattern_ok

print(f"{'call':34s} {'output':38s} {'n':>3s} {'max|diff|':>10s}  patterns")
for (call, out), row in table.items():
    print(f"{call:34s} {out:38s} {row['n']:3d} {row['max']:10.2e}  {'exact' if row['patterns'] else 'DIFFER'}")

# %% [markdown]
# ## max |diff| per call type

# %%
per_call = collections.OrderedDict()
for (call, _), row in table.items():
    per_call[call] = max(per_call.get(call, 0.0), row["max"])

fig, ax = plt.subplots(figsize=(8, 3.5))
names = list(per_call)
values = np.array([per_call[n] for n in names])
ax.bar(range(len(names)), np.maximum(values, 1e-12), color="tab:blue")
ax.axhline(ATOL, color="tab:red", ls="--", label=f"tolerance {ATOL:g}")
ax.set_yscale("log")
ax.set_xticks(range(len(names)))
ax.set_xticklabels(names, rotation=30, ha="right")
ax.set_ylabel("max |JAX - PyTorch|")
ax.set_title("duet_tiny: largest difference per call type (zero plotted at 1e-12)")
ax.legend()
fig.tight_layout()
plt.show()
