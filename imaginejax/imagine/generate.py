"""Imagination generation with a diffusers text-to-image pipeline (SDXL by default): resumable, sharded.

Layout of an output directory:
  images/<instr_id>/<k>.png            one image per imagined sub-instruction k (k = FG-R2R index)
  manifest.shard<i>of<N>.jsonl         one JSON line per finished image, written by shard i of N

Guarantees:
* **Deterministic seeds**: item (instr_id, k) gets `item_seed(instr_id, k, base_seed)` (a hash, not a
  counter), and its own torch.Generator, so an image does not depend on the batch, the shard or the
  order it was made in (up to float rounding of batched kernels).
* **Atomic, resumable**: an image is written to a temporary file, fsync'ed and renamed; only then is
  its manifest line appended (and fsync'ed). A kill at any point leaves either no record (the image
  is made again on resume, overwriting any orphan atomically) or a complete record of a complete
  file. A torn last manifest line (kill during the append) is dropped on resume. Resuming with other
  settings (model, prompt, steps, guidance, size, seed, dtype) than the records is refused.
* **Sharding**: `--shard i/N` takes the items whose seed % N == i, so job-array members split the
  work without talking to each other and shards stay stable if the input list changes.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from imaginejax import jsonio
from imaginejax.atomic import atomic_write_bytes, is_temp_of
from imaginejax.errors import ConfigError, DataError
from imaginejax.imagine.prompts import PromptConfig, make_prompt
from imaginejax.imagine.segment import SubInstructions

MANIFEST_GLOB = "manifest*.jsonl"


@dataclass(frozen=True)
class ImaginationItem:
    instr_id: str
    index: int  # sub-instruction index in the instruction (FG-R2R order)
    text: str
    prompt: str
    negative: str
    seed: int

    @property
    def key(self) -> tuple[str, int]:
        return (self.instr_id, self.index)

    @property
    def image_relpath(self) -> str:
        return f"images/{self.instr_id}/{self.index:02d}.png"


@dataclass(frozen=True)
class GenerationConfig:
    steps: int = 30
    guidance: float = 5.0
    height: int = 1024
    width: int = 1024
    batch_size: int = 4
    base_seed: int = 0
    dtype: str = "auto"  # auto: float16 on CUDA, float32 on CPU; or float16 / bfloat16 / float32
    device: str = "auto"

    def __post_init__(self):
        if self.steps < 1 or self.batch_size < 1:
            raise ConfigError(f"steps ({self.steps}) and batch_size ({self.batch_size}) must be >= 1")
        if self.height % 8 or self.width % 8:
            raise ConfigError(f"height/width ({self.height}x{self.width}) must be multiples of 8 (VAE scale factor)")
        if self.dtype not in ("auto", "float16", "bfloat16", "float32"):
            raise ConfigError(f"dtype {self.dtype!r}: use auto, float16, bfloat16 or float32")


def item_seed(instr_id: str, index: int, base_seed: int = 0) -> int:
    """Per-item seed in [0, 2^63) from (base_seed, instr_id, index)."""
    digest = hashlib.sha256(f"{base_seed}:{instr_id}:{index}".encode()).digest()
    return int.from_bytes(digest[:8], "big") & ((1 << 63) - 1)


def build_items(segs: list[SubInstructions], flags: dict[str, list[str]] | None, *,
                prompt_config: PromptConfig = PromptConfig(), base_seed: int = 0,
                flags_source: str = "flags") -> list[ImaginationItem]:
    """One item per sub-instruction flagged "True" (all sub-instructions when `flags` is None)."""
    items = []
    for seg in segs:
        if not seg.sub_instructions:
            raise DataError(f"instruction {seg.instr_id} has no sub-instructions")
        if flags is None:
            f = ["True"] * len(seg.sub_instructions)
        else:
            if seg.instr_id not in flags:
                raise DataError(f"{flags_source}: no flags for instruction {seg.instr_id}")
            f = flags[seg.instr_id]
            if len(f) != len(seg.sub_instructions):
                raise DataError(f"{flags_source}: instruction {seg.instr_id} has {len(f)} flags but "
                                f"{len(seg.sub_instructions)} sub-instructions")
        for k, (flag, text) in enumerate(zip(f, seg.sub_instructions)):
            if flag not in ("True", "False"):
                raise DataError(f"{flags_source}: instruction {seg.instr_id} flag {k} is {flag!r}, not 'True'/'False'")
            if flag == "True":
                prompt, negative = make_prompt(text, prompt_config)
                items.append(ImaginationItem(seg.instr_id, k, text, prompt, negative, item_seed(seg.instr_id, k, base_seed)))
    return items


def parse_shard(spec: str) -> tuple[int, int]:
    """'i/N' -> (i, N) with 0 <= i < N."""
    try:
        i, n = (int(x) for x in spec.split("/"))
    except ValueError as exc:
        raise ConfigError(f"--shard {spec!r}: expected i/N, e.g. 0/4") from exc
    if n < 1 or not 0 <= i < n:
        raise ConfigError(f"--shard {spec!r}: need 0 <= i < N")
    return i, n


def shard_items(items: list[ImaginationItem], shard: tuple[int, int]) -> list[ImaginationItem]:
    i, n = shard
    return [it for it in items if it.seed % n == i]


# --------------------------------------------------------------------------------- files


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _remove_orphans(out_dir: Path, items) -> None:
    """Delete the temp files a killed writer left of these items' images (``imaginejax.atomic`` temp
    names, and the ``.NAME.tmp-PID`` names of earlier versions)."""
    by_folder: dict[Path, set[str]] = {}
    for it in items:
        image = out_dir / it.image_relpath
        by_folder.setdefault(image.parent, set()).add(image.name)
    for folder, names in by_folder.items():
        if not folder.is_dir():
            continue
        for p in folder.iterdir():
            if p.name.startswith(".") and any(is_temp_of(p.name, n) or p.name.startswith(f".{n}.tmp-")
                                              for n in names):
                p.unlink()


def model_fingerprint(model_dir: str | Path) -> tuple[str, str]:
    """(model id, sha256 fingerprint) of a diffusers model directory.

    The fingerprint hashes every file's relative path and size, and the full bytes of the small
    files (configs, tokenizer files, scheduler): it changes with any config or weight-file change
    without reading gigabytes of weights on every resume.
    """
    model_dir = Path(model_dir)
    h = hashlib.sha256()
    for p in sorted(q for q in model_dir.rglob("*") if q.is_file()):
        rel = p.relative_to(model_dir).as_posix()
        if rel.startswith("."):
            continue
        size = p.stat().st_size
        h.update(f"{rel}\0{size}\0".encode())
        if size <= 1 << 20:
            h.update(p.read_bytes())
    return model_dir.resolve().name, h.hexdigest()


class Manifest:
    """Append-only JSONL manifest of finished images for one shard; reads all shards' files."""

    def __init__(self, out_dir: str | Path, shard: tuple[int, int] = (0, 1)):
        self.out_dir = Path(out_dir)
        self.path = self.out_dir / f"manifest.shard{shard[0]}of{shard[1]}.jsonl"

    def repair(self):
        """Drop a torn last line (a kill during the append), atomically."""
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            keep = data[: data.rfind(b"\n") + 1]
            atomic_write_bytes(self.path, keep)

    def append(self, record: dict):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps(record, sort_keys=True) + "\n")
            f.flush()
            os.fsync(f.fileno())


