"""The one train loop of imaginejax: data-parallel on a device mesh, resumable bit-for-bit.

    result = train(config, loss_fn=..., data=..., init_params=..., workdir=..., eval_fn=...)

What one iteration does (iterations count from 1, as the original's `idx + 1`):
  1. the host builds batch `iteration` from the data order of (seed, epoch) (`BucketedBatches`: episodes
     grouped into a few padded shape buckets, so the step compiles once per bucket);
  2. the batch goes on the mesh split along its batch axis (`imaginejax.parallel.shard_batch`);
     parameters, optimizer state and the `device_inputs` (e.g. the view features and navigation graphs
     of the environment, put on the devices once) are replicated;
  3. one `jax.jit` program: rng = fold_in(key(seed), iteration); params cast to the compute dtype
     (float32, or bfloat16 with float32 master weights, float32 gradients and float32 optimizer);
     `loss, metrics = loss_fn(params, batch, rng[, device_inputs])`; gradient; optimizer update
     (default: the three-stage AdamW of `imaginejax.optim.three_stage`, stage read from its state).
     XLA inserts the gradient all-reduce over the mesh;
  4. the host reads the loss of the previous iteration (one step behind, so the device never waits for
     the host) and stops with `NonFiniteLossError` naming the iteration and the loss term at the first
     NaN / Inf; logs every `log_every`; validates through `eval_fn` every `eval_every`; saves an Orbax
     checkpoint every `checkpoint_every` and after every validation (keeping the latest and the best by
     val_unseen SR + SPL).

Everything that decides the numbers is a function of (seed, iteration) or (seed, epoch), and the
checkpoint holds the full train state, so a run killed at any point and resumed from its latest
checkpoint ends with parameters bit-identical to an uninterrupted run (tests/test_train_resume.py).

Sweeps (`sweep=Sweep(seeds=(0, 1, 2))` or `learning_rates=...`) train several members of the same
config at once: the train state gets a leading member axis and the step is `jax.vmap`ped over it, all
members sharing each batch (so a step keeps one shape per bucket). A seed member has its own
initialisation and dropout rng, and reads the data in the order of `data_seed` (default: the config's
seed), so it equals a single run with `seed=member, data_seed=config's`; a learning-rate member scales the
optimizer's update by lr / config lr, which is exact for AdamW in real arithmetic (the update, weight
decay included, is linear in the learning rate) and agrees with a separate run at that rate to float32
rounding. Results are reported as mean ± std over members.

Multi-host: call `imaginejax.parallel.initialize_distributed()` first in every process (the train CLI
does); the mesh then spans all processes' devices, every process builds the same global host batch and
places its own rows, only process 0 writes the logs, and Orbax writes one checkpoint cooperatively
(tests/test_train_multihost.py: 2 processes x 2 CPU devices = 1 process x 4 devices).
"""
from __future__ import annotations

import dataclasses
import functools
import inspect
import json
import math
import os
import pathlib
import shutil
import signal
import threading
import time
from typing import Any, Callable, Hashable, Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from imaginejax import parallel
from imaginejax.checkpoint import load_model
from imaginejax.eval.evaluator import parse_predictions
from imaginejax.errors import CheckpointError, ConfigError, ImagineJaxError
from imaginejax.optim.three_stage import (
    IMAGINATION_MLP, IMAGINATION_TYPE_EMBEDDING, ThreeStageConfig, effective_learning_rates,
    parameter_names, three_stage_adamw)
from imaginejax.train.checkpointing import TrainCheckpoints, flat_metrics, validation_score
from imaginejax.train.metrics_log import MetricsLogger, Progress

COMPUTE_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


# The exit status of a run stopped by SIGTERM / SIGINT after writing its checkpoint (EX_TEMPFAIL: "try
# again": a scheduler that requeues on it resumes the run bit-identically).
PREEMPTED_EXIT_STATUS = 75


class Preempted(ImagineJaxError):
    """SIGTERM / SIGINT: the run finished its step, wrote a checkpoint and stopped (resume it as it was)."""

    exit_status = PREEMPTED_EXIT_STATUS
    prefix = "stopped"

    def __init__(self, message: str, iteration: int, signal_name: str):
        super().__init__(message)
        self.iteration = iteration
        self.signal_name = signal_name


class NonFiniteLossError(ImagineJaxError, FloatingPointError):
    """The loss (or one of its terms) became NaN / Inf; the message names the iteration and the term."""

    def __init__(self, message: str, iteration: int, term: str):
        super().__init__(message)
        self.iteration = iteration
        self.term = term


