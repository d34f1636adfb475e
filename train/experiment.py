"""An experiment as typed data: `Experiment` = name, task (the wiring that builds it, train/wiring.py),
the loop's `TrainConfig`, a frozen `Settings` dataclass of the task family (train/settings.py) and an
optional `Sweep`; and the one override mechanism of `imaginejax train --override`.

Overrides are ``key=value``; the key is a dotted path into the experiment, the value is read by the
field's declared type (imaginejax/overrides.py):

  train.iters=2000 (or iters=2000)             TrainConfig fields: seed, compute_dtype, best_split, ...
  train.optimizer.lr=2e-5 (or optimizer.lr=)   ThreeStageConfig fields (optimizer.iters follows iters)
  sweep.seeds=0,1,2  sweep.learning_rates=1e-5,2e-5
  settings.alignment_loss=none (or alignment_loss=none, when no TrainConfig field has the name)

An unknown key, or a value that is not of the field's type, is a ConfigError of one line naming the
key, the expected type and the value; the settings' own checks (allowed values, ablations the paper
has) run when the overridden experiment is built, before anything is read or compiled.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Sequence

from imaginejax import overrides as O
from imaginejax.errors import ConfigError
from imaginejax.train.loop import Sweep, TrainConfig


def setting(default: Any, doc: str, *, why: str | Mapping = "") -> Any:
    """A settings field: its default, a one-line doc (`--show` prints it) and, for a refused value, the
    reason appended to the error (``why``: a text, or ``{value: text, '*': text for the others}``)."""
    metadata = {"doc": doc, "why": why}
    if isinstance(default, dict):
        return dataclasses.field(default_factory=lambda: dict(default), metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


@dataclasses.dataclass(frozen=True)
class Settings:
    """Base of every task family's settings: typed fields made with `setting`, each value checked
    against its declared type when built (the same words as an override's), then `validate`."""

    def __post_init__(self):
        types = O.field_types(type(self))
        for f in dataclasses.fields(self):
            value = O.check(getattr(self, f.name), types[f.name], f"settings.{f.name}", f.metadata.get("why", ""))
            object.__setattr__(self, f.name, value)
        self.validate()

    def validate(self) -> None:
        """Checks across settings (a ConfigError naming the setting); the types are checked already."""

    def check_train(self, train: TrainConfig) -> None:
        """Checks of the settings against the run's TrainConfig (e.g. the validated split is best_split)."""

    def to_dict(self) -> dict[str, Any]:
        """{name: value}: what a checkpoint records and a resume compares."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def describe(cls) -> list[tuple[str, str, str]]:
        """(name, type, doc) of every setting."""
        types = O.field_types(cls)
        return [(f.name, O.type_name(types[f.name]), f.metadata.get("doc", "")) for f in dataclasses.fields(cls)]


@dataclasses.dataclass(frozen=True)
class Experiment:
    """What `imaginejax train --config NAME` runs. task: the name of its wiring in train/wiring.py's
    registry, which builds the loss, data, initial parameters and validation from this data."""

    name: str
    task: str
    train: TrainConfig
    settings: Settings
    sweep: Sweep | None = None

    def __post_init__(self):
        if not isinstance(self.train, TrainConfig):
            raise ConfigError(f"experiment {self.name!r}: train must be a TrainConfig, got {type(self.train).__name__}")
        if not isinstance(self.settings, Settings):
            raise ConfigError(f"experiment {self.name!r}: settings must be a Settings dataclass, got "
                              f"{type(self.settings).__name__}")
        self.settings.check_train(self.train)

    def to_dict(self) -> dict[str, Any]:
        """The resolved values `--show` prints: train (optimizer included), settings, sweep."""
        return {"train": self.train.to_dict(), "settings": self.settings.to_dict(),
                "sweep": None if self.sweep is None else dataclasses.asdict(self.sweep)}


# ----------------------------------------------------------------------------------------------------
# Overrides


_TRAIN_FIELDS = tuple(f.name for f in dataclasses.fields(TrainConfig) if f.name != "optimizer")


def _path(experiment: Experiment, item: str, key: str) -> tuple[str, ...]:
    """The override key as a path into the experiment (the short forms expanded), or the ConfigError
    the key deserves."""
    parts = tuple(key.split("."))
    settings = sorted(f.name for f in dataclasses.fields(experiment.settings))
    head = parts[0]
    if head == "optimizer":
        parts = ("train",) + parts
    elif len(parts) == 1 and head in _TRAIN_FIELDS:
        parts = ("train", head)
    elif len(parts) == 1 and head in settings:
        parts = ("settings", head)
    elif head not in ("train", "settings", "sweep") or len(parts) == 1:
        raise ConfigError(f"override {item!r}: unknown key {key!r}; TrainConfig fields: {sorted(_TRAIN_FIELDS)}, "
                          f"'optimizer.<field>', 'sweep.seeds' / 'sweep.learning_rates', settings: {settings}")
    if parts[0] == "settings" and parts[1] not in settings:
        raise ConfigError(f"override {item!r}: experiment {experiment.name!r} has no setting {parts[1]!r} "
                          f"(settings: {settings})")
    if parts[0] == "sweep" and (len(parts) != 2 or parts[1] not in ("seeds", "learning_rates")):
        raise ConfigError(f"override {item!r}: a sweep has seeds and learning_rates")
    return parts


def apply_overrides(experiment: Experiment, items: Sequence[str] = ()) -> Experiment:
    """The experiment with the ``key=value`` items applied (the module docstring's keys), rebuilt once:
    the settings' and the TrainConfig's checks see every change together."""
    changes: dict[tuple[str, ...], Any] = {}
    for item in items:
        key, text = O.split_assignment(item)
        path = _path(experiment, item, key)
        # the settings' own class is the one whose fields the path names
        root = {"train": TrainConfig, "settings": type(experiment.settings), "sweep": Sweep}[path[0]]
        tp, why = O.resolve(root, path[1:], item, prefix=path[0])
        changes[path] = O.parse(text, tp, key, why)
    train = experiment.train
    train = dataclasses.replace(train, optimizer=train.optimizer_config())
    changes.setdefault(("train", "optimizer", "iters"), changes.get(("train", "iters"), train.iters))
    return O.replace_paths(dataclasses.replace(experiment, train=train), changes)


def show_settings(settings: Settings, config: Settings | None = None) -> list[str]:
    """`--show`'s lines of the settings: ``name: type = value`` (and the config's own value where an
    override changed it; config: the settings before the overrides), then the setting's one-line doc."""
    out = [f"settings ({type(settings).__name__}; --override settings.NAME=VALUE):"]
    for name, tp, doc in settings.describe():
        value = getattr(settings, name)
        changed = "" if config is None or getattr(config, name) == value else \
            f"   (overridden; the config's: {getattr(config, name)!r})"
        out += [f"  {name}: {tp} = {value!r}{changed}", f"      {doc}"]
    return out
