"""DUET's GraphMap as arrays, checked against the duet_tiny fixture (tests/data/reference/duet_tiny).

The map is driven with the recorded observations (candidate lists, panorama outputs, the actions
taken, the decision logits) on the real graphs of scans 8194nk5LbLH / zsNo4HB9uLZ and must
reproduce every recorded ``navigation.in.*`` gmap/vp array, ``derived.vp_cand_gmap_idx``, the
``gmap_vpids`` / ``no_vp_left`` lists, the trajectories (segments incl. the stop-time jump) and
REVERIE's ``pred_objid``. All three runs share one compiled ``lax.scan`` over the steps.
"""
import json
import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imaginejax.testing.duet_fixture import fixture_start_heading
from imaginejax.env import graph_map as gm
from imaginejax.env.graphs import load_graphs, neighbour_candidate, view_elevation, view_heading
from imaginejax.errors import ConfigError, DataError

RUNS = [("r2r", "teacher", "teacher"), ("r2r", "argmax", "argmax"), ("reverie", "teacher", "reverie.teacher")]
# one padded shape for all runs -> one compilation
N_MAX, C_PAD, V_PAD, T_PAD = 12, 6, 40, 5
FLOAT_TOL = 1e-5

# shapes of the random-exploration test, reused by the small tests so they hit the same compilations
RB, RN, RC, RH = 3, 56, 8, 4
_update_graph, _update_node_embeds = jax.jit(gm.update_graph), jax.jit(gm.update_node_embeds)
_navigation_inputs, _record_stop_scores = jax.jit(gm.navigation_inputs), jax.jit(gm.record_stop_scores)
_path_to, _act = jax.jit(gm.path_to), jax.jit(gm.act)

EXACT_KEYS = ["gmap_step_ids", "gmap_masks", "gmap_visited_masks", "vp_masks", "vp_nav_masks"]
FLOAT_KEYS = ["gmap_img_embeds", "gmap_pos_fts", "gmap_pair_dists", "vp_pos_fts"]


@pytest.fixture(scope="module")
def fixture(data_dir):
    ref = data_dir / "reference" / "duet_tiny"
    with open(ref / "episodes.json") as f:
        episodes = json.load(f)
    arrays = dict(np.load(ref / "inputs_outputs.npz"))
    graphs = load_graphs(data_dir / "connectivity", ["8194nk5LbLH", "zsNo4HB9uLZ"])
    assert fixture_start_heading(ref) == "unsnapped"   # the replays below follow the fixture's mock simulator
    return episodes, arrays, graphs


def _softmax0(logits):
    x = logits.astype(np.float32)
    m = x.max(1, keepdims=True)
    e = np.exp(x - m)
    return (e[:, 0] / e.sum(1)).astype(np.float32)


def _build_run(episodes, arrays, graphs, task, run, prefix_run):
    """Per-step inputs of the replay (host side), padded to (T_PAD, B, ...)."""
    items = episodes[task]["items"]
    rec = episodes[task]["runs"][run]
    B = len(items)
    tables = gm.build_episode_tables(graphs, [it["scan"] for it in items], [it["path"][0] for it in items])
    pano_calls = [c for c in rec["calls"] if c["mode"] == "panorama"]
    nav_calls = [c for c in rec["calls"] if c["mode"] == "navigation"]
    T = len(nav_calls)
    H = arrays[pano_calls[0]["prefix"] + ".out.pano_embeds"].shape[-1]
    x = {
        "t": np.arange(T_PAD, dtype=np.int32),
        "cur": np.zeros((T_PAD, B), np.int32),
        "cands": np.full((T_PAD, B, C_PAD), -1, np.int32),
        "active": np.zeros((T_PAD, B), bool),
        "heading": np.zeros((T_PAD, B), np.float32),
        "elevation": np.zeros((T_PAD, B), np.float32),
        "pano": np.zeros((T_PAD, B, V_PAD, H), np.float32),
        "pano_masks": np.zeros((T_PAD, B, V_PAD), bool),
        "nav_types": np.zeros((T_PAD, B, V_PAD), np.int32),
        "action": np.zeros((T_PAD, B), np.int32),
        "stop_prob": np.zeros((T_PAD, B), np.float32),
        "og": np.full((T_PAD, B), -1, np.int32),
    }
    # agent pose: the episode's start heading (continuous: the fixture's mock simulator did not snap
    # it), elevation 0; after a move, the view through which the previous node of the path saw the
    # target (make_equiv_action + scanvp_cands pointId)
    cur = [it["path"][0] for it in items]
    heading = [float(it["heading"]) for it in items]
    elevation = [0.0] * B
    n_moves = [0] * B
    for t in range(T):
        pano, nav = pano_calls[t], nav_calls[t]
        assert pano["step"] == nav["step"] == t
        x["cur"][t] = gm.encode_viewpoints(tables, [[v] for v in cur], 1)[:, 0]
        x["cands"][t] = gm.encode_viewpoints(tables, pano["cand_vpids"], C_PAD)
        x["active"][t] = rec["active_per_step"][t]
        x["heading"][t], x["elevation"][t] = heading, elevation
        pe = arrays[pano["prefix"] + ".out.pano_embeds"]
        x["pano"][t, :, : pe.shape[1]] = pe
        x["pano_masks"][t, :, : pe.shape[1]] = arrays[pano["prefix"] + ".out.pano_masks"]
        x["nav_types"][t, :, : pe.shape[1]] = arrays[pano["prefix"] + ".in.nav_types"]
        x["stop_prob"][t] = _softmax0(arrays[nav["prefix"] + ".out.fused_logits"])
        if task == "reverie":
            obj_logits = arrays[nav["prefix"] + ".out.obj_logits"]
            view_lens = arrays[pano["prefix"] + ".in.view_lens"]
            for b in range(B):
                objs = pano["obj_ids"][b]
                if objs:
                    x["og"][t, b] = objs[int(np.argmax(obj_logits[b, view_lens[b] + 1 :]))]
        for b in range(B):
            vp = rec["env_actions_per_step"][t][b]
            if vp is None:
                continue
            # the policy's action is an index into gmap_vpids
            x["action"][t, b] = nav["gmap_vpids"][b].index(vp)
            n_moves[b] += 1
            seg = rec["trajectories"][b]["path"][n_moves[b]]
            prev = seg[-2] if len(seg) > 1 else cur[b]
            g = graphs[items[b]["scan"]]
            pid = neighbour_candidate(g, prev, vp).point_id
            heading[b], elevation[b] = float(view_heading(pid)), float(view_elevation(pid))
            cur[b] = vp
    return tables, x, T


