"""The bundled sample world: loader (paths of its files and the real loaders over them).

A few real Matterport3D scans with real R2R / FG-R2R / R2R-Imagine / REVERIE data and synthetic view /
imagination / object features, laid out like the public data folder; ``imaginejax/data/assets/sample_world``
is the bundled one. :func:`load_sample_world` returns a :class:`SampleWorld` with the paths and loaders that
go through the real code path (``imaginejax.data.r2r`` / ``imaginejax.data.features`` /
``imaginejax.env.graphs``); :func:`check_hashes` checks its bytes against its manifest.

How it is built, and what exactly is real and what synthetic: the builder,
``imaginejax/builders/sample_world.py`` (``python -m imaginejax.builders.sample_world``), whose options
(:class:`BuildConfig`) the manifest records.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import h5py
import numpy as np

from imaginejax.data.features import ImaginationStore, ViewFeatureStore
from imaginejax.data.r2r import check_episodes_on_graphs, load_r2r_split, required_viewpoints
from imaginejax.data.reverie import ObjectFeatureStore, load_obj2vps, load_reverie, with_goal_imagination
from imaginejax.env.environment import build_world
from imaginejax.env.graphs import load_graphs
from imaginejax.errors import ConfigError, DataError
from imaginejax.jsonio import read_json

DEFAULT_OUT = Path(__file__).resolve().parent / "assets" / "sample_world"
SPLITS = ("train", "val_seen", "val_unseen")

# Seen scans: scans of R2R val_seen (all of them are R2R train scans) with many val_seen paths per
# viewpoint, so that the artefact stays small. FG-R2R train is not available, so the sample's "train"
# and "val_seen" episodes are both FG-R2R val_seen records of these scans (disjoint paths).
SEEN_SCANS = ("e9zR4mvMWw7", "jh4fc5c5qoQ", "Pm6F8kyY3z2", "r47D5H71a5s", "i5noydFURQK", "1pXnuDYAj8r",
              "aayBHfsNo7d", "759xd9YjKW5")
# Unseen scans: R2R val_unseen scans, small graphs.
UNSEEN_SCANS = ("zsNo4HB9uLZ", "x8F5xyUWy9e")


@dataclass(frozen=True)
class BuildConfig:
    """Every option of the build; written to ``manifest.json`` so a rebuild can reuse it."""

    seen_scans: tuple[str, ...] = SEEN_SCANS
    unseen_scans: tuple[str, ...] = UNSEEN_SCANS
    unseen_paths_per_scan: int = 20  # val_unseen paths kept per unseen scan (seeded choice)
    heldout_min_paths: int = 6  # a seen scan with at least this many paths gives one path to val_seen
    dim: int = 64
    seed: int = 0
    view_noise: float = 0.02  # per-dimension std of the view-feature noise
    imagination_scale: float = 1.0  # norm of the noise-free imagination feature
    imagination_noise: float = 0.1  # per-dimension std of the imagination noise
    lexicon_word_weight: float = 0.5  # weight of a word's own vector next to its lexicon objects (sum 1)
    area_power: float = 0.5  # view weight = (box area / image area) ** area_power
    # REVERIE part (items = REVERIE records "{path_id}_{objId}", each with 1-3 instructions; seeded choices)
    reverie_train_items: int = 150  # REVERIE v2 train items on the seen scans
    reverie_val_seen_items: int = 20  # REVERIE v1 val_seen items on the seen scans
    reverie_unseen_items_per_scan: int = 20  # REVERIE v1 val_unseen items per unseen scan
    object_noise: float = 0.05  # per-dimension std of the object-feature noise

    def __post_init__(self):
        if self.dim <= 0:
            raise ConfigError(f"dim must be positive, got {self.dim}")
        if self.unseen_paths_per_scan <= 0:
            raise ConfigError(f"unseen_paths_per_scan must be positive, got {self.unseen_paths_per_scan}")
        if self.heldout_min_paths < 2:
            raise ConfigError(f"heldout_min_paths must be >= 2 (a scan keeps a train path), got {self.heldout_min_paths}")
        for name in ("reverie_train_items", "reverie_val_seen_items", "reverie_unseen_items_per_scan"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("view_noise", "imagination_noise", "imagination_scale", "lexicon_word_weight", "area_power",
                     "object_noise"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.seen_scans or not self.unseen_scans:
            raise ConfigError("at least one seen and one unseen scan are needed")
        overlap = set(self.seen_scans) & set(self.unseen_scans)
        if overlap:
            raise ConfigError(f"scans both seen and unseen: {sorted(overlap)}")

    @classmethod
    def from_json(cls, d: Mapping) -> "BuildConfig":
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise DataError(f"manifest config has unknown keys {sorted(unknown)}")
        kw = dict(d)
        for k in ("seen_scans", "unseen_scans"):
            if k in kw:
                kw[k] = tuple(kw[k])
        return cls(**kw)


# ------------------------------------------------------------------------------------------------
# REVERIE (real episodes on the sample's scans; synthetic object and goal-imagination features)
# ------------------------------------------------------------------------------------------------
# v1 train (the version DUET and VLN-Imagine report on) is not public here, so the sample's REVERIE
# train items come from v2 train (the only train split available; same scans, same record fields
# except distance / ix / instructions_l) and the validation items from v1, laid out as shared/data.
REVERIE_VERSIONS = {"train": "v2", "val_seen": "v1", "val_unseen": "v1"}


def reverie_file(root: Path, split: str) -> Path:
    return Path(root) / "REVERIE" / f"data_{REVERIE_VERSIONS[split]}" / f"REVERIE_{split}.json"


# ------------------------------------------------------------------------------------------------
# Loader
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SampleWorld:
    """Paths of the bundled sample world and loaders that go through the real code path.

    ``root`` is laid out like ``shared/data`` (``R2R/``, ``FGR2R/``, ``R2R-Imagine/``, ``connectivity/``),
    so ``imaginejax.data.r2r.load_r2r_split(world.root, split, imagine_flags=True)`` works on it.
    Its REVERIE part (``reverie_episodes``, ``object_store``, ``reverie_imagination_store``,
    ``validate_reverie``) is laid out like ``shared/data/REVERIE`` (v2 train, v1 val).
    """

    root: Path
    config: BuildConfig
    manifest: dict = field(repr=False, compare=False)

    splits = SPLITS

    @property
    def connectivity_dir(self) -> Path:
        return self.root / "connectivity"

    @property
    def view_features_path(self) -> Path:
        return self.root / "features" / "view_features.hdf5"

    @property
    def feat_dim(self) -> int:
        return self.config.dim

    @property
    def scans(self) -> tuple[str, ...]:
        return tuple(self.config.seen_scans) + tuple(self.config.unseen_scans)

    def imagination_path(self, split: str) -> Path:
        return self.root / "features" / f"imaginations_{self._split(split)}.hdf5"

    def r2r_path(self, split: str) -> Path:
        return self.root / "R2R" / f"R2R_{self._split(split)}.json"

    def fgr2r_path(self, split: str) -> Path:
        return self.root / "FGR2R" / f"FGR2R_{self._split(split)}.json"

    def flags_path(self, split: str) -> Path:
        return self.root / "R2R-Imagine" / f"generated_flags_{self._split(split)}.json"

    def noun_phrases_path(self, split: str) -> Path:
        return self.root / "noun_phrases" / f"noun_phrases_{self._split(split)}.json"

    # ---- REVERIE ------------------------------------------------------------------------------
    @property
    def bbox_path(self) -> Path:
        return self.root / "REVERIE" / "BBoxes_sample.json"

    @property
    def object_features_path(self) -> Path:
        return self.root / "features" / "object_features.hdf5"

    def reverie_path(self, split: str) -> Path:
        return reverie_file(self.root, self._split(split))

    def reverie_version(self, split: str) -> str:
        return REVERIE_VERSIONS[self._split(split)]

    def reverie_imagination_path(self, split: str) -> Path:
        return self.root / "features" / f"reverie_imaginations_{self._split(split)}.hdf5"

    def reverie_noun_phrases_path(self, split: str) -> Path:
        return self.root / "noun_phrases" / f"reverie_noun_phrases_{self._split(split)}.json"

    def obj2vps(self) -> dict[str, tuple[str, ...]]:
        return load_obj2vps(self.bbox_path)

    def reverie_episodes(self, split: str, *, tokenize: bool = False, max_instr_len: int | None = None,
                         obj2vps=None):
        """REVERIE episodes (goal viewpoints from the BBoxes excerpt) with their one goal imagination flag."""
        eps = load_reverie(self.reverie_path(split), self.obj2vps() if obj2vps is None else obj2vps,
                           tokenize=tokenize, max_instr_len=max_instr_len)
        return with_goal_imagination(eps)

    def object_store(self):
        return ObjectFeatureStore(self.object_features_path, self.feat_dim)

    def reverie_imagination_store(self, split: str):
        return ImaginationStore(self.reverie_imagination_path(split), self.feat_dim)

    def validate_reverie(self) -> dict:
        """Check the REVERIE part through the real loaders; returns counts. DataError on any inconsistency:
        goal viewpoints on the graph, the target object's features at every goal viewpoint, exactly one
        imagination row per instruction (and no other key), one noun-phrase row per instruction."""
        graphs = self.graphs()
        obj2vps = self.obj2vps()
        counts = {}
        with self.view_store() as views, self.object_store() as objects:
            for sp in SPLITS:
                eps = self.reverie_episodes(sp, obj2vps=obj2vps)
                check_episodes_on_graphs(eps, graphs)
                views.check(required_viewpoints(eps, graphs))
                objects.check_targets(eps)
                with self.reverie_imagination_store(sp) as store:
                    store.check(eps)
                path = self.reverie_imagination_path(sp)
                with h5py.File(path, "r") as f:
                    extra = sorted(set(f.keys()) - {e.instr_id for e in eps})
                    bad = [k for k in f.keys() if f[k].shape[0] != 1]
                if extra:
                    raise DataError(f"{path}: {len(extra)} key(s) that are no instruction of the split, first {extra[0]!r}")
                if bad:
                    raise DataError(f"{path}: {bad[0]!r} has {len(bad)} != 1 goal imagination rows")
                np_path = self.reverie_noun_phrases_path(sp)
                rows = {r["instruction_id"]: r for r in read_json(np_path, "REVERIE noun-phrase file")}
                for e in eps:
                    if e.instr_id not in rows or len(rows[e.instr_id]["noun_phrase_indices"]) != 1:
                        raise DataError(f"{np_path}: {e.instr_id} needs one noun-phrase list (the whole instruction)")
                counts[sp] = {"items": len({e.instr_id.rsplit("_", 1)[0] for e in eps}), "instructions": len(eps),
                              "paths": len({e.path_id for e in eps}), "scans": sorted({e.scan for e in eps}),
                              "version": REVERIE_VERSIONS[sp],
                              "goal_viewpoints_max": max(len(e.goal_viewpoints) for e in eps),
                              "goal_viewpoints_mean": round(float(np.mean([len(e.goal_viewpoints) for e in eps])), 3)}
        return counts

    def _split(self, split: str) -> str:
        if split not in SPLITS:
            raise ConfigError(f"unknown sample-world split {split!r}; choose one of {', '.join(SPLITS)}")
        return split

    def episodes(self, split: str, *, tokenize: bool = False, max_instr_len: int | None = None):
        """FG-R2R episodes with the paper's flags (``imaginejax.data.r2r.load_r2r_split``)."""
        return load_r2r_split(self.root, self._split(split), imagine_flags=True, tokenize=tokenize,
                              max_instr_len=max_instr_len)

    def graphs(self):
        return load_graphs(self.connectivity_dir)

    def view_store(self):
        return ViewFeatureStore(self.view_features_path, self.feat_dim)

    def imagination_store(self, split: str):
        return ImaginationStore(self.imagination_path(split), self.feat_dim)

    def environment(self, *, as_jax: bool = True):
        """``(env World, view-feature table (K, 36, D) float32)``: ``imaginejax.env.environment.build_world``
        over every sample scan, and ``ViewFeatureStore.table`` in the world's ``feature_keys`` row order."""
        env = build_world(self.graphs(), as_jax=as_jax)
        with self.view_store() as views:
            table = views.table(env.feature_keys)
        return env, table

    def noun_phrases(self, split: str) -> dict[str, list[list[list[int]]]]:
        """``instr_id`` -> per sub-instruction, inclusive BERT-token spans ([CLS] = 0) of its noun phrases."""
        path = self.noun_phrases_path(split)
        rows = read_json(path, "noun-phrase file")
        return {r["instruction_id"]: r["noun_phrase_indices"] for r in rows}

    def validate(self) -> dict:
        """Check every split through the real loaders; returns counts. DataError on any inconsistency."""
        graphs = self.graphs()
        counts = {}
        with self.view_store() as views:
            for sp in SPLITS:
                eps = self.episodes(sp)
                check_episodes_on_graphs(eps, graphs)
                views.check(required_viewpoints(eps, graphs))
                with self.imagination_store(sp) as store:
                    store.check(eps)
                nps = self.noun_phrases(sp)
                for e in eps:
                    if e.instr_id not in nps:
                        raise DataError(f"{self.noun_phrases_path(sp)}: no noun phrases for {e.instr_id}")
                    if len(nps[e.instr_id]) != len(e.sub_instructions):
                        raise DataError(f"{self.noun_phrases_path(sp)}: {e.instr_id} has {len(nps[e.instr_id])} "
                                        f"noun-phrase lists for {len(e.sub_instructions)} sub-instructions")
                counts[sp] = {"instructions": len(eps), "paths": len({e.path_id for e in eps}),
                              "scans": sorted({e.scan for e in eps}),
                              "sub_instructions": sum(len(e.sub_instructions) for e in eps),
                              "true_flags": sum(e.num_imaginations for e in eps)}
        return counts


