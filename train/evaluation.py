"""Data-parallel evaluation: a split's episodes in global batches over every device of the mesh.

    records, stats = predict_episodes(episodes, buckets, make_batch=..., rollout=..., decode=...,
                                      mesh=mesh, per_device_batch=8, progress=True)

The global batch is ``per_device_batch x devices`` (all processes' devices): the episodes are grouped by
text bucket (`batching.bucketed_batches`), each group padded to the global batch (padding items start
ended and are dropped when decoding), split over the mesh's ``data`` axis (`parallel.shard_batch`; every
process builds the same host batch and puts its own devices' rows), and rolled out with the parameters
and the environment replicated once per call. Each episode's rollout depends only on its own inputs, so
the trajectories are the same for any batch size and device count (tests/test_predict.py checks 1 vs 4
devices and two batch sizes).

Both agents' ``predict`` (train/duet_task.py, train/hamt_task.py), the `imaginejax predict` command and the
train loop's periodic validation go through here.
"""
from __future__ import annotations

import dataclasses
import os
import time
from typing import Any, Callable, Sequence

import jax
import numpy as np
from tqdm.auto import tqdm

from imaginejax import parallel
from imaginejax.agents import batching as BT
from imaginejax.data import layout
from imaginejax.errors import ConfigError
from imaginejax.eval.evaluator import parse_predictions
from imaginejax.runtime import CompileClock


@dataclasses.dataclass
class PredictStats:
    """What one pass over a split cost."""

    episodes: int
    batches: int
    global_batch: int
    devices: int
    wall_s: float          # the whole pass: batching, replication, compiles, rollouts, decoding
    compile_s: float       # JAX's trace + lowering + XLA compile events during the pass
    text_buckets: tuple[int, ...]  # the text lengths compiled for (one program each)

    @property
    def episodes_per_s(self) -> float:
        return self.episodes / self.wall_s if self.wall_s > 0 else 0.0

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["text_buckets"] = list(self.text_buckets)
        d["episodes_per_s"] = round(self.episodes_per_s, 4)
        d["wall_s"], d["compile_s"] = round(self.wall_s, 3), round(self.compile_s, 3)
        return d


def predict_episodes(episodes: Sequence, buckets: BT.BucketConfig, *,
                     make_batch: Callable[[list, BT.BucketConfig], tuple[Any, BT.BatchMeta]],
                     rollout: Callable[[Any, Any, Any], Any],
                     decode: Callable[[Any, BT.BatchMeta], list[dict]],
                     params: Any, device_inputs: Any, mesh=None, per_device_batch: int | None = None,
                     progress: bool = False, desc: str = "predict",
                     continuous: Callable | None = None) -> tuple[list[dict], PredictStats]:
    """Run ``rollout(params, batch, device_inputs)`` over ``episodes`` on ``mesh`` (default: one device).

    make_batch(episodes, buckets) -> (host batch padded to ``buckets.batch_size``, the global batch, meta); decode(host output, meta) ->
    one record per real episode (it checks the output). per_device_batch: default ``buckets.batch_size``.
    continuous: instead of one rollout per batch, continuous batching (imaginejax/agents/continuous.py):
    ``continuous(params, batches, device_inputs, place, context_width)`` yields (meta, host output) per
    finished episode for the split's batches, text bucket after text bucket (each bucket's batches padded
    to its largest imagination count), whose contexts the runner pads to ``context_width`` text +
    imagination tokens (the widest bucket's) so that one pool and one step program serve the split.
    Returns the records in bucket order (whatever the schedule) and the pass's :class:`PredictStats`.
    """
    mesh = mesh if mesh is not None else parallel.data_mesh(1)
    devices = parallel.data_size(mesh)
    per_device = int(per_device_batch or buckets.batch_size)
    global_buckets = dataclasses.replace(buckets, batch_size=per_device * devices)
    groups = BT.bucketed_batches(list(episodes), global_buckets)
    bar = None
    if progress and jax.process_index() == 0:
        bar = tqdm(total=len(episodes), desc=desc, unit="ep", dynamic_ncols=True)
    t0 = time.perf_counter()
    records: list[dict] = []
    lengths = set()
    with CompileClock() as clock:
        params = parallel.replicate(params, mesh)
        device_inputs = parallel.replicate(device_inputs, mesh)
        if continuous is None:
            for group in groups:
                batch, meta = make_batch(group, global_buckets)
                lengths.add(meta.text_len)
                out = rollout(params, parallel.shard_batch(batch, mesh), device_inputs)
                records += decode(parallel.to_host(out), meta)
                if bar is not None:
                    bar.update(len(group))
        else:
            order = {e.instr_id: i for i, e in enumerate(e for group in groups for e in group)}
            runs = _same_shape_runs(groups, global_buckets)
            lengths.update(text_len for text_len, _ in runs)
            # one pool for the whole split: every context padded to the widest run's text + imaginations
            width = max(text_len + run[0][1].imagination_counts[0] for text_len, run in runs) if runs else None
            batches = (make_batch(group, run_buckets) for _, run in runs for group, run_buckets in run)
            for meta, out in continuous(params, batches, device_inputs, lambda b: parallel.shard_batch(b, mesh),
                                        width):
                records += decode(out, meta)
                if bar is not None:
                    bar.update(meta.size)
            records.sort(key=lambda r: order[r["instr_id"]])
    if bar is not None:
        bar.close()
    stats = PredictStats(episodes=len(records), batches=len(groups), global_batch=global_buckets.batch_size,
                         devices=devices, wall_s=time.perf_counter() - t0, compile_s=clock.seconds,
                         text_buckets=tuple(sorted(lengths)))
    return records, stats


