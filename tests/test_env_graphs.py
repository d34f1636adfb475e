"""Navigation graphs (EVAL_SPEC §3.1) and candidate geometry (§5.3)."""
import heapq
import json
import math
import pathlib
import time

import numpy as np
import pytest

from imaginejax.env import graphs as G
from imaginejax.errors import DataError

CONN = pathlib.Path(__file__).resolve().parent / "data" / "connectivity"
SCANS = ["8194nk5LbLH", "zsNo4HB9uLZ"]
SHARED_CONN = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "connectivity"  # ../shared beside the repo


@pytest.fixture(scope="module")
def graphs():
    return G.load_graphs(CONN, SCANS)


def _edges_from_file(scan):
    """Edges straight from the JSON, the way the official load_nav_graphs adds them."""
    data = json.load(open(CONN / f"{scan}_connectivity.json"))
    edges = {}
    for i, item in enumerate(data):
        if not item["included"]:
            continue
        for j, conn in enumerate(item["unobstructed"]):
            if conn and data[j]["included"]:
                p, q = item["pose"], data[j]["pose"]
                w = ((p[3] - q[3]) ** 2 + (p[7] - q[7]) ** 2 + (p[11] - q[11]) ** 2) ** 0.5
                edges.setdefault(item["image_id"], {})[data[j]["image_id"]] = w
                edges.setdefault(data[j]["image_id"], {})[item["image_id"]] = w
    return data, edges


def _plain_dijkstra(edges, src):
    dist = {src: 0.0}
    heap = [(0.0, src)]
    done = set()
    while heap:
        d, v = heapq.heappop(heap)
        if v in done:
            continue
        done.add(v)
        for u, w in edges[v].items():
            if d + w < dist.get(u, math.inf):
                dist[u] = d + w
                heapq.heappush(heap, (d + w, u))
    return dist


@pytest.mark.parametrize("scan", SCANS)
def test_nodes_edges_positions(graphs, scan):
    g = graphs[scan]
    data, edges = _edges_from_file(scan)
    assert g.viewpoints == tuple(d["image_id"] for d in data if d["image_id"] in edges)  # file order
    assert set(g.viewpoints) == set(edges)
    assert int(g.adjacency.sum()) == sum(len(v) for v in edges.values())
    assert (g.adjacency == g.adjacency.T).all() and not g.adjacency.diagonal().any()
    by_id = {d["image_id"]: d for d in data}
    for vp in g.viewpoints[:5]:
        p = by_id[vp]["pose"]
        np.testing.assert_array_equal(g.positions[g.index[vp]], [p[3], p[7], p[11]])
        assert sorted(g.neighbours(vp)) == sorted(edges[vp])


@pytest.mark.parametrize("scan", SCANS)
def test_distances_match_plain_dijkstra(graphs, scan):
    g = graphs[scan]
    _, edges = _edges_from_file(scan)
    worst = 0.0
    for a in g.viewpoints:
        ref = _plain_dijkstra(edges, a)
        assert len(ref) == len(g)  # one connected component
        for b, d in ref.items():
            worst = max(worst, abs(g.distance(a, b) - d))
    assert worst <= 1e-12
    assert g.distances.dtype == np.float64 and (np.diag(g.distances) == 0).all()


@pytest.mark.parametrize("scan", SCANS)
def test_shortest_paths_are_networkx_paths(graphs, scan):
    nx = pytest.importorskip("networkx")
    g = graphs[scan]
    _, edges = _edges_from_file(scan)
    data = json.load(open(CONN / f"{scan}_connectivity.json"))
    G_nx = nx.Graph()
    # add edges in the official order (file order of i, then j) so adjacency order matches
    for i, item in enumerate(data):
        if item["included"]:
            for j, conn in enumerate(item["unobstructed"]):
                if conn and data[j]["included"]:
                    G_nx.add_edge(item["image_id"], data[j]["image_id"], weight=edges[item["image_id"]][data[j]["image_id"]])
    paths = dict(nx.all_pairs_dijkstra_path(G_nx))
    lengths = dict(nx.all_pairs_dijkstra_path_length(G_nx))
    n_checked = 0
    for a in g.viewpoints:
        for b in g.viewpoints:
            assert g.shortest_path(a, b) == paths[a][b]
            assert g.distance(a, b) == lengths[a][b]  # bit-identical
            n_checked += 1
    assert n_checked == len(g) ** 2


