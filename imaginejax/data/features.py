"""View-feature and imagination-feature stores (HDF5, the DUET / HAMT / VLN-Imagine layouts).

* View features: key ``"{scan}_{vp}"`` -> (36, >= D) (e.g. 768 ViT features + 1000 logits); the first D
  columns are used, cast to float32 (HAMT ``ImageFeaturesDB``).
* Imaginations: key ``"{path_id}_{j}"`` (the instr_id) -> (n_true, D), one row per "True" flag in
  sub-instruction order.

Validation happens before training: a store that lacks a viewpoint the episodes need, a row count that
does not match the flags, or a feature of the wrong shape is a DataError naming the key and the file.
"""
from __future__ import annotations

import os
from typing import Iterable, Mapping, Sequence

import numpy as np

from imaginejax.atomic import atomic_path
from imaginejax.errors import ConfigError, DataError

NUM_VIEWS = 36


def _open_h5(path, what: str = "feature"):
    # lazy: h5py costs ~50 ms of CPU to import, and `imaginejax --help` imports this module (data check's
    # parser, the evaluator through data.reverie) without opening a store
    import h5py

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DataError(f"{what} file not found: {path}")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise DataError(f"{path}: not a readable HDF5 file ({e})") from None


class H5Store:
    """A read-only HDF5 feature file: opened at construction (DataError naming the path when missing or
    unreadable), closed by ``close()`` or a ``with`` block."""

    def __init__(self, path, feat_dim: int, what: str = "feature"):
        if feat_dim <= 0:
            raise ConfigError(f"feat_dim must be positive, got {feat_dim}")
        self.path = os.fspath(path)
        self.feat_dim = int(feat_dim)
        self._f = _open_h5(self.path, what)

    def close(self):
        self._f.close()

    def __contains__(self, key: str) -> bool:
        return key in self._f

    def keys(self) -> list[str]:
        return list(self._f.keys())

    def shape(self, key: str) -> tuple[int, ...] | None:
        """The shape of ``key``'s dataset (None when the file has no such key)."""
        return tuple(self._f[key].shape) if key in self._f else None

    def count_nonfinite(self, key: str, columns: int | None = None) -> int:
        """How many NaN / inf values ``key`` holds in its first ``columns`` columns (all: None). Reads one
        dataset at a time, so a check over a multi-GB store stays within a dataset's memory."""
        ds = self._f[key]
        x = ds[()] if ds.ndim < 2 or columns is None else ds[:, :columns]
        x = np.asarray(x)
        if not np.issubdtype(x.dtype, np.floating):
            return 0
        return int(x.size - np.count_nonzero(np.isfinite(x)))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class ViewFeatureStore(H5Store):
    """Read-only access to ``"{scan}_{vp}"`` -> (36, >= feat_dim) panorama features."""

    def get(self, scan: str, vp: str) -> np.ndarray:
        key = f"{scan}_{vp}"
        if key not in self._f:
            raise DataError(f"{self.path}: no view features for key {key!r}")
        ds = self._f[key]
        if len(ds.shape) != 2 or ds.shape[0] != NUM_VIEWS or ds.shape[1] < self.feat_dim:
            raise DataError(f"{self.path}: key {key!r} has shape {ds.shape}, expected ({NUM_VIEWS}, >= {self.feat_dim})")
        return np.asarray(ds[:, : self.feat_dim], dtype=np.float32)

    def check(self, required: Iterable[tuple[str, str]]) -> None:
        """DataError naming the first missing / mis-shaped key (and how many are missing)."""
        missing = [f"{s}_{v}" for s, v in required if f"{s}_{v}" not in self._f]
        if missing:
            raise DataError(f"{self.path}: lacks view features for {len(missing)} viewpoint(s) the episodes need, "
                            f"first {missing[0]!r}")
        for s, v in required:
            shape = self._f[f"{s}_{v}"].shape
            if len(shape) != 2 or shape[0] != NUM_VIEWS or shape[1] < self.feat_dim:
                raise DataError(f"{self.path}: key '{s}_{v}' has shape {shape}, expected ({NUM_VIEWS}, >= {self.feat_dim})")

    def table(self, feature_keys: Sequence[str]) -> np.ndarray:
        """(len(feature_keys), 36, D) float32 in the given key order (e.g. ``World.feature_keys``), for the
        device-resident feature table. Checks every key first."""
        pairs = [tuple(k.split("_", 1)) for k in feature_keys]
        self.check(pairs)
        out = np.empty((len(pairs), NUM_VIEWS, self.feat_dim), np.float32)
        for i, (s, v) in enumerate(pairs):
            out[i] = self.get(s, v)
        return out


