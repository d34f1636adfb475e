"""DUET-Imagine parity with the original PyTorch code on the duet_tiny fixture (every call of every run)."""
import os
import pathlib
import subprocess
import sys

import jax
import numpy as np
import pytest

from imaginejax.checkpoints_convert.duet import import_duet_checkpoint
from imaginejax.testing.duet_fixture import KEY, fixture_num_heads, replay_duet_fixture

REPO = pathlib.Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def duet_tiny(reference_dir):
    return reference_dir / "duet_tiny"


@pytest.fixture(scope="module")
def results(duet_tiny):
    heads = fixture_num_heads(duet_tiny)
    params, _, config = import_duet_checkpoint(duet_tiny / "state_dict.pt", num_heads=heads)
    reverie, _, reverie_config = import_duet_checkpoint(duet_tiny / "state_dict.pt", num_heads=heads,
                                                        og_head_path=duet_tiny / "reverie_og_head.pt")
    # the replay's programs go to the run's compilation cache (conftest), the short ones too, while it
    # runs: the check-fixture commands below replay the same calls in subprocesses and load them
    key = "jax_persistent_cache_min_compile_time_secs"
    before = getattr(jax.config, key)
    jax.config.update(key, 0.0)
    try:
        return replay_duet_fixture(duet_tiny, params, config, reverie=(reverie, reverie_config))
    finally:
        jax.config.update(key, before)


def test_every_recorded_output_is_compared(results, duet_tiny):
    with np.load(duet_tiny / "inputs_outputs.npz") as z:
        outs = {k for k in z.files if KEY.match(k)["kind"] == "out"}
        ce = {k for k in z.files if k.endswith(("nav_ce_sum", "obj_ce_sum"))}
    compared = {r.name for r in results}
    assert outs <= compared, sorted(outs - compared)[:5]
    assert ce <= compared
    # all three runs, with REVERIE object logits and the alignment loss among them
    assert any(n.startswith("reverie.teacher.") and n.endswith("obj_logits") for n in compared)
    assert any(n.endswith("align_with_contrastive_loss.out.loss") for n in compared)


def test_all_outputs_match_within_1e4_with_exact_patterns(results):
    bad = [r.line() for r in results if not r.ok]
    assert not bad, "\n".join(bad)
    assert max(r.max_abs_diff for r in results) <= 1e-4


def test_minus_inf_patterns_are_exercised(results, duet_tiny):
    # The comparison checks -inf positions exactly; make sure the fixture actually has them.
    with np.load(duet_tiny / "inputs_outputs.npz") as z:
        n_inf = sum(int(np.isneginf(z[k]).sum()) for k in z.files if k.endswith("_logits"))
    assert n_inf > 100


def test_noun_phrase_counts_rebuilt_from_python_inputs(results):
    rebuilt = [r for r in results if "from episodes.json" in r.name]
    assert len(rebuilt) >= 2 and all(r.ok for r in rebuilt)


@pytest.mark.slow   # three CLI subprocesses, each importing and compiling (~27 s)
def test_check_fixture_cli_exit_codes(duet_tiny, tmp_path):
    # both commands replay the calls of the results fixture: with every program in the run's
    # compilation cache (conftest), the short ones too, they load them instead of compiling again
    env = dict(os.environ, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    ok = subprocess.run([sys.executable, "-m", "imaginejax.checkpoints_convert", "check-fixture", str(duet_tiny)],
                        capture_output=True, text=True, cwd=REPO, env=env)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "0 failed" in ok.stdout
    # A corrupted recording must make the check fail (non-zero exit, the array named).
    bad = tmp_path / "fixture"
    bad.mkdir()
    for f in duet_tiny.iterdir():
        if f.name != "inputs_outputs.npz":
            (bad / f.name).symlink_to(f)
    with np.load(duet_tiny / "inputs_outputs.npz") as z:
        arrays = {k: z[k] for k in z.files}
    key = "argmax.04.navigation.out.fused_logits"
    arrays[key] = arrays[key].copy()
    finite = np.isfinite(arrays[key])
    arrays[key][finite] += 1e-3
    np.savez(bad / "inputs_outputs.npz", **arrays)
    res = subprocess.run([sys.executable, "-m", "imaginejax.checkpoints_convert", "check-fixture", str(bad)],
                         capture_output=True, text=True, cwd=REPO, env=env)
    assert res.returncode == 1
    assert key in res.stdout
