"""ViT-B/16 (timm vit_base_patch16_224 forward_features CLS) against transformers' ViTModel."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from imaginejax.errors import CheckpointError
from imaginejax.models.vit import (ViTConfig, import_transformers_vit, import_vit,
                                   infer_vit_config, init_vit, vit_cls_features, vit_forward_features)

TINY = ViTConfig(image_size=32, patch_size=8, hidden_size=48, num_layers=2, num_heads=4, mlp_dim=96)


def hf_vit(cfg: ViTConfig, seed=0):
    from transformers import ViTConfig as HFConfig, ViTModel
    torch.manual_seed(seed)
    hf_cfg = HFConfig(image_size=cfg.image_size, patch_size=cfg.patch_size, hidden_size=cfg.hidden_size,
                      num_hidden_layers=cfg.num_layers, num_attention_heads=cfg.num_heads,
                      intermediate_size=cfg.mlp_dim, hidden_act="gelu", layer_norm_eps=cfg.layer_norm_eps,
                      qkv_bias=True)
    model = ViTModel(hf_cfg, add_pooling_layer=False).eval()
    # Random non-trivial LayerNorm params and biases (HF initialises them to 1 / 0).
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.dim() == 1:
                p.add_(0.1 * torch.randn_like(p))
    return model


def timm_names(sd: dict, layers: int) -> dict:
    """Rename a transformers ViTModel state dict to timm's VisionTransformer names."""
    out = {"cls_token": sd["embeddings.cls_token"], "pos_embed": sd["embeddings.position_embeddings"],
           "patch_embed.proj.weight": sd["embeddings.patch_embeddings.projection.weight"],
           "patch_embed.proj.bias": sd["embeddings.patch_embeddings.projection.bias"],
           "norm.weight": sd["layernorm.weight"], "norm.bias": sd["layernorm.bias"],
           "head.weight": torch.zeros(10, sd["layernorm.weight"].shape[0]), "head.bias": torch.zeros(10)}
    for i in range(layers):
        h = f"layers.{i}."
        t = f"blocks.{i}."
        for kind in ("weight", "bias"):
            out[t + f"attn.qkv.{kind}"] = torch.cat([sd[h + f"attention.{n}_proj.{kind}"] for n in "qkv"])
            out[t + f"attn.proj.{kind}"] = sd[h + f"attention.o_proj.{kind}"]
            out[t + f"norm1.{kind}"] = sd[h + f"layernorm_before.{kind}"]
            out[t + f"norm2.{kind}"] = sd[h + f"layernorm_after.{kind}"]
            out[t + f"mlp.fc1.{kind}"] = sd[h + f"mlp.fc1.{kind}"]
            out[t + f"mlp.fc2.{kind}"] = sd[h + f"mlp.fc2.{kind}"]
    return out


def v4_names(sd: dict) -> dict:
    """transformers 5.x in-memory names -> the hub checkpoint (4.x) names."""
    ren = {"attention.q_proj": "attention.attention.query", "attention.k_proj": "attention.attention.key",
           "attention.v_proj": "attention.attention.value", "attention.o_proj": "attention.output.dense",
           "mlp.fc1": "intermediate.dense", "mlp.fc2": "output.dense"}
    out = {}
    for k, v in sd.items():
        if k.startswith("layers."):
            _, i, rest = k.split(".", 2)
            for a, b in ren.items():
                if rest.startswith(a):
                    rest = b + rest[len(a):]
            k = f"encoder.layer.{i}.{rest}"
        out[k] = v
    return out


@pytest.fixture(scope="module")
def tiny():
    model = hf_vit(TINY)
    rng = np.random.default_rng(0)
    images = rng.standard_normal((3, TINY.image_size, TINY.image_size, 3)).astype(np.float32)
    with torch.no_grad():
        ref = model(pixel_values=torch.from_numpy(images).permute(0, 3, 1, 2)).last_hidden_state.numpy()
    return model, images, ref


