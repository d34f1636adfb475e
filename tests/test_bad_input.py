"""Bad input, one table: each fault a careless or hostile user meets, through the command that meets it.

Every row runs its command in-process (``imaginejax.cli.main``, or the converter's own ``main``) and
asserts the exact error output (one ``error:`` line; a data check or a converter refusal is one summary
line and one line per fault, all of them listed), the exit status, that no traceback is shown, and that
nothing was written or lost: every file of the row's folder is still there after the command, byte for
byte, and nothing new but the lock of an output folder the command was about to use. A row whose command
succeeds (``--overwrite``) asserts what the folder holds after it instead.

Probes that need a real training run are asserted where that run already happens (not run twice):

* SIGTERM mid-run: checkpoint written, one ``stopped:`` line, exit 75, resume bit-identical:
  test_train_resume.py::test_sigterm_writes_a_checkpoint_and_the_resume_is_bit_identical
* resume with a changed setting (every key listed, old and new value; --force-resume-with-changes
  recorded): test_train_resume.py::test_resume_refuses_any_changed_setting_unless_forced
* kill / SIGKILL and resume: test_train_resume.py::test_kill_at_random_iteration_and_resume_is_bit_identical,
  ::test_sigkill_subprocess_then_resume_is_bit_identical
* two ``train`` runs on one workdir (the second refused at once, the first finishes intact):
  test_locking.py::test_two_train_runs_on_one_workdir
* the disk filling up during a run (refused before the checkpoint that would not fit):
  test_train_resume.py::test_a_checkpoint_that_cannot_fit_is_refused_before_writing
* ``predict --overwrite`` (the split's files replaced together, the rest kept, a failed run changes
  nothing): test_predict.py::test_overwrite_replaces_the_splits_files_together_and_keeps_the_rest;
  ``data synthesize --overwrite``: test_data_synthetic.py::test_refuses_and_resumes

Each kind of data fault (one problem line each) is in test_data_check.py, each converter fault in
test_duet_convert.py / test_hamt_convert.py; here each reaches a command that would otherwise compile.
"""
import dataclasses
import errno
import json
import pathlib
import re
import shutil
import subprocess
import sys
import textwrap
from typing import Callable

import h5py
import numpy as np
import pytest
import torch

from imaginejax.checkpoints_convert.__main__ import main as convert_main
from imaginejax import atomic, cli
from imaginejax.data import sample_world
from imaginejax.data.sample_world import load_sample_world

WORLD = load_sample_world().root
SPLIT = "val_unseen"
# val_unseen's ground-truth paths as DUET-format predictions (a valid file)
GT_PREDICTIONS = [{"instr_id": e.instr_id, "trajectory": [[vp] for vp in e.path]}
                  for e in load_sample_world().episodes(SPLIT)]
DATA = pathlib.Path(__file__).parent / "data"
FGR2R = DATA / "imagine" / "fgr2r_val_seen_first100.json"
FLAGS = DATA / "imagine" / "generated_flags_val_seen_first100.json"
DUET_TINY = DATA / "reference" / "duet_tiny"   # a DUET-Imagine checkpoint (original layout) + config.json
OBJ_KEY = "1pXnuDYAj8r_0d3a3b42009441e2a02200423049d804"   # a viewpoint of the sample's REVERIE object store

HOLD = textwrap.dedent("""
    import sys
    from imaginejax.locking import output_lock
    with output_lock(sys.argv[1], "test holder", part=sys.argv[2] or None, inside=sys.argv[3] == "inside"):
        print("held", flush=True)
        sys.stdin.readline()
""")


