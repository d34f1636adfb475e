"""One writer per run or output folder: an exclusive lock held for the life of a command.

    with output_lock(workdir, "train --workdir"):
        ...   # a second process asking for the same folder fails at once, naming this one

The lock is ``FOLDER/.imaginejax.lock``, locked with ``fcntl.flock``: the kernel releases it when the
holder exits in any way (SIGKILL included), so a lock left behind by a dead process is free to take, and
is taken with a message naming the process it belonged to. The file holds the holder's pid, host,
command and start time (JSON) for the message a second writer gets. flock is advisory and per open file:
every imaginejax command that writes a folder takes it. On network filesystems without flock support
the lock is refused with an error rather than silently not held.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import fcntl
import json
import os
import pathlib
import socket
import sys

from imaginejax.errors import ConfigError

LOCK_NAME = ".imaginejax.lock"
_HELD: dict[str, int] = {}   # folders this process holds -> nesting depth (the lock is re-entrant)


class FolderLockedError(ConfigError):
    """Another process writes this folder."""


def _holder_text(info: dict) -> str:
    if not info:
        return "another process (no holder information)"
    return (f"pid {info.get('pid')} on {info.get('host')} since {info.get('started')} "
            f"({info.get('command', '?')})")


def lock_path(folder, *, inside: bool = True, part: str | None = None) -> pathlib.Path:
    """``FOLDER/.imaginejax.lock``; ``inside=False``: ``.FOLDER.imaginejax.lock`` beside it, for a folder
    or file that is replaced whole (an atomic ``--overwrite`` swaps the folder, and a lock inside would go
    with it). ``part``: the lock of one part of a folder that several writers share by design (a shard of
    `imagine generate`), ``FOLDER/.imaginejax.PART.lock``."""
    folder = pathlib.Path(folder).absolute()
    name = LOCK_NAME if part is None else f".imaginejax.{part}.lock"
    return folder / name if inside else folder.parent / f".{folder.name}{name}"


@contextlib.contextmanager
def output_lock(folder, what: str = "output folder", *, inside: bool = True, part: str | None = None,
                announce=print):
    """Hold the exclusive write lock of ``folder`` while the block runs (the folder is created when the
    lock lives inside it). Re-entrant within one process.

    Raises FolderLockedError naming the holder when another live process holds it. A lock file left by
    a process that ended without releasing it (its flock is gone with it) is taken over and said so
    through ``announce``.
    """
    folder = pathlib.Path(folder)
    path = lock_path(folder, inside=inside, part=part)
    key = str(path)
    if key in _HELD:
        _HELD[key] += 1
        try:
            yield {"pid": os.getpid()}
        finally:
            _HELD[key] -= 1
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise ConfigError(f"{folder}: cannot lock {path} ({exc.strerror}); one writer per folder "
                                  "needs a filesystem with flock") from None
            raise FolderLockedError(f"{folder}: {what} is being written by {_holder_text(_read(fd))}; "
                                    "wait for it to finish or use another folder") from None
        previous = _read(fd)
        if previous and previous.get("pid") != os.getpid():
            announce(f"{folder}: took over the lock left by {_holder_text(previous)}, which has ended")
        info = {"pid": os.getpid(), "host": socket.gethostname(),
                "started": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                "command": " ".join([os.path.basename(sys.argv[0] or "python")] + sys.argv[1:])[:300]}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        _HELD[key] = 1
        try:
            yield info
        finally:
            del _HELD[key]
            os.ftruncate(fd, 0)  # released cleanly: no holder to report next time
    finally:
        os.close(fd)  # closing the descriptor releases the flock


def _read(fd) -> dict:
    try:
        text = os.pread(fd, 4096, 0).decode("utf-8", "replace").strip()
        return json.loads(text) if text else {}
    except (OSError, ValueError):
        return {}
