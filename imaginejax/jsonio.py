"""JSON files: reading with an error naming the file, writing atomically (imaginejax.atomic)."""
from __future__ import annotations

import json
import os

from imaginejax.atomic import atomic_write_json
from imaginejax.errors import DataError


def read_json(path, what: str = "JSON file"):
    """json.load with a DataError naming the file when it is missing, malformed or not UTF-8."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DataError(f"{what} not found: {path}")
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: malformed JSON ({e})") from None
    except UnicodeDecodeError as e:
        raise DataError(f"{path}: not UTF-8 text ({e})") from None


def write_json_atomic(path, obj, **dump_kwargs) -> None:
    """Write JSON to ``path`` atomically (``imaginejax.atomic``: a temp file in the same folder, fsynced,
    then ``os.replace``), so a killed writer never leaves a half-written file under the final name."""
    atomic_write_json(path, obj, **dump_kwargs)
