"""The experiments as typed data: every config's settings are a frozen dataclass of its task's family,
registered wiring, the override keys the CLI accepts (short forms included) read by the fields' types,
`--show` with the settings' types and docs, and duet_tiny's fixture found without the working directory.
No setup that reads data, no compile."""
import ast
import dataclasses
import json
import pathlib

import pytest

from imaginejax import cli
from imaginejax.errors import ConfigError
from imaginejax.train import configs, loop, settings, wiring
from imaginejax.train.experiment import Settings

TRAIN = pathlib.Path(__file__).resolve().parents[1] / "train"


def test_every_config_is_typed_data_with_registered_wiring():
    for name, fn in configs.CONFIGS.items():
        e = fn()
        assert isinstance(e.settings, Settings) and dataclasses.is_dataclass(e.settings)
        assert isinstance(e.settings, wiring.TASKS[e.task].settings), name
        with pytest.raises(dataclasses.FrozenInstanceError):
            e.settings.__setattr__(dataclasses.fields(e.settings)[0].name, None)
        for field, tp, doc in e.settings.describe():   # every setting has a type and a one-line doc
            assert tp and doc and "\n" not in doc, (name, field)


def test_wiring_refuses_an_unknown_task_or_foreign_settings():
    e = configs.get_experiment("toy")
    with pytest.raises(ConfigError, match=r"^experiment 'toy': unknown task 'nope'; tasks: \['duet_r2r', "):
        wiring.setup(dataclasses.replace(e, task="nope"))
    with pytest.raises(ConfigError, match=r"^experiment 'toy': task 'duet_r2r' reads DuetR2RSettings, not ToySettings$"):
        wiring.setup(dataclasses.replace(e, task="duet_r2r"))


def test_configs_and_wiring_have_no_function_local_imports():
    for module in ("configs.py", "wiring.py", "settings.py", "experiment.py"):
        tree = ast.parse((TRAIN / module).read_text())
        local = [node.lineno for fn in ast.walk(tree) if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef))
                 for node in ast.walk(fn) if isinstance(node, (ast.Import, ast.ImportFrom))]
        assert local == [], (module, local)


def test_override_keys_short_and_dotted_forms():
    e = configs.get_experiment("toy", ["train.iters=40", "log_every=5", "train.optimizer.lr=3e-3",
                                       "optimizer.chunk=10", "settings.dropout=0", "num_examples=16",
                                       "data_seed=7", "sweep.learning_rates=1e-3,2e-3", "tensorboard=False"])
    assert (e.train.iters, e.train.optimizer.iters, e.train.log_every, e.train.optimizer.lr) == (40, 40, 5, 3e-3)
    assert e.train.optimizer.chunk == 10 and e.train.tensorboard is False
    assert e.settings.dropout == 0.0 and type(e.settings.dropout) is float and e.settings.num_examples == 16
    # a name both TrainConfig and the settings have is the TrainConfig field, as before
    assert e.train.data_seed == 7 and e.settings.data_seed == 1234
    assert e.sweep.learning_rates == (1e-3, 2e-3) and e.sweep.seeds is None
    # optimizer.iters follows iters unless given (then TrainConfig refuses a schedule that does not span the run)
    with pytest.raises(ConfigError, match=r"^TrainConfig.iters=40 but optimizer.iters=30"):
        configs.get_experiment("toy", ["iters=40", "optimizer.iters=30"])
    r2r = configs.get_experiment("duet_imagine_r2r", ["settings.splits=train,val_unseen", "settings.num_heads=4",
                                                      "settings.imagine_features_type=hamt-vit"])
    assert r2r.settings.splits == ("train", "val_unseen") and r2r.settings.num_heads == 4
    assert r2r.settings.imagine_features_type == "hamt-vit"


