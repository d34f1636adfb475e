"""Bad input at the command line, one table: each case gives one `error:` line naming the file, key,
record or setting, exit status 2, no traceback, and writes nothing. (Faults with their own tables:
broken data folders in test_data_check.py, checkpoints in test_export.py / test_*_convert.py, kill /
SIGTERM / changed settings in test_train_resume.py, concurrent writers in test_locking.py.)"""
import json
import pathlib

import pytest

from imaginejax import cli
from imaginejax.data.sample_world import load_sample_world

WORLD = load_sample_world().root
# val_unseen's ground-truth paths as DUET-format predictions (a valid file)
GT_PREDICTIONS = [{"instr_id": e.instr_id, "trajectory": [[vp] for vp in e.path]}
                  for e in load_sample_world().episodes("val_unseen")]
FGR2R = pathlib.Path(__file__).parent / "data" / "imagine" / "fgr2r_val_seen_first100.json"
FLAGS = pathlib.Path(__file__).parent / "data" / "imagine" / "generated_flags_val_seen_first100.json"


def _file(tmp, name, text):
    p = tmp / name
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)
    return p


# (id, argv builder(tmp) -> argv, the one error line as a regex with {tmp} for the test's folder)
CASES = [
    ("evaluate: per-episode file under a file",
     lambda t: ["evaluate", "--task", "r2r", "--split", "val_unseen", "--data-dir", str(WORLD),
                "--preds", str(_file(t, "p.json", json.dumps(GT_PREDICTIONS))),
                "--per-episode", str(_file(t, "f", "x")) + "/out.json"],
     r"error: {tmp}/f: File exists"),   # its folder cannot be made: a file is in the way
    ("evaluate: predictions not JSON",
     lambda t: ["evaluate", "--task", "r2r", "--split", "val_unseen", "--data-dir", str(WORLD),
                "--preds", str(_file(t, "p.json", "[{"))],
     r"error: {tmp}/p\.json: malformed JSON.*"),
    ("train: unknown config",
     lambda t: ["train", "--config", "no_such_config", "--workdir", str(t / "w")],
     r"error: .*no_such_config.*"),
    ("train: unknown override key",
     lambda t: ["train", "--config", "toy", "--workdir", str(t / "w"), "--override", "settings.no_such_key=1"],
     r"error: .*no_such_key.*"),
    ("train: real-data config without its data",
     lambda t: ["train", "--config", "duet_imagine_r2r", "--workdir", str(t / "w")],
     r"error: config 'duet_imagine_r2r' needs settings data_dir, .*init_checkpoint.*"),
    ("predict: no such checkpoint",
     lambda t: ["predict", "--checkpoint", str(t / "none.pt"), "--split", "val_unseen", "--data-dir", str(WORLD),
                "--out", str(t / "out")],
     r"error: .*{tmp}/none\.pt.*"),
    ("predict: a JSON file as checkpoint",
     lambda t: ["predict", "--checkpoint", str(_file(t, "c.pt", "{}")), "--split", "val_unseen",
                "--data-dir", str(WORLD), "--out", str(t / "out")],
     r"error: {tmp}/c\.pt: refused to load: the file is not a plain tensor checkpoint \(torch\.load\(weights_only="
     r"True\) rejected it; nothing in it was executed\): Unsupported operand 123"),
    ("predict: batch size 0",
     lambda t: ["predict", "--checkpoint", "x", "--split", "val_unseen", "--data-dir", str(WORLD),
                "--batch-size", "0", "--out", str(t / "out")],
     r"error: --batch-size must be >= 1, got 0"),
    ("export: no such run",
     lambda t: ["export", str(t / "no_run"), "--out", str(t / "out.pt")],
     r"error: .*{tmp}/no_run.*"),
    ("data check: no such folder",
     lambda t: ["data", "check", "--data-dir", str(t / "nowhere")],
     r"error: .*{tmp}/nowhere.*"),
    ("imagine generate: model_index.json without a pipeline class",
     lambda t: ["imagine", "generate", "--fgr2r", str(FGR2R), "--flags", str(FLAGS), "--out", str(t / "out"),
                "--model-dir", str(_file(t, "sdxl/model_index.json", "{}").parent)],
     r"error: {tmp}/sdxl/model_index\.json: no '_class_name' \(the pipeline class\): not a diffusers pipeline folder"),
]


@pytest.mark.parametrize("name,argv,pattern", CASES, ids=[c[0] for c in CASES])
def test_bad_input_gives_one_error_line(name, argv, pattern, tmp_path, capsys):
    import re

    work = tmp_path / "case"
    work.mkdir()
    args = argv(work)
    before = {p for p in work.rglob("*")}
    capsys.readouterr()
    assert cli.main(args) == 2, name
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert re.fullmatch(pattern.format(tmp=re.escape(str(work))), lines[0]), lines[0]
    # nothing written but the lock of an output folder the command was about to use
    after = {p for p in work.rglob("*")} - before
    assert all(re.fullmatch(r"\.imaginejax(\.\w+)?\.lock", p.name) or p.is_dir() for p in after), \
        sorted(map(str, after))


def test_debug_shows_the_traceback(tmp_path, capsys):
    bad = tmp_path / "p.json"
    bad.write_text("[{")
    with pytest.raises(Exception) as e:
        cli.main(["--debug", "evaluate", "--task", "r2r", "--split", "val_unseen", "--data-dir", str(WORLD),
                  "--preds", str(bad)])
    assert "malformed JSON" in str(e.value)
    json.dumps(str(e.value))
