"""Matterport3D navigation graphs built from the connectivity JSONs, without MatterSim.

Edge rules, weights and distances follow EVAL_SPEC §3.1 (the official R2R ``load_nav_graphs``):
edge (i, j) iff ``included[i] and unobstructed[i][j] and included[j]``; weight = Euclidean distance
between the pose translations ``(pose[3], pose[7], pose[11])``; viewpoints without any edge are not
graph nodes. Shortest paths reproduce ``networkx.all_pairs_dijkstra_path`` including its tie-breaking.

Candidate geometry follows the MatterSim conventions of EVAL_SPEC §5.3 (heading from +y, clockwise
positive; elevation up positive; 36 discretized views).
"""
from __future__ import annotations

import heapq
import itertools
import json
import math
import os
from dataclasses import dataclass, field

import numpy as np

from imaginejax.errors import DataError

NUM_VIEWS = 36
VIEWS_PER_LEVEL = 12
VIEW_STEP = math.radians(30)
# MatterSim restricted navigation: a neighbour is navigable from a view when the horizontal angle to
# it is within half the horizontal field of view (VFOV 60 deg, 640x480 -> 40 deg).
HALF_HFOV = math.radians(60) * 640 / 480 / 2


@dataclass(frozen=True, eq=False)
class ScanGraph:
    """The navigation graph of one scan. Node rows are in connectivity-file order."""

    scan: str
    viewpoints: tuple[str, ...]
    index: dict[str, int]
    positions: np.ndarray  # (N, 3) float64
    adjacency: np.ndarray  # (N, N) bool, symmetric
    distances: np.ndarray  # (N, N) float64, all-pairs shortest path lengths
    # (N, N) float64 edge weights (0 off-edge), as Python floats computed like the original code
    weights: np.ndarray = field(repr=False, default=None)
    source_file: str = ""
    _pred_cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __len__(self) -> int:
        return len(self.viewpoints)

    def row(self, vp: str) -> int:
        """Row of viewpoint ``vp``; DataError naming scan and viewpoint when it is not a graph node."""
        try:
            return self.index[vp]
        except KeyError:
            raise DataError(
                f"viewpoint {vp!r} is not a node of the navigation graph of scan {self.scan!r}"
                f" ({self.source_file or 'connectivity'})"
            ) from None

    def distance(self, a: str, b: str) -> float:
        return float(self.distances[self.row(a), self.row(b)])

    def neighbours(self, vp: str) -> list[str]:
        """Graph neighbours of ``vp`` in file order (the order networkx stores them)."""
        i = self.row(vp)
        return [self.viewpoints[j] for j in np.flatnonzero(self.adjacency[i])]

    def is_edge(self, a: str, b: str) -> bool:
        return bool(self.adjacency[self.row(a), self.row(b)])

    def _predecessors(self, source: int) -> np.ndarray:
        pred = self._pred_cache.get(source)
        if pred is None:
            pred = _networkx_dijkstra_predecessors(self._neighbour_lists(), source)
            self._pred_cache[source] = pred
        return pred

    def _neighbour_lists(self):
        lists = self._pred_cache.get("adj")
        if lists is None:
            lists = [
                [(int(j), float(self.weights[i, j])) for j in np.flatnonzero(self.adjacency[i])]
                for i in range(len(self.viewpoints))
            ]
            self._pred_cache["adj"] = lists
        return lists

    def shortest_path(self, a: str, b: str) -> list[str]:
        """The path ``networkx.all_pairs_dijkstra_path(G)[a][b]`` gives (both ends included)."""
        src, dst = self.row(a), self.row(b)
        pred = self._predecessors(src)
        rows = [dst]
        while rows[-1] != src:
            p = int(pred[rows[-1]])
            if p < 0:
                raise DataError(f"no path from {a!r} to {b!r} in scan {self.scan!r}")
            rows.append(p)
        return [self.viewpoints[r] for r in reversed(rows)]

    def shortest_path_rows(self, src: int, dst: int) -> list[int]:
        return [self.index[v] for v in self.shortest_path(self.viewpoints[src], self.viewpoints[dst])]


