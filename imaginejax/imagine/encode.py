"""ViT-B/16 features of the imaginations and the official imagination store.

Preprocessing follows timm's evaluation transform for `vit_base_patch16_224` (the data config DUET's
feature scripts resolve): resize the shorter side to floor(224 / crop_pct) = 248, centre-crop 224,
scale to [0, 1], normalise with mean = std = 0.5 (the "inception" constants). It is done with
OpenCV: INTER_AREA when shrinking (close to PIL's antialiased bicubic), INTER_CUBIC when enlarging;
so it matches timm's PIL pipeline closely but not bit for bit.

Store (HDF5, as VLN-Imagine's `ImaginationImageFeaturesDB` reads it): one dataset per instruction,
key `"{path_id}_{j}"` (the instr_id), shape (n_true, 768) float32, rows in sub-instruction order, one
per "True" flag. Instructions without a "True" flag get no key (they get no imagination tokens).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import h5py
import jax
import numpy as np
from safetensors.numpy import load_file

from imaginejax.atomic import atomic_path
from imaginejax.errors import CheckpointError, DataError
from imaginejax.imagine.generate import read_image, read_manifests
from imaginejax.models.vit import import_vit, vit_cls_features


@dataclass(frozen=True)
class PreprocessConfig:
    size: int = 224
    crop_pct: float = 0.9  # timm's default for vit_base_patch16_224; 1.0 = plain resize to 224
    mean: tuple = (0.5, 0.5, 0.5)
    std: tuple = (0.5, 0.5, 0.5)


def preprocess_bgr(img: np.ndarray, config: PreprocessConfig = PreprocessConfig()) -> np.ndarray:
    """OpenCV BGR uint8 (H, W, 3) -> normalised RGB float32 (size, size, 3)."""
    h, w = img.shape[:2]
    scale_size = int(np.floor(config.size / config.crop_pct))
    if h <= w:
        new_h, new_w = scale_size, int(scale_size * w / h)
    else:
        new_h, new_w = int(scale_size * h / w), scale_size
    interp = cv2.INTER_AREA if new_h < h else cv2.INTER_CUBIC
    img = cv2.resize(img, (new_w, new_h), interpolation=interp)
    top = int(round((new_h - config.size) / 2.0))
    left = int(round((new_w - config.size) / 2.0))
    img = img[top:top + config.size, left:left + config.size]
    rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
    return (rgb - np.asarray(config.mean, np.float32)) / np.asarray(config.std, np.float32)


def decode_image(data: bytes, *, source: str):
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(f"{source}: not a readable image")
    return img


def preprocess_image(path: str | Path, config: PreprocessConfig = PreprocessConfig()) -> np.ndarray:
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DataError(f"cannot read image {path}: {exc}") from exc
    return preprocess_bgr(decode_image(data, source=str(path)), config)


def load_vit_weights(path: str | Path):
    """(params, ViTConfig) from a timm or transformers ViT checkpoint file or folder.

    Accepts .safetensors, .npz and torch files (.pth/.pt/.bin, loaded with weights_only=True), or a
    folder with model.safetensors / pytorch_model.bin (transformers `save_pretrained`).
    """
    path = Path(path)
    if path.is_dir():
        for name in ("model.safetensors", "pytorch_model.bin"):
            if (path / name).is_file():
                path = path / name
                break
        else:
            raise CheckpointError(f"{path}: folder has no model.safetensors or pytorch_model.bin")
    if not path.is_file():
        raise CheckpointError(f"ViT weights {path} do not exist")
    try:
        if path.suffix == ".safetensors":
            sd = load_file(str(path))
        elif path.suffix == ".npz":
            with np.load(path) as z:
                sd = {k: z[k] for k in z.files}
        else:
            import torch   # lazy, heavy (~4 s): only torch weight files (.pth / .pt / .bin) need it
            sd = torch.load(path, map_location="cpu", weights_only=True)
            for wrapper in ("state_dict", "model"):
                if isinstance(sd, dict) and wrapper in sd and isinstance(sd[wrapper], dict):
                    sd = sd[wrapper]
    except CheckpointError:
        raise
    except Exception as exc:  # corrupt files raise many different types
        raise CheckpointError(f"cannot read ViT weights {path}: {exc}") from exc
    return import_vit(dict(sd), source=str(path))


class ViTEncoder:
    """Jitted CLS-feature extractor with a fixed batch size (the last batch is padded, no recompiles)."""

    def __init__(self, params, config, *, batch_size: int = 16, preprocess: PreprocessConfig = PreprocessConfig()):
        if preprocess.size != config.image_size:
            raise DataError(f"preprocess size {preprocess.size} != ViT image size {config.image_size}")
        self.params, self.config, self.batch_size, self.preprocess = params, config, batch_size, preprocess
        self._fn = jax.jit(lambda p, x: vit_cls_features(p, x, config=config))

    def encode_arrays(self, images: np.ndarray) -> np.ndarray:
        out = []
        for s in range(0, len(images), self.batch_size):
            batch = images[s:s + self.batch_size]
            n = len(batch)
            if n < self.batch_size:
                batch = np.concatenate([batch, np.zeros((self.batch_size - n,) + batch.shape[1:], batch.dtype)])
            out.append(np.asarray(self._fn(self.params, batch))[:n])
        if not out:
            return np.zeros((0, self.config.hidden_size), np.float32)
        return np.concatenate(out).astype(np.float32)


def write_imagination_store(path: str | Path, features: dict[str, np.ndarray], *, attrs: dict | None = None):
    """Atomically write `{instr_id: (n, D)}` as HDF5 datasets."""
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            for key, arr in features.items():
                arr = np.asarray(arr, np.float32)
                if arr.ndim != 2:
                    raise DataError(f"imagination features for {key} must be (n, D), got {arr.shape}")
                f.create_dataset(key, data=arr)
            for k, v in (attrs or {}).items():
                f.attrs[k] = v


def read_imagination_store(path: str | Path, image_feat_size: int = 768) -> dict[str, np.ndarray]:
    """All keys of a store, read as the official loader does: `f[key][...][:, :size].astype(float32)`."""
    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            return {k: f[k][...][:, :image_feat_size].astype(np.float32) for k in f.keys()}
    except OSError as exc:
        raise DataError(f"cannot read imagination store {path}: {exc}") from exc


def build_imagination_store(images_dir: str | Path, flags: dict[str, list[str]], store_path: str | Path,
                            encoder: ViTEncoder, *, flags_source: str = "flags") -> dict:
    """Encode every "True" sub-instruction's image (from the manifests in `images_dir`) into the store.

    Every image is checked against its manifest sha256 before use; a missing or changed image is an
    error naming the instruction and sub-instruction.
    """
    images_dir = Path(images_dir)
    records = read_manifests(images_dir)
    order: list[tuple[str, int]] = []
    missing = []
    for instr_id, f in flags.items():
        for k, flag in enumerate(f):
            if flag not in ("True", "False"):
                raise DataError(f"{flags_source}: instruction {instr_id} flag {k} is {flag!r}, not 'True'/'False'")
            if flag == "True":
                if (instr_id, k) not in records:
                    missing.append(f"{instr_id}#{k}")
                order.append((instr_id, k))
    if missing:
        raise DataError(f"{images_dir}: {len(missing)} imagined sub-instructions have no finished image in the "
                        f"manifests (e.g. {', '.join(missing[:5])}); run `imaginejax imagine generate` first")
    # Stream in batches: 41,558 preprocessed images would not fit in memory at once.
    rows = []
    for s in range(0, len(order), encoder.batch_size):
        arrays = []
        for instr_id, k in order[s:s + encoder.batch_size]:
            rec = records[(instr_id, k)]
            data = read_image(images_dir, rec, instr_id, k)
            arrays.append(preprocess_bgr(decode_image(data, source=str(images_dir / rec["image"])), encoder.preprocess))
        rows.append(encoder.encode_arrays(np.stack(arrays)))
    feats = np.concatenate(rows) if rows else np.zeros((0, encoder.config.hidden_size), np.float32)
    store: dict[str, list[np.ndarray]] = {}
    for (instr_id, _), row in zip(order, feats):
        store.setdefault(instr_id, []).append(row)
    features = {k: np.stack(v) for k, v in store.items()}
    write_imagination_store(store_path, features, attrs={"encoder": "vit_base_patch16_224 CLS after final LayerNorm",
                                                         "crop_pct": encoder.preprocess.crop_pct})
    return {"instructions": len(features), "images": len(order), "store": str(store_path)}