def _body(positions, state, x):
    state = gm.update_graph(state, positions, x["cur"], x["cands"], x["active"])
    state = gm.update_node_embeds(state, x["t"], x["pano"], x["pano_masks"], x["active"])
    nav = gm.navigation_inputs(state, x["heading"], x["elevation"], x["pano"], x["pano_masks"], x["nav_types"])
    state = gm.record_stop_scores(state, x["t"], x["stop_prob"], x["active"], og=x["og"])
    # the fixture's stops are all "real" stops (goal / argmax 0): they all take the jump
    out = gm.act(state, nav, x["action"], x["action"] <= 0, x["active"])
    out.update(nav)
    return state, out


@jax.jit
def _replay(positions, x):
    B = positions.shape[0]
    state = gm.init_graph_map(B, N_MAX, x["pano"].shape[-1], C_PAD)
    return jax.lax.scan(lambda s, xt: _body(positions, s, xt), state, x)


@pytest.fixture(scope="module")
def replays(fixture):
    episodes, arrays, graphs = fixture
    out = {}
    for task, run, prefix_run in RUNS:
        tables, x, T = _build_run(episodes, arrays, graphs, task, run, prefix_run)
        state, ys = _replay(jnp.asarray(tables.positions), {k: jnp.asarray(v) for k, v in x.items()})
        out[prefix_run] = (tables, x, T, state, jax.tree_util.tree_map(np.asarray, ys))
    return out


@pytest.mark.parametrize("task,run,prefix_run", RUNS)
def test_navigation_inputs_match_fixture(fixture, replays, task, run, prefix_run):
    episodes, arrays, _ = fixture
    rec = episodes[task]["runs"][run]
    tables, x, T, state, ys = replays[prefix_run]
    gm.check_capacity(state)
    nav_calls = [c for c in rec["calls"] if c["mode"] == "navigation"]
    keys = EXACT_KEYS + (["vp_obj_masks"] if task == "reverie" else [])
    worst = {}
    for t, call in enumerate(nav_calls):
        p = call["prefix"]
        n = arrays[p + ".in.gmap_masks"].shape[1]
        v = arrays[p + ".in.vp_masks"].shape[1]
        step = {k: val[t] for k, val in ys.items()}
        assert gm.gmap_vpids(tables, step) == call["gmap_vpids"], f"{p}: gmap_vpids"
        assert step["no_vp_left"].tolist() == call["no_vp_left"], f"{p}: no_vp_left"
        for k in keys:
            mine = step[k][:, :n] if k.startswith("gmap") else step[k][:, :v]
            np.testing.assert_array_equal(mine, arrays[f"{p}.in.{k}"], err_msg=f"{p}.in.{k}")
        np.testing.assert_array_equal(
            step["vp_cand_gmap_idx"][:, :v], arrays[p + ".derived.vp_cand_gmap_idx"], err_msg=p + ".derived.vp_cand_gmap_idx"
        )
        pano_key = re.search(r"zeros\(B,1,H\), ([\w.]+)\]", call["inputs_stored_elsewhere"]["vp_img_embeds"]).group(1)
        pano = arrays[pano_key]
        np.testing.assert_array_equal(step["vp_img_embeds"][:, :v], np.concatenate([np.zeros_like(pano[:, :1]), pano], 1))
        for k in FLOAT_KEYS:
            ref = arrays[f"{p}.in.{k}"]
            mine = {"gmap_pair_dists": step[k][:, :n, :n], "vp_pos_fts": step[k][:, :v]}.get(k, step[k][:, :n])
            assert mine.shape == ref.shape, (p, k, mine.shape, ref.shape)
            diff = float(np.abs(mine - ref).max())
            worst[k] = max(worst.get(k, 0.0), diff)
            assert diff <= FLOAT_TOL, f"{p}.in.{k}: max |diff| {diff:.3g} > {FLOAT_TOL}"
        # beyond the recorded width everything is padding
        assert not step["gmap_masks"][:, n:].any() and not step["gmap_step_ids"][:, n:].any()
        assert not step["gmap_pair_dists"][:, n:].any() and not step["gmap_pos_fts"][:, n:].any()
        assert not step["gmap_img_embeds"][:, n:].any()
    print(f"\n{prefix_run}: {T} steps, max |diff| " + ", ".join(f"{k} {d:.2e}" for k, d in worst.items()))


