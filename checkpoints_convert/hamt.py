"""HAMT / HAMT-Imagine checkpoints: PyTorch state dict <-> imaginejax params, declaratively.

Accepted layouts (all normalised by `torch_io.split_agent_checkpoint` or here):
  * the agent checkpoint `{'vln_bert': {'epoch', 'state_dict', 'optimizer'}, 'critic': {...}}` with
    keys `vln_bert.<NavCMT key>` (optionally `module.` from DDP) and critic `state2value.{0,3}.*`;
  * a bare / `{'state_dict': ...}` NavCMT state dict (`vln_bert.`, `module.` or no prefix);
  * the pretraining checkpoint: flat `bert.<NavCMT key>` + the SAP head `next_action.*`; its other
    heads (mlm, sprel, mrc, itm) are ignored, as `get_vlnbert_models` / `from_pretrained` do.
The config is inferred from the tensor shapes (layers, hidden, vocab, feature sizes, the history
position table size 50 or 100, the imagination modules); the number of heads (not visible in any
shape) comes from the argument, a `config.json` next to the checkpoint, or hidden / 64 (12 for H 768).
"""
from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import re
import warnings
from typing import Any, Mapping

import numpy as np

from imaginejax.checkpoints_convert import table as T
from imaginejax.checkpoints_convert import torch_io
from imaginejax.errors import CheckpointError, ConfigError
from imaginejax.models import hamt
from imaginejax.models import param_table as PT
from imaginejax.models.hamt import HAMTConfig

# ----------------------------------------------------------------------------- config inference


def _shape(sd: Mapping[str, Any], key: str, where: str) -> tuple[int, ...]:
    if key not in sd:
        raise CheckpointError(f"{where}: missing tensor {key!r} (needed to infer the HAMT configuration)")
    return tuple(np.shape(sd[key]))


def _count_layers(sd: Mapping[str, Any], prefix: str) -> int:
    """Layers are numbered 0..n-1: n = highest index + 1 (a gap is then reported as missing tensors)."""
    pattern = re.compile(re.escape(prefix) + r"\.(\d+)\.")
    found = [int(m.group(1)) for k in sd if (m := pattern.match(k))]
    return max(found) + 1 if found else 0


# config.json fields that are not visible in any tensor shape (NavCMT PretrainedConfig names).
_JSON_FIELDS = {
    "hidden_dropout_prob": "hidden_dropout_prob",
    "attention_probs_dropout_prob": "attention_probs_dropout_prob",
    "pred_head_dropout_prob": "pred_head_dropout_prob",
    "act_pred_token": "act_pred_token",
    "concat_imagine_with": "concat_imagine_with",
    "fix_lang_embedding": "fix_lang_embedding",
    "fix_hist_embedding": "fix_hist_embedding",
    "fix_obs_embedding": "fix_obs_embedding",
    "fix_imagine_embeds": "fix_imagine_embeds",
}
# config.json fields cross-checked against the shapes (a mismatch means a truncated checkpoint).
_JSON_CHECKED = (
    "hidden_size", "intermediate_size", "vocab_size", "image_feat_size", "angle_feat_size",
    "num_l_layers", "num_x_layers", "num_h_pano_layers", "max_action_steps",
)


def load_config_json(path: str | os.PathLike) -> dict:
    """A HAMT config.json: a NavCMT `PretrainedConfig` dict, or a fixture's {'navcmt_config': ..., 'agent_args': ...}."""
    path = pathlib.Path(path)
    try:
        obj = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read as JSON: {exc}") from exc
    if not isinstance(obj, dict):
        raise ConfigError(f"{path}: expected a JSON object")
    return obj


