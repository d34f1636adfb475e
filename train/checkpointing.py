"""Train-state checkpoints with Orbax: atomic, every N iterations, the latest and the best kept.

`workdir/checkpoints/<iteration>/` holds two items: `state` (the whole train state: params in float32,
optimizer state, iteration counter; nothing else is needed to resume) and `meta` (JSON: iteration,
train config, model config, the validation metrics when the checkpoint was saved after a validation).

Orbax writes each checkpoint into a temporary folder and renames it when complete, so a process killed
mid-save leaves no half-written checkpoint that looks finished; `latest_iteration` only ever sees
complete ones. Retention: the `keep_latest` newest checkpoints plus the `keep_best` best by the
validation score (default: val_unseen SR + SPL, as VLN-Imagine picks its released checkpoints), and
nothing else. A checkpoint saved without validation metrics is kept only while it is among the latest.
"""
from __future__ import annotations

import logging
import math
import os
import pathlib
from typing import Any, Mapping, Sequence

import jax

from imaginejax.errors import CheckpointError, ConfigError

SCORE = "score"


class _ExpectedNoMetrics(logging.Filter):
    """Orbax warns at every save without metrics once `best_fn` is set; here that is the normal case
    (only checkpoints saved after a validation carry metrics), so that one message is dropped."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "did not provide metrics" not in record.getMessage()


logging.getLogger("absl").addFilter(_ExpectedNoMetrics())


def validation_score(eval_metrics: Mapping[str, Mapping[str, float]], split: str,
                     metrics: Sequence[str]) -> float:
    """Sum of `metrics` of `split` (e.g. val_unseen sr + spl); ConfigError naming what is missing."""
    if split not in eval_metrics:
        raise ConfigError(f"best-checkpoint split {split!r} not among the validation results "
                          f"{sorted(eval_metrics)}")
    missing = [m for m in metrics if m not in eval_metrics[split]]
    if missing:
        raise ConfigError(f"best-checkpoint metrics {missing} not in the {split} results "
                          f"{sorted(eval_metrics[split])}")
    return float(sum(float(eval_metrics[split][m]) for m in metrics))


def flat_metrics(eval_metrics: Mapping[str, Mapping[str, float]], score: float) -> dict[str, float]:
    out = {SCORE: float(score)}
    for split, values in eval_metrics.items():
        for name, value in values.items():
            try:
                out[f"{split}/{name}"] = float(value)
            except (TypeError, ValueError):
                continue
    return out


class TrainCheckpoints:
    """An Orbax `CheckpointManager` over `directory` with latest-N + best-N retention."""

    def __init__(self, directory: str | os.PathLike, *, keep_latest: int = 1, keep_best: int = 1,
                 async_save: bool = True):
        # lazy: importing orbax calls logging.basicConfig() (a root handler on stderr, so later warnings print
        # differently) and costs ~0.6 s over jax; only a run that writes checkpoints needs it
        import orbax.checkpoint as ocp
        from orbax.checkpoint import checkpoint_managers as cm

        if keep_latest < 1:
            raise ConfigError(f"keep_latest must be >= 1 (resume needs the latest), got {keep_latest}")
        if keep_best < 0:
            raise ConfigError(f"keep_best must be >= 0, got {keep_best}")
        self.directory = pathlib.Path(directory).absolute()
        self._ocp = ocp
        policies = [cm.LatestN(n=keep_latest)]
        if keep_best:
            policies.append(cm.BestN(get_metric_fn=lambda m: m[SCORE], reverse=False, n=keep_best,
                                     keep_checkpoints_without_metrics=False))
        options = ocp.CheckpointManagerOptions(
            preservation_policy=cm.AnyPreservationPolicy(policies),
            # best_fn only makes Orbax store the metrics with each checkpoint; retention is the policy above.
            best_fn=lambda m: m[SCORE],
            best_mode="max",
            enable_async_checkpointing=async_save,
            create=True,
            cleanup_tmp_directories=True,
        )
        self._manager = ocp.CheckpointManager(self.directory, options=options, item_names=("state", "meta"))

    # -- queries ---------------------------------------------------------------------------------
    def iterations(self) -> list[int]:
        """Iterations of the complete checkpoints on disk, ascending."""
        return sorted(self._manager.all_steps())

    def latest_iteration(self) -> int | None:
        return self._manager.latest_step()

    def metrics(self, iteration: int) -> dict | None:
        return self._manager.metrics(iteration)

    def best_iteration(self) -> int | None:
        """The kept checkpoint with the highest score (ties: the later one, as the original's `>=`)."""
        best, best_score = None, -math.inf
        for it in self.iterations():
            m = self.metrics(it)
            if m is not None and SCORE in m and m[SCORE] >= best_score:
                best, best_score = it, m[SCORE]
        return best

    # -- save / restore --------------------------------------------------------------------------
    def save(self, iteration: int, state: Any, meta: Mapping[str, Any], *,
             metrics: Mapping[str, float] | None = None) -> bool:
        ocp = self._ocp
        saved = self._manager.save(
            int(iteration),
            args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(dict(meta))),
            metrics=dict(metrics) if metrics is not None else None,
            force=True,
        )
        return bool(saved)

    def restore(self, iteration: int, target: Any) -> tuple[Any, dict]:
        """-> (state shaped and sharded like `target`, meta). `target` may hold arrays or
        `jax.ShapeDtypeStruct`s with shardings."""
        ocp = self._ocp
        if iteration not in self.iterations():
            raise CheckpointError(f"{self.directory}: no complete checkpoint for iteration {iteration} "
                                  f"(have {self.iterations()})")
        abstract = jax.tree.map(_abstract, target)
        try:
            restored = self._manager.restore(
                int(iteration),
                args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()))
        except (ValueError, KeyError, TypeError) as exc:
            raise CheckpointError(f"{self.directory}/{iteration}: cannot restore the train state "
                                  f"({type(exc).__name__}: {exc}); was it written by another config?") from exc
        return restored["state"], dict(restored["meta"])

    def restore_meta(self, iteration: int) -> dict:
        ocp = self._ocp
        restored = self._manager.restore(int(iteration), args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        return dict(restored["meta"])

    def wait(self) -> None:
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()


def _abstract(x):
    if isinstance(x, jax.ShapeDtypeStruct):
        return x
    sharding = getattr(x, "sharding", None)
    return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)