@pytest.mark.parametrize("task,run,prefix_run", RUNS)
def test_trajectories_and_stop_jump_match_fixture(fixture, replays, task, run, prefix_run):
    episodes, _, _ = fixture
    rec = episodes[task]["runs"][run]
    tables, x, T, state, ys = replays[prefix_run]
    # per step: the move segment, then (when the episode ends at that step) the stop-time jump
    segments = []
    for t in range(T):
        segments += [ys["move_ids"][t], ys["jump_ids"][t]]
    traj = gm.trajectory_segments(tables, segments)
    assert traj == [r["path"] for r in rec["trajectories"]]
    if task == "reverie":
        pred = ys["stop_og"].max(0)  # -1 where None; each item ends once
        got = [None if int(o) < 0 else int(o) for o in pred]
        assert got == [r["pred_objid"] for r in rec["trajectories"]]
    assert ys["ended"].sum(0).tolist() == [1] * len(rec["trajectories"])
    # the env sets the new heading from the view through which prev_ids saw target_ids
    for t in range(T):
        for b, vp in enumerate(rec["env_actions_per_step"][t]):
            want = None if vp is None else vp
            got = int(ys["target_ids"][t, b])
            assert (None if got < 0 else tables.viewpoints[b][got]) == want
            if vp is not None:
                assert ys["move_ids"][t, b, int(ys["move_len"][t, b]) - 1] == ys["target_ids"][t, b]


def test_node_embeds_are_masked_means_and_running_means(fixture, replays):
    """Independent check of the embedding bookkeeping in float64 on the teacher run."""
    episodes, arrays, _ = fixture
    tables, x, T, state, ys = replays["teacher"]
    rec = episodes["r2r"]["runs"]["teacher"]
    pano_calls = [c for c in rec["calls"] if c["mode"] == "panorama"]
    b = 1  # zsNo4HB9uLZ item: candidates seen repeatedly before being visited
    sums, counts, visited = {}, {}, set()
    for t in range(T):
        if not rec["active_per_step"][t][b]:
            continue
        cur = tables.viewpoints[b][x["cur"][t, b]]
        visited.add(cur)
        pe = arrays[pano_calls[t]["prefix"] + ".out.pano_embeds"][b].astype(np.float64)
        m = arrays[pano_calls[t]["prefix"] + ".out.pano_masks"][b]
        sums[cur], counts[cur] = pe[m].mean(0), 1
        for j, vp in enumerate(pano_calls[t]["cand_vpids"][b]):
            if vp not in visited:
                sums[vp] = sums.get(vp, 0.0) + pe[j]
                counts[vp] = counts.get(vp, 0) + 1
        row = gm.gmap_vpids(tables, {k: v[t] for k, v in ys.items()})[b]
        for g, vp in enumerate(row[1:], start=1):
            np.testing.assert_allclose(ys["gmap_img_embeds"][t, b, g], sums[vp] / counts[vp], atol=FLOAT_TOL, rtol=0)
    assert max(counts.values()) >= 2  # a running mean over several sightings was exercised


