"""Experiment configs: one Python function per experiment, its docstring says how to run it, on what,
for how long, and what it should give.

A config function returns an `Experiment`: the `TrainConfig` of the loop, free-form `settings` (data
folders, model size, initial checkpoint, ...), an optional `Sweep`, and `setup(experiment) -> Setup`,
which builds the loss, the data, the initial parameters and the validation for the loop (a setup that
trains something itself takes a `mesh` keyword too, which `imaginejax train` fills with the run's mesh).
`get_experiment(name, overrides)` applies command-line overrides:

  iters=2000  seed=1  compute_dtype=bfloat16     TrainConfig fields
  optimizer.lr=2e-5  optimizer.chunk=2000        ThreeStageConfig fields (optimizer.iters follows iters)
  sweep.seeds=0,1,2  sweep.learning_rates=1e-5,2e-5
  settings.num_examples=64 (or num_examples=64)  the experiment's settings

Values are Python literals (`ast.literal_eval`), anything else is taken as a string.
"""
from __future__ import annotations

import ast
import dataclasses
import os
from typing import Any, Callable, Mapping

from imaginejax.data import layout
from imaginejax.errors import ConfigError
from imaginejax.optim.three_stage import ThreeStageConfig
from imaginejax.train.loop import Sweep, TrainConfig


@dataclasses.dataclass
class Setup:
    """What `imaginejax.train.loop.train` needs besides the config."""

    loss_fn: Callable
    data: Any
    init_params: Any
    eval_fn: Callable | None = None
    device_inputs: Any = None
    model_meta: Mapping | None = None


@dataclasses.dataclass(frozen=True)
class Experiment:
    name: str
    train: TrainConfig
    settings: Mapping[str, Any]
    setup: Callable[["Experiment"], Setup]
    sweep: Sweep | None = None


# The real-data R2R layout both paper configs read (official file names; paths given by the user).
_R2R_DATA_SETTINGS = {
    "data_dir": None, "view_features": None, "imagination_dir": None, "noun_phrase_dir": None,
    "imagination_pattern": layout.IMAGINATION_PATTERN, "noun_phrase_pattern": layout.NOUN_PHRASE_PATTERN,
    "init_checkpoint": None, "num_heads": 12, "splits": ("train", "val_seen", "val_unseen"),
    "eval_episodes": None,
}


# The imagination modes of the paper's ablations (train/duet_task.py designs them; the original code has
# none): every mode at test time (the validation); in training only those that change what is learnt
# (null / wrong are test-time probes of a trained agent).
EVAL_IMAGINATIONS = ("normal", "null", "wrong", "goal", "none")
TRAIN_IMAGINATIONS = ("normal", "goal", "none")
# REVERIE has one (goal) imagination per instruction: 'goal' would be 'normal' again.
REVERIE_EVAL_IMAGINATIONS = ("normal", "null", "wrong", "none")
REVERIE_TRAIN_IMAGINATIONS = ("normal", "none")
CONCAT_IMAGINE_WITH = ("language", "visual")


def _one_of(name: str, value, allowed, why: str = "") -> None:
    if isinstance(value, bool) or value not in allowed:   # True == 1 must not pass for a name
        raise ConfigError(f"settings.{name}: {value!r} is not one of {'|'.join(map(str, allowed))}{why}")


def _flag(name: str, value) -> None:
    # a typed literal only: bool('false') would be True
    if not isinstance(value, bool):
        raise ConfigError(f"settings.{name}: {value!r} is not True|False")


def _check_eval_split(experiment: Experiment) -> None:
    """The validation's split is loaded and is the one the best checkpoint is kept by; otherwise the
    run would stop at its first validation, after the training step has compiled and run."""
    s = experiment.settings
    split, splits = s["eval_split"], tuple(s["splits"])
    if split not in splits:
        raise ConfigError(f"settings.eval_split: {split!r} is not one of settings.splits ({'|'.join(splits)})")
    if split == "test":
        raise ConfigError("settings.eval_split: 'test' has no ground-truth paths to validate on "
                          "(`imaginejax predict` writes its submission)")
    if experiment.train.best_split != split:
        raise ConfigError(f"settings.eval_split: {split!r} is validated but best_split is "
                          f"{experiment.train.best_split!r}; override best_split={split} too")
    limit = s.get("eval_episodes")
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
        raise ConfigError(f"settings.eval_episodes: {limit!r} is not a positive integer (None: the whole split)")


def _check_imagination_modes(experiment: Experiment, *, reverie: bool = False) -> None:
    s = experiment.settings
    if reverie:
        why = " (REVERIE's one imagination per instruction is the goal's: 'goal' is 'normal')"
        _one_of("eval_imaginations", s["eval_imaginations"], REVERIE_EVAL_IMAGINATIONS,
                why if s["eval_imaginations"] == "goal" else "")
        _one_of("train_imaginations", s["train_imaginations"], REVERIE_TRAIN_IMAGINATIONS,
                why if s["train_imaginations"] == "goal" else " (null / wrong are test-time ablations)")
    else:
        _one_of("eval_imaginations", s["eval_imaginations"], EVAL_IMAGINATIONS)
        _one_of("train_imaginations", s["train_imaginations"], TRAIN_IMAGINATIONS,
                " (null / wrong are test-time ablations)")


def _check_duet_r2r_settings(experiment: Experiment) -> None:
    """The duet_imagine_r2r ablation settings, before any file is read."""
    s = experiment.settings
    _check_imagination_modes(experiment)
    for name in ("sub_instruction_text", "bypass_imag_encoder", "unroll_steps", "teacher_plan"):
        _flag(name, s[name])
    _one_of("concat_imagine_with", s["concat_imagine_with"], CONCAT_IMAGINE_WITH)
    if s["imagine_features_type"] is not None:
        _one_of("imagine_features_type", s["imagine_features_type"], tuple(IMAGINATION_FEATURE_DIRS) + (None,))
    if s["sub_instruction_text"] and s["eval_imaginations"] == "wrong":
        # the text substitute reads the flags and the instruction, never the imagination features
        raise ConfigError("settings.eval_imaginations: 'wrong' with settings.sub_instruction_text=True would be "
                          "'normal' (the sub-instruction text reads no imagination features); "
                          "use normal|null|goal|none")
    _check_eval_split(experiment)


def _check_hamt_r2r_settings(experiment: Experiment) -> None:
    """The hamt_imagine_r2r ablation settings, before any file is read."""
    s = experiment.settings
    _check_imagination_modes(experiment)
    _flag("bypass_imag_encoder", s["bypass_imag_encoder"])
    _one_of("concat_imagine_with", s["concat_imagine_with"], CONCAT_IMAGINE_WITH)
    _flag("sub_instruction_text", s["sub_instruction_text"])
    if s["sub_instruction_text"]:
        raise ConfigError("settings.sub_instruction_text: HAMT-Imagine has no sub-instruction-text variant in the "
                          "paper / original code (allowed: False; the variant is DUET-Imagine's, duet_imagine_r2r)")
    _check_eval_split(experiment)


def _check_real_data(experiment: Experiment, **kwargs) -> None:
    """`imaginejax data check` of every file the run reads (all problems in one DataError), before the
    task is built and anything compiled: the same check `imaginejax predict` runs."""
    from imaginejax.data.check import check_data

    check_data(experiment.settings["data_dir"], **kwargs).raise_if_problems()