@pytest.mark.parametrize("config, item, message", [
    ("toy", "settings.dropout=high", "settings.dropout: 'high' is not a float"),
    ("toy", "dropout=high", "dropout: 'high' is not a float"),
    ("toy", "iters=many", "iters: 'many' is not an int"),
    ("toy", "train.progress=no", "train.progress: 'no' is not True|False"),
    ("toy", "optimizer.chunk=big", "optimizer.chunk: 'big' is not an int or None"),
    ("toy", "sweep.seeds=0,x", "sweep.seeds: (0, 'x') is not a tuple of int or None"),
    ("toy", "train.nope=1", "override 'train.nope=1': TrainConfig has no field 'nope' (fields: ['async_checkpoints', "
                            "'batch_size', 'best_metrics', 'best_split', 'checkpoint_every', 'compute_dtype', "
                            "'data_seed', 'eval_every', 'iters', 'keep_best', 'keep_latest', 'log_every', "
                            "'optimizer', 'progress', 'seed', 'tensorboard'])"),
    ("toy", "train.optimizer=x", "override 'train.optimizer=x': train.optimizer is a ThreeStageConfig; set its "
                                 "fields (train.optimizer.<field>)"),
    ("toy", "settings=1", "override 'settings=1': unknown key 'settings'; TrainConfig fields: ['async_checkpoints', "
                          "'batch_size', 'best_metrics', 'best_split', 'checkpoint_every', 'compute_dtype', "
                          "'data_seed', 'eval_every', 'iters', 'keep_best', 'keep_latest', 'log_every', 'progress', "
                          "'seed', 'tensorboard'], 'optimizer.<field>', 'sweep.seeds' / 'sweep.learning_rates', "
                          "settings: ['data_seed', 'dropout', 'num_examples', 'num_val_examples']"),
    ("toy", "settings.nope=1", "override 'settings.nope=1': experiment 'toy' has no setting 'nope' (settings: "
                               "['data_seed', 'dropout', 'num_examples', 'num_val_examples'])"),
    ("toy", "sweep.seeds.x=1", "override 'sweep.seeds.x=1': a sweep has seeds and learning_rates"),
    ("duet_imagine_sample", "settings.alignment_loss=l2",
     "settings.alignment_loss: 'l2' is not one of cosine|infonce|none"),
    ("duet_imagine_reverie", "settings.versions=v2", "settings.versions: 'v2' is not a mapping of str to str"),
    ("duet_imagine_reverie", "settings.max_objects=20.5", "settings.max_objects: 20.5 is not an int"),
])
def test_a_bad_override_is_one_exact_line(config, item, message):
    with pytest.raises(ConfigError) as err:
        configs.get_experiment(config, [item])
    assert str(err.value) == message


def test_settings_built_in_code_are_checked_with_the_overrides_words():
    with pytest.raises(ConfigError) as err:
        settings.DuetR2RSettings(unroll_steps="fast")
    assert str(err.value) == "settings.unroll_steps: 'fast' is not True|False|None"
    with pytest.raises(ConfigError) as err:
        settings.DuetReverieSettings(train_imaginations="goal")
    assert str(err.value) == ("settings.train_imaginations: 'goal' is not one of normal|none (REVERIE's one "
                              "imagination per instruction is the goal's: 'goal' is 'normal')")
    assert settings.DuetTinySettings(text_lengths=[24]).text_lengths == (24,)   # normalised to the declared tuple


def test_duet_tiny_finds_its_fixture_without_the_working_directory(monkeypatch, tmp_path, data_dir):
    e = configs.duet_tiny()
    assert "tests" not in json.dumps(e.settings.to_dict())   # the config itself points nowhere
    monkeypatch.delenv(settings.FIXTURES_ENV, raising=False)
    monkeypatch.chdir(tmp_path)
    s = e.settings
    assert s.fixture_path() == data_dir / "reference" / "duet_tiny" and (s.fixture_path() / "episodes.json").is_file()
    assert s.connectivity_path() == data_dir / "connectivity"
    monkeypatch.setenv(settings.FIXTURES_ENV, str(tmp_path / "elsewhere"))
    assert s.fixture_path() == tmp_path / "elsewhere" / "reference" / "duet_tiny"
    given = configs.get_experiment("duet_tiny", [f"settings.data_root={tmp_path}", "fixture_dir=/f"]).settings
    assert given.fixture_path() == pathlib.Path("/f") and given.connectivity_path() == tmp_path / "connectivity"
    with pytest.raises(ConfigError, match=r"duet_tiny/episodes.json not found \(settings.fixture_dir, "
                                          r"settings.data_root or \$IMAGINEJAX_FIXTURES\)$"):
        wiring.setup(e)