def test_update_graph_jits_standalone_and_skips_inactive(fixture):
    _, _, graphs = fixture
    g = graphs["8194nk5LbLH"]
    start = "6776097c17ed4b93aee61704eb32f06c"
    tables = gm.build_episode_tables(graphs, ["8194nk5LbLH"] * RB, [start] * RB, pad_to=53)
    nbs = g.neighbours(start)
    cands = gm.encode_viewpoints(tables, [nbs] * RB, RC)
    state = gm.init_graph_map(RB, RN, RH, RC)
    active = np.array([True] + [False] * (RB - 1))
    state = _update_graph(state, tables.positions, tables.start_ids, cands, active)
    assert state.num_nodes.tolist() == [1 + len(nbs)] + [0] * (RB - 1)
    assert state.node_ids[0, : 1 + len(nbs)].tolist() == [g.row(start)] + [g.row(v) for v in nbs]
    # edge lengths = graph weights; candidate pairs relaxed through the start node
    for j, v in enumerate(nbs, start=1):
        assert abs(float(state.dist[0, 0, j]) - g.weights[g.row(start), g.row(v)]) < 1e-5
    assert abs(float(state.dist[0, 1, 2]) - (g.distance(nbs[0], start) + g.distance(start, nbs[1]))) < 1e-5
    assert int(state.pivot[0, 1, 2]) == 0 and int(state.pivot[0, 0, 1]) == -1
    assert bool(state.visited[0, 0]) and not bool(state.visited[0, 1:].any())
    # from the current node: a direct edge is a 1-hop path, the node itself an empty one
    _, ids, length = _path_to(state, jnp.array([2] + [0] * (RB - 1)))
    assert length.tolist() == [1] + [0] * (RB - 1)
    assert ids[0, 0] == g.row(nbs[1]) and (ids[0, 1:] == -1).all() and (ids[1:] == -1).all()


def test_overflow_is_reported(fixture):
    _, _, graphs = fixture
    start = "6776097c17ed4b93aee61704eb32f06c"
    tables = gm.build_episode_tables(graphs, ["8194nk5LbLH"], [start])
    nbs = graphs["8194nk5LbLH"].neighbours(start)
    state = gm.init_graph_map(1, 3, 4, len(nbs))
    state = jax.jit(gm.update_graph)(state, tables.positions, tables.start_ids, gm.encode_viewpoints(tables, [nbs], len(nbs)), np.array([True]))
    assert int(state.num_nodes[0]) == 3 and (np.asarray(state.cand_slots[0]) == -1).sum() == len(nbs) - 2
    with pytest.raises(ConfigError, match="n_max=3"):
        gm.check_capacity(state)


def test_bad_input_errors(fixture):
    _, _, graphs = fixture
    with pytest.raises(DataError, match="no navigation graph loaded for scan 'nope'"):
        gm.build_episode_tables(graphs, ["nope"], ["x"])
    with pytest.raises(DataError, match="'not-a-vp'"):
        gm.build_episode_tables(graphs, ["8194nk5LbLH"], ["not-a-vp"])
    tables = gm.build_episode_tables(graphs, ["8194nk5LbLH"], ["6776097c17ed4b93aee61704eb32f06c"])
    with pytest.raises(DataError, match="item 0, entry 1: viewpoint 'zzz'"):
        gm.encode_viewpoints(tables, [["6776097c17ed4b93aee61704eb32f06c", "zzz"]], 4)
    with pytest.raises(ConfigError, match="width 1"):
        gm.encode_viewpoints(tables, [["6776097c17ed4b93aee61704eb32f06c"] * 2], 1)
    state = gm.init_graph_map(1, 4, 4, 3)
    with pytest.raises(ConfigError, match="max_cands=3"):
        gm.update_graph(state, tables.positions, tables.start_ids, np.full((1, 5), -1), np.array([True]))
    with pytest.raises(ConfigError, match="n_max must be >= 1"):
        gm.init_graph_map(1, 0, 4, 3)


# ------------------------------------------------------------------------------------------------
# Long random explorations against a plain-Python map written from the original's semantics
# (dict insertion order, FloydGraph with defaultdict(95959595) / "" pivots, strict '<' and '>').


class _RefFloyd:
    def __init__(self):
        from collections import defaultdict

        self.dis = defaultdict(lambda: defaultdict(lambda: gm.UNKNOWN_DIST))
        self.point = defaultdict(lambda: defaultdict(lambda: ""))
        self.visited = set()

    def distance(self, x, y):
        return 0 if x == y else self.dis[x][y]

    def add_edge(self, x, y, d):
        if d < self.dis[x][y]:
            self.dis[x][y] = self.dis[y][x] = d
            self.point[x][y] = self.point[y][x] = ""

    def update(self, k):
        for x in self.dis:
            for y in self.dis:
                if x != y and self.dis[x][k] + self.dis[k][y] < self.dis[x][y]:
                    self.dis[x][y] = self.dis[y][x] = self.dis[x][k] + self.dis[k][y]
                    self.point[x][y] = self.point[y][x] = k
        self.visited.add(k)

    def path(self, x, y):
        if x == y:
            return []
        k = self.point[x][y]
        return [y] if k == "" else self.path(x, k) + self.path(k, y)


