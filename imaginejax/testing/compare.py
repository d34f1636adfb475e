"""Comparing JAX outputs with recorded PyTorch outputs: max |diff| plus exact mask / -inf patterns."""
from __future__ import annotations

import dataclasses

import numpy as np

ATOL = 1e-4


@dataclasses.dataclass(frozen=True)
class Comparison:
    name: str                 # the recorded array, e.g. 'teacher.04.navigation.out.fused_logits'
    max_abs_diff: float       # over finite entries (0.0 for exact-match arrays)
    pattern_ok: bool          # masks / integer arrays equal, and -inf / nan positions identical
    shape_ok: bool = True

    @property
    def ok(self) -> bool:
        return self.shape_ok and self.pattern_ok and self.max_abs_diff <= ATOL

    def line(self) -> str:
        status = "ok  " if self.ok else "FAIL"
        extra = "" if self.pattern_ok else "  (mask / -inf pattern differs)"
        if not self.shape_ok:
            extra = "  (shape differs)"
        return f"{status} {self.max_abs_diff:.3e}  {self.name}{extra}"


def compare(name: str, ours, reference) -> Comparison:
    ours = np.asarray(ours)
    ref = np.asarray(reference)
    if ours.shape != ref.shape:
        return Comparison(name, float("inf"), False, shape_ok=False)
    if ref.dtype == bool or np.issubdtype(ref.dtype, np.integer):
        equal = bool(np.array_equal(ours.astype(ref.dtype), ref))
        return Comparison(name, 0.0 if equal else float(np.max(np.abs(ours.astype(np.float64) - ref))), equal)
    ours64, ref64 = ours.astype(np.float64), ref.astype(np.float64)
    same_pattern = (
        np.array_equal(np.isposinf(ours64), np.isposinf(ref64))
        and np.array_equal(np.isneginf(ours64), np.isneginf(ref64))
        and np.array_equal(np.isnan(ours64), np.isnan(ref64))
    )
    finite = np.isfinite(ours64) & np.isfinite(ref64)
    diff = float(np.max(np.abs(ours64[finite] - ref64[finite]))) if finite.any() else 0.0
    return Comparison(name, diff, same_pattern)
