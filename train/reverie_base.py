"""The base REVERIE DUET the sample-world DUET-Imagine REVERIE finetune starts from.

The paper finetunes DUET-Imagine from a finetuned DUET REVERIE checkpoint. On the sample world that
checkpoint is made here, by the project's train loop, in a small budget:

  1. the bundled base DUET of the R2R sample (``imaginejax/data/assets/sample_world_duet_base.pt``,
     original PyTorch layout, see its .md) is converted with checkpoints_convert; it already navigates
     the sample's scans, and stands in for DUET's pretraining (REVERIE DUET is finetuned from the
     pretrained model, not from R2R); the object-grounding head it lacks starts from N(0, 0.02);
  2. ``base_iters`` DAgger iterations on the REVERIE train split WITHOUT imaginations (navigation +
     object-grounding loss), one stage at ``base_lr``, the imagination parts kept out of the optimizer;
  3. the result is exported in the original PyTorch layout (``<base_workdir>/duet_reverie_base.pt``), so a
     later run reuses it with ``settings.base_checkpoint=...``; a second run with the same
     ``base_workdir`` resumes the finished run (no retraining).
"""
from __future__ import annotations

import dataclasses
import pathlib

from imaginejax.checkpoint import tree_to_numpy
from imaginejax.checkpoints_convert.duet import export_duet_checkpoint, import_duet_checkpoint
from imaginejax.errors import CheckpointError
from imaginejax.optim.three_stage import ThreeStageConfig
from imaginejax.train import loop
from imaginejax.train.demo import bundled_base_checkpoint

REVERIE_BASE_FILE = "duet_reverie_base.pt"
NEW_PARTS = ("imagination_mlp", "imagination_type_embedding", "lad_head", "lad_node_head")


def convert(path, init, cfg, new_prefixes=NEW_PARTS):
    """A DUET checkpoint in the original PyTorch layout -> params of ``cfg``; the parts it lacks (only under
    ``new_prefixes``) keep ``init``."""
    params, _, base_cfg = import_duet_checkpoint(path, num_heads=cfg.num_attention_heads)
    mismatch = {k: (getattr(base_cfg, k), getattr(cfg, k)) for k in
                ("hidden_size", "num_l_layers", "num_pano_layers", "num_x_layers", "image_feat_size", "vocab_size")
                if getattr(base_cfg, k) != getattr(cfg, k)}
    if mismatch:
        raise CheckpointError(f"{path}: checkpoint does not fit the model (checkpoint, model): {mismatch}")
    merged, _ = loop.initial_params(None, lambda _: init, params, new_prefixes=new_prefixes)
    return merged


def reverie_base_params(task, init, cfg, *, base_checkpoint=None, base_iters: int = 200, base_lr: float = 1e-3,
                        base_workdir="runs/duet_reverie_sample_base", seed: int = 0, batch_size: int = 8,
                        progress: bool = True, log=print, mesh=None):
    """Params of the base REVERIE DUET: ``base_checkpoint`` (a REVERIE DUET, original PyTorch layout) converted,
    or trained here from the bundled R2R sample base (module docstring), on ``mesh`` (default: every
    device; the train command passes its run's, ``--devices``)."""
    if base_checkpoint:
        log(f"base REVERIE DUET: converting {base_checkpoint}")
        return convert(base_checkpoint, init, cfg)

    start = convert(bundled_base_checkpoint(), init, cfg, NEW_PARTS + ("object_head",))
    opt = ThreeStageConfig(iters=base_iters, lr=base_lr, stage1_fraction=0.0, stage2_fraction=0.0,
                           stage3_multiplier=1.0,
                           never_trained_patterns=(r"^imagination_mlp/", r"^imagination_type_embedding/"))
    config = loop.TrainConfig(iters=base_iters, batch_size=batch_size, seed=seed, optimizer=opt,
                              log_every=max(1, base_iters // 10), checkpoint_every=base_iters, progress=progress,
                              async_checkpoints=False, tensorboard=False)
    workdir = pathlib.Path(base_workdir).absolute()
    log(f"base REVERIE DUET: {base_iters} DAgger iterations without imaginations (lr {base_lr:g}) from the "
        f"bundled R2R sample base, in {workdir}")
    result = loop.train(config, loss_fn=task.loss_fn, data=task.batches("train", "none"), init_params=start,
                        device_inputs=task.env, workdir=workdir, mesh=mesh,
                        model_meta={"model": "duet", "config": dataclasses.asdict(cfg), "stage": "reverie_base"})
    params = tree_to_numpy(result.params)
    plain = dataclasses.replace(cfg, use_imagination=False)
    export_duet_checkpoint(workdir / REVERIE_BASE_FILE, {k: v for k, v in params.items()
                                                         if not k.startswith(("imagination_", "lad_"))}, plain)
    log(f"base REVERIE DUET exported in the original PyTorch layout: {workdir / REVERIE_BASE_FILE}")
    return result.params