def test_transformers_import_matches_vitmodel(tiny):
    model, images, ref = tiny
    params = import_transformers_vit(model.state_dict(), TINY)
    out = np.asarray(jax.jit(lambda p, x: vit_forward_features(p, x, config=TINY))(params, images))
    assert out.shape == ref.shape == (3, TINY.num_patches + 1, TINY.hidden_size)
    assert np.abs(out - ref).max() < 1e-4
    cls = np.asarray(jax.jit(lambda p, x: vit_cls_features(p, x, config=TINY))(params, images))
    assert np.abs(cls - ref[:, 0]).max() < 1e-4


def test_timm_names_import_identically(tiny):
    model, images, ref = tiny
    sd = model.state_dict()
    p_hf = import_transformers_vit(sd, TINY)
    timm_sd = timm_names(sd, TINY.num_layers)
    assert infer_vit_config(timm_sd, num_heads=4) == TINY
    p_timm, cfg = import_vit(timm_sd, TINY)
    assert cfg == TINY
    for a, b in zip(jax.tree_util.tree_leaves(p_hf), jax.tree_util.tree_leaves(p_timm)):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    out = np.asarray(jax.jit(lambda p, x: vit_cls_features(p, x, config=TINY))(p_timm, images))
    assert np.abs(out - ref[:, 0]).max() < 1e-4
    # ViTForImageClassification-style "vit." prefix
    prefixed = {"vit." + k: v for k, v in sd.items()}
    prefixed["classifier.weight"] = torch.zeros(5, TINY.hidden_size)
    assert infer_vit_config(prefixed, num_heads=4) == TINY
    p2 = import_transformers_vit(prefixed, TINY)
    assert np.array_equal(np.asarray(p2["pos_embed"]), np.asarray(p_hf["pos_embed"]))
    # hub-checkpoint (transformers 4.x) names
    old = v4_names(sd)
    assert "encoder.layer.1.attention.attention.query.weight" in old
    assert infer_vit_config(old, num_heads=4) == TINY
    p3 = import_transformers_vit(old, TINY)
    for a, b in zip(jax.tree_util.tree_leaves(p_hf), jax.tree_util.tree_leaves(p3)):
        assert np.array_equal(np.asarray(a), np.asarray(b))


def test_bad_state_dicts(tiny):
    model, _, _ = tiny
    sd = dict(model.state_dict())
    missing = {k: v for k, v in sd.items() if k != "layernorm.bias"}
    with pytest.raises(CheckpointError, match="missing tensor 'layernorm.bias'"):
        import_transformers_vit(missing, TINY)
    wrong = dict(sd)
    wrong["embeddings.cls_token"] = torch.zeros(1, 2, TINY.hidden_size)
    with pytest.raises(CheckpointError, match="embeddings.cls_token.*shape"):
        import_transformers_vit(wrong, TINY)
    extra = dict(sd)
    extra["layers.9.foo"] = torch.zeros(1)
    with pytest.raises(CheckpointError, match="unexpected tensors"):
        import_transformers_vit(extra, TINY)


def test_init_shapes():
    params = init_vit(jax.random.PRNGKey(0), TINY)
    again = init_vit(jax.random.PRNGKey(0), TINY)
    assert np.array_equal(np.asarray(params["pos_embed"]), np.asarray(again["pos_embed"]))
    assert params["blocks"][1]["attn"]["qkv"]["kernel"].shape == (48, 144)
    out = jax.jit(lambda p, x: vit_cls_features(p, x, config=TINY))(params, jnp.zeros((2, 32, 32, 3)))
    assert out.shape == (2, 48) and bool(jnp.all(jnp.isfinite(out)))


@pytest.mark.slow
def test_full_size_vit_b16_matches_vitmodel():
    from imaginejax.models.vit import VIT_B16
    model = hf_vit(VIT_B16, seed=1)
    images = np.random.default_rng(1).standard_normal((1, 224, 224, 3)).astype(np.float32)
    with torch.no_grad():
        ref = model(pixel_values=torch.from_numpy(images).permute(0, 3, 1, 2)).last_hidden_state[:, 0].numpy()
    params, cfg = import_vit(model.state_dict())
    assert cfg == VIT_B16
    out = np.asarray(jax.jit(lambda p, x: vit_cls_features(p, x))(params, images))
    assert np.abs(out - ref).max() < 1e-4
