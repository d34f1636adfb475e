"""The images of an ``imaginejax imagine generate`` output folder, looked up by (instr_id, sub-instruction).

The folder holds ``images/<instr_id>/<k>.png`` and one ``manifest.shard<i>of<N>.jsonl`` per shard
(`imaginejax.imagine.generate`); only the manifests say which images are finished, so an image is found
through them (``generate.read_manifests``), and checked against its recorded sha256 when it is read, as
``imagine encode`` does. An imagined sub-instruction without a record (a shard not run yet) has no image;
a record whose file is missing or changed is a DataError.
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from imaginejax.errors import DataError
from imaginejax.imagine.generate import read_image, read_manifests


class ImageFolder:
    """Finished imaginations of one ``imagine generate`` output folder."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise DataError(f"--images {self.folder}: not a folder (an `imaginejax imagine generate --out` folder)")
        self.records = read_manifests(self.folder)
        if not self.records:
            raise DataError(f"--images {self.folder}: no manifest*.jsonl records (not an `imaginejax imagine generate` "
                            "output folder, or nothing generated yet)")

    def __contains__(self, key: tuple[str, int]) -> bool:
        return (str(key[0]), int(key[1])) in self.records

    def path(self, instr_id: str, k: int) -> Path | None:
        rec = self.records.get((str(instr_id), int(k)))
        return None if rec is None else self.folder / rec["image"]

    def read_bytes(self, instr_id: str, k: int) -> bytes | None:
        """The PNG bytes of sub-instruction ``k``'s image, checked against the manifest (None: no record)."""
        rec = self.records.get((str(instr_id), int(k)))
        return None if rec is None else read_image(self.folder, rec, instr_id, k)

    def load(self, instr_id: str, k: int) -> np.ndarray | None:
        """(H, W, 3 | 4) uint8 RGB(A) array of the image, or None when the folder has no record of it."""
        data = self.read_bytes(instr_id, k)
        return None if data is None else decode_png(data, source=str(self.path(instr_id, k)))


def decode_png(data: bytes, *, source: str) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError   # lazy: ~20 ms, kept out of `imaginejax --help` (fidelity)

    try:
        with Image.open(io.BytesIO(data)) as img:
            return np.asarray(img.convert("RGB"))
    except (UnidentifiedImageError, OSError) as exc:
        raise DataError(f"{source}: not a readable image ({exc})") from None


def images_for(folder: ImageFolder | None, instr_id: str, flags) -> dict[int, np.ndarray | None]:
    """{k: image or None (no record)} for every imagined ('True') sub-instruction k; {} without a folder."""
    if folder is None or not flags:
        return {}
    return {k: folder.load(instr_id, k) for k, f in enumerate(flags) if f}
