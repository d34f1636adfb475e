"""Data parallelism over every device: one `Mesh`, batches sharded with `NamedSharding`, params replicated.

The train loop compiles one `jax.jit` program whose inputs carry shardings: the batch is split along
its leading (batch) axis over the mesh axis `data`, parameters and optimizer state are replicated, and
XLA inserts the gradient all-reduce itself. No `pmap`, no per-device Python code.

Multi-host (several processes, e.g. one per GPU host or a TPU pod slice): call
`initialize_distributed()` first thing in every process. It runs `jax.distributed.initialize` only when
the run is really distributed (explicit arguments, or the coordinator environment variables
`JAX_COORDINATOR_ADDRESS` / `JAX_NUM_PROCESSES` / `JAX_PROCESS_ID`, or a cluster JAX detects itself
such as SLURM or a Cloud TPU pod) and is a no-op on one host. `jax.devices()` then lists the devices of
all processes, `data_mesh()` spans them, and `shard_batch` builds a global array from the global host
batch that every process computes identically (the data order is a function of (seed, epoch) only),
each process placing only the rows of its own devices. Checked by tests/test_train_multihost.py: two
processes x 2 CPU devices (gloo collectives, JAX's CPU default) give the losses of one process with 4
devices (max |diff| 3e-8), with one checkpoint and one log written.

Compatibility helpers: `shard_map` (the current `jax.shard_map`, falling back to the deprecated
`jax.experimental.shard_map` on old JAX) and `pmap_train_step` for code that still wants `jax.pmap`.
Meshes are built with `AxisType.Auto` axes: `jax.make_mesh` defaults to Explicit axes since JAX 0.7,
under which an unsharded host array passed to a sharded computation is an error.
"""
from __future__ import annotations

import os
from typing import Any, Callable, Sequence

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from imaginejax.errors import ConfigError

DATA_AXIS = "data"

_COORDINATOR_ENV = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


def initialize_distributed(coordinator_address: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None, *, auto_detect: bool = False) -> bool:
    """Start `jax.distributed` for a multi-host run; returns True when it was (or already is) running.

    Call before any other JAX call. With no arguments it reads `JAX_COORDINATOR_ADDRESS`,
    `JAX_NUM_PROCESSES` and `JAX_PROCESS_ID`; when none is set (and `auto_detect` is False) this is a
    single-host run and nothing happens. `auto_detect=True` lets `jax.distributed.initialize()` find the
    cluster itself (SLURM, Open MPI, Cloud TPU).
    """
    if jax.distributed.is_initialized():
        return True
    env = {k: os.environ.get(k) for k in _COORDINATOR_ENV}
    coordinator_address = coordinator_address or env["JAX_COORDINATOR_ADDRESS"]
    if num_processes is None and env["JAX_NUM_PROCESSES"]:
        num_processes = _env_int("JAX_NUM_PROCESSES", env["JAX_NUM_PROCESSES"])
    if process_id is None and env["JAX_PROCESS_ID"]:
        process_id = _env_int("JAX_PROCESS_ID", env["JAX_PROCESS_ID"])
    explicit = coordinator_address is not None or num_processes is not None or process_id is not None
    if not explicit and not auto_detect:
        return False
    if explicit and (coordinator_address is None or num_processes is None or process_id is None):
        raise ConfigError(
            "multi-host training needs all of coordinator_address, num_processes and process_id "
            f"(or the environment variables {', '.join(_COORDINATOR_ENV)}); got "
            f"coordinator_address={coordinator_address!r}, num_processes={num_processes!r}, "
            f"process_id={process_id!r}")
    if explicit and num_processes == 1:
        return False
    if explicit:
        jax.distributed.initialize(coordinator_address=coordinator_address, num_processes=num_processes,
                                   process_id=process_id)
    else:
        jax.distributed.initialize()
    return True


def _env_int(name: str, value: str) -> int:
    try:
        return int(value)
    except ValueError:
        raise ConfigError(f"environment variable {name} must be an integer, got {value!r}") from None


def data_mesh(devices: Sequence[jax.Device] | int | None = None) -> Mesh:
    """A 1-D `Mesh` with axis `data` over `devices` (default: every device of every process).

    An int n takes the first n devices (e.g. `data_mesh(1)` for a single-device reference run).
    """
    all_devices = jax.devices()
    if devices is None:
        chosen = all_devices
    elif isinstance(devices, int) and not isinstance(devices, bool):
        if not 1 <= devices <= len(all_devices):
            raise ConfigError(f"data_mesh: asked for {devices} devices, {len(all_devices)} available")
        chosen = all_devices[:devices]
    else:
        chosen = list(devices)
        if not chosen:
            raise ConfigError("data_mesh: empty device list")
    return Mesh(np.asarray(chosen, dtype=object), (DATA_AXIS,),
                axis_types=(jax.sharding.AxisType.Auto,))