def _check_sample_data(world, *, task: str = "r2r", model: str = "duet", splits=("train", "val_unseen"),
                       imaginations=None, noun_phrases: bool = True, feat_dim: int,
                       imagination_dim: int | None = None) -> None:
    """The sample-world configs' data check: the same `imaginejax data check` as the real-data configs
    (:func:`_check_real_data`), of the bundled files the task reads, before it is built and anything
    compiled. imaginations: ``{split: store}`` (default: the bundled stores), False for a model without."""
    from imaginejax.data.check import check_data

    splits = tuple(splits)
    common = dict(model=model, view_features=world.view_features_path, feat_dim=feat_dim,
                  imagination_dim=imagination_dim)
    if task == "reverie":
        # one check per REVERIE version (the sample's train split is v2, its validation v1)
        for version in sorted({world.reverie_version(sp) for sp in splits}):
            group = tuple(sp for sp in splits if world.reverie_version(sp) == version)
            check_data(world.root, task="reverie", splits=group, **common,
                       imaginations={sp: world.reverie_imagination_path(sp) for sp in group}, noun_phrases=False,
                       object_features=world.object_features_path, reverie_version=version,
                       bbox_file=world.bbox_path).raise_if_problems()
        return
    if imaginations is None:
        imaginations = {sp: world.imagination_path(sp) for sp in splits}
    check_data(world.root, task="r2r", splits=splits, **common, imaginations=imaginations,
               noun_phrases={sp: world.noun_phrases_path(sp) for sp in splits} if noun_phrases else False,
               ).raise_if_problems()


def _with_data_defaults(experiment: Experiment, model: str) -> Experiment:
    """The experiment with its unset store settings at the official names under settings.data_dir
    (imaginejax/data/layout.py): view_features, noun_phrase_dir, object_features (REVERIE), and
    imagination_dir (the off-the-shelf ViT store folder; with imagine_features_type, the features folder
    holding the store folders). REVERIE's imagination stores have no public name: never defaulted."""
    s = dict(experiment.settings)
    d = s.get("data_dir")
    if not d:
        return experiment
    defaults = {"view_features": layout.view_features(d, model),
                "noun_phrase_dir": os.path.join(d, layout.NOUN_PHRASE_DIR),
                "object_features": layout.object_features(d)}
    if s.get("imagination_pattern") == layout.IMAGINATION_PATTERN:
        defaults["imagination_dir"] = (os.path.join(d, layout.FEATURES_DIR) if s.get("imagine_features_type")
                                       else os.path.join(d, layout.FEATURES_DIR, layout.IMAGINATION_DIR))
    for k, v in defaults.items():
        if k in s and not s[k]:
            s[k] = v
    return dataclasses.replace(experiment, settings=s)


def _require_settings(experiment: Experiment, keys) -> None:
    """One ConfigError naming every real-data setting the experiment still lacks."""
    missing = [k for k in keys if not experiment.settings.get(k)]
    if missing:
        raise ConfigError(f"config {experiment.name!r} needs settings {', '.join(missing)} "
                          "(see `imaginejax train --list` and the config's docstring)")


# ----------------------------------------------------------------------------------------------------
# Configs


def toy() -> Experiment:
    """The train loop end to end on the toy problem of `train/toy.py` (DUET-Imagine's parameter groups,
    two shape buckets, dropout, a validation with 'sr'/'spl' names).

    Command:  imaginejax train --config toy --workdir /tmp/toy
    Hardware: any CPU (the batch of 8 is split over every device: 1, 2, 4 or 8).
    Runtime:  about 35 s on 2 shared CPU cores with 4 forced host devices, most of it compilation
              (2 buckets); the steady state is a few hundred it/s.
    Expected (measured, seed 0, 4 CPU devices): the train loss (mse + 0.1 alignment) is 0.34 over the
              first window of 20 iterations and 0.19 over the last; val_unseen "sr" (100 / (1 + mse))
              rises from 74.4 at iteration 50 to 88.7 at 300; checkpoint 300 (latest and best by
              sr + spl) stays in /tmp/toy/checkpoints.
    """
    optimizer = ThreeStageConfig(iters=300, lr=1e-2)
    return Experiment(
        name="toy",
        train=TrainConfig(iters=300, batch_size=8, optimizer=optimizer, log_every=20, eval_every=50,
                          checkpoint_every=50),
        settings={"num_examples": 64, "num_val_examples": 24, "data_seed": 1234, "dropout": 0.1},
        setup=_toy_setup,
    )


def _toy_setup(experiment: Experiment) -> Setup:
    import functools

    from imaginejax.train import toy as T

    s = experiment.settings
    examples = T.toy_examples(int(s["num_examples"]) + int(s["num_val_examples"]), seed=int(s["data_seed"]))
    train_examples, val_examples = examples[:int(s["num_examples"])], examples[int(s["num_examples"]):]
    return Setup(
        loss_fn=functools.partial(T.toy_loss, dropout=float(s["dropout"])),
        data=T.toy_batches(train_examples, experiment.train.batch_size),
        init_params=T.init_toy,
        eval_fn=T.toy_eval_fn(val_examples),
        model_meta={"model": "toy"},
    )


# The original's AdamW groups are [contrastive_alignment_model, imagine_embeddings, rest]: the
# transformer imagination encoder (part of imagine_embeddings) trains with the type embedding. For a
# model without it these patterns give exactly the default groups.
_IMAGINE_EMBEDDINGS = dict(imagination_type_embedding_pattern=r"^(imagination_type_embedding|imagination_encoder)/",
                           base_pattern=r"^(?!imagination_mlp/|imagination_type_embedding/|imagination_encoder/)")

# settings.imagine_features_type (the original's --imagine_features_type) -> the official store folder
IMAGINATION_FEATURE_DIRS = {"off-the-shelf-vit": "vit-off-the-shelf-imagination-features-v2",
                            "hamt-vit": "vit-hamt-imagination-features-v2"}

# The model ablations that are settings of the R2R configs, duet_imagine_sample, duet_imagine_r2r and
# hamt_imagine_r2r (which refuses sub_instruction_text=True; see their docstrings).
_MODEL_ABLATIONS = {"sub_instruction_text": False, "bypass_imag_encoder": True, "concat_imagine_with": "language"}


def _ablation_model_fields(s) -> dict:
    return {"bypass_imag_encoder": bool(s["bypass_imag_encoder"]),
            "concat_imagine_with": str(s["concat_imagine_with"])}


