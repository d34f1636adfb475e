"""The records the episode figures draw: from a checkpoint's rollout, or from a predictions file.

* :func:`records_from_checkpoint`: ``imaginejax predict``'s own pieces (``imaginejax.train.predict``: checkpoint,
  imagination mode, data files, data check, task) and ``imaginejax.train.evaluation.predict_episodes`` run the
  chosen episodes; for DUET the rollout's per-step outputs are decoded too: the stop probability
  (softmax of the decision logits at [stop]), the chosen GraphMap node, and the GraphMap's visited and
  frontier nodes (``RolloutOutput.gmap_vp_ids``: [stop] + visited + unvisited; visited nodes are the
  ones whose logit is -inf); for HAMT the stop probability (softmax of the action logits at the [stop]
  slot, which follows the navigable candidates) and the chosen candidate with its probability (HAMT has
  no GraphMap: no visited / frontier nodes).
* :func:`records_from_predictions`: a trajectories file (DUET segments, HAMT / leaderboard rows) drawn
  without a model: paths and metrics, no decision scores.

Metrics come from the split's evaluator (``imaginejax.eval``) on the chosen episodes only.
"""
from __future__ import annotations

import dataclasses
import os
from typing import Sequence

import numpy as np

from imaginejax.data import layout
from imaginejax.data.r2r import check_episodes_on_graphs, load_r2r_split
from imaginejax.data.segmentation import load_noun_phrase_segments, phrase_text
from imaginejax.data.tokenizer import load_bert_tokenizer
from imaginejax.env.graphs import load_graphs
from imaginejax.errors import ConfigError, DataError
from imaginejax.eval.evaluator import R2REvaluator, parse_predictions
from imaginejax.jsonio import read_json
from imaginejax.train import predict as P
from imaginejax.viz.episode import EpisodeRecord, Step, flatten_trajectory

DEFAULT_LIMIT = 12


def select_ids(episodes, instr_ids: Sequence[str] | None, limit: int | None, *, where: str) -> list[str]:
    """The requested instruction ids (each must be an episode of the split), else the first ``limit``."""
    known = [e.instr_id for e in episodes]
    if instr_ids:
        have = set(known)
        missing = [i for i in instr_ids if i not in have]
        if missing:
            raise DataError(f"{where}: unknown instruction id{'s' if len(missing) > 1 else ''} "
                            f"{', '.join(missing)} ({len(known)} episodes, e.g. {', '.join(known[:3])})")
        return list(dict.fromkeys(instr_ids))
    n = DEFAULT_LIMIT if limit is None else limit
    if n < 1:
        raise ConfigError(f"--limit must be >= 1, got {n}")
    return known[:n]


def _tokens(encoding) -> list[str] | None:
    if encoding is None:
        return None
    return load_bert_tokenizer().convert_ids_to_tokens(list(encoding))


def noun_phrase_texts(tokens, spans_per_sub, n_sub: int) -> list[list[str]] | None:
    if tokens is None or spans_per_sub is None:
        return None
    out = [[phrase_text(tokens, sp) for sp in (spans_per_sub[k] if k < len(spans_per_sub) else [])]
           for k in range(n_sub)]
    return out


def episode_text(episode, noun_phrase_spans=None) -> dict:
    """Instruction, sub-instructions, flags and noun phrases of an Episode (imaginejax.data.r2r)."""
    subs = [" ".join(s) for s in (episode.sub_instructions or ())]
    flags = None if episode.imagine_flags is None else [bool(f) for f in episode.imagine_flags]
    nps = None
    if noun_phrase_spans is not None and episode.instr_encoding is not None:
        nps = noun_phrase_texts(_tokens(episode.instr_encoding), noun_phrase_spans, len(subs))
    return {"instruction": episode.instruction, "sub_instructions": subs, "flags": flags, "noun_phrases": nps}