def infer_hamt_config(
    sd: Mapping[str, Any],
    critic_sd: Mapping[str, Any] | None = None,
    *,
    num_heads: int | None = None,
    config_json: Mapping[str, Any] | None = None,
    where: str = "checkpoint",
) -> HAMTConfig:
    """The HAMTConfig a prefix-free NavCMT state dict was built with (shapes + optional config.json)."""
    navcmt = dict(config_json.get("navcmt_config", config_json)) if config_json else {}
    agent = dict(config_json.get("agent_args", {})) if config_json else {}

    vocab, hidden = _shape(sd, "embeddings.word_embeddings.weight", where)
    max_pos = _shape(sd, "embeddings.position_embeddings.weight", where)[0]
    type_vocab = _shape(sd, "embeddings.token_type_embeddings.weight", where)[0]
    image_feat = _shape(sd, "img_embeddings.img_linear.weight", where)[1]
    angle_feat = _shape(sd, "img_embeddings.ang_linear.weight", where)[1]
    max_action_steps = _shape(sd, "hist_embeddings.position_embeddings.weight", where)[0]
    num_l = _count_layers(sd, "encoder.layer")
    num_x = _count_layers(sd, "encoder.x_layers")
    if num_l:
        inter = _shape(sd, "encoder.layer.0.intermediate.dense.weight", where)[0]
    elif num_x:
        inter = _shape(sd, "encoder.x_layers.0.lang_inter.dense.weight", where)[0]
    else:
        raise CheckpointError(f"{where}: no text layers and no cross-modal layers (encoder.layer.* / encoder.x_layers.*)")
    hist_enc_pano = "hist_embeddings.pano_img_linear.weight" in sd
    num_pano = _count_layers(sd, "hist_embeddings.pano_encoder.layer")

    fields: dict[str, Any] = dict(
        hidden_size=hidden, intermediate_size=inter, vocab_size=vocab, max_position_embeddings=max_pos,
        type_vocab_size=type_vocab, image_feat_size=image_feat, angle_feat_size=angle_feat,
        num_l_layers=num_l, num_x_layers=num_x, hist_enc_pano=hist_enc_pano,
        num_h_pano_layers=num_pano if hist_enc_pano else int(navcmt.get("num_h_pano_layers", 0)),
        max_action_steps=max_action_steps,
    )
    imagine = "imagine_embeddings.type_embedding.weight" in sd
    fields["imagine"] = imagine
    if imagine:
        alignment = "contrastive_alignment_model.image_proj.fc1.weight" in sd
        fields["alignment"] = alignment
        if alignment:
            mlp_hidden, feat = _shape(sd, "contrastive_alignment_model.image_proj.fc1.weight", where)
            fields.update(mlp_hidden_size=mlp_hidden, imagine_feat_size=feat)
        bypass = "imagine_embeddings.pano_img_linear.weight" not in sd
        fields["bypass_imag_encoder"] = bypass
        if not bypass:
            fields["max_imagination_len"] = _shape(sd, "imagine_embeddings.position_embeddings.weight", where)[0]
            num_imag_layers = _count_layers(sd, "imagine_embeddings.pano_encoder.layer")
            if num_imag_layers != fields["num_h_pano_layers"]:
                raise CheckpointError(
                    f"{where}: {num_imag_layers} imagination encoder layers but {fields['num_h_pano_layers']} "
                    f"history panorama layers (the original builds both with num_h_pano_layers)"
                )
        if "max_imagination_len" in navcmt and bypass:
            fields["max_imagination_len"] = int(navcmt["max_imagination_len"])
    if critic_sd:
        critic_hidden, critic_in = _shape(critic_sd, "state2value.0.weight", f"{where} (critic)")
        fields.update(critic_input_size=critic_in, critic_hidden_size=critic_hidden)
    else:
        fields["critic_input_size"] = hidden

    for key in _JSON_CHECKED:
        if key in navcmt and key in fields and int(navcmt[key]) != int(fields[key]):
            raise CheckpointError(
                f"{where}: the tensors give {key} = {fields[key]} but config.json says {navcmt[key]}"
            )
    for src, dst in _JSON_FIELDS.items():
        if src in navcmt:
            fields[dst] = navcmt[src]
    if "feat_dropout" in agent:
        fields["feat_dropout"] = float(agent["feat_dropout"])
    if "dropout" in agent:
        fields["critic_dropout"] = float(agent["dropout"])
    eps = navcmt.get("layer_norm_eps", 1e-12)
    if float(eps) != 1e-12:
        raise ConfigError(f"{where}: layer_norm_eps {eps} (HAMT uses 1e-12 everywhere; other values are not supported)")
    if navcmt.get("hidden_act", "gelu") != "gelu":
        raise ConfigError(f"{where}: hidden_act {navcmt['hidden_act']!r} (HAMT uses the exact erf gelu)")
    for key in ("num_h_layers", "num_r_layers"):
        if int(navcmt.get(key, 0)):
            raise ConfigError(f"{where}: {key} = {navcmt[key]} is not supported (0 in every HAMT setting)")
    if navcmt.get("no_lang_ca", False):
        raise ConfigError(f"{where}: no_lang_ca is not supported (unused for R2R)")

    if num_heads is None:
        num_heads = navcmt.get("num_attention_heads")
    if num_heads is None:
        # not visible in any shape: 64-d heads as bert-base (768 -> 12, which every HAMT model starts
        # from), whatever the size
        if hidden % 64:
            raise ConfigError(
                f"{where}: the number of attention heads is not in the tensors; pass num_heads or put a "
                f"config.json (num_attention_heads) next to the checkpoint (hidden size {hidden})"
            )
        num_heads = hidden // 64
    fields["num_attention_heads"] = int(num_heads)
    return HAMTConfig(**fields)


# ----------------------------------------------------------------------------- import / export


