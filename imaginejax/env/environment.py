"""The MatterSim-free navigation environment: padded world arrays + pure ``reset``/``observe``/``step``.

The world (graphs of several scans, candidate tables) is a pytree of padded arrays
(:class:`WorldArrays`); the agents' state is a batched pytree (:class:`EnvState`). Every function on
them is jittable and usable inside ``lax.scan``. Host-side bookkeeping (viewpoint names, scan index,
feature table rows) lives in :class:`World`.

Conventions (EVAL_SPEC §5.3, MatterSim ``setHeadingElevation`` with discretized views):
* the agent's camera is always at one of the 36 discretized views (``view_index``); a start heading is
  snapped to the nearest 30 deg step (``lround``), the elevation to -30/0/+30 deg, so the agent's
  heading at t = 0 is the snapped one (``start_angles``);
* moving to a candidate turns the camera to the candidate's ``pointId`` first, so the next base view is
  that pointId (DUET ``make_equiv_action`` / HAMT ``make_equiv_action``);
* angle features are [sin h, cos h, sin e, cos e] relative to the base view; HAMT keeps the elevation
  absolute (``minus_elevation`` False).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from imaginejax.env import graphs as G
from imaginejax.errors import ConfigError, DataError

NUM_VIEWS = G.NUM_VIEWS


class WorldArrays(NamedTuple):
    """Padded per-scan arrays. S scans, N = max nodes per scan, C = max candidates per node."""

    positions: jax.Array  # (S, N, 3) float32
    node_mask: jax.Array  # (S, N) bool
    adjacency: jax.Array  # (S, N, N) bool
    distances: jax.Array  # (S, N, N) float32 shortest path lengths (inf off the graph / padding)
    cand_nodes: jax.Array  # (S, N, C) int32 candidate rows, -1 padding
    cand_point_ids: jax.Array  # (S, N, C) int32 closest of 36 views, -1 padding
    cand_headings: jax.Array  # (S, N, C) float32 absolute candidate heading
    cand_elevations: jax.Array  # (S, N, C) float32 absolute candidate elevation
    cand_distances: jax.Array  # (S, N, C) float32 Euclidean distance to the candidate
    num_cands: jax.Array  # (S, N) int32
    feat_rows: jax.Array  # (S, N) int32 row of the node in the view-feature table, -1 padding
    # (S, N, P) int32 DUET panorama slots: the view shown in each (candidate views in candidate order,
    # then the other views in index order), -1 padding. P = the longest panorama of the world
    # (36 + max #candidates sharing a view, 41 on all 90 R2R scans), not C + 35: the panorama and
    # fine-scale encoders run on P tokens every step, as the original's batch-max padding.
    pano_view_ids: jax.Array


class EnvState(NamedTuple):
    """Batched agent state (B episodes)."""

    scan: jax.Array  # (B,) int32 index into World.scans
    node: jax.Array  # (B,) int32 row in that scan's graph
    view_index: jax.Array  # (B,) int32 current discretized view (the base view)
    ended: jax.Array  # (B,) bool
    steps: jax.Array  # (B,) int32 moves made
    invalid: jax.Array  # (B,) bool a requested move was not a graph edge / no such candidate (cannot raise under jit)


@dataclass(frozen=True, eq=False)
class World:
    """Host-side view of the world: names, indices and the device arrays."""

    scans: tuple[str, ...]
    scan_index: dict[str, int]
    graphs: dict[str, G.ScanGraph]
    arrays: WorldArrays
    feature_keys: tuple[str, ...]  # "<scan>_<vp>" of every feature-table row, in row order
    candidate_order: str

    def encode(self, scan: str, vp: str) -> tuple[int, int]:
        """(scan index, node row) of a viewpoint; DataError when the scan or viewpoint is unknown."""
        if scan not in self.scan_index:
            raise DataError(f"unknown scan {scan!r}: not among the world's {len(self.scans)} scans")
        return self.scan_index[scan], self.graphs[scan].row(vp)

    def viewpoint(self, scan_idx: int, node: int) -> str:
        return self.graphs[self.scans[int(scan_idx)]].viewpoints[int(node)]

    def candidates(self, scan: str, vp: str) -> list[str]:
        s, n = self.encode(scan, vp)
        k = int(self.arrays.num_cands[s, n])
        return [self.viewpoint(s, r) for r in np.asarray(self.arrays.cand_nodes[s, n, :k])]

    @property
    def max_candidates(self) -> int:
        return int(self.arrays.cand_nodes.shape[-1])


def _pad_stack(per_scan, shape, fill, dtype):
    out = np.full(shape, fill, dtype)
    for s, a in enumerate(per_scan):
        out[(s,) + tuple(slice(0, k) for k in a.shape)] = a
    return out


def build_world(graphs: dict[str, G.ScanGraph], candidate_order: str = "mattersim", candidate_tables=None,
                as_jax: bool = True) -> World:
    """Padded world arrays for ``graphs`` (scan order = dict order).

    ``candidate_tables`` optionally gives a :class:`graphs.CandidateTable` per scan (a synthetic world with
    explicit candidates, e.g. hamt_tiny); otherwise candidates are computed from the geometry.
    """
    scans = tuple(graphs)
    if not scans:
        raise DataError("build_world: no scans given")
    tables = []
    for s in scans:
        if candidate_tables is not None and s in candidate_tables:
            tables.append(candidate_tables[s])
        else:
            tables.append(G.candidate_table(graphs[s], candidate_order))
    S = len(scans)
    N = max(len(graphs[s]) for s in scans)
    C = max(1, max(len(r) for t in tables for r in t.rows))
    positions = _pad_stack([graphs[s].positions for s in scans], (S, N, 3), 0.0, np.float32)
    node_mask = _pad_stack([np.ones(len(graphs[s]), bool) for s in scans], (S, N), False, bool)
    adjacency = _pad_stack([graphs[s].adjacency for s in scans], (S, N, N), False, bool)
    distances = _pad_stack([graphs[s].distances for s in scans], (S, N, N), np.inf, np.float32)
    cand = {k: np.full((S, N, C), f, dt) for k, f, dt in [
        ("rows", -1, np.int32), ("point_ids", -1, np.int32), ("headings", 0.0, np.float32),
        ("elevations", 0.0, np.float32), ("distances", 0.0, np.float32)]}
    num_cands = np.zeros((S, N), np.int32)
    feat_rows = np.full((S, N), -1, np.int32)
    keys = []
    for si, (s, t) in enumerate(zip(scans, tables)):
        g = graphs[s]
        for i in range(len(g)):
            k = len(t.rows[i])
            num_cands[si, i] = k
            for name in cand:
                cand[name][si, i, :k] = getattr(t, name)[i]
            feat_rows[si, i] = len(keys)
            keys.append(f"{s}_{g.viewpoints[i]}")
    arrays = WorldArrays(positions, node_mask, adjacency, distances, cand["rows"], cand["point_ids"],
                         cand["headings"], cand["elevations"], cand["distances"], num_cands, feat_rows,
                         pano_view_table(cand["point_ids"], num_cands))
    if as_jax:
        arrays = jax.tree.map(jnp.asarray, arrays)
    return World(scans, {s: i for i, s in enumerate(scans)}, dict(graphs), arrays, tuple(keys), candidate_order)


def pano_view_table(point_ids: np.ndarray, num_cands: np.ndarray) -> np.ndarray:
    """(S, N, P) view index of every DUET panorama slot per viewpoint (host, numpy): the candidates'
    views in candidate order (a view shared by two candidates appears twice), then every view no
    candidate uses, in index order; -1 padding. P = max over the world of the panorama length
    ``count + 36 - #distinct candidate views``. Static per viewpoint, so computed once here."""
    S, N, C = point_ids.shape
    valid = np.arange(C)[None, None, :] < num_cands[..., None]
    if np.any(valid & ((point_ids < 0) | (point_ids >= NUM_VIEWS))):
        s, n, c = map(int, np.argwhere(valid & ((point_ids < 0) | (point_ids >= NUM_VIEWS)))[0])
        raise DataError(f"build_world: scan {s} node {n} candidate {c} has view index {point_ids[s, n, c]} "
                        f"outside 0..{NUM_VIEWS - 1}")
    used = np.zeros((S, N, NUM_VIEWS + 1), bool)
    np.put_along_axis(used, np.where(valid, point_ids, NUM_VIEWS), True, axis=-1)
    used = used[..., :NUM_VIEWS]
    ix = np.arange(NUM_VIEWS)
    order = np.argsort(np.where(used, NUM_VIEWS + ix, ix), axis=-1, kind="stable")   # free views first
    n_free = NUM_VIEWS - used.sum(-1)
    lens = num_cands + n_free
    P = int(max(lens.max(initial=0), C, 1))
    slot = np.arange(P)[None, None, :]
    k = slot - num_cands[..., None]
    cand_view = np.take_along_axis(point_ids, np.clip(slot, 0, C - 1), -1)
    free_view = np.take_along_axis(order, np.clip(k, 0, NUM_VIEWS - 1), -1)
    table = np.where(slot < num_cands[..., None], cand_view,
                     np.where((k >= 0) & (k < n_free[..., None]), free_view, -1))
    return table.astype(np.int32)