# ----------------------------------------------------------------------------------------------------
# Configuration


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """What a run does. Fields marked (*) decide the numbers; a resume refuses a checkpoint written with
    other values for them.

    iters (*): training iterations. batch_size (*): episodes per iteration (global, over all devices;
    a multiple of the device count). seed (*): initialisation, dropout rng and (unless data_seed is set)
    data order. data_seed (*): the data order's seed (None: seed); sweep members share it.
    compute_dtype (*): 'float32' or 'bfloat16' (forward/backward in bf16, master weights, gradients and
    optimizer in float32). optimizer (*): the three-stage schedule (default ThreeStageConfig(iters=iters)).
    log_every: train records (means over the window). eval_every: validation period (0: only at the
    end when an eval_fn is given). checkpoint_every: checkpoint period (also after each validation and
    at the end). keep_latest / keep_best: retention. best_split / best_metrics: the validation score the
    best checkpoint is chosen by (the sum of the metrics, DUET-Imagine: val_unseen sr + spl).
    """

    iters: int
    batch_size: int
    seed: int = 0
    data_seed: int | None = None
    compute_dtype: str = "float32"
    optimizer: ThreeStageConfig | None = None
    log_every: int = 100
    eval_every: int = 0
    checkpoint_every: int = 1000
    keep_latest: int = 1
    keep_best: int = 1
    best_split: str = "val_unseen"
    best_metrics: tuple[str, ...] = ("sr", "spl")
    async_checkpoints: bool = True
    tensorboard: bool = True
    progress: bool = True

    def __post_init__(self):
        for name in ("iters", "batch_size", "log_every", "checkpoint_every", "keep_latest"):
            _check_int(name, getattr(self, name), minimum=1)
        for name in ("eval_every", "keep_best", "seed"):
            _check_int(name, getattr(self, name), minimum=0)
        if self.data_seed is not None:
            _check_int("data_seed", self.data_seed, minimum=0)
        if self.compute_dtype not in COMPUTE_DTYPES:
            raise ConfigError(f"TrainConfig.compute_dtype must be one of {sorted(COMPUTE_DTYPES)}, "
                              f"got {self.compute_dtype!r}")
        if self.optimizer is not None:
            if not isinstance(self.optimizer, ThreeStageConfig):
                raise ConfigError(f"TrainConfig.optimizer must be a ThreeStageConfig, got "
                                  f"{type(self.optimizer).__name__}")
            if self.optimizer.iters != self.iters:
                raise ConfigError(f"TrainConfig.iters={self.iters} but optimizer.iters={self.optimizer.iters}: "
                                  "the three-stage schedule must span the run")
        if not isinstance(self.best_metrics, tuple) or not self.best_metrics:
            raise ConfigError(f"TrainConfig.best_metrics must be a non-empty tuple, got {self.best_metrics!r}")

    def optimizer_config(self) -> ThreeStageConfig:
        return self.optimizer if self.optimizer is not None else ThreeStageConfig(iters=self.iters)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["optimizer"] = dataclasses.asdict(self.optimizer_config())
        d["best_metrics"] = list(self.best_metrics)
        d["optimizer"]["never_trained_patterns"] = list(d["optimizer"]["never_trained_patterns"])
        return d


# The fields whose values decide the trajectory of the parameters.
TRAJECTORY_FIELDS = ("iters", "batch_size", "seed", "data_seed", "compute_dtype", "optimizer")
# Fields that change only how a run shows its progress or when its writes finish, never what it computes,
# logs or keeps: a resume may change them. Every other field (and every setting) must stay as recorded.
DISPLAY_FIELDS = ("progress", "tensorboard", "async_checkpoints")


def _check_int(name, value, minimum):
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"TrainConfig.{name} must be an int >= {minimum}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class Sweep:
    """Members trained at once with `vmap`: `seeds` and/or `learning_rates` (same length when both;
    member i = (seeds[i], learning_rates[i]); a missing one takes the config's value)."""

    seeds: tuple[int, ...] | None = None
    learning_rates: tuple[float, ...] | None = None

    def members(self, config: TrainConfig) -> list[tuple[int, float]]:
        seeds, lrs = self.seeds, self.learning_rates
        if seeds is None and lrs is None:
            raise ConfigError("Sweep needs seeds or learning_rates")
        if seeds is not None and lrs is not None and len(seeds) != len(lrs):
            raise ConfigError(f"Sweep: {len(seeds)} seeds but {len(lrs)} learning rates (members pair them)")
        n = len(seeds) if seeds is not None else len(lrs)
        if n < 1:
            raise ConfigError("Sweep needs at least one member")
        base_lr = config.optimizer_config().lr
        seeds = tuple(seeds) if seeds is not None else (config.seed,) * n
        lrs = tuple(lrs) if lrs is not None else (base_lr,) * n
        for s in seeds:
            _check_int("sweep seed", s, minimum=0)
        for lr in lrs:
            if not (isinstance(lr, (int, float)) and lr > 0 and math.isfinite(lr)):
                raise ConfigError(f"Sweep learning rates must be positive finite floats, got {lr!r}")
        return list(zip(seeds, (float(lr) for lr in lrs)))