def _same_shape_runs(groups: list[list], buckets: BT.BucketConfig):
    """The batches of ``groups`` (``bucketed_batches``: text bucket, then file order) as one run per text
    bucket: [(text_len, [(group, buckets forcing that text length and the bucket's largest imagination
    count), ...]), ...], so every batch of a run has the same shapes."""
    runs: dict[int, list] = {}
    for group in groups:
        text_len = BT.pick_bucket(max(len(e.instr_encoding) for e in group), buckets.text_lengths,
                                  "instruction length")
        runs.setdefault(text_len, []).append(group)
    out = []
    for text_len, gs in runs.items():
        count = BT.imagination_bucket([e for g in gs for e in g], buckets)
        forced = dataclasses.replace(buckets, text_lengths=(text_len,), imagination_counts=(count,))
        out.append((text_len, [(g, forced) for g in gs]))
    return out


def score_records(evaluators, records: list[dict], split: str, imaginations: str = "normal", *,
                  reverie: bool = False, require_all: bool = True):
    """(summary, EvalResult) of prediction records on ``split`` with the task's evaluator (the original's
    metrics, x100); REVERIE's summary gains NE (the official eval_release.py nav_error, which DUET omits).
    require_all=False scores the records given (a validation on the split's first episodes only)."""
    if split not in evaluators:
        raise ConfigError(f"split {split!r} has no ground truth to score (scored splits: {sorted(evaluators)})")
    preds = parse_predictions(records, source=f"{split} predictions ({imaginations} imaginations)")
    result = evaluators[split].evaluate(preds, require_all=require_all)
    summary = dict(result.summary)
    if reverie:
        summary["nav_error"] = float(np.mean(result.per_episode["nav_error"]))
    return summary, result


def has_ground_truth(episodes: Sequence) -> bool:
    """Whether a split can be scored locally: its paths go beyond the start viewpoint (R2R / REVERIE test
    annotations hold the start only; they are scored by the leaderboard, from a submission)."""
    return any(len(e.path) > 1 for e in episodes)


def reads_flags(data_dir, split: str, imagination_files) -> bool:
    """Whether a task loads the R2R-Imagine flags of ``split``: always with imaginations; without them
    (a base model) only when the flags file exists, so a split the flags were never made for (test)
    still runs while every other split keeps the FG-R2R episode order it trains and evaluates in."""
    return imagination_files is not None or os.path.exists(layout.imagine_flags(data_dir, split))


def first_episodes(task, split: str, limit: int | None):
    """``task`` (a DuetTask or HamtTask) with ``split`` cut to its first ``limit`` episodes in file order, for
    a quick validation (`settings.eval_episodes`); ``limit`` None: the task itself. Its score is not the
    whole split's."""
    if limit is None:
        return task
    if isinstance(limit, bool) or not isinstance(limit, int) or limit < 1:
        raise ConfigError(f"eval_episodes: {limit!r} is not a positive integer (None: every episode)")
    if split not in task.episodes:
        raise ConfigError(f"split {split!r} is not loaded (loaded: {sorted(task.episodes)})")
    return dataclasses.replace(task, episodes={**task.episodes, split: list(task.episodes[split][:limit])})