class ImaginationStore(H5Store):
    """Read-only access to ``instr_id`` -> (n_true, feat_dim) imagination features."""

    def get(self, instr_id: str, n_true: int) -> np.ndarray:
        """The features of ``instr_id``; must have exactly ``n_true`` rows (its number of "True" flags).
        An instruction with no "True" flag may be absent (it has no imagination)."""
        if instr_id not in self._f:
            if n_true == 0:
                return np.zeros((0, self.feat_dim), np.float32)
            raise DataError(f"{self.path}: no imaginations for instruction {instr_id!r} ({n_true} flagged 'True')")
        ds = self._f[instr_id]
        if len(ds.shape) != 2 or ds.shape[1] < self.feat_dim:
            raise DataError(f"{self.path}: key {instr_id!r} has shape {ds.shape}, expected (n, >= {self.feat_dim})")
        if ds.shape[0] != n_true:
            raise DataError(f"{self.path}: key {instr_id!r} has {ds.shape[0]} imaginations but {n_true} 'True' flags")
        return np.asarray(ds[:, : self.feat_dim], dtype=np.float32)

    def check(self, episodes) -> None:
        """Every episode with flags: present (when it has a "True" flag) with one row per "True" flag."""
        for err in self.problems(episodes):
            raise err

    def problems(self, episodes):
        """Yield a DataError for every episode that :meth:`check` would reject (all of them, not the first)."""
        for e in episodes:
            if e.imagine_flags is None:
                yield DataError(f"{e.source}: episode {e.instr_id} has no imagination flags")
                continue
            n = sum(e.imagine_flags)
            if e.instr_id not in self._f:
                if n:
                    yield DataError(f"{self.path}: no imaginations for instruction {e.instr_id!r} ({n} flagged 'True')")
                continue
            shape = self._f[e.instr_id].shape
            if len(shape) != 2 or shape[0] != n or shape[1] < self.feat_dim:
                yield DataError(f"{self.path}: key {e.instr_id!r} has shape {shape}, expected ({n}, >= {self.feat_dim})"
                                f" for its {n} 'True' flags")


def imagination_arrays(flags: Sequence[Sequence[bool]], feats: Sequence[np.ndarray], pad_to: int | None = None):
    """Batch imaginations as VLN-Imagine ``_create_diffusion_imaginations_v2``.

    Returns ``(features (B, I, D), masks (B, I) bool)``: each imagination at its sub-instruction index
    (zeros elsewhere), mask = the flag. I = the largest number of sub-instructions over the items with at
    least one "True" flag (all-"False" items get length 0), or ``pad_to`` for fixed shapes.
    """
    if len(flags) != len(feats):
        raise DataError(f"imagination_arrays: {len(flags)} flag lists for {len(feats)} feature arrays")
    dims = {f.shape[1] for f in feats if f.ndim == 2}
    if len(dims) > 1:
        raise DataError(f"imagination_arrays: feature sizes differ: {sorted(dims)}")
    D = dims.pop() if dims else 0
    lengths = [len(fl) if any(fl) else 0 for fl in flags]
    I = max(lengths, default=0)
    if pad_to is not None:
        if I > pad_to:
            raise ConfigError(f"an instruction has {I} sub-instructions, more than max_imagination_len={pad_to}")
        I = pad_to
    out = np.zeros((len(flags), I, D), np.float32)
    masks = np.zeros((len(flags), I), bool)
    for b, (fl, x) in enumerate(zip(flags, feats)):
        where = [i for i, f in enumerate(fl) if f]
        if len(where) != x.shape[0]:
            raise DataError(f"imagination_arrays: item {b} has {x.shape[0]} imaginations for {len(where)} 'True' flags")
        out[b, where] = x
        masks[b, where] = True
    return out, masks


def write_h5_atomic(path, arrays: Mapping[str, np.ndarray], dtype=None) -> None:
    """Write ``{key: array}`` to an HDF5 file atomically (``imaginejax.atomic``: a temp file in the same
    folder, fsynced, then os.replace)."""
    import h5py   # lazy: see _open_h5

    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            for k, v in arrays.items():
                f.create_dataset(k, data=np.asarray(v, dtype=dtype))
