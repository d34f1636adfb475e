"""The public data layout (that of ``../shared/data`` plus the official feature files) in one place.

Every command that reads a data folder (``predict``, ``data check``, ``data synthesize``, the real-data
train configs) takes its default file names from here, so a folder laid out like the released data
works without naming each file:

    DATA/connectivity/{scan}_connectivity.json
    DATA/R2R/R2R_{split}.json                    DATA/FGR2R/FGR2R_{split}.json
    DATA/R2R-Imagine/generated_flags_{split}.json
    DATA/FGR2R_nounphrase_segmentations/fgr2r_nounphrase_segmentation_data_{split}.json
    DATA/REVERIE/data_v1/REVERIE_{split}.json    DATA/REVERIE/BBoxes.json
    DATA/features/pth_vit_base_patch16_224_imagenet.hdf5                 DUET view features
    DATA/features/pth_vit_base_patch16_224_imagenet_r2r.e2e.ft.22k.hdf5  HAMT view features
    DATA/features/obj.avg.top3.min80_vit_base_patch16_224_imagenet.hdf5  REVERIE object features
    DATA/features/vit-off-the-shelf-imagination-features-v2/pth_vit_base_patch16_224_imagenet_imagine_{split}.hdf5
"""
from __future__ import annotations

import os

SPLITS = ("train", "val_seen", "val_unseen", "test")

CONNECTIVITY_DIR = "connectivity"
R2R_FILE = os.path.join("R2R", "R2R_{split}.json")
FGR2R_FILE = os.path.join("FGR2R", "FGR2R_{split}.json")
FLAGS_FILE = os.path.join("R2R-Imagine", "generated_flags_{split}.json")
NOUN_PHRASE_DIR = "FGR2R_nounphrase_segmentations"
NOUN_PHRASE_PATTERN = "fgr2r_nounphrase_segmentation_data_{split}.json"
REVERIE_FILE = os.path.join("REVERIE", "data_{version}", "REVERIE_{split}.json")
REVERIE_BBOXES = os.path.join("REVERIE", "BBoxes.json")

FEATURES_DIR = "features"
DUET_VIEW_FEATURES = "pth_vit_base_patch16_224_imagenet.hdf5"
HAMT_VIEW_FEATURES = "pth_vit_base_patch16_224_imagenet_r2r.e2e.ft.22k.hdf5"
REVERIE_OBJECT_FEATURES = "obj.avg.top3.min80_vit_base_patch16_224_imagenet.hdf5"
IMAGINATION_DIR = "vit-off-the-shelf-imagination-features-v2"
IMAGINATION_PATTERN = "pth_vit_base_patch16_224_imagenet_imagine_{split}.hdf5"


def _join(data_dir, *parts) -> str:
    return os.path.join(os.fspath(data_dir), *parts)


def view_features(data_dir, model: str = "duet") -> str:
    """The official view-feature store of ``model`` ('duet' | 'hamt')."""
    return _join(data_dir, FEATURES_DIR, HAMT_VIEW_FEATURES if model == "hamt" else DUET_VIEW_FEATURES)


def object_features(data_dir) -> str:
    return _join(data_dir, FEATURES_DIR, REVERIE_OBJECT_FEATURES)


def imaginations(data_dir, split: str) -> str:
    return _join(data_dir, FEATURES_DIR, IMAGINATION_DIR, IMAGINATION_PATTERN.format(split=split))


def noun_phrases(data_dir, split: str) -> str:
    return _join(data_dir, NOUN_PHRASE_DIR, NOUN_PHRASE_PATTERN.format(split=split))


def imagine_flags(data_dir, split: str) -> str:
    return _join(data_dir, FLAGS_FILE.format(split=split))


def r2r_annotations(data_dir, split: str) -> str:
    return _join(data_dir, R2R_FILE.format(split=split))


def fgr2r_annotations(data_dir, split: str) -> str:
    return _join(data_dir, FGR2R_FILE.format(split=split))


def reverie_annotations(data_dir, split: str, version: str = "v1") -> str:
    return _join(data_dir, REVERIE_FILE.format(split=split, version=version))


def connectivity(data_dir, scan: str | None = None) -> str:
    d = _join(data_dir, CONNECTIVITY_DIR)
    return d if scan is None else os.path.join(d, f"{scan}_connectivity.json")