def data_size(mesh: Mesh) -> int:
    """Number of devices the batch is split over."""
    return int(mesh.shape[DATA_AXIS])


def batch_sharding(mesh: Mesh, leading_axes: int = 0) -> NamedSharding:
    """Sharding of a batch leaf: axis `leading_axes` (0, or 1 when a sweep axis comes first) split over
    `data`, every other axis whole."""
    return NamedSharding(mesh, P(*([None] * leading_axes), DATA_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    """Sharding of parameters, optimizer state and rng keys: a full copy on every device."""
    return NamedSharding(mesh, P())


def check_batch_divisible(batch: Any, mesh: Mesh, leading_axes: int = 0, what: str = "batch") -> int:
    """The batch size (axis `leading_axes` of every leaf); raises ConfigError when leaves disagree or
    the size is not a multiple of the mesh's data axis."""
    n = data_size(mesh)
    sizes = set()
    for path, leaf in jax.tree_util.tree_flatten_with_path(batch)[0]:
        shape = np.shape(leaf)
        if len(shape) <= leading_axes:
            raise ConfigError(f"{what} leaf {jax.tree_util.keystr(path)} has shape {shape}: no batch axis "
                              f"{leading_axes} to shard")
        sizes.add(shape[leading_axes])
    if len(sizes) > 1:
        raise ConfigError(f"{what} leaves disagree on the batch size (axis {leading_axes}): {sorted(sizes)}")
    if not sizes:
        raise ConfigError(f"{what} has no array leaves")
    size = sizes.pop()
    if size % n:
        raise ConfigError(f"{what} size {size} is not divisible by the {n} devices of the mesh; use a batch "
                          f"size that is a multiple of {n}")
    return size


def shard_batch(batch: Any, mesh: Mesh, leading_axes: int = 0) -> Any:
    """Put a host batch (the same global batch on every process) on the mesh, split along the batch axis.

    On one process this is `jax.device_put` with the batch sharding; with several processes each one
    builds the global array from its own devices' rows (`jax.make_array_from_callback`).
    """
    check_batch_divisible(batch, mesh, leading_axes)
    sharding = batch_sharding(mesh, leading_axes)
    if jax.process_count() == 1:
        return jax.device_put(batch, sharding)

    def put(leaf):
        host = np.asarray(leaf)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(put, batch)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Put a tree on every device of the mesh (params, optimizer state)."""
    sharding = replicated(mesh)
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def put(leaf):
        host = np.asarray(leaf)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(put, tree)


def to_host(tree: Any) -> Any:
    """Numpy copies of a tree on every process: a replicated array from this process's own copy (no
    communication), a sharded multi-process array gathered from all processes."""
    def get(leaf):
        if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
            if leaf.sharding.is_fully_replicated:
                return np.asarray(leaf.addressable_data(0))
            return np.asarray(multihost_utils.process_allgather(leaf, tiled=True))
        return np.asarray(leaf)

    return jax.tree.map(get, tree)


def shard_map(f: Callable, *, mesh: Mesh, in_specs, out_specs, **kwargs) -> Callable:
    """`jax.shard_map` (JAX >= 0.7); on older JAX the experimental one, which had the same arguments.

    Gradients inside: with the default `check_vma`, a replicated (`P()`) parameter is device-invariant
    and the transpose of its implicit broadcast sums the gradient over the axis, so take the mean on the
    loss (`jax.grad(lambda p: lax.pmean(local_loss(p), 'data'))`), not a `pmean` of the gradient (which
    would give n times the mean); see tests/test_train_parallel.py.
    """
    if hasattr(jax, "shard_map"):
        return jax.shard_map(f, mesh=mesh, in_specs=in_specs, out_specs=out_specs, **kwargs)
    from jax.experimental.shard_map import shard_map as legacy  # pragma: no cover - old JAX only

    return legacy(f, mesh=mesh, in_specs=in_specs, out_specs=out_specs, **kwargs)


def pmap_train_step(step: Callable, axis_name: str = DATA_AXIS) -> Callable:
    """Compatibility path: `jax.pmap(step, axis_name)` with state replicated per device (leading device
    axis on every input). `step` must `lax.pmean` its gradients over `axis_name` itself. New code uses
    the jit + NamedSharding path of the train loop; `jax.pmap` is a wrapper over it since JAX 0.10."""
    return jax.pmap(step, axis_name=axis_name)


def split_for_pmap(batch: Any, num_devices: int) -> Any:
    """Host batch (B, ...) -> (num_devices, B / num_devices, ...) for `pmap_train_step`."""
    def split(leaf):
        leaf = np.asarray(leaf)
        if leaf.shape[0] % num_devices:
            raise ConfigError(f"batch size {leaf.shape[0]} is not divisible by {num_devices} devices")
        return leaf.reshape((num_devices, leaf.shape[0] // num_devices) + leaf.shape[1:])

    return jax.tree.map(split, batch)