def test_bad_input(tmp_path, graphs):
    with pytest.raises(DataError, match="nosuchscan"):
        G.load_scan_graph(CONN, "nosuchscan")
    (tmp_path / "broken_connectivity.json").write_text('[{"image_id": "a",')
    with pytest.raises(DataError, match="broken_connectivity.json"):
        G.load_scan_graph(tmp_path, "broken")
    rec = lambda vid, unob: {"image_id": vid, "pose": [0.0] * 16, "included": True, "unobstructed": unob, "height": 1.0}
    (tmp_path / "asym_connectivity.json").write_text(json.dumps([rec("a", [False, True]), rec("b", [False, False])]))
    with pytest.raises(DataError, match="asym_connectivity.json.*not symmetric"):
        G.load_scan_graph(tmp_path, "asym")
    (tmp_path / "short_connectivity.json").write_text(json.dumps([{"image_id": "a", "pose": [0.0] * 3}]))
    with pytest.raises(DataError, match="record 0"):
        G.load_scan_graph(tmp_path, "short")
    g = graphs[SCANS[0]]
    with pytest.raises(DataError, match="not-a-vp"):
        g.distance("not-a-vp", g.viewpoints[0])


def test_excluded_and_isolated_viewpoints_are_not_nodes(tmp_path):
    pose = lambda x, y, z: [1, 0, 0, x, 0, 1, 0, y, 0, 0, 1, z, 0, 0, 0, 1]
    recs = [
        {"image_id": "a", "pose": pose(0, 0, 0), "included": True, "unobstructed": [False, True, True, False]},
        {"image_id": "b", "pose": pose(3, 4, 0), "included": True, "unobstructed": [True, False, False, False]},
        {"image_id": "c", "pose": pose(0, 1, 0), "included": False, "unobstructed": [True, False, False, False]},
        {"image_id": "d", "pose": pose(9, 9, 9), "included": True, "unobstructed": [False, False, False, False]},
    ]
    (tmp_path / "toy_connectivity.json").write_text(json.dumps(recs))
    g = G.load_scan_graph(tmp_path, "toy")
    assert g.viewpoints == ("a", "b")
    assert g.distance("a", "b") == 5.0 and g.shortest_path("b", "a") == ["b", "a"]


def test_angle_feature_and_views():
    assert G.view_heading(13) == pytest.approx(math.radians(30))
    assert G.view_elevation(5) == pytest.approx(math.radians(-30)) and G.view_elevation(30) == pytest.approx(math.radians(30))
    f = G.angle_feature(0.3, -0.2, 8)
    np.testing.assert_allclose(f, [math.sin(0.3), math.cos(0.3), math.sin(-0.2), math.cos(-0.2)] * 2)
    v = G.view_angle_features(14)  # base: heading 60 deg, horizon
    np.testing.assert_allclose(v[14], [0, 1, 0, 1], atol=1e-15)
    np.testing.assert_allclose(v[0], G.angle_feature(math.radians(-60), math.radians(-30)))


@pytest.mark.parametrize("scan", SCANS)
def test_candidate_table_matches_sweep_reference(graphs, scan):
    """Vectorised table == the per-neighbour strict-'<' sweep over the 36 views (EVAL_SPEC §5.3)."""
    g = graphs[scan]
    table = G.candidate_table(g, "graph")
    for i, vp in enumerate(g.viewpoints):
        ref = G.candidates(g, vp)
        assert [g.viewpoints[r] for r in table.rows[i]] == [c.viewpoint for c in ref]
        assert list(table.point_ids[i]) == [c.point_id for c in ref]
        np.testing.assert_allclose(table.headings[i], [c.heading for c in ref], atol=1e-12)
        np.testing.assert_allclose(table.elevations[i], [c.elevation for c in ref], atol=1e-12)
        np.testing.assert_allclose(table.distances[i], [c.distance for c in ref], atol=1e-12)
    by_id = G.candidate_table(g, "viewpoint_id")
    for i in range(len(g)):
        names = [g.viewpoints[r] for r in by_id.rows[i]]
        assert names == sorted(names)


