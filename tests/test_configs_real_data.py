"""The real-data train configs (duet_imagine_r2r, duet_imagine_reverie, hamt_imagine_r2r): every
ablation setting the paper reports is accepted and reaches the model / agent / batches / validation,
every setting the paper has no variant for is refused with one exact line, and the data check runs
before the task is built.

No training and no compilation here: the setting checks come before any file is read, and the wiring
tests run each setup on the bundled sample world (laid out like the public data) with the task builder,
the data check and the parameter init replaced by recorders. The real data check on the sample world
runs in the configs' end-to-end setup tests (test_demo_task, test_duet_ablations, test_train_hamt,
test_reverie_sample) and in `test_the_data_check_stops_the_setup_before_the_task` below.
"""
import dataclasses
import json
import os

import jax
import numpy as np
import pytest

from imaginejax.agents import duet_agent as A
from imaginejax.data.sample_world import load_sample_world
from imaginejax.errors import ConfigError, DataError
from imaginejax.train import configs, wiring
from imaginejax.train import hamt_task as HT
from imaginejax.train.duet_task import DuetTask


# ----------------------------------------------------------------------------- refusals (no data read)

D, R, H = "duet_imagine_r2r", "duet_imagine_reverie", "hamt_imagine_r2r"

REFUSALS = [
    (H, ["settings.sub_instruction_text=True"],
     "settings.sub_instruction_text: HAMT-Imagine has no sub-instruction-text variant in the paper / original code "
     "(allowed: False; the variant is DUET-Imagine's, duet_imagine_r2r)"),
    (D, ["settings.sub_instruction_text=True", "settings.eval_imaginations=wrong"],
     "settings.eval_imaginations: 'wrong' with settings.sub_instruction_text=True would be 'normal' (the "
     "sub-instruction text reads no imagination features); use normal|null|goal|none"),
    (R, ["settings.eval_imaginations=goal"],
     "settings.eval_imaginations: 'goal' is not one of normal|null|wrong|none (REVERIE's one imagination per "
     "instruction is the goal's: 'goal' is 'normal')"),
    (R, ["settings.train_imaginations=goal"],
     "settings.train_imaginations: 'goal' is not one of normal|none (REVERIE's one imagination per instruction "
     "is the goal's: 'goal' is 'normal')"),
    (R, ["settings.train_imaginations=wrong"],
     "settings.train_imaginations: 'wrong' is not one of normal|none (null / wrong are test-time ablations)"),
    (R, ["settings.eval_imaginations=sometimes"],
     "settings.eval_imaginations: 'sometimes' is not one of normal|null|wrong|none"),
    (R, ["settings.detach_text=yes"], "settings.detach_text: 'yes' is not True|False"),
    (R, ["settings.versions={'val_seen': 'v2'}", "settings.splits=('train','val_unseen')", "settings.data_dir=D",
         "settings.view_features=V", "settings.object_features=O", "settings.imagination_dir=I",
         "settings.imagination_pattern=P", "settings.init_checkpoint=C"],
     "settings.versions: splits ['val_seen'] are not in settings.splits (train|val_unseen)"),
]
for name in (D, H):
    REFUSALS += [
        (name, ["settings.eval_imaginations=sometimes"],
         "settings.eval_imaginations: 'sometimes' is not one of normal|null|wrong|goal|none"),
        (name, ["settings.eval_imaginations=True"],
         "settings.eval_imaginations: True is not one of normal|null|wrong|goal|none"),
        (name, ["settings.train_imaginations=null"],
         "settings.train_imaginations: 'null' is not one of normal|goal|none (null / wrong are test-time ablations)"),
        (name, ["settings.train_imaginations=wrong"],
         "settings.train_imaginations: 'wrong' is not one of normal|goal|none (null / wrong are test-time ablations)"),
        (name, ["settings.bypass_imag_encoder=false"], "settings.bypass_imag_encoder: 'false' is not True|False"),
        (name, ["settings.bypass_imag_encoder=0"], "settings.bypass_imag_encoder: 0 is not True|False"),
        (name, ["settings.concat_imagine_with=history"],
         "settings.concat_imagine_with: 'history' is not one of language|visual"),
        (name, ["settings.sub_instruction_text=1"], "settings.sub_instruction_text: 1 is not True|False"),
    ]