def duet_imagine_r2r() -> Experiment:
    """DUET-Imagine finetuning on R2R with the three-stage schedule (the paper's R2R result).

    Command:  imaginejax train --config duet_imagine_r2r --workdir runs/duet_imagine_r2r --override \\
                settings.data_dir=DATA settings.init_checkpoint=ckpts/duet_r2r/best_val_unseen
              The stores default to the official names under DATA (imaginejax/data/layout.py; set
              settings.view_features / imagination_dir / noun_phrase_dir to use others):
              DATA/features/pth_vit_base_patch16_224_imagenet.hdf5,
              DATA/features/vit-off-the-shelf-imagination-features-v2/, DATA/FGR2R_nounphrase_segmentations/.
              DATA is laid out like the public data (connectivity/, R2R/, FGR2R/ with FGR2R_train.json,
              R2R-Imagine/generated_flags_{split}.json); imagination stores are
              pth_vit_base_patch16_224_imagenet_imagine_{split}.hdf5 and noun phrases
              fgr2r_nounphrase_segmentation_data_{split}.json (the official file names; another store, e.g.
              the finetuned-ViT features, is one override away). init_checkpoint: the DUET R2R
              `best_val_unseen` in the original PyTorch layout; the imagination MLP and type embedding it
              lacks start from N(0, 0.02).
    Ablations (settings; defaults = the paper; checked at setup, a bad value is a ConfigError naming it):
              eval_imaginations=normal|null|wrong|goal|none   the validation's test-time imaginations
                                          (train/duet_task.py: null = every imagination masked, wrong =
                                          another instruction's, goal = the last one only, none = no
                                          imagination tokens); default normal
              train_imaginations=normal|goal|none   the training batches' imaginations (null / wrong
                                          are test-time ablations only); default normal
              sub_instruction_text=True   each imagination token replaced by the mean language output
                                          over its sub-instruction's tokens (instr_segmentation_indices of
                                          the noun-phrase files; type embedding kept, no MLP / alignment
                                          loss); refuses eval_imaginations=wrong (it reads no features)
              bypass_imag_encoder=False   the transformer imagination encoder (ImagineEmbeddings, 2 layers)
              concat_imagine_with=language|visual   visual: imaginations in the visual streams of both
                                          cross-modal encoders
              imagine_features_type=off-the-shelf-vit|hamt-vit   the store: imagination_dir is then the
                                          features folder holding the official store folders
                                          vit-off-the-shelf-imagination-features-v2 (paper) /
                                          vit-hamt-imagination-features-v2 (the HAMT-finetuned ViT);
                                          None (default): imagination_dir is the store folder itself.
                                          A missing store file is a DataError naming it.
    Hardware: one GPU (batch 8), or a mesh of 2, 4 or 8 devices with the batch split over them.
    Runtime:  100k iterations; not measured (no real features or GPU on the project machines).
              A quick try: iters=N with settings.eval_episodes=M (validate on the eval split's first M
              episodes, file order: not the split's score; default None, the whole split).
    Expected: the original's run reports val_unseen SR 71.90 / SPL 60.41 (the released checkpoint,
              iteration 44000 of stage 2: SR 72.12 / SPL 60.48); the best checkpoint is kept by
              val_unseen SR + SPL.
    Schedule: the original's 2000-iteration chunks (stage 1 = iterations 1..26,000, stage 2 to 50,000),
              lr 1e-5, AdamW wd 0.01, clip 40, ml_weight 0.2, validation every 2000 iterations.
    Speed:    settings.unroll_steps=True (AgentConfig.unroll_steps): the training rollouts' 15 steps are
              compiled unrolled, minutes more compile once for a faster step all run long
              (benchmarks/README.md); False compiles the rolled loop. settings.teacher_plan=True
              (DuetTask.with_teacher_plan): the teacher rollouts run only the steps and GraphMap
              widths teacher forcing reaches on the train split, as the original, which pads to the
              batch and stops early: on R2R train 7 steps of 15 / 20 / 25 / 30 / 35 / 39 / 44 slots
              instead of 15 steps of up to 65 (results unchanged).
    The wiring is exercised on the bundled sample world, which has the same layout (tests).
    """
    optimizer = ThreeStageConfig(iters=100_000, lr=1e-5, chunk=2000, **_IMAGINE_EMBEDDINGS)
    return Experiment(
        name="duet_imagine_r2r",
        train=TrainConfig(iters=100_000, batch_size=8, optimizer=optimizer, log_every=2000,
                          eval_every=2000, checkpoint_every=2000),
        settings={**_R2R_DATA_SETTINGS,
                  "ml_weight": 0.2, "cosine_weight": 0.5, "feat_dropout": 0.4, "eval_split": "val_unseen",
                  "imagine_features_type": None, "unroll_steps": True, "teacher_plan": True,
                  "train_imaginations": "normal", "eval_imaginations": "normal", **_MODEL_ABLATIONS},
        setup=_duet_setup,
    )


def _duet_setup(experiment: Experiment) -> Setup:
    import json
    import os

    import jax

    from imaginejax.checkpoints_convert.duet import import_duet_checkpoint
    from imaginejax.agents import duet_agent as A
    from imaginejax.models import duet
    from imaginejax.train.duet_task import DuetTask
    from imaginejax.train.loop import initial_params

    experiment = _with_data_defaults(experiment, "duet")
    s = experiment.settings
    _check_duet_r2r_settings(experiment)
    _require_settings(experiment, ("data_dir", "view_features", "imagination_dir", "noun_phrase_dir",
                                   "init_checkpoint"))
    base, _, base_cfg = import_duet_checkpoint(s["init_checkpoint"], num_heads=int(s["num_heads"]))
    cfg = duet.DuetConfig(**{**json.loads(base_cfg.to_json()), "use_imagination": True,
                             "imagination_feat_size": base_cfg.hidden_size, **_ablation_model_fields(s)})
    splits = tuple(s["splits"])
    store_dir = s["imagination_dir"]
    if s["imagine_features_type"] is not None:
        store_dir = os.path.join(store_dir, IMAGINATION_FEATURE_DIRS[s["imagine_features_type"]])
    imagination_files = {sp: os.path.join(store_dir, s["imagination_pattern"].format(split=sp)) for sp in splits}
    noun_phrase_files = {sp: os.path.join(s["noun_phrase_dir"], s["noun_phrase_pattern"].format(split=sp))
                         for sp in splits}
    _check_real_data(experiment, task="r2r", splits=splits, model="duet", view_features=s["view_features"],
                     imaginations=imagination_files, noun_phrases=noun_phrase_files,
                     feat_dim=cfg.image_feat_size, imagination_dim=cfg.imagination_feat_size)
    task = DuetTask.from_data_dir(
        s["data_dir"], cfg,
        A.AgentConfig(ml_weight=float(s["ml_weight"]), cosine_weight=float(s["cosine_weight"]),
                      feat_dropout=float(s["feat_dropout"]), sub_instruction_text=s["sub_instruction_text"],
                      unroll_steps=s["unroll_steps"]),
        view_features=s["view_features"], imagination_files=imagination_files, noun_phrase_files=noun_phrase_files,
        splits=splits, batch_size=experiment.train.batch_size, seed=experiment.train.seed)
    if s["teacher_plan"]:
        task = task.with_teacher_plan("train")
    params, _ = initial_params(jax.random.PRNGKey(experiment.train.seed), lambda r: duet.init_duet(r, cfg), base,
                               new_prefixes=("imagination_mlp", "imagination_type_embedding", "imagination_encoder"))
    return Setup(
        loss_fn=task.loss_fn,
        data=task.batches("train", s["train_imaginations"]),
        init_params=params,
        eval_fn=task.eval_fn(str(s["eval_split"]), s["eval_imaginations"], limit=s["eval_episodes"]),
        device_inputs=task.env,
        model_meta={"model": "duet", "config": json.loads(cfg.to_json())},
    )


