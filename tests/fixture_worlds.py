"""The reference fixtures' worlds and episodes as the agents' inputs (imported by the tests, not collected).

duet_tiny: its two Matterport scans (tests/data/connectivity) with the mock simulator's candidate order
(by viewpoint id), the view-feature table rebuilt from the recorded panoramas, and its three episodes
with their imaginations and noun phrases (the fixture's own instr_encoding, not re-tokenized).
hamt_tiny: its synthetic world with the explicit candidate tables (imaginejax.checkpoints_convert.hamt_fixture)
and its three episodes as :class:`Episode` records, so any batching path can run them.
"""
from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np

from imaginejax.data.r2r import Episode
from imaginejax.env import environment as E

DUET_SCANS = ["8194nk5LbLH", "zsNo4HB9uLZ"]


def duet_tiny_episodes(items, imagine_feats: np.ndarray):
    """episodes.json's r2r items -> (episodes, {instr_id: (n_true, D) imaginations}, {instr_id: noun
    phrases}); ``imagine_feats`` (B, K, D) is a recorded imagine call's input (row k = sub-instruction k)."""
    eps, imags, nps = [], {}, {}
    for b, it in enumerate(items):
        flags = tuple(f == "True" for f in it["flags"])
        eps.append(Episode(it["instr_id"], it["path_id"], it["scan"], tuple(it["path"]), float(it["heading"]),
                           it["instruction"], int(it["instr_id"].rsplit("_", 1)[1]), source="duet_tiny",
                           instr_encoding=tuple(it["instr_encoding"]), imagine_flags=flags))
        imags[it["instr_id"]] = imagine_feats[b, [k for k, f in enumerate(flags) if f]]
        nps[it["instr_id"]] = it["noun_phrase_segs"]
    return eps, imags, nps


def rebuild_view_table(world, items, runs, z, dim):
    """(R, 36, D) view features: slot j of a recorded panorama at viewpoint v shows view view_ids[j] of v.
    The viewpoint of item b at step t follows from the recorded env actions; the slot -> view map does not
    depend on the agent's heading, so a reset state at v gives it."""
    W = world.arrays
    observe = jax.jit(E.observe_duet)
    zeros = jnp.zeros((len(world.feature_keys), 36, dim), jnp.float32)
    table = np.zeros((len(world.feature_keys), 36, dim), np.float32)
    filled = {}
    for run in ("teacher", "argmax"):
        rec = runs[run]
        cur = [it["path"][0] for it in items]
        for call in (c for c in rec["calls"] if c["mode"] == "panorama"):
            t = call["step"]
            vf = z[call["prefix"] + ".in.view_img_fts"]
            for b, it in enumerate(items):
                if not rec["active_per_step"][t][b]:
                    continue
                s, n = world.encode(it["scan"], cur[b])
                o = observe(W, zeros, E.reset(W, [s], [n], [0.0]))
                L = int(o.view_lens[0])
                row = int(W.feat_rows[s, n])
                for j, v in enumerate(np.asarray(o.view_ids[0, :L]).tolist()):
                    if (row, v) in filled:  # a view seen twice (repeats, revisits) must be one vector
                        np.testing.assert_array_equal(filled[(row, v)], vf[b, j])
                    filled[(row, v)] = table[row, v] = vf[b, j]
            for b, a in enumerate(rec["env_actions_per_step"][t]):
                if a is not None:
                    cur[b] = a
    assert len({r for r, _ in filled}) >= 10
    return table


def duet_tiny_world(data_dir, image_feat_size: int):
    """(world, view table (R, 36, D), episodes.json's 'r2r' part, inputs_outputs arrays, episodes,
    imaginations, noun phrases) of duet_tiny, the table in ``World.feature_keys`` row order."""
    from imaginejax.env.graphs import load_graphs

    ref = data_dir / "reference" / "duet_tiny"
    r2r = json.loads((ref / "episodes.json").read_text())["r2r"]
    z = dict(np.load(ref / "inputs_outputs.npz"))
    world = E.build_world(load_graphs(data_dir / "connectivity", DUET_SCANS), candidate_order="viewpoint_id")
    feats = z["teacher.01.imagine.in.imagine_feats"]
    table = rebuild_view_table(world, r2r["items"], r2r["runs"], z, image_feat_size)
    eps, imags, nps = duet_tiny_episodes(r2r["items"], feats)
    return dict(world=world, table=table, r2r=r2r, z=z, episodes=eps, imaginations=imags, noun_phrases=nps)


def hamt_tiny_episodes(arrays):
    """hamt_tiny's world/episodes + world/imagination + world/imagine_feats/* -> (episodes,
    {instr_id: (n_true, D) imaginations}, {instr_id: noun phrases}), in the file's order."""
    episodes = json.loads(str(arrays["world/episodes"]))
    imag = json.loads(str(arrays["world/imagination"]))
    eps, imags, nps = [], {}, {}
    for e in episodes:
        iid = e["instr_id"]
        flags = tuple(f == "True" for f in imag["flags"][iid])
        eps.append(Episode(iid, e["path_id"], e["scan"], tuple(e["path"]), float(e["heading"]), e["instruction"],
                           int(iid.rsplit("_", 1)[1]), source="hamt_tiny", instr_encoding=tuple(e["instr_encoding"]),
                           imagine_flags=flags))
        if f"world/imagine_feats/{iid}" in arrays:
            imags[iid] = np.asarray(arrays[f"world/imagine_feats/{iid}"], np.float32)
        nps[iid] = imag["noun_phrase_segs"][iid]
    return eps, imags, nps