for name in (D, R, H):
    REFUSALS += [
        (name, ["settings.eval_split=val_train_seen"],
         "settings.eval_split: 'val_train_seen' is not one of settings.splits (train|val_seen|val_unseen)"),
        (name, ["settings.eval_split=val_seen"],
         "settings.eval_split: 'val_seen' is validated but best_split is 'val_unseen'; override best_split=val_seen "
         "too"),
        (name, ["settings.splits=('train','val_unseen','test')", "settings.eval_split=test", "best_split=test"],
         "settings.eval_split: 'test' has no ground-truth paths to validate on (`imaginejax predict` writes its "
         "submission)"),
    ]
for name in (D, H):
    REFUSALS += [
        (name, [f"settings.eval_episodes={bad}"], f"settings.eval_episodes: {shown}")
        for bad, shown in (("0", "0 is not a positive integer (None: the whole split)"),
                           ("-3", "-3 is not a positive integer (None: the whole split)"),
                           ("True", "True is not an int or None"), ("five", "'five' is not an int or None"),
                           ("2.5", "2.5 is not an int or None"))
    ]
REFUSALS += [
    (D, ["settings.teacher_plan=None"], "settings.teacher_plan: None is not True|False"),
    (D, ["settings.unroll_steps=fast"], "settings.unroll_steps: 'fast' is not True|False|None"),
    (D, ["settings.imagine_features_type=clip"],
     "settings.imagine_features_type: 'clip' is not one of off-the-shelf-vit|hamt-vit|None"),
]


@pytest.mark.parametrize("name, overrides, message", REFUSALS, ids=[f"{n}:{' '.join(o)}" for n, o, _ in REFUSALS])
def test_refused_settings_are_one_exact_line(name, overrides, message):
    with pytest.raises(ConfigError) as err:
        configs.get_experiment(name, overrides)   # the overridden experiment is refused: no setup, no file read
    assert str(err.value) == message and "\n" not in message


def test_the_defaults_are_the_paper_and_every_config_has_an_ablations_block():
    for name in (D, R, H):
        experiment = configs.get_experiment(name)
        s = experiment.settings
        assert (s.eval_imaginations, s.train_imaginations) == ("normal", "normal")
        assert "    Ablations (settings; defaults = the paper;" in configs.CONFIGS[name].__doc__
        # the settings check passes: what is missing is the data
        with pytest.raises(ConfigError, match=rf"^config '{name}' needs settings data_dir, view_features, "):
            wiring.setup(experiment)
    for name in (D, H):
        s = configs.get_experiment(name).settings
        assert (s.sub_instruction_text, s.bypass_imag_encoder, s.concat_imagine_with) == (False, True, "language")


# ----------------------------------------------------------------------------- wiring (recorders)


class _Report:
    def raise_if_problems(self):
        return None


class _Task:
    """What a setup uses of a DuetTask / HamtTask, recording the imagination modes it is asked for."""

    def __init__(self, events):
        self.events, self.env = events, None

    def with_teacher_plan(self, split):
        self.events.append(("teacher_plan", split))
        return self

    def loss_fn(self, *args):
        raise AssertionError("no loss in these tests")

    def loss_fn_for(self, mode):
        self.events.append(("loss", mode))
        return self.loss_fn

    def batches(self, split, mode):
        self.events.append(("batches", split, mode))
        return "batches"

    def eval_fn(self, split, mode, *, limit=None):
        self.events.append(("eval_fn", split, mode) if limit is None else ("eval_fn", split, mode, limit))
        return "eval_fn"


@pytest.fixture
def recorded(monkeypatch):
    """Replace the data check, the task builders and the parameter init by recorders: the setup runs
    on settings alone (the base checkpoint is still read, to give the model config)."""
    events = []

    def check_data(data_dir, **kw):
        events.append(("check_data", str(data_dir), kw))
        return _Report()

    def builder(kind):
        def build(data_dir, model_config, agent_config, **kw):
            events.append((kind, model_config, agent_config, kw))
            return _Task(events)
        return staticmethod(build)

    monkeypatch.setattr("imaginejax.data.check.check_data", check_data)
    monkeypatch.setattr(DuetTask, "from_data_dir", builder("task"))
    monkeypatch.setattr(DuetTask, "from_reverie_data_dir", builder("task"))
    monkeypatch.setattr(HT.HamtTask, "from_data_dir", builder("task"))
    monkeypatch.setattr("imaginejax.train.loop.initial_params", lambda *a, **k: ({}, []))
    monkeypatch.setattr(HT, "imagine_params_from_base", lambda *a, **k: ({}, []))
    return events


