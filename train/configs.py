"""Experiment configs: one Python function per experiment, its docstring says how to run it, on what,
for how long, and what it should give.

A config function returns an `Experiment` (train/experiment.py), pure typed data: the loop's
`TrainConfig`, the task family's frozen settings dataclass (train/settings.py: every setting typed,
with its default and a one-line doc), an optional `Sweep`, and the name of the task whose wiring
(train/wiring.py) builds the loss, data, initial parameters and validation from it.
`get_experiment(name, overrides)` applies command-line overrides, each value read by its field's type:

  iters=2000  seed=1  compute_dtype=bfloat16     TrainConfig fields (or train.iters=2000, ...)
  optimizer.lr=2e-5  optimizer.chunk=2000        ThreeStageConfig fields (optimizer.iters follows iters)
  sweep.seeds=0,1,2  sweep.learning_rates=1e-5,2e-5
  settings.num_examples=64 (or num_examples=64)  the experiment's settings

`imaginejax train --config NAME --show` prints a config's docstring, its settings with their types and
docs, and the resolved values.
"""
from __future__ import annotations

from typing import Callable, Sequence

from imaginejax.errors import ConfigError
from imaginejax.models.hamt import HAMTConfig
from imaginejax.optim.three_stage import ThreeStageConfig
from imaginejax.train.experiment import Experiment, apply_overrides
from imaginejax.train.hamt_task import hamt_imagine_optimizer, tiny_hamt_config
from imaginejax.train.loop import TrainConfig
from imaginejax.train.settings import (DuetR2RSettings, DuetReverieSampleSettings, DuetReverieSettings, DuetSampleSettings,
                            DuetTinySettings, HamtR2RSettings, HamtSampleSettings, ToySettings)

# The original's AdamW groups are [contrastive_alignment_model, imagine_embeddings, rest]: the
# transformer imagination encoder (part of imagine_embeddings) trains with the type embedding. For a
# model without it these patterns give exactly the default groups.
_IMAGINE_EMBEDDINGS = dict(imagination_type_embedding_pattern=r"^(imagination_type_embedding|imagination_encoder)/",
                           base_pattern=r"^(?!imagination_mlp/|imagination_type_embedding/|imagination_encoder/)")


# ----------------------------------------------------------------------------------------------------
# Configs


