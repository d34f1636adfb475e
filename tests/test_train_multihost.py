"""Multi-host: two processes x 2 CPU devices under jax.distributed train the same config as one process
with 4 devices, to the same losses; both processes see the same numbers and one checkpoint is written."""
import json
import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from imaginejax.optim.three_stage import ThreeStageConfig
from imaginejax.train import loop, toy

SCRIPT = textwrap.dedent("""
    import json, sys
    import jax
    from imaginejax import parallel
    assert parallel.initialize_distributed() is True   # from JAX_COORDINATOR_ADDRESS / _NUM_PROCESSES / _PROCESS_ID
    from imaginejax.optim.three_stage import ThreeStageConfig
    from imaginejax.train import loop, toy
    assert (jax.process_count(), len(jax.devices()), len(jax.local_devices())) == (2, 4, 2)
    cfg = loop.TrainConfig(iters=8, batch_size=8, optimizer=ThreeStageConfig(iters=8, lr=1e-2), log_every=4,
                           checkpoint_every=4, progress=False, tensorboard=False)
    r = loop.train(cfg, loss_fn=toy.toy_loss, data=toy.toy_batches(toy.toy_examples(32, seed=11), 8),
                   init_params=toy.init_toy, workdir=sys.argv[1])
    print("LOSSES", json.dumps(r.losses), flush=True)
""")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # two fresh processes, each compiling the step
def test_two_processes_match_one_process(tmp_path):
    script = tmp_path / "worker.py"
    script.write_text(SCRIPT)
    port = free_port()
    procs = []
    for pid in range(2):
        env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu",
                   JAX_COORDINATOR_ADDRESS=f"localhost:{port}", JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(pid))
        procs.append(subprocess.Popen([sys.executable, str(script), str(tmp_path / "run")], env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    outs = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=400)
            assert p.returncode == 0, err[-3000:]
            outs.append(out)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    losses = []
    for out in outs:
        line = [ln for ln in out.splitlines() if ln.startswith("LOSSES ")][-1]
        losses.append({int(k): v for k, v in json.loads(line[len("LOSSES "):]).items()})
    assert losses[0] == losses[1]
    cfg = loop.TrainConfig(iters=8, batch_size=8, optimizer=ThreeStageConfig(iters=8, lr=1e-2), log_every=4,
                           checkpoint_every=4, progress=False, tensorboard=False)
    single = loop.train(cfg, loss_fn=toy.toy_loss, data=toy.toy_batches(toy.toy_examples(32, seed=11), 8),
                        init_params=toy.init_toy, workdir=tmp_path / "single")
    np.testing.assert_allclose([losses[0][i] for i in range(1, 9)], [single.losses[i] for i in range(1, 9)],
                               rtol=0, atol=1e-5)
    assert sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir() if p.name.isdigit()) == ["8"]
    # only process 0 writes the log
    records = [json.loads(ln) for ln in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in records] == [4, 8]