@pytest.fixture(scope="module")
def world():
    return load_sample_world()


def _r2r_overrides(world, checkpoint):
    root = world.root
    return [f"settings.data_dir={root}", f"settings.view_features={world.view_features_path}",
            f"settings.imagination_dir={root / 'features'}", "settings.imagination_pattern=imaginations_{split}.hdf5",
            f"settings.noun_phrase_dir={root / 'noun_phrases'}",
            "settings.noun_phrase_pattern=noun_phrases_{split}.json", f"settings.init_checkpoint={checkpoint}", "settings.num_heads=4", "settings.splits=('train','val_unseen')"]


def _r2r_files(world):
    splits = ("train", "val_unseen")
    return ({sp: os.path.join(str(world.root / "features"), f"imaginations_{sp}.hdf5") for sp in splits},
            {sp: os.path.join(str(world.root / "noun_phrases"), f"noun_phrases_{sp}.json") for sp in splits})


def _run(name, overrides):
    experiment = configs.get_experiment(name, overrides)
    return wiring.setup(experiment)


DUET_CASES = [
    # (overrides, model fields, agent fields, train mode, eval mode)
    ([], {"bypass_imag_encoder": True, "concat_imagine_with": "language"}, {"sub_instruction_text": False},
     "normal", "normal"),
    (["settings.eval_imaginations=null", "settings.train_imaginations=goal"], {}, {}, "goal", "null"),
    (["settings.eval_imaginations=wrong"], {}, {}, "normal", "wrong"),
    (["settings.eval_imaginations=goal"], {}, {}, "normal", "goal"),
    (["settings.eval_imaginations=none", "settings.train_imaginations=none"], {}, {}, "none", "none"),
    (["settings.sub_instruction_text=True", "settings.eval_imaginations=null"], {}, {"sub_instruction_text": True},
     "normal", "null"),
    (["settings.bypass_imag_encoder=False"], {"bypass_imag_encoder": False}, {}, "normal", "normal"),
    (["settings.concat_imagine_with=visual", "settings.eval_imaginations=goal"], {"concat_imagine_with": "visual"}, {},
     "normal", "goal"),
]


@pytest.mark.parametrize("overrides, model_fields, agent_fields, train_mode, eval_mode", DUET_CASES)
def test_duet_r2r_ablations_reach_the_task_after_the_data_check(world, recorded, overrides, model_fields,
                                                                 agent_fields, train_mode, eval_mode):
    from imaginejax.train.demo import bundled_base_checkpoint

    setup = _run(D, _r2r_overrides(world, bundled_base_checkpoint()) + overrides)
    imaginations, noun_phrases = _r2r_files(world)
    check, task, *rest = recorded
    assert check == ("check_data", str(world.root), dict(
        task="r2r", splits=("train", "val_unseen"), model="duet", view_features=str(world.view_features_path),
        imaginations=imaginations, noun_phrases=noun_phrases, feat_dim=64, imagination_dim=64))
    _, model_config, agent_config, kw = task
    for field, value in model_fields.items():
        assert getattr(model_config, field) == value, field
    for field, value in agent_fields.items():
        assert getattr(agent_config, field) == value, field
    assert model_config.use_imagination and kw["imagination_files"] == imaginations
    assert kw["noun_phrase_files"] == noun_phrases and kw["splits"] == ("train", "val_unseen")
    # the speed settings reach the compilation, not the agent: settings.unroll_steps, settings.teacher_plan
    assert kw["compile_config"] == A.CompileConfig(unroll_steps=None)   # None: by backend (unrolls_steps)
    assert rest == [("teacher_plan", "train"), ("batches", "train", train_mode), ("eval_fn", "val_unseen", eval_mode)]
    assert (setup.data, setup.eval_fn) == ("batches", "eval_fn")
    assert setup.model_meta["config"]["concat_imagine_with"] == model_config.concat_imagine_with


HAMT_CASES = [
    ([], {"bypass_imag_encoder": True, "concat_imagine_with": "language"}, "normal", "normal"),
    (["settings.eval_imaginations=null"], {}, "normal", "null"),
    (["settings.eval_imaginations=wrong", "settings.train_imaginations=goal"], {}, "goal", "wrong"),
    (["settings.eval_imaginations=goal"], {}, "normal", "goal"),
    (["settings.eval_imaginations=none", "settings.train_imaginations=none"], {}, "none", "none"),
    (["settings.bypass_imag_encoder=False"], {"bypass_imag_encoder": False}, "normal", "normal"),
    (["settings.concat_imagine_with=visual", "settings.eval_imaginations=null"], {"concat_imagine_with": "visual"},
     "normal", "null"),
]


