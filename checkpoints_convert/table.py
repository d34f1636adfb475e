"""Applying a model's parameter table to a PyTorch state dict, and back.

The tables themselves are defined with the models (`imaginejax.models.param_table`: one row per tensor,
source name -> params path + transform + init; e.g. `imaginejax.models.duet.param_table(config)`).
Applying a table is strict: every missing, unexpected, mis-shaped or non-float tensor and every tensor
holding NaN / Inf is collected and reported in ONE `CheckpointError`. Every transform is exactly
invertible, so JAX -> PyTorch -> JAX is bit-exact.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from imaginejax.errors import CheckpointError
from imaginejax.models.param_table import Packed, Tensor, get_path, set_path


def check_state_dict(state_dict: Mapping[str, Any], rules: Sequence[Tensor], *, what: str) -> None:
    """Raise ONE CheckpointError listing every missing, unexpected, mis-shaped, non-float and
    non-finite tensor."""
    expected = {}
    for r in rules:
        expected.setdefault(r.source, r.shape)
    missing = sorted(set(expected) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(expected))
    misshaped = sorted(
        f"{k}: expected {list(expected[k])}, got {list(np.shape(state_dict[k]))}"
        for k in set(expected) & set(state_dict)
        if tuple(np.shape(state_dict[k])) != tuple(expected[k])
    )
    # Every tensor of the tables is a float weight: an integer / bool tensor or a NaN / Inf value
    # means a corrupt or foreign file, which would otherwise load and navigate wrongly.
    non_float, non_finite = [], []
    for k in sorted(set(expected) & set(state_dict)):
        a = np.asarray(state_dict[k])
        if not np.issubdtype(a.dtype, np.floating):
            non_float.append(f"{k}: dtype {a.dtype}")
        elif not np.isfinite(a).all():
            n_nan, n_inf = int(np.isnan(a).sum()), int(np.isinf(a).sum())
            non_finite.append(f"{k}: {n_nan} NaN, {n_inf} Inf of {a.size} values")
    if missing or unexpected or misshaped or non_float or non_finite:
        lines = [f"{what}: the checkpoint does not fit the model (layout, dtypes or values)"]
        for title, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped),
                             ("non-float", non_float), ("non-finite", non_finite)):
            if items:
                lines.append(f"  {len(items)} {title} tensor(s):")
                lines += [f"    {x}" for x in items]
        raise CheckpointError("\n".join(lines))


def import_tensors(state_dict: Mapping[str, np.ndarray], rules: Sequence[Tensor], *, what: str) -> dict:
    """Apply `rules` to a (prefix-free) numpy state dict; returns the params pytree."""
    check_state_dict(state_dict, rules, what=what)
    params: dict = {}
    for r in rules:
        set_path(params, r.target, r.to_target(np.asarray(state_dict[r.source])))
    return params


def export_tensors(params: Any, rules: Sequence[Tensor]) -> dict[str, np.ndarray]:
    """Inverse of `import_tensors`: params pytree -> numpy state dict in the source layout."""
    parts: dict[str, list[tuple[int, np.ndarray]]] = {}
    out: dict[str, np.ndarray] = {}
    for r in rules:
        try:
            array = np.asarray(get_path(params, r.target))
        except (KeyError, IndexError, TypeError) as exc:
            raise CheckpointError(f"params tree has no {'/'.join(map(str, r.target))} (for {r.source})") from exc
        if isinstance(r.transform, Packed):
            parts.setdefault(r.source, []).append((r.transform.index, r.to_source_part(array)))
        else:
            out[r.source] = r.to_source_part(array)
    for source, items in parts.items():
        out[source] = np.concatenate([a for _, a in sorted(items, key=lambda t: t[0])], axis=0)
    for r in rules:
        if tuple(out[r.source].shape) != tuple(r.shape):
            raise CheckpointError(f"exported {r.source} has shape {out[r.source].shape}, expected {r.shape}")
    return out
