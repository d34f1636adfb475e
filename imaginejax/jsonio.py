"""JSON files: reading with an error naming the file, writing atomically (temp file + os.replace)."""
from __future__ import annotations

import json
import os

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
    """Write JSON to ``path`` through a temp file in the same folder and ``os.replace``, so a killed
    writer never leaves a half-written file under the final name."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".{os.path.basename(path)}.tmp{os.getpid()}")
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(obj, f, **dump_kwargs)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
