"""Everything a HAMT / HAMT-Imagine run needs on one data directory, wired to the train loop and the evaluator.

    task = HamtTask.from_sample_world(load_sample_world(), tiny_hamt_config(64), HamtAgentConfig())
    data = task.batches("train")                        # imaginejax.train.loop.BucketedBatches
    loss_fn = task.loss_fn                              # 0.2 x teacher IL + sampled A2C (+ 0.5 x cosine per rollout)
    optimizer = hamt_imagine_optimizer(iters, lr, task.model_config)   # three stages + the critic at 1e-5
    task.evaluate(params, "val_unseen", imaginations="wrong")          # the original's metrics (x100)

The parameters are one tree, `hamt_agent.agent_params(vln_bert, critic)`: the VLN-BERT params at the
top level plus 'critic' (`init_params`), so one gradient covers both. The three-stage groups
(`hamt_param_groups`, regexes over the '/'-joined names):

  imagination_mlp             imagination_mlp (the original's contrastive_alignment_model)
  imagination_type_embedding  imagination_type_embedding (+ imagination_encoder: the original's
                              `imagine_embeddings` module, for the non-bypass ablation)
  base                        the rest of the VLN-BERT
  critic                      critic: its own AdamW in the original, lr 1e-5 in every stage, not clipped
  never trained               the text embeddings (all but the token-type table, which the observation
                              tokens read too) and text layers (fix_lang_embedding: their output is
                              detached), the history embeddings (fix_hist_embedding): torch never gives
                              them a gradient, so they get no update, weight decay or Adam moments.

Imagination modes are DuetTask's (`imaginejax.train.duet_task`): normal, none (no imagination tokens: the
agent's `imagination=False`, the base HAMT path with the same weights), null (tokens present, every imagination mask and alignment anchor zeroed),
wrong (another instruction's imagination features), goal (only the last 'True' sub-instruction's).
Note for HAMT with the paper's 'language' concatenation a masked imagination token gets an attention
weight exp(-10000) = 0 from every other token, so 'null' navigates exactly like 'none'.
"""
from __future__ import annotations

import dataclasses
import os
import pathlib
from typing import Any, Mapping, Sequence

import jax
import numpy as np

import imaginejax
from imaginejax.agents import batching as BT
from imaginejax.data import segmentation as SEG
from imaginejax.agents import hamt_agent as H
from imaginejax.agents.continuous import HamtContinuousArgmax
from imaginejax.agents.duet_agent import check_token_ids
from imaginejax.checkpoint import tree_to_numpy
from imaginejax.checkpoints_convert.hamt import export_hamt_checkpoint, import_hamt_checkpoint
from imaginejax.data.features import ImaginationStore, ViewFeatureStore
from imaginejax.data.r2r import Episode, check_episodes_on_graphs, load_r2r_split, required_viewpoints
from imaginejax.env.environment import build_world
from imaginejax.env.graphs import load_graphs
from imaginejax.errors import CheckpointError, ConfigError
from imaginejax.eval.evaluator import R2REvaluator
from imaginejax.models import hamt
from imaginejax.optim.three_stage import ThreeStageConfig
from imaginejax.train.duet_task import BATCHING, IMAGINATION_MODES, goal_only, wrong_imaginations
from imaginejax.train.evaluation import first_episodes, has_ground_truth, predict_episodes, reads_flags, score_records
from imaginejax.train.loop import BucketedBatches, initial_params

# The parts VLN-Imagine adds to HAMT: the only leaves a base HAMT checkpoint may lack.
NEW_PREFIXES = ("imagination_mlp", "imagination_type_embedding", "imagination_encoder")
CRITIC = H.CRITIC_KEY


# ----------------------------------------------------------------------------------------------------
# Model size and parameter groups