def _networkx_dijkstra_predecessors(adj, source: int) -> np.ndarray:
    """Single-source Dijkstra with networkx's exact tie-breaking (``_dijkstra_multisource``).

    networkx pushes (dist, counter, node) on a heap, scans neighbours in adjacency insertion order and
    replaces a tentative path only when strictly shorter; the path to u is the path to its
    predecessor plus u, so a predecessor array reproduces its paths.
    """
    n = len(adj)
    pred = np.full(n, -1, np.int64)
    pred[source] = source
    done = [False] * n
    seen = {source: 0.0}
    counter = itertools.count()
    fringe = [(0.0, next(counter), source)]
    while fringe:
        d, _, v = heapq.heappop(fringe)
        if done[v]:
            continue
        done[v] = True
        for u, cost in adj[v]:
            vu = d + cost
            if done[u]:
                continue
            if u not in seen or vu < seen[u]:
                seen[u] = vu
                heapq.heappush(fringe, (vu, next(counter), u))
                pred[u] = v
    return pred


def _all_pairs_distances(weights: np.ndarray, adjacency: np.ndarray) -> np.ndarray:
    """All-pairs shortest path lengths in float64 (Dijkstra from every source)."""
    n = weights.shape[0]
    try:
        # lazy, heavy: scipy.sparse.csgraph costs ~0.4 s of CPU to import and `imaginejax --help` imports this
        # module (data check, the evaluator); optional too (the numpy fallback below)
        from scipy.sparse import csr_matrix
        from scipy.sparse.csgraph import dijkstra
    except ImportError:  # numpy-only fallback: vectorised Floyd-Warshall
        dist = np.where(adjacency, weights, np.inf)
        np.fill_diagonal(dist, 0.0)
        for k in range(n):
            np.minimum(dist, dist[:, k : k + 1] + dist[k : k + 1, :], out=dist)
        return dist
    rows, cols = np.nonzero(adjacency)
    graph = csr_matrix((weights[rows, cols], (rows, cols)), shape=(n, n))
    return dijkstra(graph, directed=True)


def connectivity_path(connectivity_dir, scan: str) -> str:
    return os.path.join(os.fspath(connectivity_dir), f"{scan}_connectivity.json")


