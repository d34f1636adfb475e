"""Everything a DUET-Imagine run needs on one data directory, wired to the train loop and the evaluator.

    task = DuetTask.from_sample_world(load_sample_world(), model_config, agent_config)
    data = task.batches("train")                       # imaginejax.train.loop.BucketedBatches
    loss_fn = task.loss_fn                             # DAgger: teacher (ml_weight) + sampled rollout
    task.evaluate(params, "val_unseen", imaginations="wrong")   # the original's metrics (x100)

Imagination modes (the paper's test-time ablations; the original code leaves them unimplemented, so
their design is ours, documented here):
  normal  the instruction's own imaginations (flags == 'True'), as in training;
  none    no imagination tokens at all (the no-imagination DUET baseline);
  null    imagination tokens present but every imagination mask zeroed (AgentConfig.null_imaginations);
  wrong   each instruction gets the imagination FEATURES of another instruction (a seeded derangement
          over the instructions that have imaginations; rows cycled to the instruction's own count),
          its own flags and noun phrases kept;
  goal    only the last 'True' sub-instruction keeps its imagination (goal imagination only).

REVERIE (``task='reverie'``: ``from_reverie_data_dir`` / ``from_sample_world(..., task='reverie')``): object
tokens in the panorama (an ``ObjectTable`` in the env; the train env keeps the first ``max_objects`` = 20
objects of a viewpoint, evaluation all of them, as DUET), the object-grounding loss, one goal imagination
per instruction aligned to the mean of all valid text tokens (``make_batch(task='reverie')``), and the
REVERIE evaluator (SR, OSR, SPL, RGS, RGSPL, TL; NE added as the distance from the stop to the annotated
path end, the official ``eval_release.py`` nav_error). 'goal' equals 'normal' there (one imagination).
"""
from __future__ import annotations

import dataclasses
import os
from typing import Any, Mapping, Sequence

import numpy as np

from imaginejax.agents import batching as BT
from imaginejax.data import segmentation as SEG
from imaginejax.agents import duet_agent as A
from imaginejax.agents.continuous import ContinuousArgmax
from imaginejax.data.features import ImaginationStore, ViewFeatureStore
from imaginejax.data.r2r import Episode, check_episodes_on_graphs, load_r2r_split, required_viewpoints
from imaginejax.data.reverie import ObjectFeatureStore, load_obj2vps, load_reverie_split, with_goal_imagination
from imaginejax.env.environment import build_world
from imaginejax.env.graphs import load_graphs
from imaginejax.errors import ConfigError
from imaginejax.eval.evaluator import R2REvaluator, ReverieEvaluator
from imaginejax.models import duet
from imaginejax.train.evaluation import first_episodes, has_ground_truth, predict_episodes, reads_flags, score_records
from imaginejax.train.loop import BucketedBatches

IMAGINATION_MODES = ("normal", "none", "null", "wrong", "goal")
BATCHING = ("continuous", "static")   # DuetTask.predict's schedules


def wrong_imaginations(episodes: Sequence[Episode], features: Mapping[str, np.ndarray], seed: int) -> dict[str, np.ndarray]:
    """Each instruction with imaginations gets another instruction's imagination rows (seeded derangement)."""
    ids = [e.instr_id for e in episodes if e.imagine_flags and any(e.imagine_flags)]
    if len(ids) < 2:
        raise ConfigError("wrong imaginations need at least two instructions with imaginations")
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(ids))
    # a derangement: rotate by one inside the permutation so no instruction keeps its own imaginations
    donor = {ids[perm[i]]: ids[perm[(i + 1) % len(ids)]] for i in range(len(ids))}
    out = dict(features)
    for iid, other in donor.items():
        own_n = len(features[iid])
        rows = np.asarray(features[other])
        out[iid] = rows[np.arange(own_n) % len(rows)].astype(np.float32)
    return out


def goal_only(episodes: Sequence[Episode], features: Mapping[str, np.ndarray]) -> tuple[list[Episode], dict]:
    """Keep only the last 'True' sub-instruction's imagination of every instruction."""
    new_eps, feats = [], {}
    for e in episodes:
        flags = tuple(bool(f) for f in (e.imagine_flags or ()))
        if any(flags):
            last = max(i for i, f in enumerate(flags) if f)
            feats[e.instr_id] = np.asarray(features[e.instr_id])[-1:]
            flags = tuple(i == last for i in range(len(flags)))
        new_eps.append(dataclasses.replace(e, imagine_flags=flags))
    return new_eps, feats


