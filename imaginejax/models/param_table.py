"""A model's parameters, defined once: one table row per tensor.

A row (`Tensor`) says where the tensor lives in the params pytree (`target`), its name and shape in the
original PyTorch state dict (`source`, `shape`), how the two layouts map onto each other (`transform`)
and how it starts (`init`). Everything else is derived from the table, so adding a tensor to a model is
one row in the model's `param_table(config)`:

  * random init          `init_params(rng, table)` (each tensor from its own key, folded from its path, so
                         adding or removing a row leaves every other tensor's init unchanged);
  * shapes               `param_shapes(table)` (jax.ShapeDtypeStruct leaves; nothing computed) and the
                         params-tree check `check_params`;
  * the PyTorch name map  imaginejax.checkpoints_convert.table applies the same rows to a state dict
                         (import: every missing, unexpected, mis-shaped or non-finite tensor in one
                         error) and back (export), exactly invertibly.

Transforms:
  copy       the tensor as is (embeddings, LayerNorm, biases)
  transpose  a torch Linear weight (out, in) -> kernel (in, out)
  Packed     one slice along axis 0 of a packed tensor (torch MultiheadAttention in_proj q/k/v),
             optionally transposed; export concatenates the parts again.

The builders (`linear`, `layer_norm`, `embedding`, `bert_layer`, ...) return the rows of one torch
module; a model's table is a list of their outputs.
"""
from __future__ import annotations

import dataclasses
import zlib
from typing import Any, Iterable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from imaginejax.errors import CheckpointError

Path = tuple[Any, ...]
HF_INIT_STD = 0.02   # BertPreTrainedModel._init_weights: Linear / Embedding weights N(0, 0.02)


@dataclasses.dataclass(frozen=True)
class Packed:
    """Slice `index` of `count` equal parts along axis 0 of the source tensor."""

    index: int
    count: int
    transpose: bool


@dataclasses.dataclass(frozen=True)
class Init:
    """How a tensor starts: 'normal' N(0, scale), 'uniform' U(-scale, scale), 'zeros', 'ones';
    `zero_rows` are set to 0 after sampling (an embedding's padding_idx row)."""

    kind: str = "normal"
    scale: float = HF_INIT_STD
    zero_rows: tuple[int, ...] = ()


NORMAL = Init("normal")
ZEROS = Init("zeros", 0.0)
ONES = Init("ones", 0.0)


