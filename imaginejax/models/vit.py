"""ViT-B/16 as a pure function: the image encoder of the imagination features.

VLN-Imagine encodes each SDXL imagination with timm's `vit_base_patch16_224` off the shelf and keeps
`forward_features(x)[:, 0]`: the CLS token after the final LayerNorm (eps 1e-6). This module is that
network (pre-LN transformer, exact GELU, learned absolute position embeddings, no dropout at eval),
with importers for timm-named and transformers-named (`ViTModel` / `ViTForImageClassification`)
state dicts; timm itself is never imported.

Params (conventions of imaginejax.models.layers):
  {'patch_embed': {'kernel': (p, p, 3, D), 'bias': (D,)}, 'cls_token': (1, 1, D), 'pos_embed': (1, N + 1, D),
   'blocks': [{'norm1', 'attn': {'qkv': dense (D, 3D), 'proj': dense}, 'norm2', 'mlp': {'fc1', 'fc2'}}, ...],
   'norm': layer_norm}
Images are NHWC float32, already normalised (see imaginejax.imagine.encode.preprocess_image).
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from imaginejax.errors import CheckpointError
from imaginejax.models.layers import dense, gelu, layer_norm, merge_heads, split_heads


@dataclass(frozen=True)
class ViTConfig:
    image_size: int = 224
    patch_size: int = 16
    hidden_size: int = 768
    num_layers: int = 12
    num_heads: int = 12
    mlp_dim: int = 3072
    layer_norm_eps: float = 1e-6  # timm's ViT; transformers' ViTConfig defaults to 1e-12

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2


VIT_B16 = ViTConfig()


def patchify(images: jax.Array, patch_size: int) -> jax.Array:
    """(B, H, W, C) -> (B, N, p * p * C), patches in row-major order, pixels (row, col, channel)."""
    b, h, w, c = images.shape
    x = images.reshape(b, h // patch_size, patch_size, w // patch_size, patch_size, c)
    x = x.transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, (h // patch_size) * (w // patch_size), patch_size * patch_size * c)


def _block(p, x, *, config: ViTConfig):
    eps = config.layer_norm_eps
    h = layer_norm(p["norm1"], x, eps)
    qkv = dense(p["attn"]["qkv"], h)
    q, k, v = jnp.split(qkv, 3, axis=-1)
    q, k, v = (split_heads(t, config.num_heads) for t in (q, k, v))
    scores = jnp.einsum("bnqd,bnkd->bnqk", q, k) / jnp.sqrt(jnp.asarray(q.shape[-1], q.dtype))
    ctx = merge_heads(jnp.einsum("bnqk,bnkd->bnqd", jax.nn.softmax(scores, axis=-1), v))
    x = x + dense(p["attn"]["proj"], ctx)
    h = layer_norm(p["norm2"], x, eps)
    return x + dense(p["mlp"]["fc2"], gelu(dense(p["mlp"]["fc1"], h)))


def vit_forward_features(params, images: jax.Array, *, config: ViTConfig = VIT_B16) -> jax.Array:
    """All tokens after the final LayerNorm, (B, N + 1, D) (timm `forward_features`)."""
    if images.shape[1] != config.image_size or images.shape[2] != config.image_size or images.shape[3] != 3:
        raise ValueError(f"images must be (B, {config.image_size}, {config.image_size}, 3), got {images.shape}")
    kernel = params["patch_embed"]["kernel"]
    x = patchify(images, config.patch_size) @ kernel.reshape(-1, kernel.shape[-1]) + params["patch_embed"]["bias"]
    cls = jnp.broadcast_to(params["cls_token"], (x.shape[0], 1, x.shape[-1]))
    x = jnp.concatenate([cls.astype(x.dtype), x], axis=1) + params["pos_embed"]
    for p in params["blocks"]:
        x = _block(p, x, config=config)
    return layer_norm(params["norm"], x, config.layer_norm_eps)


def vit_cls_features(params, images: jax.Array, *, config: ViTConfig = VIT_B16) -> jax.Array:
    """The imagination feature: CLS token after the final LayerNorm, (B, D)."""
    return vit_forward_features(params, images, config=config)[:, 0]


def init_vit(rng: jax.Array, config: ViTConfig = VIT_B16) -> dict:
    """Random weights N(0, 0.02), LayerNorms at identity; for tests and shape checks.

    Drawn on the host with numpy (seeded from the key): one XLA compile per random tensor shape
    would cost seconds on a CPU for nothing.
    """
    d, m, p = config.hidden_size, config.mlp_dim, config.patch_size
    gen = np.random.default_rng(np.asarray(jax.random.key_data(rng)).ravel().tolist())

    def normal(*shape):
        return jnp.asarray(0.02 * gen.standard_normal(shape, dtype=np.float32))

    def dense_init(din, dout):
        return {"kernel": normal(din, dout), "bias": jnp.zeros((dout,))}

    def ln():
        return {"scale": jnp.ones((d,)), "bias": jnp.zeros((d,))}

    return {
        "patch_embed": {"kernel": normal(p, p, 3, d), "bias": jnp.zeros((d,))},
        "cls_token": normal(1, 1, d),
        "pos_embed": normal(1, config.num_patches + 1, d),
        "blocks": [{"norm1": ln(), "attn": {"qkv": dense_init(d, 3 * d), "proj": dense_init(d, d)}, "norm2": ln(),
                    "mlp": {"fc1": dense_init(d, m), "fc2": dense_init(m, d)}} for _ in range(config.num_layers)],
        "norm": ln(),
    }


# ---------------------------------------------------------------------------------------- importers


def _to_numpy(t) -> np.ndarray:
    if hasattr(t, "detach"):  # torch tensor, without importing torch here
        t = t.detach().cpu().float().numpy()
    return np.asarray(t, dtype=np.float32)


class _Reader:
    """Takes tensors out of a state dict by name, with shape checks and a leftover check."""

    def __init__(self, state_dict: dict, source: str):
        self.sd = {k: v for k, v in state_dict.items()}
        self.used: set[str] = set()
        self.source = source

    def get(self, key: str, shape: tuple) -> np.ndarray:
        if key not in self.sd:
            raise CheckpointError(f"{self.source}: missing tensor {key!r}")
        arr = _to_numpy(self.sd[key])
        if tuple(arr.shape) != tuple(shape):
            raise CheckpointError(f"{self.source}: tensor {key!r} has shape {tuple(arr.shape)}, expected {tuple(shape)}")
        self.used.add(key)
        return arr

    def linear(self, prefix: str, din: int, dout: int) -> dict:
        # torch nn.Linear stores (out, in); our dense kernel is (in, out).
        return {"kernel": self.get(prefix + ".weight", (dout, din)).T, "bias": self.get(prefix + ".bias", (dout,))}

    def norm(self, prefix: str, d: int) -> dict:
        return {"scale": self.get(prefix + ".weight", (d,)), "bias": self.get(prefix + ".bias", (d,))}

    def check_leftovers(self, ignore_prefixes: tuple[str, ...]):
        left = sorted(k for k in self.sd if k not in self.used and not k.startswith(ignore_prefixes))
        if left:
            raise CheckpointError(f"{self.source}: unexpected tensors {left[:8]}{' ...' if len(left) > 8 else ''}")


def _patch_kernel(w: np.ndarray) -> np.ndarray:
    # torch conv weight (D, 3, p, p) -> (p, p, 3, D), matching patchify's (row, col, channel) order.
    return np.transpose(w, (2, 3, 1, 0))


def infer_vit_config(state_dict: dict, *, image_size: int | None = None, num_heads: int | None = None) -> ViTConfig:
    """Config from a timm- or transformers-named state dict.

    The weights do not show the head count: it defaults to hidden / 64 (ViT-S/B/L/H all use 64-d heads).

    The image size comes from the position table ((size / patch)^2 + 1 rows) unless given.
    """
    keys = list(state_dict)
    if "patch_embed.proj.weight" in state_dict:
        w = state_dict["patch_embed.proj.weight"]
        pos = state_dict["pos_embed"]
        layers = 1 + max(int(k.split(".")[1]) for k in keys if k.startswith("blocks."))
        mlp = state_dict["blocks.0.mlp.fc1.weight"].shape[0]
    else:
        prefix, names = _hf_prefix_and_names(state_dict)
        w = state_dict.get(prefix + "embeddings.patch_embeddings.projection.weight")
        if w is None:
            raise CheckpointError("state dict is neither timm- nor transformers-named ViT (no patch embedding)")
        marker = prefix + names["layer"].split("{i}")[0]
        layers = 1 + max(int(k[len(marker):].split(".")[0]) for k in keys if k.startswith(marker))
        mlp = state_dict[prefix + names["layer"].format(i=0) + names["fc1"] + ".weight"].shape[0]
        pos = state_dict[prefix + "embeddings.position_embeddings"]
    d, p = int(w.shape[0]), int(w.shape[-1])
    if image_size is None:
        grid = int(round((int(pos.shape[1]) - 1) ** 0.5))
        if grid * grid + 1 != int(pos.shape[1]):
            raise CheckpointError(f"position table of {pos.shape[1]} rows is not a square grid + CLS")
        image_size = grid * p
    return ViTConfig(image_size=image_size, patch_size=p, hidden_size=d, num_layers=layers,
                     num_heads=num_heads or max(1, d // 64), mlp_dim=int(mlp))


def import_timm_vit(state_dict: dict, config: ViTConfig = VIT_B16, *, source: str = "timm state dict") -> dict:
    """Params from timm `VisionTransformer` names (cls_token, pos_embed, patch_embed.proj, blocks.N.*, norm)."""
    r = _Reader(state_dict, source)
    d, m, p, n = config.hidden_size, config.mlp_dim, config.patch_size, config.num_patches
    params = {
        "patch_embed": {"kernel": _patch_kernel(r.get("patch_embed.proj.weight", (d, 3, p, p))),
                        "bias": r.get("patch_embed.proj.bias", (d,))},
        "cls_token": r.get("cls_token", (1, 1, d)),
        "pos_embed": r.get("pos_embed", (1, n + 1, d)),
        "blocks": [],
        "norm": r.norm("norm", d),
    }
    for i in range(config.num_layers):
        b = f"blocks.{i}."
        params["blocks"].append({
            "norm1": r.norm(b + "norm1", d),
            "attn": {"qkv": r.linear(b + "attn.qkv", d, 3 * d), "proj": r.linear(b + "attn.proj", d, d)},
            "norm2": r.norm(b + "norm2", d),
            "mlp": {"fc1": r.linear(b + "mlp.fc1", d, m), "fc2": r.linear(b + "mlp.fc2", m, d)},
        })
    # The classifier head is not part of forward_features.
    r.check_leftovers(("head.", "fc_norm."))
    return jax.tree_util.tree_map(jnp.asarray, params)


# transformers ViT layer names: the hub checkpoints / transformers 4.x (`encoder.layer.N.attention.attention.query`)
# and transformers 5.x in memory (`layers.N.attention.q_proj`).
_HF_LAYER_NAMES = {
    "v4": {"layer": "encoder.layer.{i}.", "q": "attention.attention.query", "k": "attention.attention.key",
           "v": "attention.attention.value", "o": "attention.output.dense", "fc1": "intermediate.dense",
           "fc2": "output.dense"},
    "v5": {"layer": "layers.{i}.", "q": "attention.q_proj", "k": "attention.k_proj", "v": "attention.v_proj",
           "o": "attention.o_proj", "fc1": "mlp.fc1", "fc2": "mlp.fc2"},
}


def _hf_prefix_and_names(state_dict: dict) -> tuple[str, dict]:
    pre = "vit." if any(k.startswith("vit.") for k in state_dict) else ""
    names = _HF_LAYER_NAMES["v5"] if any(k.startswith(pre + "layers.") for k in state_dict) else _HF_LAYER_NAMES["v4"]
    return pre, names


def import_transformers_vit(state_dict: dict, config: ViTConfig = VIT_B16, *,
                            source: str = "transformers state dict") -> dict:
    """Params from transformers `ViTModel` names (optionally under `vit.` as in ViTForImageClassification)."""
    pre, names = _hf_prefix_and_names(state_dict)
    r = _Reader(state_dict, source)
    d, m, p, n = config.hidden_size, config.mlp_dim, config.patch_size, config.num_patches
    params = {
        "patch_embed": {"kernel": _patch_kernel(r.get(pre + "embeddings.patch_embeddings.projection.weight", (d, 3, p, p))),
                        "bias": r.get(pre + "embeddings.patch_embeddings.projection.bias", (d,))},
        "cls_token": r.get(pre + "embeddings.cls_token", (1, 1, d)),
        "pos_embed": r.get(pre + "embeddings.position_embeddings", (1, n + 1, d)),
        "blocks": [],
        "norm": r.norm(pre + "layernorm", d),
    }
    for i in range(config.num_layers):
        b = pre + names["layer"].format(i=i)
        q, k, v = (r.linear(b + names[x], d, d) for x in ("q", "k", "v"))
        # timm's fused qkv = [q | k | v] along the output axis.
        qkv = {"kernel": np.concatenate([q["kernel"], k["kernel"], v["kernel"]], axis=1),
               "bias": np.concatenate([q["bias"], k["bias"], v["bias"]])}
        params["blocks"].append({
            "norm1": r.norm(b + "layernorm_before", d),
            "attn": {"qkv": qkv, "proj": r.linear(b + names["o"], d, d)},
            "norm2": r.norm(b + "layernorm_after", d),
            "mlp": {"fc1": r.linear(b + names["fc1"], d, m), "fc2": r.linear(b + names["fc2"], m, d)},
        })
    r.check_leftovers((pre + "pooler.", "classifier."))
    return jax.tree_util.tree_map(jnp.asarray, params)


def import_vit(state_dict: dict, config: ViTConfig | None = None, *, source: str = "state dict") -> tuple[dict, ViTConfig]:
    """Either naming scheme; returns (params, config)."""
    config = config or infer_vit_config(state_dict)
    if "patch_embed.proj.weight" in state_dict:
        return import_timm_vit(state_dict, config, source=source), config
    return import_transformers_vit(state_dict, config, source=source), config
