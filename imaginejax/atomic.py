"""Atomic writes: a file is under its final name whole or not at all, and a folder that a command
replaces (``--overwrite``) is the old folder or the new one, never a mix of the two.

    atomic_write_bytes(path, data)          atomic_write_text(path, text)
    atomic_write_json(path, obj, indent=1)  atomic_copy(src, dst)
    with atomic_path(path) as tmp:          # for writers that want a path of their own
        torch.save(obj, tmp)                # (h5py.File(tmp, "w"), fig.savefig(tmp, format="png"), ...)
    with replacing_folder(folder) as new:   # build the whole new folder beside the old one
        ...                                 # swapped in when the block ends without an error

A file is written to a temp file in its destination's folder (the same filesystem, so ``os.replace`` is
atomic), ``.NAME.<pid>.<random>.tmp`` (:func:`is_temp_of`); the temp file is fsynced before the rename,
so after a crash or a power cut the name holds the old content or the new, never a truncated file
(``fsync=False`` for scratch files nobody keeps). An error (or Ctrl-C) in the write removes the temp file
and leaves the old file as it was. A killed process can leave an orphan temp file, never a half-written
file under a final name; commands that resume delete the orphans of their own outputs.

A folder is replaced by building it under ``.NAME.<pid>.<random>.tmp`` beside it and swapping it in at
the end: one atomic exchange of the two names where the system has it (Linux ``renameat2``
RENAME_EXCHANGE), else the old folder renamed aside and the new one renamed in, then the old one deleted.
Whatever the old folder held and the new one does not (an old ``critic/``) is gone with it. The caller
holds the folder's lock (``imaginejax.locking.output_lock``) around the whole block; see
:func:`replacing_folder` for how a lock inside the folder stays held across the swap.
"""
from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import pathlib
import re
import secrets
import shutil
import sys
from typing import Callable, Iterator

_TEMP = re.compile(r"\.(?P<name>.+)\.\d+\.[0-9a-f]{8}\.(?P<kind>tmp|old)")


def temp_sibling(path, kind: str = "tmp") -> pathlib.Path:
    """A fresh name beside ``path``: ``.NAME.<pid>.<random>.tmp`` (``kind='old'``: a folder moved aside)."""
    path = pathlib.Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.{kind}")


def is_temp_of(name: str, target: str, kinds=("tmp",)) -> bool:
    """Whether the file name ``name`` is a temp sibling (:func:`temp_sibling`) of a file named ``target``."""
    m = _TEMP.fullmatch(name)
    return bool(m) and m["name"] == target and m["kind"] in kinds


def _fsync_path(path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path) -> None:
    """Make a rename in ``path`` durable (where directories can be opened and fsynced)."""
    try:
        _fsync_path(path)
    except OSError:
        pass