def metrics_of(evaluator, records) -> dict[str, dict[str, float]]:
    """{instr_id: the evaluator's per-episode metrics} of the given records only."""
    if evaluator is None:
        return {}
    result = evaluator.evaluate(parse_predictions(records, source="episodes to show"), require_all=False)
    per = result.per_episode
    return {iid: {k: float(per[k][i]) for k in per if k != "instr_id"} for i, iid in enumerate(per["instr_id"])}


def steps_from_trajectory(trajectory) -> list[Step]:
    """Steps of a trajectory without decision scores: each DUET segment after the start (or each
    leaderboard row that moves) is a move, the end a stop."""
    duet = all(isinstance(v, str) for seg in trajectory for v in seg)
    steps, node = [], flatten_trajectory(trajectory[:1])[0]
    segments = trajectory[1:] if duet else [[row[0]] for row in trajectory[1:]]
    t = 0
    for seg in segments:
        seg = [v for v in seg]
        if seg and seg[-1] != node:
            steps.append(Step(t=t, node=node, decision="move", segment=tuple(seg), target=seg[-1]))
            node, t = seg[-1], t + 1
    steps.append(Step(t=t, node=node, decision="stop"))
    return steps


# ------------------------------------------------------------------------------------------ DUET rollout


def _softmax(logits: np.ndarray) -> np.ndarray:
    finite = np.isfinite(logits)
    out = np.zeros(logits.shape, np.float64)
    if finite.any():
        x = logits[finite].astype(np.float64)
        e = np.exp(x - x.max())
        out[finite] = e / e.sum()
    return out


def duet_steps(out, b: int, graph, start_vp: str) -> list[Step]:
    """Decode item ``b`` of a host-side DUET RolloutOutput into Steps (see the module docstring)."""
    logits, ids, actions = np.asarray(out.logits), np.asarray(out.gmap_vp_ids), np.asarray(out.actions)
    active, move, jump = np.asarray(out.active), np.asarray(out.move_ids), np.asarray(out.jump_ids)
    if logits.shape != ids.shape:
        raise ConfigError(f"rollout output: logits {logits.shape} and gmap_vp_ids {ids.shape} differ in shape")
    vp = graph.viewpoints
    node = start_vp
    n_active = int(active[:, b].sum())
    steps = []
    for t in range(n_active):
        lg, row = logits[t, b], ids[t, b]
        finite = np.isfinite(lg)
        probs = _softmax(lg)
        used = row >= 0
        a = int(actions[t, b])
        seg = tuple(vp[int(i)] for i in move[t, b] if int(i) >= 0)
        jmp = tuple(vp[int(i)] for i in jump[t, b] if int(i) >= 0)
        last = t == n_active - 1
        decision = "stop" if a == 0 else ("move, then forced stop" if last else "move")
        steps.append(Step(
            t=t, node=node, decision=decision, segment=seg, jump=jmp, stop_prob=float(probs[0]),
            target=None if a == 0 or row[a] < 0 else vp[int(row[a])], target_prob=None if a == 0 else float(probs[a]),
            visited=tuple(vp[int(i)] for i in row[used & ~finite]),
            frontier=tuple(vp[int(i)] for i in row[used & finite])))
        if seg:
            node = seg[-1]
    return steps


def hamt_steps(out, b: int, world, scan: str) -> list[Step]:
    """Decode item ``b`` of a host-side HamtRolloutOutput into Steps (see the module docstring): the
    action logits are finite on the candidates and [stop] only, [stop] being the last finite slot."""
    logits, actions, env_actions = np.asarray(out.logits), np.asarray(out.actions), np.asarray(out.env_actions)
    active, nodes = np.asarray(out.active), np.asarray(out.nodes)
    s = world.scan_index[scan]
    node = world.viewpoint(s, int(np.asarray(out.start_node)[b]))
    n_active = int(active[:, b].sum())
    steps = []
    for t in range(n_active):
        lg = logits[t, b]
        finite = np.flatnonzero(np.isfinite(lg))
        if len(finite) == 0 or finite[-1] != len(finite) - 1:
            raise ConfigError(f"rollout output: step {t} of item {b} has action logits finite at slots "
                              f"{finite.tolist()}, not the candidates and [stop] (slots 0..count)")
        stop_slot = len(finite) - 1
        probs = _softmax(lg)
        a = int(actions[t, b])
        moves = int(env_actions[t, b]) >= 0
        target = world.viewpoint(s, int(nodes[t, b])) if moves else None
        decision = "stop" if not moves else ("move, then forced stop" if t == n_active - 1 else "move")
        steps.append(Step(t=t, node=node, decision=decision, segment=(target,) if moves else (),
                          stop_prob=float(probs[stop_slot]), target=target,
                          target_prob=float(probs[a]) if moves else None))
        if moves:
            node = target
    return steps


