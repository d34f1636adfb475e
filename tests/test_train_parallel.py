"""imaginejax.parallel: the mesh, batch sharding, multi-host guard, shard_map / pmap compatibility paths."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

from imaginejax import parallel
from imaginejax.errors import ConfigError
from imaginejax.train import toy


@pytest.fixture(scope="module")
def batch_and_params():
    data = toy.toy_batches([e for e in toy.toy_examples(64, seed=3) if len(e["x"]) <= 4], 8)
    return data.batch(0, 1), toy.init_toy(jax.random.key(0))


def full_grad(params, batch):
    loss = lambda p, b: toy.toy_loss(p, b, jax.random.key(0), dropout=0.0)[0]  # noqa: E731
    return jax.jit(jax.grad(loss))(params, batch)


def test_mesh_over_all_devices():
    mesh = parallel.data_mesh()
    assert mesh.axis_names == ("data",) and parallel.data_size(mesh) == len(jax.devices()) == 4
    assert mesh.axis_types == (jax.sharding.AxisType.Auto,)
    assert parallel.data_size(parallel.data_mesh(1)) == 1
    assert parallel.data_size(parallel.data_mesh(jax.devices()[:2])) == 2
    with pytest.raises(ConfigError, match="asked for 5 devices, 4 available"):
        parallel.data_mesh(5)
    with pytest.raises(ConfigError, match="empty"):
        parallel.data_mesh([])


def test_replicate_and_to_host(batch_and_params):
    _, params = batch_and_params
    mesh = parallel.data_mesh()
    rep = parallel.replicate(params, mesh)
    for leaf in jax.tree.leaves(rep):
        assert leaf.sharding.is_fully_replicated and len(leaf.addressable_shards) == 4
    back = parallel.to_host(rep)
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(params)):
        assert isinstance(a, np.ndarray)
        np.testing.assert_array_equal(a, np.asarray(b))
    sweep_batch = parallel.shard_batch({"x": np.zeros((3, 8, 2))}, mesh, leading_axes=1)
    assert sweep_batch["x"].sharding.spec == P(None, "data")


def test_distributed_is_a_no_op_on_one_host(monkeypatch):
    for name in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        monkeypatch.delenv(name, raising=False)
    assert parallel.initialize_distributed() is False
    assert parallel.initialize_distributed(num_processes=1, process_id=0, coordinator_address="localhost:1") is False
    monkeypatch.setenv("JAX_NUM_PROCESSES", "2")
    with pytest.raises(ConfigError, match="needs all of coordinator_address, num_processes and process_id"):
        parallel.initialize_distributed()
    monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
    with pytest.raises(ConfigError, match="JAX_NUM_PROCESSES must be an integer"):
        parallel.initialize_distributed()
    assert jax.process_count() == 1


def test_shard_map_with_pmean_matches_the_full_batch_gradient(batch_and_params):
    batch, params = batch_and_params
    mesh = parallel.data_mesh()

    def per_device(p, b):
        # With shard_map's default check_vma the replicated params are device-invariant and the gradient's
        # transpose of their broadcast already sums over devices, so the mean is taken on the loss: the
        # pmean over equal shards of the per-shard mean is the full-batch mean.
        return jax.grad(lambda p: jax.lax.pmean(toy.toy_loss(p, b, jax.random.key(0), dropout=0.0)[0],
                                                 parallel.DATA_AXIS))(p)

    f = jax.jit(parallel.shard_map(per_device, mesh=mesh, in_specs=(P(), P(parallel.DATA_AXIS)), out_specs=P()))
    grads = f(parallel.replicate(params, mesh), parallel.shard_batch(batch, mesh))
    # the alignment term is a mean over the batch too, so every term averages the same way
    for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(full_grad(params, batch))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)


def test_pmap_compatibility_path(batch_and_params):
    batch, params = batch_and_params
    n = len(jax.devices())

    def step(p, b):
        g = jax.grad(lambda p: toy.toy_loss(p, b, jax.random.key(0), dropout=0.0)[0])(p)
        return jax.lax.pmean(g, parallel.DATA_AXIS)

    stacked = jax.tree.map(lambda x: jnp.stack([x] * n), params)
    grads = parallel.pmap_train_step(step)(stacked, parallel.split_for_pmap(batch, n))
    for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(full_grad(params, batch))):
        for d in range(n):
            np.testing.assert_allclose(np.asarray(a[d]), np.asarray(b), rtol=1e-5, atol=1e-7)
    with pytest.raises(ConfigError, match="not divisible by 4 devices"):
        parallel.split_for_pmap({"x": np.zeros((6, 2))}, n)
