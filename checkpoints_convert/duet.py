"""DUET / DUET-Imagine (R2R and REVERIE) checkpoints <-> imaginejax params.

The table (torch name -> params path + transform) is the model's own `imaginejax.models.duet.param_table`;
`infer_duet_config(sd)` reads the model configuration off the tensor shapes;
`import_duet_checkpoint` / `export_duet_checkpoint` convert whole agent checkpoints.
"""
from __future__ import annotations

import json
import os
import pathlib
import re
from typing import Mapping

import numpy as np

from imaginejax.checkpoints_convert import table as T
from imaginejax.checkpoints_convert import torch_io
from imaginejax.errors import CheckpointError
from imaginejax.models import duet
from imaginejax.models import param_table as PT
from imaginejax.models.duet import DuetConfig

# Tensors of the LAD late-fusion branch (branch `aperinch-imagine-reverie-LAD-fusion`).
LAD_PREFIXES = ("node_dis_reg_head.", "global_distsap_head.")


def _count_layers(sd: Mapping[str, np.ndarray], pattern: str) -> int:
    rx = re.compile(pattern)
    idx = {int(m.group(1)) for k in sd for m in [rx.match(k)] if m}
    if idx and idx != set(range(max(idx) + 1)):
        raise CheckpointError(f"layer indices of {pattern!r} are not contiguous: {sorted(idx)}")
    return len(idx)


def _shape(sd, key, where):
    if key not in sd:
        raise CheckpointError(f"{where}: cannot infer the DUET config: tensor {key!r} is missing")
    return tuple(sd[key].shape)


def infer_duet_config(sd: Mapping[str, np.ndarray], *, num_heads: int | None = None,
                      where: str = "checkpoint", **overrides) -> DuetConfig:
    """Model configuration from tensor shapes (prefix-free state dict)."""
    vocab, hidden = _shape(sd, "embeddings.word_embeddings.weight", where)
    inter = _shape(sd, "lang_encoder.layer.0.intermediate.dense.weight", where)[0] if \
        "lang_encoder.layer.0.intermediate.dense.weight" in sd else _shape(
            sd, "img_embeddings.pano_encoder.layers.0.linear1.weight", where)[0]
    if num_heads is None:
        # not visible in any shape: 64-d heads as bert-base (768 -> 12), whatever the size
        if hidden % 64 == 0:
            num_heads = hidden // 64
        else:
            raise CheckpointError(
                f"{where}: cannot infer the number of attention heads of a hidden-{hidden} model (not a multiple "
                "of the 64-d heads assumed by default); pass num_heads (CLI: --num-heads, or a config.json next "
                "to the checkpoint)"
            )
    has_imag = "imagine_embeddings.type_embedding.weight" in sd
    # ImagineEmbeddings (no bypass) is recognised by its pano_img_linear
    bypass = "imagine_embeddings.pano_img_linear.weight" not in sd
    obj_feat = 0
    if "og_head.net.0.weight" in sd:
        obj_feat = (_shape(sd, "img_embeddings.obj_linear.weight", where)[1]
                    if "img_embeddings.obj_linear.weight" in sd
                    else _shape(sd, "img_embeddings.img_linear.weight", where)[1])
    cfg = dict(
        hidden_size=hidden,
        num_attention_heads=num_heads,
        intermediate_size=inter,
        num_l_layers=_count_layers(sd, r"lang_encoder\.layer\.(\d+)\."),
        num_pano_layers=_count_layers(sd, r"img_embeddings\.pano_encoder\.layers\.(\d+)\."),
        num_x_layers=_count_layers(sd, r"global_encoder\.encoder\.x_layers\.(\d+)\."),
        vocab_size=vocab,
        max_position_embeddings=_shape(sd, "embeddings.position_embeddings.weight", where)[0],
        type_vocab_size=_shape(sd, "embeddings.token_type_embeddings.weight", where)[0],
        image_feat_size=_shape(sd, "img_embeddings.img_linear.weight", where)[1],
        angle_feat_size=_shape(sd, "img_embeddings.loc_linear.weight", where)[1] - 3,
        obj_feat_size=obj_feat,
        max_action_steps=_shape(sd, "global_encoder.gmap_step_embeddings.weight", where)[0],
        graph_sprels="global_encoder.sprel_linear.weight" in sd,
        fusion="dynamic" if "sap_fuse_linear.net.0.weight" in sd else "avg",
        lad_fusion=any(k.startswith(LAD_PREFIXES) for k in sd),
        use_imagination=has_imag,
        imagination_feat_size=(_shape(sd, "contrastive_alignment_model.image_proj.fc1.weight", where)[1]
                               if has_imag else hidden),
        imagination_mlp_hidden=(_shape(sd, "contrastive_alignment_model.image_proj.fc1.weight", where)[0]
                                if has_imag else 512),
        bypass_imag_encoder=bypass,
    )
    if not bypass:
        cfg["max_imagination_len"] = _shape(sd, "imagine_embeddings.position_embeddings.weight", where)[0]
        cfg["num_imagination_layers"] = _count_layers(sd, r"imagine_embeddings\.pano_encoder\.layer\.(\d+)\.")
    cfg.update(overrides)
    return DuetConfig(**cfg)


