"""The MatterSim-free environment against the duet_tiny and hamt_tiny reference fixtures."""
import json
import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imaginejax.checkpoints_convert.duet_fixture import fixture_start_heading, start_heading_flag
from imaginejax.env import environment as E
from imaginejax.env import graphs as G
from imaginejax.errors import ConfigError, DataError

DATA = pathlib.Path(__file__).resolve().parent / "data"
DUET = DATA / "reference" / "duet_tiny"
HAMT = DATA / "reference" / "hamt_tiny"


# ----------------------------------------------------------------------------------------------
# duet_tiny: real graphs of 8194nk5LbLH and zsNo4HB9uLZ; the fixture's synthetic env sorted the
# candidates by viewpoint id.


@pytest.fixture(scope="module")
def duet():
    graphs = G.load_graphs(DATA / "connectivity", ["8194nk5LbLH", "zsNo4HB9uLZ"])
    world = E.build_world(graphs, candidate_order="viewpoint_id")
    return {
        "world": world,
        "episodes": json.load(open(DUET / "episodes.json")),
        "npz": np.load(DUET / "inputs_outputs.npz"),
        "observe": jax.jit(E.observe_duet),
        "move_to": jax.jit(E.move_to),
    }


def _duet_replay(duet, task, run, view_feats):
    """Drive the env with the fixture's actions; yield (call, observation) per panorama call."""
    world, ep = duet["world"], duet["episodes"][task]
    W, items, rec = world.arrays, ep["items"], ep["runs"][run]
    B = len(items)
    enc = [world.encode(it["scan"], it["path"][0]) for it in items]
    st = E.reset(W, [e[0] for e in enc], [e[1] for e in enc], [it["heading"] for it in items])
    for call in (c for c in rec["calls"] if c["mode"] == "panorama"):
        t = call["step"]
        yield call, st, duet["observe"](W, view_feats, st)
        # the agent's move at step t: the trajectory segment (several viewpoints for a map jump)
        segs = []
        for b, a in enumerate(rec["env_actions_per_step"][t]):
            seg = None if a is None else rec["trajectories"][b]["path"][t + 1]
            assert seg is None or seg[-1] == a
            segs.append(seg)
        for h in range(max([len(s) for s in segs if s] or [0])):
            tgt, via, keep = np.zeros(B, np.int32), np.zeros(B, np.int32), np.ones(B, bool)
            for b, s in enumerate(segs):
                if s is not None and h < len(s):
                    prev = s[h - 1] if h else world.viewpoint(int(st.scan[b]), int(st.node[b]))
                    tgt[b] = world.encode(items[b]["scan"], s[h])[1]
                    via[b] = world.encode(items[b]["scan"], prev)[1]
                    keep[b] = False
            new = duet["move_to"](W, st, tgt, via)
            st = jax.tree.map(lambda old, nw: jnp.where(jnp.asarray(keep), old, nw), st, new)
        st = st._replace(ended=st.ended | jnp.asarray([s is None for s in segs]))
        E.check_state(world, st, f"duet_tiny {task}/{run} step {t}")


DUET_RUNS = [("r2r", "teacher"), ("r2r", "argmax"), ("reverie", "teacher")]


@pytest.mark.parametrize("task,run", DUET_RUNS)
def test_duet_candidates_loc_fts_nav_types_view_lens(duet, task, run):
    world, z = duet["world"], duet["npz"]
    feats = jnp.zeros((len(world.feature_keys), 36, 32), jnp.float32)
    worst, n_items = 0.0, 0
    for call, st, o in _duet_replay(duet, task, run, feats):
        p = call["prefix"]
        loc, nav, lens = z[p + ".in.loc_fts"], z[p + ".in.nav_types"], z[p + ".in.view_lens"]
        for b, cand_vpids in enumerate(call["cand_vpids"]):
            if not cand_vpids:  # ended episode: not in the batch any more
                continue
            n_items += 1
            k = int(o.candidates.count[b])
            mine = [world.viewpoint(int(st.scan[b]), int(r)) for r in np.asarray(o.candidates.nodes[b, :k])]
            assert mine == cand_vpids
            L = int(lens[b])
            assert int(o.view_lens[b]) == L
            np.testing.assert_array_equal(np.asarray(o.nav_types[b, :L]), nav[b, :L])
            assert (np.asarray(o.nav_types[b, L:]) == 0).all() and (np.asarray(o.loc_fts[b, L:]) == 0).all()
            d = np.abs(np.asarray(o.loc_fts[b, :L]) - loc[b, :L]).max()
            worst = max(worst, d)
    assert n_items > 0
    assert worst <= 1e-5, worst