@pytest.mark.parametrize("overrides, model_fields, train_mode, eval_mode", HAMT_CASES)
def test_hamt_r2r_ablations_reach_the_task_after_the_data_check(world, recorded, overrides, model_fields,
                                                                train_mode, eval_mode):
    setup = _run(H, _r2r_overrides(world, HT.bundled_base_checkpoint()) + overrides)
    imaginations, noun_phrases = _r2r_files(world)
    check, task, *rest = recorded
    assert check == ("check_data", str(world.root), dict(
        task="r2r", splits=("train", "val_unseen"), model="hamt", view_features=str(world.view_features_path),
        imaginations=imaginations, noun_phrases=noun_phrases, feat_dim=64, imagination_dim=64))
    _, model_config, agent_config, kw = task
    assert model_config.imagine and agent_config.imagination and agent_config.concat_imagine_with is None
    for field, value in model_fields.items():
        assert getattr(model_config, field) == value, field
    assert kw["imagination_files"] == imaginations and kw["noun_phrase_files"] == noun_phrases
    # the loss of the training batches' mode ('none': the base HAMT path, as its evaluation)
    assert rest == [("loss", train_mode), ("batches", "train", train_mode), ("eval_fn", "val_unseen", eval_mode)]
    assert setup.model_meta["config"] == dataclasses.asdict(model_config)


@pytest.fixture(scope="module")
def reverie_checkpoint(world, tmp_path_factory):
    """A REVERIE DUET (object head, no imagination parts) in the original layout; only its shapes
    matter here, so constant weights of init_duet's shapes (tracing only: eager init takes 30 s)."""
    from imaginejax.checkpoints_convert.duet import export_duet_checkpoint
    from imaginejax.models import duet
    from imaginejax.train.duet_task import tiny_model_config

    cfg = dataclasses.replace(tiny_model_config(world.feat_dim, obj_feat_size=world.feat_dim), use_imagination=False)
    shapes = jax.eval_shape(lambda r: duet.init_duet(r, cfg), jax.random.PRNGKey(1))
    path = tmp_path_factory.mktemp("reverie") / "best_val_unseen"
    export_duet_checkpoint(path, jax.tree.map(lambda x: np.full(x.shape, 0.01, x.dtype), shapes), cfg)
    return path


@pytest.mark.parametrize("overrides, train_mode, eval_mode", [
    ([], "normal", "normal"),
    (["settings.eval_imaginations=null"], "normal", "null"),
    (["settings.eval_imaginations=wrong", "settings.train_imaginations=none"], "none", "wrong"),
    (["settings.eval_imaginations=none"], "normal", "none"),
])
def test_duet_reverie_modes_reach_the_task_after_one_data_check_per_version(world, recorded, reverie_checkpoint,
                                                                            overrides, train_mode, eval_mode):
    root = world.root
    setup = _run(R, [
        f"settings.data_dir={root}", f"settings.view_features={world.view_features_path}",
        f"settings.object_features={world.object_features_path}", f"settings.imagination_dir={root / 'features'}",
        "settings.imagination_pattern=reverie_imaginations_{split}.hdf5", f"settings.bbox_file={world.bbox_path}",
        f"settings.init_checkpoint={reverie_checkpoint}", "settings.num_heads=4",
        "settings.splits=('train', 'val_seen', 'val_unseen')", "settings.versions={'train': 'v2'}"] + overrides)
    stores = {sp: os.path.join(str(root / "features"), f"reverie_imaginations_{sp}.hdf5")
              for sp in ("train", "val_seen", "val_unseen")}
    common = dict(task="reverie", model="duet", view_features=str(world.view_features_path), noun_phrases=False,
                  object_features=str(world.object_features_path), feat_dim=64, imagination_dim=64,
                  bbox_file=str(world.bbox_path))
    v1, v2, task, *rest = recorded
    assert v1 == ("check_data", str(root), dict(common, splits=("val_seen", "val_unseen"), reverie_version="v1",
                                                imaginations={sp: stores[sp] for sp in ("val_seen", "val_unseen")}))
    assert v2 == ("check_data", str(root), dict(common, splits=("train",), reverie_version="v2",
                                                imaginations={"train": stores["train"]}))
    assert task[0] == "task" and task[3]["versions"] == {"train": "v2"} and task[3]["imagination_files"] == stores
    assert task[3]["compile_config"] == A.CompileConfig(unroll_steps=None)   # settings.unroll_steps: by backend
    assert rest == [("batches", "train", train_mode), ("eval_fn", "val_unseen", eval_mode)]
    assert setup.model_meta["task"] == "reverie"