def read_image(out_dir: str | Path, record: dict, instr_id: str, k: int) -> bytes:
    """The PNG bytes of one manifest record's image, checked against its recorded sha256 (DataError naming
    the file when it cannot be read or does not match)."""
    path = Path(out_dir) / record["image"]
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DataError(f"cannot read image {path} ({instr_id} sub-instruction {k}): {exc.strerror or exc}") from None
    if hashlib.sha256(data).hexdigest() != record["sha256"]:
        raise DataError(f"{path} ({instr_id} sub-instruction {k}) does not match its manifest sha256")
    return data


def read_manifests(out_dir: str | Path, *, ignore_torn_tail: bool = True) -> dict[tuple[str, int], dict]:
    """All records of all shard manifests in `out_dir`, keyed by (instr_id, index).

    Within one manifest a later line supersedes an earlier one for the same item (an image that was
    lost and made again); two shards' manifests that disagree about an item are an error.
    """
    out_dir = Path(out_dir)
    records: dict[tuple[str, int], dict] = {}
    origin: dict[tuple[str, int], Path] = {}
    for path in sorted(out_dir.glob(MANIFEST_GLOB)):
        lines = path.read_bytes().split(b"\n")
        torn = lines[-1] != b""
        mine: dict[tuple[str, int], dict] = {}
        for n, line in enumerate(lines[:-1] if not torn or ignore_torn_tail else lines):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                key = (rec["instr_id"], int(rec["index"]))
                rec["image"], rec["sha256"]
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
                raise DataError(f"{path}: line {n + 1} is not a manifest record: {exc}") from exc
            mine[key] = rec
        for key, rec in mine.items():
            if key in records and records[key]["sha256"] != rec["sha256"]:
                raise DataError(f"{path} and {origin[key]} record {key[0]} sub-instruction {key[1]} with different "
                                "images")
            records[key], origin[key] = rec, path
    return records