def tiny_hamt_config(feat_dim: int, *, imagine: bool = True, **overrides) -> hamt.HAMTConfig:
    """The sample world's small HAMT(-Imagine): hidden = feature size (the paper's bypass imagination
    token is feature + type embedding, so the imagination feature size must equal the hidden size, as
    768 = 768 in the paper), 4 heads, 2 text / 1 history-panorama / 2 cross-modal layers, the R2R
    script's 50 history positions, bert-base-uncased vocabulary; the critic reads the hidden state
    (the original hard-codes 768 = H)."""
    base = dict(hidden_size=feat_dim, num_attention_heads=4, intermediate_size=2 * feat_dim, num_l_layers=2,
                num_x_layers=2, num_h_pano_layers=1, image_feat_size=feat_dim, imagine_feat_size=feat_dim,
                critic_input_size=feat_dim, mlp_hidden_size=128, max_action_steps=50, vocab_size=30522,
                imagine=imagine)
    base.update(overrides)
    return hamt.HAMTConfig(**base)


def never_trained_patterns(model_config: hamt.HAMTConfig) -> tuple[str, ...]:
    """The parameters torch never gives a gradient under the model's fix_* flags (HAMT_SPEC c):
    detached outputs mean grad None, so no update and no weight decay even when requires_grad."""
    out = []
    if model_config.fix_lang_embedding:
        # the token-type table stays trainable unless the observation tokens are detached as well
        out += [r"^text_embeddings/(?!token_type/)", r"^text_encoder/"]
        if model_config.fix_obs_embedding:
            out.append(r"^text_embeddings/token_type/")
    if model_config.fix_hist_embedding:
        out.append(r"^history_embeddings/")
    if model_config.fix_obs_embedding:
        out.append(r"^observation_embeddings/")
    if model_config.fix_imagine_embeds:
        out += [r"^imagination_type_embedding/", r"^imagination_encoder/"]
    return tuple(out)


def hamt_param_groups(model_config: hamt.HAMTConfig) -> dict[str, Any]:
    """ThreeStageConfig options for the `agent_params` tree (every parameter in one group)."""
    return dict(
        imagination_mlp_pattern=r"^imagination_mlp/",
        imagination_type_embedding_pattern=r"^(imagination_type_embedding|imagination_encoder)/",
        base_pattern=rf"^(?!imagination_mlp/|imagination_type_embedding/|imagination_encoder/|{CRITIC}/)",
        critic_pattern=rf"^{CRITIC}/",
        never_trained_patterns=never_trained_patterns(model_config))


def hamt_imagine_optimizer(iters: int, lr: float, model_config: hamt.HAMTConfig, *, critic_lr: float = 1e-5,
                           chunk: int | None = None, **overrides) -> ThreeStageConfig:
    """The paper's HAMT-Imagine schedule (variant4): new parts 10 x lr, then 5 x lr with the rest at
    0.1 x lr, then everything at 0.1 x lr; the critic at `critic_lr` (1e-5) throughout; AdamW wd 0.01,
    clip 40 on vln_bert only."""
    return ThreeStageConfig(iters=iters, lr=lr, chunk=chunk, critic_lr=critic_lr,
                            **{**hamt_param_groups(model_config), **overrides})


def hamt_base_optimizer(iters: int, lr: float, model_config: hamt.HAMTConfig, *,
                        critic_lr: float | None = None) -> ThreeStageConfig:
    """Base HAMT finetuning (`Seq2SeqCMTAgent`: two plain AdamW, wd 0.01, clip 40 on vln_bert): one
    stage, every trainable parameter at lr, the critic at critic_lr (None: lr)."""
    return ThreeStageConfig(iters=iters, lr=lr, stage1_fraction=0.0, stage2_fraction=0.0, stage3_multiplier=1.0,
                            critic_lr=critic_lr, **hamt_param_groups(model_config))


def init_params(rng: jax.Array, model_config: hamt.HAMTConfig) -> dict:
    """`agent_params` of a fresh agent: the VLN-BERT's HF init, the critic's torch Linear init."""
    r_bert, r_critic = jax.random.split(rng)
    return H.agent_params(hamt.init_hamt(r_bert, model_config), hamt.init_critic(r_critic, model_config))