def load_scan_graph(connectivity_dir, scan: str) -> ScanGraph:
    """Load ``<connectivity_dir>/<scan>_connectivity.json`` into a :class:`ScanGraph`."""
    path = connectivity_path(connectivity_dir, scan)
    if not os.path.isfile(path):
        raise DataError(f"unknown scan {scan!r}: no connectivity file {path}")
    try:
        with open(path) as f:
            data = json.load(f)
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: malformed JSON ({e})") from None
    if not isinstance(data, list) or not data:
        raise DataError(f"{path}: expected a non-empty JSON list of viewpoint records")
    n_all = len(data)
    for k, item in enumerate(data):
        try:
            ok = (
                isinstance(item["image_id"], str)
                and len(item["pose"]) == 16
                and len(item["unobstructed"]) == n_all
                and isinstance(item["included"], bool)
            )
        except (KeyError, TypeError):
            ok = False
        if not ok:
            raise DataError(
                f"{path}: record {k} must have image_id (str), pose (16 floats), included (bool)"
                f" and unobstructed ({n_all} bools)"
            )
    included = [bool(item["included"]) for item in data]
    unob = np.array([item["unobstructed"] for item in data], dtype=bool)
    asym = np.argwhere(unob != unob.T)
    if len(asym):
        i, j = asym[0]
        raise DataError(
            f"{path}: unobstructed is not symmetric: record {i} ({data[i]['image_id']}) -> {j}"
            f" ({data[j]['image_id']}) is {bool(unob[i, j])} but the reverse is {bool(unob[j, i])}"
        )
    inc = np.array(included)
    edge_all = unob & inc[:, None] & inc[None, :]
    np.fill_diagonal(edge_all, False)  # a self edge would not make a node; the files have none
    # Nodes = viewpoints with >= 1 edge (networkx only creates nodes while adding edges).
    node_rows = np.flatnonzero(edge_all.any(axis=1))
    viewpoints = tuple(data[r]["image_id"] for r in node_rows)
    if len(set(viewpoints)) != len(viewpoints):
        raise DataError(f"{path}: duplicate image_id")
    poses = [data[r]["pose"] for r in node_rows]
    positions = np.array([[p[3], p[7], p[11]] for p in poses], dtype=np.float64)
    adjacency = edge_all[np.ix_(node_rows, node_rows)]
    n = len(node_rows)
    # Edge weights as the original computes them: ((dx)**2 + (dy)**2 + (dz)**2) ** 0.5 in Python floats.
    weights = np.zeros((n, n), np.float64)
    for i, j in zip(*np.nonzero(np.triu(adjacency))):
        p, q = poses[i], poses[j]
        w = ((p[3] - q[3]) ** 2 + (p[7] - q[7]) ** 2 + (p[11] - q[11]) ** 2) ** 0.5
        weights[i, j] = weights[j, i] = w
    return scan_graph_from_arrays(scan, viewpoints, positions, adjacency, weights, source_file=path)


def scan_graph_from_arrays(scan, viewpoints, positions, adjacency, weights=None, source_file="") -> ScanGraph:
    """A :class:`ScanGraph` from node arrays (used for synthetic worlds, e.g. the hamt_tiny fixture).

    ``weights`` defaults to the Euclidean distances between ``positions`` on the edges.
    """
    viewpoints = tuple(str(v) for v in viewpoints)
    positions = np.asarray(positions, np.float64)
    adjacency = np.asarray(adjacency, bool)
    n = len(viewpoints)
    if positions.shape != (n, 3) or adjacency.shape != (n, n):
        raise DataError(f"scan {scan!r}: positions {positions.shape} / adjacency {adjacency.shape} do not fit {n} viewpoints")
    if len(set(viewpoints)) != n:
        raise DataError(f"scan {scan!r}: duplicate viewpoint ids")
    if weights is None:
        diff = positions[:, None, :] - positions[None, :, :]
        weights = np.where(adjacency, np.sqrt((diff**2).sum(-1)), 0.0)
    distances = _all_pairs_distances(weights, adjacency)
    return ScanGraph(
        scan=scan,
        viewpoints=viewpoints,
        index={v: k for k, v in enumerate(viewpoints)},
        positions=positions,
        adjacency=adjacency,
        distances=distances,
        weights=np.asarray(weights, np.float64),
        source_file=source_file,
    )


def list_scans(connectivity_dir) -> list[str]:
    """Scan ids of ``scans.txt`` when present, else of every ``*_connectivity.json``."""
    d = os.fspath(connectivity_dir)
    scans_txt = os.path.join(d, "scans.txt")
    if os.path.isfile(scans_txt):
        with open(scans_txt) as f:
            return [line.strip() for line in f if line.strip()]
    suffix = "_connectivity.json"
    return sorted(f[: -len(suffix)] for f in os.listdir(d) if f.endswith(suffix))


def load_graphs(connectivity_dir, scans=None) -> dict[str, ScanGraph]:
    """Load the graphs of ``scans`` (default: every scan in the folder)."""
    if scans is None:
        scans = list_scans(connectivity_dir)
    return {s: load_scan_graph(connectivity_dir, s) for s in dict.fromkeys(scans)}


# ----------------------------------------------------------------------------------------------
# Candidate geometry (EVAL_SPEC §5.3)