def toy() -> Experiment:
    """The train loop end to end on the toy problem of `train/toy.py` (DUET-Imagine's parameter groups,
    two shape buckets, dropout, a validation with 'sr'/'spl' names).

    Command:  imaginejax train --config toy --workdir runs/toy
    Hardware: any CPU (the batch of 8 is split over every device: 1, 2, 4 or 8).
    Runtime:  about 35 s on 2 shared CPU cores with 4 forced host devices, most of it compilation
              (2 buckets); the steady state is a few hundred it/s.
    Expected (measured, seed 0, 4 CPU devices): the train loss (mse + 0.1 alignment) is 0.34 over the
              first window of 20 iterations and 0.19 over the last; val_unseen "sr" (100 / (1 + mse))
              rises from 74.4 at iteration 50 to 88.7 at 300; checkpoint 300 (latest and best by
              sr + spl) stays in runs/toy/checkpoints.
    """
    optimizer = ThreeStageConfig(iters=300, lr=1e-2)
    return Experiment(
        name="toy", task="toy",
        train=TrainConfig(iters=300, batch_size=8, optimizer=optimizer, log_every=20, eval_every=50,
                          checkpoint_every=50),
        settings=ToySettings(num_examples=64, num_val_examples=24, data_seed=1234, dropout=0.1),
    )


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
    Speed:    settings.unroll_steps=None (CompileConfig.unrolls_steps chooses by backend): on an
              accelerator the training rollouts' steps are compiled unrolled, more compile once for a
              faster step all run long; on a CPU the rolled loop (the unrolled full-size DAgger step
              compiles for tens of minutes there: benchmarks/README.md); True / False force either.
              settings.teacher_plan=True
              (DuetTask.with_teacher_plan): the teacher rollouts run only the steps and GraphMap
              widths teacher forcing reaches on the train split, as the original, which pads to the
              batch and stops early: on R2R train 7 steps of 15 / 20 / 25 / 30 / 35 / 39 / 44 slots
              instead of 15 steps of up to 65 (results unchanged).
    The wiring is exercised on the bundled sample world, which has the same layout (tests).
    """
    optimizer = ThreeStageConfig(iters=100_000, lr=1e-5, chunk=2000, **_IMAGINE_EMBEDDINGS)
    return Experiment(
        name="duet_imagine_r2r", task="duet_r2r",
        train=TrainConfig(iters=100_000, batch_size=8, optimizer=optimizer, log_every=2000,
                          eval_every=2000, checkpoint_every=2000),
        settings=DuetR2RSettings(ml_weight=0.2, cosine_weight=0.5, feat_dropout=0.4, eval_split="val_unseen",
                                 imagine_features_type=None, unroll_steps=None, teacher_plan=True,
                                 train_imaginations="normal", eval_imaginations="normal",
                                 sub_instruction_text=False, bypass_imag_encoder=True,
                                 concat_imagine_with="language"),
    )


def duet_tiny() -> Experiment:
    """DAgger finetuning of the duet_tiny fixture model (H64, 2/1/2 layers) on the fixture's 3 R2R
    episodes, the DUET-Imagine loss and rollout of `imaginejax.agents.duet_agent` end to end: the
    device-resident environment, bucketed `AgentBatch`es, the three-stage schedule, and validation by
    argmax rollouts scored with R2REvaluator (split 'val_train_seen', the training episodes, as the
    original's val_train_seen). View features and imaginations are seeded noise (the fixture ships
    none): this checks the training machinery, not navigation skill.

    Command:  imaginejax train --config duet_tiny --workdir runs/duet_tiny   (from any folder: the fixture
              is found under settings.data_root, default $IMAGINEJAX_FIXTURES, else the repository's
              tests/data; settings.fixture_dir / settings.connectivity_dir point elsewhere)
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
        name="duet_tiny", task="duet_tiny",
        train=TrainConfig(iters=20, batch_size=4, optimizer=optimizer, log_every=5, eval_every=10,
                          checkpoint_every=10, best_split="val_train_seen"),
        settings=DuetTinySettings(feature_seed=0, text_lengths=(24, 32), imagination_counts=(4,), max_path_len=8),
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
        name="duet_imagine_sample", task="duet_sample",
        train=TrainConfig(iters=150, batch_size=8, optimizer=optimizer, log_every=15, eval_every=75,
                          checkpoint_every=75),
        settings=DuetSampleSettings(alignment_loss="cosine", align_imaginations=True, project_all=False,
                                    lad_fusion=False, train_imaginations="normal", eval_imaginations="normal",
                                    train_map_nodes=48, imagination_pattern="imaginations_{split}.hdf5"),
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
        name="duet_imagine_reverie_sample", task="duet_reverie_sample",
        train=TrainConfig(iters=150, batch_size=8, optimizer=optimizer, log_every=15, eval_every=75,
                          checkpoint_every=75),
        settings=DuetReverieSampleSettings(base_iters=200, base_lr=1e-3,
                                           base_workdir="runs/duet_imagine_reverie_sample_base",
                                           alignment_loss="cosine", detach_text=False, train_imaginations="normal",
                                           eval_imaginations="normal", eval_split="val_unseen", train_map_nodes=48),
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
              unroll_steps None (speed only, by backend, as duet_imagine_r2r).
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
        name="duet_imagine_reverie", task="duet_reverie",
        train=TrainConfig(iters=100_000, batch_size=8, optimizer=optimizer, log_every=2000,
                          eval_every=2000, checkpoint_every=2000),
        settings=DuetReverieSettings(num_heads=12, splits=("train", "val_seen", "val_unseen"), versions={},
                                     max_objects=20, ml_weight=0.2, cosine_weight=0.5, feat_dropout=0.4,
                                     detach_text=False, eval_split="val_unseen", unroll_steps=None,
                                     train_imaginations="normal", eval_imaginations="normal"),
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
    optimizer = hamt_imagine_optimizer(100_000, 1e-5, HAMTConfig.imagine_r2r(), critic_lr=1e-5, chunk=2000)
    return Experiment(
        name="hamt_imagine_r2r", task="hamt_r2r",
        train=TrainConfig(iters=100_000, batch_size=8, optimizer=optimizer, log_every=2000,
                          eval_every=2000, checkpoint_every=2000),
        settings=HamtR2RSettings(ml_weight=0.2, cosine_weight=0.5, feat_dropout=0.4, critic_dropout=0.5,
                                 eval_split="val_unseen", train_imaginations="normal", eval_imaginations="normal",
                                 sub_instruction_text=False, bypass_imag_encoder=True,
                                 concat_imagine_with="language"),
    )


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
    iters, lr = 100, 1e-4
    optimizer = hamt_imagine_optimizer(iters, lr, tiny_hamt_config(64), critic_lr=lr)
    return Experiment(
        name="hamt_imagine_sample", task="hamt_sample",
        train=TrainConfig(iters=iters, batch_size=8, optimizer=optimizer, log_every=max(1, iters // 10),
                          eval_every=50, checkpoint_every=50),
        settings=HamtSampleSettings(train_imaginations="normal", eval_imaginations="normal"),
    )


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


def get_experiment(name: str, overrides: Sequence[str] = ()) -> Experiment:
    """Config ``name`` with the ``key=value`` overrides applied (train/experiment.py's keys and types)."""
    if name not in CONFIGS:
        raise ConfigError(f"unknown config {name!r}; available: {sorted(CONFIGS)}")
    return apply_overrides(CONFIGS[name](), overrides)
