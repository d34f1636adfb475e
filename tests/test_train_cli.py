"""`imaginejax train`: configs, overrides, a short toy run and its resume, sweeps from the command line."""
import json

import pytest

from imaginejax import cli
from imaginejax.errors import ConfigError
from imaginejax.train import configs
from imaginejax.train.metrics_log import read_records

SHORT = ["iters=4", "log_every=2", "eval_every=2", "checkpoint_every=2", "progress=False", "tensorboard=False",
         "num_examples=16", "settings.num_val_examples=8"]


def test_every_config_documents_command_hardware_runtime_expected():
    for name, fn in configs.CONFIGS.items():
        doc = fn.__doc__
        for word in ("Command:", "Hardware:", "Runtime:", "Expected"):
            assert word in doc, (name, word)
        assert f"--config {name}" in doc
        experiment = fn()
        assert experiment.name == name
        assert experiment.train.optimizer_config().iters == experiment.train.iters


def test_overrides():
    e = configs.get_experiment("toy", ["iters=40", "optimizer.lr=3e-3", "seed=2", "dropout=0.0",
                                       "sweep.seeds=0,1", "best_metrics=sr", "compute_dtype=bfloat16"])
    assert e.train.iters == 40 and e.train.optimizer.iters == 40 and e.train.optimizer.lr == 3e-3
    assert e.train.seed == 2 and e.settings["dropout"] == 0.0 and e.sweep.seeds == (0, 1)
    assert e.train.best_metrics == ("sr",) and e.train.compute_dtype == "bfloat16"
    # the paper config: stages at the original's 2000-iteration chunks, lr 1e-5, batch 8
    paper = configs.get_experiment("duet_imagine_r2r")
    assert (paper.train.iters, paper.train.batch_size, paper.train.optimizer.lr, paper.train.optimizer.chunk) == \
        (100_000, 8, 1e-5, 2000)
    for bad, match in (("nope=1", "unknown key 'nope'"), ("optimizer.nope=1", "ThreeStageConfig has no field"),
                       ("settings.nope=1", "has no setting 'nope'"), ("iters", "not key=value"),
                       ("sweep.nope=1", "seeds and learning_rates"), ("iters=0", "iters")):
        with pytest.raises(ConfigError, match=match):
            configs.get_experiment("toy", [bad])
    with pytest.raises(ConfigError, match="unknown config 'nope'"):
        configs.get_experiment("nope")


def test_duet_config_names_what_is_missing():
    e = configs.get_experiment("duet_imagine_r2r")
    with pytest.raises(ConfigError, match="'duet_imagine_r2r' needs settings data_dir, view_features, "
                                          "imagination_dir, noun_phrase_dir, init_checkpoint"):
        e.setup(e)


def test_train_toy_from_the_command_line_and_resume(tmp_path, capsys):
    workdir = tmp_path / "toy"
    assert cli.main(["train", "--config", "toy", "--workdir", str(workdir), "--override", *SHORT]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["iteration"] == 4 and out["config"] == "toy"
    assert out["best_iteration"] in (2, 4)
    assert set(out["validation"]["val_unseen"]) >= {"sr", "spl"}
    records = read_records(workdir / "metrics.jsonl")
    assert [r["iteration"] for r in records if r["split"] == "train"] == [2, 4]
    assert sorted(p.name for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())[-1] == "4"
    # another schedule in the same workdir is refused; the same config resumes at 4 and has nothing left to do
    assert cli.main(["train", "--config", "toy", "--workdir", str(workdir), "--override", *SHORT, "iters=6"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "cannot resume, the run's config changed (iters: checkpoint 4 vs now 6;" in err
    assert len(err.splitlines()) == 1
    assert cli.main(["train", "--config", "toy", "--workdir", str(workdir), "--override", *SHORT]) == 0
    assert json.loads(capsys.readouterr().out)["iteration"] == 4


@pytest.mark.slow   # a sweep of train CLI runs (~13 s)
def test_sweep_from_the_command_line(tmp_path, capsys):
    assert cli.main(["train", "--config", "toy", "--workdir", str(tmp_path / "sweep"), "--devices", "1",
                     "--override", *SHORT, "sweep.seeds=0,1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["members"] == [[0, 0.01], [1, 0.01]]
    assert " ± " in out["mean_std"]["val_unseen/sr"] and " ± " in out["mean_std"]["train/loss"]


def test_list(capsys):
    assert cli.main(["train", "--list"]) == 0
    listed = capsys.readouterr().out
    assert "toy:" in listed and "duet_tiny:" in listed and "duet_imagine_r2r:" in listed