def duet_tiny() -> Experiment:
    """DAgger finetuning of the duet_tiny fixture model (H64, 2/1/2 layers) on the fixture's 3 R2R
    episodes, the DUET-Imagine loss and rollout of `imaginejax.agents.duet_agent` end to end: the
    device-resident environment, bucketed `AgentBatch`es, the three-stage schedule, and validation by
    argmax rollouts scored with R2REvaluator (split 'val_train_seen', the training episodes, as the
    original's val_train_seen). View features and imaginations are seeded noise (the fixture ships
    none): this checks the training machinery, not navigation skill.

    Command:  imaginejax train --config duet_tiny --workdir /tmp/duet_tiny   (from the repository root;
              settings.fixture_dir / settings.connectivity_dir point elsewhere)
    Hardware: any CPU; the batch of 4 is split over 1, 2 or 4 devices.
    Runtime:  measured 8 min on 2 CPU cores shared with a test run (1 device): 3 min compiling the
              DAgger gradient, about 1 min the argmax rollout, 0.4 it/s after that.
    Expected (measured, 1 CPU device): finite losses that do not fall on noise features (means over
              windows of 5 iterations: 5.55, 6.91, 6.55, 7.50; the sampled rollout changes every
              iteration); the imagination parts train alone in stage 1 (iterations 1-5);
              val_train_seen SR 0 / SPL 0 (nav error 10.2 m, oracle SR 33.3) at iterations 10 and 20;
              the kept checkpoint is 20 (latest, and best by sr + spl on a tie, as the original's >=).
    """
    optimizer = ThreeStageConfig(iters=20, lr=1e-4)
    return Experiment(
        name="duet_tiny",
        train=TrainConfig(iters=20, batch_size=4, optimizer=optimizer, log_every=5, eval_every=10,
                          checkpoint_every=10, best_split="val_train_seen"),
        settings={"fixture_dir": "tests/data/reference/duet_tiny", "connectivity_dir": "tests/data/connectivity",
                  "feature_seed": 0, "text_lengths": (24, 32), "imagination_counts": (4,), "max_path_len": 8},
        setup=_duet_tiny_setup,
    )


def _dagger_loss(params, batch, rng, env, *, model_config, agent_config):
    from imaginejax.agents import duet_agent

    return duet_agent.dagger_loss(params, batch, rng, env=env, model_config=model_config,
                                  agent_config=agent_config)


def _duet_tiny_setup(experiment: Experiment) -> Setup:
    import functools
    import json
    import pathlib

    import numpy as np

    from imaginejax.checkpoints_convert.duet import import_duet_checkpoint
    from imaginejax.agents import batching as BT
    from imaginejax.agents import duet_agent as A
    from imaginejax.data.r2r import Episode
    from imaginejax.env import environment as E
    from imaginejax.env.graphs import load_graphs
    from imaginejax.eval.evaluator import GroundTruth, R2REvaluator
    from imaginejax.train.loop import BucketedBatches, evaluator_eval_fn

    s = experiment.settings
    ref = pathlib.Path(s["fixture_dir"])
    for name in ("episodes.json", "state_dict.pt"):
        if not (ref / name).is_file():
            raise ConfigError(f"config {experiment.name!r}: {ref / name} not found (settings.fixture_dir; run from the "
                              "repository root)")
    items = json.loads((ref / "episodes.json").read_text())["r2r"]["items"]
    params, _, model_config = import_duet_checkpoint(ref / "state_dict.pt", num_heads=4)
    graphs = load_graphs(s["connectivity_dir"], sorted({it["scan"] for it in items}))
    world = E.build_world(graphs, candidate_order="viewpoint_id")  # the fixture's env sorted candidates
    noise = np.random.default_rng(int(s["feature_seed"]))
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
    buckets = BT.BucketConfig(batch_size=experiment.train.batch_size, text_lengths=tuple(s["text_lengths"]),
                              imagination_counts=tuple(s["imagination_counts"]), max_path_len=int(s["max_path_len"]))
    agent = A.AgentConfig(n_max=A.safe_n_max(world, A.AgentConfig().max_action_len))
    env = A.make_env(world, table, model_config)

    def batch_of(group):
        return BT.make_batch(group, world, buckets, imaginations=imaginations, noun_phrase_segs=noun_phrases,
                             imagination_dim=model_config.imagination_feat_size)

    data = BucketedBatches(len(episodes), buckets.batch_size, lambda idx: batch_of([episodes[i] for i in idx])[0],
                           bucket_of=lambda i: BT.pick_bucket(len(episodes[i].instr_encoding), buckets.text_lengths,
                                                              f"{episodes[i].instr_id}: instruction length"))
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
        eval_fn=evaluator_eval_fn(predict, {"val_train_seen": evaluator}),
        device_inputs=env,
        model_meta={"model": "duet", "config": json.loads(model_config.to_json()),
                    "agent": {k: v for k, v in vars(agent).items()}},
    )


def duet_imagine_sample() -> Experiment:
    """Three-stage DUET-Imagine finetuning on the bundled sample world, from the bundled base DUET
    (the main job's step 4 as a config, with the paper's ablations as settings).

    Command:  imaginejax train --config duet_imagine_sample --workdir runs/sample
              ablations (settings): alignment_loss=cosine|infonce|none, align_imaginations=False (raw
              imagination tokens, no MLP), project_all=True, lad_fusion=True (LAD late fusion),
              eval_imaginations=normal|none|null|wrong|goal (test-time mode of the validation),
              train_imaginations=normal|none|goal, base_checkpoint=PATH (original PyTorch layout),
              sub_instruction_text=True (each imagination token replaced by the mean language output over
              its sub-instruction's tokens; type embedding kept, no MLP / alignment loss),
              bypass_imag_encoder=False (the transformer imagination encoder), concat_imagine_with=visual
              (imaginations in the visual streams of both cross-modal encoders), imagination_dir=DIR (another
              imagination store: DIR/imagination_pattern per split, default the bundled features/
              imaginations_{split}.hdf5; e.g. a store of finetuned-ViT features; a missing file is a
              DataError naming it),
              e.g. --override settings.alignment_loss=infonce settings.eval_imaginations=wrong
    Hardware: any CPU (batch 8; 1, 2, 4 or 8 devices).
    Runtime:  about 1.5 min compiling + 0.5-1 it/s on 2 CPU cores.
    Expected: val_unseen SR of the bundled base DUET rises with the imaginations (see README, main job).
    """
    optimizer = ThreeStageConfig(iters=150, lr=1e-4, **_IMAGINE_EMBEDDINGS)
    return Experiment(
        name="duet_imagine_sample",
        train=TrainConfig(iters=150, batch_size=8, optimizer=optimizer, log_every=15, eval_every=75,
                          checkpoint_every=75),
        settings={"base_checkpoint": None, "alignment_loss": "cosine", "align_imaginations": True,
                  "project_all": False, "lad_fusion": False, "train_imaginations": "normal",
                  "eval_imaginations": "normal", "train_map_nodes": 48, "imagination_dir": None,
                  "imagination_pattern": "imaginations_{split}.hdf5", **_MODEL_ABLATIONS},
        setup=_duet_sample_setup,
    )