def load_sample_world(root=None) -> SampleWorld:
    """The bundled sample world (or the one built at ``root``)."""
    root = Path(root) if root is not None else DEFAULT_OUT
    manifest_path = root / "manifest.json"
    if not manifest_path.is_file():
        raise DataError(f"no sample world at {root} (manifest.json missing); build it with "
                        "python -m imaginejax.builders.sample_world --data-dir ../shared/data")
    manifest = read_json(manifest_path, "sample-world manifest")
    if not isinstance(manifest, dict) or "config" not in manifest:
        raise DataError(f"{manifest_path}: no 'config' entry")
    return SampleWorld(root=root, config=BuildConfig.from_json(manifest["config"]), manifest=manifest)


# ------------------------------------------------------------------------------------------------
# Integrity: the bytes of every file against the manifest
# ------------------------------------------------------------------------------------------------
HASH_EXCLUDED = ("manifest.json", "README.md")  # written from the manifest, after the hashes


def file_hashes(root: Path) -> dict[str, str]:
    """SHA-256 of every artefact file (relative POSIX path) except the manifest and README."""
    root = Path(root)
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.relative_to(root).as_posix() not in HASH_EXCLUDED}


def check_hashes(world: "SampleWorld") -> None:
    """DataError naming every file whose bytes differ from the manifest's ``files_sha256`` (or that is
    missing or not listed)."""
    want = world.manifest.get("files_sha256")
    if want is None:
        raise DataError(f"{world.root / 'manifest.json'}: no files_sha256 (rebuild the sample world)")
    have = file_hashes(world.root)
    bad = sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k))
    if bad:
        raise DataError(f"{world.root}: files differ from manifest.json files_sha256: {', '.join(bad)}")


def artefact_sizes(root: Path) -> dict:
    files = sorted(p for p in Path(root).rglob("*") if p.is_file())
    return {"files": len(files), "bytes": sum(p.stat().st_size for p in files)}