@contextlib.contextmanager
def atomic_path(path, *, fsync: bool = True) -> Iterator[pathlib.Path]:
    """A temp file beside ``path`` (created empty, with the umask's permissions) for a writer to fill; it
    becomes ``path`` when the block ends without an error (fsynced first), and is removed otherwise (an
    OSError naming no file, as a full disk's, is raised again naming ``path``). The folder of ``path`` is
    created if missing. Writers that pick a format from the file name need it spelled out
    (``fig.savefig(tmp, format="png")``): the temp name ends in ``.tmp``."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        tmp = temp_sibling(path)
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            break
        except FileExistsError:  # (a name taken by chance: draw another)
            continue
    try:
        yield tmp
        if fsync:
            _fsync_path(tmp)
        os.replace(tmp, path)
    except OSError as exc:
        if exc.filename is None:  # a failed write (a full disk) names no file: name the one being written
            raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from exc
        raise
    finally:
        if os.path.lexists(tmp):
            os.unlink(tmp)


def atomic_write_bytes(path, data: bytes, *, fsync: bool = True) -> pathlib.Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_path(path, fsync=False) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
    return pathlib.Path(path)


def atomic_write_text(path, text: str, *, encoding: str = "utf-8", fsync: bool = True) -> pathlib.Path:
    """Write ``text`` to ``path`` atomically (``encoding``, newlines as given)."""
    return atomic_write_bytes(path, text.encode(encoding), fsync=fsync)


def atomic_write_json(path, obj, *, newline: bool = False, fsync: bool = True, **dump_kwargs) -> pathlib.Path:
    """``json.dumps(obj, **dump_kwargs)`` (plus a final newline when ``newline``) written atomically as UTF-8."""
    text = json.dumps(obj, **dump_kwargs)
    return atomic_write_text(path, text + "\n" if newline else text, fsync=fsync)


def atomic_copy(src, dst, *, fsync: bool = True) -> pathlib.Path:
    """Copy the file ``src`` to ``dst`` atomically (contents only, as ``shutil.copyfile``)."""
    with atomic_path(dst, fsync=fsync) as tmp:
        shutil.copyfile(src, tmp)
    return pathlib.Path(dst)


# ----------------------------------------------------------------------------------------------------
# Folders

_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _renameat2():
    if not sys.platform.startswith("linux"):
        return None
    try:
        return getattr(ctypes.CDLL(None, use_errno=True), "renameat2")
    except (OSError, AttributeError):  # (a libc without it: glibc < 2.28, some musl builds)
        return None


_RENAMEAT2 = _renameat2()


def exchange(a, b) -> bool:
    """Swap the names ``a`` and ``b`` (both exist) in one atomic step; False where the system or the
    filesystem cannot (the caller falls back to two renames)."""
    if _RENAMEAT2 is None:
        return False
    rc = _RENAMEAT2(_AT_FDCWD, os.fsencode(os.fspath(a)), _AT_FDCWD, os.fsencode(os.fspath(b)), _RENAME_EXCHANGE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EPERM):
        return False
    raise OSError(err, os.strerror(err), os.fspath(b))


def _siblings(folder: pathlib.Path, kinds) -> list[pathlib.Path]:
    if not folder.parent.is_dir():
        return []
    return sorted(p for p in folder.parent.iterdir() if is_temp_of(p.name, folder.name, kinds))


def _only_locks(folder: pathlib.Path) -> bool:
    return all(_LOCK.fullmatch(p.name) for p in folder.iterdir())


_LOCK = re.compile(r"\.imaginejax(\.[\w-]+)?\.lock")


def recover_folder(folder) -> None:
    """Tidy what a killed :func:`replacing_folder` of ``folder`` left beside it (call it holding the
    folder's lock): when the process died between the two renames of the fallback swap (``folder``
    absent, or made again only to hold its lock, and the old one moved aside), the old folder is put
    back; then every leftover temp or old sibling is deleted."""
    folder = pathlib.Path(folder).absolute()
    old = [p for p in _siblings(folder, ("old",)) if p.is_dir() and not p.is_symlink()]
    if old and not os.path.lexists(folder):
        os.replace(max(old, key=lambda p: p.stat().st_mtime), folder)
    elif old and folder.is_dir() and _only_locks(folder):
        newest = max(old, key=lambda p: p.stat().st_mtime)
        for entry in newest.iterdir():
            if not _LOCK.fullmatch(entry.name):
                os.replace(entry, folder / entry.name)
    for p in _siblings(folder, ("tmp", "old")):
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)


def _carry(src: pathlib.Path, dst: pathlib.Path) -> None:
    """``src`` (a file, link or folder) into ``dst`` by hard links (the same files: nothing copied, a lock
    file stays the locked one), copying where the filesystem has no hard links."""
    if src.is_symlink():
        os.symlink(os.readlink(src), dst)
    elif src.is_dir():
        dst.mkdir()
        shutil.copystat(src, dst)
        for child in src.iterdir():
            _carry(child, dst / child.name)
    else:
        try:
            os.link(src, dst)
        except OSError:
            shutil.copy2(src, dst)


def check_replaceable(folder) -> None:
    """Raise PermissionError (naming the folder it concerns) when :func:`replacing_folder` could not make
    its temp folder beside ``folder``: for a command that replaces its folder only at the end of a long
    run, to fail at the start instead."""
    parent = pathlib.Path(folder).absolute().parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not os.access(parent, os.W_OK | os.X_OK):
        raise PermissionError(errno.EACCES, "Permission denied (the output folder is replaced whole, beside it: "
                              "this folder must be writable)", str(parent))


@contextlib.contextmanager
def replacing_folder(folder, *, carry: Callable[[str], bool] | None = None) -> Iterator[pathlib.Path]:
    """Build the new ``folder`` in a temp folder beside it (yielded) and swap it in when the block ends
    without an error; on an error the temp folder is deleted and ``folder`` is untouched.

    carry: a test on the names of the old folder's entries; those it accepts are put into the new folder
    before the block runs (hard links: nothing is copied and nothing changes in them), for a command
    that replaces some files of a folder and keeps the others (``predict --overwrite`` replaces one
    split's files). A lock file inside the folder (``output_lock(folder)``, inside) must be carried: the
    new folder then holds the same, still locked file, and a second writer is refused before, during
    and after the swap. A lock beside the folder (``output_lock(folder, inside=False)``) needs nothing.

    Leftovers of a killed earlier replacement are tidied first (:func:`recover_folder`). Raises
    NotADirectoryError when ``folder`` is a file. While the block runs, the old and the new folder both
    take disk space.
    """
    folder = pathlib.Path(folder).absolute()
    if os.path.lexists(folder) and not folder.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, "exists and is not a folder", str(folder))
    folder.parent.mkdir(parents=True, exist_ok=True)
    recover_folder(folder)
    tmp = temp_sibling(folder)
    tmp.mkdir()  # (mkdir, unlike mkdtemp, gives the umask's permissions the folder keeps)
    try:
        if carry is not None and folder.is_dir():
            for entry in sorted(folder.iterdir()):
                if carry(entry.name):
                    _carry(entry, tmp / entry.name)
        yield tmp
        _swap_in(tmp, folder)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _swap_in(new: pathlib.Path, folder: pathlib.Path) -> None:
    """``new`` becomes ``folder``; the old ``folder`` (if any) is deleted."""
    if not folder.exists():
        os.replace(new, folder)
    elif exchange(new, folder):
        shutil.rmtree(new, ignore_errors=True)   # (``new`` is now the old folder)
    else:
        old = temp_sibling(folder, "old")
        os.replace(folder, old)
        try:
            os.replace(new, folder)
        except BaseException:
            os.replace(old, folder)
            raise
        shutil.rmtree(old, ignore_errors=True)
    _fsync_dir(folder.parent)
