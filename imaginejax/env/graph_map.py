"""DUET's topological map (``GraphMap`` / ``FloydGraph`` of ``map_nav_src/models/graph_utils.py``) as
pure JAX functions over a fixed-shape array pytree, usable inside ``jit``, ``vmap`` and ``lax.scan``.

Layout of the device map (one episode; the public functions take a leading batch axis):

* Nodes live in **slots** ``0 .. n_max-1`` in the order the original inserts them into
  ``node_positions`` (first seen: the current viewpoint, then its candidates in candidate order), so
  slot 0 is always the start viewpoint. A node is named by an integer id (its row in the scan's
  navigation graph, see :func:`build_episode_tables`); -1 means empty.
* ``dist``/``pivot`` hold ``FloydGraph._dis``/``_point`` over slots: unknown pairs are 95959595,
  ``pivot = -1`` stands for ``""`` (direct edge / never relaxed), otherwise the slot of the pivot.
* The navigation inputs order nodes as ``[stop] + visited + unvisited``, each part in slot order:
  exactly the ``gmap_vpids`` the original builds from the dict insertion order.

The rollout calls, per step ``t`` (as ``GMapNavAgent.rollout``): :func:`update_graph` (after reset
and after every move, with the new observation), :func:`update_node_embeds` (after the panorama
encoder), :func:`navigation_inputs` (the ``'navigation'`` batch), :func:`record_stop_scores`
(softmax of the decision logits at [stop]), then :func:`act`: the path segment to the chosen node
(``graph.path``, teleporting through the explored graph), the node the target is entered from (the
env turns the agent to that node's candidate view of the target) and, for items that stop, the
jump to the visited node with the best stop probability (:func:`best_stop_node` + :func:`path_to`).
``hops`` caches ``len(FloydGraph.path(x, y))`` for all pairs; it is recomputed from ``pivot`` by
``update_graph``, the only function that changes the graph.

Note: the [stop] row of ``gmap_pos_fts`` is ``[0, 1, 0, 1, 0, 0, 0]`` (the original appends angles
[0, 0] and takes their sin/cos), as recorded in the duet_tiny fixture; pad rows are zeros.

Host glue (numpy): :func:`build_episode_tables`, :func:`encode_viewpoints`,
:func:`decode_viewpoints`, :func:`gmap_vpids`, :func:`check_capacity`, :func:`trajectory_segments`.

Overflow: when an episode sees more than ``n_max`` distinct viewpoints the extra nodes are dropped
and ``overflow`` is set; :func:`check_capacity` turns that into a ConfigError on the host (a
compiled program cannot raise).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from imaginejax.errors import ConfigError, DataError

# FloydGraph's default distance for a pair with no known path.
UNKNOWN_DIST = 95959595.0
# calculate_vp_rel_pos_fts clamps the horizontal / 3-D distances at 1e-8 (current node: 0/1e-8).
_MIN_DIST = 1e-8
GMAP_POS_DIM = 7
VP_POS_DIM = 14


class GraphMapState(NamedTuple):
    """The topological map of one episode (or a batch: every field gets a leading batch axis)."""

    node_ids: jax.Array  # (N,) int32 viewpoint id per slot, -1 empty
    num_nodes: jax.Array  # () int32 number of used slots
    positions: jax.Array  # (N, 3) float32 node positions (ob['position'] / cand['position'])
    visited: jax.Array  # (N,) bool  FloydGraph._visited
    step_ids: jax.Array  # (N,) int32 node_step_ids (1-based step of the last visit, 0 never)
    embed_sum: jax.Array  # (N, H) float32 node_embeds[vp][0]
    embed_count: jax.Array  # (N,) float32 node_embeds[vp][1]
    dist: jax.Array  # (N, N) float32 FloydGraph._dis (UNKNOWN_DIST default)
    pivot: jax.Array  # (N, N) int32 FloydGraph._point (-1 == "")
    hops: jax.Array  # (N, N) int32 len(FloydGraph.path(x, y)), refreshed by update_graph
    stop_scores: jax.Array  # (N,) float32 node_stop_scores[vp]['stop'] (-inf: never current)
    stop_order: jax.Array  # (N,) int32 step at which the node got its first stop score (-1 none)
    stop_og: jax.Array  # (N,) int32 REVERIE node_stop_scores[vp]['og'] (-1: None)
    cur: jax.Array  # () int32 slot of the current viewpoint (last update_graph)
    cand_slots: jax.Array  # (C,) int32 slot of candidate j of the last update_graph, -1 none
    overflow: jax.Array  # () bool more than N distinct viewpoints were seen


# ------------------------------------------------------------------------------------------- init


def _init_one(n_max: int, hidden: int, max_cands: int) -> GraphMapState:
    return GraphMapState(
        node_ids=jnp.full((n_max,), -1, jnp.int32),
        num_nodes=jnp.zeros((), jnp.int32),
        positions=jnp.zeros((n_max, 3), jnp.float32),
        visited=jnp.zeros((n_max,), bool),
        step_ids=jnp.zeros((n_max,), jnp.int32),
        embed_sum=jnp.zeros((n_max, hidden), jnp.float32),
        embed_count=jnp.zeros((n_max,), jnp.float32),
        dist=jnp.full((n_max, n_max), UNKNOWN_DIST, jnp.float32),
        pivot=jnp.full((n_max, n_max), -1, jnp.int32),
        hops=jnp.where(jnp.eye(n_max, dtype=bool), 0, 1).astype(jnp.int32),
        stop_scores=jnp.full((n_max,), -jnp.inf, jnp.float32),
        stop_order=jnp.full((n_max,), -1, jnp.int32),
        stop_og=jnp.full((n_max,), -1, jnp.int32),
        cur=jnp.zeros((), jnp.int32),
        cand_slots=jnp.full((max_cands,), -1, jnp.int32),
        overflow=jnp.zeros((), bool),
    )


def init_graph_map(batch_size: int, n_max: int, hidden: int, max_cands: int) -> GraphMapState:
    """An empty batched map. ``n_max``: node slots per episode; ``max_cands``: candidate width."""
    for name, v in (("batch_size", batch_size), ("n_max", n_max), ("hidden", hidden), ("max_cands", max_cands)):
        if int(v) < 1:
            raise ConfigError(f"init_graph_map: {name} must be >= 1, got {v}")
    one = _init_one(int(n_max), int(hidden), int(max_cands))
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch_size,) + x.shape), one)


def _select(active, new: GraphMapState, old: GraphMapState) -> GraphMapState:
    return jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), new, old)


# ------------------------------------------------------------------------------- update_graph


def _update_graph_one(state, positions_table, cur_id, cand_ids, active):
    n_max = state.node_ids.shape[0]
    slots = jnp.arange(n_max)
    used = slots < state.num_nodes

    # node_positions[ob['viewpoint']] = position (inserted when new)
    cur_match = (state.node_ids == cur_id) & used
    cur_new = ~cur_match.any()
    cur_slot = jnp.where(cur_new, state.num_nodes, jnp.argmax(cur_match)).astype(jnp.int32)
    n1 = state.num_nodes + cur_new.astype(jnp.int32)

    # then every candidate, in candidate order (graph neighbours are distinct)
    valid = cand_ids >= 0
    match = (state.node_ids[None, :] == cand_ids[:, None]) & used[None, :] & valid[:, None]
    found = match.any(-1)
    is_new = valid & ~found
    rank = jnp.cumsum(is_new.astype(jnp.int32)) - 1
    cand_slot = jnp.where(found, jnp.argmax(match, -1), jnp.where(is_new, n1 + rank, -1)).astype(jnp.int32)
    n2 = n1 + is_new.sum().astype(jnp.int32)
    overflow = state.overflow | (n2 > n_max)
    # slots >= n_max (overflow) are dropped by the scatters below and reported as -1
    cand_slot = jnp.where(cand_slot < n_max, cand_slot, -1)
    cur_ok = cur_slot < n_max

    cur_pos = positions_table[jnp.maximum(cur_id, 0)]
    cand_pos = positions_table[jnp.maximum(cand_ids, 0)]
    drop_cur = jnp.where(cur_ok & cur_new, cur_slot, n_max)
    drop_cand = jnp.where(is_new & (cand_slot >= 0), cand_slot, n_max)
    node_ids = state.node_ids.at[drop_cur].set(cur_id, mode="drop").at[drop_cand].set(cand_ids, mode="drop")
    positions = state.positions.at[drop_cur].set(cur_pos, mode="drop").at[drop_cand].set(cand_pos, mode="drop")
    n_used = jnp.minimum(n2, n_max)

    # add_edge(cur, cand, euclidean): only a strictly shorter distance replaces, and resets _point
    dist, pivot = state.dist, state.pivot
    k = jnp.where(cur_ok, cur_slot, 0)
    edge_len = jnp.sqrt(jnp.sum((cand_pos - cur_pos[None, :]) ** 2, -1))
    c = jnp.where(cand_slot >= 0, cand_slot, n_max)
    shorter = (cand_slot >= 0) & cur_ok & (edge_len < dist[k, jnp.minimum(c, n_max - 1)])
    c = jnp.where(shorter, c, n_max)
    dist = dist.at[k, c].set(edge_len, mode="drop").at[c, k].set(edge_len, mode="drop")
    pivot = pivot.at[k, c].set(-1, mode="drop").at[c, k].set(-1, mode="drop")

    # FloydGraph.update(k): relax every pair x != y through k. d[k][k] keeps the huge default, so
    # the row/column of k never changes during the sweep and the order of the loop does not matter.
    in_graph = slots < n_used
    via = dist[:, k][:, None] + dist[k, :][None, :]
    relax = (via < dist) & in_graph[:, None] & in_graph[None, :] & ~jnp.eye(n_max, dtype=bool) & cur_ok
    dist = jnp.where(relax, via, dist)
    pivot = jnp.where(relax, k, pivot)
    visited = state.visited.at[jnp.where(cur_ok, cur_slot, n_max)].set(True, mode="drop")

    new = state._replace(
        node_ids=node_ids,
        num_nodes=n_used.astype(jnp.int32),
        positions=positions,
        visited=visited,
        dist=dist,
        pivot=pivot,
        hops=_hops_one(pivot, state.hops),
        cur=jnp.where(cur_ok, cur_slot, state.cur).astype(jnp.int32),
        cand_slots=cand_slot,
        overflow=overflow | ~cur_ok,
    )
    return _select(active, new, state)


def update_graph(state: GraphMapState, positions_table, cur_ids, cand_ids, active) -> GraphMapState:
    """``GraphMap.update_graph(ob)`` for the items where ``active``.

    positions_table (B, V, 3) float32: position of every viewpoint id of the item's scan
    (:func:`build_episode_tables`); cur_ids (B,) int: the observed viewpoint; cand_ids (B, C) int:
    its candidates in ``ob['candidate']`` order, distinct, -1 padded (C must equal the map's
    ``max_cands``); active (B,) bool. With ``environment.py``:
    ``update_graph(m, world.positions[env.scan], env.node, cands.nodes, ~env.ended)`` (absolute
    positions also reproduce duet_tiny within 3e-6; start-relative ones are a little closer).
    """
    if cand_ids.shape[-1] != state.cand_slots.shape[-1]:
        raise ConfigError(
            f"update_graph: cand_ids has {cand_ids.shape[-1]} columns, the map was built with"
            f" max_cands={state.cand_slots.shape[-1]}"
        )
    return jax.vmap(_update_graph_one)(
        state, jnp.asarray(positions_table, jnp.float32), jnp.asarray(cur_ids, jnp.int32),
        jnp.asarray(cand_ids, jnp.int32), jnp.asarray(active, bool),
    )


# ------------------------------------------------------------------------- update_node_embeds


def _update_node_embeds_one(state, t, pano_embeds, pano_masks, active):
    n_max = state.node_ids.shape[0]
    m = pano_masks.astype(pano_embeds.dtype)
    # avg_pano_embeds = sum(pano * mask) / sum(mask): the visited node is rewritten ([embed, 1])
    avg = jnp.sum(pano_embeds * m[:, None], 0) / jnp.sum(m)
    cur = state.cur
    embed_sum = state.embed_sum.at[cur].set(avg)
    embed_count = state.embed_count.at[cur].set(1.0)
    step_ids = state.step_ids.at[cur].set(t + 1)
    # every unvisited candidate accumulates the embedding of its own candidate token j
    cs = state.cand_slots
    n_c = cs.shape[0]
    tok = pano_embeds[:n_c]
    ok = (cs >= 0) & ~state.visited[jnp.maximum(cs, 0)]
    idx = jnp.where(ok, cs, n_max)
    embed_sum = embed_sum.at[idx].add(tok, mode="drop")
    embed_count = embed_count.at[idx].add(1.0, mode="drop")
    new = state._replace(embed_sum=embed_sum, embed_count=embed_count, step_ids=step_ids)
    return _select(active, new, state)


def update_node_embeds(state: GraphMapState, t, pano_embeds, pano_masks, active) -> GraphMapState:
    """The rollout's graph update after the panorama encoder at step ``t`` (0-based):
    ``node_step_ids[cur] = t + 1``, the current node's embedding := masked mean of its panorama
    tokens (objects included in REVERIE), every unvisited candidate j += pano_embeds[:, j].

    pano_embeds (B, V, H), pano_masks (B, V) bool, candidates first (V >= max_cands), active (B,).
    """
    if pano_embeds.shape[1] < state.cand_slots.shape[-1]:
        raise ConfigError(
            f"update_node_embeds: {pano_embeds.shape[1]} panorama tokens < max_cands "
            f"{state.cand_slots.shape[-1]} (candidate j is token j)"
        )
    t = jnp.broadcast_to(jnp.asarray(t, jnp.int32), active.shape)
    return jax.vmap(_update_node_embeds_one)(state, t, pano_embeds, jnp.asarray(pano_masks, bool), jnp.asarray(active, bool))


def _record_stop_one(state, t, stop_prob, og, active):
    cur = state.cur
    order = jnp.where(state.stop_order[cur] < 0, t, state.stop_order[cur])
    new = state._replace(
        stop_scores=state.stop_scores.at[cur].set(stop_prob),
        stop_order=state.stop_order.at[cur].set(order),
        stop_og=state.stop_og.at[cur].set(og),
    )
    return _select(active, new, state)


def record_stop_scores(state: GraphMapState, t, stop_probs, active, og=None) -> GraphMapState:
    """``node_stop_scores[cur] = {'stop': softmax(nav_logits)[0], 'og': ...}`` at step ``t``.

    og (B,) int: REVERIE's predicted object id at this node (-1 = None); omitted for R2R.
    """
    active = jnp.asarray(active, bool)
    t = jnp.broadcast_to(jnp.asarray(t, jnp.int32), active.shape)
    og = jnp.full(active.shape, -1, jnp.int32) if og is None else jnp.asarray(og, jnp.int32)
    return jax.vmap(_record_stop_one)(state, t, jnp.asarray(stop_probs, jnp.float32), og, active)


# --------------------------------------------------------------------------------- graph paths


def _hops_one(pivot, start):
    """len(FloydGraph.path(x, y)) for every pair: path(x, x) = [], a direct edge (pivot "") gives
    [y], otherwise path(x, k) + path(k, y) with the *current* pivots. Iterated to the fixed point from
    ``start`` (the hop counts before this update).

    The fixed point does not depend on ``start``: the recursion is well founded (the current pivot k of
    (x, y) has dist(x, k) < dist(x, y), dist only ever decreases and a pivot is only set with
    dist(x, y) = dist(x, k) + dist(k, y)), so after m sweeps every pair of recursion depth < m holds its
    final count whatever the start, and a sweep that changes nothing has reached the unique fixed point.
    Starting from the previous counts only saves sweeps: pairs the update left alone are already right."""
    n = pivot.shape[0]
    eye = jnp.eye(n, dtype=bool)
    direct = pivot < 0
    k = jnp.maximum(pivot, 0)

    def step(h):
        left = jnp.take_along_axis(h, k, axis=1)  # h[x, k[x, y]]
        right = jnp.take_along_axis(h, k, axis=0)  # h[k[x, y], y]
        # the cap only guards int overflow; a real path has < n hops
        return jnp.where(eye, 0, jnp.where(direct, 1, jnp.minimum(left + right, n)))

    def cond(c):
        h, prev, i = c
        return (i < n) & jnp.any(h != prev)

    def body(c):
        h, _, i = c
        return step(h), h, i + 1

    h, _, _ = jax.lax.while_loop(cond, body, (step(start), start, jnp.ones((), jnp.int32)))
    return h


def _path_one(pivot, hops, src, dst, max_len):
    """The slots of FloydGraph.path(src, dst) = [v1, ..., dst] (without src), -1 padded to
    ``max_len``; element i is found by descending the pivot recursion with the hop counts."""
    n = pivot.shape[0]
    length = jnp.where(src == dst, 0, hops[src, dst])
    pos = jnp.arange(1, max_len + 1, dtype=jnp.int32)
    a0 = jnp.full((max_len,), src, jnp.int32)
    b0 = jnp.full((max_len,), dst, jnp.int32)

    def cond(c):
        a, b, i, it = c
        return (it < n) & jnp.any(pivot[a, b] >= 0)

    def body(c):
        a, b, i, it = c
        k = pivot[a, b]
        go = k >= 0
        kk = jnp.maximum(k, 0)
        left_len = hops[a, kk]
        left = i <= left_len
        na = jnp.where(go & ~left, kk, a)
        nb = jnp.where(go & left, kk, b)
        ni = jnp.where(go & ~left, i - left_len, i)
        return na, nb, ni, it + 1

    _, b, _, _ = jax.lax.while_loop(cond, body, (a0, b0, pos, jnp.zeros((), jnp.int32)))
    return jnp.where(pos <= length, b, -1), length


def path_to(state: GraphMapState, target_slots, max_len: int | None = None):
    """``graph.path(cur, target)`` for each item: (slots (B, max_len) -1 padded, node ids (B, max_len)
    -1 padded, length (B,)). Length 0 when the target is the current node. ``max_len`` defaults to
    ``n_max`` (a simple path has fewer hops than nodes)."""
    n_max = state.node_ids.shape[-1]
    max_len = n_max if max_len is None else int(max_len)
    target_slots = jnp.asarray(target_slots, jnp.int32)

    def one(s, tgt):
        tgt = jnp.where(tgt >= 0, tgt, s.cur)
        slots, length = _path_one(s.pivot, s.hops, s.cur, tgt, max_len)
        ids = jnp.where(slots >= 0, s.node_ids[jnp.maximum(slots, 0)], -1)
        return slots, ids, length

    return jax.vmap(one)(state, target_slots)


def best_stop_node(state: GraphMapState):
    """The node with the highest recorded stop probability (strict ``>`` over the dict insertion
    order of ``node_stop_scores``: ties go to the node that was current first).
    Returns (slot (B,), node id (B,), og (B,), found (B,))."""

    def one(s):
        has = s.stop_order >= 0
        best = jnp.max(jnp.where(has, s.stop_scores, -jnp.inf))
        # the original starts from -inf with strict '>', so a node scoring -inf is never picked
        cand = has & (s.stop_scores == best) & (s.stop_scores > -jnp.inf)
        order = jnp.where(cand, s.stop_order, jnp.iinfo(jnp.int32).max)
        slot = jnp.argmin(order).astype(jnp.int32)
        found = cand.any()
        slot = jnp.where(found, slot, s.cur)
        return slot, s.node_ids[slot], jnp.where(found, s.stop_og[slot], -1), found

    return jax.vmap(one)(state)


# ------------------------------------------------------------------------------ position fts


def _rel_pos_fts(state, hops_row, cur, slots, heading, elevation):
    """GraphMap.get_pos_fts(cur, slots, heading, elevation) for valid slots (7 per slot):
    [sin, cos rel heading, sin, cos rel elevation, euclid / 30, graph dist / 30, hops / 10]."""
    a = state.positions[cur]
    b = state.positions[jnp.maximum(slots, 0)]
    d = b - a[None, :]
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    xy = jnp.maximum(jnp.sqrt(dx * dx + dy * dy), _MIN_DIST)
    xyz = jnp.maximum(jnp.sqrt(dx * dx + dy * dy + dz * dz), _MIN_DIST)
    # calculate_vp_rel_pos_fts: "the simulator's api is weird (x-y axis is transposed)"
    h = jnp.arcsin(jnp.clip(dx / xy, -1.0, 1.0))
    h = jnp.where(b[:, 1] < a[1], jnp.pi - h, h) - heading
    e = jnp.arcsin(jnp.clip(dz / xyz, -1.0, 1.0)) - elevation
    s = jnp.maximum(slots, 0)
    gdist = jnp.where(s == cur, 0.0, state.dist[cur, s])  # FloydGraph.distance(x, x) = 0
    nhops = jnp.where(s == cur, 0, hops_row[s]).astype(jnp.float32)
    return jnp.stack(
        [jnp.sin(h), jnp.cos(h), jnp.sin(e), jnp.cos(e), xyz / 30.0, gdist / 30.0, nhops / 10.0], -1
    )


def _nav_inputs_one(state, heading, elevation, pano_embeds, pano_masks, nav_types):
    n_max = state.node_ids.shape[0]
    n_tok = nav_types.shape[0]
    slots = jnp.arange(n_max, dtype=jnp.int32)
    used = slots < state.num_nodes
    # [stop] + visited + unvisited, each in insertion (slot) order; pads at the end
    key = jnp.where(used, jnp.where(state.visited, 0, 1), 2) * n_max + slots
    order = jnp.argsort(key).astype(jnp.int32)
    g_used = used[order]
    gmap_slots = jnp.concatenate([jnp.full((1,), -1, jnp.int32), jnp.where(g_used, order, -1)])
    gvalid = gmap_slots >= 0
    gs = jnp.maximum(gmap_slots, 0)
    # gmap index of every slot (inverse permutation)
    gmap_index_of_slot = jnp.zeros((n_max,), jnp.int32).at[order].set(slots + 1)

    hops_row = state.hops[state.cur]
    pos = _rel_pos_fts(state, hops_row, state.cur, gs, heading, elevation)
    stop_row = jnp.array([0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0], jnp.float32)  # rel_angles [0, 0]
    gmap_pos_fts = jnp.where(gvalid[:, None], pos, 0.0).at[0].set(stop_row)

    count = jnp.where(gvalid, state.embed_count[gs], 1.0)
    emb = state.embed_sum[gs] / count[:, None]
    gmap_img_embeds = jnp.where(gvalid[:, None], emb, 0.0)
    gmap_step_ids = jnp.where(gvalid, state.step_ids[gs], 0)
    gmap_masks = jnp.concatenate([jnp.ones((1,), bool), g_used])
    gmap_visited_masks = gvalid & state.visited[gs]
    pair = state.dist[gs[:, None], gs[None, :]]
    pair_ok = gvalid[:, None] & gvalid[None, :] & (gs[:, None] != gs[None, :])
    gmap_pair_dists = jnp.where(pair_ok, pair, 0.0)
    no_vp_left = ~jnp.any(used & ~state.visited)

    # local (current viewpoint) inputs: [stop] + panorama tokens
    cs = state.cand_slots
    n_c = cs.shape[0]
    start_fts = _rel_pos_fts(state, hops_row, state.cur, jnp.zeros((1,), jnp.int32), heading, elevation)[0]
    cand_fts = _rel_pos_fts(state, hops_row, state.cur, cs, heading, elevation)
    cand_fts = jnp.where((cs >= 0)[:, None], cand_fts, 0.0)
    rows = n_tok + 1
    cand_block = jnp.zeros((rows, GMAP_POS_DIM), jnp.float32).at[1 : n_c + 1].set(cand_fts[: rows - 1])
    vp_pos_fts = jnp.concatenate([jnp.broadcast_to(start_fts, (rows, GMAP_POS_DIM)), cand_block], -1)
    cand_g = jnp.where(cs >= 0, gmap_index_of_slot[jnp.maximum(cs, 0)], -1)
    vp_cand_gmap_idx = jnp.full((rows,), -1, jnp.int32).at[1 : n_c + 1].set(cand_g[: rows - 1])
    one = jnp.ones((1,), bool)
    return {
        "gmap_slots": gmap_slots,
        "gmap_vp_ids": jnp.where(gvalid, state.node_ids[gs], -1),
        "gmap_img_embeds": gmap_img_embeds,
        "gmap_step_ids": gmap_step_ids,
        "gmap_pos_fts": gmap_pos_fts,
        "gmap_masks": gmap_masks,
        "gmap_visited_masks": gmap_visited_masks,
        "gmap_pair_dists": gmap_pair_dists,
        "no_vp_left": no_vp_left,
        "vp_img_embeds": jnp.concatenate([jnp.zeros_like(pano_embeds[:1]), pano_embeds], 0),
        "vp_pos_fts": vp_pos_fts,
        "vp_masks": jnp.concatenate([one, pano_masks]),
        "vp_nav_masks": jnp.concatenate([one, nav_types == 1]),
        "vp_obj_masks": jnp.concatenate([~one, nav_types == 2]),
        "vp_cand_gmap_idx": vp_cand_gmap_idx,
    }


def navigation_inputs(state: GraphMapState, heading, elevation, pano_embeds, pano_masks, nav_types) -> dict:
    """The ``'navigation'`` batch of ``_nav_gmap_variable`` + ``_nav_vp_variable`` at fixed shapes.

    heading, elevation (B,): the agent's ``ob['heading'/'elevation']`` (radians; on the 30 deg grid in the
    simulator, the start heading too, see ``environment.start_angles``);
    pano_embeds (B, V, H), pano_masks (B, V), nav_types (B, V) of the same step.
    Returns arrays with gmap width N+1 = n_max + 1 and local width V + 1; cropping to the original
    widths gives the original tensors. Extra keys: ``gmap_slots`` (slot of gmap index g, -1 for
    [stop]/pads: maps the chosen action back to the map), ``gmap_vp_ids``, ``no_vp_left``,
    ``vp_cand_gmap_idx`` (gmap index of local slot j's candidate, -1 otherwise).
    """
    return jax.vmap(_nav_inputs_one)(
        state, jnp.asarray(heading, jnp.float32), jnp.asarray(elevation, jnp.float32),
        pano_embeds, jnp.asarray(pano_masks, bool), jnp.asarray(nav_types),
    )


def action_slots(nav_inputs: dict, gmap_action) -> jax.Array:
    """Slot of the node chosen by an action index into gmap (0 = [stop] -> -1)."""
    g = jnp.asarray(gmap_action, jnp.int32)
    return jnp.take_along_axis(nav_inputs["gmap_slots"], jnp.maximum(g, 0)[:, None], 1)[:, 0]


def act(state: GraphMapState, nav_inputs: dict, gmap_action, stop, active, max_len: int | None = None) -> dict:
    """The end of a rollout step, after :func:`record_stop_scores` (``make_equiv_action`` + the
    stop-time jump of ``GMapNavAgent.rollout``).

    gmap_action (B,) int: the chosen index into gmap; stop (B,) bool: the items that stop now
    (``a_t_stop``, ``no_vp_left`` or the last step; they get the jump to the best stop node);
    active (B,) bool: not ended before this step. An active item that neither stops nor picks a
    node (action 0 in ``sample`` mode: ``nav_vpids[0]`` is None) ends without the jump, as there.

    Returns (B, ...) arrays: ``move_ids``/``move_len``: the path segment to the chosen node (node
    ids, -1 padded; all -1 when not moving); ``target_ids``: the new viewpoint (-1 when not moving);
    ``prev_ids``: the node the target is entered from (the path's second-last node, else the
    current one), whose candidate view of the target sets the new heading; ``jump_ids``/``jump_len``:
    the stop-time jump segment (empty when the best stop node is the current one);
    ``stop_ids``/``stop_og``: the best stop node and its REVERIE object (-1 when not stopping);
    ``ended``: the items that end at this step.
    """
    active = jnp.asarray(active, bool)
    stop = jnp.asarray(stop, bool) & active
    g = jnp.asarray(gmap_action, jnp.int32)
    moving = active & ~stop & (g > 0)
    _, move_ids, move_len = path_to(state, action_slots(nav_inputs, g), max_len)
    move_ids = jnp.where(moving[:, None], move_ids, -1)
    move_len = jnp.where(moving, move_len, 0)
    last = jnp.maximum(move_len - 1, 0)[:, None]
    target = jnp.take_along_axis(move_ids, last, 1)[:, 0]
    before = jnp.take_along_axis(move_ids, jnp.maximum(move_len - 2, 0)[:, None], 1)[:, 0]
    cur_ids = jnp.take_along_axis(state.node_ids, state.cur[:, None], 1)[:, 0]
    prev = jnp.where(move_len > 1, before, cur_ids)
    stop_slot, stop_id, stop_og, found = best_stop_node(state)
    _, jump_ids, jump_len = path_to(state, stop_slot, max_len)
    jump = stop & found
    return {
        "move_ids": move_ids,
        "move_len": move_len,
        "target_ids": jnp.where(moving, target, -1),
        "prev_ids": jnp.where(moving, prev, -1),
        "jump_ids": jnp.where(jump[:, None], jump_ids, -1),
        "jump_len": jnp.where(jump, jump_len, 0),
        "stop_ids": jnp.where(jump, stop_id, -1),
        "stop_og": jnp.where(jump, stop_og, -1),
        "ended": active & ~moving,
    }


# ------------------------------------------------------------------------------ host-side glue


@dataclass(frozen=True)
class EpisodeTables:
    """Per-episode scan-local index tables: integer node ids are rows of the scan's graph."""

    scans: tuple[str, ...]
    viewpoints: tuple[tuple[str, ...], ...]  # per item: id -> viewpoint string
    index: tuple[dict, ...]  # per item: viewpoint string -> id
    positions: np.ndarray  # (B, V_max, 3) float32, relative to the item's start viewpoint
    num_viewpoints: np.ndarray  # (B,) int32
    start_ids: np.ndarray  # (B,) int32


def build_episode_tables(graphs: dict, scans: Sequence[str], start_vps: Sequence[str], pad_to: int | None = None) -> EpisodeTables:
    """Index tables for a batch of episodes. ``graphs``: scan -> ScanGraph (``graphs.load_graphs``).

    Positions are stored relative to the start viewpoint (float64 subtraction, then float32): the
    map only uses differences, and small magnitudes keep float32 geometry near float64 values.
    """
    if len(scans) != len(start_vps):
        raise DataError(f"build_episode_tables: {len(scans)} scans but {len(start_vps)} start viewpoints")
    sizes = []
    for b, scan in enumerate(scans):
        if scan not in graphs:
            raise DataError(f"build_episode_tables: item {b}: no navigation graph loaded for scan {scan!r}")
        sizes.append(len(graphs[scan]))
    v_max = max(sizes) if pad_to is None else int(pad_to)
    if sizes and v_max < max(sizes):
        raise ConfigError(f"build_episode_tables: pad_to={pad_to} < largest scan graph ({max(sizes)} viewpoints)")
    positions = np.zeros((len(scans), v_max, 3), np.float32)
    start_ids = np.zeros((len(scans),), np.int32)
    for b, (scan, vp) in enumerate(zip(scans, start_vps)):
        g = graphs[scan]
        s = g.row(vp)
        start_ids[b] = s
        positions[b, : len(g)] = (g.positions - g.positions[s]).astype(np.float32)
    return EpisodeTables(
        scans=tuple(scans),
        viewpoints=tuple(tuple(graphs[s].viewpoints) for s in scans),
        index=tuple(graphs[s].index for s in scans),
        positions=positions,
        num_viewpoints=np.array(sizes, np.int32),
        start_ids=start_ids,
    )


def encode_viewpoints(tables: EpisodeTables, vps: Sequence[Sequence[str | None]], width: int) -> np.ndarray:
    """(B, width) int32 node ids of per-item viewpoint lists; None and padding -> -1."""
    if len(vps) != len(tables.scans):
        raise DataError(f"encode_viewpoints: {len(vps)} lists for a batch of {len(tables.scans)}")
    out = np.full((len(vps), width), -1, np.int32)
    for b, row in enumerate(vps):
        if len(row) > width:
            raise ConfigError(f"encode_viewpoints: item {b} has {len(row)} viewpoints > width {width}")
        for j, vp in enumerate(row):
            if vp is None:
                continue
            try:
                out[b, j] = tables.index[b][vp]
            except KeyError:
                raise DataError(
                    f"encode_viewpoints: item {b}, entry {j}: viewpoint {vp!r} is not in the graph of"
                    f" scan {tables.scans[b]!r}"
                ) from None
    return out


def decode_viewpoints(tables: EpisodeTables, ids) -> list[list[str | None]]:
    """Inverse of :func:`encode_viewpoints` (-1 -> None), keeping the full width."""
    ids = np.asarray(ids)
    return [[None if int(i) < 0 else tables.viewpoints[b][int(i)] for i in row] for b, row in enumerate(ids)]


def gmap_vpids(tables: EpisodeTables, nav_inputs: dict) -> list[list[str | None]]:
    """``gmap_vpids`` lists ([None] + visited + unvisited) from :func:`navigation_inputs` output."""
    masks = np.asarray(nav_inputs["gmap_masks"])
    ids = np.asarray(nav_inputs["gmap_vp_ids"])
    out = decode_viewpoints(tables, ids)
    return [row[: int(m.sum())] for row, m in zip(out, masks)]


def check_capacity(state: GraphMapState, where: str = "graph map") -> None:
    """Raise ConfigError when any episode saw more viewpoints than the map has slots."""
    over = np.asarray(state.overflow)
    if over.any():
        items = np.flatnonzero(over).tolist()
        raise ConfigError(
            f"{where}: items {items} saw more than n_max={state.node_ids.shape[-1]} viewpoints; "
            "build the map with a larger n_max"
        )


def trajectory_segments(tables: EpisodeTables, segments: Sequence[np.ndarray]) -> list[list[list[str]]]:
    """DUET trajectories (list of per-step viewpoint lists) from the start ids and per-step path
    segments ((B, P) node ids, -1 padded; an all -1 row adds nothing, as a stop or an ended item)."""
    traj = [[[tables.viewpoints[b][int(tables.start_ids[b])]]] for b in range(len(tables.scans))]
    for seg in segments:
        seg = np.asarray(seg)
        for b, row in enumerate(seg):
            vps = [tables.viewpoints[b][int(i)] for i in row if int(i) >= 0]
            if vps:
                traj[b].append(vps)
    return traj