# ----------------------------------------------------------------------------- the real data check


def test_the_data_check_stops_the_setup_before_the_task(world, tmp_path, monkeypatch):
    """A missing view-feature file is the data check's DataError naming it; the task is never built."""
    from imaginejax.train.demo import bundled_base_checkpoint

    built = []
    monkeypatch.setattr(DuetTask, "from_data_dir", staticmethod(lambda *a, **k: built.append(1)))
    monkeypatch.setattr(HT.HamtTask, "from_data_dir", staticmethod(lambda *a, **k: built.append(1)))
    missing = tmp_path / "no_such_features.hdf5"
    for name, checkpoint in ((D, bundled_base_checkpoint()), (H, HT.bundled_base_checkpoint())):
        overrides = _r2r_overrides(world, checkpoint) + [f"settings.view_features={missing}"]
        with pytest.raises(DataError, match=str(missing)):
            _run(name, overrides)
    assert built == []


def test_store_settings_default_to_the_official_names_under_data_dir():
    d = os.path.join("..", "shared", "data")

    def defaulted(name, overrides=()):
        return configs.get_experiment(name, list(overrides)).settings.with_data_defaults()

    duet = defaulted("duet_imagine_r2r", [f"settings.data_dir={d}"])
    assert (duet.view_features, duet.imagination_dir, duet.noun_phrase_dir) == (
        os.path.join(d, "features", "pth_vit_base_patch16_224_imagenet.hdf5"),
        os.path.join(d, "features", "vit-off-the-shelf-imagination-features-v2"),
        os.path.join(d, "FGR2R_nounphrase_segmentations"))
    # with imagine_features_type the folder holding the official store folders; a setting given is kept
    typed = defaulted("duet_imagine_r2r", [f"settings.data_dir={d}", "settings.imagine_features_type=hamt-vit",
                                           "settings.view_features=v.hdf5"])
    assert typed.imagination_dir == os.path.join(d, "features")
    assert typed.view_features == "v.hdf5"
    hamt = defaulted("hamt_imagine_r2r", [f"settings.data_dir={d}"])
    assert hamt.view_features == os.path.join(d, "features", "pth_vit_base_patch16_224_imagenet_r2r.e2e.ft.22k.hdf5")
    reverie = defaulted("duet_imagine_reverie", [f"settings.data_dir={d}"])
    assert reverie.object_features == os.path.join(d, "features",
                                                   "obj.avg.top3.min80_vit_base_patch16_224_imagenet.hdf5")
    assert reverie.imagination_dir is None   # no public name: never defaulted
    # no data_dir: nothing is made up
    assert defaulted("duet_imagine_r2r").view_features is None


def test_train_show_prints_the_docstring_and_the_resolved_values(capsys):
    from imaginejax import cli

    assert cli.main(["train", "--config", "hamt_imagine_r2r", "--show", "--override", "iters=10",
                     "settings.data_dir=DATA"]) == 0
    out = capsys.readouterr().out
    doc = configs.hamt_imagine_r2r.__doc__.strip().splitlines()[0]
    assert out.startswith(doc + "\n")
    resolved = json.loads(out[out.index("\n{") + 1:])
    assert resolved["train"]["iters"] == 10 and resolved["train"]["optimizer"]["iters"] == 10
    assert resolved["settings"]["data_dir"] == "DATA" and resolved["sweep"] is None


@pytest.mark.parametrize("name", [D, H])
def test_eval_episodes_reaches_the_validation(world, recorded, name):
    """settings.eval_episodes=N: the validation runs on the eval split's first N episodes (a quick try)."""
    from imaginejax.train.demo import bundled_base_checkpoint

    checkpoint = bundled_base_checkpoint() if name == D else HT.bundled_base_checkpoint()
    assert configs.get_experiment(name).settings.eval_episodes is None
    _run(name, _r2r_overrides(world, checkpoint) + ["settings.eval_episodes=5"])
    assert recorded[-1] == ("eval_fn", "val_unseen", "normal", 5)
