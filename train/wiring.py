"""The wiring of each task: ``setup(experiment) -> Setup`` builds what the train loop needs (loss, data,
initial parameters, validation) from an experiment's typed data (train/experiment.py, train/settings.py).

The functions are registered by task name (`TASKS`); an `Experiment` names its task, and `setup` looks
it up and checks that the experiment's settings are the ones the task reads. A task that trains
something itself (the REVERIE sample's base DUET) uses the run's ``mesh``, which `imaginejax train`
passes, so ``--devices N`` holds for the whole command.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os
import types
from typing import Any, Callable, Mapping, NamedTuple

import jax
import numpy as np

from imaginejax.checkpoints_convert.duet import import_duet_checkpoint
from imaginejax.agents import batching as BT
from imaginejax.agents import duet_agent as A
from imaginejax.agents import hamt_agent as H
from imaginejax.data import check as data_check
from imaginejax.data import sample_world
from imaginejax.data.r2r import Episode
from imaginejax.env import environment as E
from imaginejax.env.graphs import load_graphs
from imaginejax.errors import ConfigError
from imaginejax.eval.evaluator import GroundTruth, R2REvaluator
from imaginejax.models import duet
from imaginejax.train import demo, loop, reverie_base
from imaginejax.train import hamt_task as HT
from imaginejax.train import toy as T
from imaginejax.train.duet_task import DuetTask, tiny_model_config
from imaginejax.train.experiment import Experiment, Settings
from imaginejax.train.settings import (DuetR2RSettings, DuetReverieSampleSettings, DuetReverieSettings, DuetSampleSettings,
                            DuetTinySettings, HamtR2RSettings, HamtSampleSettings, ToySettings)


@dataclasses.dataclass
class Setup:
    """What `imaginejax.train.loop.train` needs besides the config."""

    loss_fn: Callable
    data: Any
    init_params: Any
    eval_fn: Callable | None = None
    device_inputs: Any = None
    model_meta: Mapping | None = None


class Task(NamedTuple):
    settings: type[Settings]
    build: Callable[..., Setup]


TASKS: dict[str, Task] = {}


def task(name: str, settings: type[Settings]):
    """Register ``build(experiment, mesh=None) -> Setup`` as the wiring of task ``name``."""
    def register(build):
        TASKS[name] = Task(settings, build)
        return build
    return register


def setup(experiment: Experiment, *, mesh=None) -> Setup:
    """The experiment's task built: loss, data, initial parameters, validation. mesh: the run's mesh,
    for a task that trains something itself (None: every device)."""
    if experiment.task not in TASKS:
        raise ConfigError(f"experiment {experiment.name!r}: unknown task {experiment.task!r}; tasks: {sorted(TASKS)}")
    wiring = TASKS[experiment.task]
    if not isinstance(experiment.settings, wiring.settings):
        raise ConfigError(f"experiment {experiment.name!r}: task {experiment.task!r} reads {wiring.settings.__name__}, "
                          f"not {type(experiment.settings).__name__}")
    return wiring.build(experiment, mesh=mesh)


# ----------------------------------------------------------------------------------------------------
# Shared checks


def _check_real_data(data_dir, **kwargs) -> None:
    """`imaginejax data check` of every file the run reads (all problems in one DataError), before the
    task is built and anything compiled: the same check `imaginejax predict` runs."""
    data_check.check_data(data_dir, **kwargs).raise_if_problems()


def _check_sample_data(world, *, task: str = "r2r", model: str = "duet", splits=("train", "val_unseen"),
                       imaginations=None, noun_phrases: bool = True, feat_dim: int,
                       imagination_dim: int | None = None) -> None:
    """The sample-world configs' data check: the same `imaginejax data check` as the real-data configs
    (:func:`_check_real_data`), of the bundled files the task reads, before it is built and anything
    compiled. imaginations: ``{split: store}`` (default: the bundled stores), False for a model without."""
    splits = tuple(splits)
    common = dict(model=model, view_features=world.view_features_path, feat_dim=feat_dim,
                  imagination_dim=imagination_dim)
    if task == "reverie":
        # one check per REVERIE version (the sample's train split is v2, its validation v1)
        for version in sorted({world.reverie_version(sp) for sp in splits}):
            group = tuple(sp for sp in splits if world.reverie_version(sp) == version)
            _check_real_data(world.root, task="reverie", splits=group, **common,
                             imaginations={sp: world.reverie_imagination_path(sp) for sp in group},
                             noun_phrases=False, object_features=world.object_features_path,
                             reverie_version=version, bbox_file=world.bbox_path)
        return
    if imaginations is None:
        imaginations = {sp: world.imagination_path(sp) for sp in splits}
    _check_real_data(world.root, task="r2r", splits=splits, **common, imaginations=imaginations,
                     noun_phrases={sp: world.noun_phrases_path(sp) for sp in splits} if noun_phrases else False)


def _require_settings(experiment: Experiment, settings: Settings, keys) -> None:
    """One ConfigError naming every real-data setting the experiment still lacks (settings: its
    settings with the data defaults filled in)."""
    missing = [k for k in keys if not getattr(settings, k)]
    if missing:
        raise ConfigError(f"config {experiment.name!r} needs settings {', '.join(missing)} "
                          "(see `imaginejax train --list` and the config's docstring)")


def _check_hamt_groups(experiment: Experiment, cfg) -> None:
    """The optimizer's never-trained parameters must be those of the model's fix_* flags."""
    want = HT.never_trained_patterns(cfg)
    if tuple(experiment.train.optimizer_config().never_trained_patterns) != want:
        raise ConfigError(f"config {experiment.name!r}: optimizer.never_trained_patterns "
                          f"{experiment.train.optimizer_config().never_trained_patterns} do not match the model's "
                          f"detached parameters {want}")


def _split_files(folder: str, pattern: str, splits) -> dict[str, str]:
    return {sp: os.path.join(folder, pattern.format(split=sp)) for sp in splits}


# ----------------------------------------------------------------------------------------------------
# The toy problem and the duet_tiny fixture


@task("toy", ToySettings)
def _toy(experiment: Experiment, mesh=None) -> Setup:
    s: ToySettings = experiment.settings
    examples = T.toy_examples(s.num_examples + s.num_val_examples, seed=s.data_seed)
    train_examples, val_examples = examples[:s.num_examples], examples[s.num_examples:]
    return Setup(
        loss_fn=functools.partial(T.toy_loss, dropout=s.dropout),
        data=T.toy_batches(train_examples, experiment.train.batch_size),
        init_params=T.init_toy,
        eval_fn=T.toy_eval_fn(val_examples),
        model_meta={"model": "toy"},
    )


def _dagger_loss(params, batch, rng, env, *, model_config, agent_config):
    return A.dagger_loss(params, batch, rng, env=env, model_config=model_config, agent_config=agent_config)


@task("duet_tiny", DuetTinySettings)
def _duet_tiny(experiment: Experiment, mesh=None) -> Setup:
    s: DuetTinySettings = experiment.settings
    ref = s.fixture_path()
    for name in ("episodes.json", "state_dict.pt"):
        if not (ref / name).is_file():
            raise ConfigError(f"config {experiment.name!r}: {ref / name} not found (settings.fixture_dir, "
                              "settings.data_root or $IMAGINEJAX_FIXTURES)")
    items = json.loads((ref / "episodes.json").read_text())["r2r"]["items"]
    params, _, model_config = import_duet_checkpoint(ref / "state_dict.pt", num_heads=4)
    graphs = load_graphs(s.connectivity_path(), sorted({it["scan"] for it in items}))
    world = E.build_world(graphs, candidate_order="viewpoint_id")  # the fixture's env sorted candidates
    noise = np.random.default_rng(s.feature_seed)
    table = noise.normal(size=(len(world.feature_keys), E.NUM_VIEWS, model_config.image_feat_size))
    episodes, imaginations, noun_phrases = [], {}, {}
    for it in items:
        flags = tuple(f == "True" for f in it["flags"])
        episodes.append(Episode(it["instr_id"], it["path_id"], it["scan"], tuple(it["path"]), float(it["heading"]),
                                it["instruction"], int(it["instr_id"].rsplit("_", 1)[1]), source=str(ref),
                                instr_encoding=tuple(it["instr_encoding"]), imagine_flags=flags))
        imaginations[it["instr_id"]] = noise.normal(
            size=(sum(flags), model_config.imagination_feat_size)).astype(np.float32)
        noun_phrases[it["instr_id"]] = it["noun_phrase_segs"]
    buckets = BT.BucketConfig(batch_size=experiment.train.batch_size, text_lengths=s.text_lengths,
                              imagination_counts=s.imagination_counts, max_path_len=s.max_path_len)
    agent = A.AgentConfig(n_max=A.safe_n_max(world, A.AgentConfig().max_action_len))
    env = A.make_env(world, table, model_config)

    def batch_of(group):
        return BT.make_batch(group, world, buckets, imaginations=imaginations, noun_phrase_segs=noun_phrases,
                             imagination_dim=model_config.imagination_feat_size)

    def bucket_of(i):
        return BT.pick_bucket(len(episodes[i].instr_encoding), buckets.text_lengths,
                              f"{episodes[i].instr_id}: instruction length")

    data = loop.BucketedBatches(len(episodes), buckets.batch_size, lambda idx: batch_of([episodes[i] for i in idx])[0],
                                bucket_of=bucket_of)
    eval_batches = [batch_of(group) for group in BT.bucketed_batches(episodes, buckets)]

    def predict(p, split):
        records = []
        for batch, meta in eval_batches:
            out = A.jit_rollout(p, batch, None, env=env, model_config=model_config, agent_config=agent,
                                mode="argmax")
            records += A.predictions(out, world, meta)
        return records

    evaluator = R2REvaluator([GroundTruth(e.instr_id, e.scan, e.path, e.heading, source=str(ref)) for e in episodes],
                             graphs)
    return Setup(
        loss_fn=functools.partial(_dagger_loss, model_config=model_config, agent_config=agent),
        data=data,
        init_params=params,
        eval_fn=loop.evaluator_eval_fn(predict, {"val_train_seen": evaluator}),
        device_inputs=env,
        model_meta={"model": "duet", "config": json.loads(model_config.to_json()),
                    "agent": {k: v for k, v in vars(agent).items()}},
    )


# ----------------------------------------------------------------------------------------------------
# DUET-Imagine


def _ablation_model_fields(s) -> dict:
    return {"bypass_imag_encoder": s.bypass_imag_encoder, "concat_imagine_with": s.concat_imagine_with}


@task("duet_r2r", DuetR2RSettings)
def _duet_r2r(experiment: Experiment, mesh=None) -> Setup:
    s: DuetR2RSettings = experiment.settings.with_data_defaults()
    _require_settings(experiment, s, ("data_dir", "view_features", "imagination_dir", "noun_phrase_dir",
                                      "init_checkpoint"))
    base, _, base_cfg = import_duet_checkpoint(s.init_checkpoint, num_heads=s.num_heads)
    cfg = duet.DuetConfig(**{**json.loads(base_cfg.to_json()), "use_imagination": True,
                             "imagination_feat_size": base_cfg.hidden_size, **_ablation_model_fields(s)})
    imagination_files = _split_files(s.imagination_store_dir(), s.imagination_pattern, s.splits)
    noun_phrase_files = _split_files(s.noun_phrase_dir, s.noun_phrase_pattern, s.splits)
    _check_real_data(s.data_dir, task="r2r", splits=s.splits, model="duet", view_features=s.view_features,
                     imaginations=imagination_files, noun_phrases=noun_phrase_files,
                     feat_dim=cfg.image_feat_size, imagination_dim=cfg.imagination_feat_size)
    task = DuetTask.from_data_dir(
        s.data_dir, cfg,
        A.AgentConfig(ml_weight=s.ml_weight, cosine_weight=s.cosine_weight, feat_dropout=s.feat_dropout,
                      sub_instruction_text=s.sub_instruction_text),
        view_features=s.view_features, imagination_files=imagination_files, noun_phrase_files=noun_phrase_files,
        splits=s.splits, batch_size=experiment.train.batch_size, seed=experiment.train.seed,
        compile_config=A.CompileConfig(unroll_steps=s.unroll_steps))   # how the rollouts compile (speed only)
    if s.teacher_plan:
        task = task.with_teacher_plan("train")
    params, _ = loop.initial_params(jax.random.PRNGKey(experiment.train.seed), lambda r: duet.init_duet(r, cfg), base,
                                    new_prefixes=("imagination_mlp", "imagination_type_embedding",
                                                  "imagination_encoder"))
    return Setup(
        loss_fn=task.loss_fn,
        data=task.batches("train", s.train_imaginations),
        init_params=params,
        eval_fn=task.eval_fn(s.eval_split, s.eval_imaginations, limit=s.eval_episodes),
        device_inputs=task.env,
        model_meta={"model": "duet", "config": json.loads(cfg.to_json())},
    )


@task("duet_sample", DuetSampleSettings)
def _duet_sample(experiment: Experiment, mesh=None) -> Setup:
    s: DuetSampleSettings = experiment.settings
    world = sample_world.load_sample_world()
    cfg = tiny_model_config(world.feat_dim, lad_fusion=s.lad_fusion, project_all_imaginations=s.project_all,
                            **_ablation_model_fields(s))
    agent = A.AgentConfig(n_max=s.train_map_nodes, alignment_loss=s.alignment_loss,
                          align_imaginations=s.align_imaginations, sub_instruction_text=s.sub_instruction_text)
    stores = None
    if s.imagination_dir:
        stores = _split_files(s.imagination_dir, s.imagination_pattern, ("train", "val_unseen"))
    _check_sample_data(world, imaginations=stores, feat_dim=cfg.image_feat_size,
                       imagination_dim=cfg.imagination_feat_size)
    task = DuetTask.from_sample_world(world, cfg, agent, batch_size=experiment.train.batch_size,
                                      seed=experiment.train.seed, imagination_files=stores)
    init = duet.init_duet(jax.random.PRNGKey(experiment.train.seed), cfg)
    params = demo.convert_base(types.SimpleNamespace(base_checkpoint=s.base_checkpoint), init, cfg)
    return Setup(
        loss_fn=task.loss_fn,
        data=task.batches("train", s.train_imaginations),
        init_params=params,
        eval_fn=task.eval_fn("val_unseen", s.eval_imaginations),
        device_inputs=task.env,
        model_meta={"model": "duet", "config": json.loads(cfg.to_json())},
    )


@task("duet_reverie_sample", DuetReverieSampleSettings)
def _duet_reverie_sample(experiment: Experiment, mesh=None) -> Setup:
    """mesh: where the base REVERIE DUET trains (the train command passes the run's, so --devices holds;
    None: every device)."""
    s: DuetReverieSampleSettings = experiment.settings
    world = sample_world.load_sample_world()
    cfg = tiny_model_config(world.feat_dim, obj_feat_size=world.feat_dim)
    agent = A.AgentConfig(n_max=s.train_map_nodes, alignment_loss=s.alignment_loss, detach_text=s.detach_text)
    split = s.eval_split
    _check_sample_data(world, task="reverie", splits=("train", split), feat_dim=cfg.image_feat_size,
                       imagination_dim=cfg.imagination_feat_size)
    task = DuetTask.from_sample_world(world, cfg, agent, splits=("train", split),
                                      batch_size=experiment.train.batch_size, seed=experiment.train.seed,
                                      task="reverie")
    init = duet.init_duet(jax.random.PRNGKey(experiment.train.seed), cfg)
    params = reverie_base.reverie_base_params(
        task, init, cfg, base_checkpoint=s.base_checkpoint, base_iters=s.base_iters, base_lr=s.base_lr,
        base_workdir=s.base_workdir, seed=experiment.train.seed, batch_size=experiment.train.batch_size,
        progress=experiment.train.progress, mesh=mesh)
    return Setup(
        loss_fn=task.loss_fn,
        data=task.batches("train", s.train_imaginations),
        init_params=params,
        eval_fn=task.eval_fn(split, s.eval_imaginations),
        device_inputs=task.env,
        model_meta={"model": "duet", "task": "reverie", "config": json.loads(cfg.to_json())},
    )


@task("duet_reverie", DuetReverieSettings)
def _duet_reverie(experiment: Experiment, mesh=None) -> Setup:
    s: DuetReverieSettings = experiment.settings.with_data_defaults()
    _require_settings(experiment, s, ("data_dir", "view_features", "object_features", "imagination_dir",
                                      "imagination_pattern", "init_checkpoint"))
    versions = dict(s.versions)
    base, _, base_cfg = import_duet_checkpoint(s.init_checkpoint, num_heads=s.num_heads)
    if not base_cfg.obj_feat_size:
        raise ConfigError(f"{s.init_checkpoint}: not a REVERIE DUET checkpoint (no object-grounding head)")
    cfg = duet.DuetConfig(**{**json.loads(base_cfg.to_json()), "use_imagination": True,
                             "imagination_feat_size": base_cfg.hidden_size})
    imagination_files = _split_files(s.imagination_dir, s.imagination_pattern, s.splits)
    # one data check per REVERIE version (e.g. v2 train with v1 validation)
    for version in sorted({versions.get(sp, "v1") for sp in s.splits}):
        group = tuple(sp for sp in s.splits if versions.get(sp, "v1") == version)
        _check_real_data(s.data_dir, task="reverie", splits=group, model="duet", view_features=s.view_features,
                         imaginations={sp: imagination_files[sp] for sp in group}, noun_phrases=False,
                         object_features=s.object_features, feat_dim=cfg.image_feat_size,
                         imagination_dim=cfg.imagination_feat_size, reverie_version=version,
                         bbox_file=s.bbox_file)
    task = DuetTask.from_reverie_data_dir(
        s.data_dir, cfg,
        A.AgentConfig(ml_weight=s.ml_weight, cosine_weight=s.cosine_weight, feat_dropout=s.feat_dropout,
                      detach_text=s.detach_text),
        view_features=s.view_features, object_features=s.object_features,
        imagination_files=imagination_files, splits=s.splits, versions=versions, bbox_file=s.bbox_file,
        batch_size=experiment.train.batch_size, seed=experiment.train.seed, max_objects=s.max_objects,
        compile_config=A.CompileConfig(unroll_steps=s.unroll_steps))   # how the rollouts compile (speed only)
    params, _ = loop.initial_params(jax.random.PRNGKey(experiment.train.seed), lambda r: duet.init_duet(r, cfg), base)
    return Setup(
        loss_fn=task.loss_fn,
        data=task.batches("train", s.train_imaginations),
        init_params=params,
        eval_fn=task.eval_fn(s.eval_split, s.eval_imaginations),
        device_inputs=task.env,
        model_meta={"model": "duet", "task": "reverie", "config": json.loads(cfg.to_json())},
    )


# ----------------------------------------------------------------------------------------------------
# HAMT-Imagine


@task("hamt_r2r", HamtR2RSettings)
def _hamt_r2r(experiment: Experiment, mesh=None) -> Setup:
    s: HamtR2RSettings = experiment.settings.with_data_defaults()
    _require_settings(experiment, s, ("data_dir", "view_features", "imagination_dir", "noun_phrase_dir",
                                      "init_checkpoint"))
    base, base_cfg = HT.import_base_checkpoint(s.init_checkpoint, num_heads=s.num_heads)
    # bypass imagination tokens are feature + type embedding: the feature size is the hidden size (768)
    cfg = dataclasses.replace(base_cfg, imagine=True, imagine_feat_size=base_cfg.hidden_size,
                              bypass_imag_encoder=s.bypass_imag_encoder, concat_imagine_with=s.concat_imagine_with)
    _check_hamt_groups(experiment, cfg)
    imagination_files = _split_files(s.imagination_dir, s.imagination_pattern, s.splits)
    noun_phrase_files = _split_files(s.noun_phrase_dir, s.noun_phrase_pattern, s.splits)
    _check_real_data(s.data_dir, task="r2r", splits=s.splits, model="hamt", view_features=s.view_features,
                     imaginations=imagination_files, noun_phrases=noun_phrase_files,
                     feat_dim=cfg.image_feat_size, imagination_dim=cfg.imagine_feat_size)
    agent = H.HamtAgentConfig(ml_weight=s.ml_weight, cosine_weight=s.cosine_weight, feat_dropout=s.feat_dropout,
                              critic_dropout=s.critic_dropout)
    task = HT.HamtTask.from_data_dir(
        s.data_dir, cfg, agent, view_features=s.view_features, imagination_files=imagination_files,
        noun_phrase_files=noun_phrase_files, splits=s.splits, batch_size=experiment.train.batch_size,
        seed=experiment.train.seed)
    params, _ = HT.imagine_params_from_base(jax.random.PRNGKey(experiment.train.seed), cfg, base)
    return Setup(loss_fn=task.loss_fn_for(s.train_imaginations), data=task.batches("train", s.train_imaginations),
                 init_params=params, eval_fn=task.eval_fn(s.eval_split, s.eval_imaginations, limit=s.eval_episodes),
                 device_inputs=task.env, model_meta={"model": "hamt", "config": dataclasses.asdict(cfg), "agent": dataclasses.asdict(agent)})


@task("hamt_sample", HamtSampleSettings)
def _hamt_sample(experiment: Experiment, mesh=None) -> Setup:
    s: HamtSampleSettings = experiment.settings
    world = sample_world.load_sample_world()
    cfg = HT.tiny_hamt_config(world.feat_dim)
    _check_hamt_groups(experiment, cfg)
    _check_sample_data(world, model="hamt", imaginations=None if cfg.imagine else False, noun_phrases=cfg.imagine,
                       feat_dim=cfg.image_feat_size, imagination_dim=cfg.imagine_feat_size if cfg.imagine else None)
    task = HT.HamtTask.from_sample_world(world, cfg, batch_size=experiment.train.batch_size,
                                         seed=experiment.train.seed)
    base, _ = HT.import_base_checkpoint(s.base_checkpoint or HT.bundled_base_checkpoint(), cfg)
    params, _ = HT.imagine_params_from_base(jax.random.PRNGKey(experiment.train.seed), cfg, base)
    return Setup(loss_fn=task.loss_fn_for(s.train_imaginations), data=task.batches("train", s.train_imaginations),
                 init_params=params, eval_fn=task.eval_fn("val_unseen", s.eval_imaginations), device_inputs=task.env,
                 model_meta={"model": "hamt", "config": dataclasses.asdict(cfg),
                             "agent": dataclasses.asdict(task.agent_config)})