class _RefMap:
    def __init__(self, start):
        self.start, self.pos, self.graph = start, {}, _RefFloyd()
        self.stop = {}

    def update_graph(self, vp, pos, cands):
        self.pos[vp] = pos[vp]
        for c in cands:
            self.pos[c] = pos[c]
            self.graph.add_edge(vp, c, float(np.sqrt(((pos[c] - pos[vp]) ** 2).sum())))
        self.graph.update(vp)

    def gmap_vpids(self):
        vis = [k for k in self.pos if k in self.graph.visited]
        return [None] + vis + [k for k in self.pos if k not in self.graph.visited]

    def pos_fts(self, cur, vps, heading, elevation):
        rows = []
        for vp in vps:
            if vp is None:
                rows.append([0.0, 0.0, 0, 0, 0])
                continue
            a, b = self.pos[cur], self.pos[vp]
            dx, dy, dz = b - a
            xy, xyz = max(np.hypot(dx, dy), 1e-8), max(np.sqrt(dx * dx + dy * dy + dz * dz), 1e-8)
            h = np.arcsin(dx / xy)
            h = (np.pi - h if b[1] < a[1] else h) - heading
            e = np.arcsin(dz / xyz) - elevation
            rows.append([h, e, xyz / 30, self.graph.distance(cur, vp) / 30, len(self.graph.path(cur, vp)) / 10])
        r = np.array(rows, np.float64)
        ang = r[:, :2].astype(np.float32)
        return np.concatenate([np.stack([np.sin(ang[:, 0]), np.cos(ang[:, 0]), np.sin(ang[:, 1]), np.cos(ang[:, 1])], 1), r[:, 2:]], 1)

    def best_stop(self):
        node, score = None, -float("inf")
        for k, v in self.stop.items():
            if v > score:
                node, score = k, v
        return node


def test_long_random_explorations_match_python_reference(fixture):
    _, _, graphs = fixture
    rng = np.random.default_rng(0)
    scans = ["zsNo4HB9uLZ", "zsNo4HB9uLZ", "8194nk5LbLH"]
    starts = [graphs[s].viewpoints[int(rng.integers(len(graphs[s])))] for s in scans]
    B, N, C, T, H = RB, RN, RC, 15, RH
    V = C + 2
    tables = gm.build_episode_tables(graphs, scans, starts, pad_to=53)
    # the reference works on the same (start-relative) float32 positions, in float64
    pos = [{vp: tables.positions[b, i].astype(np.float64) for i, vp in enumerate(tables.viewpoints[b])} for b in range(B)]
    refs = [_RefMap(s) for s in starts]
    cur = list(starts)
    ended = [False] * B
    cands = [None] * B
    step_graph, step_embeds, step_nav, step_stop = _update_graph, _update_node_embeds, _navigation_inputs, _record_stop_scores
    state = gm.init_graph_map(B, N, H, C)
    n_multi_hop = n_ties = 0
    for t in range(T):
        active = np.array([not e for e in ended])
        for b in range(B):
            if active[b]:  # an ended item keeps its last observation
                nbs = graphs[scans[b]].neighbours(cur[b])
                cands[b] = [nbs[i] for i in rng.permutation(len(nbs))]  # any candidate order
                refs[b].update_graph(cur[b], pos[b], cands[b])
        heading = rng.uniform(-np.pi, 2 * np.pi, B).astype(np.float32)
        elevation = rng.uniform(-0.6, 0.6, B).astype(np.float32)
        pano = rng.standard_normal((B, V, H)).astype(np.float32)
        masks = np.ones((B, V), bool)
        nav_types = np.zeros((B, V), np.int32)
        for b in range(B):
            nav_types[b, : len(cands[b])] = 1
        cur_ids = gm.encode_viewpoints(tables, [[v] for v in cur], 1)[:, 0]
        state = step_graph(state, tables.positions, cur_ids, gm.encode_viewpoints(tables, cands, C), active)
        state = step_embeds(state, t, pano, masks, active)
        nav = jax.tree_util.tree_map(np.asarray, step_nav(state, heading, elevation, pano, masks, nav_types))
        got_vpids = gm.gmap_vpids(tables, nav)
        # coarse stop probabilities so that ties (first recorded wins) happen
        probs = rng.choice([0.25, 0.5], B).astype(np.float32)
        state = step_stop(state, t, probs, active)
        actions = np.zeros(B, np.int32)
        hops, node_ids, num_nodes = (np.asarray(x) for x in (state.hops, state.node_ids, state.num_nodes))
        for b in range(B):
            ref = refs[b]
            want = ref.gmap_vpids()
            assert got_vpids[b] == want, (t, b)
            # every pair's hop count (iterated from the previous step's counts) = len(FloydGraph.path)
            vps = [tables.viewpoints[b][int(i)] for i in node_ids[b, : num_nodes[b]]]
            assert hops[b, : len(vps), : len(vps)].tolist() == [[len(ref.graph.path(x, y)) for y in vps] for x in vps], (t, b)
            n = len(want)
            pd = np.array([[0.0 if 0 in (i, j) or i == j else ref.graph.distance(want[i], want[j]) for j in range(n)] for i in range(n)])
            np.testing.assert_allclose(nav["gmap_pair_dists"][b, :n, :n], pd, atol=FLOAT_TOL, rtol=0)
            np.testing.assert_allclose(nav["gmap_pos_fts"][b, 1:n], ref.pos_fts(cur[b], want[1:], heading[b], elevation[b]), atol=FLOAT_TOL, rtol=0)
            cand_fts = ref.pos_fts(cur[b], cands[b], heading[b], elevation[b])
            np.testing.assert_allclose(nav["vp_pos_fts"][b, 1 : 1 + len(cands[b]), 7:], cand_fts, atol=FLOAT_TOL, rtol=0)
            assert nav["vp_cand_gmap_idx"][b, 1 : 1 + len(cands[b])].tolist() == [want.index(c) for c in cands[b]]
            if not active[b]:
                continue
            ref.stop[cur[b]] = float(probs[b])
            unvisited = [g for g, vp in enumerate(want) if g > 0 and vp not in ref.graph.visited]
            assert bool(nav["no_vp_left"][b]) == (not unvisited)
            if unvisited and t < T - 1 and rng.random() > 0.1:
                actions[b] = rng.choice(unvisited)  # often a node far away: a multi-hop teleport
        res = jax.tree_util.tree_map(np.asarray, _act(state, nav, actions, active & (actions == 0), active))
        move_ids, move_len, jump_ids, stop_id = res["move_ids"], res["move_len"], res["jump_ids"], res["stop_ids"]
        for b in range(B):
            if not active[b]:
                continue
            ref = refs[b]
            if actions[b] > 0:
                target = got_vpids[b][actions[b]]
                want_path = ref.graph.path(cur[b], target)
                assert gm.decode_viewpoints(tables, move_ids)[b][: int(move_len[b])] == want_path
                prev = want_path[-2] if len(want_path) > 1 else cur[b]
                assert tables.viewpoints[b][int(res["prev_ids"][b])] == prev
                assert all(v is None for v in gm.decode_viewpoints(tables, move_ids)[b][int(move_len[b]) :])
                n_multi_hop += len(want_path) > 1
                cur[b] = target
            else:
                best = ref.best_stop()
                n_ties += sum(v == ref.stop[best] for v in ref.stop.values()) > 1
                assert tables.viewpoints[b][int(stop_id[b])] == best
                assert [v for v in gm.decode_viewpoints(tables, jump_ids)[b] if v] == ref.graph.path(cur[b], best)
                ended[b] = True
            assert bool(res["ended"][b]) == ended[b]
        if all(ended):
            break
    gm.check_capacity(state)
    print(f"\nrandom explorations: {t + 1} steps, {n_multi_hop} multi-hop moves, {n_ties} stop ties, nodes {np.asarray(state.num_nodes).tolist()}")
    assert n_multi_hop >= 3 and n_ties >= 1, (n_multi_hop, n_ties)


