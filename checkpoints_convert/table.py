"""Declarative conversion tables: source tensor name -> target params path + transform.

A table is a list of `Rule`s built from a model config. Applying a table is strict: every
missing, unexpected, mis-shaped or non-float tensor and every tensor holding NaN / Inf is collected
and reported in ONE `CheckpointError`.
Every transform is exactly invertible, so JAX -> PyTorch -> JAX is bit-exact.

Transforms:
  copy       the tensor as is (embeddings, LayerNorm, biases)
  transpose  a torch Linear weight (out, in) -> kernel (in, out)
  Packed     one slice along axis 0 of a packed tensor (torch MultiheadAttention in_proj q/k/v),
             optionally transposed; export concatenates the parts again.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from imaginejax.errors import CheckpointError

Path = tuple[Any, ...]


@dataclasses.dataclass(frozen=True)
class Packed:
    """Slice `index` of `count` equal parts along axis 0 of the source tensor."""

    index: int
    count: int
    transpose: bool


@dataclasses.dataclass(frozen=True)
class Rule:
    source: str                    # tensor name in the source state dict (no prefix)
    target: Path                   # path in the params pytree (dict keys / list indices)
    shape: tuple[int, ...]         # expected SOURCE shape
    transform: str | Packed = "copy"  # 'copy' | 'transpose' | Packed

    def to_target(self, tensor: np.ndarray) -> np.ndarray:
        t = self.transform
        if t == "copy":
            return np.array(tensor, copy=True)
        if t == "transpose":
            return np.ascontiguousarray(tensor.T)
        if isinstance(t, Packed):
            n = tensor.shape[0] // t.count
            part = tensor[t.index * n : (t.index + 1) * n]
            return np.ascontiguousarray(part.T if t.transpose else part)
        raise ValueError(f"unknown transform {t!r}")

    def to_source_part(self, array: np.ndarray) -> np.ndarray:
        t = self.transform
        if t == "copy":
            return np.array(array, copy=True)
        if t == "transpose" or (isinstance(t, Packed) and t.transpose):
            return np.ascontiguousarray(array.T)
        return np.array(array, copy=True)


# ----------------------------------------------------------------------------- rule builders


def linear(source: str, target: Path, d_in: int, d_out: int, *, bias: bool = True) -> list[Rule]:
    rules = [Rule(f"{source}.weight", target + ("kernel",), (d_out, d_in), "transpose")]
    if bias:
        rules.append(Rule(f"{source}.bias", target + ("bias",), (d_out,)))
    return rules


def layer_norm(source: str, target: Path, d: int) -> list[Rule]:
    return [
        Rule(f"{source}.weight", target + ("scale",), (d,)),
        Rule(f"{source}.bias", target + ("bias",), (d,)),
    ]


def embedding(source: str, target: Path, n: int, d: int) -> list[Rule]:
    return [Rule(f"{source}.weight", target + ("embedding",), (n, d))]


def bert_attention(source_self: str, source_out: str, target: Path, hidden: int, ctx: int | None = None) -> list[Rule]:
    """HF BertSelfAttention (query/key/value) + BertSelfOutput (dense + LayerNorm)."""
    ctx = hidden if ctx is None else ctx
    return [
        *linear(f"{source_self}.query", target + ("query",), hidden, hidden),
        *linear(f"{source_self}.key", target + ("key",), ctx, hidden),
        *linear(f"{source_self}.value", target + ("value",), ctx, hidden),
        *linear(f"{source_out}.dense", target + ("output",), hidden, hidden),
        *layer_norm(f"{source_out}.LayerNorm", target + ("output_norm",), hidden),
    ]


def bert_ffn(source_inter: str, source_out: str, target: Path, hidden: int, intermediate: int) -> list[Rule]:
    return [
        *linear(f"{source_inter}.dense", target + ("intermediate",), hidden, intermediate),
        *linear(f"{source_out}.dense", target + ("output",), intermediate, hidden),
        *layer_norm(f"{source_out}.LayerNorm", target + ("output_norm",), hidden),
    ]


def bert_layer(source: str, target: Path, hidden: int, intermediate: int) -> list[Rule]:
    return [
        *bert_attention(f"{source}.attention.self", f"{source}.attention.output", target + ("attention",), hidden),
        *bert_ffn(f"{source}.intermediate", f"{source}.output", target + ("ffn",), hidden, intermediate),
    ]


def torch_mha(source: str, target: Path, hidden: int) -> list[Rule]:
    """torch.nn.MultiheadAttention with packed in_proj (q, k, v order) -> query/key/value/out."""
    rules = []
    for i, name in enumerate(("query", "key", "value")):
        rules.append(Rule(f"{source}.in_proj_weight", target + (name, "kernel"), (3 * hidden, hidden), Packed(i, 3, True)))
        rules.append(Rule(f"{source}.in_proj_bias", target + (name, "bias"), (3 * hidden,), Packed(i, 3, False)))
    rules += linear(f"{source}.out_proj", target + ("out",), hidden, hidden)
    return rules


def classification_head(source: str, target: Path, d_in: int, hidden: int) -> list[Rule]:
    """ClsPrediction `net` = [0] Linear, [1] ReLU, [2] LayerNorm, [3] Linear(H, 1)."""
    return [
        *linear(f"{source}.net.0", target + ("dense",), d_in, hidden),
        *layer_norm(f"{source}.net.2", target + ("norm",), hidden),
        *linear(f"{source}.net.3", target + ("out",), hidden, 1),
    ]


# ----------------------------------------------------------------------------- applying


def _set_path(tree: dict, path: Path, value: Any) -> None:
    node = tree
    for key, nxt in zip(path[:-1], path[1:]):
        if isinstance(node, list):
            while len(node) <= key:
                node.append(None)
            if node[key] is None:
                node[key] = [] if isinstance(nxt, int) else {}
            node = node[key]
        else:
            node = node.setdefault(key, [] if isinstance(nxt, int) else {})
    last = path[-1]
    if isinstance(node, list):
        while len(node) <= last:
            node.append(None)
        node[last] = value
    else:
        node[last] = value


def get_path(tree: Any, path: Path) -> Any:
    node = tree
    for key in path:
        node = node[key]
    return node


def check_state_dict(state_dict: Mapping[str, Any], rules: Sequence[Rule], *, what: str) -> None:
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


def import_tensors(state_dict: Mapping[str, np.ndarray], rules: Sequence[Rule], *, what: str) -> dict:
    """Apply `rules` to a (prefix-free) numpy state dict; returns the params pytree."""
    check_state_dict(state_dict, rules, what=what)
    params: dict = {}
    for r in rules:
        _set_path(params, r.target, r.to_target(np.asarray(state_dict[r.source])))
    return params


def export_tensors(params: Any, rules: Sequence[Rule]) -> dict[str, np.ndarray]:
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


def flatten_params(params: Any, prefix: Path = ()) -> Iterable[tuple[Path, Any]]:
    if isinstance(params, dict):
        for k, v in params.items():
            yield from flatten_params(v, prefix + (k,))
    elif isinstance(params, (list, tuple)):
        for i, v in enumerate(params):
            yield from flatten_params(v, prefix + (i,))
    else:
        yield prefix, params