def _duet_sample_setup(experiment: Experiment) -> Setup:
    import json
    import types

    import jax

    from imaginejax.agents import duet_agent as A
    from imaginejax.data.sample_world import load_sample_world
    from imaginejax.models import duet
    from imaginejax.train import demo
    from imaginejax.train.duet_task import DuetTask, tiny_model_config

    s = experiment.settings
    world = load_sample_world()
    cfg = tiny_model_config(world.feat_dim, lad_fusion=bool(s["lad_fusion"]),
                            project_all_imaginations=bool(s["project_all"]), **_ablation_model_fields(s))
    agent = A.AgentConfig(n_max=int(s["train_map_nodes"]), alignment_loss=str(s["alignment_loss"]),
                          align_imaginations=bool(s["align_imaginations"]),
                          sub_instruction_text=bool(s["sub_instruction_text"]))
    stores = None
    if s["imagination_dir"]:
        import os

        stores = {sp: os.path.join(s["imagination_dir"], s["imagination_pattern"].format(split=sp))
                  for sp in ("train", "val_unseen")}
    _check_sample_data(world, imaginations=stores, feat_dim=cfg.image_feat_size,
                       imagination_dim=cfg.imagination_feat_size)
    task = DuetTask.from_sample_world(world, cfg, agent, batch_size=experiment.train.batch_size,
                                      seed=experiment.train.seed, imagination_files=stores)
    init = duet.init_duet(jax.random.PRNGKey(experiment.train.seed), cfg)
    args = types.SimpleNamespace(base_checkpoint=s["base_checkpoint"])
    params = demo.convert_base(args, init, cfg)
    return Setup(
        loss_fn=task.loss_fn,
        data=task.batches("train", str(s["train_imaginations"])),
        init_params=params,
        eval_fn=task.eval_fn("val_unseen", str(s["eval_imaginations"])),
        device_inputs=task.env,
        model_meta={"model": "duet", "config": json.loads(cfg.to_json())},
    )


def duet_imagine_reverie_sample() -> Experiment:
    """DUET-Imagine REVERIE finetuning on the bundled sample world's REVERIE part (real REVERIE episodes
    of its scans, synthetic object features and one synthetic goal imagination per instruction, see
    imaginejax/data/assets/sample_world/README.md), with the paper's three-stage schedule.

    Command:  imaginejax train --config duet_imagine_reverie_sample --workdir runs/reverie_sample
              e.g. --override iters=600 settings.base_iters=400 settings.eval_imaginations=wrong
              (settings.eval_split=val_seen also needs best_split=val_seen)
    What it does: the base REVERIE DUET (train/reverie_base.py: the bundled R2R sample base converted,
              then settings.base_iters DAgger iterations on REVERIE without imaginations, exported to
              <base_workdir>/duet_reverie_base.pt and reused by later runs with the same base_workdir;
              settings.base_checkpoint=PATH converts a REVERIE DUET instead), then `iters` three-stage
              iterations of DAgger (teacher x 0.2 + sampled) + object-grounding loss + 0.5 x cosine
              alignment of the one goal imagination to the mean of all valid text tokens (the text is NOT
              detached, as the REVERIE script); validation on settings.eval_split with SR, OSR, SPL, RGS,
              RGSPL, NE, TL. settings.alignment_loss=cosine|infonce|none, eval_imaginations=
              normal|none|null|wrong.
    Hardware: any CPU (batch 8; 1, 2, 4 or 8 devices; --devices N holds for the base training too).
    Runtime:  on the 2-core project machine shared with other jobs (load 7-12): each DAgger train step
              compiles in about 4 min (once for the base, once for the finetune), then 0.13-0.17 it/s;
              an evaluation pass compiles in about 1.5 min. 60 base + 30 finetune iterations with 5
              val_unseen evaluations took 29 min; 3 + 2 iterations (the test) about 17 min on 4 devices
              at load 7-12, 2.3-4.3 min with --devices 1 at load 3.7-6.5.
    Expected (measured, seed 0, val_unseen, 104 instructions, with this setup's task / base / loop driven
              by a script, lr 1e-4): untrained SR 0 / SPL 0 / RGS 0 / RGSPL 0
              (it stops at once); base REVERIE DUET after 60 iterations (no imaginations) SR 5.77 / SPL
              1.36 / RGS 0 / NE 10.22 / TL 42.0; DUET-Imagine after 30 more iterations SR 6.73 / SPL 1.83 /
              RGS 0 / NE 10.20 / TL 42.15 (null imaginations SR 6.73 / SPL 1.93, wrong imaginations the same
              as normal). The object head predicts objects (pred_objid set) but has not learned grounding in
              such short runs: RGS needs far more iterations than this budget. The test's CLI run (3 base
              + 2 finetune iterations, val_seen, 56 instructions, --devices 1; 4 devices give the same):
              untrained SR 0 / RGS 0, trained SR 14.29 / SPL 9.29 / RGS 3.57 / RGSPL 3.57 / NE 6.70 / TL 15.06
              (an earlier version: SR 30.36 / SPL 25.08 / RGS 14.29) (seen scans; the longer base at lr 1e-3
              wanders on the unseen ones, TL 42 m: base lr and length are not tuned).
    """
    optimizer = ThreeStageConfig(iters=150, lr=1e-4)
    return Experiment(
        name="duet_imagine_reverie_sample",
        train=TrainConfig(iters=150, batch_size=8, optimizer=optimizer, log_every=15, eval_every=75,
                          checkpoint_every=75),
        settings={"base_checkpoint": None, "base_iters": 200, "base_lr": 1e-3,
                  "base_workdir": "runs/duet_imagine_reverie_sample_base", "alignment_loss": "cosine",
                  "detach_text": False, "train_imaginations": "normal", "eval_imaginations": "normal",
                  "eval_split": "val_unseen", "train_map_nodes": 48},
        setup=_duet_reverie_sample_setup,
    )


def _duet_reverie_sample_setup(experiment: Experiment, mesh=None) -> Setup:
    """mesh: where the base REVERIE DUET trains (the train command passes the run's, so --devices holds;
    None: every device)."""
    import json

    import jax

    from imaginejax.agents import duet_agent as A
    from imaginejax.data.sample_world import load_sample_world
    from imaginejax.models import duet
    from imaginejax.train.duet_task import DuetTask, tiny_model_config
    from imaginejax.train.reverie_base import reverie_base_params

    s = experiment.settings
    world = load_sample_world()
    cfg = tiny_model_config(world.feat_dim, obj_feat_size=world.feat_dim)
    agent = A.AgentConfig(n_max=int(s["train_map_nodes"]), alignment_loss=str(s["alignment_loss"]),
                          detach_text=bool(s["detach_text"]))
    split = str(s["eval_split"])
    _check_sample_data(world, task="reverie", splits=("train", split), feat_dim=cfg.image_feat_size,
                       imagination_dim=cfg.imagination_feat_size)
    task = DuetTask.from_sample_world(world, cfg, agent, splits=("train", split), batch_size=experiment.train.batch_size,
                                      seed=experiment.train.seed, task="reverie")
    init = duet.init_duet(jax.random.PRNGKey(experiment.train.seed), cfg)
    params = reverie_base_params(task, init, cfg, base_checkpoint=s["base_checkpoint"], base_iters=int(s["base_iters"]),
                                 base_lr=float(s["base_lr"]), base_workdir=s["base_workdir"],
                                 seed=experiment.train.seed, batch_size=experiment.train.batch_size,
                                 progress=experiment.train.progress, mesh=mesh)
    return Setup(
        loss_fn=task.loss_fn,
        data=task.batches("train", str(s["train_imaginations"])),
        init_params=params,
        eval_fn=task.eval_fn(split, str(s["eval_imaginations"])),
        device_inputs=task.env,
        model_meta={"model": "duet", "task": "reverie", "config": json.loads(cfg.to_json())},
    )