def imagine_params_from_base(rng: jax.Array, model_config: hamt.HAMTConfig, base: Mapping) -> tuple[dict, list[str]]:
    """HAMT-Imagine params from a base HAMT's `agent_params`: every base leaf copied (strict:
    a missing, extra or mis-shaped one is a CheckpointError), the imagination parts at their N(0, 0.02)
    init as in the official finetuning. Returns (params, names left at their init)."""
    if not model_config.imagine:
        raise ConfigError("imagine_params_from_base: the model config has imagine=False")
    return initial_params(rng, lambda r: init_params(r, model_config), dict(base), new_prefixes=NEW_PREFIXES)


BUNDLED_BASE = "sample_world_hamt_base.pt"


def bundled_base_checkpoint():
    """The sample world's base HAMT (original PyTorch layout), bundled with the package."""
    return pathlib.Path(imaginejax.__file__).parent / "data" / "assets" / BUNDLED_BASE


def import_base_checkpoint(path, model_config: hamt.HAMTConfig | None = None, *,
                           num_heads: int | None = None) -> tuple[dict, hamt.HAMTConfig]:
    """A base HAMT checkpoint in the original layout (`Seq2SeqCMTAgent.save`: {'vln_bert', 'critic'})
    -> (`agent_params`, its config). With `model_config`, the sizes that decide the parameter shapes
    must agree with it (and its head count is used)."""
    if num_heads is None and model_config is not None:
        num_heads = model_config.num_attention_heads
    params, critic, cfg = import_hamt_checkpoint(path, num_heads=num_heads)
    if model_config is not None:
        keys = ("hidden_size", "intermediate_size", "num_l_layers", "num_x_layers", "num_h_pano_layers",
                "image_feat_size", "angle_feat_size", "vocab_size", "max_action_steps", "critic_input_size",
                "critic_hidden_size")
        mismatch = {k: (getattr(cfg, k), getattr(model_config, k)) for k in keys
                    if getattr(cfg, k) != getattr(model_config, k)}
        if mismatch:
            raise CheckpointError(f"{path}: the checkpoint does not fit the model (checkpoint, model): {mismatch}")
    if critic is None:
        raise CheckpointError(f"{path}: no 'critic' entry (HAMT finetuning needs the critic's weights)")
    return H.agent_params(params, critic), cfg


def export_base_checkpoint(params, model_config: hamt.HAMTConfig, path) -> None:
    """`agent_params` of a base HAMT -> the original layout (atomic), readable by `import_base_checkpoint`."""
    vln_bert, critic = H.split_agent_params(tree_to_numpy(params))
    export_hamt_checkpoint(vln_bert, critic, model_config, path)


# ----------------------------------------------------------------------------------------------------
# The task


