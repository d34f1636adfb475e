"""The settings of each task family: frozen, typed dataclasses whose fields carry their default and a
one-line doc (`imaginejax train --config NAME --show` prints them). Each value is checked against its
declared type when the settings are built; `validate` / `check_train` hold the checks across settings
(the ablations the paper has, the refused ones with the reason), each a one-line ConfigError naming
the setting, before any file is read.
"""
from __future__ import annotations

import dataclasses
import os
import pathlib
from typing import ClassVar, Literal, Mapping

from imaginejax.data import layout
from imaginejax.errors import ConfigError
from imaginejax.train.experiment import Settings, setting
from imaginejax.train.loop import TrainConfig

# settings.imagine_features_type (the original's --imagine_features_type) -> the official store folder
IMAGINATION_FEATURE_DIRS = {"off-the-shelf-vit": "vit-off-the-shelf-imagination-features-v2",
                            "hamt-vit": "vit-hamt-imagination-features-v2"}

# The imagination modes of the paper's ablations (train/duet_task.py designs them; the original code has
# none): every mode at test time (the validation); in training only those that change what is learnt
# (null / wrong are test-time probes of a trained agent). The sample-world configs take every mode the
# tasks accept.
ImaginationMode = Literal["normal", "null", "wrong", "goal", "none"]
TrainImaginationMode = Literal["normal", "goal", "none"]
# REVERIE has one (goal) imagination per instruction: 'goal' would be 'normal' again.
ReverieEvalMode = Literal["normal", "null", "wrong", "none"]
ReverieTrainMode = Literal["normal", "none"]
ConcatImagineWith = Literal["language", "visual"]
AlignmentLoss = Literal["cosine", "infonce", "none"]
ImagineFeaturesType = Literal[tuple(IMAGINATION_FEATURE_DIRS)]   # the folders' names, in one place

_TEST_TIME = " (null / wrong are test-time ablations)"
_REVERIE_GOAL = " (REVERIE's one imagination per instruction is the goal's: 'goal' is 'normal')"

# duet_tiny's files: the repository's test fixtures, found from this file (not from the working
# directory), or under $IMAGINEJAX_FIXTURES
FIXTURES_ENV = "IMAGINEJAX_FIXTURES"
REPOSITORY_FIXTURES = pathlib.Path(__file__).resolve().parents[1] / "tests" / "data"


def _filled(settings, defaults: Mapping[str, str]):
    """settings with each unset (None / empty) setting of ``defaults`` at its default."""
    return dataclasses.replace(settings, **{k: v for k, v in defaults.items() if not getattr(settings, k)})


def _check_eval_split(eval_split: str, splits: tuple[str, ...]) -> None:
    """The validation's split is loaded (otherwise the run would stop at its first validation, after
    the training step has compiled and run) and has ground truth."""
    if eval_split not in splits:
        raise ConfigError(f"settings.eval_split: {eval_split!r} is not one of settings.splits ({'|'.join(splits)})")
    if eval_split == "test":
        raise ConfigError("settings.eval_split: 'test' has no ground-truth paths to validate on "
                          "(`imaginejax predict` writes its submission)")


def _check_best_split(eval_split: str, train: TrainConfig) -> None:
    """The best checkpoint is kept by the split that is validated."""
    if train.best_split != eval_split:
        raise ConfigError(f"settings.eval_split: {eval_split!r} is validated but best_split is "
                          f"{train.best_split!r}; override best_split={eval_split} too")


# ----------------------------------------------------------------------------------------------------
# The toy problem and the duet_tiny fixture


@dataclasses.dataclass(frozen=True)
class ToySettings(Settings):
    """train/toy.py's regression problem."""

    num_examples: int = setting(64, "training examples")
    num_val_examples: int = setting(24, "validation examples (val_unseen)")
    data_seed: int = setting(1234, "seed of the generated examples")
    dropout: float = setting(0.1, "dropout rate of the toy model")


