"""One loader for a trained agent, whatever holds it: `load_agent(path, which=...) -> LoadedAgent`.

`path` may be
  * an original PyTorch checkpoint of any supported family (`best_val_unseen`, `latest_dict`, ...: DUET,
    DUET-Imagine, LAD, DUET(-Imagine) REVERIE, HAMT, HAMT-Imagine), detected and converted as
    `checkpoints_convert import` does (heads: `num_heads`, else a config.json beside it, else hidden / 64);
  * a converted model folder (`checkpoints_convert import --out DIR`: config.json + params/ [+ critic/]);
  * a training run's workdir (`imaginejax train --workdir DIR`: DIR/checkpoints/<iteration>/), the
    checkpoint chosen by `which`: 'best' (highest validation score), 'latest' or an iteration number.
    Only the parameters are read from the train state (no data, no optimizer shapes needed).

The VLN-BERT params come apart from the critic: the rollouts that predict take `params` and never the
critic. The original hard-codes HAMT's critic as Linear(768, 512) whatever the hidden size, so the
critic of a HAMT of another size does not fit its model; it is kept as the file has it (export writes it
back), never reshaped.
"""
from __future__ import annotations

import dataclasses
import logging
import os
import pathlib
from typing import Any

import jax
import numpy as np

from imaginejax.checkpoint import load_model
from imaginejax.checkpoints_convert import torch_io
from imaginejax.checkpoints_convert.duet import import_duet_checkpoint
from imaginejax.checkpoints_convert.hamt import config_from_dict as hamt_config, import_hamt_checkpoint
from imaginejax.errors import CheckpointError, ConfigError
from imaginejax.models.duet import DuetConfig
from imaginejax.train.checkpointing import SCORE

FAMILIES = ("duet", "duet_imagine", "duet_lad", "duet_reverie", "duet_imagine_reverie", "hamt", "hamt_imagine")
MODELS = ("duet", "hamt")
CRITIC_KEY = "critic"  # where a HAMT run keeps the critic in its one parameter tree (hamt_agent.agent_params)


@dataclasses.dataclass(frozen=True, eq=False)  # (eq would compare array trees)
class LoadedAgent:
    """A trained agent: what a rollout needs plus where it came from.

    model: 'duet' | 'hamt'. family: one of FAMILIES (from the config). config: DuetConfig | HAMTConfig.
    params: the VLN-BERT params (numpy; for HAMT without the critic). critic: the critic params as stored
    (None when there is none). task: 'r2r' | 'reverie' (reverie: a DUET with object tokens / og head).
    source: the file or folder read (a workdir: the checkpoint folder). iteration: the run's iteration
    (None for a file / model folder). settings: the run's recorded experiment settings ({} otherwise).
    """

    model: str
    family: str
    config: Any
    params: Any
    critic: Any
    task: str
    source: str
    iteration: int | None
    settings: dict


def family_of(model: str, config: Any) -> str:
    """The family name of a model config (DUET: LAD, REVERIE and imagination switches; HAMT: imagine)."""
    if model == "hamt":
        return "hamt_imagine" if config.imagine else "hamt"
    if model != "duet":
        raise ConfigError(f"unknown model kind {model!r} (expected one of {MODELS})")
    if config.lad_fusion:
        return "duet_lad"
    if config.object_head:
        return "duet_imagine_reverie" if config.use_imagination else "duet_reverie"
    return "duet_imagine" if config.use_imagination else "duet"


def task_of(model: str, config: Any) -> str:
    return "reverie" if model == "duet" and config.object_head else "r2r"


def config_from_dict(model: str, d: Any, *, where: str):
    """DuetConfig / HAMTConfig from a recorded config dict; CheckpointError naming `where` if it does not fit."""
    if not isinstance(d, dict):
        raise CheckpointError(f"{where}: the model config is not a JSON object (got {type(d).__name__})")
    try:
        if model == "duet":
            return DuetConfig.from_dict(d)
        if model == "hamt":
            return hamt_config(d)
    except (ConfigError, TypeError) as exc:
        raise CheckpointError(f"{where}: the recorded model config does not fit this version: {exc}") from exc
    raise CheckpointError(f"{where}: model kind {model!r} is not an agent (expected one of {MODELS})")


