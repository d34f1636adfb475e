"""imaginejax.atomic: a file is under its name whole or not at all; a replaced folder is the old one or the
new one, never a mix, with nothing of the old one left; a lock inside a folder stays held across its swap."""
import errno
import json
import os
import pathlib
import subprocess
import sys
import textwrap

import pytest

from imaginejax import atomic
from imaginejax.locking import FolderLockedError, lock_path, output_lock


def _names(folder):
    return sorted(p.name for p in folder.iterdir())


def test_files_are_written_whole_with_the_umask_permissions(tmp_path):
    p = atomic.atomic_write_json(tmp_path / "a" / "b.json", {"x": [1, "é"]}, indent=1)
    assert p.read_bytes() == json.dumps({"x": [1, "é"]}, indent=1).encode()
    atomic.atomic_write_json(p, {"x": "é"}, ensure_ascii=False, newline=True)
    assert p.read_bytes() == '{"x": "é"}\n'.encode()
    umask = os.umask(0)
    os.umask(umask)
    assert p.stat().st_mode & 0o777 == 0o666 & ~umask
    atomic.atomic_copy(p, tmp_path / "c.json")
    assert (tmp_path / "c.json").read_bytes() == p.read_bytes()
    assert atomic.atomic_write_text(tmp_path / "t.txt", "a\nb").read_text() == "a\nb"
    assert _names(tmp_path) == ["a", "c.json", "t.txt"] and _names(tmp_path / "a") == ["b.json"]


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temp(tmp_path, monkeypatch):
    p = tmp_path / "out.json"
    p.write_text("old")
    with pytest.raises(KeyboardInterrupt):
        with atomic.atomic_path(p) as tmp:
            assert atomic.is_temp_of(tmp.name, "out.json") and tmp.parent == tmp_path
            tmp.write_text("half")
            raise KeyboardInterrupt
    real_open = open

    def full_disk(path, mode="r", *a, **k):   # the disk fills up during the write
        f = real_open(path, mode, *a, **k)
        if "w" in mode:
            f.write = lambda data: (_ for _ in ()).throw(OSError(errno.ENOSPC, "No space left on device"))
        return f
    monkeypatch.setattr("builtins.open", full_disk)
    with pytest.raises(OSError, match="No space left") as e:
        atomic.atomic_write_bytes(p, b"new")
    monkeypatch.undo()
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(p)   # the error names the file written
    assert p.read_text() == "old" and _names(tmp_path) == ["out.json"]


def test_temp_names():
    t = atomic.temp_sibling("/x/model.pt")
    assert t.parent.as_posix() == "/x" and atomic.is_temp_of(t.name, "model.pt")
    assert not atomic.is_temp_of(t.name, "model") and not atomic.is_temp_of("model.pt", "model.pt")
    assert atomic.is_temp_of(atomic.temp_sibling("/x/m", "old").name, "m", ("old",))


@pytest.mark.parametrize("exchange", [True, False], ids=["renameat2 exchange", "two renames"])
def test_a_replaced_folder_keeps_nothing_of_the_old_one(tmp_path, monkeypatch, exchange):
    if not exchange:
        monkeypatch.setattr(atomic, "exchange", lambda a, b: False)
    elif atomic._RENAMEAT2 is None:
        pytest.skip("no renameat2 on this system")
    m = tmp_path / "model"
    (m / "critic").mkdir(parents=True)
    (m / "critic" / "w").write_text("old critic")
    (m / "params").write_text("old")
    with atomic.replacing_folder(m) as new:
        assert new.parent == tmp_path and _names(new) == []
        (new / "params").write_text("new")
        assert (m / "params").read_text() == "old"   # the old folder stays as it was until the swap
    assert _names(m) == ["params"] and (m / "params").read_text() == "new"
    assert _names(tmp_path) == ["model"]
    # an error in the block: the old folder is untouched and the new one gone
    with pytest.raises(RuntimeError):
        with atomic.replacing_folder(m) as new:
            (new / "half").write_text("x")
            raise RuntimeError
    assert _names(tmp_path) == ["model"] and _names(m) == ["params"]
    # a folder that did not exist
    with atomic.replacing_folder(tmp_path / "fresh") as new:
        (new / "f").write_text("1")
    assert _names(tmp_path / "fresh") == ["f"]