# ----------------------------------------------------------------------------------------------------
# Data: a deterministic order from (seed, epoch), batches grouped into shape buckets


class BucketedBatches:
    """Batches of `batch_size` examples, each from a single shape bucket, in an order fixed by (seed, epoch).

    Epoch e: the examples are permuted with `np.random.default_rng([seed, e])`; each bucket's examples
    (in permuted order) are cut into batches; a bucket's last, partial batch is completed with that
    bucket's first examples of the epoch (the original's environment also wraps around instead of
    emitting a short batch), so every batch has the full size and no example is skipped; then the
    batches of all buckets are shuffled with the same generator. The number of batches per epoch,
    sum over buckets of ceil(n_bucket / batch_size), does not depend on the seed, so iteration i is
    batch (i - 1) % n of epoch (i - 1) // n and any iteration's batch is found without replaying.

    `make_batch(indices) -> pytree of host arrays` pads to the bucket's shapes (e.g.
    `imaginejax.agents.batching`); `bucket_of(index) -> hashable` (default: one bucket).
    """

    def __init__(self, num_examples: int, batch_size: int, make_batch: Callable[[np.ndarray], Any], *,
                 bucket_of: Callable[[int], Hashable] | None = None):
        _check_int("num_examples", num_examples, minimum=1)
        _check_int("batch_size", batch_size, minimum=1)
        self.num_examples = num_examples
        self.batch_size = batch_size
        self.make_batch = make_batch
        keys = [bucket_of(i) for i in range(num_examples)] if bucket_of is not None else [0] * num_examples
        self._bucket_ids = {}
        self._bucket = np.asarray([self._bucket_ids.setdefault(k, len(self._bucket_ids)) for k in keys])
        counts = np.bincount(self._bucket, minlength=len(self._bucket_ids))
        self.batches_per_epoch = int(sum(-(-int(c) // batch_size) for c in counts))
        self._cache: dict[tuple[int, int], list[np.ndarray]] = {}

    @property
    def buckets(self) -> list[Hashable]:
        return list(self._bucket_ids)

    def epoch_plan(self, seed: int, epoch: int) -> list[np.ndarray]:
        """The example indices of every batch of an epoch, in order."""
        key = (seed, epoch)
        if key not in self._cache:
            rng = np.random.default_rng([seed, epoch])
            order = rng.permutation(self.num_examples)
            batches = []
            for b in range(len(self._bucket_ids)):
                members = order[self._bucket[order] == b]
                n = -(-len(members) // self.batch_size) * self.batch_size
                filled = np.resize(members, n)  # repeats the bucket's first examples
                batches.extend(filled.reshape(-1, self.batch_size))
            batches = [batches[i] for i in rng.permutation(len(batches))]
            if len(self._cache) > 4:
                self._cache.pop(next(iter(self._cache)))
            self._cache[key] = batches
        return self._cache[key]

    def indices(self, seed: int, iteration: int) -> np.ndarray:
        epoch, position = divmod(iteration - 1, self.batches_per_epoch)
        return self.epoch_plan(seed, epoch)[position]

    def batch(self, seed: int, iteration: int) -> Any:
        return self.make_batch(self.indices(seed, iteration))


# ----------------------------------------------------------------------------------------------------
# Parameters


def initial_params(rng: jax.Array, init_fn: Callable[[jax.Array], Any], pretrained: Any = None, *,
                   new_prefixes: Sequence[str] = (IMAGINATION_MLP, IMAGINATION_TYPE_EMBEDDING)) -> tuple[Any, list[str]]:
    """Random parameters from `init_fn(rng)` (DUET: N(0, 0.02) weights, zero biases, unit LayerNorms),
    with every leaf present in `pretrained` (a params tree, or a directory written by
    `imaginejax.checkpoint.save_model`, e.g. a converted DUET checkpoint) taken from it.

    Leaves the checkpoint lacks keep their random init only under `new_prefixes` (the parts VLN-Imagine
    adds; a baseline DUET checkpoint has none of them); any other missing leaf, any extra leaf and any
    shape mismatch is a CheckpointError. Returns (params, names of the leaves left at their random init).
    """
    params = init_fn(rng)
    if pretrained is None:
        return params, parameter_names(params)
    where = "pretrained params"
    if isinstance(pretrained, (str, os.PathLike)):
        where = os.fspath(pretrained)
        pretrained, _, _ = load_model(pretrained)
    flat_init = _flat(params)
    flat_pre = _flat(pretrained)
    extra = sorted(set(flat_pre) - set(flat_init))
    if extra:
        raise CheckpointError(f"{where}: {len(extra)} parameter(s) the model does not have: {extra[:10]}")
    fresh, missing = [], []
    for name in flat_init:
        if name not in flat_pre:
            (fresh if any(name == p or name.startswith(p + "/") for p in new_prefixes) else missing).append(name)
    if missing:
        raise CheckpointError(f"{where}: {len(missing)} parameter(s) missing (only {list(new_prefixes)} may be "
                              f"newly initialised): {missing[:10]}")
    bad = [f"{n} {np.shape(flat_pre[n])} vs {np.shape(flat_init[n])}" for n in flat_pre
           if np.shape(flat_pre[n]) != np.shape(flat_init[n])]
    if bad:
        raise CheckpointError(f"{where}: shape mismatch for {len(bad)} parameter(s): {bad[:10]}")
    names = parameter_names(params)
    leaves = [jnp.asarray(flat_pre[n], dtype=jnp.asarray(flat_init[n]).dtype) if n in flat_pre else flat_init[n]
              for n in names]
    return jax.tree.unflatten(jax.tree.structure(params), leaves), fresh


def _flat(tree) -> dict[str, Any]:
    return dict(zip(parameter_names(tree), jax.tree.leaves(tree)))


def cast_floating(tree: Any, dtype) -> Any:
    """Floating-point leaves to `dtype`; integer / bool leaves unchanged."""
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(jnp.result_type(x), jnp.floating) else x, tree)


# ----------------------------------------------------------------------------------------------------
# The compiled step


class TrainState(NamedTuple):
    """Everything a resume needs: `iteration` = iterations completed (int32)."""

    iteration: jax.Array
    params: Any
    opt_state: Any


def iteration_rng(seed, iteration) -> jax.Array:
    """The rng of a 1-based iteration: fold_in(key(seed), iteration) (iteration 0 is the initialisation)."""
    return jax.random.fold_in(jax.random.key(seed), iteration)


def make_train_step(loss_fn: Callable, optimizer: optax.GradientTransformation, *,
                    compute_dtype: str = "float32", with_device_inputs: bool = False,
                    scale_updates: bool = False) -> Callable:
    """step(state, batch, seed[, device_inputs][, lr_ratio]) -> (state, loss, metrics), un-jitted.

    The forward/backward runs on params (and floating batch leaves) cast to `compute_dtype`; the cast's
    transpose returns float32 gradients to the float32 master params, and the optimizer runs in float32.
    """
    dtype = COMPUTE_DTYPES[compute_dtype]

    def step(state: TrainState, batch, seed, *rest):
        rest = list(rest)
        device_inputs = rest.pop(0) if with_device_inputs else None
        lr_ratio = rest.pop(0) if scale_updates else None
        iteration = state.iteration + 1
        rng = iteration_rng(seed, iteration)

        def objective(params):
            p, b = params, batch
            if dtype != jnp.float32:
                p, b = cast_floating(params, dtype), cast_floating(batch, dtype)
            args = (p, b, rng) + ((device_inputs,) if with_device_inputs else ())
            loss, metrics = loss_fn(*args)
            return loss.astype(jnp.float32), metrics

        (loss, metrics), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        if lr_ratio is not None:
            updates = jax.tree.map(lambda u: (u * lr_ratio).astype(u.dtype), updates)
        params = optax.apply_updates(state.params, updates)
        metrics = {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}
        return TrainState(iteration, params, opt_state), loss, metrics

    return step


@functools.lru_cache(maxsize=32)
def default_optimizer(config: ThreeStageConfig) -> optax.GradientTransformation:
    """`three_stage_adamw(config)`, one object per config (so the compiled step is reused)."""
    return three_stage_adamw(config)


@functools.lru_cache(maxsize=32)
def compiled_train_step(loss_fn: Callable, optimizer: optax.GradientTransformation, compute_dtype: str,
                        with_device_inputs: bool, sweep: bool, mesh) -> Callable:
    """The jitted step: batch split over the mesh's `data` axis (a sweep's members share it),
    everything else replicated. Cached, so several runs of one config in a process (a
    resume, a 1-device reference) compile once per shape bucket."""
    step = make_train_step(loss_fn, optimizer, compute_dtype=compute_dtype,
                           with_device_inputs=with_device_inputs, scale_updates=sweep)
    n_extra = int(with_device_inputs) + int(sweep)
    if sweep:
        step = jax.vmap(step, in_axes=(0, None, 0)
                        + ((None,) if with_device_inputs else ()) + (0,))
    rep = parallel.replicated(mesh)
    in_shardings = (rep, parallel.batch_sharding(mesh), rep) + (rep,) * n_extra
    # Donating the state halves its memory on accelerators; XLA:CPU cannot donate (it would only warn).
    donate = (0,) if jax.default_backend() != "cpu" else ()
    return jax.jit(step, in_shardings=in_shardings, out_shardings=(rep, rep, rep), donate_argnums=donate)


# ----------------------------------------------------------------------------------------------------
# The loop


@dataclasses.dataclass
class TrainResult:
    """`state`: final train state (on device); `losses`: {iteration: loss} of the iterations this call
    ran (a float, or one per sweep member); `train_log` / `eval_log`: the records written;
    `members`: [(seed, lr)] of a sweep, else None."""

    state: TrainState
    iteration: int
    losses: dict[int, Any]
    train_log: list[dict]
    eval_log: list[dict]
    best_iteration: int | None
    workdir: pathlib.Path
    members: list[tuple[int, float]] | None = None

    @property
    def params(self):
        return self.state.params

    def member_params(self, m: int):
        return jax.tree.map(lambda x: x[m], self.state.params)

    def summary(self) -> dict[str, str]:
        """'mean ± std' over sweep members of the final window's train metrics and the last validation."""
        out = {}
        if self.train_log:
            last = self.train_log[-1]
            for k, v in last.items():
                if k.endswith("_members"):
                    out[f"train/{k[:-len('_members')]}"] = mean_std(v)
        if self.eval_log:
            last = self.eval_log[-1]
            for k, v in last.items():
                if k.endswith("_members"):
                    out[f"{last['split']}/{k[:-len('_members')]}"] = mean_std(v)
        return out


def mean_std(values: Sequence[float]) -> str:
    """'m ± s' with the population std (ddof 0) over sweep members."""
    a = np.asarray(values, np.float64)
    return f"{a.mean():.4g} ± {a.std():.2g}"


def train(config: TrainConfig, *, loss_fn: Callable, data: BucketedBatches, init_params: Any,
          workdir: str | os.PathLike, eval_fn: Callable | None = None, mesh=None,
          device_inputs: Any = None, optimizer: optax.GradientTransformation | None = None,
          sweep: Sweep | None = None, resume: bool = True, model_meta: Mapping | None = None,
          callback: Callable[[int, TrainState], None] | None = None,
          force_resume_with_changes: bool = False) -> TrainResult:
    """Train (or resume) a run in `workdir`; see the module docstring for one iteration.

    loss_fn(params, batch, rng[, device_inputs]) -> (scalar loss, {term: scalar}); jit-able.
    data: `BucketedBatches` (or anything with `batch(seed, iteration)` giving a host pytree).
    init_params: a params tree, or `init(rng) -> params` called with fold_in(key(seed), 0) (needed for a
        seed sweep to give members their own initialisation; see `initial_params`).
    eval_fn(params, iteration) -> {split: {metric: value}}: validation (float32 master params); an
        eval_fn with keyword parameters ``mesh`` and ``progress`` (the tasks' ``eval_fn``) gets the run's
        mesh, over which it shards the split (train/evaluation.py), and shows a progress bar.
    mesh: default `parallel.data_mesh()` (every device). device_inputs: replicated once on the mesh.
    optimizer: default `three_stage_adamw(config.optimizer_config())`.
    resume: continue from the latest checkpoint in workdir/checkpoints when there is one; the experiment
        must be the one the checkpoint recorded (every TrainConfig field but the display ones, every setting,
        the model config: `resume_changes`), unless force_resume_with_changes, which records the changes
        in workdir/resume_changes.jsonl and goes on.
    SIGTERM / SIGINT (a preempted VM, a scheduler, Ctrl-C): the current iteration finishes, a checkpoint
        is written, and `Preempted` is raised (the command exits with PREEMPTED_EXIT_STATUS = 75); a
        second SIGINT interrupts at once. Free disk space is checked against one checkpoint's size at
        the start and before every save (a CheckpointError before anything is written).
    callback(iteration, state): called after each iteration (tests stop a run from it).
    """
    workdir = pathlib.Path(workdir).absolute()
    mesh = mesh if mesh is not None else parallel.data_mesh()
    opt_config = config.optimizer_config()
    optimizer = optimizer if optimizer is not None else default_optimizer(opt_config)
    members = sweep.members(config) if sweep is not None else None
    seeds = [s for s, _ in members] if members else [config.seed]
    data_seed = config.data_seed if config.data_seed is not None else config.seed
    if config.batch_size % parallel.data_size(mesh):
        raise ConfigError(f"batch_size {config.batch_size} is not divisible by the {parallel.data_size(mesh)} "
                          "devices of the mesh")
    main_process = jax.process_index() == 0
    if eval_fn is not None and {"mesh", "progress"} <= set(inspect.signature(eval_fn).parameters):
        eval_fn = functools.partial(eval_fn, mesh=mesh, progress=config.progress and main_process)

    # -- the compiled step ----------------------------------------------------------------------
    rep = parallel.replicated(mesh)
    extra_args = []
    if device_inputs is not None:
        extra_args.append(parallel.replicate(device_inputs, mesh))
    if members is not None:
        extra_args.append(parallel.replicate(
            np.asarray([lr / opt_config.lr for _, lr in members], np.float32), mesh))
    seed_arg = parallel.replicate(np.asarray(seeds if members else seeds[0], np.uint32), mesh)
    step_fn = compiled_train_step(loss_fn, optimizer, config.compute_dtype, device_inputs is not None,
                                  members is not None, mesh)

    # -- initial or restored state ----------------------------------------------------------------
    def make_state(seed):
        rng = iteration_rng(seed, 0)
        params = init_params(rng) if callable(init_params) else init_params
        params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32) if jnp.issubdtype(jnp.result_type(x), jnp.floating)
                              else jnp.asarray(x), params)
        return TrainState(jnp.zeros([], jnp.int32), params, optimizer.init(params))

    def initial_state():
        if members is None:
            return make_state(seeds[0])
        states = [make_state(s) for s in seeds]
        return jax.tree.map(lambda *xs: jnp.stack(xs), *states)

    checkpoints = TrainCheckpoints(workdir / "checkpoints", keep_latest=config.keep_latest,
                                   keep_best=config.keep_best, async_save=config.async_checkpoints)
    meta_base = {"train_config": config.to_dict(), "model": dict(model_meta or {}),
                 "sweep": [list(m) for m in members] if members else None}
    try:
        latest = checkpoints.latest_iteration() if resume else None
        if latest is None:
            if checkpoints.iterations():
                raise CheckpointError(f"{workdir}/checkpoints already holds checkpoints "
                                      f"{checkpoints.iterations()}; resume or use another workdir")
            state = parallel.replicate(initial_state(), mesh)
        else:
            forced = _check_resumable(checkpoints.restore_meta(latest), meta_base, f"{workdir}/checkpoints/{latest}",
                                      force=force_resume_with_changes)
            if forced and main_process:
                _record_forced_resume(workdir, latest, forced)
            abstract = jax.eval_shape(initial_state)
            abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=rep), abstract)
            state, _ = checkpoints.restore(latest, abstract)
        start = int(parallel.to_host(state.iteration).reshape(-1)[0])
    except BaseException:
        checkpoints.close()
        raise

    # -- the loop -----------------------------------------------------------------------------------
    logger = MetricsLogger(workdir, resume_iteration=start, tensorboard=config.tensorboard, enabled=main_process)
    progress = Progress(config.iters, start, enabled=config.progress and main_process)
    losses: dict[int, Any] = {}
    window: list[tuple[int, np.ndarray, dict]] = []
    train_log, eval_log = [], []
    pending = None

    def finish(item):
        """Host side of an iteration: NaN/Inf check, loss history, progress bar."""
        it, loss, metrics = item
        loss, metrics = parallel.to_host((loss, metrics))  # replicated: this process's copy
        _check_finite(it, loss, metrics, members)
        losses[it] = loss.tolist()
        window.append((it, loss, metrics))
        progress.update(it, loss=float(np.mean(loss)))

    def write_train_record(it):
        # window means (and sweep stds) in float64 over the float32 per-iteration values
        def stacked(name):
            return np.stack([w[2][name] for w in window if name in w[2]]).astype(np.float64)  # (n,) / (n, M)

        record = {"loss": float(np.mean(np.stack([w[1] for w in window]).astype(np.float64)))}
        extra = {}
        names = sorted({k for w in window for k in w[2]})
        for name in names:
            record[name] = float(np.mean(stacked(name)))
        if members is not None:
            per_member = np.mean(np.stack([w[1] for w in window]).astype(np.float64), axis=0)
            record["loss_std"] = float(np.std(per_member))
            extra["loss_members"] = per_member.tolist()
            for name in names:
                per = np.mean(stacked(name), axis=0)
                record[f"{name}_std"] = float(np.std(per))
                extra[f"{name}_members"] = per.tolist()
        for group, lr in effective_learning_rates(opt_config, it).items():
            record[f"lr/{group}"] = lr
        rate = progress.rate()
        extra.update(it_per_s=rate, eta_s=progress.eta())
        train_log.append(logger.log(it, "train", record, **extra))
        window.clear()

    def validate(it):
        if members is None:
            results = eval_fn(state.params, it)
            _check_eval(results, it)
            score = validation_score(results, config.best_split, config.best_metrics)
            for split, values in results.items():
                eval_log.append(logger.log(it, split, values))
            return results, score
        per_member = []
        for m in range(len(members)):
            r = eval_fn(jax.tree.map(lambda x: x[m], state.params), it)
            _check_eval(r, it)
            per_member.append(r)
        results = {}
        for split in per_member[0]:
            values, extra = {}, {}
            for name in per_member[0][split]:
                vals = [float(r[split][name]) for r in per_member]
                values[name], values[f"{name}_std"] = float(np.mean(vals)), float(np.std(vals))
                extra[f"{name}_members"] = vals
            results[split] = values
            eval_log.append(logger.log(it, split, values, **extra))
        scores = [validation_score(r, config.best_split, config.best_metrics) for r in per_member]
        return results, float(np.mean(scores))

    checkpoint_bytes = _tree_bytes(state)
    if main_process:
        _check_disk(workdir, checkpoint_bytes, "at the start")
    stop = _StopRequest()
    try:
        for it in range(start + 1, config.iters + 1):
            batch = parallel.shard_batch(data.batch(data_seed, it), mesh)
            state, loss, metrics = step_fn(state, batch, seed_arg, *extra_args)
            if pending is not None:
                finish(pending)
            pending = (it, loss, metrics)
            last = it == config.iters
            do_eval = eval_fn is not None and (last or (config.eval_every and it % config.eval_every == 0))
            do_log = last or it % config.log_every == 0
            do_save = last or do_eval or it % config.checkpoint_every == 0
            if do_eval or do_log or do_save:
                finish(pending)
                pending = None
            if do_log:
                write_train_record(it)
            eval_results, metrics_for_ckpt = None, None
            if do_eval:
                eval_results, score = validate(it)
                metrics_for_ckpt = flat_metrics(eval_results, score)
            if stop.requested and not do_save:   # preempted: this iteration's state is the checkpoint
                if pending is not None:
                    finish(pending)
                pending, do_save = None, True
            if do_save:
                if main_process:
                    _check_disk(workdir, checkpoint_bytes, f"before the checkpoint of iteration {it}")
                checkpoints.save(it, state, {**meta_base, "iteration": it, "eval": eval_results},
                                 metrics=metrics_for_ckpt)
            if callback is not None:
                callback(it, state)
            if stop.requested and not last:
                checkpoints.wait()
                where = workdir / "checkpoints" / str(it)
                progress.write(f"{stop.requested}: checkpoint of iteration {it} written to {where}")
                raise Preempted(f"{stop.requested} after iteration {it} of {config.iters}: checkpoint written to "
                                f"{where}; the same command resumes the run (exit status {PREEMPTED_EXIT_STATUS})",
                                it, stop.requested)
        if pending is not None:
            finish(pending)
        checkpoints.wait()
        best = checkpoints.best_iteration()
    finally:
        stop.restore()
        checkpoints.close()
        logger.close()
        progress.close()
    return TrainResult(state=state, iteration=int(parallel.to_host(state.iteration).reshape(-1)[0]), losses=losses,
                       train_log=train_log, eval_log=eval_log, best_iteration=best, workdir=workdir,
                       members=members)