def load_pipeline(model_dir: str | Path, *, device: str = "auto", dtype: str = "auto", progress: bool = True):
    """Any diffusers text-to-image pipeline from a local directory (never downloads). progress=False also
    silences diffusers' / transformers' loading bars (process-wide switches)."""
    # lazy: diffusers is optional (the `imagine` extra), torch heavy (~4 s); `imaginejax --help` imports this module
    import torch
    from diffusers import DiffusionPipeline

    if not progress:
        # lazy, optional: the `imagine` extra (as above)
        import diffusers.utils.logging
        import transformers.utils.logging

        diffusers.utils.logging.disable_progress_bar()
        transformers.utils.logging.disable_progress_bar()

    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise ConfigError(f"model directory {model_dir} does not exist (a local diffusers folder with "
                          "model_index.json, e.g. stable-diffusion-xl-base-1.0)")
    if not (model_dir / "model_index.json").is_file():
        raise ConfigError(f"model directory {model_dir} has no model_index.json: not a diffusers pipeline folder")
    index = jsonio.read_json(model_dir / "model_index.json", "diffusers model index")
    if not isinstance(index, dict) or not isinstance(index.get("_class_name"), str):
        raise ConfigError(f"{model_dir / 'model_index.json'}: no '_class_name' (the pipeline class): not a diffusers "
                          "pipeline folder")
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if dtype == "auto":
        dtype = "float16" if device.startswith("cuda") else "float32"
    try:
        pipe = DiffusionPipeline.from_pretrained(model_dir, torch_dtype=getattr(torch, dtype), local_files_only=True)
    except (OSError, ValueError, EnvironmentError) as exc:
        raise ConfigError(f"cannot load a diffusers pipeline from {model_dir}: {exc}") from exc
    pipe = pipe.to(device)
    pipe.set_progress_bar_config(disable=True)
    return pipe


def _settings(item: ImaginationItem, config: GenerationConfig, model_id: str, model_hash: str, dtype: str) -> dict:
    return {"instr_id": item.instr_id, "index": item.index, "text": item.text, "prompt": item.prompt,
            "negative": item.negative, "seed": item.seed, "model_id": model_id, "model_sha256": model_hash,
            "steps": config.steps, "guidance": config.guidance, "height": config.height, "width": config.width,
            "dtype": dtype}