def test_carried_entries_and_what_a_killed_swap_left(tmp_path):
    out = tmp_path / "pred"
    (out / "sub").mkdir(parents=True)
    (out / "sub" / "x").write_text("x")
    (out / "trajectories_val_seen.json").write_text("keep")
    (out / "trajectories_val_unseen.json").write_text("old")
    (out / "metrics_val_unseen.json").write_text("stale")
    with atomic.replacing_folder(out, carry=lambda name: not name.endswith("_val_unseen.json")) as new:
        assert _names(new) == ["sub", "trajectories_val_seen.json"]
        assert os.path.samefile(new / "trajectories_val_seen.json", out / "trajectories_val_seen.json")
        (new / "trajectories_val_unseen.json").write_text("new")
    assert _names(out) == ["sub", "trajectories_val_seen.json", "trajectories_val_unseen.json"]
    assert (out / "sub" / "x").read_text() == "x" and (out / "trajectories_val_unseen.json").read_text() == "new"
    # killed between the two renames of the fallback: the old folder aside, the new one complete
    old, half = atomic.temp_sibling(out, "old"), atomic.temp_sibling(out)
    os.replace(out, old)
    half.mkdir()
    atomic.recover_folder(out)
    assert _names(tmp_path) == ["pred"] and (out / "trajectories_val_unseen.json").read_text() == "new"
    # the same, and the folder made again since, only to hold its lock (a lock inside it): entries moved back
    want = _names(out)
    os.replace(out, atomic.temp_sibling(out, "old"))
    with output_lock(out, "predict --out"):
        atomic.recover_folder(out)
        assert _names(out) == sorted(want + [".imaginejax.lock"]) and _names(tmp_path) == ["pred"]
    with pytest.raises(NotADirectoryError, match="exists and is not a folder"):
        with atomic.replacing_folder(out / "sub" / "x"):
            pass


HOLD = textwrap.dedent("""
    import sys
    from imaginejax.locking import output_lock
    with output_lock(sys.argv[1], "test"):
        print("held", flush=True)
        sys.stdin.readline()
""")


def test_a_lock_inside_the_folder_is_held_across_the_swap(tmp_path):
    """The lock file carried into the new folder is the same file: a second writer is refused before,
    during and after the swap, and a folder swapped by another process is still locked by it."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "a").write_text("old")
    with output_lock(out, "predict --out"):
        with atomic.replacing_folder(out, carry=lambda name: name == lock_path(out).name) as new:
            (new / "a").write_text("new")
        assert (out / "a").read_text() == "new"
        probe = subprocess.run([sys.executable, "-c", HOLD, str(out)], input="", capture_output=True, text=True)
        assert probe.returncode == 1 and "FolderLockedError" in probe.stderr and "is being written by pid" in probe.stderr
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         text=True)
    try:
        assert p.stdout.readline().strip() == "held"
        with atomic.replacing_folder(out, carry=lambda name: True) as new:
            pass
        with pytest.raises(FolderLockedError):
            with output_lock(out, "predict --out"):
                pass
    finally:
        p.communicate("\n")


def test_a_folder_that_cannot_be_replaced_is_refused_up_front(tmp_path, monkeypatch):
    atomic.check_replaceable(tmp_path / "a" / "b" / "out")   # (missing folders: their existing ancestor counts)
    monkeypatch.setattr(os, "access", lambda path, mode: pathlib.Path(path) != tmp_path)
    with pytest.raises(PermissionError) as e:
        atomic.check_replaceable(tmp_path / "a" / "b" / "out")
    assert e.value.filename == str(tmp_path) and "replaced whole" in e.value.strerror