def convert_duet_state_dict(
    sd: Mapping[str, np.ndarray], *, num_heads: int | None = None, where: str = "checkpoint", **overrides,
) -> tuple[dict, DuetConfig]:
    """Prefix-free numpy state dict -> (params, config). Strict: one error for every problem."""
    config = infer_duet_config(sd, num_heads=num_heads, where=where, **overrides)
    params = T.import_tensors(sd, duet.param_table(config), what=where)
    return params, config


def heads_from_config_json(path: str | os.PathLike) -> int | None:
    """`num_attention_heads` of a `config.json` beside the checkpoint (e.g. the duet_tiny fixture's), if any."""
    cfg = pathlib.Path(path).parent / "config.json"
    if not cfg.is_file():
        return None
    try:
        obj = json.loads(cfg.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{cfg}: cannot read as JSON: {exc}") from exc
    heads = obj.get("num_attention_heads") if isinstance(obj, dict) else None
    return None if heads is None else int(heads)


def import_duet_checkpoint(path: str | os.PathLike, *, num_heads: int | None = None,
                           og_head_path: str | os.PathLike | None = None, loaded=None, **overrides):
    """Original agent checkpoint file -> (params, critic_params or None, config).

    `num_heads` defaults to a `config.json` beside the checkpoint, else hidden / 64.
    `og_head_path`: extra tensors (e.g. the fixture's `reverie_og_head.pt`) merged in before conversion.
    `loaded`: the file's `torch_io.load_torch_file` object when the caller has read it already.
    """
    if num_heads is None:
        num_heads = heads_from_config_json(path)
    obj = torch_io.load_torch_file(path) if loaded is None else loaded
    parts = torch_io.split_agent_checkpoint(obj, path=path)
    sd = dict(parts["vln_bert"])
    if og_head_path is not None:
        extra = torch_io.split_agent_checkpoint(torch_io.load_torch_file(og_head_path), path=og_head_path)
        sd.update(extra["vln_bert"])
    params, config = convert_duet_state_dict(sd, num_heads=num_heads, where=str(path), **overrides)
    critic = None
    if parts["critic"]:
        csd = parts["critic"]
        inner, hidden = _shape(csd, "state2value.0.weight", f"{path} [critic]")
        critic = T.import_tensors(csd, duet.critic_param_table(hidden, inner), what=f"{path} [critic]")
    return params, critic, config


def export_duet_state_dict(params, config: DuetConfig) -> dict[str, np.ndarray]:
    table = duet.param_table(config)
    PT.check_params(params, table, what="DUET params to export")   # nothing left out silently
    return T.export_tensors(params, table)


def export_duet_checkpoint(path: str | os.PathLike, params, config: DuetConfig, critic=None, *, epoch: int = 0) -> None:
    """Write the original `Seq2SeqAgent.save` layout (`vln_bert.` keys), loadable by the PyTorch code."""
    model_sd = export_duet_state_dict(params, config)
    critic_sd = None
    if critic is not None:
        inner = np.asarray(critic["hidden"]["kernel"]).shape[1]
        hidden = np.asarray(critic["hidden"]["kernel"]).shape[0]
        critic_table = duet.critic_param_table(hidden, inner)
        PT.check_params(critic, critic_table, what="DUET critic params to export")
        critic_sd = T.export_tensors(critic, critic_table)
    torch_io.save_agent_checkpoint(path, model_sd, critic_sd, epoch=epoch)