@dataclasses.dataclass
class DuetTask:
    world: Any                                 # imaginejax.env.environment.World
    env: A.AgentEnv
    model_config: duet.DuetConfig
    agent_config: A.AgentConfig
    buckets: BT.BucketConfig
    episodes: dict[str, list[Episode]]
    imaginations: dict[str, dict[str, np.ndarray]]
    noun_phrases: dict[str, dict[str, list]]
    evaluators: dict[str, Any]
    seed: int = 0
    eval_n_max: int = 2
    task: str = "r2r"                          # 'r2r' | 'reverie'
    eval_env: A.AgentEnv | None = None         # REVERIE: every object of a viewpoint (env: the train cap)
    # {split: {instr_id: sub-instruction spans}}, loaded for AgentConfig.sub_instruction_text only
    sub_instructions: dict[str, dict[str, list]] | None = None
    # how every rollout of the task is compiled (results unchanged): the loss's, predict's, validation's
    compile_config: A.CompileConfig = dataclasses.field(default_factory=A.CompileConfig)

    @classmethod
    def from_data_dir(cls, data_dir, model_config: duet.DuetConfig, agent_config: A.AgentConfig | None = None, *,
                      view_features, imagination_files: Mapping[str, Any] | None,
                      noun_phrase_files: Mapping[str, Any] | None,
                      splits=("train", "val_unseen"), batch_size: int = 8, seed: int = 0,
                      single_text_bucket: bool = False, candidate_order: str = "mattersim", scans=None,
                      compile_config: A.CompileConfig | None = None) -> "DuetTask":
        """A data folder laid out like the public data (connectivity/, R2R/, FGR2R/, R2R-Imagine/), the
        view-feature HDF5 ("{scan}_{vp}" -> (36, >= D)), one imagination store per split ("{path_id}_{j}"
        -> (n_true, D)) and one noun-phrase segmentation file per split (the official
        fgr2r_nounphrase_segmentation_data_{split}.json format). Everything is validated up front: a
        viewpoint, imagination or noun-phrase list an episode needs and the files lack is a DataError.

        single_text_bucket: pad every instruction to the longest one (one compiled program for
        training and one for evaluation; right for small worlds), else buckets of 48 ... 256 tokens.
        imagination_files / noun_phrase_files None: no imaginations loaded (a base DUET; only the
        imagination mode 'none' runs). A split without ground-truth paths (test) gets no evaluator.
        candidate_order: 'mattersim' (the simulator's); 'viewpoint_id' only for a mock-simulator fixture.
        scans: the scans of the world (default: every connectivity file); predict loads only its split's,
        so only their view features are read (results do not depend on the other scans).
        """
        feat_dim = model_config.image_feat_size
        graphs = load_graphs(os.path.join(os.fspath(data_dir), "connectivity"), scans)
        env_world = build_world(graphs, candidate_order)
        episodes, imaginations, nps, evaluators, subs = {}, {}, {}, {}, {}
        with ViewFeatureStore(view_features, feat_dim) as views:
            for split in splits:
                eps = load_r2r_split(data_dir, split, imagine_flags=reads_flags(data_dir, split, imagination_files),
                                     tokenize=True)
                check_episodes_on_graphs(eps, graphs)
                views.check(required_viewpoints(eps, graphs))
                episodes[split] = eps
                if imagination_files is not None:
                    with ImaginationStore(imagination_files[split], model_config.imagination_feat_size) as store:
                        store.check(eps)
                        imaginations[split] = {
                            e.instr_id: store.get(e.instr_id, sum(map(bool, e.imagine_flags or ()))) for e in eps}
                    nps[split] = SEG.load_noun_phrase_segments(noun_phrase_files[split])
                else:
                    nps[split] = {}
                if agent_config is not None and agent_config.sub_instruction_text:
                    subs[split] = SEG.load_sub_instruction_spans(noun_phrase_files[split])
                if split != "train" and has_ground_truth(eps):
                    evaluators[split] = R2REvaluator.from_data_dir(data_dir, split, graphs=graphs)
            table = views.table(env_world.feature_keys)
        longest = max(len(e.instr_encoding) for eps in episodes.values() for e in eps)
        most = max(len(e.imagine_flags or ()) for eps in episodes.values() for e in eps)
        sizes = (longest,) if single_text_bucket else _buckets(longest, (48, 64, 96, 128, 192, 256))
        buckets = BT.BucketConfig(batch_size=batch_size, text_lengths=sizes,
                                  imagination_counts=(max(8, most),), max_path_len=20)
        safe = A.safe_n_max(env_world, 15 if agent_config is None else agent_config.max_action_len)
        if agent_config is None:
            agent_config = A.AgentConfig(n_max=safe)
        env = A.make_env(env_world, table, model_config)
        return cls(env_world, env, model_config, agent_config, buckets, episodes, imaginations, nps, evaluators,
                   seed, eval_n_max=safe, sub_instructions=subs or None,
                   compile_config=compile_config or A.CompileConfig())

    @classmethod
    def from_reverie_data_dir(cls, data_dir, model_config: duet.DuetConfig, agent_config: A.AgentConfig | None = None,
                              *, view_features, object_features, imagination_files: Mapping[str, Any],
                              splits=("train", "val_unseen"), versions: Mapping[str, str] | None = None,
                              bbox_file=None, batch_size: int = 8, seed: int = 0, max_objects: int | None = 20,
                              single_text_bucket: bool = False, candidate_order: str = "mattersim", scans=None,
                              compile_config: A.CompileConfig | None = None) -> "DuetTask":
        """REVERIE on a data folder laid out like the public data (connectivity/, REVERIE/data_{v1,v2}/,
        REVERIE/BBoxes.json or ``bbox_file``): the view-feature HDF5, DUET's object-feature HDF5
        (``imaginejax.data.reverie.ObjectFeatureStore``) and one goal-imagination store per split
        (``"{path_id}_{objId}_{j}"`` -> exactly one row). ``versions``: REVERIE version per split (default v1).
        Validated up front: goal viewpoints on the graph, the target's features at every goal viewpoint,
        one imagination row per instruction."""
        if not model_config.obj_feat_size:
            raise ConfigError("REVERIE needs a model with obj_feat_size > 0 (object tokens and the og head)")
        versions = dict(versions or {})
        bbox_file = bbox_file or os.path.join(os.fspath(data_dir), "REVERIE", "BBoxes.json")
        obj2vps = load_obj2vps(bbox_file)
        graphs = load_graphs(os.path.join(os.fspath(data_dir), "connectivity"), scans)
        env_world = build_world(graphs, candidate_order)
        episodes, imaginations, evaluators = {}, {}, {}
        with ViewFeatureStore(view_features, model_config.image_feat_size) as views, \
                ObjectFeatureStore(object_features, model_config.obj_feat_size) as objects:
            for split in splits:
                version = versions.get(split, "v1")
                eps = with_goal_imagination(load_reverie_split(data_dir, split, version, tokenize=True, obj2vps=obj2vps))
                check_episodes_on_graphs(eps, graphs)
                views.check(required_viewpoints(eps, graphs))
                objects.check_targets(eps)
                episodes[split] = eps
                with ImaginationStore(imagination_files[split], model_config.imagination_feat_size) as store:
                    store.check(eps)
                    imaginations[split] = {e.instr_id: store.get(e.instr_id, 1) for e in eps}
                if split != "train" and has_ground_truth(eps):
                    evaluators[split] = ReverieEvaluator.from_data_dir(data_dir, split, version=version,
                                                                       bbox_file=bbox_file, graphs=graphs)
            table = views.table(env_world.feature_keys)
            obj = objects.objects(env_world.feature_keys)
        longest = max(len(e.instr_encoding) for eps in episodes.values() for e in eps)
        sizes = (longest,) if single_text_bucket else _buckets(longest, (48, 64, 96, 128, 192, 256))
        goals = max(len(e.goal_viewpoints) for eps in episodes.values() for e in eps)
        buckets = BT.BucketConfig(batch_size=batch_size, text_lengths=sizes, imagination_counts=(1,), max_path_len=20,
                                  max_goal_viewpoints=max(16, goals))
        safe = A.safe_n_max(env_world, 15 if agent_config is None else agent_config.max_action_len)
        if agent_config is None:
            # the REVERIE script does not set --fix_lang_inside_cosine_model
            agent_config = A.AgentConfig(n_max=safe, detach_text=False)
        env = A.make_env(env_world, table, model_config, objects=A.object_table(env_world, obj, max_objects))
        eval_env = A.make_env(env_world, table, model_config, objects=A.object_table(env_world, obj))
        return cls(env_world, env, model_config, agent_config, buckets, episodes, imaginations,
                   {s: {} for s in splits}, evaluators, seed, eval_n_max=safe, task="reverie", eval_env=eval_env,
                   compile_config=compile_config or A.CompileConfig())

    @classmethod
    def from_sample_world(cls, world, model_config: duet.DuetConfig, agent_config: A.AgentConfig | None = None,
                          *, splits=("train", "val_unseen"), batch_size: int = 8, seed: int = 0,
                          task: str = "r2r", imagination_files: Mapping[str, Any] | None = None) -> "DuetTask":
        """The bundled sample world (`imaginejax.data.sample_world.load_sample_world()`), one text bucket;
        task 'r2r' (R2R / FG-R2R episodes) or 'reverie' (its REVERIE part). imagination_files: another
        R2R imagination store per split (default: the bundled one)."""
        if task == "reverie":
            return cls.from_reverie_data_dir(
                world.root, model_config, agent_config, view_features=world.view_features_path,
                object_features=world.object_features_path,
                imagination_files={s: world.reverie_imagination_path(s) for s in splits},
                splits=splits, versions={s: world.reverie_version(s) for s in splits}, bbox_file=world.bbox_path,
                batch_size=batch_size, seed=seed, single_text_bucket=True)
        if task != "r2r":
            raise ConfigError(f"task must be 'r2r' or 'reverie', got {task!r}")
        return cls.from_data_dir(
            world.root, model_config, agent_config, view_features=world.view_features_path,
            imagination_files=imagination_files or {s: world.imagination_path(s) for s in splits},
            noun_phrase_files={s: world.noun_phrases_path(s) for s in splits},
            splits=splits, batch_size=batch_size, seed=seed, single_text_bucket=True)

    def with_teacher_plan(self, split: str = "train") -> "DuetTask":
        """This task with ``CompileConfig.teacher_map_widths`` planned over ``split``'s episodes: its DAgger
        teacher rollouts then run only the steps and GraphMap widths that teacher forcing reaches on them
        (results unchanged; ``duet_agent.teacher_map_widths``). R2R only."""
        if self.task != "r2r":
            raise ConfigError(f"with_teacher_plan: R2R tasks only, this one is {self.task!r} (REVERIE's teacher "
                              "is the spl expert)")
        plan = A.teacher_map_widths(self.world, self.episodes[split], self.agent_config.max_action_len)
        return dataclasses.replace(self, compile_config=dataclasses.replace(self.compile_config, teacher_map_widths=plan))

    # -------------------------------------------------------------------------------- batches

    def _episodes_and_features(self, split: str, imaginations: str):
        if imaginations not in IMAGINATION_MODES:
            raise ConfigError(f"imaginations must be one of {IMAGINATION_MODES}, got {imaginations!r}")
        if split not in self.episodes:
            raise ConfigError(f"split {split!r} is not loaded (loaded: {sorted(self.episodes)})")
        if imaginations == "none":
            return self.episodes[split], None
        if split not in self.imaginations:
            raise ConfigError(f"imaginations={imaginations!r} needs imagination features, and none are loaded for "
                              f"split {split!r} (a model without imaginations runs with 'none')")
        eps, feats = self.episodes[split], self.imaginations[split]
        if imaginations == "wrong":
            feats = wrong_imaginations(eps, feats, self.seed)
        elif imaginations == "goal":
            eps, feats = goal_only(eps, feats)
        return eps, (None if imaginations == "none" else feats)

    def make_batch(self, episodes, features, split, buckets: BT.BucketConfig | None = None):
        batch, meta = BT.make_batch(episodes, self.world, buckets or self.buckets, imaginations=features,
                                    noun_phrase_segs=self.noun_phrases[split],
                                    imagination_dim=self.model_config.imagination_feat_size, task=self.task,
                                    sub_instr_spans=None if not self.sub_instructions else self.sub_instructions[split])
        A.check_token_ids(batch, self.model_config)
        return batch, meta

    def batches(self, split: str = "train", imaginations: str = "normal") -> BucketedBatches:
        eps, feats = self._episodes_and_features(split, imaginations)

        def make(indices):
            return self.make_batch([eps[i] for i in indices], feats, split)[0]

        return BucketedBatches(len(eps), self.buckets.batch_size, make,
                               bucket_of=lambda i: BT.pick_bucket(len(eps[i].instr_encoding),
                                                                  self.buckets.text_lengths, "instruction length"))

    # -------------------------------------------------------------------------------- training

    def loss_fn(self, params, batch, rng, env):
        return A.dagger_loss(params, batch, rng, env=env, model_config=self.model_config,
                             agent_config=self.agent_config, compile_config=self.compile_config)

    # -------------------------------------------------------------------------------- evaluation

    def predict(self, params, split: str, imaginations: str = "normal", *, mesh=None,
                per_device_batch: int | None = None, progress: bool = False, with_stats: bool = False,
                batching: str = "continuous"):
        """Argmax rollouts of ``split`` -> DUET-format records (``predObjId`` for REVERIE), data-parallel
        over ``mesh`` (train/evaluation.py; default one device); ``with_stats``: also the PredictStats.
        batching: 'continuous' (a finished episode's slot takes the next episode: agents/continuous.py)
        or 'static' (one rollout per batch, until its longest episode stops, as the original)."""
        if batching not in BATCHING:
            raise ConfigError(f"batching must be one of {BATCHING}, got {batching!r}")
        eps, feats, agent, rollout, where = self.argmax_pass(split, imaginations)

        def decode(out, meta):
            A.check_output(out, meta, where=where)
            return A.predictions(out, self.world, meta, reverie=self.task == "reverie")

        def continuous(p, batches, env, place, context_width):
            runner = ContinuousArgmax(env=env, model_config=self.model_config, agent_config=agent, place=place,
                                      compile_config=self.compile_config)
            return runner.run(p, batches, context_width)

        records, stats = predict_episodes(
            eps, self.buckets, make_batch=lambda group, buckets: self.make_batch(group, feats, split, buckets), rollout=rollout,
            decode=decode, params=params, device_inputs=self.eval_env or self.env, mesh=mesh,
            per_device_batch=per_device_batch, progress=progress, desc=f"predict {split}",
            continuous=continuous if batching == "continuous" else None)
        return (records, stats) if with_stats else records

    def argmax_pass(self, split: str, imaginations: str = "normal", *, attention: bool = False):
        """What an argmax pass over ``split`` runs, as ``predict`` runs it: (episodes, imagination features,
        the evaluation AgentConfig, ``rollout(params, batch, env)`` one static batch, the name used in
        errors). attention: the rollout's output also holds the per-step cross-attention
        (``duet_agent.ATTENTION_FIELDS``; its own program, the same trajectories)."""
        eps, feats = self._episodes_and_features(split, imaginations)
        # evaluation always uses a GraphMap that cannot overflow (check_output would refuse otherwise)
        agent = dataclasses.replace(self.agent_config, null_imaginations=(imaginations == "null"),
                                    n_max=max(self.agent_config.n_max, self.eval_n_max))

        def rollout(p, batch, env):
            return A.jit_rollout(p, batch, None, env=env, model_config=self.model_config, agent_config=agent,
                                 mode="argmax", attention=attention, compile_config=self.compile_config)
        return eps, feats, agent, rollout, f"{split} ({imaginations} imaginations)"

    def evaluate(self, params, split: str, imaginations: str = "normal", *, mesh=None,
                 progress: bool = False, limit: int | None = None) -> dict[str, float]:
        """The split's metrics; ``limit``: on its first ``limit`` episodes only (file order)."""
        records = first_episodes(self, split, limit).predict(params, split, imaginations, mesh=mesh, progress=progress)
        return self.score(records, split, imaginations, require_all=limit is None)[0]

    def score(self, records, split: str, imaginations: str = "normal", *, require_all: bool = True):
        """(summary, EvalResult) of DUET-format records on ``split`` (the original's metrics, x100)."""
        return score_records(self.evaluators, records, split, imaginations, reverie=self.task == "reverie",
                             require_all=require_all)

    def eval_fn(self, split: str = "val_unseen", imaginations: str = "normal", *, limit: int | None = None):
        """For imaginejax.train.loop.train: validation on `split` every eval_every iterations, over the run's mesh;
        ``limit``: on the split's first ``limit`` episodes only (a quick check; not the split's score)."""
        first_episodes(self, split, limit)  # a bad limit is refused now, not at the first validation

        def fn(params, iteration, *, mesh=None, progress=False):
            return {split: self.evaluate(params, split, imaginations, mesh=mesh, progress=progress, limit=limit)}
        return fn


def _buckets(longest: int, sizes: Sequence[int]) -> tuple[int, ...]:
    chosen = tuple(s for s in sizes if s < longest) + (next((s for s in sizes if s >= longest), longest),)
    return chosen


def tiny_model_config(feat_dim: int, **overrides) -> duet.DuetConfig:
    """The demo's small DUET-Imagine: hidden = feature size, 4 heads, 2 text / 1 panorama / 2 cross layers."""
    base = dict(hidden_size=feat_dim, num_attention_heads=4, intermediate_size=2 * feat_dim, num_l_layers=2,
                num_pano_layers=1, num_x_layers=2, vocab_size=30522, image_feat_size=feat_dim,
                imagination_feat_size=feat_dim, imagination_mlp_hidden=128)
    base.update(overrides)
    return duet.DuetConfig(**base)