# ----------------------------------------------------------------------------------------------
# State transitions


def snap_view_index(heading, elevation=0.0):
    """MatterSim discretized ``setHeadingElevation``: nearest 30 deg heading step (lround, half away
    from zero, after wrapping to [0, 2pi)), elevation level -30 / 0 / +30 deg by +-15 deg thresholds."""
    heading = jnp.asarray(heading, jnp.float32)
    elevation = jnp.asarray(elevation, jnp.float32)
    h = jnp.mod(heading, 2 * math.pi)
    step = jnp.floor(h / G.VIEW_STEP + 0.5).astype(jnp.int32) % G.VIEWS_PER_LEVEL
    level = jnp.where(elevation < -G.VIEW_STEP / 2, 0, jnp.where(elevation > G.VIEW_STEP / 2, 2, 1))
    return step + G.VIEWS_PER_LEVEL * level


def reset(world: WorldArrays, scan, node, heading, elevation=0.0) -> EnvState:
    """Start B episodes at ``node`` of ``scan`` facing ``heading`` (rad)."""
    scan = jnp.asarray(scan, jnp.int32)
    node = jnp.asarray(node, jnp.int32)
    b = scan.shape
    elevation = jnp.broadcast_to(jnp.asarray(elevation, jnp.float32), b)
    invalid = ~world.node_mask[scan, jnp.clip(node, 0, world.node_mask.shape[1] - 1)] | (node < 0)
    return EnvState(scan, node, snap_view_index(heading, elevation), jnp.zeros(b, bool),
                    jnp.zeros(b, jnp.int32), invalid)