@dataclasses.dataclass
class HamtTask:
    world: Any                                 # imaginejax.env.environment.World
    env: Any                                   # hamt_agent's device-resident environment
    model_config: hamt.HAMTConfig
    agent_config: Any                          # hamt_agent.HamtAgentConfig
    buckets: BT.BucketConfig
    episodes: dict[str, list[Episode]]
    imaginations: dict[str, dict[str, np.ndarray]]   # empty for a base HAMT task without imaginations
    noun_phrases: dict[str, dict[str, list]]
    evaluators: dict[str, Any]
    seed: int = 0

    @classmethod
    def from_data_dir(cls, data_dir, model_config: hamt.HAMTConfig, agent_config=None, *, view_features,
                      imagination_files: Mapping[str, Any] | None = None,
                      noun_phrase_files: Mapping[str, Any] | None = None, splits=("train", "val_unseen"),
                      batch_size: int = 8, seed: int = 0, single_text_bucket: bool = False,
                      max_instr_len: int | None = None, candidate_order: str = "mattersim", scans=None) -> "HamtTask":
        """A folder laid out like the public data (connectivity/, R2R/, FGR2R/, R2R-Imagine/), the HAMT
        view features ("{scan}_{vp}" -> (36, >= D), e.g. vitbase_r2rfte2e; only the first D columns are
        read, as `ImageFeaturesDB`), and for HAMT-Imagine one imagination store per split ("{path_id}_{j}"
        -> (n_true, D), the off-the-shelf ViT) and one noun-phrase file per split (the official
        fgr2r_nounphrase_segmentation_data_{split}.json). Everything is validated up front.

        imagination_files None: a base HAMT task (no imaginations loaded; every mode but 'none' refused).
        max_instr_len: base HAMT truncates instructions to 60 tokens; HAMT-Imagine does not truncate
        (the original comments the slice out), and truncation with imaginations is refused because the
        noun-phrase spans index the full instruction.
        """
        if imagination_files is not None and max_instr_len is not None:
            raise ConfigError("HamtTask: max_instr_len truncates instructions, which HAMT-Imagine does not do "
                              "(the noun-phrase spans index the full instruction); use None with imaginations")
        if imagination_files is not None and noun_phrase_files is None:
            raise ConfigError("HamtTask: imagination_files need noun_phrase_files (the alignment anchors)")
        if imagination_files is not None and not model_config.imagine:
            raise ConfigError("HamtTask: imagination files given for a model without imaginations (imagine=False)")
        with_imag = imagination_files is not None
        feat_dim = model_config.image_feat_size
        graphs = load_graphs(os.path.join(os.fspath(data_dir), "connectivity"), scans)
        env_world = build_world(graphs, candidate_order)
        episodes, imaginations, nps, evaluators = {}, {}, {}, {}
        with ViewFeatureStore(view_features, feat_dim) as views:
            for split in splits:
                eps = load_r2r_split(data_dir, split, imagine_flags=reads_flags(data_dir, split, imagination_files),
                                     tokenize=True, max_instr_len=max_instr_len)
                check_episodes_on_graphs(eps, graphs)
                views.check(required_viewpoints(eps, graphs))
                episodes[split] = eps
                if with_imag:
                    for what, files in (("imagination_files", imagination_files), ("noun_phrase_files", noun_phrase_files)):
                        if split not in files:
                            raise ConfigError(f"HamtTask: {what} has no entry for split {split!r} (has {sorted(files)})")
                    with ImaginationStore(imagination_files[split], model_config.imagine_feat_size) as store:
                        store.check(eps)
                        imaginations[split] = {
                            e.instr_id: store.get(e.instr_id, sum(map(bool, e.imagine_flags or ()))) for e in eps}
                    nps[split] = SEG.load_noun_phrase_segments(noun_phrase_files[split])
                # the train split too: the original's val_train_seen (the agent on its own training episodes);
                # a split without ground-truth paths (test) is scored by the leaderboard only
                if has_ground_truth(eps):
                    evaluators[split] = R2REvaluator.from_data_dir(data_dir, split, graphs=graphs)
            table = views.table(env_world.feature_keys)
        longest = max(len(e.instr_encoding) for eps in episodes.values() for e in eps)
        most = max(len(e.imagine_flags or ()) for eps in episodes.values() for e in eps)
        sizes = (longest,) if single_text_bucket else _text_buckets(longest, (48, 64, 96, 128, 192, 256))
        buckets = BT.BucketConfig(batch_size=batch_size, text_lengths=sizes, imagination_counts=(max(8, most),),
                                  max_path_len=20)
        if agent_config is None:
            agent_config = H.HamtAgentConfig(imagination=with_imag)
        env = make_env(env_world, table, model_config)
        return cls(env_world, env, model_config, agent_config, buckets, episodes, imaginations, nps, evaluators, seed)

    @classmethod
    def from_sample_world(cls, world, model_config: hamt.HAMTConfig, agent_config=None, *,
                          splits=("train", "val_unseen"), batch_size: int = 8, seed: int = 0) -> "HamtTask":
        """The bundled sample world (`load_sample_world()`), one text bucket; imaginations when the model
        has them."""
        imag = model_config.imagine
        return cls.from_data_dir(
            world.root, model_config, agent_config, view_features=world.view_features_path,
            imagination_files={s: world.imagination_path(s) for s in splits} if imag else None,
            noun_phrase_files={s: world.noun_phrases_path(s) for s in splits} if imag else None,
            splits=splits, batch_size=batch_size, seed=seed, single_text_bucket=True)

    def init_params(self, rng: jax.Array) -> dict:
        return init_params(rng, self.model_config)

    # -------------------------------------------------------------------------------- batches

    def _episodes_and_features(self, split: str, imaginations: str):
        if imaginations not in IMAGINATION_MODES:
            raise ConfigError(f"imaginations must be one of {IMAGINATION_MODES}, got {imaginations!r}")
        if split not in self.episodes:
            raise ConfigError(f"split {split!r} is not loaded (loaded: {sorted(self.episodes)})")
        eps = self.episodes[split]
        if imaginations == "none":
            return eps, None
        if not self.model_config.imagine or split not in self.imaginations:
            raise ConfigError(f"imaginations={imaginations!r} needs a HAMT-Imagine task (imagine=True, imagination "
                              f"files loaded); this one has none")
        feats = self.imaginations[split]
        if imaginations == "wrong":
            feats = wrong_imaginations(eps, feats, self.seed)
        elif imaginations == "goal":
            eps, feats = goal_only(eps, feats)
        return eps, feats

    def make_batch(self, episodes, features, split, *, null: bool = False, buckets: BT.BucketConfig | None = None):
        batch, meta = BT.make_batch(episodes, self.world, buckets or self.buckets, imaginations=features,
                                    noun_phrase_segs=self.noun_phrases.get(split),
                                    imagination_dim=self.model_config.imagine_feat_size)
        if null:
            # the imagination tokens stay in the input, every one masked, and no alignment anchor
            batch = batch._replace(imagine_masks=np.zeros_like(batch.imagine_masks),
                                   np_token_counts=np.zeros_like(batch.np_token_counts))
        check_token_ids(batch, self.model_config)
        return batch, meta

    def batches(self, split: str = "train", imaginations: str = "normal") -> BucketedBatches:
        eps, feats = self._episodes_and_features(split, imaginations)
        null = imaginations == "null"

        def make(indices):
            return self.make_batch([eps[i] for i in indices], feats, split, null=null)[0]

        return BucketedBatches(len(eps), self.buckets.batch_size, make,
                               bucket_of=lambda i: BT.pick_bucket(len(eps[i].instr_encoding),
                                                                  self.buckets.text_lengths, "instruction length"))

    # -------------------------------------------------------------------------------- training

    def agent_for(self, imaginations: str):
        """'none' runs the base HAMT path (the agent's imagination=False: no imagination tokens at all)."""
        return dataclasses.replace(self.agent_config, imagination=self.model_config.imagine and imaginations != "none")

    def base_task(self) -> "HamtTask":
        """The same data with the base HAMT model (no imagination parts, no imagination tokens)."""
        return dataclasses.replace(self, model_config=dataclasses.replace(self.model_config, imagine=False),
                                   agent_config=dataclasses.replace(self.agent_config, imagination=False),
                                   imaginations={}, noun_phrases={})

    def loss_fn(self, params, batch, rng, env):
        return hamt_loss(params, batch, rng, env=env, model_config=self.model_config,
                         agent_config=self.agent_for("normal"))

    def loss_fn_for(self, imaginations: str):
        """The loss of training batches made with ``batches(split, imaginations)``: 'none' trains the
        base HAMT path (no imagination tokens, no alignment loss), as evaluation with 'none' runs it."""
        if imaginations == "normal":
            return self.loss_fn
        agent_config = self.agent_for(imaginations)

        def loss_fn(params, batch, rng, env):
            return hamt_loss(params, batch, rng, env=env, model_config=self.model_config, agent_config=agent_config)
        return loss_fn

    # -------------------------------------------------------------------------------- evaluation

    def predict(self, params, split: str, imaginations: str = "normal", *, mesh=None,
                per_device_batch: int | None = None, progress: bool = False, with_stats: bool = False,
                batching: str = "continuous"):
        """Argmax rollouts of ``split`` -> HAMT-format records, data-parallel over ``mesh``
        (train/evaluation.py). ``params``: the agent tree (VLN-BERT + 'critic') or the VLN-BERT params
        alone; the critic is never applied here (a checkpoint's critic need not even fit the model).
        batching: 'continuous' (a finished episode's slot takes the next episode: agents/continuous.py)
        or 'static' (one rollout per batch, until its longest episode stops, as the original)."""
        if batching not in BATCHING:
            raise ConfigError(f"batching must be one of {BATCHING}, got {batching!r}")
        eps, make_batch, rollout, where = self.argmax_pass(split, imaginations)
        agent_config = self.agent_for(imaginations)

        def decode(out, meta):
            H.check_output(out, meta, where=where)
            return H.predictions(out, self.world, meta)

        def continuous(p, batches, env, place, context_width):
            runner = HamtContinuousArgmax(env=env, model_config=self.model_config, agent_config=agent_config,
                                          place=place)
            return runner.run(p, batches, context_width)

        records, stats = predict_episodes(
            eps, self.buckets, make_batch=make_batch, rollout=rollout, decode=decode,
            params=self.vln_bert(params), device_inputs=self.env, mesh=mesh, per_device_batch=per_device_batch,
            progress=progress, desc=f"predict {split}", continuous=continuous if batching == "continuous" else None)
        return (records, stats) if with_stats else records

    @staticmethod
    def vln_bert(params):
        """The VLN-BERT params of an agent tree (VLN-BERT + 'critic') or of the VLN-BERT params alone."""
        return H.split_agent_params(params)[0] if H.CRITIC_KEY in params else params

    def argmax_pass(self, split: str, imaginations: str = "normal", *, attention: bool = False):
        """What an argmax pass over ``split`` runs, as ``predict`` runs it: (episodes,
        ``make_batch(group, buckets)``, ``rollout(vln_bert_params, batch, env)`` one static batch, the name
        used in errors). attention: the rollout's output also holds the per-step cross-attention
        (``hamt_agent.ATTENTION_FIELDS``; its own program, the same trajectories)."""
        eps, feats = self._episodes_and_features(split, imaginations)
        agent_config = self.agent_for(imaginations)

        def rollout(p, batch, env):
            return H.jit_rollout(p, None, batch, None, env=env, model_config=self.model_config,
                                 agent_config=agent_config, mode="argmax", attention=attention)

        def make_batch(group, buckets):
            return self.make_batch(group, feats, split, null=imaginations == "null", buckets=buckets)
        return eps, make_batch, rollout, f"{split} ({imaginations} imaginations)"

    def evaluate(self, params, split: str, imaginations: str = "normal", *, mesh=None,
                 progress: bool = False, limit: int | None = None) -> dict[str, float]:
        """The split's metrics; ``limit``: on its first ``limit`` episodes only (file order)."""
        records = first_episodes(self, split, limit).predict(params, split, imaginations, mesh=mesh, progress=progress)
        return self.score(records, split, imaginations, require_all=limit is None)[0]

    def score(self, records, split: str, imaginations: str = "normal", *, require_all: bool = True):
        """(summary, EvalResult) of HAMT-format records on ``split`` (the original's metrics, x100)."""
        return score_records(self.evaluators, records, split, imaginations, require_all=require_all)

    def eval_fn(self, split: str = "val_unseen", imaginations: str = "normal", *, limit: int | None = None):
        """For imaginejax.train.loop.train: validation on `split` every eval_every iterations, over the run's mesh;
        ``limit``: on the split's first ``limit`` episodes only (a quick check; not the split's score)."""
        first_episodes(self, split, limit)  # a bad limit is refused now, not at the first validation

        def fn(params, iteration, *, mesh=None, progress=False):
            return {split: self.evaluate(params, split, imaginations, mesh=mesh, progress=progress, limit=limit)}
        return fn


def _text_buckets(longest: int, sizes: Sequence[int]) -> tuple[int, ...]:
    return tuple(s for s in sizes if s < longest) + (next((s for s in sizes if s >= longest), longest),)


# ----------------------------------------------------------------------------------------------------
# The agent: every call into imaginejax.agents.hamt_agent is here.


def make_env(world, table, model_config: hamt.HAMTConfig):
    return H.make_hamt_env(world, table, model_config)


def hamt_loss(params, batch, rng, *, env, model_config, agent_config):
    return H.hamt_loss(params, batch, rng, env=env, model_config=model_config, agent_config=agent_config)