def test_duet_view_img_fts_order(duet):
    """The fixture's view features are seeded noise, so rebuild each viewpoint's (36, D) table from the
    recorded observations through our slot -> view map: every (viewpoint, view) must get one single
    vector over all visits and candidate repeats, all 36 views must be covered with distinct vectors,
    and feeding the rebuilt table back must reproduce every recorded view_img_fts exactly."""
    world, z = duet["world"], duet["npz"]
    zeros = jnp.zeros((len(world.feature_keys), 36, 32), jnp.float32)
    seen = {}
    for task, run in DUET_RUNS:
        for call, st, o in _duet_replay(duet, task, run, zeros):
            vf = z[call["prefix"] + ".in.view_img_fts"]
            for b, cand_vpids in enumerate(call["cand_vpids"]):
                if not cand_vpids:
                    continue
                row = int(world.arrays.feat_rows[st.scan[b], st.node[b]])
                for j in range(int(o.view_lens[b])):
                    seen.setdefault((row, int(o.view_ids[b, j])), []).append(vf[b, j])
                assert not vf[b, int(o.view_lens[b]):].any()
    rows = sorted({r for r, _ in seen})
    table = np.zeros((len(world.feature_keys), 36, 32), np.float32)
    for (r, v), vecs in seen.items():
        assert all((x == vecs[0]).all() for x in vecs), (world.feature_keys[r], v)
        table[r, v] = vecs[0]
    for r in rows:
        assert all((r, v) in seen for v in range(36))
        assert len({table[r, v].tobytes() for v in range(36)}) == 36
    assert len(rows) >= 10
    table = jnp.asarray(table)
    n_calls = 0
    for task, run in DUET_RUNS:
        for call, st, o in _duet_replay(duet, task, run, table):
            vf = z[call["prefix"] + ".in.view_img_fts"]
            act = [b for b, c in enumerate(call["cand_vpids"]) if c]
            V = vf.shape[1]
            np.testing.assert_array_equal(np.asarray(o.view_img_fts)[act, :V], vf[act])
            n_calls += 1
    assert n_calls == 14


# ----------------------------------------------------------------------------------------------
# hamt_tiny: synthetic world with explicit candidate tables (pointId, absolute heading / elevation).


@pytest.fixture(scope="module")
def hamt():
    z = np.load(HAMT / "inputs_outputs.npz")
    vps = [str(v) for v in z["world/viewpoints"]]
    pos = z["world/positions"]
    n = len(vps)
    adj = np.zeros((n, n), bool)
    per_node = [[] for _ in range(n)]
    for f, t, pid, h, e in z["world/neighbours"]:  # rows of one viewpoint are in candidate order
        adj[int(f), int(t)] = True
        per_node[int(f)].append((int(t), int(pid), h, e))
    graph = G.scan_graph_from_arrays("scanA", vps, pos, adj)
    table = G.CandidateTable(
        rows=[np.array([c[0] for c in cs]) for cs in per_node],
        point_ids=[np.array([c[1] for c in cs]) for cs in per_node],
        headings=[np.array([c[2] for c in cs]) for cs in per_node],
        elevations=[np.array([c[3] for c in cs]) for cs in per_node],
        distances=[np.linalg.norm(pos[[c[0] for c in cs]] - pos[i], axis=1) for i, cs in enumerate(per_node)],
    )
    world = E.build_world({"scanA": graph}, candidate_tables={"scanA": table})
    return {"z": z, "world": world, "feats": jnp.asarray(z["world/view_feats"]),
            "episodes": json.loads(str(z["world/episodes"])),
            "observe": jax.jit(E.observe_hamt), "step": jax.jit(E.step)}