def hamt_rollout(task, params, split: str, mode: str, instr_ids: Sequence[str], *, mesh=None,
                 per_device_batch: int | None = None) -> dict[str, tuple[dict, list[Step]]]:
    """{instr_id: (HAMT prediction record, steps)} of the argmax rollouts of ``instr_ids``, as
    ``HamtTask.predict`` runs them (``HamtTask.argmax_pass``)."""
    # lazy, heavy: jax, which only a checkpoint's rollout needs (a predictions file is drawn without it)
    from imaginejax.agents import hamt_agent as H
    from imaginejax.train.evaluation import predict_episodes

    eps, make_batch, rollout, where = task.argmax_pass(split, mode)
    wanted = set(instr_ids)
    eps = [e for e in eps if e.instr_id in wanted]

    def decode(out, meta):
        H.check_output(out, meta, where=where)
        recs = H.predictions(out, task.world, meta)
        return [{"record": rec, "steps": hamt_steps(out, b, task.world, meta.scans[b])} for b, rec in enumerate(recs)]

    rows, _ = predict_episodes(
        eps, task.buckets, make_batch=make_batch, rollout=rollout, decode=decode, params=task.vln_bert(params),
        device_inputs=task.env, mesh=mesh, per_device_batch=per_device_batch, progress=False, desc=f"show {split}")
    return {r["record"]["instr_id"]: (r["record"], r["steps"]) for r in rows}


def duet_rollout(task, params, split: str, mode: str, instr_ids: Sequence[str], *, mesh=None,
                 per_device_batch: int | None = None) -> dict[str, tuple[dict, list[Step]]]:
    """{instr_id: (DUET prediction record, steps)} of the argmax rollouts of ``instr_ids``, as
    ``DuetTask.predict`` runs them (same imagination modes, same overflow-free GraphMap)."""
    # lazy, heavy: jax (see hamt_rollout)
    from imaginejax.agents import duet_agent as A
    from imaginejax.train.evaluation import predict_episodes

    eps, feats, _, rollout, where = task.argmax_pass(split, mode)
    wanted = set(instr_ids)
    eps = [e for e in eps if e.instr_id in wanted]

    def decode(out, meta):
        A.check_output(out, meta, where=where)
        recs = A.predictions(out, task.world, meta)
        return [{"record": rec, "steps": duet_steps(out, b, task.world.graphs[meta.scans[b]], meta.start_vps[b])}
                for b, rec in enumerate(recs)]

    rows, _ = predict_episodes(
        eps, task.buckets, make_batch=lambda group, buckets: task.make_batch(group, feats, split, buckets),
        rollout=rollout, decode=decode, params=params, device_inputs=task.eval_env or task.env, mesh=mesh,
        per_device_batch=per_device_batch, progress=False, desc=f"show {split}")
    return {r["record"]["instr_id"]: (r["record"], r["steps"]) for r in rows}


# ------------------------------------------------------------------------------------------ entry points


@dataclasses.dataclass
class ShowData:
    """What the figures of one split need besides the records: the graphs."""

    graphs: dict
    records: list[EpisodeRecord]