def load_agent(path: str | os.PathLike, *, which: str | int = "best", num_heads: int | None = None,
               og_head: str | os.PathLike | None = None, member: int | None = None) -> LoadedAgent:
    """Load an agent from an original checkpoint file, a model folder or a run workdir (module docstring).

    which: run workdirs only ('best' | 'latest' | an iteration); num_heads: original files (a recorded
    config must agree with it); og_head: original DUET REVERIE files (a separate og_head state dict merged
    in); member: the member of a sweep run (its params have a leading member axis).
    """
    p = pathlib.Path(path)
    if not p.exists():
        raise CheckpointError(f"{p}: no such checkpoint file or folder")
    if p.is_dir() and (p / "checkpoints").is_dir():
        if og_head is not None:
            raise ConfigError(f"og_head is for an original checkpoint file; {p} is a run workdir")
        return _check_heads(_load_workdir(p, which, member), num_heads)
    if str(which) != "best":
        raise ConfigError(f"which={which!r} chooses a checkpoint of a run workdir (DIR/checkpoints/); {p} is "
                          f"{'a folder' if p.is_dir() else 'a file'}")
    if member is not None:
        raise ConfigError(f"member chooses a member of a sweep run workdir; {p} is not a run workdir")
    if p.is_dir():
        if og_head is not None:
            raise ConfigError(f"og_head is for an original checkpoint file; {p} is a model folder")
        if not (p / "config.json").is_file():
            hint = ""
            for up, steps in ((p.parent, ""), (p.parent.parent, f" --which {p.name}")):
                if (up / "checkpoints").is_dir() and p.resolve().is_relative_to((up / "checkpoints").resolve()):
                    hint = f"; for a run's checkpoint pass the run workdir: {up}{steps}"
            raise CheckpointError(f"{p}: neither a model folder (config.json + params/) nor a run workdir "
                                  f"(checkpoints/){hint}")
        return _check_heads(_load_model_folder(p), num_heads)
    return _load_original(p, num_heads=num_heads, og_head=og_head)


def _check_heads(agent: LoadedAgent, num_heads: int | None) -> LoadedAgent:
    if num_heads is not None and int(num_heads) != agent.config.num_attention_heads:
        raise ConfigError(f"num_heads {num_heads}: {agent.source} records {agent.config.num_attention_heads} "
                          "attention heads (the option is for original checkpoint files)")
    return agent


def _agent(model, config, params, critic, *, source, iteration=None, settings=None) -> LoadedAgent:
    if model == "hamt" and isinstance(params, dict) and CRITIC_KEY in params:
        if critic is not None:
            raise CheckpointError(f"{source}: a critic both inside the params and beside them")
        params, critic = {k: v for k, v in params.items() if k != CRITIC_KEY}, params[CRITIC_KEY]
    return LoadedAgent(model=model, family=family_of(model, config), config=config, params=_numpy(params),
                       critic=None if critic is None else _numpy(critic), task=task_of(model, config),
                       source=str(source), iteration=iteration, settings=dict(settings or {}))