def duet_imagine_reverie() -> Experiment:
    """DUET-Imagine finetuning on REVERIE with the three-stage schedule (the paper's REVERIE result).

    Command:  imaginejax train --config duet_imagine_reverie --workdir runs/duet_imagine_reverie --override \\
                settings.data_dir=DATA settings.imagination_dir=DIR settings.imagination_pattern=NAME_{split}.hdf5 \\
                settings.init_checkpoint=ckpts/duet_reverie/best_val_unseen
              view_features / object_features default to the official names under DATA
              (features/pth_vit_base_patch16_224_imagenet.hdf5, features/obj.avg.top3.min80_vit_base_patch16_224_imagenet.hdf5).
              DATA is laid out like the public data (connectivity/, REVERIE/data_v1/REVERIE_{split}.json,
              REVERIE/BBoxes.json); the goal-imagination stores hold "{path_id}_{objId}_{j}" -> exactly
              one row (VLN-Imagine's AlignWithContrastiveLossReverie); the released file names are not
              public, hence no default pattern. REVERIE v1 train is not in shared/data (only v2 train):
              settings.versions={'train': 'v2'} trains on v2. init_checkpoint: the DUET REVERIE
              `best_val_unseen` (original PyTorch layout, with og_head); the imagination MLP and type
              embedding start from N(0, 0.02).
    Settings (DUET_SPEC, run_reverie.sh): hidden 768, 12 heads, 9/2/4 layers, obj_feat_size 768,
              max_objects 20 in the train env (all objects in validation), ml_weight 0.2, feat_dropout
              0.4, expert spl (targets every goal viewpoint, which is what --multi_endpoints gives the
              expert), dagger sample, batch 8, AdamW lr 1e-5, cosine_weight 0.5 per rollout, the text NOT
              detached in the alignment (no --fix_lang_inside_cosine_model in the REVERIE script);
              unroll_steps True (speed only, as duet_imagine_r2r).
    Ablations (settings; defaults = the paper; checked at setup, a bad value is a ConfigError naming it):
              eval_imaginations=normal|null|wrong|none   the validation's test-time imaginations (as
                                          duet_imagine_r2r); no 'goal': the one imagination per
                                          instruction already is the goal's
              train_imaginations=normal|none   the training batches' imaginations
              The R2R model ablations (sub-instruction text, transformer encoder, visual concatenation)
              are not REVERIE settings: the paper reports them on R2R.
    Hardware: one GPU (batch 8), or a mesh of 2, 4 or 8 devices with the batch split over them.
    Runtime:  100k iterations; not measured (no real features or GPU on the project machines).
    Expected: the paper's REVERIE val_unseen gains over DUET (SR / SPL / RGS / RGSPL); the best
              checkpoint is kept by val_unseen SR + SPL. The wiring is exercised on the sample world
              (tests/test_reverie_sample.py).
    """
    optimizer = ThreeStageConfig(iters=100_000, lr=1e-5, chunk=2000)
    return Experiment(
        name="duet_imagine_reverie",
        train=TrainConfig(iters=100_000, batch_size=8, optimizer=optimizer, log_every=2000,
                          eval_every=2000, checkpoint_every=2000),
        settings={"data_dir": None, "view_features": None, "object_features": None, "imagination_dir": None,
                  "imagination_pattern": None, "bbox_file": None, "init_checkpoint": None, "num_heads": 12,
                  "splits": ("train", "val_seen", "val_unseen"), "versions": {}, "max_objects": 20,
                  "ml_weight": 0.2, "cosine_weight": 0.5, "feat_dropout": 0.4, "detach_text": False,
                  "eval_split": "val_unseen", "unroll_steps": True, "train_imaginations": "normal",
                  "eval_imaginations": "normal"},
        setup=_duet_reverie_setup,
    )


def _duet_reverie_setup(experiment: Experiment) -> Setup:
    import json
    import os

    import jax

    from imaginejax.checkpoints_convert.duet import import_duet_checkpoint
    from imaginejax.agents import duet_agent as A
    from imaginejax.models import duet
    from imaginejax.train.duet_task import DuetTask
    from imaginejax.train.loop import initial_params

    experiment = _with_data_defaults(experiment, "duet")
    s = experiment.settings
    _check_imagination_modes(experiment, reverie=True)
    for name in ("detach_text", "unroll_steps"):
        _flag(name, s[name])
    _check_eval_split(experiment)
    _require_settings(experiment, ("data_dir", "view_features", "object_features", "imagination_dir",
                                   "imagination_pattern", "init_checkpoint"))
    splits = tuple(s["splits"])
    versions = dict(s["versions"] or {})
    if set(versions) - set(splits):
        raise ConfigError(f"settings.versions: splits {sorted(set(versions) - set(splits))} are not in "
                          f"settings.splits ({'|'.join(splits)})")
    base, _, base_cfg = import_duet_checkpoint(s["init_checkpoint"], num_heads=int(s["num_heads"]))
    if not base_cfg.obj_feat_size:
        raise ConfigError(f"{s['init_checkpoint']}: not a REVERIE DUET checkpoint (no object-grounding head)")
    cfg = duet.DuetConfig(**{**json.loads(base_cfg.to_json()), "use_imagination": True,
                             "imagination_feat_size": base_cfg.hidden_size})
    imagination_files = {sp: os.path.join(s["imagination_dir"], s["imagination_pattern"].format(split=sp))
                         for sp in splits}
    # one data check per REVERIE version (e.g. v2 train with v1 validation)
    for version in sorted({versions.get(sp, "v1") for sp in splits}):
        group = tuple(sp for sp in splits if versions.get(sp, "v1") == version)
        _check_real_data(experiment, task="reverie", splits=group, model="duet", view_features=s["view_features"],
                         imaginations={sp: imagination_files[sp] for sp in group}, noun_phrases=False,
                         object_features=s["object_features"], feat_dim=cfg.image_feat_size,
                         imagination_dim=cfg.imagination_feat_size, reverie_version=version,
                         bbox_file=s["bbox_file"])
    task = DuetTask.from_reverie_data_dir(
        s["data_dir"], cfg,
        A.AgentConfig(ml_weight=float(s["ml_weight"]), cosine_weight=float(s["cosine_weight"]),
                      feat_dropout=float(s["feat_dropout"]), detach_text=s["detach_text"],
                      unroll_steps=s["unroll_steps"]),
        view_features=s["view_features"], object_features=s["object_features"],
        imagination_files=imagination_files, splits=splits, versions=versions, bbox_file=s["bbox_file"],
        batch_size=experiment.train.batch_size, seed=experiment.train.seed, max_objects=int(s["max_objects"]))
    params, _ = initial_params(jax.random.PRNGKey(experiment.train.seed), lambda r: duet.init_duet(r, cfg), base)
    return Setup(
        loss_fn=task.loss_fn,
        data=task.batches("train", s["train_imaginations"]),
        init_params=params,
        eval_fn=task.eval_fn(str(s["eval_split"]), s["eval_imaginations"]),
        device_inputs=task.env,
        model_meta={"model": "duet", "task": "reverie", "config": json.loads(cfg.to_json())},
    )


# ----------------------------------------------------------------------------------------------------
# HAMT-Imagine