def _is_pretrain_layout(obj: Any) -> bool:
    return (
        isinstance(obj, Mapping)
        and "vln_bert" not in obj
        and "state_dict" not in obj
        and any(isinstance(k, str) and k.replace("module.", "").startswith("bert.") for k in obj)
    )


def _pretrain_to_navcmt(obj: Mapping[str, Any], where: str) -> dict[str, Any]:
    """Keep `bert.*` and the SAP head `next_action.*` (as `get_vlnbert_models` remaps it); the other
    pretraining heads are ignored, as `from_pretrained` ignores unexpected keys."""
    kept, ignored = {}, []
    for key, value in obj.items():
        k = key.replace("module.", "")
        if k.startswith("bert."):
            kept[k] = value
        elif k.startswith("next_action."):
            kept["bert." + k] = value
        else:
            ignored.append(key)
    if ignored:
        heads = sorted({k.split(".")[0] for k in ignored})
        warnings.warn(f"{where}: pretraining checkpoint: ignored {len(ignored)} tensors of the heads {heads}")
    return kept


def read_hamt_state_dicts(path: str | os.PathLike, *, loaded: Any = None
                          ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(NavCMT state dict, critic state dict) as prefix-free numpy arrays, from any accepted layout
    (`loaded`: the file's `torch_io.load_torch_file` object when the caller has read it already)."""
    obj = torch_io.load_torch_file(path) if loaded is None else loaded
    if _is_pretrain_layout(obj):
        obj = _pretrain_to_navcmt(obj, str(path))
    parts = torch_io.split_agent_checkpoint(obj, path=path)
    return parts["vln_bert"], parts["critic"]


def convert_state_dicts(
    sd: Mapping[str, np.ndarray],
    critic_sd: Mapping[str, np.ndarray] | None,
    config: HAMTConfig,
    *,
    where: str = "checkpoint",
) -> tuple[dict, dict | None]:
    params = T.import_tensors(sd, hamt.param_table(config), what=f"{where} (vln_bert)")
    critic = T.import_tensors(critic_sd, hamt.critic_param_table(config), what=f"{where} (critic)") if critic_sd else None
    return params, critic


def import_hamt_checkpoint(
    path: str | os.PathLike,
    num_heads: int | None = None,
    *,
    config_json: str | os.PathLike | Mapping[str, Any] | None = None,
    loaded: Any = None,
) -> tuple[dict, dict | None, HAMTConfig]:
    """Read a HAMT / HAMT-Imagine checkpoint -> (params, critic_params or None, config).

    Strict: any missing, unexpected or mis-shaped tensor raises one CheckpointError listing all.
    `config_json` defaults to `config.json` beside the checkpoint when it exists.
    """
    path = pathlib.Path(path)
    if config_json is None and (path.parent / "config.json").is_file():
        config_json = path.parent / "config.json"
    if config_json is not None and not isinstance(config_json, Mapping):
        config_json = load_config_json(config_json)
    sd, critic_sd = read_hamt_state_dicts(path, loaded=loaded)
    config = infer_hamt_config(sd, critic_sd, num_heads=num_heads, config_json=config_json, where=str(path))
    params, critic = convert_state_dicts(sd, critic_sd, config, where=str(path))
    return params, critic, config


def export_state_dicts(params: Mapping, critic: Mapping | None, config: HAMTConfig):
    table, critic_table = hamt.param_table(config), hamt.critic_param_table(config)
    PT.check_params(params, table, what="HAMT params to export")   # nothing left out silently
    sd = _writable(T.export_tensors(params, table))
    if critic is None:
        return sd, None
    PT.check_params(critic, critic_table, what="HAMT critic params to export")
    csd = _writable(T.export_tensors(critic, critic_table))
    return sd, csd


def _writable(sd: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    # A contiguous view of a (read-only) jax buffer can come through unchanged; torch wants owned arrays.
    return {k: v if v.flags.writeable else v.copy() for k, v in sd.items()}


def export_hamt_checkpoint(
    params: Mapping, critic: Mapping | None, config: HAMTConfig, path: str | os.PathLike, *, epoch: int = 0
) -> None:
    """Write the original `Seq2SeqCMTAgent.save` layout (`vln_bert.` keys, critic `state2value.*`),
    atomically; `import_hamt_checkpoint` gives the same params back bit for bit."""
    sd, csd = export_state_dicts(params, critic, config)
    torch_io.save_agent_checkpoint(path, sd, csd, epoch=epoch, prefix="vln_bert.")


def config_dict(config: HAMTConfig) -> dict:
    return dataclasses.asdict(config)


def config_from_dict(d: Mapping[str, Any]) -> HAMTConfig:
    """Inverse of `config_dict` (a saved model dir's config); unknown fields are an error."""
    known = {f.name for f in dataclasses.fields(HAMTConfig)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ConfigError(f"HAMT config: unknown field(s) {unknown}")
    return HAMTConfig(**d)