def test_show_prints_the_typed_settings_with_their_docs(capsys):
    assert cli.main(["train", "--config", "duet_imagine_sample", "--show", "--override",
                     "settings.alignment_loss=infonce", "iters=20"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(configs.duet_imagine_sample.__doc__.strip().splitlines()[0] + "\n")
    lines = out.splitlines()
    at = lines.index("settings (DuetSampleSettings; --override settings.NAME=VALUE):")
    assert lines[at - 1] == "task: duet_sample"
    shown = lines[at + 1:lines.index("{")]
    fields = [f.name for f in dataclasses.fields(settings.DuetSampleSettings)]
    assert [line.split(":")[0].strip() for line in shown[::2] if line.strip()] == fields
    i = shown.index("  alignment_loss: cosine|infonce|none = 'infonce'   (overridden; the config's: 'cosine')")
    assert shown[i + 1] == "      imagination alignment loss (none: projected, no loss)"
    assert "  train_map_nodes: int = 48" in shown and "  imagination_dir: str | None = None" in shown
    resolved = json.loads("\n".join(lines[lines.index("{"):]))
    assert resolved["settings"]["alignment_loss"] == "infonce" and resolved["train"]["optimizer"]["iters"] == 20


# what a checkpoint of duet_imagine_r2r recorded as its settings before they were typed (JSON, as stored)
RECORDED_R2R_SETTINGS = json.loads("""{"data_dir": "DATA", "view_features": null, "imagination_dir": null,
 "noun_phrase_dir": null, "imagination_pattern": "pth_vit_base_patch16_224_imagenet_imagine_{split}.hdf5",
 "noun_phrase_pattern": "fgr2r_nounphrase_segmentation_data_{split}.json", "init_checkpoint": "C", "num_heads": 12,
 "splits": ["train", "val_seen", "val_unseen"], "eval_episodes": null, "ml_weight": 0.2, "cosine_weight": 0.5, "feat_dropout": 0.4,
 "eval_split": "val_unseen", "imagine_features_type": null, "unroll_steps": true, "teacher_plan": true,
 "train_imaginations": "normal", "eval_imaginations": "normal", "sub_instruction_text": false,
 "bypass_imag_encoder": true, "concat_imagine_with": "language"}""")


def test_resume_compares_typed_settings_with_what_a_checkpoint_recorded():
    e = configs.get_experiment("duet_imagine_r2r", ["settings.data_dir=DATA", "settings.init_checkpoint=C"])

    def meta(settings):
        return {"train_config": e.train.to_dict(), "sweep": None,
                "model": {"experiment": e.name, "settings": settings}}

    # such a checkpoint recorded the unrolled loop (unroll_steps True, the default then); the default now
    # chooses by backend (None), a change a resume names: the recorded value given back resumes it
    assert loop.resume_changes(meta(RECORDED_R2R_SETTINGS), meta(e.settings.to_dict())) == [
        "settings.unroll_steps: checkpoint True vs now None"]
    e = configs.get_experiment("duet_imagine_r2r", ["settings.data_dir=DATA", "settings.init_checkpoint=C",
                                                    "settings.unroll_steps=True"])
    assert loop.resume_changes(meta(RECORDED_R2R_SETTINGS), meta(e.settings.to_dict())) == []
    changed = configs.get_experiment("duet_imagine_r2r", ["settings.data_dir=DATA", "settings.init_checkpoint=C",
                                                          "settings.unroll_steps=True", "settings.splits=train,val_unseen"])
    assert loop.resume_changes(meta(RECORDED_R2R_SETTINGS), meta(changed.settings.to_dict())) == [
        "settings.splits: checkpoint ['train', 'val_seen', 'val_unseen'] vs now ('train', 'val_unseen')"]