def hamt_imagine_r2r() -> Experiment:
    """HAMT-Imagine finetuning on R2R with the three-stage schedule (the paper's HAMT result).

    Command:  imaginejax train --config hamt_imagine_r2r --workdir runs/hamt_imagine_r2r --override \\
                settings.data_dir=DATA settings.init_checkpoint=ckpts/hamt_r2r_e2e/best_val_unseen
              The stores default to the official names under DATA (set settings.view_features /
              imagination_dir / noun_phrase_dir to use others):
              DATA/features/pth_vit_base_patch16_224_imagenet_r2r.e2e.ft.22k.hdf5,
              DATA/features/vit-off-the-shelf-imagination-features-v2/, DATA/FGR2R_nounphrase_segmentations/.
              DATA is laid out like the public data (connectivity/, R2R/, FGR2R/, R2R-Imagine/). The view
              features are HAMT's end-to-end finetuned ViT ('vitbase_r2rfte2e', the first 768 of the
              768 + 1000 columns are read), the imagination stores the off-the-shelf ViT-B/16
              (pth_vit_base_patch16_224_imagenet_imagine_{split}.hdf5), the noun phrases the official
              fgr2r_nounphrase_segmentation_data_{split}.json. init_checkpoint: HAMT's finetuned e2e
              `best_val_unseen` in the original `Seq2SeqCMTAgent.save` layout ({'vln_bert', 'critic'});
              its history position table fixes max_action_steps (50); the imagination MLP and type
              embedding it lacks start from N(0, 0.02); the iteration count restarts at 0, as the original.
    Hardware: one GPU (batch 8), or a mesh of 2, 4 or 8 devices with the batch split over them.
    Runtime:  100k iterations; not measured (no real features or GPU on the project machines).
              A quick try: iters=N with settings.eval_episodes=M (validate on the eval split's first M
              episodes, file order: not the split's score; default None, the whole split).
    Expected: the released checkpoint (iteration 32000, stage 2) logs val_unseen SR 67.26 / SPL 62.01
              (val_seen 77.06 / 73.59); the best checkpoint is kept by val_unseen SR + SPL.
    Schedule: scripts/run_r2r.sh of VLN-Imagine's HAMT: lr 1e-5 in 2000-iteration chunks (stage 1 =
              iterations 1..26,000: imagination MLP + type embedding at 1e-4; stage 2 to 50,000: new
              parts 5e-5, the rest 1e-6; then everything 1e-6), the critic's own AdamW at 1e-5 in every
              stage, AdamW wd 0.01, clip 40 on the VLN-BERT only, feedback 'sample' (0.2 x teacher IL +
              A2C, gamma 0.9, entropy 0.01), 0.5 x cosine alignment per rollout, feat_dropout 0.4, critic
              dropout 0.5, 15 action steps, no instruction truncation, no augmented data, validation
              every 2000 iterations.
    Ablations (settings; defaults = the paper; checked at setup, a bad value is a ConfigError naming it):
              eval_imaginations=normal|null|wrong|goal|none   the validation's test-time imaginations
                                          (train/hamt_task.py, as DUET's: null = every imagination
                                          masked, wrong = another instruction's, goal = the last one
                                          only, none = the base HAMT path, no imagination tokens)
              train_imaginations=normal|goal|none   the training batches' imaginations
              bypass_imag_encoder=False   the original's transformer imagination encoder
                                          (ImagineEmbeddings: position + type embeddings, LN, 2 layers;
                                          needs image_feat_size == hidden size, 768 = 768)
              concat_imagine_with=language|visual   visual: the imagination tokens join the history +
                                          observation stream of every cross-modal layer
              sub_instruction_text        refused when True: the paper / original code has no HAMT
                                          variant (it is DUET-Imagine's, duet_imagine_r2r)
    The wiring is exercised on the bundled sample world, which has the same layout (tests).
    """
    from imaginejax.models.hamt import HAMTConfig
    from imaginejax.train.hamt_task import hamt_imagine_optimizer

    optimizer = hamt_imagine_optimizer(100_000, 1e-5, HAMTConfig.imagine_r2r(), critic_lr=1e-5, chunk=2000)
    return Experiment(
        name="hamt_imagine_r2r",
        train=TrainConfig(iters=100_000, batch_size=8, optimizer=optimizer, log_every=2000,
                          eval_every=2000, checkpoint_every=2000),
        settings={**_R2R_DATA_SETTINGS,
                  "ml_weight": 0.2, "cosine_weight": 0.5, "feat_dropout": 0.4, "critic_dropout": 0.5,
                  "eval_split": "val_unseen", "train_imaginations": "normal", "eval_imaginations": "normal",
                  **_MODEL_ABLATIONS},
        setup=_hamt_r2r_setup,
    )


def _hamt_r2r_setup(experiment: Experiment) -> Setup:
    import dataclasses as dc
    import os

    import jax

    from imaginejax.agents import hamt_agent as H
    from imaginejax.train import hamt_task as HT

    experiment = _with_data_defaults(experiment, "hamt")
    s = experiment.settings
    _check_hamt_r2r_settings(experiment)
    _require_settings(experiment, ("data_dir", "view_features", "imagination_dir", "noun_phrase_dir",
                                   "init_checkpoint"))
    base, base_cfg = HT.import_base_checkpoint(s["init_checkpoint"], num_heads=int(s["num_heads"]))
    # bypass imagination tokens are feature + type embedding: the feature size is the hidden size (768)
    cfg = dc.replace(base_cfg, imagine=True, imagine_feat_size=base_cfg.hidden_size,
                     bypass_imag_encoder=s["bypass_imag_encoder"], concat_imagine_with=s["concat_imagine_with"])
    _check_hamt_groups(experiment, cfg)
    splits = tuple(s["splits"])
    imagination_files = {sp: os.path.join(s["imagination_dir"], s["imagination_pattern"].format(split=sp))
                         for sp in splits}
    noun_phrase_files = {sp: os.path.join(s["noun_phrase_dir"], s["noun_phrase_pattern"].format(split=sp))
                         for sp in splits}
    _check_real_data(experiment, task="r2r", splits=splits, model="hamt", view_features=s["view_features"],
                     imaginations=imagination_files, noun_phrases=noun_phrase_files,
                     feat_dim=cfg.image_feat_size, imagination_dim=cfg.imagine_feat_size)
    agent = H.HamtAgentConfig(ml_weight=float(s["ml_weight"]), cosine_weight=float(s["cosine_weight"]),
                              feat_dropout=float(s["feat_dropout"]), critic_dropout=float(s["critic_dropout"]))
    task = HT.HamtTask.from_data_dir(
        s["data_dir"], cfg, agent, view_features=s["view_features"], imagination_files=imagination_files,
        noun_phrase_files=noun_phrase_files, splits=splits, batch_size=experiment.train.batch_size,
        seed=experiment.train.seed)
    params, _ = HT.imagine_params_from_base(jax.random.PRNGKey(experiment.train.seed), cfg, base)
    return Setup(loss_fn=task.loss_fn_for(s["train_imaginations"]), data=task.batches("train", s["train_imaginations"]),
                 init_params=params,
                 eval_fn=task.eval_fn(str(s["eval_split"]), s["eval_imaginations"], limit=s["eval_episodes"]),
                 device_inputs=task.env,
                 model_meta={"model": "hamt", "config": dc.asdict(cfg), "agent": dc.asdict(agent)})


