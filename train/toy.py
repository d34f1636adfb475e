"""A toy problem with DUET-Imagine's parameter layout, for exercising the train loop in seconds.

Each example is a variable-length sequence of view-like features `x` (L, F) with a mask, one
"imagination" feature `z` (F,) and a regression target `y`. The model has the top-level parameter names
the three-stage schedule groups by: `imagination_mlp` and `imagination_type_embedding` (the new parts)
and a base (`encoder`, `head`):

    h = mean over valid steps of tanh(dropout(x @ encoder.kernel + encoder.bias))
    g = z @ imagination_mlp.fc1.kernel + imagination_type_embedding.embedding[0]
    prediction = (h + g) @ head.kernel + head.bias

loss = mse + 0.1 * alignment, alignment = mean (h - g)^2 (a stand-in for the imagination alignment
loss). Examples are bucketed by padded length (4 or 8), as episodes are bucketed by their shapes.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from imaginejax.models.layers import dropout as keyed_dropout
from imaginejax.train.loop import BucketedBatches

FEATURES = 6
HIDDEN = 8
BUCKETS = (4, 8)


def init_toy(rng: jax.Array, features: int = FEATURES, hidden: int = HIDDEN) -> dict:
    """N(0, 0.02) weights, zero biases (the HF BERT init the DUET models use)."""
    r1, r2, r3, r4 = jax.random.split(rng, 4)
    normal = lambda r, shape: 0.02 * jax.random.normal(r, shape, jnp.float32)  # noqa: E731
    return {
        "encoder": {"kernel": normal(r1, (features, hidden)), "bias": jnp.zeros((hidden,), jnp.float32)},
        "head": {"kernel": normal(r2, (hidden, 1)), "bias": jnp.zeros((1,), jnp.float32)},
        "imagination_mlp": {"fc1": {"kernel": normal(r3, (features, hidden))}},
        "imagination_type_embedding": {"embedding": normal(r4, (1, hidden))},
    }


def toy_loss(params, batch, rng, *, dropout: float = 0.1):
    """(loss, {'mse', 'alignment'}) of a batch {'x' (B, L, F), 'mask' (B, L), 'z' (B, F), 'y' (B,)}."""
    x, mask = batch["x"], batch["mask"]
    pre = x @ params["encoder"]["kernel"] + params["encoder"]["bias"]
    if dropout > 0:
        # the models' own dropout (a keyed counter hash): threefry's bits would be most of this
        # program's compile time
        pre = keyed_dropout(pre, dropout, rng).astype(pre.dtype)
    m = mask[..., None].astype(pre.dtype)
    h = jnp.sum(jnp.tanh(pre) * m, axis=1) / jnp.maximum(jnp.sum(m, axis=1), 1.0)
    g = batch["z"] @ params["imagination_mlp"]["fc1"]["kernel"] + params["imagination_type_embedding"]["embedding"][0]
    prediction = ((h + g) @ params["head"]["kernel"])[:, 0] + params["head"]["bias"][0]
    mse = jnp.mean(jnp.square(prediction.astype(jnp.float32) - batch["y"].astype(jnp.float32)))
    alignment = jnp.mean(jnp.square((h - g).astype(jnp.float32)))
    loss = mse + 0.1 * alignment
    return loss, {"mse": mse, "alignment": alignment}


def toy_examples(num_examples: int = 48, seed: int = 1234, features: int = FEATURES) -> list[dict]:
    """Deterministic synthetic examples with lengths 2..8."""
    rng = np.random.default_rng(seed)
    w = rng.normal(size=features)
    examples = []
    for _ in range(num_examples):
        length = int(rng.integers(2, 9))
        x = rng.normal(size=(length, features)).astype(np.float32)
        z = rng.normal(size=features).astype(np.float32)
        y = np.float32(np.tanh(x @ w).mean() + 0.5 * np.tanh(z @ w))
        examples.append({"x": x, "z": z, "y": y})
    return examples


def bucket_length(length: int) -> int:
    for b in BUCKETS:
        if length <= b:
            return b
    raise ValueError(f"toy example of length {length} exceeds the largest bucket {BUCKETS[-1]}")


def toy_batches(examples: list[dict], batch_size: int) -> BucketedBatches:
    """`BucketedBatches` over the examples, padded per bucket."""

    def make_batch(indices):
        items = [examples[i] for i in indices]
        width = bucket_length(max(len(e["x"]) for e in items))
        x = np.zeros((len(items), width, items[0]["x"].shape[1]), np.float32)
        mask = np.zeros((len(items), width), bool)
        for k, e in enumerate(items):
            x[k, :len(e["x"])] = e["x"]
            mask[k, :len(e["x"])] = True
        return {"x": x, "mask": mask, "z": np.stack([e["z"] for e in items]),
                "y": np.asarray([e["y"] for e in items], np.float32)}

    return BucketedBatches(len(examples), batch_size, make_batch,
                           bucket_of=lambda i: bucket_length(len(examples[i]["x"])))


def toy_eval_fn(examples: list[dict], split: str = "val_unseen"):
    """A validation stand-in with the evaluator's metric names: 'sr' and 'spl' rise as the mse falls."""

    data = toy_batches(examples, len(examples))
    batches = [data.make_batch(np.asarray([i for i in range(len(examples))
                                           if bucket_length(len(examples[i]["x"])) == b]))
               for b in BUCKETS if any(bucket_length(len(e["x"])) == b for e in examples)]
    loss = jax.jit(lambda p, b: toy_loss(p, b, jax.random.key(0), dropout=0.0)[1]["mse"])

    def eval_fn(params, iteration):
        mse = float(np.mean([float(loss(params, b)) for b in batches]))
        return {split: {"sr": 100.0 / (1.0 + mse), "spl": 90.0 / (1.0 + mse), "mse": mse}}

    return eval_fn