START_HEADINGS = ("snapped", "unsnapped")


def start_angles(state: EnvState, heading, start_heading: str = "snapped"):
    """The agent's (heading, elevation) at t = 0 from a ``reset`` state. The simulator snaps the
    episode's start heading to the 30 deg grid (elevation 0), so ``'snapped'`` gives the camera's
    angles, heading in [0, 2pi); ``'unsnapped'`` keeps the continuous ``heading`` (elevation 0), as the
    mock simulator of a fixture recorded with ``"start_heading": "unsnapped"`` did."""
    if start_heading == "snapped":
        return camera_angles(state)
    if start_heading == "unsnapped":
        h = jnp.broadcast_to(jnp.asarray(heading, jnp.float32), state.view_index.shape)
        return h, jnp.zeros_like(h)
    raise ConfigError(f"start_heading must be one of {' | '.join(START_HEADINGS)}, got {start_heading!r}")


def step(world: WorldArrays, state: EnvState, action) -> EnvState:
    """Take ``action`` (B,): a candidate slot (0..num_cands-1) or -1 = STOP. Ended episodes do not move;
    a slot beyond the candidates sets ``invalid`` and leaves the agent in place."""
    action = jnp.asarray(action, jnp.int32)
    ncand = world.num_cands[state.scan, state.node]
    stop = action < 0
    valid = (action < ncand) | stop
    a = jnp.clip(action, 0, world.cand_nodes.shape[-1] - 1)
    move = ~state.ended & ~stop & valid
    nxt = world.cand_nodes[state.scan, state.node, a]
    view = world.cand_point_ids[state.scan, state.node, a]
    return EnvState(
        scan=state.scan,
        node=jnp.where(move, nxt, state.node),
        view_index=jnp.where(move, view, state.view_index),
        ended=state.ended | stop,
        steps=state.steps + move.astype(jnp.int32),
        invalid=state.invalid | (~state.ended & ~valid),
    )


