"""One writer per run or output folder (imaginejax.locking): a second writer is refused at once naming the
holder, a lock left by a killed process is taken over and said so, and two `imaginejax train` runs on one
workdir: the second refuses, the first finishes with its checkpoints intact."""
import json
import os
import re
import subprocess
import sys
import textwrap
import time

import pytest

from imaginejax import cli
from imaginejax.locking import FolderLockedError, lock_path, output_lock

HOLD = textwrap.dedent("""
    import sys, time
    from imaginejax.locking import output_lock
    with output_lock(sys.argv[1], "test holder", part=sys.argv[2] or None):
        print("held", flush=True)
        time.sleep(120)
""")


def _holder(folder, part=""):
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(folder), part], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def test_second_writer_is_refused_naming_the_holder_and_a_dead_holder_is_taken_over(tmp_path):
    p = _holder(tmp_path)
    try:
        with pytest.raises(FolderLockedError) as e:
            with output_lock(tmp_path, "predict --out"):
                pass
        msg = str(e.value)
        assert msg.startswith(f"{tmp_path}: predict --out is being written by pid {p.pid} on ")
        assert "wait for it to finish or use another folder" in msg and "\n" not in msg
        # another part of the same folder (another shard) is not blocked
        with output_lock(tmp_path, "shard", part="shard1of2"):
            pass
    finally:
        p.kill()
        p.wait()
    said = []
    with output_lock(tmp_path, "predict --out", announce=said.append) as info:
        assert info["pid"] == os.getpid()
        assert json.loads(lock_path(tmp_path).read_text())["pid"] == os.getpid()
        with output_lock(tmp_path, "nested"):   # re-entrant in one process
            pass
    assert len(said) == 1 and re.fullmatch(
        rf"{re.escape(str(tmp_path))}: took over the lock left by pid {p.pid} on {re.escape(info['host'])} since "
        r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\+00:00 \(-c .+\), which has ended", said[0]), said
    # released cleanly: nothing to take over next time
    said.clear()
    with output_lock(tmp_path, "again", announce=said.append):
        pass
    assert said == [] and lock_path(tmp_path).read_text() == ""


def test_lock_beside_a_folder_that_is_replaced_whole(tmp_path):
    target = tmp_path / "model"
    with output_lock(target, "import --out", inside=False):
        assert lock_path(target, inside=False) == tmp_path / ".model.imaginejax.lock"
        assert not target.exists()


def test_two_train_runs_on_one_workdir(tmp_path, capsys):
    work = tmp_path / "run"
    env = dict(os.environ, IMAGINEJAX_ALLOCATOR="system")
    first = subprocess.Popen([sys.executable, "-m", "imaginejax.cli", "train", "--config", "toy", "--workdir",
                              str(work), "--devices", "1", "--override", "iters=20", "eval_every=10",
                              "checkpoint_every=10", "log_every=10", "progress=False"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    deadline = time.time() + 120
    while not (lock_path(work).exists() and lock_path(work).read_text()) and time.time() < deadline:
        time.sleep(0.2)
    assert lock_path(work).read_text(), "the first run never took the lock"
    capsys.readouterr()
    t0 = time.time()
    assert cli.main(["train", "--config", "toy", "--workdir", str(work), "--override", "seed=1"]) == 2
    assert time.time() - t0 < 30   # refused at once, before any data or compile
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {work.absolute()}: train --workdir is being written by pid {first.pid} on ")
    out, errs = first.communicate(timeout=600)
    assert first.returncode == 0, errs[-2000:]
    summary = json.loads(out[out.index("{"):])
    assert summary["iteration"] == 20
    assert sorted(int(p.name) for p in (work / "checkpoints").iterdir() if p.name.isdigit())[-1] == 20
    records = [json.loads(line) for line in (work / "metrics.jsonl").read_text().splitlines()]
    assert {r["iteration"] for r in records if r.get("split") == "train"} == {10, 20}


def test_a_second_generate_on_the_same_shard_is_refused(tmp_path, capsys):
    """`imagine generate` holds the lock of its shard of --out before it loads any model."""
    from pathlib import Path

    data = Path(__file__).parent / "data" / "imagine"
    out = tmp_path / "imag"
    p = _holder(out, "shard0of2")
    try:
        capsys.readouterr()
        assert cli.main(["imagine", "generate", "--fgr2r", str(data / "fgr2r_val_seen_first100.json"),
                         "--flags", str(data / "generated_flags_val_seen_first100.json"), "--model-dir",
                         str(tmp_path / "no_model"), "--out", str(out), "--shard", "0/2"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"error: {out}: imagine generate --out is being written by pid {p.pid} on ")
        assert sorted(x.name for x in out.iterdir()) == [".imaginejax.shard0of2.lock"]   # nothing written
    finally:
        p.kill()
        p.wait()