def test_pointid_and_mattersim_order_on_a_star():
    """A star around the origin: directions picked so the expected pointIds and sweep order are known."""
    dirs = {  # heading (deg), elevation (deg) -> expected pointId
        "n20": ((20.0, 0.0), 13),  # nearest view: 30 deg heading, horizon
        "e95": ((95.0, 20.0), 27),  # 90 deg, up
        "w278": ((278.0, -25.0), 9),  # 270 deg, down
        "n5": ((5.0, -2.0), 12),
    }
    vps = ["o"] + list(dirs)
    pos = [[0.0, 0.0, 0.0]]
    for (h, e), _ in dirs.values():
        h, e = math.radians(h), math.radians(e)
        pos.append([2 * math.sin(h) * math.cos(e), 2 * math.cos(h) * math.cos(e), 2 * math.sin(e)])
    adj = np.zeros((5, 5), bool)
    adj[0, 1:] = adj[1:, 0] = True
    g = G.scan_graph_from_arrays("star", vps, pos, adj)
    t = G.candidate_table(g, "mattersim")
    got = {g.viewpoints[r]: int(p) for r, p in zip(t.rows[0], t.point_ids[0])}
    assert got == {k: v for k, (_, v) in dirs.items()}
    # Sweep: view 0 (heading 0) sees n5 (5 deg) and n20 (20 deg), closest first; e95 first at view 2
    # (60 deg: 35 < 40 deg); w278 first at view 8 (240 deg: 38 < 40 deg).
    assert [g.viewpoints[r] for r in t.rows[0]] == ["n5", "n20", "e95", "w278"]
    c = {x.viewpoint: x for x in G.candidates(g, "o")}
    assert c["e95"].heading == pytest.approx(math.radians(95)) and c["e95"].elevation == pytest.approx(math.radians(20))


@pytest.mark.slow
@pytest.mark.skipif(not SHARED_CONN.is_dir(), reason="needs the 90 scans of ../shared/data/connectivity")
def test_all_90_scans_load_in_seconds():
    t0 = time.perf_counter()
    gs = G.load_graphs(SHARED_CONN)
    elapsed = time.perf_counter() - t0
    assert len(gs) == 90
    assert sum(len(g) for g in gs.values()) == 10559
    assert sum(int(g.adjacency.sum()) // 2 for g in gs.values()) == 21468
    assert all(np.isfinite(g.distances).all() for g in gs.values())  # each scan one component
    assert elapsed < 30, elapsed


def test_candidate_relative_angles(graphs):
    g = graphs["zsNo4HB9uLZ"]
    vp = g.viewpoints[0]
    for c in G.candidates(g, vp):
        h, e = c.relative(c.point_id)
        # the squared angular distance separates into heading and elevation, so the pointId view is the
        # nearest heading step and the nearest elevation level (up to the +-30 deg rows)
        assert abs(h) <= math.radians(15) + 1e-12
        assert abs(e) <= math.radians(15) + 1e-12 or abs(c.elevation) > math.radians(45)
        np.testing.assert_allclose(c.angle_feature(0), G.angle_feature(c.heading, c.elevation + math.radians(30)))
        src, dst = g.positions[g.index[vp]], g.positions[g.index[c.viewpoint]]
        assert c.distance == pytest.approx(float(np.linalg.norm(dst - src)))
        # absolute direction is the displacement's heading atan2(dx, dy) and elevation
        d = dst - src
        assert math.cos(c.heading - math.atan2(d[0], d[1])) == pytest.approx(1.0)
        assert c.elevation == pytest.approx(math.atan2(d[2], math.hypot(d[0], d[1])))
