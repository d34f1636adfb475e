"""Training metrics: one JSON line per record, the same scalars in TensorBoard, and a progress bar.

`workdir/metrics.jsonl` holds records like
  {"iteration": 2000, "split": "train", "loss": 3.1, "il_loss": ..., "it_per_s": 4.2, "eta_s": 23000.0,
   "time": 1765500000.0}
  {"iteration": 2000, "split": "val_unseen", "sr": 71.9, "spl": 60.4, ...}
and TensorBoard (tensorboardX) gets `{split}/{name}` scalars at step `iteration`. On resume from
iteration k the records of iterations > k (written by the killed run after its last checkpoint) are
dropped from the JSONL file (atomic rewrite) and TensorBoard is told to purge steps > k, so the logs of a
resumed run read like those of an uninterrupted one.
"""
from __future__ import annotations

import json
import math
import os
import pathlib
import time
from typing import Any, Mapping

from tqdm.auto import tqdm

from imaginejax.atomic import atomic_write_text
from imaginejax.errors import DataError

METRICS_FILE = "metrics.jsonl"


def _json_value(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _json_value(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_value(v) for v in value]
    if hasattr(value, "item") and getattr(value, "shape", None) == ():
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)  # JSON has no nan/inf; keep them readable ("nan", "inf")
    if hasattr(value, "tolist"):
        return _json_value(value.tolist())
    return value


def read_records(path: str | os.PathLike) -> list[dict]:
    """All records of a metrics JSONL file (DataError naming the line on a malformed one)."""
    path = pathlib.Path(path)
    records = []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise DataError(f"{path}:{n}: malformed metrics record: {exc}") from None
    return records


def truncate_records(path: str | os.PathLike, last_iteration: int) -> int:
    """Keep only the records with iteration <= last_iteration (atomic rewrite); returns how many were
    dropped. A torn last line (the process was killed mid-write) is dropped too."""
    path = pathlib.Path(path)
    if not path.exists():
        return 0
    kept, dropped = [], 0
    with open(path) as f:
        lines = f.readlines()
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            if n == len(lines):
                dropped += 1
                continue
            raise DataError(f"{path}:{n}: malformed metrics record") from None
        if int(record.get("iteration", 0)) <= last_iteration:
            kept.append(line if line.endswith("\n") else line + "\n")
        else:
            dropped += 1
    atomic_write_text(path, "".join(kept))
    return dropped


class MetricsLogger:
    """JSONL (+ TensorBoard) writer for one run directory; only process 0 writes in multi-host runs."""

    def __init__(self, workdir: str | os.PathLike, *, resume_iteration: int = 0, tensorboard: bool = True,
                 enabled: bool = True):
        self.workdir = pathlib.Path(workdir)
        self.path = self.workdir / METRICS_FILE
        self.enabled = enabled
        self._tb = None
        if not enabled:
            self._file = None
            return
        self.workdir.mkdir(parents=True, exist_ok=True)
        if resume_iteration > 0:
            truncate_records(self.path, resume_iteration)
        elif self.path.exists():
            self.path.unlink()  # a fresh run starts a fresh log
        self._file = open(self.path, "a")
        if tensorboard:
            from tensorboardX import SummaryWriter   # lazy, heavy (~3 s to import): only a TensorBoard run

            self._tb = SummaryWriter(str(self.workdir / "tensorboard"),
                                     purge_step=resume_iteration + 1 if resume_iteration > 0 else None)

    def log(self, iteration: int, split: str, scalars: Mapping[str, Any], **extra: Any) -> dict:
        """Write one record; `scalars` go to TensorBoard as `{split}/{name}`, `extra` only to JSONL."""
        record = {"iteration": int(iteration), "split": split, **_json_value(dict(scalars)),
                  **_json_value(extra), "time": time.time()}
        if not self.enabled:
            return record
        self._file.write(json.dumps(record, sort_keys=True) + "\n")
        self._file.flush()
        if self._tb is not None:
            for name, value in scalars.items():
                try:
                    value = float(value)
                except (TypeError, ValueError):
                    continue
                self._tb.add_scalar(f"{split}/{name}", value, int(iteration))
        return record

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._tb is not None:
            self._tb.close()
            self._tb = None


class Progress:
    """A tqdm bar over iterations (it/s and ETA shown by tqdm) plus the same two numbers for the logs.

    The rate is measured from the first `update` after construction (so compilation time of the first
    iteration is excluded once a second iteration is done) over the iterations of this process.
    """

    def __init__(self, total: int, initial: int = 0, *, enabled: bool = True, desc: str = "train"):
        self.total = total
        self.done = initial
        self._t0: float | None = None
        self._n0 = initial
        self._bar = None
        if enabled:
            self._bar = tqdm(total=total, initial=initial, desc=desc, unit="it", dynamic_ncols=True)

    def update(self, iteration: int, **postfix: Any) -> None:
        now = time.perf_counter()
        if self._t0 is None:
            self._t0, self._n0 = now, iteration
        if self._bar is not None:
            self._bar.update(iteration - self.done)
            if postfix:
                self._bar.set_postfix({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in postfix.items()},
                                      refresh=False)
        self.done = iteration
        self._now = now

    def rate(self) -> float:
        """Iterations per second since the first update (0.0 until two updates were seen)."""
        if self._t0 is None or self.done <= self._n0:
            return 0.0
        elapsed = self._now - self._t0
        return (self.done - self._n0) / elapsed if elapsed > 0 else 0.0

    def eta(self) -> float:
        """Seconds left at the current rate (inf while unknown)."""
        rate = self.rate()
        return (self.total - self.done) / rate if rate > 0 else math.inf

    def write(self, message: str) -> None:
        if self._bar is not None:
            self._bar.write(message)
        else:
            print(message, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