def view_heading(ix) -> np.ndarray:
    return (np.asarray(ix) % VIEWS_PER_LEVEL) * VIEW_STEP


def view_elevation(ix) -> np.ndarray:
    return (np.asarray(ix) // VIEWS_PER_LEVEL - 1) * VIEW_STEP


def angle_feature(heading, elevation, angle_feat_size: int = 4) -> np.ndarray:
    """[sin h, cos h, sin e, cos e] repeated angle_feat_size // 4 times (last axis)."""
    h = np.asarray(heading, np.float64)
    e = np.asarray(elevation, np.float64)
    f = np.stack([np.sin(h), np.cos(h), np.sin(e), np.cos(e)], axis=-1)
    return np.tile(f, (1,) * h.ndim + (angle_feat_size // 4,))


def view_angle_features(base_view: int, angle_feat_size: int = 4) -> np.ndarray:
    """(36, angle_feat_size) angle features of the 36 views relative to ``base_view``."""
    ix = np.arange(NUM_VIEWS)
    return angle_feature(
        view_heading(ix) - view_heading(base_view), view_elevation(ix) - view_elevation(base_view),
        angle_feat_size,
    )


def absolute_heading_elevation(src: np.ndarray, dst: np.ndarray) -> tuple[float, float]:
    """Heading atan2(dx, dy) and elevation atan2(dz, |dxy|) of the displacement src -> dst."""
    dx, dy, dz = (np.asarray(dst, np.float64) - np.asarray(src, np.float64)).tolist()
    return math.atan2(dx, dy), math.atan2(dz, math.sqrt(dx * dx + dy * dy))


def relative_heading(target_heading: float, camera_heading) -> np.ndarray:
    """Signed angle from the camera heading to the target heading, in (-pi, pi] (atan2(cross, dot))."""
    d = target_heading - np.asarray(camera_heading, np.float64)
    return np.arctan2(np.sin(d), np.cos(d))


@dataclass(frozen=True)
class Candidate:
    viewpoint: str
    point_id: int  # closest of the 36 discretized views
    heading: float  # absolute heading of the candidate (view heading + rel_heading)
    elevation: float  # absolute elevation (view elevation + rel_elevation)
    distance: float  # Euclidean distance to the neighbour (metres)
    angular_distance: float  # sqrt(rel_h^2 + rel_e^2) from the point_id view

    def relative(self, base_view: int) -> tuple[float, float]:
        """(heading, elevation) relative to ``base_view``, as DUET's candidate 'heading' / 'elevation'."""
        return self.heading - float(view_heading(base_view)), self.elevation - float(view_elevation(base_view))

    def angle_feature(self, base_view: int, angle_feat_size: int = 4) -> np.ndarray:
        """DUET's candidate angle feature (elevation relative to the base view)."""
        return angle_feature(*self.relative(base_view), angle_feat_size)


def neighbour_candidate(graph: ScanGraph, vp: str, nb: str) -> Candidate:
    """Candidate geometry of neighbour ``nb`` seen from ``vp``: DUET's sweep over the 36 views keeps
    the view with the smallest sqrt(rel_h^2 + rel_e^2), strict ``<`` so the earliest index wins."""
    src, dst = graph.positions[graph.row(vp)], graph.positions[graph.row(nb)]
    h_abs, e_abs = absolute_heading_elevation(src, dst)
    best = None
    for ix in range(NUM_VIEWS):
        cam_h, cam_e = float(view_heading(ix)), float(view_elevation(ix))
        rel_h = math.atan2(math.sin(h_abs - cam_h), math.cos(h_abs - cam_h))
        rel_e = e_abs - cam_e
        ang = math.sqrt(rel_h * rel_h + rel_e * rel_e)
        if best is None or ang < best[1]:
            best = (ix, ang, cam_h + rel_h, cam_e + rel_e)
    ix, ang, h, e = best
    return Candidate(nb, ix, h, e, float(np.linalg.norm(dst - src)), ang)


def candidates(graph: ScanGraph, vp: str) -> list[Candidate]:
    """Candidates of ``vp``: one per graph neighbour, in graph-neighbour (file) order."""
    return [neighbour_candidate(graph, vp, nb) for nb in graph.neighbours(vp)]


CANDIDATE_ORDERS = ("mattersim", "viewpoint_id", "graph")


@dataclass(frozen=True, eq=False)
class CandidateTable:
    """Candidates of every node of one scan, as lists of per-node arrays (host side, float64).

    ``rows[i]`` are the graph rows of node i's candidates in candidate order; ``point_ids[i]`` their
    pointId (closest of the 36 views); ``headings``/``elevations`` the absolute candidate direction
    (view angle + relative angle, as DUET's ``normalized_heading``); ``distances`` Euclidean metres.
    """

    rows: list
    point_ids: list
    headings: list
    elevations: list
    distances: list


def candidate_table(graph: ScanGraph, order: str = "mattersim") -> CandidateTable:
    """Candidates of every node, vectorised over the edges of the scan.

    order:
      * ``"mattersim"``: the order DUET/HAMT ``make_candidate`` builds: the 36 views are swept in index
        order, each view lists its navigable neighbours (horizontal angle within half the HFOV) sorted by
        sqrt(rel_h^2 + rel_e^2) as MatterSim's ``ViewpointPtrComp``, and a candidate is placed where it
        first appears.
      * ``"viewpoint_id"``: sorted by viewpoint id (what the duet_tiny fixture's synthetic env did).
      * ``"graph"``: graph-neighbour (connectivity-file) order.
    """
    if order not in CANDIDATE_ORDERS:
        raise ValueError(f"candidate order {order!r} is not one of {CANDIDATE_ORDERS}")
    src, dst = np.nonzero(graph.adjacency)  # row-major: grouped by source, file order inside
    d = graph.positions[dst] - graph.positions[src]
    horiz = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2)
    h_abs = np.arctan2(d[:, 0], d[:, 1])
    e_abs = np.arctan2(d[:, 2], horiz)
    ix = np.arange(NUM_VIEWS)
    cam_h, cam_e = view_heading(ix)[None, :], view_elevation(ix)[None, :]
    delta = h_abs[:, None] - cam_h
    rel_h = np.arctan2(np.sin(delta), np.cos(delta))
    rel_e = e_abs[:, None] - cam_e
    ang = np.sqrt(rel_h**2 + rel_e**2)  # (E, 36)
    pid = np.argmin(ang, axis=1)  # first minimum = strict '<' sweep, earliest view on ties
    e_idx = np.arange(len(src))
    heads = cam_h[0, pid] + rel_h[e_idx, pid]
    elevs = cam_e[0, pid] + rel_e[e_idx, pid]
    dist = np.sqrt((d**2).sum(-1))
    if order == "mattersim":
        navigable = np.cos(delta) >= math.cos(HALF_HFOV)
        # Every neighbour is navigable from some view (the nearest heading is <= 15 deg away).
        first = np.argmax(navigable, axis=1)
        key_in_view = ang[e_idx, first]
    n = len(graph.viewpoints)
    starts = np.searchsorted(src, np.arange(n + 1))
    out = CandidateTable([], [], [], [], [])
    for i in range(n):
        sl = np.arange(starts[i], starts[i + 1])
        if order == "mattersim":
            sl = sl[np.lexsort((key_in_view[sl], first[sl]))]
        elif order == "viewpoint_id":
            sl = sl[np.argsort([graph.viewpoints[j] for j in dst[sl]], kind="stable")]
        out.rows.append(dst[sl])
        out.point_ids.append(pid[sl])
        out.headings.append(heads[sl])
        out.elevations.append(elevs[sl])
        out.distances.append(dist[sl])
    return out