@dataclasses.dataclass(frozen=True)
class DuetTinySettings(Settings):
    """The duet_tiny fixture model on the fixture's episodes, with seeded noise features."""

    data_root: str | None = setting(None, f"folder holding reference/duet_tiny/ and connectivity/ (None: "
                                          f"${FIXTURES_ENV}, else the repository's tests/data)")
    fixture_dir: str | None = setting(None, "the duet_tiny fixture: episodes.json, state_dict.pt "
                                            "(None: DATA_ROOT/reference/duet_tiny)")
    connectivity_dir: str | None = setting(None, "Matterport3D connectivity graphs of its scans "
                                                 "(None: DATA_ROOT/connectivity)")
    feature_seed: int = setting(0, "seed of the noise view features and imaginations")
    text_lengths: tuple[int, ...] = setting((24, 32), "instruction-length buckets of the batches")
    imagination_counts: tuple[int, ...] = setting((4,), "imagination-count buckets of the batches")
    max_path_len: int = setting(8, "longest ground-truth path a batch holds")

    def root(self) -> pathlib.Path:
        """data_root, else $IMAGINEJAX_FIXTURES, else the repository's tests/data."""
        return pathlib.Path(self.data_root or os.environ.get(FIXTURES_ENV) or REPOSITORY_FIXTURES)

    def fixture_path(self) -> pathlib.Path:
        return pathlib.Path(self.fixture_dir) if self.fixture_dir else self.root() / "reference" / "duet_tiny"

    def connectivity_path(self) -> pathlib.Path:
        return pathlib.Path(self.connectivity_dir) if self.connectivity_dir else self.root() / "connectivity"


# ----------------------------------------------------------------------------------------------------
# The sample-world configs


@dataclasses.dataclass(frozen=True)
class DuetSampleSettings(Settings):
    """DUET-Imagine on the bundled sample world, with the paper's ablations."""

    base_checkpoint: str | None = setting(None, "base DUET in the original PyTorch layout (None: the bundled one)")
    alignment_loss: AlignmentLoss = setting("cosine", "imagination alignment loss (none: projected, no loss)")
    align_imaginations: bool = setting(True, "False: raw imagination tokens, no MLP")
    project_all: bool = setting(False, "the MLP projects every imagination, not only the aligned ones")
    lad_fusion: bool = setting(False, "LAD late fusion")
    train_imaginations: ImaginationMode = setting("normal", "the training batches' imaginations")
    eval_imaginations: ImaginationMode = setting("normal", "the validation's test-time imaginations")
    train_map_nodes: int = setting(48, "GraphMap node slots per episode (AgentConfig.n_max)")
    imagination_dir: str | None = setting(None, "another imagination store: DIR/imagination_pattern per split "
                                                "(None: the bundled features/imaginations_{split}.hdf5)")
    imagination_pattern: str = setting("imaginations_{split}.hdf5", "store file name under imagination_dir")
    sub_instruction_text: bool = setting(False, "each imagination token replaced by the mean language output "
                                                "over its sub-instruction's tokens")
    bypass_imag_encoder: bool = setting(True, "False: the transformer imagination encoder")
    concat_imagine_with: ConcatImagineWith = setting("language", "visual: imaginations in the visual streams of "
                                                                 "both cross-modal encoders")


@dataclasses.dataclass(frozen=True)
class DuetReverieSampleSettings(Settings):
    """DUET-Imagine REVERIE on the sample world's REVERIE part, from a base REVERIE DUET it trains."""

    base_checkpoint: str | None = setting(None, "a REVERIE DUET to convert instead of training the base")
    base_iters: int = setting(200, "DAgger iterations of the base REVERIE DUET (no imaginations)")
    base_lr: float = setting(1e-3, "learning rate of the base training")
    base_workdir: str = setting("runs/duet_imagine_reverie_sample_base",
                                "where the base is trained and kept (duet_reverie_base.pt), reused by later runs")
    alignment_loss: AlignmentLoss = setting("cosine", "imagination alignment loss")
    detach_text: bool = setting(False, "detach the text in the alignment (the REVERIE script does not)")
    train_imaginations: ImaginationMode = setting("normal", "the training batches' imaginations")
    eval_imaginations: ImaginationMode = setting("normal", "the validation's test-time imaginations")
    eval_split: str = setting("val_unseen", "the validated split (val_seen also needs best_split=val_seen)")
    train_map_nodes: int = setting(48, "GraphMap node slots per episode (AgentConfig.n_max)")


@dataclasses.dataclass(frozen=True)
class HamtSampleSettings(Settings):
    """HAMT-Imagine on the bundled sample world, from the bundled base HAMT."""

    base_checkpoint: str | None = setting(None, "base HAMT in the original layout (None: the bundled one)")
    train_imaginations: ImaginationMode = setting("normal", "the training batches' imaginations")
    eval_imaginations: ImaginationMode = setting("normal", "the validation's test-time imaginations")


# ----------------------------------------------------------------------------------------------------
# The paper's configs on real data


