"""Model checkpoints in imaginejax's own format: an Orbax params tree plus a JSON model config.

Layout of a converted / trained model directory:
  DIR/config.json    {"model": "duet" | "hamt", "config": {...dataclass fields...}, "source": ...}
  DIR/params/        Orbax checkpoint of the params pytree
  DIR/critic/        Orbax checkpoint of the critic params (optional)
Orbax writes into a temporary directory and renames it when complete, so a killed save never
leaves a half-written checkpoint that looks finished.
"""
from __future__ import annotations

import json
import os
import pathlib
from typing import Any

import jax
import numpy as np

from imaginejax import jsonio
from imaginejax.atomic import replacing_folder
from imaginejax.errors import CheckpointError


def _checkpointer():
    # lazy: importing orbax calls logging.basicConfig() and costs ~0.6 s (train/checkpointing.py); the
    # callers that only convert trees (tree_to_numpy) or write JSON never pay it
    import orbax.checkpoint as ocp

    return ocp.StandardCheckpointer()


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    jsonio.write_json_atomic(path, obj, indent=1, sort_keys=True)


def save_model(directory: str | os.PathLike, params: Any, *, model: str, config: dict,
               critic: Any = None, source: str | None = None, overwrite: bool = False) -> pathlib.Path:
    """Write a model directory. The whole directory is built in a temporary sibling and then swapped
    in (``imaginejax.atomic.replacing_folder``), so a killed save leaves the old directory (or none), and
    `overwrite` replaces it as a whole: nothing of the old one (e.g. a critic/ the new model lacks)
    survives. A caller that may run beside another writer holds the lock beside the directory
    (``output_lock(directory, inside=False)``)."""
    directory = pathlib.Path(directory).absolute()
    if directory.exists() and not directory.is_dir():
        raise CheckpointError(f"{directory}: exists and is not a directory")
    if directory.exists() and any(directory.iterdir()) and not overwrite:
        raise CheckpointError(f"{directory}: output directory exists and is not empty (use --overwrite)")
    with replacing_folder(directory) as tmp:
        ck = _checkpointer()
        for name, tree in (("params", params), ("critic", critic)):
            if tree is not None:
                ck.save(tmp / name, tree)
        ck.wait_until_finished()
        write_json_atomic(tmp / "config.json", {"model": model, "config": config, "source": source})
    return directory


def load_model(directory: str | os.PathLike) -> tuple[Any, Any, dict]:
    """-> (params, critic or None, {"model", "config", "source"}); arrays come back as numpy/jax arrays."""
    directory = pathlib.Path(directory).absolute()
    cfg_path = directory / "config.json"
    if not cfg_path.is_file():
        raise CheckpointError(f"{directory}: not an imaginejax model directory (no config.json)")
    try:
        meta = json.loads(cfg_path.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{cfg_path}: malformed JSON: {exc}") from exc
    if not (directory / "params").is_dir():
        raise CheckpointError(f"{directory}: no params/ checkpoint")
    ck = _checkpointer()
    params = ck.restore(directory / "params")
    critic = ck.restore(directory / "critic") if (directory / "critic").is_dir() else None
    return params, critic, meta


def tree_to_numpy(tree: Any) -> Any:
    return jax.tree_util.tree_map(np.asarray, tree)