@dataclasses.dataclass(frozen=True)
class Tensor:
    source: str                       # tensor name in the original state dict (no `vln_bert.` prefix)
    target: Path                      # path in the params pytree (dict keys / list indices)
    shape: tuple[int, ...]            # the SOURCE shape
    transform: str | Packed = "copy"  # 'copy' | 'transpose' | Packed
    init: Init = NORMAL

    @property
    def param_shape(self) -> tuple[int, ...]:
        """The shape of the params leaf (the target)."""
        t = self.transform
        if t == "copy":
            return tuple(self.shape)
        if t == "transpose":
            return tuple(reversed(self.shape))
        if isinstance(t, Packed):
            part = (self.shape[0] // t.count, *self.shape[1:])
            return tuple(reversed(part)) if t.transpose else part
        raise ValueError(f"unknown transform {t!r}")

    @property
    def name(self) -> str:
        return path_name(self.target)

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


Table = Sequence[Tensor]


def path_name(path: Path) -> str:
    """'a/b/0/kernel': the name the train loop, the optimizer patterns and the errors use."""
    return "/".join(str(k) for k in path)


# ----------------------------------------------------------------------------- builders (one torch module each)


def linear(source: str, target: Path, d_in: int, d_out: int, *, bias: bool = True,
           init: Init = NORMAL, bias_init: Init = ZEROS) -> list[Tensor]:
    rows = [Tensor(f"{source}.weight", target + ("kernel",), (d_out, d_in), "transpose", init)]
    if bias:
        rows.append(Tensor(f"{source}.bias", target + ("bias",), (d_out,), "copy", bias_init))
    return rows


def torch_default_linear(source: str, target: Path, d_in: int, d_out: int) -> list[Tensor]:
    """A plain torch.nn.Linear's own init (weight and bias U(-1/sqrt(d_in), 1/sqrt(d_in)))."""
    bound = Init("uniform", float(1.0 / np.sqrt(d_in)))
    return linear(source, target, d_in, d_out, init=bound, bias_init=bound)


def layer_norm(source: str, target: Path, d: int) -> list[Tensor]:
    return [
        Tensor(f"{source}.weight", target + ("scale",), (d,), "copy", ONES),
        Tensor(f"{source}.bias", target + ("bias",), (d,), "copy", ZEROS),
    ]


def embedding(source: str, target: Path, n: int, d: int, *, padding_idx: int | None = None) -> list[Tensor]:
    init = NORMAL if padding_idx is None else Init("normal", HF_INIT_STD, (padding_idx,))
    return [Tensor(f"{source}.weight", target + ("embedding",), (n, d), "copy", init)]


def bert_attention(source_self: str, source_out: str, target: Path, hidden: int, ctx: int | None = None) -> list[Tensor]:
    """HF BertSelfAttention (query/key/value) + BertSelfOutput (dense + LayerNorm)."""
    ctx = hidden if ctx is None else ctx
    return [
        *linear(f"{source_self}.query", target + ("query",), hidden, hidden),
        *linear(f"{source_self}.key", target + ("key",), ctx, hidden),
        *linear(f"{source_self}.value", target + ("value",), ctx, hidden),
        *linear(f"{source_out}.dense", target + ("output",), hidden, hidden),
        *layer_norm(f"{source_out}.LayerNorm", target + ("output_norm",), hidden),
    ]


def bert_ffn(source_inter: str, source_out: str, target: Path, hidden: int, intermediate: int) -> list[Tensor]:
    return [
        *linear(f"{source_inter}.dense", target + ("intermediate",), hidden, intermediate),
        *linear(f"{source_out}.dense", target + ("output",), intermediate, hidden),
        *layer_norm(f"{source_out}.LayerNorm", target + ("output_norm",), hidden),
    ]


def bert_layer(source: str, target: Path, hidden: int, intermediate: int) -> list[Tensor]:
    return [
        *bert_attention(f"{source}.attention.self", f"{source}.attention.output", target + ("attention",), hidden),
        *bert_ffn(f"{source}.intermediate", f"{source}.output", target + ("ffn",), hidden, intermediate),
    ]


def bert_embeddings(source: str, target: Path, vocab: int, positions: int, token_types: int, hidden: int,
                    *, padding_idx: int | None = None) -> list[Tensor]:
    """HF BertEmbeddings: word + position + token type embeddings, LayerNorm."""
    return [
        *embedding(f"{source}.word_embeddings", target + ("word",), vocab, hidden, padding_idx=padding_idx),
        *embedding(f"{source}.position_embeddings", target + ("position",), positions, hidden),
        *embedding(f"{source}.token_type_embeddings", target + ("token_type",), token_types, hidden),
        *layer_norm(f"{source}.LayerNorm", target + ("norm",), hidden),
    ]


def torch_mha(source: str, target: Path, hidden: int) -> list[Tensor]:
    """torch.nn.MultiheadAttention with packed in_proj (q, k, v order) -> query/key/value/out."""
    rows = []
    for i, name in enumerate(("query", "key", "value")):
        rows.append(Tensor(f"{source}.in_proj_weight", target + (name, "kernel"), (3 * hidden, hidden),
                           Packed(i, 3, True), NORMAL))
        rows.append(Tensor(f"{source}.in_proj_bias", target + (name, "bias"), (3 * hidden,),
                           Packed(i, 3, False), ZEROS))
    rows += linear(f"{source}.out_proj", target + ("out",), hidden, hidden)
    return rows


def classification_head(source: str, target: Path, d_in: int, hidden: int) -> list[Tensor]:
    """ClsPrediction `net` = [0] Linear, [1] ReLU, [2] LayerNorm, [3] Linear(H, 1)."""
    return [
        *linear(f"{source}.net.0", target + ("dense",), d_in, hidden),
        *layer_norm(f"{source}.net.2", target + ("norm",), hidden),
        *linear(f"{source}.net.3", target + ("out",), hidden, 1),
    ]


# ----------------------------------------------------------------------------- pytree paths


def set_path(tree: dict, path: Path, value: Any) -> None:
    """tree[path] = value, creating dicts (str keys) and lists (int keys) on the way."""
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


def get_path(tree: Any, path: Path) -> Any:
    node = tree
    for key in path:
        node = node[key]
    return node


def flatten_params(params: Any, prefix: Path = ()) -> Iterable[tuple[Path, Any]]:
    if isinstance(params, dict):
        for k, v in params.items():
            yield from flatten_params(v, prefix + (k,))
    elif isinstance(params, (list, tuple)):
        for i, v in enumerate(params):
            yield from flatten_params(v, prefix + (i,))
    else:
        yield prefix, params


def build_tree(table: Table, leaf) -> dict:
    """The params pytree with `leaf(row)` at each row's target."""
    tree: dict = {}
    for row in table:
        set_path(tree, row.target, leaf(row))
    return tree


# ----------------------------------------------------------------------------- derived: init, shapes, checks


def tensor_key(rng: jax.Array, row: Tensor) -> jax.Array:
    """The row's own random key: `rng` folded with a hash of its params path."""
    return jax.random.fold_in(rng, zlib.crc32(row.name.encode()) & 0x7FFFFFFF)


def draw_tensor(row: Tensor, normal, uniform, xp=jnp, dtype=jnp.float32):
    """The row's init with the given samplers: ``normal(shape)`` (standard normal) and ``uniform(shape,
    low, high)``; ``xp`` the array module (jax.numpy, or numpy for host-side random weights of the same
    distributions). Zeros / ones draw nothing; the init's ``zero_rows`` are set to 0 after the draw."""
    shape, init = row.param_shape, row.init
    if init.kind == "zeros":
        return xp.zeros(shape, dtype)
    if init.kind == "ones":
        return xp.ones(shape, dtype)
    if init.kind == "normal":
        x = init.scale * normal(shape)
    elif init.kind == "uniform":
        x = uniform(shape, -init.scale, init.scale)
    else:
        raise ValueError(f"{row.name}: unknown init {init.kind!r}")
    x = xp.asarray(x, dtype)
    if init.zero_rows:
        zero = xp.isin(xp.arange(shape[0]), xp.asarray(init.zero_rows)).reshape((shape[0],) + (1,) * (len(shape) - 1))
        x = xp.where(zero, xp.zeros((), dtype), x)
    return x


def init_tensor(rng: jax.Array, row: Tensor, dtype=jnp.float32) -> jax.Array:
    """The row's random init from its own key (``tensor_key``)."""
    return draw_tensor(row, lambda shape: jax.random.normal(tensor_key(rng, row), shape, dtype),
                       lambda shape, low, high: jax.random.uniform(tensor_key(rng, row), shape, dtype, low, high),
                       jnp, dtype)


def init_params(rng: jax.Array, table: Table) -> dict:
    """Random params of a table (traceable: works under jit / eval_shape)."""
    check_table(table)
    return build_tree(table, lambda row: init_tensor(rng, row))


def param_shapes(table: Table, dtype=jnp.float32) -> dict:
    """The params pytree's shapes (jax.ShapeDtypeStruct leaves), computing nothing."""
    return build_tree(table, lambda row: jax.ShapeDtypeStruct(row.param_shape, dtype))


def check_table(table: Table) -> None:
    """Each params path defined once (a duplicate is a bug of the table, not of user input)."""
    seen: dict[str, str] = {}
    for row in table:
        if row.name in seen:
            raise ValueError(f"param table: {row.name} defined twice ({seen[row.name]}, {row.source})")
        seen[row.name] = row.source


def check_params(params: Any, table: Table, *, what: str) -> None:
    """Raise ONE CheckpointError listing every leaf of `params` the table lacks, every row `params`
    lacks and every shape that differs."""
    leaves = {path_name(p): np.shape(v) for p, v in flatten_params(params)}
    rows = {row.name: row.param_shape for row in table}
    missing = sorted(set(rows) - set(leaves))
    unexpected = sorted(set(leaves) - set(rows))
    misshaped = sorted(f"{n}: expected {list(rows[n])}, got {list(leaves[n])}"
                       for n in set(rows) & set(leaves) if tuple(leaves[n]) != tuple(rows[n]))
    if missing or unexpected or misshaped:
        lines = [f"{what}: the parameters do not fit the model"]
        for title, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped)):
            if items:
                lines.append(f"  {len(items)} {title} parameter(s):")
                lines += [f"    {x}" for x in items]
        raise CheckpointError("\n".join(lines))