@dataclasses.dataclass(frozen=True)
class R2RDataSettings(Settings):
    """The real-data R2R layout both paper R2R configs read (official file names; paths given by the user)."""

    data_dir: str | None = setting(None, "the data folder, laid out like the public data "
                                         "(connectivity/, R2R/, FGR2R/, R2R-Imagine/)")
    view_features: str | None = setting(None, "view-feature HDF5 (None: the official name under data_dir)")
    imagination_dir: str | None = setting(None, "folder of the imagination stores (None: the official one "
                                                "under data_dir)")
    noun_phrase_dir: str | None = setting(None, "folder of the noun-phrase files (None: the official one under "
                                                "data_dir)")
    imagination_pattern: str = setting(layout.IMAGINATION_PATTERN, "imagination store file name per {split}")
    noun_phrase_pattern: str = setting(layout.NOUN_PHRASE_PATTERN, "noun-phrase file name per {split}")
    init_checkpoint: str | None = setting(None, "the base checkpoint (original PyTorch layout), required")
    num_heads: int = setting(12, "attention heads of the base checkpoint")
    splits: tuple[str, ...] = setting(("train", "val_seen", "val_unseen"), "the splits loaded")


@dataclasses.dataclass(frozen=True)
class R2RImagineSettings(R2RDataSettings):
    """What DUET-Imagine and HAMT-Imagine on R2R share: loss weights, the validation and the ablations."""

    ml_weight: float = setting(0.2, "weight of the teacher-forcing IL loss")
    cosine_weight: float = setting(0.5, "weight of the imagination alignment loss (per rollout)")
    feat_dropout: float = setting(0.4, "dropout on the view features (training only)")
    eval_split: str = setting("val_unseen", "the validated split (must be best_split too)")
    train_imaginations: TrainImaginationMode = setting("normal", "the training batches' imaginations",
                                                       why=_TEST_TIME)
    eval_imaginations: ImaginationMode = setting("normal", "the validation's test-time imaginations "
                                                           "(null: masked, wrong: another instruction's, goal: the "
                                                           "last one only, none: no imagination tokens)")
    sub_instruction_text: bool = setting(False, "each imagination token replaced by the mean language output "
                                                "over its sub-instruction's tokens")
    bypass_imag_encoder: bool = setting(True, "False: the transformer imagination encoder")
    concat_imagine_with: ConcatImagineWith = setting("language", "visual: imaginations in the visual streams")
    eval_episodes: int | None = setting(None, "validate on the eval split's first N episodes only (file order; a "
                                              "quick try, not the split's score; None: the whole split)")

    model: ClassVar[str]   # the model family whose official view features are the default

    def validate(self) -> None:
        _check_eval_split(self.eval_split, self.splits)
        if self.eval_episodes is not None and self.eval_episodes < 1:
            raise ConfigError(f"settings.eval_episodes: {self.eval_episodes!r} is not a positive integer "
                              "(None: the whole split)")

    def with_data_defaults(self) -> "R2RImagineSettings":
        """The settings with the unset stores at the official names under data_dir (imaginejax/data/layout.py):
        view_features, noun_phrase_dir and, for the official imagination_pattern, imagination_dir."""
        d = self.data_dir
        if not d:
            return self
        defaults = {"view_features": layout.view_features(d, self.model),
                    "noun_phrase_dir": os.path.join(d, layout.NOUN_PHRASE_DIR)}
        if self.imagination_pattern == layout.IMAGINATION_PATTERN:
            defaults["imagination_dir"] = self._official_imagination_dir(d)
        return _filled(self, defaults)

    def _official_imagination_dir(self, data_dir: str) -> str:
        return os.path.join(data_dir, layout.FEATURES_DIR, layout.IMAGINATION_DIR)

    def check_train(self, train: TrainConfig) -> None:
        _check_best_split(self.eval_split, train)


@dataclasses.dataclass(frozen=True)
class DuetR2RSettings(R2RImagineSettings):
    """duet_imagine_r2r: DUET-Imagine finetuning on R2R."""

    model: ClassVar[str] = "duet"

    imagine_features_type: ImagineFeaturesType | None = setting(
        None, "the store: imagination_dir is then the features folder holding the official store folders "
              "(None: imagination_dir is the store folder itself)")
    unroll_steps: bool | None = setting(None, "the training rollouts' steps compiled unrolled (speed only): "
                                              "None = by backend, unrolled on an accelerator, rolled on a CPU "
                                              "(CompileConfig.unrolls_steps); True / False force it")
    teacher_plan: bool = setting(True, "teacher rollouts run only the steps / GraphMap widths teacher forcing "
                                       "reaches on train (speed only)")

    def validate(self) -> None:
        if self.sub_instruction_text and self.eval_imaginations == "wrong":
            # the text substitute reads the flags and the instruction, never the imagination features
            raise ConfigError("settings.eval_imaginations: 'wrong' with settings.sub_instruction_text=True would be "
                              "'normal' (the sub-instruction text reads no imagination features); "
                              "use normal|null|goal|none")
        super().validate()

    def _official_imagination_dir(self, data_dir: str) -> str:
        # with imagine_features_type: the features folder holding the official store folders
        if self.imagine_features_type:
            return os.path.join(data_dir, layout.FEATURES_DIR)
        return super()._official_imagination_dir(data_dir)

    def imagination_store_dir(self) -> str | None:
        """The folder of the imagination stores: imagination_dir, or its official store folder for
        imagine_features_type."""
        if self.imagine_features_type is None or self.imagination_dir is None:
            return self.imagination_dir
        return os.path.join(self.imagination_dir, IMAGINATION_FEATURE_DIRS[self.imagine_features_type])


