"""benchmarks/device_check.py --smoke: the device check's code paths (benchmark runs in their own processes,
FLOP accounting, synthesize + predict end to end, the targets, the JSON record) on this CPU, tiny."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from imaginejax.agents.duet_agent import CompileConfig

REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / "benchmarks" / "device_check.py"


@pytest.fixture(scope="module")
def record(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("device_check")
    out = tmp / "record.json"
    # the fewest compiles that still take every code path: a rolled rollout (argmax; teacher is the same
    # program with another mode), the straight-line train step in bf16 at the large batch, predict
    proc = subprocess.run([sys.executable, str(SCRIPT), "--smoke", "--kinds", "argmax,train", "--dtypes", "bfloat16",
                           "--out", str(out), "--workdir", str(tmp / "work")],
                          cwd=str(REPO), capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert f"JSON record: {out}" in proc.stdout
    return json.loads(out.read_text())


pytestmark = pytest.mark.slow   # two one-layer DUET programs and a predict compile (~1.5 min on 2 cores)


def test_record_has_every_run_with_its_figures(record):
    assert record["schema"] == "imaginejax.benchmarks.device_check/1" and record["smoke"] is True
    assert record["machine"]["backend"] == "cpu"
    # --smoke runs float32 at batch 8 and bf16 at the large batch only: no float32 train step asked
    assert list(record["runs"]) == ["argmax_float32_b8", "train_bfloat16_b16"]
    expected = {"argmax_float32_b8": ("tiny_argmax", 8, "float32"), "train_bfloat16_b16": ("tiny_train", 16, "bfloat16")}
    for name, r in record["runs"].items():
        assert "error" not in r, (name, r)
        assert (r["run"], r["batch"], r["dtype"]) == expected[name]
        for field in ("ms_per_batch", "compile_s", "peak_rss_mb", "gflop_per_call", "achieved_gflops", "peak_gflops",
                      "fraction_of_peak"):
            assert isinstance(r[field], float) and r[field] > 0, (name, field, r[field])
        assert r["peak_device_gb"] is None                      # the CPU backend has no memory_stats
        # XLA counts every matmul of the analytic count plus the elementwise work: at least as many FLOPs
        assert 1.0 <= r["xla_over_analytic"] < 1.5, (name, r["xla_over_analytic"])
        full = record["run_records"][name]
        assert full["setup"]["batch"] == r["batch"] and full["compile_s"] == r["compile_s"]
        assert full["flops"]["matmul_peak"]["dtype"] == r["dtype"]
        assert math.isclose(full["flops"]["per_call"] / 1e9, r["gflop_per_call"], rel_tol=1e-3)
    # XLA's count is the FLOPs of a call only for straight-line code: the train step's loop is unrolled on
    # an accelerator and rolled on a CPU (CompileConfig.unrolls_steps' automatic choice); a rolled loop's
    # body is counted once, so the record then takes the analytic count, as for the rollouts' loops
    train_source = record["run_records"]["train_bfloat16_b16"]["flops"]["per_call_source"]
    assert train_source.startswith("xla" if CompileConfig().unrolls_steps(train=True) else "analytic"), train_source
    assert record["run_records"]["argmax_float32_b8"]["flops"]["per_call_source"].startswith("analytic")
    bf16 = record["run_records"]["train_bfloat16_b16"]
    assert bf16["compute_dtype"] == "bfloat16" and bf16["loss_finite"] is True
    assert set(record["not_supported"]) == {"argmax_bfloat16"}


def test_record_has_predict_end_to_end_and_the_targets(record):
    assert record["synthesize"]["returncode"] == 0 and record["data"]["synthetic"] is True
    instructions = record["data"]["counts"]["val_unseen"]["instructions"]
    p = record["predict"]["runs"]["8"]
    assert p["returncode"] == 0 and p["episodes"] == instructions == p["predict_log"]["episodes"]
    assert p["prediction_files"] == ["trajectories_val_unseen.json"]
    assert p["compile_s"] > 0 and p["predict_wall_s"] > 0 and p["peak_rss_bytes"] > 0
    assert "--no-compile-cache" in p["command"]
    assert record["predict"]["checkpoint"]["size"] == "smoke"
    t = record["targets"]
    assert set(t) == {"train_ms_at_batch_8", "bf16_train_device_gb", "predict_val_unseen_s"}
    assert all(v["met"] is None for v in t.values())            # smoke: nothing judged
    assert t["train_ms_at_batch_8"]["value"] is None                # no float32 train run at batch 8 here
    assert t["predict_val_unseen_s"]["value"] == p["predict_wall_s"]