def test_gradients_flow_from_gmap_embeds_into_panorama_embeds(fixture):
    """The original keeps autograd through the node embeddings (the IL loss trains the panorama
    encoder through gmap_img_embeds); the integer while-loops must not block jax.grad."""
    _, _, graphs = fixture
    start = "6776097c17ed4b93aee61704eb32f06c"
    tables = gm.build_episode_tables(graphs, ["8194nk5LbLH"], [start])
    nbs = graphs["8194nk5LbLH"].neighbours(start)
    cands = gm.encode_viewpoints(tables, [nbs], len(nbs))
    n_tok = len(nbs) + 3

    def f(pano):
        s = gm.init_graph_map(1, 8, 2, len(nbs))
        s = gm.update_graph(s, tables.positions, tables.start_ids, cands, jnp.array([True]))
        masks = jnp.ones((1, n_tok), bool)
        s = gm.update_node_embeds(s, 0, pano, masks, jnp.array([True]))
        nav = gm.navigation_inputs(s, jnp.zeros(1), jnp.zeros(1), pano, masks, jnp.zeros((1, n_tok), jnp.int32))
        return nav["gmap_img_embeds"].sum() + nav["gmap_pos_fts"].sum()

    grad = np.asarray(jax.jit(jax.grad(f))(jnp.ones((1, n_tok, 2))))
    # every token feeds the start node's mean (1/n); candidate token j also is node j's embedding
    want = np.full((n_tok,), 1.0 / n_tok, np.float32)
    want[: len(nbs)] += 1.0
    np.testing.assert_allclose(grad[0, :, 0], want, rtol=1e-6)
    np.testing.assert_allclose(grad[0, :, 1], want, rtol=1e-6)


# ------------------------------------------------------------------------------------------------
# The rollout without the model, in one compiled lax.scan: environment.py gives the observations
# (candidates, nav_types, view_lens) and executes the map's moves; the model's outputs (panorama
# embeddings, decision logits) and the chosen actions are the recorded ones.