class Ctx:
    """A row's folder (``tmp``) and the other processes it starts (``hold``: a second writer)."""

    def __init__(self, tmp: pathlib.Path):
        self.tmp, self.procs = tmp, []

    def file(self, name, text):
        p = self.tmp / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
        return p

    def hold(self, folder, part="", inside=True):
        p = subprocess.Popen([sys.executable, "-c", HOLD, str(folder), part, "inside" if inside else "beside"],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.procs.append(p)
        assert p.stdout.readline().strip() == "held"
        return p.pid

    def close(self):
        for p in self.procs:
            try:
                p.communicate("\n", timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@dataclasses.dataclass(frozen=True)
class Case:
    name: str
    argv: Callable[[Ctx], list]     # makes the row's files under ctx.tmp; returns the command line
    lines: tuple                    # stderr, line by line: literal text, {tmp} / {world} / {pid} filled in,
    #                                 {*} any text (a host name, a time)
    status: int = 2
    main: Callable = cli.main
    patch: Callable | None = None   # (monkeypatch, ctx) -> None: what the command meets beyond its arguments
    after: Callable | None = None   # (tmp) -> None, for a row that succeeds: what its folder holds


def _pattern(line, ctx, pid):
    parts = re.split(r"(\{tmp\}|\{world\}|\{pid\}|\{\*\})", line)
    fill = {"{tmp}": re.escape(str(ctx.tmp)), "{world}": re.escape(str(WORLD)), "{pid}": str(pid), "{*}": ".*"}
    return "".join(fill.get(p, re.escape(p)) for p in parts)


# ---- the rows' inputs


def _stores(np_file=None):
    return ["--view-features", str(WORLD / "features" / "view_features.hdf5"),
            "--imaginations", str(WORLD / "features" / f"imaginations_{SPLIT}.hdf5"),
            "--noun-phrases", str(np_file or WORLD / "noun_phrases" / f"noun_phrases_{SPLIT}.json")]


def _predict(ctx, *stores, checkpoint=None, out=None):
    return ["predict", "--checkpoint", str(checkpoint or DUET_TINY / "state_dict.pt"), "--split", SPLIT,
            "--data-dir", str(WORLD), *(stores or _stores()), "--out", str(out or ctx.tmp / "out"), "--no-progress"]


def _noun_phrases(ctx, iid, edit):
    """The sample world's val_unseen noun phrases with one record's ``noun_phrase_indices`` edited."""
    rows = json.loads((WORLD / "noun_phrases" / f"noun_phrases_{SPLIT}.json").read_text())
    edit(next(r for r in rows if r["instruction_id"] == iid)["noun_phrase_indices"])
    return _predict(ctx, *_stores(np_file=ctx.file("np.json", json.dumps(rows))))


def _nan_imaginations(ctx):
    """A copy of the sample world's imagination stores, one value of 2371_1 in val_unseen's NaN."""
    d = ctx.tmp / "imag"
    d.mkdir()
    for sp in ("train", SPLIT):
        shutil.copy(WORLD / "features" / f"imaginations_{sp}.hdf5", d / f"imaginations_{sp}.hdf5")
    with h5py.File(d / f"imaginations_{SPLIT}.hdf5", "r+") as f:
        x = f["2371_1"][()]
        x[1, 3] = np.nan
        f["2371_1"][...] = x
    return d


def _bad_weights(ctx):
    """duet_tiny with one int64 tensor and NaN / Inf values in another (config.json beside it)."""
    obj = torch.load(DUET_TINY / "state_dict.pt", weights_only=True)
    sd = dict(obj["vln_bert"]["state_dict"])
    sd["vln_bert.global_encoder.gmap_step_embeddings.weight"] = \
        sd["vln_bert.global_encoder.gmap_step_embeddings.weight"].to(torch.int64)
    w = sd["vln_bert.local_sap_head.net.0.weight"].clone()
    w[0, :3] = torch.tensor([float("nan"), float("inf"), float("nan")])
    sd["vln_bert.local_sap_head.net.0.weight"] = w
    d = ctx.tmp / "ckpt"
    d.mkdir()
    shutil.copy(DUET_TINY / "config.json", d / "config.json")
    torch.save({"vln_bert": {**obj["vln_bert"], "state_dict": sd}}, d / "bad.pt")
    return d / "bad.pt"


def _truncated(ctx):
    p = ctx.tmp / "t.pt"
    p.write_bytes((DUET_TINY / "state_dict.pt").read_bytes()[:5000])
    return p


def _held(ctx, name, part="", inside=True):
    """ctx.tmp / name, its lock held by another process (a second writer)."""
    ctx.hold(ctx.tmp / name, part, inside)
    return ctx.tmp / name


def _train_on_world_copy(config, break_it):
    """`train --config CONFIG` (a sample-world config) on a copy of the sample world (ctx.tmp / "world")
    broken by ``break_it(root)``; the row's patch makes the config load the copy."""
    def argv(ctx):
        shutil.copytree(WORLD, ctx.tmp / "world")
        break_it(ctx.tmp / "world")
        return ["train", "--config", config, "--workdir", str(ctx.tmp / "w")]
    return argv


def _use_world_copy(monkeypatch, ctx):
    """The sample-world configs load the row's copy of the sample world instead of the bundled one."""
    real = sample_world.load_sample_world
    monkeypatch.setattr(sample_world, "load_sample_world", lambda r=None: real(ctx.tmp / "world" if r is None else r))


def _edit_json(path, edit):
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def _nan_object_feature(root):
    with h5py.File(root / "features" / "object_features.hdf5", "r+") as f:
        x = f[OBJ_KEY][()]
        x[0, 0] = np.nan
        f[OBJ_KEY][...] = x


def _old_model(ctx):
    """An existing model folder (what --overwrite would replace)."""
    ctx.file("model/config.json", '{"model": "duet"}')
    ctx.file("model/params/x", "old params")
    return ctx.tmp / "model"


class _CodeRunner:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (pathlib.Path.touch, (pathlib.Path(self.marker),))


def _code_running_pickle(ctx):
    p = ctx.tmp / "evil.pt"
    torch.save({"vln_bert": _CodeRunner(ctx.tmp / "ran")}, p)
    return p


def _model_with_critic(ctx):
    """A model folder imported from duet_tiny with its critic; the file without one beside it."""
    obj = torch.load(DUET_TINY / "state_dict.pt", weights_only=True)
    d = ctx.tmp / "ckpt"
    d.mkdir()
    shutil.copy(DUET_TINY / "config.json", d / "config.json")
    torch.save(obj, d / "with_critic.pt")
    torch.save({"vln_bert": obj["vln_bert"]}, d / "no_critic.pt")
    assert convert_main(["import", str(d / "with_critic.pt"), "--out", str(ctx.tmp / "model")]) == 0
    assert (ctx.tmp / "model" / "critic").is_dir()
    return d / "no_critic.pt"


def _no_critic_left(tmp):
    assert sorted(p.name for p in (tmp / "model").iterdir()) == ["config.json", "params"]
    assert json.loads((tmp / "model" / "config.json").read_text())["source"] == str(tmp / "ckpt" / "no_critic.pt")
    # nothing beside it but the import's lock
    assert sorted(p.name for p in tmp.iterdir()) == [".model.imaginejax.lock", "ckpt", "model"]


def _full_disk(monkeypatch, ctx):
    """Every atomic write fails as on a full disk (the write itself, naming no file)."""
    real_open = open

    def full(path, mode="r", *a, **k):
        f = real_open(path, mode, *a, **k)
        if "w" in mode:
            f.write = lambda data: (_ for _ in ()).throw(OSError(errno.ENOSPC, "No space left on device"))
        return f
    monkeypatch.setattr(atomic, "open", full, raising=False)


DATA_CHECK = "error: data check of {world} (task r2r, splits val_unseen): 1 problem"
NP_PROBLEM = "val_unseen: {tmp}/np.json: record "

CASES = [
    # ---- one line instead of a traceback
    Case("evaluate: per-episode file under a file",
         lambda c: ["evaluate", "--task", "r2r", "--split", SPLIT, "--data-dir", str(WORLD),
                    "--preds", str(c.file("p.json", json.dumps(GT_PREDICTIONS))),
                    "--per-episode", str(c.file("f", "x")) + "/out.json"],
         ("error: {tmp}/f: File exists",)),   # its folder cannot be made: a file is in the way
    Case("evaluate: predictions not JSON",
         lambda c: ["evaluate", "--task", "r2r", "--split", SPLIT, "--data-dir", str(WORLD),
                    "--preds", str(c.file("p.json", "[{"))],
         ("error: {tmp}/p.json: malformed JSON (Expecting property name enclosed in double quotes: line 1 "
          "column 3 (char 2))",)),
    Case("train: unknown config",
         lambda c: ["train", "--config", "no_such_config", "--workdir", str(c.tmp / "w")],
         ("error: unknown config 'no_such_config'; available: [{*}'toy']",)),
    Case("train: unknown override key",
         lambda c: ["train", "--config", "toy", "--workdir", str(c.tmp / "w"), "--override", "settings.no_such_key=1"],
         ("error: override 'settings.no_such_key=1': experiment 'toy' has no setting 'no_such_key' (settings: "
          "['data_seed', 'dropout', 'num_examples', 'num_val_examples'])",)),
    Case("train: real-data config without its data",
         lambda c: ["train", "--config", "duet_imagine_r2r", "--workdir", str(c.tmp / "w")],
         ("error: config 'duet_imagine_r2r' needs settings data_dir, view_features, imagination_dir, noun_phrase_dir, "
          "init_checkpoint (see `imaginejax train --list` and the config's docstring)",)),
    Case("predict: no such checkpoint",
         lambda c: _predict(c, checkpoint=c.tmp / "none.pt"),
         ("error: {tmp}/none.pt: no such checkpoint file or folder",)),
    Case("predict: batch size 0",
         lambda c: ["predict", "--checkpoint", "x", "--split", SPLIT, "--data-dir", str(WORLD),
                    "--batch-size", "0", "--out", str(c.tmp / "out")],
         ("error: --batch-size must be >= 1, got 0",)),
    Case("export: no such run",
         lambda c: ["export", str(c.tmp / "no_run"), "--out", str(c.tmp / "out.pt")],
         ("error: {tmp}/no_run: no such checkpoint file or folder",)),
    Case("data check: no such folder",
         lambda c: ["data", "check", "--data-dir", str(c.tmp / "nowhere")],
         ("error: data folder not found: {tmp}/nowhere",)),
    Case("imagine generate: model_index.json without a pipeline class",
         lambda c: ["imagine", "generate", "--fgr2r", str(FGR2R), "--flags", str(FLAGS), "--out", str(c.tmp / "out"),
                    "--model-dir", str(c.file("sdxl/model_index.json", "{}").parent)],
         ("error: {tmp}/sdxl/model_index.json: no '_class_name' (the pipeline class): not a diffusers pipeline "
          "folder",)),
    # ---- checkpoints that are not plain tensors, or are broken
    Case("predict: a JSON file as checkpoint",
         lambda c: _predict(c, checkpoint=c.file("c.pt", "{}")),
         ("error: {tmp}/c.pt: refused to load: the file is not a plain tensor checkpoint (torch.load(weights_only="
          "True) rejected it; nothing in it was executed): Unsupported operand 123",)),
    Case("predict: a pickle that runs code (never run: no marker file)",
         lambda c: _predict(c, checkpoint=_code_running_pickle(c)),
         ("error: {tmp}/evil.pt: refused to load: the file is not a plain tensor checkpoint (torch.load(weights_only="
          "True) rejected it; nothing in it was executed): Unsupported global: GLOBAL getattr was not an allowed "
          "global by default. {*}",)),
    Case("predict: a truncated checkpoint",
         lambda c: _predict(c, checkpoint=_truncated(c)),
         ("error: {tmp}/t.pt: cannot read as a PyTorch checkpoint: {*}",)),
    Case("import: int64 and NaN weights refused, naming each tensor; --overwrite keeps the old folder",
         lambda c: ["import", str(_bad_weights(c)), "--out", str(_old_model(c)), "--overwrite"],
         ("error: {tmp}/ckpt/bad.pt: the checkpoint does not fit the model (layout, dtypes or values)",
          "  1 non-float tensor(s):",
          "    global_encoder.gmap_step_embeddings.weight: dtype int64",
          "  1 non-finite tensor(s):",
          "    local_sap_head.net.0.weight: 2 NaN, 1 Inf of 4096 values"),
         main=convert_main),
    # ---- data faults found before anything compiles (they used to surface when their batch was built)
    Case("predict: noun-phrase span out of range",
         lambda c: _noun_phrases(c, "2371_0", lambda nps: nps[1].__setitem__(0, [-1, 10])),
         (DATA_CHECK, NP_PROBLEM + "0 (2371_0): sub-instruction 1: noun-phrase span [-1, 10] is out of range "
          "(tokens are 0 .. 23, [CLS] = 0)")),
    Case("predict: noun-phrase span reversed",
         lambda c: _noun_phrases(c, "2371_0", lambda nps: nps[1].__setitem__(0, [21, 18])),
         (DATA_CHECK, NP_PROBLEM + "0 (2371_0): sub-instruction 1: noun-phrase span [21, 18] is reversed (start > end)")),
    Case("predict: fewer noun-phrase lists than flags",
         lambda c: _noun_phrases(c, "2371_1", lambda nps: nps.pop()),
         (DATA_CHECK, NP_PROBLEM + "1 (2371_1): 2 noun-phrase lists for 3 sub-instruction flags")),
    Case("predict: noun-phrase span into padding",
         # 2371_2 has 18 tokens ([CLS] = 0 ... [SEP] = 17): [14, 18] ends in the padding after them
         lambda c: _noun_phrases(c, "2371_2", lambda nps: nps[0].__setitem__(1, [14, 18])),
         (DATA_CHECK, NP_PROBLEM + "2 (2371_2): sub-instruction 0: noun-phrase span [14, 18] points past the "
          "instruction's 18 real tokens ([CLS] = 0 ... [SEP] = 17), into padding")),
    Case("train (sample-world config): a NaN imagination store, named with its key",
         lambda c: ["train", "--config", "duet_imagine_sample", "--workdir", str(c.tmp / "w"), "--override",
                    f"settings.imagination_dir={_nan_imaginations(c)}"],
         ("error: data check of {world} (task r2r, splits train, val_unseen): 1 problem",
          "val_unseen: {tmp}/imag/imaginations_val_unseen.hdf5: key '2371_1' has 1 non-finite value(s) (NaN / inf)")),
    Case("train (sample-world config): HAMT-Imagine, a reversed noun-phrase span in the sample world",
         _train_on_world_copy("hamt_imagine_sample", lambda r: _edit_json(
             r / "noun_phrases" / f"noun_phrases_{SPLIT}.json",
             lambda rows: next(x for x in rows if x["instruction_id"] == "2371_0")["noun_phrase_indices"][1]
             .__setitem__(0, [21, 18]))),
         ("error: data check of {tmp}/world (task r2r, splits train, val_unseen): 1 problem",
          "val_unseen: noun_phrases/noun_phrases_val_unseen.json: record 0 (2371_0): sub-instruction 1: "
          "noun-phrase span [21, 18] is reversed (start > end)"),
         patch=_use_world_copy),
    Case("train (sample-world config): REVERIE, a NaN object feature in the sample world",
         _train_on_world_copy("duet_imagine_reverie_sample", _nan_object_feature),
         ("error: data check of {tmp}/world (task reverie, splits train): 1 problem",   # (the v2 split)
          f"train: features/object_features.hdf5: key '{OBJ_KEY}' has 1 non-finite value(s) (NaN / inf)"),
         patch=_use_world_copy),
    # ---- two writers, one folder: the second refused at once, naming the first
    Case("train: a second run on a workdir being written",
         lambda c: ["train", "--config", "toy", "--workdir", str(_held(c, "w")), "--override", "seed=1"],
         ("error: {tmp}/w: train --workdir is being written by pid {pid} on {*} since {*} (-c {*}); wait for it "
          "to finish or use another folder",)),
    Case("imagine generate: a second writer of the same shard",
         lambda c: ["imagine", "generate", "--fgr2r", str(FGR2R), "--flags", str(FLAGS), "--model-dir",
                    str(c.tmp / "no_model"), "--out", str(_held(c, "imag", part="shard0of2")), "--shard", "0/2"],
         ("error: {tmp}/imag: imagine generate --out is being written by pid {pid} on {*}; wait for it to finish "
          "or use another folder",)),
    Case("import: a second writer of the model folder (its lock beside it)",
         lambda c: ["import", str(DUET_TINY / "state_dict.pt"), "--out", str(_held(c, "model", inside=False))],
         ("error: {tmp}/model: checkpoints_convert import --out is being written by pid {pid} on {*}; wait for it "
          "to finish or use another folder",),
         main=convert_main),
    Case("predict: a second writer of --out",
         lambda c: _predict(c, out=_held(c, "out")),
         ("error: {tmp}/out: predict --out is being written by pid {pid} on {*}; wait for it to finish or use "
          "another folder",)),
    Case("data synthesize: a second writer of --out (its lock beside it)",
         lambda c: ["data", "synthesize", "--source", str(c.file("src/x", "").parent), "--out",
                    str(_held(c, "synth", inside=False)), "--no-progress"],
         ("error: {tmp}/synth: data synthesize --out is being written by pid {pid} on {*}; wait for it to finish "
          "or use another folder",)),
    # ---- a full disk: one line naming the file, the old file kept, no temp file left
    Case("evaluate: the disk is full when the per-episode file is written",
         lambda c: ["evaluate", "--task", "r2r", "--split", SPLIT, "--data-dir", str(WORLD),
                    "--preds", str(c.file("p.json", json.dumps(GT_PREDICTIONS))),
                    "--per-episode", str(c.file("per_episode.json", "old"))],
         ("error: {tmp}/per_episode.json: No space left on device",), patch=_full_disk),
    # ---- --overwrite replaces the whole folder: no stale file survives
    Case("import --overwrite: no stale critic/ from the old model",
         lambda c: ["import", str(_model_with_critic(c)), "--out", str(c.tmp / "model"), "--overwrite"],
         (), status=0, main=convert_main, after=_no_critic_left),
]

LOCK = re.compile(r"(\..+)?\.imaginejax(\.\w+)?\.lock")


def _snapshot(folder):
    return {p.relative_to(folder): (None if p.is_dir() else p.read_bytes()) for p in folder.rglob("*")}


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input(case, tmp_path, capsys, monkeypatch):
    ctx = Ctx(tmp_path / "case")
    ctx.tmp.mkdir()
    try:
        argv = case.argv(ctx)
        before = _snapshot(ctx.tmp)
        if case.patch is not None:
            case.patch(monkeypatch, ctx)
        capsys.readouterr()
        status = case.main(argv)
        err = capsys.readouterr().err
        monkeypatch.undo()
        after = _snapshot(ctx.tmp)   # (while a second writer still holds its lock)
    finally:
        ctx.close()
    assert status == case.status, err
    assert "Traceback" not in err, err
    lines = err.splitlines()
    pid = ctx.procs[-1].pid if ctx.procs else None
    assert len(lines) == len(case.lines), err
    for line, want in zip(lines, case.lines):
        assert re.fullmatch(_pattern(want, ctx, pid), line), (line, want)
    if case.after is not None:
        case.after(ctx.tmp)
        return
    # nothing lost: every file as it was; nothing written but a lock (and the folder it sits in)
    assert {k: v for k, v in after.items() if k in before} == before
    new = sorted(k for k in after if k not in before)
    assert all(LOCK.fullmatch(k.name) or after[k] is None for k in new), new
    assert not (ctx.tmp / "ran").exists()   # (the code-running pickle never ran)


def test_debug_shows_the_traceback(tmp_path):
    bad = tmp_path / "p.json"
    bad.write_text("[{")
    with pytest.raises(Exception) as e:
        cli.main(["--debug", "evaluate", "--task", "r2r", "--split", SPLIT, "--data-dir", str(WORLD),
                  "--preds", str(bad)])
    assert "malformed JSON" in str(e.value)
