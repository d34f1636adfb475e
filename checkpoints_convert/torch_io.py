"""Reading and writing checkpoints in the original PyTorch layout, safely.

The original agents save `{'vln_bert': {'epoch', 'state_dict', 'optimizer'}, 'critic': {...}}`
(`Seq2SeqAgent.save`); model keys carry a `vln_bert.` prefix (the VLNBert wrapper attribute) and,
after DDP, `module.`. Pretraining checkpoints are bare state dicts with a `bert.` prefix.
Loading always uses `torch.load(..., weights_only=True)`: a pickle that would run code is refused
and nothing in it is executed.
"""
from __future__ import annotations

import os
import pathlib
import pickle
from typing import Any, Mapping

import numpy as np

from imaginejax.atomic import atomic_path
from imaginejax.errors import CheckpointError


def load_torch_file(path: str | os.PathLike) -> Any:
    import torch   # lazy, heavy (~4 s): only reading / writing a PyTorch file needs it, not the converters' tables

    path = pathlib.Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(
            f"{path}: refused to load: the file is not a plain tensor checkpoint "
            f"(torch.load(weights_only=True) rejected it; nothing in it was executed): {_unpickler_reason(exc)}"
        ) from exc
    except (RuntimeError, EOFError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: cannot read as a PyTorch checkpoint: {' '.join(str(exc).split())}") from exc


def _unpickler_reason(exc: Exception) -> str:
    """The one line of torch's weights-only refusal that says why (e.g. 'Unsupported global: GLOBAL
    os.system'), not its paragraphs of advice."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    for i, ln in enumerate(lines):
        if "WeightsUnpickler error" in ln:
            rest = ln.split("WeightsUnpickler error:", 1)[-1].strip()
            return rest or (lines[i + 1] if i + 1 < len(lines) else ln)
    return lines[0] if lines else type(exc).__name__


def to_numpy_state_dict(sd: Mapping[str, Any], *, where: str) -> dict[str, np.ndarray]:
    import torch   # lazy, heavy (as above)

    out, bad = {}, []
    for k, v in sd.items():
        if not isinstance(v, torch.Tensor):
            bad.append(f"{k!r} is a {type(v).__name__}, not a tensor")
            continue
        try:
            out[k] = v.detach().cpu().numpy()
        except TypeError:  # e.g. bfloat16, which numpy has no type for
            bad.append(f"{k!r} has dtype {v.dtype}, which numpy cannot hold (save it as float32)")
    if bad:
        raise CheckpointError(f"{where}: {len(bad)} unreadable entr{'y' if len(bad) == 1 else 'ies'}: "
                              + "; ".join(bad))
    return out


def detect_model(state_dict: Mapping[str, Any], *, where: str) -> str:
    """'duet' or 'hamt' from a prefix-free VLN-BERT state dict (`split_agent_checkpoint(...)['vln_bert']`)."""
    if any(k.startswith("global_encoder.") for k in state_dict):
        return "duet"
    if any(k.startswith("hist_embeddings.") for k in state_dict):
        return "hamt"
    raise CheckpointError(f"{where}: neither a DUET (global_encoder.*) nor a HAMT (hist_embeddings.*) checkpoint")


def strip_prefix(sd: Mapping[str, np.ndarray], prefix: str) -> dict[str, np.ndarray]:
    """Remove `prefix` where present (keys without it are kept: strictness is the table's job)."""
    return {(k[len(prefix):] if k.startswith(prefix) else k): v for k, v in sd.items()}


def strip_module(sd: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    # The original load() replaces 'module.' anywhere in the key.
    return {k.replace("module.", ""): v for k, v in sd.items()}


def split_agent_checkpoint(obj: Any, *, path: str | os.PathLike) -> dict[str, dict[str, np.ndarray]]:
    """Normalise the accepted layouts to {'vln_bert': sd, 'critic': sd or {}} (numpy, prefix-free).

    Accepted: the agent layout `{'vln_bert': {'state_dict': ...}, 'critic': {...}}` (critic
    optional); `{'state_dict': sd}`; a bare state dict (keys `vln_bert.*`, `bert.*` or none).
    """
    where = str(path)
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"{where}: expected a dict checkpoint, got {type(obj).__name__}")
    critic: dict[str, np.ndarray] = {}
    if "vln_bert" in obj and isinstance(obj["vln_bert"], Mapping):
        entry = obj["vln_bert"]
        if "state_dict" not in entry:
            raise CheckpointError(f"{where}: 'vln_bert' has no 'state_dict' (keys: {sorted(entry)})")
        model = to_numpy_state_dict(entry["state_dict"], where=f"{where}['vln_bert']['state_dict']")
        if "critic" in obj and obj["critic"] is not None:
            centry = obj["critic"]
            csd = centry.get("state_dict", centry) if isinstance(centry, Mapping) else None
            if not isinstance(csd, Mapping):
                raise CheckpointError(f"{where}: 'critic' is not a state dict")
            critic = strip_module(to_numpy_state_dict(csd, where=f"{where}['critic']"))
    elif "state_dict" in obj and isinstance(obj["state_dict"], Mapping):
        model = to_numpy_state_dict(obj["state_dict"], where=f"{where}['state_dict']")
    else:
        model = to_numpy_state_dict(obj, where=where)
    model = strip_module(model)
    if any(k.startswith("vln_bert.") for k in model):
        model = strip_prefix(model, "vln_bert.")
    elif any(k.startswith("bert.") for k in model):
        model = strip_prefix(model, "bert.")
    return {"vln_bert": model, "critic": critic}


def save_agent_checkpoint(
    path: str | os.PathLike,
    model_sd: Mapping[str, np.ndarray],
    critic_sd: Mapping[str, np.ndarray] | None = None,
    *,
    epoch: int = 0,
    prefix: str = "vln_bert.",
) -> None:
    """Write the original `Seq2SeqAgent.save` layout atomically (no optimizer state: empty dicts)."""
    import torch   # lazy, heavy (as above)

    def tensors(sd, pre):
        return {pre + k: torch.from_numpy(np.array(v, copy=True, order="C")) for k, v in sd.items()}

    obj = {"vln_bert": {"epoch": epoch, "state_dict": tensors(model_sd, prefix), "optimizer": {}}}
    if critic_sd:
        obj["critic"] = {"epoch": epoch, "state_dict": tensors(critic_sd, ""), "optimizer": {}}
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