def _numpy(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


# ---------------------------------------------------------------------------------------------------- files


def _load_original(path: pathlib.Path, *, num_heads, og_head) -> LoadedAgent:
    loaded = torch_io.load_torch_file(path)
    model = torch_io.detect_model(torch_io.split_agent_checkpoint(loaded, path=path)["vln_bert"], where=str(path))
    if model == "duet":
        params, critic, config = import_duet_checkpoint(path, num_heads=num_heads, og_head_path=og_head,
                                                        loaded=loaded)
    else:
        if og_head is not None:
            raise ConfigError(f"og_head is for a DUET REVERIE checkpoint; {path} is a HAMT checkpoint")
        params, critic, config = import_hamt_checkpoint(path, num_heads=num_heads, loaded=loaded)
    return _agent(model, config, params, critic, source=path)


def _load_model_folder(path: pathlib.Path) -> LoadedAgent:
    params, critic, meta = load_model(path)
    model = meta.get("model")
    config = config_from_dict(model, meta.get("config"), where=str(path / "config.json"))
    return _agent(model, config, params, critic, source=path)


# ---------------------------------------------------------------------------------------------------- runs


class _ReadOnlyNotes(logging.Filter):
    """Orbax's notes on a read-only manager (it sets save_interval_steps=0, the folder is read-only, an item
    folder has no step metadata file of its own) are what a reader asks for, not problems: dropped, so
    `export` / `predict` / `show` of a run print no WARNING lines."""

    NOTES = ("CheckpointManagerOptions.read_only=True", "Given directory is read only",
             "/_CHECKPOINT_METADATA")

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return not any(note in message for note in self.NOTES[:2]) and not (
            message.startswith("Metadata file does not exist") and message.endswith(self.NOTES[2]))


logging.getLogger("absl").addFilter(_ReadOnlyNotes())


def run_checkpoints(workdir: str | os.PathLike):
    """A read-only Orbax manager of `workdir/checkpoints` (never cleans up or creates anything, so a
    run still writing there is left alone)."""
    # lazy: importing orbax calls logging.basicConfig() and costs ~0.6 s (train/checkpointing.py); an
    # original checkpoint file is read without it
    import orbax.checkpoint as ocp

    directory = pathlib.Path(workdir).absolute() / "checkpoints"
    options = ocp.CheckpointManagerOptions(read_only=True, create=False)
    return ocp.CheckpointManager(directory, options=options, item_names=("state", "meta"))


def choose_iteration(manager, which: str | int, *, where: str) -> int:
    """The iteration `which` names among the complete checkpoints of a run (CheckpointError otherwise)."""
    iterations = sorted(manager.all_steps())
    if not iterations:
        raise CheckpointError(f"{where}: no complete checkpoint")
    text = str(which).strip()
    if text == "latest":
        return iterations[-1]
    if text == "best":
        best, best_score = None, -np.inf
        for it in iterations:  # ties: the later one, as TrainCheckpoints.best_iteration
            m = manager.metrics(it)
            if m is not None and SCORE in m and m[SCORE] >= best_score:
                best, best_score = it, m[SCORE]
        if best is None:
            raise CheckpointError(f"{where}: no checkpoint has a validation score (iterations {iterations}; the "
                                  "run validated never, or not yet): pass --which latest or an iteration")
        return best
    try:
        it = int(text)
    except ValueError:
        raise ConfigError(f"which {which!r}: expected best, latest or an iteration number") from None
    if it not in iterations:
        raise CheckpointError(f"{where}: no checkpoint of iteration {it} (it has {iterations})")
    return it


def _load_workdir(workdir: pathlib.Path, which, member) -> LoadedAgent:
    import orbax.checkpoint as ocp   # lazy: see run_checkpoints

    where = str(workdir / "checkpoints")
    manager = run_checkpoints(workdir)
    try:
        it = choose_iteration(manager, which, where=where)
        meta = dict(manager.restore(it, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"])
    finally:
        manager.close()
    step_dir = workdir.absolute() / "checkpoints" / str(it)
    model_meta = meta.get("model") or {}
    model = model_meta.get("model")
    if model not in MODELS:
        raise CheckpointError(f"{step_dir}: a run of model {model!r}, not a DUET / HAMT agent")
    config = config_from_dict(model, model_meta.get("config"), where=f"{step_dir}/meta")
    params = _restore_params(step_dir / "state")
    sweep = meta.get("sweep")
    if sweep:
        if member is None:
            raise CheckpointError(f"{step_dir}: a sweep run of {len(sweep)} members (seed, lr) {sweep}: choose one "
                                  "with member= (imaginejax export --member M)")
        if not 0 <= int(member) < len(sweep):
            raise ConfigError(f"member {member}: the sweep run has members 0..{len(sweep) - 1}")
        params = jax.tree_util.tree_map(lambda x: x[int(member)], params)
    elif member is not None:
        raise ConfigError(f"member {member}: {step_dir} is not a sweep run")
    return _agent(model, config, params, None, source=step_dir, iteration=int(it),
                  settings=model_meta.get("settings") or {})


def _restore_params(state_dir: pathlib.Path):
    """The `params` subtree of a saved TrainState as numpy arrays, shapes read from the checkpoint itself."""
    import orbax.checkpoint as ocp   # lazy: see run_checkpoints

    checkpointer = ocp.PyTreeCheckpointer()
    try:
        tree = checkpointer.metadata(state_dir).item_metadata.tree
        if not isinstance(tree, dict) or "params" not in tree:
            raise CheckpointError(f"{state_dir}: not a train state (no 'params'; entries: "
                                  f"{sorted(tree) if isinstance(tree, dict) else type(tree).__name__})")
        target = {"params": jax.tree_util.tree_map(lambda m: np.zeros((), m.dtype), tree["params"])}
        restore_args = jax.tree_util.tree_map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), target)
        restored = checkpointer.restore(state_dir, args=ocp.args.PyTreeRestore(
            item=target, restore_args=restore_args, partial_restore=True))
    except (ValueError, KeyError, TypeError, FileNotFoundError) as exc:
        raise CheckpointError(f"{state_dir}: cannot read the parameters ({type(exc).__name__}: {exc})") from exc
    return restored["params"]


def describe(agent: LoadedAgent) -> str:
    """One line: family, task, iteration, size, critic."""
    leaves = jax.tree_util.tree_leaves(agent.params)
    critic = "no critic" if agent.critic is None else "critic " + "x".join(
        str(s) for s in np.shape(agent.critic["hidden"]["kernel"]))
    it = "" if agent.iteration is None else f", iteration {agent.iteration}"
    return (f"{agent.family} ({agent.task}{it}): {len(leaves)} tensors, {sum(int(np.size(x)) for x in leaves):,} "
            f"values, {critic} [{agent.source}]")