@dataclasses.dataclass(frozen=True)
class HamtR2RSettings(R2RImagineSettings):
    """hamt_imagine_r2r: HAMT-Imagine finetuning on R2R."""

    model: ClassVar[str] = "hamt"

    critic_dropout: float = setting(0.5, "dropout of the A2C critic")
    sub_instruction_text: bool = setting(False, "refused when True: the paper / original code has no HAMT variant")

    def validate(self) -> None:
        if self.sub_instruction_text:
            raise ConfigError("settings.sub_instruction_text: HAMT-Imagine has no sub-instruction-text variant in "
                              "the paper / original code (allowed: False; the variant is DUET-Imagine's, "
                              "duet_imagine_r2r)")
        super().validate()


@dataclasses.dataclass(frozen=True)
class DuetReverieSettings(Settings):
    """duet_imagine_reverie: DUET-Imagine finetuning on REVERIE."""

    data_dir: str | None = setting(None, "the data folder, laid out like the public data "
                                         "(connectivity/, REVERIE/data_v1/, REVERIE/BBoxes.json)")
    view_features: str | None = setting(None, "view-feature HDF5 (None: the official name under data_dir)")
    object_features: str | None = setting(None, "object-feature HDF5 (None: the official name under data_dir)")
    imagination_dir: str | None = setting(None, "folder of the goal-imagination stores, required")
    imagination_pattern: str | None = setting(None, "goal-imagination store file name per {split}, required "
                                                    "(no public name)")
    bbox_file: str | None = setting(None, "REVERIE BBoxes.json (None: the one under data_dir)")
    init_checkpoint: str | None = setting(None, "the DUET REVERIE checkpoint (original layout, with og_head), "
                                                "required")
    num_heads: int = setting(12, "attention heads of the base checkpoint")
    splits: tuple[str, ...] = setting(("train", "val_seen", "val_unseen"), "the splits loaded")
    versions: Mapping[str, str] = setting({}, "REVERIE version per split, e.g. {'train': 'v2'} (default v1)")
    max_objects: int = setting(20, "objects per viewpoint in the train env (all in validation)")
    ml_weight: float = setting(0.2, "weight of the teacher-forcing IL loss")
    cosine_weight: float = setting(0.5, "weight of the goal-imagination alignment loss (per rollout)")
    feat_dropout: float = setting(0.4, "dropout on the view features (training only)")
    detach_text: bool = setting(False, "detach the text in the alignment (the REVERIE script does not)")
    eval_split: str = setting("val_unseen", "the validated split (must be best_split too)")
    unroll_steps: bool | None = setting(None, "the training rollouts' steps compiled unrolled (speed only): "
                                              "None = by backend, unrolled on an accelerator, rolled on a CPU "
                                              "(CompileConfig.unrolls_steps); True / False force it")
    train_imaginations: ReverieTrainMode = setting("normal", "the training batches' imaginations",
                                                   why={"goal": _REVERIE_GOAL, "*": _TEST_TIME})
    eval_imaginations: ReverieEvalMode = setting("normal", "the validation's test-time imaginations",
                                                 why={"goal": _REVERIE_GOAL})

    def validate(self) -> None:
        _check_eval_split(self.eval_split, self.splits)
        extra = set(self.versions) - set(self.splits)
        if extra:
            raise ConfigError(f"settings.versions: splits {sorted(extra)} are not in settings.splits "
                              f"({'|'.join(self.splits)})")

    def check_train(self, train: TrainConfig) -> None:
        _check_best_split(self.eval_split, train)

    def with_data_defaults(self) -> "DuetReverieSettings":
        """The settings with view_features / object_features at the official names under data_dir. The
        imagination stores have no public name: never defaulted."""
        d = self.data_dir
        if not d:
            return self
        return _filled(self, {"view_features": layout.view_features(d, "duet"),
                              "object_features": layout.object_features(d)})