def records_from_checkpoint(args, instr_ids: Sequence[str] | None, limit: int | None) -> ShowData:
    """Roll the checkpoint out on the chosen episodes. ``args`` carries predict's options (checkpoint,
    which, num_heads, split, data_dir, stores, imaginations_mode, batch_size, devices, seed, max_action_len)."""
    from imaginejax import parallel   # lazy, heavy: jax (see hamt_rollout)

    agent, data, mode, task = P.r2r_checkpoint_task(args, "`imaginejax show episode` draws R2R episodes")
    # the chosen ids are checked against the episodes the task runs, before anything compiles
    ids = select_ids(task.episodes[data.split], instr_ids, limit, where=f"split {data.split} of {data.data_dir}")
    mesh = parallel.data_mesh(args.devices)
    source = f"{os.path.basename(os.path.normpath(str(args.checkpoint)))}: {agent.family}, imaginations: {mode}"
    episodes = {e.instr_id: e for e in task.episodes[data.split]}
    nps = task.noun_phrases.get(data.split) or {}
    roll = duet_rollout if agent.model == "duet" else hamt_rollout
    got = roll(task, agent.params, data.split, mode, ids, mesh=mesh, per_device_batch=args.batch_size)
    metrics = metrics_of(task.evaluators.get(data.split), [got[i][0] for i in ids])
    records = []
    for iid in ids:
        rec, steps = got[iid]
        e = episodes[iid]
        records.append(EpisodeRecord(instr_id=iid, scan=e.scan, gt_path=tuple(e.path), trajectory=rec["trajectory"],
                                     steps=steps, metrics=metrics.get(iid, {}), source=source,
                                     **episode_text(e, nps.get(iid) if nps else None)))
    return ShowData(task.world.graphs, records)


def records_from_predictions(preds_path, data_dir, split: str, instr_ids: Sequence[str] | None, limit: int | None,
                             *, noun_phrases: str | None = None) -> ShowData:
    """The episodes of a trajectories file (``imaginejax predict`` output, DUET or leaderboard format)."""
    if not os.path.isdir(data_dir):
        raise ConfigError(f"--data-dir {data_dir}: not a folder")
    raw = read_json(os.fspath(preds_path), "prediction file")
    preds = parse_predictions(raw, source=os.fspath(preds_path))   # checks the format, names bad records
    by_id = {p.instr_id: raw[p.record] for p in preds}
    flags = os.path.exists(layout.imagine_flags(data_dir, split))
    eps = load_r2r_split(data_dir, split, imagine_flags=flags, tokenize=True)
    episodes = {e.instr_id: e for e in eps}
    ids = select_ids([e for e in eps if e.instr_id in by_id] if not instr_ids else eps, instr_ids, limit,
                     where=f"split {split} of {data_dir}")
    absent = [i for i in ids if i not in by_id]
    if absent:
        raise DataError(f"{preds_path}: no trajectory for {', '.join(absent)}")
    if not ids:
        raise DataError(f"{preds_path}: none of its {len(by_id)} trajectories is an episode of split {split}")
    chosen = [episodes[i] for i in ids]
    graphs = load_graphs(os.path.join(os.fspath(data_dir), "connectivity"), sorted({e.scan for e in chosen}))
    check_episodes_on_graphs(chosen, graphs)
    np_file = noun_phrases or layout.noun_phrases(data_dir, split)
    nps = load_noun_phrase_segments(np_file) if (noun_phrases or os.path.exists(np_file)) else {}
    evaluator = None
    if any(len(e.path) > 1 for e in chosen):
        gt = R2REvaluator.from_data_dir(data_dir, split, graphs=load_graphs(
            os.path.join(os.fspath(data_dir), "connectivity"), sorted({e.scan for e in eps})))
        evaluator = gt
    metrics = metrics_of(evaluator, [by_id[i] for i in ids])
    records = []
    for iid in ids:
        e, rec = episodes[iid], by_id[iid]
        records.append(EpisodeRecord(instr_id=iid, scan=e.scan, gt_path=tuple(e.path), trajectory=rec["trajectory"],
                                     steps=steps_from_trajectory(rec["trajectory"]), metrics=metrics.get(iid, {}),
                                     source=f"predictions {os.path.basename(os.fspath(preds_path))}",
                                     **episode_text(e, nps.get(iid))))
    return ShowData(graphs, records)