@pytest.mark.parametrize("run", ["tf", "tf_base", "tf_visconcat", "argmax", "rl"])
def test_hamt_observations_and_history_inputs(hamt, run):
    z, world, eps = hamt["z"], hamt["world"], hamt["episodes"]
    W = world.arrays
    traj = json.loads(str(z[f"{run}/trajectory"]))
    calls = sorted({k.split("/")[1] for k in z.files if k.startswith(run + "/") and k.split("/")[1][:2].isdigit()})
    st = E.reset(W, [0] * 3, [world.encode("scanA", e["path"][0])[1] for e in eps], [e["heading"] for e in eps])
    t, worst, n_visual, teacher = 0, 0.0, 0, []
    for c in calls:
        pre = f"{run}/{c}/in/"
        if c.endswith("visual"):
            o = hamt["observe"](W, hamt["feats"], st)
            O = z[pre + "ob_img_feats"].shape[1]
            np.testing.assert_array_equal(np.asarray(o.ob_nav_types[:, :O]), z[pre + "ob_nav_types"])
            np.testing.assert_array_equal(np.asarray(o.ob_masks[:, :O]), z[pre + "ob_masks"])
            assert not np.asarray(o.ob_masks[:, O:]).any() and not np.asarray(o.ob_img_feats[:, O:]).any()
            for name in ("ob_img_feats", "ob_ang_feats"):
                worst = max(worst, np.abs(np.asarray(getattr(o, name))[:, :O] - z[pre + name]).max())
            actions, targets = [], []
            for b in range(3):
                cand = list(np.asarray(o.candidates.nodes[b, : int(o.candidates.count[b])]))
                path = traj[b]["path"]
                if bool(st.ended[b]) or t + 1 >= len(path):
                    actions.append(-1)
                else:
                    actions.append(cand.index(world.encode("scanA", path[t + 1][0])[1]))
                # the teacher target from the gt path (HAMT _teacher_action)
                gt = eps[b]["path"]
                if not run.startswith("tf"):  # off the gt path the teacher target is not a candidate
                    continue
                if bool(st.ended[b]):
                    targets.append(-100)
                elif t >= len(gt) - 1:
                    targets.append(len(cand))
                else:
                    targets.append(cand.index(world.encode("scanA", gt[t + 1])[1]))
            teacher.append(targets)
            last, last_actions = o, actions
            n_visual += 1
        elif c.endswith("history") and pre + "hist_img_feats" in z:
            np.testing.assert_allclose(np.asarray(last.hist_img_feats), z[pre + "hist_img_feats"], atol=1e-6)
            np.testing.assert_allclose(np.asarray(last.pano_img_feats), z[pre + "hist_pano_img_feats"], atol=1e-6)
            worst = max(worst, np.abs(np.asarray(last.pano_ang_feats) - z[pre + "hist_pano_ang_feats"]).max())
            act_ang = np.stack([np.asarray(last.cand_ang_feats[b, a]) if a >= 0 else np.zeros(4, np.float32)
                                for b, a in enumerate(last_actions)])
            worst = max(worst, np.abs(act_ang - z[pre + "hist_ang_feats"]).max())
            ended_before = np.asarray(st.ended)
            st = hamt["step"](W, st, jnp.asarray(last_actions, jnp.int32))
            assert not np.asarray(st.invalid).any()
            # the camera faces the candidate's pointId: the trajectory's recorded heading / elevation
            for b in range(3):
                if not ended_before[b] and last_actions[b] >= 0:
                    vp, h, e = traj[b]["path"][t + 1]
                    v = int(st.view_index[b])
                    assert world.viewpoint(0, int(st.node[b])) == vp
                    assert (v % 12) * math.radians(30) == pytest.approx(h, abs=1e-9)
                    assert (v // 12 - 1) * math.radians(30) == pytest.approx(e, abs=1e-9)
            t += 1
    assert n_visual >= 4
    assert worst <= 1e-5, worst
    if run.startswith("tf"):
        np.testing.assert_array_equal(np.array(teacher), z[f"{run}/teacher_actions"][: len(teacher)])


def test_hamt_start_heading_is_snapped(hamt):
    # hamt_tiny carries no start_heading flag: recorded as the simulator, snapped (duet_tiny says unsnapped)
    assert fixture_start_heading(HAMT) == "snapped" and fixture_start_heading(DUET) == "unsnapped"
    traj = json.loads(str(hamt["z"]["tf/trajectory"]))
    heads = [e["heading"] for e in hamt["episodes"]]
    v = np.asarray(E.snap_view_index(jnp.asarray(heads)))
    for b in range(3):
        assert (v[b] % 12) * math.radians(30) == pytest.approx(traj[b]["path"][0][1], abs=1e-9)
        assert v[b] // 12 == 1
    np.testing.assert_array_equal(np.asarray(E.snap_view_index(jnp.asarray([-0.1, 6.2, 0.27, 0.0, 1.0]),
                                                               jnp.asarray([0.0, 0.0, -0.3, 0.3, 0.2]))),
                                  [12, 12, 1, 24, 14])


# ----------------------------------------------------------------------------------------------
# jit / lax.scan and bad moves


def test_rollout_under_lax_scan_and_bad_moves(duet):
    world = duet["world"]
    W = world.arrays
    feats = jnp.asarray(np.random.default_rng(0).normal(size=(len(world.feature_keys), 36, 8)), jnp.float32)
    g = world.graphs["8194nk5LbLH"]
    s0, n0 = world.encode("8194nk5LbLH", g.viewpoints[0])

    @jax.jit
    def rollout(state):
        def body(st, _):
            o = E.observe_duet(W, feats, st)
            st = E.step(W, st, jnp.zeros_like(st.node))  # always the first candidate
            return st, (o.view_lens, st.node)
        return jax.lax.scan(body, state, None, length=4)

    st = E.reset(W, jnp.array([s0, s0]), jnp.array([n0, n0]), jnp.array([0.0, 3.0]))
    final, (lens, nodes) = rollout(st)
    # replay on the host: first candidate each time
    vp = g.viewpoints[0]
    for k in range(4):
        vp = world.candidates("8194nk5LbLH", vp)[0]
        assert g.viewpoints[int(nodes[k, 0])] == vp
        assert g.is_edge(g.viewpoints[int(nodes[k - 1, 0])] if k else g.viewpoints[0], vp)
    assert int(final.steps[0]) == 4 and not np.asarray(final.invalid).any()

    bad = E.step(W, st, jnp.array([50, -1]))
    assert bool(bad.invalid[0]) and not bool(bad.invalid[1]) and bool(bad.ended[1])
    assert int(bad.node[0]) == n0
    with pytest.raises(DataError, match=r"episodes \[0\]"):
        E.check_state(world, bad, "test")
    far = next(i for i in range(len(g)) if not g.adjacency[n0, i] and i != n0)
    jump = E.move_to(W, st, jnp.array([far, far]), jnp.array([n0, n0]))
    assert np.asarray(jump.invalid).all()
    with pytest.raises(DataError, match="not an edge"):
        E.check_path(world, "8194nk5LbLH", [g.viewpoints[n0], g.viewpoints[far]], "R2R_x.json record 7_0")
    with pytest.raises(DataError, match="unknown scan"):
        world.encode("nope", g.viewpoints[0])
    with pytest.raises(DataError, match="not-a-vp"):
        world.encode("8194nk5LbLH", "not-a-vp")


def test_encode_episodes_and_camera_angles(duet):
    world = duet["world"]
    items = duet["episodes"]["r2r"]["items"]

    class Ep:  # the fields encode_episodes reads (an imaginejax.data.r2r.Episode has them)
        def __init__(self, it, path=None):
            self.scan, self.path, self.heading = it["scan"], tuple(path or it["path"]), it["heading"]
            self.instr_id, self.source = it["instr_id"], "episodes.json"

    scans, starts, heads, gt = E.encode_episodes(world, [Ep(it) for it in items])
    assert gt.shape == (3, max(len(it["path"]) for it in items))
    for b, it in enumerate(items):
        assert [world.viewpoint(scans[b], r) for r in gt[b] if r >= 0] == it["path"]
        assert world.viewpoint(scans[b], starts[b]) == it["path"][0]
    st = E.reset(world.arrays, scans, starts, heads)
    h, e = E.camera_angles(st)
    # 1.968 rad -> 120 deg, 1.245 -> 60 deg, 0.245 -> 0 deg; horizon
    np.testing.assert_allclose(np.asarray(h), np.radians([120, 60, 0]), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(e), [0, 0, 0])
    # the agent's heading at t = 0: the simulator's snapped one, or the continuous one of a fixture
    # recorded by a mock simulator that kept it
    for rule, want in (("snapped", np.radians([120, 60, 0])), ("unsnapped", heads)):
        h0, e0 = E.start_angles(st, heads, rule)
        np.testing.assert_allclose(np.asarray(h0), want, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(e0), [0, 0, 0])
    with pytest.raises(ConfigError, match=r"start_heading must be one of snapped \| unsnapped, got 'continuous'"):
        E.start_angles(st, heads, "continuous")
    with pytest.raises(DataError, match="config.json: start_heading must be"):
        start_heading_flag({"start_heading": "x"}, "config.json")
    with pytest.raises(DataError, match="episodes.json: record 1000_0: .*'bogus'"):
        E.encode_episodes(world, [Ep(items[0], path=[items[0]["path"][0], "bogus"])])


def test_pano_view_table_matches_the_per_step_construction(duet):
    """world.pano_view_ids (host, once) = the candidates' views then the free views in index order
    (DUET's panorama; HAMT's reads it around its STOP slot); the width is the world's longest panorama."""
    W = duet["world"].arrays
    pid, count = np.asarray(W.cand_point_ids), np.asarray(W.num_cands)
    table = np.asarray(W.pano_view_ids)
    lens = (table >= 0).sum(-1)
    assert table.shape[:2] == pid.shape[:2] and table.shape[-1] == lens.max()
    for s in range(pid.shape[0]):
        for n in range(int(np.asarray(W.node_mask[s]).sum())):
            c = count[s, n]
            cand = pid[s, n, :c].tolist()
            free = [v for v in range(36) if v not in set(cand)]
            assert table[s, n, :lens[s, n]].tolist() == cand + free, (s, n)
            assert (table[s, n, lens[s, n]:] == -1).all()
    # a random world with shared views (a view used by two candidates appears twice): the same rule
    rng = np.random.default_rng(0)
    pids = rng.integers(0, 36, (2, 5, 7)).astype(np.int32)
    counts = rng.integers(0, 8, (2, 5)).astype(np.int32)
    t = E.pano_view_table(pids, counts)
    assert any(len(set(p[:c].tolist())) < c for p, c in zip(pids.reshape(10, 7), counts.reshape(10)))
    for i, (p, c) in enumerate(zip(pids.reshape(10, 7), counts.reshape(10))):
        want = p[:c].tolist() + [v for v in range(36) if v not in set(p[:c].tolist())]
        assert t.reshape(10, -1)[i, : len(want)].tolist() == want and (t.reshape(10, -1)[i, len(want):] == -1).all()
    assert t.shape[-1] == max(c + 36 - len(set(p[:c].tolist())) for p, c in zip(pids.reshape(10, 7), counts.reshape(10)))
    with pytest.raises(DataError, match="view index 36"):
        E.pano_view_table(np.full((1, 1, 2), 36, np.int32), np.array([[1]], np.int32))