@pytest.fixture(scope="module")
def env_replays(fixture):
    from imaginejax.env import environment as E

    episodes, arrays, graphs = fixture
    world = E.build_world(graphs, candidate_order="viewpoint_id")  # the fixture's env sorted candidates
    W = world.arrays
    feats = jnp.zeros((len(world.feature_keys), 36, 1), jnp.float32)  # view features are not needed
    n_views = E.observe_duet(W, feats, E.reset(W, [0], [0], [0.0])).nav_types.shape[-1]
    C = world.max_candidates

    def body(carry, x):
        m, st, heading, elevation, moved = carry
        active = ~st.ended
        o = E.observe_duet(W, feats, st)
        pano_masks = jnp.arange(n_views)[None, :] < o.view_lens[:, None]
        m = gm.update_graph(m, W.positions[st.scan], st.node, o.candidates.nodes, active)
        m = gm.update_node_embeds(m, x["t"], x["pano"], pano_masks, active)
        # gmap/vp position features use the agent's heading: under the fixture's 'unsnapped' start
        # heading the episode's continuous one until the first move (start_angles)
        nav = gm.navigation_inputs(m, heading, elevation, x["pano"], pano_masks, o.nav_types)
        m = gm.record_stop_scores(m, x["t"], x["stop_prob"], active)
        out = gm.act(m, nav, x["action"], x["action"] <= 0, active)
        st = E.move_to(W, st, out["target_ids"], out["prev_ids"])
        moved = moved | (out["target_ids"] >= 0)
        cam_h, cam_e = E.camera_angles(st)
        out.update(nav)
        out["invalid"] = st.invalid
        return (m, st, jnp.where(moved, cam_h, heading), jnp.where(moved, cam_e, elevation), moved), out

    @jax.jit
    def rollout(st, heading, xs):
        B = heading.shape[0]
        m = gm.init_graph_map(B, N_MAX, xs["pano"].shape[-1], C)
        carry = (m, st, heading, jnp.zeros(B, jnp.float32), jnp.zeros(B, bool))
        return jax.lax.scan(body, carry, xs)

    out = {}
    for task, run, prefix_run in RUNS[:2]:  # R2R (the env has no REVERIE objects)
        items = episodes[task]["items"]
        tables, x, T = _build_run(episodes, arrays, graphs, task, run, prefix_run)
        enc = [world.encode(it["scan"], it["path"][0]) for it in items]
        heading = jnp.asarray([it["heading"] for it in items], jnp.float32)
        st = E.reset(W, [e[0] for e in enc], [e[1] for e in enc], heading)
        heading, _ = E.start_angles(st, heading, "unsnapped")
        pano = np.zeros(x["pano"].shape[:2] + (n_views, x["pano"].shape[-1]), np.float32)
        w = min(V_PAD, n_views)  # the env's panorama width is the world's longest panorama
        assert not x["pano"][:, :, w:].any()
        pano[:, :, :w] = x["pano"][:, :, :w]
        xs = {"t": x["t"], "pano": pano, "stop_prob": x["stop_prob"], "action": x["action"]}
        (m, st, _, _, _), ys = rollout(st, heading, jax.tree_util.tree_map(jnp.asarray, xs))
        out[prefix_run] = (tables, T, m, jax.tree_util.tree_map(np.asarray, ys))
    return out


@pytest.mark.slow  # one extra compilation of the env + map scan (~10 s CPU)
@pytest.mark.parametrize("task,run,prefix_run", RUNS[:2])
def test_env_and_map_rollout_under_scan_matches_fixture(fixture, env_replays, task, run, prefix_run):
    episodes, arrays, _ = fixture
    rec = episodes[task]["runs"][run]
    tables, T, m, ys = env_replays[prefix_run]
    gm.check_capacity(m)
    assert not ys["invalid"].any()
    for t, call in enumerate(c for c in rec["calls"] if c["mode"] == "navigation"):
        p = call["prefix"]
        n = arrays[p + ".in.gmap_masks"].shape[1]
        v = arrays[p + ".in.vp_masks"].shape[1]
        step = {k: val[t] for k, val in ys.items()}
        assert gm.gmap_vpids(tables, step) == call["gmap_vpids"]
        for k in EXACT_KEYS:
            mine = step[k][:, :n] if k.startswith("gmap") else step[k][:, :v]
            np.testing.assert_array_equal(mine, arrays[f"{p}.in.{k}"], err_msg=f"{p}.in.{k}")
        np.testing.assert_array_equal(step["vp_cand_gmap_idx"][:, :v], arrays[p + ".derived.vp_cand_gmap_idx"])
        for k in FLOAT_KEYS:
            ref = arrays[f"{p}.in.{k}"]
            mine = {"gmap_pair_dists": step[k][:, :n, :n], "vp_pos_fts": step[k][:, :v]}.get(k, step[k][:, :n])
            np.testing.assert_allclose(mine, ref, atol=FLOAT_TOL, rtol=0, err_msg=f"{p}.in.{k}")
    segments = []
    for t in range(T):
        segments += [ys["move_ids"][t], ys["jump_ids"][t]]
    assert gm.trajectory_segments(tables, segments) == [r["path"] for r in rec["trajectories"]]