def _is_finished(out_dir: Path, rec: dict, verify_hash: bool) -> bool:
    path = out_dir / rec["image"]
    if not path.is_file() or path.stat().st_size != rec.get("bytes"):
        return False
    return not verify_hash or sha256_file(path) == rec["sha256"]


def generate_imaginations(items: list[ImaginationItem], out_dir: str | Path, *, model_dir: str | Path,
                          config: GenerationConfig = GenerationConfig(), shard: tuple[int, int] = (0, 1),
                          pipeline=None, progress: bool = True, verify_hash: bool = False,
                          after_image: Callable[[dict], None] | None = None) -> dict:
    """Make the images of this shard's items that are not finished yet; returns a summary."""
    # lazy: torch is heavy (~4 s) and tqdm ~40 ms, and `imaginejax --help` imports this module
    import torch
    from tqdm import tqdm

    out_dir = Path(out_dir)
    model_dir = Path(model_dir)
    if pipeline is None:
        pipeline = load_pipeline(model_dir, device=config.device, dtype=config.dtype, progress=progress)
    model_id, model_hash = model_fingerprint(model_dir)
    # the compute dtype changes the pixels, so it is part of the recorded settings
    dtype = str(getattr(pipeline, "dtype", "unknown")).replace("torch.", "")
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = Manifest(out_dir, shard)
    manifest.repair()
    records = read_manifests(out_dir)
    mine = shard_items(items, shard)
    # Orphan temporary files from a killed write of this shard's images are never counted; remove them
    # (only this shard's: another shard may be writing its own beside them)
    _remove_orphans(out_dir, mine)
    todo, done = [], 0
    for it in mine:
        rec = records.get(it.key)
        if rec is not None:
            want = _settings(it, config, model_id, model_hash, dtype)
            # The model is identified by its fingerprint; its id (folder name) may change with a move.
            diff = {k: (rec.get(k), v) for k, v in want.items() if k != "model_id" and rec.get(k) != v}
            if diff:
                raise ConfigError(f"{out_dir}: {it.instr_id} sub-instruction {it.index} was generated with other "
                                  f"settings {diff} (recorded, requested); use a new output directory")
            if _is_finished(out_dir, rec, verify_hash):
                done += 1
                continue
        todo.append(it)

    device = pipeline.device if hasattr(pipeline, "device") else "cpu"
    bar = tqdm(total=len(mine), initial=done, unit="img", desc=f"imagine shard {shard[0]}/{shard[1]}",
               disable=not progress, dynamic_ncols=True)
    made = 0
    t0 = time.perf_counter()
    try:
        for start in range(0, len(todo), config.batch_size):
            batch = todo[start:start + config.batch_size]
            generators = [torch.Generator(device=device).manual_seed(it.seed) for it in batch]
            result = pipeline(prompt=[it.prompt for it in batch], negative_prompt=[it.negative for it in batch],
                              num_inference_steps=config.steps, guidance_scale=config.guidance,
                              height=config.height, width=config.width, generator=generators, output_type="pil")
            for it, image in zip(batch, result.images):
                buf = io.BytesIO()
                image.save(buf, format="PNG")
                data = buf.getvalue()
                atomic_write_bytes(out_dir / it.image_relpath, data)
                rec = _settings(it, config, model_id, model_hash, dtype)
                rec.update(image=it.image_relpath, sha256=hashlib.sha256(data).hexdigest(), bytes=len(data))
                manifest.append(rec)
                made += 1
                bar.update(1)
                if after_image is not None:
                    after_image(rec)
    finally:
        bar.close()
    elapsed = time.perf_counter() - t0
    return {"shard": list(shard), "items": len(mine), "skipped": done, "generated": made,
            "seconds": elapsed, "images_per_s": made / elapsed if elapsed > 0 else float("nan"),
            "manifest": str(manifest.path)}