class _StopRequest:
    """SIGTERM / SIGINT handlers for the loop (main thread only): the first signal sets ``requested`` (its
    name), the loop stops after the step it is in; a second SIGINT raises KeyboardInterrupt at once."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.requested: str | None = None
        self._previous = {}
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum, frame):
        if self.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.requested = signal.Signals(signum).name

    def restore(self):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}


def _tree_bytes(tree) -> int:
    return int(sum(np.dtype(x.dtype).itemsize * math.prod(x.shape) for x in jax.tree.leaves(tree)))


def _check_disk(workdir: pathlib.Path, checkpoint_bytes: int, when: str) -> None:
    """A checkpoint that cannot fit is refused before a byte is written (Orbax would fail half-way)."""
    free = shutil.disk_usage(workdir).free
    need = int(checkpoint_bytes * 1.05) + (16 << 20)   # the arrays + metadata / temp-dir slack
    if free < need:
        raise CheckpointError(f"{workdir}: {free / 2**20:.0f} MiB free, one checkpoint needs about "
                              f"{need / 2**20:.0f} MiB ({when}); free some space or use another workdir")


def _record_forced_resume(workdir: pathlib.Path, iteration: int, changes: list[str]) -> None:
    line = json.dumps({"time": time.time(), "resumed_from": iteration, "changes": changes})
    with open(workdir / "resume_changes.jsonl", "a", encoding="utf-8") as f:
        f.write(line + "\n")
        f.flush()
        os.fsync(f.fileno())
    print(f"resuming {workdir} from iteration {iteration} WITH CHANGES (recorded in resume_changes.jsonl): "
          + "; ".join(changes))


def _check_finite(it, loss, metrics, members):
    def describe(values):
        values = np.atleast_1d(values)
        bad = np.flatnonzero(~np.isfinite(values))
        if not bad.size:
            return None
        who = f" (sweep member {int(bad[0])}: seed {members[int(bad[0])][0]}, lr {members[int(bad[0])][1]:g})" \
            if members is not None else ""
        return f"{values[bad[0]]}{who}"

    for name in sorted(metrics):
        what = describe(metrics[name])
        if what is not None:
            raise NonFiniteLossError(f"iteration {it}: loss term {name!r} is {what} (total loss "
                                     f"{np.asarray(loss).tolist()}); run stopped", it, name)
    what = describe(loss)
    if what is not None:
        raise NonFiniteLossError(f"iteration {it}: loss term 'loss' (the total) is {what}; run stopped", it, "loss")


def _check_eval(results, it):
    if not isinstance(results, Mapping) or not all(isinstance(v, Mapping) for v in results.values()):
        raise ConfigError(f"iteration {it}: eval_fn must return {{split: {{metric: value}}}}, got "
                          f"{type(results).__name__}")


def resume_changes(meta: Mapping, current: Mapping) -> list[str]:
    """Every difference between the experiment a checkpoint recorded and the one resuming it: each
    TrainConfig field but the DISPLAY_FIELDS, the sweep, and every key of the model meta (the config's
    name, its settings, the model config), as ``key: checkpoint OLD vs now NEW`` (nested keys dotted)."""
    saved_cfg, cfg = meta.get("train_config", {}), current["train_config"]
    diffs = _flat_diff({k: v for k, v in saved_cfg.items() if k not in DISPLAY_FIELDS},
                       {k: v for k, v in cfg.items() if k not in DISPLAY_FIELDS}, "")
    if _jsonish(meta.get("sweep")) != _jsonish(current["sweep"]):
        diffs.append(f"sweep: checkpoint {meta.get('sweep')!r} vs now {current['sweep']!r}")
    diffs += _flat_diff(meta.get("model") or {}, current.get("model") or {}, "")
    return diffs


def _flat_diff(old: Mapping, new: Mapping, prefix: str) -> list[str]:
    out = []
    for k in sorted(set(old) | set(new), key=str):
        a, b = old.get(k, "<absent>"), new.get(k, "<absent>")
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            out += _flat_diff(a, b, f"{prefix}{k}.")
        elif _jsonish(a) != _jsonish(b):
            out.append(f"{prefix}{k}: checkpoint {a!r} vs now {b!r}")
    return out


def _check_resumable(meta: Mapping, current: Mapping, where: str, *, force: bool = False) -> list[str]:
    diffs = resume_changes(meta, current)
    if diffs and not force:
        raise CheckpointError(f"{where}: cannot resume, the run's config changed ({'; '.join(diffs)}); a resumed "
                              "run would not reproduce the uninterrupted one. Use a new workdir (or "
                              "--force-resume-with-changes, recorded in the run's log).")
    return diffs


def _jsonish(x):
    if isinstance(x, Mapping):
        return {str(k): _jsonish(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonish(v) for v in x]
    return x


# ----------------------------------------------------------------------------------------------------
# Validation through the evaluator


def evaluator_eval_fn(predict_fn: Callable[[Any, str], list], evaluators: Mapping[str, Any]) -> Callable:
    """eval_fn from `predict_fn(params, split) -> DUET-format records [{'instr_id', 'trajectory'}]` and
    `{split: R2REvaluator}`: the evaluator's summary (sr, spl, ... x100, as the original prints) per split."""
    def eval_fn(params, iteration):
        out = {}
        for split, evaluator in evaluators.items():
            records = predict_fn(params, split)
            preds = parse_predictions(records, source=f"{split} predictions at iteration {iteration}")
            out[split] = dict(evaluator.evaluate(preds).summary)
        return out

    return eval_fn