@pytest.mark.slow  # imports the fixture checkpoint and compiles the navigation model once
def test_closed_loop_argmax_rollout_with_the_model(fixture):
    """The model decides: map inputs (padded to N_MAX) -> duet.navigate with the fixture weights ->
    argmax -> the map's move / stop jump. The argmax run's fused logits and trajectories come back."""
    from imaginejax.checkpoints_convert.duet import import_duet_checkpoint
    from imaginejax.models import duet

    episodes, arrays, graphs = fixture
    ref = pathlib.Path(__file__).parent / "data" / "reference" / "duet_tiny"
    params, _, cfg = import_duet_checkpoint(ref / "state_dict.pt", num_heads=4)
    items, rec = episodes["r2r"]["items"], episodes["r2r"]["runs"]["argmax"]
    tables, x, T = _build_run(episodes, arrays, graphs, "r2r", "argmax", "argmax")
    a = lambda k: jnp.asarray(arrays[k])  # noqa: E731
    ctx = duet.episode_context(
        a("argmax.00.language.out.txt_embeds"), a("argmax.00.language.in.txt_masks"),
        a("argmax.02.align_with_contrastive_loss.out.aligned_imagine_embeds"),
        a("argmax.02.align_with_contrastive_loss.in.imagine_masks"),
    )
    model_keys = ["gmap_img_embeds", "gmap_step_ids", "gmap_pos_fts", "gmap_masks", "gmap_pair_dists",
                  "gmap_visited_masks", "vp_img_embeds", "vp_pos_fts", "vp_masks", "vp_nav_masks", "vp_cand_gmap_idx"]

    @jax.jit
    def map_and_model(m, t, cur_ids, cands, active, heading, elevation, pano, pano_masks, nav_types):
        m = gm.update_graph(m, tables.positions, cur_ids, cands, active)
        m = gm.update_node_embeds(m, t, pano, pano_masks, active)
        nav = gm.navigation_inputs(m, heading, elevation, pano, pano_masks, nav_types)
        return m, nav, duet.navigate(params, ctx, **{k: nav[k] for k in model_keys}, config=cfg)["fused_logits"]

    @jax.jit
    def decide(m, t, fused, nav, action, stop, active):
        m = gm.record_stop_scores(m, t, jax.nn.softmax(fused, -1)[:, 0], active)
        return m, gm.act(m, nav, action, stop, active)

    pano_calls = [c for c in rec["calls"] if c["mode"] == "panorama"]
    nav_calls = [c for c in rec["calls"] if c["mode"] == "navigation"]
    B = len(items)
    m = gm.init_graph_map(B, N_MAX, x["pano"].shape[-1], C_PAD)
    active = np.ones(B, bool)
    cur = [it["path"][0] for it in items]
    heading = np.array([it["heading"] for it in items], np.float32)
    elevation = np.zeros(B, np.float32)
    segments, worst = [], 0.0
    for t in range(T):
        cands = gm.encode_viewpoints(tables, pano_calls[t]["cand_vpids"], C_PAD)
        cur_ids = gm.encode_viewpoints(tables, [[v] for v in cur], 1)[:, 0]
        m, nav, fused = map_and_model(m, t, cur_ids, cands, active, heading, elevation,
                                      x["pano"][t], x["pano_masks"][t], x["nav_types"][t])
        fused = np.asarray(fused)
        want = arrays[nav_calls[t]["prefix"] + ".out.fused_logits"]
        n = want.shape[1]
        np.testing.assert_array_equal(np.isneginf(fused[:, :n]), np.isneginf(want))
        assert np.isneginf(fused[:, n:]).all()
        fin = np.isfinite(want)
        worst = max(worst, float(np.abs(fused[:, :n][fin] - want[fin]).max()))
        act_t = fused.argmax(1)
        stop = active & ((act_t == 0) | np.asarray(nav["no_vp_left"]) | (t == 14))
        m, res = decide(m, t, jnp.asarray(fused), nav, act_t, stop, active)
        res = jax.tree_util.tree_map(np.asarray, res)
        segments += [res["move_ids"], res["jump_ids"]]
        for b in np.flatnonzero(res["target_ids"] >= 0):
            prev, tgt = (tables.viewpoints[b][int(res[k][b])] for k in ("prev_ids", "target_ids"))
            pid = neighbour_candidate(graphs[items[b]["scan"]], prev, tgt).point_id
            heading[b], elevation[b] = float(view_heading(pid)), float(view_elevation(pid))
            cur[b] = tgt
        active = active & ~res["ended"]
        if not active.any():
            break
    assert worst <= 1e-4, worst
    assert gm.trajectory_segments(tables, segments) == [r["path"] for r in rec["trajectories"]]