def move_to(world: WorldArrays, state: EnvState, target, via) -> EnvState:
    """DUET's jump: the agent arrives at ``target`` coming from ``via`` (the previous viewpoint of the map's
    shortest path; ``via == state.node`` for a one-edge move); the camera faces the pointId of ``target``
    seen from ``via``. ``target < 0`` means STOP. (via, target) must be a graph edge, else ``invalid``."""
    target = jnp.asarray(target, jnp.int32)
    via = jnp.asarray(via, jnp.int32)
    stop = target < 0
    hits = world.cand_nodes[state.scan, jnp.clip(via, 0)] == target[:, None]  # (B, C)
    found = hits.any(-1) & (via >= 0)
    slot = jnp.argmax(hits, -1)
    view = world.cand_point_ids[state.scan, jnp.clip(via, 0), slot]
    move = ~state.ended & ~stop & found
    return EnvState(
        scan=state.scan,
        node=jnp.where(move, target, state.node),
        view_index=jnp.where(move, view, state.view_index),
        ended=state.ended | stop,
        steps=state.steps + move.astype(jnp.int32),
        invalid=state.invalid | (~state.ended & ~stop & ~found),
    )


def camera_angles(state: EnvState):
    """(heading, elevation) in radians of the current discretized view (the base view)."""
    v = state.view_index
    return ((v % G.VIEWS_PER_LEVEL).astype(jnp.float32) * G.VIEW_STEP,
            (v // G.VIEWS_PER_LEVEL - 1).astype(jnp.float32) * G.VIEW_STEP)


def encode_episodes(world: World, episodes, max_path_len: int | None = None):
    """Host-side: (scan idx (B,), start rows (B,), headings (B,), gt path rows (B, T) padded with -1).

    Unknown scans / viewpoints raise DataError naming the episode's file and instr_id.
    """
    scans, starts, heads, paths = [], [], [], []
    for e in episodes:
        try:
            rows = [world.encode(e.scan, vp) for vp in e.path]
        except DataError as err:
            raise DataError(f"{getattr(e, 'source', '')}: record {e.instr_id}: {err}") from None
        scans.append(rows[0][0])
        starts.append(rows[0][1])
        heads.append(e.heading)
        paths.append([r for _, r in rows])
    T = max(len(p) for p in paths) if max_path_len is None else max_path_len
    gt = np.full((len(paths), T), -1, np.int32)
    for b, p in enumerate(paths):
        if len(p) > T:
            raise DataError(f"{episodes[b].source}: record {episodes[b].instr_id}: path of {len(p)} viewpoints "
                            f"exceeds max_path_len={T}")
        gt[b, : len(p)] = p
    return (np.asarray(scans, np.int32), np.asarray(starts, np.int32), np.asarray(heads, np.float32), gt)


# ----------------------------------------------------------------------------------------------
# Observations


def _angle(h, e, angle_feat_size):
    f = jnp.stack([jnp.sin(h), jnp.cos(h), jnp.sin(e), jnp.cos(e)], -1)
    return jnp.tile(f, (1,) * h.ndim + (angle_feat_size // 4,))


def _view_angle_tables(angle_feat_size):
    """(36 base, 36 views, A) in float64 -> float32: relative elevation (DUET) and absolute (HAMT)."""
    ix = np.arange(NUM_VIEWS)
    dh = G.view_heading(ix)[None, :] - G.view_heading(ix)[:, None]
    e = np.broadcast_to(G.view_elevation(ix)[None, :], (NUM_VIEWS, NUM_VIEWS))
    de = e - G.view_elevation(ix)[:, None]
    rel = G.angle_feature(dh, de, angle_feat_size).astype(np.float32)
    absolute = G.angle_feature(dh, e, angle_feat_size).astype(np.float32)
    return rel, absolute


class Candidates(NamedTuple):
    nodes: jax.Array  # (B, C) int32, -1 padding
    point_ids: jax.Array  # (B, C) int32
    mask: jax.Array  # (B, C) bool
    count: jax.Array  # (B,) int32
    headings: jax.Array  # (B, C) absolute
    elevations: jax.Array  # (B, C) absolute


def current_candidates(world: WorldArrays, state: EnvState) -> Candidates:
    s, n = state.scan, state.node
    nodes = world.cand_nodes[s, n]
    return Candidates(nodes, world.cand_point_ids[s, n], nodes >= 0, world.num_cands[s, n],
                      world.cand_headings[s, n], world.cand_elevations[s, n])


def panorama_features(view_feats, world: WorldArrays, state: EnvState):
    """(B, 36, D) view features of the current viewpoints, from the device-resident table."""
    return view_feats[world.feat_rows[state.scan, state.node]]


class DuetObservation(NamedTuple):
    view_img_fts: jax.Array  # (B, V, D) candidate views (candidate order) then other views (index order)
    loc_fts: jax.Array  # (B, V, A+3) [angle relative to the base view, 1, 1, 1]; zeros on padding
    nav_types: jax.Array  # (B, V) int32: 1 candidate, 0 other view / padding
    view_lens: jax.Array  # (B,) int32
    view_ids: jax.Array  # (B, V) int32 view index shown in each slot, -1 padding
    candidates: Candidates


def observe_duet(world: WorldArrays, view_feats, state: EnvState, angle_feat_size: int = 4) -> DuetObservation:
    """DUET's ``_panorama_feature_variable`` input (``ob_type`` pano): V = P slots of
    ``world.pano_view_ids`` (the world's longest panorama)."""
    cands = current_candidates(world, state)
    C = cands.nodes.shape[-1]
    view_ids = world.pano_view_ids[state.scan, state.node]
    slot = jnp.arange(view_ids.shape[-1])[None, :]
    is_cand = slot < cands.count[:, None]
    valid = view_ids >= 0
    pano = panorama_features(view_feats, world, state)
    img = jnp.take_along_axis(pano, jnp.clip(view_ids, 0)[..., None], 1) * valid[..., None]
    base = state.view_index
    base_h = (base % G.VIEWS_PER_LEVEL).astype(jnp.float32) * G.VIEW_STEP
    base_e = (base // G.VIEWS_PER_LEVEL - 1).astype(jnp.float32) * G.VIEW_STEP
    ch = jnp.take_along_axis(cands.headings, jnp.clip(slot, 0, C - 1), -1)
    ce = jnp.take_along_axis(cands.elevations, jnp.clip(slot, 0, C - 1), -1)
    cand_ang = _angle(ch - base_h[:, None], ce - base_e[:, None], angle_feat_size)
    rel_table, _ = _view_angle_tables(angle_feat_size)
    view_ang = jnp.asarray(rel_table)[base[:, None], jnp.clip(view_ids, 0)]
    ang = jnp.where(is_cand[..., None], cand_ang, view_ang)
    loc = jnp.concatenate([ang, jnp.ones(ang.shape[:-1] + (3,), ang.dtype)], -1) * valid[..., None]
    return DuetObservation(img, loc, is_cand.astype(jnp.int32), valid.sum(-1).astype(jnp.int32), view_ids, cands)


class HamtObservation(NamedTuple):
    ob_img_feats: jax.Array  # (B, O, D) candidates, STOP (zeros), other views, padding
    ob_ang_feats: jax.Array  # (B, O, A)
    ob_nav_types: jax.Array  # (B, O) int32: 1 candidate, 2 STOP, 0 other / padding
    ob_masks: jax.Array  # (B, O) bool
    ob_lens: jax.Array  # (B,) int32 = ncand + 1 + 36 - #distinct pointIds
    view_ids: jax.Array  # (B, O) int32 view shown per slot, -1 for STOP / padding
    cand_ang_feats: jax.Array  # (B, C, A) angle feature of each candidate (the history's action angle)
    pano_img_feats: jax.Array  # (B, 36, D) the panorama (history input)
    pano_ang_feats: jax.Array  # (B, 36, A) its angle features (relative heading, absolute elevation)
    hist_img_feats: jax.Array  # (B, D) feature of the view the agent faces
    candidates: Candidates


def observe_hamt(world: WorldArrays, view_feats, state: EnvState, angle_feat_size: int = 4) -> HamtObservation:
    """HAMT's ``_cand_pano_feature_variable`` input (``ob_type`` pano). O = C + 36 slots."""
    cands = current_candidates(world, state)
    C = cands.nodes.shape[-1]
    O = C + NUM_VIEWS
    # world.pano_view_ids holds DUET's panorama (the candidates' views, then the free views in index
    # order); HAMT's has the STOP slot between the two, so its slot j > ncand shows the table's j - 1.
    table = world.pano_view_ids[state.scan, state.node]
    P = table.shape[-1]
    n_free = (table >= 0).sum(-1) - cands.count
    ncand = cands.count[:, None]
    slot = jnp.arange(O)[None, :]
    is_cand = slot < ncand
    is_stop = slot == ncand
    k = slot - ncand - 1
    is_view = (k >= 0) & (k < n_free[:, None])
    pid = jnp.take_along_axis(table, jnp.clip(slot, 0, P - 1), -1)
    other = jnp.take_along_axis(table, jnp.clip(slot - 1, 0, P - 1), -1)
    view_ids = jnp.where(is_cand, pid, jnp.where(is_view, other, -1))
    has_feat = is_cand | is_view
    pano = panorama_features(view_feats, world, state)
    img = jnp.take_along_axis(pano, jnp.clip(view_ids, 0)[..., None], 1) * has_feat[..., None]
    base = state.view_index
    base_h = (base % G.VIEWS_PER_LEVEL).astype(jnp.float32) * G.VIEW_STEP
    cand_ang = _angle(cands.headings - base_h[:, None], cands.elevations, angle_feat_size)  # (B, C, A)
    _, abs_table = _view_angle_tables(angle_feat_size)
    abs_table = jnp.asarray(abs_table)
    view_ang = abs_table[base[:, None], jnp.clip(view_ids, 0)]
    slot_cand_ang = jnp.take_along_axis(cand_ang, jnp.clip(slot, 0, C - 1)[..., None], 1)
    ang = jnp.where(is_cand[..., None], slot_cand_ang, view_ang) * has_feat[..., None]
    nav = jnp.where(is_cand, 1, jnp.where(is_stop, 2, 0)).astype(jnp.int32)
    lens = (cands.count + 1 + n_free).astype(jnp.int32)
    masks = slot < lens[:, None]
    pano_ang = abs_table[base]
    hist = jnp.take_along_axis(pano, base[:, None, None], 1)[:, 0]
    cand_ang = cand_ang * cands.mask[..., None]
    return HamtObservation(img, ang, nav, masks, lens, view_ids, cand_ang, pano, pano_ang, hist, cands)


def observe(world: WorldArrays, view_feats, state: EnvState, model: str = "duet", angle_feat_size: int = 4):
    """The observation of ``model`` ("duet" or "hamt"); ``model`` is static under jit."""
    if model == "duet":
        return observe_duet(world, view_feats, state, angle_feat_size)
    if model == "hamt":
        return observe_hamt(world, view_feats, state, angle_feat_size)
    raise ValueError(f"observe: unknown model {model!r} (expected 'duet' or 'hamt')")


# ----------------------------------------------------------------------------------------------
# Host-side checks (cannot raise under jit)


def check_state(world: World, state: EnvState, what: str = "environment") -> None:
    """Raise DataError naming the episodes whose requested move was not possible."""
    bad = np.flatnonzero(np.asarray(state.invalid))
    if len(bad):
        raise DataError(f"{what}: episodes {bad.tolist()} requested a move that is not a graph edge / candidate")


def check_path(world: World, scan: str, path, record: str = "") -> None:
    """Every consecutive pair of distinct viewpoints in ``path`` must be a graph edge."""
    g = world.graphs.get(scan)
    if g is None:
        raise DataError(f"{record}: unknown scan {scan!r}")
    for a, b in zip(path[:-1], path[1:]):
        if a != b and not g.is_edge(a, b):
            raise DataError(f"{record}: move {a} -> {b} in scan {scan} is not an edge of the navigation graph")