def _check_hamt_groups(experiment: Experiment, cfg) -> None:
    """The optimizer's never-trained parameters must be those of the model's fix_* flags."""
    from imaginejax.train.hamt_task import never_trained_patterns

    want = never_trained_patterns(cfg)
    if tuple(experiment.train.optimizer_config().never_trained_patterns) != want:
        raise ConfigError(f"config {experiment.name!r}: optimizer.never_trained_patterns "
                          f"{experiment.train.optimizer_config().never_trained_patterns} do not match the model's "
                          f"detached parameters {want}")


def hamt_imagine_sample() -> Experiment:
    """Three-stage HAMT-Imagine finetuning on the bundled sample world, from the bundled base HAMT
    (the main job's HAMT step as a config).

    Command:  imaginejax train --config hamt_imagine_sample --workdir runs/hamt_sample
              settings: base_checkpoint=PATH (a base HAMT in the original layout; default the bundled
              one), train_imaginations=normal|none|goal, eval_imaginations=normal|none|null|wrong|goal
    Hardware: any CPU (batch 8; 1, 2, 4 or 8 devices).
    Runtime:  measured on 2 CPU cores at low load: about 50 s compiling the IL + A2C gradient, then
              0.4 it/s (so about 5 min here, with two validations); with 4 other jobs on the machine
              about 3 min compiling and 5-8 s per iteration.
    Expected: finite IL / RL / cosine losses; the imagination parts train alone in stage 1, the critic
              from iteration 1. Measured for the main job's 30 iterations of this recipe (seed 0):
              val_unseen SR 10.0 -> 12.5, SPL 8.33 -> 10.83 over the bundled base HAMT, with wrong
              imaginations giving the same figures (the change is not the imaginations' yet); this
              100-iteration run itself is not measured.
    Schedule: the paper's three stages at 10 x its rate (lr 1e-4: new parts 1e-3, then 5e-4 with the
              rest 1e-5, then 1e-5), the critic at lr (as the original's critic optimizer, which uses
              args.lr) in every stage; 'sample' feedback (0.2 x teacher IL + A2C) + 0.5 x cosine.
    """
    from imaginejax.train.hamt_task import hamt_imagine_optimizer, tiny_hamt_config

    iters, lr = 100, 1e-4
    optimizer = hamt_imagine_optimizer(iters, lr, tiny_hamt_config(64), critic_lr=lr)
    return Experiment(
        name="hamt_imagine_sample",
        train=TrainConfig(iters=iters, batch_size=8, optimizer=optimizer, log_every=max(1, iters // 10),
                          eval_every=50, checkpoint_every=50),
        settings={"base_checkpoint": None, "train_imaginations": "normal", "eval_imaginations": "normal"},
        setup=_hamt_sample_setup,
    )


def _hamt_sample_setup(experiment: Experiment) -> Setup:
    import dataclasses as dc

    import jax

    from imaginejax.data.sample_world import load_sample_world
    from imaginejax.train import hamt_task as HT

    s = experiment.settings
    world = load_sample_world()
    cfg = HT.tiny_hamt_config(world.feat_dim)
    _check_hamt_groups(experiment, cfg)
    _check_sample_data(world, model="hamt", imaginations=None if cfg.imagine else False, noun_phrases=cfg.imagine,
                       feat_dim=cfg.image_feat_size, imagination_dim=cfg.imagine_feat_size if cfg.imagine else None)
    task = HT.HamtTask.from_sample_world(world, cfg, batch_size=experiment.train.batch_size,
                                         seed=experiment.train.seed)
    base, _ = HT.import_base_checkpoint(s["base_checkpoint"] or HT.bundled_base_checkpoint(), cfg)
    params, _ = HT.imagine_params_from_base(jax.random.PRNGKey(experiment.train.seed), cfg, base)
    return Setup(loss_fn=task.loss_fn_for(str(s["train_imaginations"])),
                 data=task.batches("train", str(s["train_imaginations"])), init_params=params,
                 eval_fn=task.eval_fn("val_unseen", str(s["eval_imaginations"])), device_inputs=task.env,
                 model_meta={"model": "hamt", "config": dc.asdict(cfg), "agent": dc.asdict(task.agent_config)})


CONFIGS: dict[str, Callable[[], Experiment]] = {
    "toy": toy,
    "duet_tiny": duet_tiny,
    "duet_imagine_sample": duet_imagine_sample,
    "duet_imagine_r2r": duet_imagine_r2r,
    "duet_imagine_reverie_sample": duet_imagine_reverie_sample,
    "duet_imagine_reverie": duet_imagine_reverie,
    "hamt_imagine_sample": hamt_imagine_sample,
    "hamt_imagine_r2r": hamt_imagine_r2r,
}


# ----------------------------------------------------------------------------------------------------
# Overrides


def parse_value(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _as_tuple(value):
    return tuple(value) if isinstance(value, (tuple, list)) else (value,)


def apply_overrides(experiment: Experiment, overrides: list[str] | tuple[str, ...]) -> Experiment:
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)} - {"optimizer"}
    opt_fields = {f.name for f in dataclasses.fields(ThreeStageConfig)}
    train_kw, opt_kw, sweep_kw, settings = {}, {}, {}, dict(experiment.settings)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not key=value")
        key, text = item.split("=", 1)
        key, value = key.strip(), parse_value(text.strip())
        if key.startswith("optimizer."):
            name = key[len("optimizer."):]
            if name not in opt_fields:
                raise ConfigError(f"override {item!r}: ThreeStageConfig has no field {name!r} "
                                  f"(fields: {sorted(opt_fields)})")
            opt_kw[name] = _as_tuple(value) if name == "never_trained_patterns" else value
        elif key.startswith("sweep."):
            name = key[len("sweep."):]
            if name not in ("seeds", "learning_rates"):
                raise ConfigError(f"override {item!r}: a sweep has seeds and learning_rates")
            sweep_kw[name] = _as_tuple(value)
        elif key.startswith("settings.") or (key not in train_fields and key in settings):
            name = key[len("settings."):] if key.startswith("settings.") else key
            if name not in settings:
                raise ConfigError(f"override {item!r}: experiment {experiment.name!r} has no setting {name!r} "
                                  f"(settings: {sorted(settings)})")
            settings[name] = value
        elif key in train_fields:
            train_kw[key] = _as_tuple(value) if key == "best_metrics" else value
        else:
            raise ConfigError(f"override {item!r}: unknown key {key!r}; TrainConfig fields: {sorted(train_fields)}, "
                              f"'optimizer.<field>', 'sweep.seeds' / 'sweep.learning_rates', settings: "
                              f"{sorted(settings)}")
    config = experiment.train
    iters = train_kw.get("iters", config.iters)
    optimizer = config.optimizer_config()
    opt_kw.setdefault("iters", iters)
    optimizer = dataclasses.replace(optimizer, **opt_kw)
    config = dataclasses.replace(config, optimizer=optimizer, **train_kw)
    sweep = experiment.sweep
    if sweep_kw:
        sweep = dataclasses.replace(sweep or Sweep(), **sweep_kw)
    return dataclasses.replace(experiment, train=config, settings=settings, sweep=sweep)


def get_experiment(name: str, overrides: list[str] | tuple[str, ...] = ()) -> Experiment:
    if name not in CONFIGS:
        raise ConfigError(f"unknown config {name!r}; available: {sorted(CONFIGS)}")
    return apply_overrides(CONFIGS[name](), overrides)
