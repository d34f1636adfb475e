#!/usr/bin/env python
"""Speed / memory benchmark of the compiled DUET-Imagine rollout and train step against the original PyTorch figures.

Reproduces the five runs the original code was timed on with the project's own code path (``imaginejax.agents``):

  1 full_argmax   DuetConfig() (768; 9 language / 2 panorama / 4 cross layers), argmax, 15-step cap
  2 full_teacher  the same model, teacher forcing, 6 steps, no gradient, no dropout
  3 full_train    teacher forcing (dropout on) + backward + AdamW in ONE jit, donated params / opt state
                  ("half a DAgger iteration")
  4 tiny_argmax   DuetConfig.tiny() (64; 2/1/2), argmax, 15-step cap
  5 tiny_train    tiny teacher forcing + backward + AdamW
  6 full_argmax_15 / 7 tiny_argmax_15: runs 1 / 4 with STOP masked (CompileConfig.force_max_steps), so every
                  episode makes all 15 decisions: the like-for-like comparison with the original, whose
                  random-weight agents ran ~15 steps, while ours (HF init) stop after a few

plus, with ``--eval N``, the time to evaluate N val_unseen-sized episodes end to end (host batching,
compiled argmax rollout, trajectory decoding) at full and tiny size.

Shapes (those of the original's timing): batch 8, 80-token instructions (every token real), 4 sub-instructions with 3
imaginations each, ground-truth paths of 5-6 viewpoints (real R2R paths of the bundled sample world, on
its real Matterport3D graphs), random view features of the model's ``image_feat_size``, random weights
(``init_duet``). Batches are built by ``imaginejax.agents.batching.make_batch``.

Run ``python benchmarks/duet_speed.py --help``; see benchmarks/README.md. This is a script, not a test.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import math
import os
import platform
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from imaginejax.atomic import atomic_write_json
from imaginejax.errors import ConfigError
from imaginejax.overrides import apply_overrides, parse_overrides, split_assignment
# heavy imports (jax, the models, the task modules) stay inside the functions that use them: the parent
# process only parses the options and starts one child process per run
from imaginejax.runtime import CompileClock, allocator_in_use, reexec_with_jemalloc

sys.path.insert(0, str(Path(__file__).resolve().parent))
import flops as F  # noqa: E402  (benchmarks/flops.py, beside this script)

REPO = Path(__file__).resolve().parent.parent
RESULTS_DIR = Path(__file__).resolve().parent / "results"

# The original PyTorch DUET-Imagine on these machines: ms per batch of 8, episodes/s.
ORIGINAL = {
    "full_argmax": {"ms_per_batch": 4750.0, "episodes_per_s": 1.68},
    "full_teacher": {"ms_per_batch": 1990.0, "episodes_per_s": 4.0},
    "full_train": {"ms_per_batch": 8080.0, "episodes_per_s": 0.99,
                   "note": "backward 3,960 ms, AdamW 830 ms, peak RSS 5.7 GB"},
    "tiny_argmax": {"ms_per_batch": 200.0, "episodes_per_s": 40.0},
    "tiny_train": {"ms_per_batch": 246.0, "episodes_per_s": 32.0},
}
# The forced-15-step runs compare with the original's argmax figures (its agents ran ~15 steps).
ORIGINAL["full_argmax_15"] = ORIGINAL["full_argmax"]
ORIGINAL["tiny_argmax_15"] = ORIGINAL["tiny_argmax"]
# Speed targets (episodes/s, on the project's 2-core CPUs).
TARGETS = {"full_argmax": 1.68, "full_train": 0.99, "tiny_argmax": 400.0,
           "full_argmax_15": 1.68, "tiny_argmax_15": 400.0}


@dataclasses.dataclass(frozen=True)
class RunSpec:
    name: str
    size: str   # full | tiny
    kind: str   # argmax | teacher | train | dagger | eval
    what: str


RUNS = {
    "1": RunSpec("full_argmax", "full", "argmax", "full config, argmax, up to 15 steps"),
    "2": RunSpec("full_teacher", "full", "teacher", "full config, teacher forcing, 6 steps, no grad"),
    "3": RunSpec("full_train", "full", "train", "full config, teacher forcing + backward + AdamW"),
    "4": RunSpec("tiny_argmax", "tiny", "argmax", "tiny config, argmax, up to 15 steps"),
    "5": RunSpec("tiny_train", "tiny", "train", "tiny config, teacher forcing + backward + AdamW"),
    "6": RunSpec("full_argmax_15", "full", "argmax", "full config, argmax, STOP masked: every episode 15 steps"),
    "7": RunSpec("tiny_argmax_15", "tiny", "argmax", "tiny config, argmax, STOP masked: every episode 15 steps"),
    "8": RunSpec("tiny_teacher", "tiny", "teacher", "tiny config, teacher forcing, 6 steps, no grad"),
    "9": RunSpec("full_dagger", "full", "dagger", "full config, a whole DAgger iteration as the train loop runs it: "
                 "teacher (planned) + sampled rollout (15 steps), backward, AdamW"),
    "10": RunSpec("tiny_dagger", "tiny", "dagger", "tiny config, a whole DAgger iteration (teacher + 15 sampled "
                  "steps), backward, AdamW"),
    "eval_full": RunSpec("eval_full", "full", "eval", "full config, evaluate N episodes (argmax, end to end)"),
    "eval_tiny": RunSpec("eval_tiny", "tiny", "eval", "tiny config, evaluate N episodes (argmax, end to end)"),
}
BY_NAME = {s.name: k for k, s in RUNS.items()}

BATCH = 8
NUM_SUB = 4          # sub-instructions per instruction
NUM_TRUE = 3         # of which have an imagination
CLS_ID, SEP_ID, FIRST_WORD_ID = 101, 102, 1000   # bert-base-uncased: ids >= 1000 are word pieces
VAL_UNSEEN_EPISODES = 2349


# ------------------------------------------------------------------------------------------ machine


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def load_average() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


def peak_rss_mb() -> float:
    """ru_maxrss of THIS process (KiB on Linux): the process-wide high-water mark since it started."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def current_rss_mb() -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def git_info(paths=("imaginejax", "train", "benchmarks/duet_speed.py")) -> dict:
    """The commit and the uncommitted files under ``paths`` (what the measured code is made of; train/:
    the train and teacher runs read the paper config's settings)."""
    def git(*a):
        try:
            return subprocess.run(["git", "-C", str(REPO), *a], capture_output=True, text=True, timeout=20).stdout
        except (OSError, subprocess.SubprocessError):
            return ""
    # porcelain lines are "XY path": keep the leading blank of an unstaged change
    dirty = git("status", "--porcelain", "--", *paths)
    return {"commit": git("rev-parse", "HEAD").strip(),
            "dirty_files": [line[3:] for line in dirty.splitlines() if line.strip()]}


def machine_info() -> dict:
    import jax
    import jaxlib

    try:
        affinity = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        affinity = None
    info = {
        "host": socket.gethostname(),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpus_usable": affinity,
        "mem_total_gb": None,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "jax": jax.__version__,
        "jaxlib": getattr(jaxlib, "__version__", None),
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "device_kind": jax.devices()[0].device_kind,
        "XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
        "allocator": allocator_in_use(),
        "MALLOC_CONF": os.environ.get("MALLOC_CONF", ""),
        "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", ""),
        "threads_env": {k: os.environ[k] for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS") if k in os.environ},
    }
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                info["mem_total_gb"] = round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return info


# ------------------------------------------------------------------------------------------ compile time


# ------------------------------------------------------------------------------------------ overrides


def set_fields(obj, pairs, what: str):
    """obj (a config dataclass) with ``--*-set`` KEY=VALUE pairs applied, each value read by the field's
    declared type (imaginejax/overrides.py, the parser of `imaginejax train --override`)."""
    try:
        return apply_overrides(obj, pairs)
    except ConfigError as e:
        raise SystemExit(f"{what}: {e}") from None


# ------------------------------------------------------------------------------------------ the world


def model_config(size: str, args):
    from imaginejax.models.duet import DuetConfig

    if size == "full":
        return set_fields(DuetConfig(), args.full_set, "--full-set")
    return set_fields(DuetConfig.tiny(), args.tiny_set, "--tiny-set")


def split_agent_set(pairs) -> tuple[list, list]:
    """``--agent-set`` pairs as (AgentConfig pairs, CompileConfig pairs): a key goes to the config that
    has that field (what the agent computes / how its rollouts are compiled)."""
    from imaginejax.agents.duet_agent import CompileConfig

    compile_keys = {f.name for f in dataclasses.fields(CompileConfig)}
    agent, compiled = [], []
    for kv in pairs or ():
        (compiled if split_assignment(kv)[0] in compile_keys else agent).append(kv)
    return agent, compiled


def gmap_bound(world, scans, max_action_len: int) -> int:
    """GraphMap slots that a ``max_action_len``-step rollout can never exceed on ``scans``."""
    from imaginejax.agents import duet_agent as A

    return A.safe_n_max(world, max_action_len, scans=scans)


class Setup:
    """Everything a run needs at one model size: config, params, world, episodes, device batches."""

    def __init__(self, size: str, args, *, pool: int, path_lengths, max_action_len: int, batches: int = 4):
        import jax
        import jax.numpy as jnp
        import numpy as np

        from imaginejax.agents import batching as BT
        from imaginejax.agents import duet_agent as A
        from imaginejax.data.sample_world import load_sample_world
        from imaginejax.env.environment import build_world
        from imaginejax.models.duet import init_duet

        self.size = size
        self.cfg = model_config(size, args)
        t0 = time.perf_counter()
        sample = load_sample_world()
        self.world = build_world(sample.graphs())
        rng = np.random.default_rng(args.seed)
        table = rng.standard_normal((len(self.world.feature_keys), 36, self.cfg.image_feat_size), dtype=np.float32)
        self.env = A.AgentEnv(self.world.arrays, jnp.asarray(table))
        del table
        self.params = init_duet(jax.random.PRNGKey(args.seed), self.cfg)
        jax.block_until_ready(self.params)
        self.n_params = int(sum(x.size for x in jax.tree.leaves(self.params)))

        base = [e for e in sample.episodes(args.split) if len(e.path) in path_lengths]
        if not base:
            raise SystemExit(f"no {args.split} episodes with {sorted(path_lengths)} viewpoints in the sample world")
        self.episodes, self.imaginations, self.noun_phrases = self._synthetic(base, pool, rng)
        scans = sorted({e.scan for e in self.episodes})
        if args.n_max == "auto":
            n_max = gmap_bound(self.world, scans, max_action_len)
        else:
            n_max = int(args.n_max)
        agent_pairs, compile_pairs = split_agent_set(args.agent_set)
        self.agent = set_fields(A.AgentConfig(max_action_len=max_action_len, n_max=n_max), agent_pairs, "--agent-set")
        self.compile = set_fields(A.CompileConfig(), compile_pairs, "--agent-set")
        self.buckets = BT.BucketConfig(batch_size=BATCH, text_lengths=(args.text_len,),
                                       imagination_counts=(NUM_SUB,))
        self.host_batches = [self.make_batch(self.episodes[i * BATCH:(i + 1) * BATCH])
                             for i in range(min(batches, len(self.episodes) // BATCH))]
        self.device_batches = [jax.device_put(b) for b, _ in self.host_batches]
        self.setup_s = time.perf_counter() - t0
        self.scans = scans

    def _synthetic(self, base, n, rng):
        """n episodes on the real paths of ``base`` (cycled), each with an 80-token instruction of random
        word pieces, NUM_SUB sub-instructions of which NUM_TRUE have an imagination (random features of
        the imagination size) and one two-token noun phrase each."""
        import numpy as np

        L = self._text_len
        vocab = self.cfg.vocab_size
        lo = FIRST_WORD_ID if vocab > FIRST_WORD_ID + 100 else 103
        span = (L - 2) // NUM_SUB
        episodes, imags, nps = [], {}, {}
        for i in range(n):
            e = base[i % len(base)]
            ids = np.concatenate([[CLS_ID], rng.integers(lo, vocab, L - 2), [SEP_ID]])
            on = set(int(k) for k in rng.choice(NUM_SUB, NUM_TRUE, replace=False))
            flags = tuple(k in on for k in range(NUM_SUB))
            iid = f"bench{i}_{e.instr_id}"
            episodes.append(dataclasses.replace(e, instr_id=iid, instr_encoding=tuple(int(x) for x in ids),
                                                imagine_flags=flags, source="benchmarks/duet_speed.py"))
            imags[iid] = rng.standard_normal((NUM_TRUE, self.cfg.imagination_feat_size), dtype=np.float32)
            nps[iid] = [[[1 + k * span + 2, 1 + k * span + 3]] for k in range(NUM_SUB)]
        return episodes, imags, nps

    _text_len = 80

    def make_batch(self, episodes):
        from imaginejax.agents import batching as BT

        return BT.make_batch(episodes, self.world, self.buckets, imaginations=self.imaginations,
                             noun_phrase_segs=self.noun_phrases, imagination_dim=self.cfg.imagination_feat_size)

    def describe(self) -> dict:
        b, meta = self.host_batches[0]
        gt_len = [int(x) for x in b.gt_len]
        return {
            "model_config": dataclasses.asdict(self.cfg),
            "agent_config": dataclasses.asdict(self.agent),
            "compile_config": dataclasses.asdict(self.compile),
            # what CompileConfig.unrolls_steps chose for the training rollouts here (None: by backend)
            "training_steps_unrolled": self.compile.unrolls_steps(True),
            "parameters": self.n_params,
            "batch": BATCH,
            "text_len": int(b.txt_ids.shape[1]),
            "imagination_slots": int(b.imagine_masks.shape[1]),
            "imaginations_per_episode": float(b.imagine_masks.sum(1).mean()),
            "gt_path_lengths_first_batch": gt_len,
            "world_scans": len(self.world.scans),
            "world_feature_rows": len(self.world.feature_keys),
            "episode_scans": self.scans,
            "distinct_batches_cycled": len(self.device_batches),
            "setup_s": round(self.setup_s, 2),
        }


# ------------------------------------------------------------------------------------------ timing


def timed(fn, repeats: int, warmup: int, clock: CompileClock) -> dict:
    """fn(i) -> output (blocked on here). Call 0 compiles (timed by JAX's compile events and wall clock,
    and its process CPU time: ``process_cpu_s``), then ``warmup - 1`` more warm-up calls, then ``repeats``
    timed calls."""
    import jax

    with clock:
        t0, c0 = time.perf_counter(), process_cpu_s()
        jax.block_until_ready(fn(0))
        first, first_cpu = time.perf_counter() - t0, process_cpu_s() - c0
    comp = clock.summary()
    for i in range(1, max(warmup, 1)):
        jax.block_until_ready(fn(i))
    samples, cpu = [], []
    for i in range(repeats):
        t0, c0 = time.perf_counter(), process_cpu_s()
        jax.block_until_ready(fn(warmup + i))
        samples.append(time.perf_counter() - t0)
        cpu.append(process_cpu_s() - c0)
    return {"first_call_s": round(first, 3), "first_call_cpu_s": round(first_cpu, 3), **comp,
            "samples_ms": [round(s * 1e3, 2) for s in samples],
            "samples_cpu_ms": [round(c * 1e3, 2) for c in cpu]}


def process_cpu_s() -> float:
    """User + system CPU seconds of this process so far (all its threads). On a loaded machine the compile's
    wall time stretches with the other jobs' share of the cores, its CPU time much less: XLA compiles a
    program mostly on one thread, so the first call's CPU time is near what its wall time would be on a
    quiet machine (plus the call's own run time, on up to every core)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def summarise(samples_ms) -> dict:
    s = sorted(samples_ms)
    q = statistics.quantiles(s, n=4) if len(s) >= 2 else [s[0]] * 3
    return {
        "ms_per_batch": round(statistics.median(s), 2),
        "ms_min": round(s[0], 2), "ms_max": round(s[-1], 2),
        "ms_iqr": round(q[2] - q[0], 2),
        "ms_mean": round(statistics.fmean(s), 2),
        "episodes_per_s": round(BATCH / (statistics.median(s) / 1e3), 3),
        "repeats": len(s),
    }


def rollout_stats(out, n_max: int) -> dict:
    """Steps the episodes really took and GraphMap nodes they really used (the scan skips the steps after
    every episode ended, the coarse encoder runs on the smallest compiled map width that holds the used
    nodes: ``CompileConfig.gmap_widths``)."""
    import numpy as np

    active = np.asarray(out.active)                       # (T, B)
    used = (np.asarray(out.gmap_vp_ids) >= 0).sum(-1)    # (T, B) entries incl. nothing for [stop]
    steps = active.sum(0)
    return {
        "scan_steps": int(active.shape[0]),
        "steps_computed": int(active.any(1).sum()),  # the rest are skipped (early exit)
        "steps_taken_mean": round(float(steps.mean()), 2), "steps_taken_max": int(steps.max()),
        "gmap_nodes_used_max": int(used.max()), "gmap_slots": int(n_max),
        "overflow": bool(np.asarray(out.overflow).any()), "invalid": bool(np.asarray(out.invalid).any()),
    }


def rollout_setup(spec: RunSpec, args):
    """A rollout run's Setup and the rollout's keyword arguments, its params and device batches: on
    ``--cpu-devices N`` (N > 1) the batches split over the CPU's N devices, params and the world on each (the
    data mesh of parallel.py). Returns (su, params, batches, kw) for ``jit_rollout(params, batch, None, **kw)``."""
    T = args.argmax_steps if spec.kind == "argmax" else args.teacher_steps
    su = Setup(spec.size, args, pool=4 * BATCH, path_lengths=(5, 6), max_action_len=T)
    if spec.name.endswith("_15"):
        su.compile = dataclasses.replace(su.compile, force_max_steps=True)
    if spec.kind == "teacher":
        su.compile = paper_training_compile(su, args)
    params, env, batches = su.params, su.env, su.device_batches
    if args.cpu_devices > 1:
        from imaginejax import parallel

        mesh = parallel.data_mesh(args.cpu_devices)
        params, env = parallel.replicate(params, mesh), parallel.replicate(env, mesh)
        batches = [parallel.shard_batch(b, mesh) for b, _ in su.host_batches]
    kw = dict(env=env, model_config=su.cfg, agent_config=su.agent, compile_config=su.compile, mode=spec.kind,
              train=False)
    return su, params, batches, kw


def run_rollout(spec: RunSpec, args, clock) -> dict:
    """Runs 1, 2, 4, 6, 7: ``duet_agent.jit_rollout`` (argmax: no dropout; teacher: train=False, no grad)."""
    from imaginejax.agents import duet_agent as A

    su, params, batches, kw = rollout_setup(spec, args)
    nb = len(batches)

    def fn(i):
        return A.jit_rollout(params, batches[i % nb], None, **kw)

    res = timed(fn, args.repeats_for(spec), args.warmup, clock)
    with F.LastCall(A, "_rollout_jit") as call:   # the compiled program's arguments, for its cost analysis
        out = fn(0)
    A.check_output(out, su.host_batches[0][1], where=spec.name)
    stats = rollout_stats(out, su.agent.n_max)
    plan = su.compile.teacher_map_widths if spec.kind == "teacher" else None
    # the rolled teacher loop with a plan compiles the widths up to the plan's widest
    cap = None if plan is None else min(su.agent.n_max + 1, max(plan))
    stats["gmap_widths"] = list(su.compile.gmap_widths(su.agent.n_max + 1, cap=cap))
    if plan is not None:
        stats["teacher_plan"] = list(plan)
    steps = rollout_flop_steps(out, su, stats["gmap_widths"], plan)
    analytic = F.duet_rollout_flops(su.cfg, BATCH, args.text_len, NUM_SUB, steps)
    flops = {"xla": call.cost(), "analytic": analytic, "per_call": analytic["total"],
             "per_call_source": "analytic (XLA counts a rolled step loop's body once: see benchmarks/flops.py)"}
    # XLA's static count = the per-episode part + ONE step with its costliest branches (the widest
    # compiled GraphMap and the full panorama): the analytic count of that program, to check it against
    static = F.duet_rollout_flops(su.cfg, BATCH, args.text_len, NUM_SUB, [(panorama_width(su), stats["gmap_widths"][-1])])
    flops["analytic_static_program"] = static["total"]
    flops["xla_over_analytic"] = F.agreement(flops["xla"].get("xla_flops"), static["total"])
    flops["xla_over_analytic_what"] = ("XLA's count of the program / the analytic count of the per-episode part + "
                                       "one step at the widest compiled widths")
    return {"setup": su.describe(), "timing": res, "rollout": stats, "flops": flops}


def panorama_width(su) -> int:
    """P: the longest panorama of the world (the full width of the panorama and fine-scale encoders)."""
    return int(su.world.arrays.pano_view_ids.shape[-1])


def rollout_flop_steps(out, su, map_widths, plan) -> list[tuple[int, int]]:
    """(view width, map width) of every step the rollout computed: a teacher plan's widths, else the smallest
    compiled GraphMap width that holds the step's used entries ([stop] + nodes, the widest episode of the
    batch). The view width is taken as the full panorama P (an upper bound: a step whose batch has <= 38
    views runs the 38-wide bucket, 5% fewer panorama / fine-scale FLOPs on the sample world's P = 40)."""
    import numpy as np

    P = panorama_width(su)
    active = np.asarray(out.active).any(1)
    if plan is not None:
        return [(P, int(w)) for w in plan[:int(active.sum())]]
    used = (np.asarray(out.gmap_vp_ids) >= 0).sum(-1).max(-1) + 1   # (T,) entries incl. [stop]
    steps = []
    for t in np.flatnonzero(active):
        steps.append((P, int(next((w for w in map_widths if w >= used[t]), map_widths[-1]))))
    return steps


def paper_training_compile(su, args):
    """The run's CompileConfig as the paper experiments train (train/configs.py, duet_imagine_r2r): their
    ``unroll_steps`` (None: by backend, rolled on a CPU, unrolled on an accelerator) and the teacher plan
    over the run's episodes, as DuetTask.with_teacher_plan plans over the train split; a field set by
    --agent-set is kept."""
    from imaginejax.agents import duet_agent as A
    from imaginejax.train.configs import duet_imagine_r2r

    settings = duet_imagine_r2r().settings
    given = {split_assignment(kv)[0] for kv in args.agent_set or ()}
    compiled = su.compile
    if "unroll_steps" not in given:
        compiled = dataclasses.replace(compiled, unroll_steps=settings.unroll_steps)
    if "teacher_map_widths" not in given and settings.teacher_plan:
        compiled = dataclasses.replace(compiled, teacher_map_widths=A.teacher_map_widths(
            su.world, su.episodes, su.agent.max_action_len))
    return compiled


def make_optimizer(args):
    import jax.numpy as jnp
    import optax

    if args.optimizer == "three_stage":
        from imaginejax.optim.three_stage import ThreeStageConfig, stage_boundaries, three_stage_adamw

        cfg = ThreeStageConfig()
        opt = three_stage_adamw(cfg)
        start = stage_boundaries(cfg)[1]   # stage 3: every group trains (as the original's AdamW step)

        def init(params):
            return opt.init(params)._replace(step=jnp.int32(start))
        return optax.GradientTransformation(init, opt.update), "three_stage_adamw (stage 3, clip 40)"
    # torch: clip_grad_norm_(40) then AdamW(lr 1e-5, betas 0.9/0.999, eps 1e-8, weight decay 0.01)
    return optax.chain(optax.clip_by_global_norm(40.0),
                       optax.adamw(1e-5, b1=0.9, b2=0.999, eps=1e-8, weight_decay=0.01)), \
        "optax clip_by_global_norm(40) + adamw(1e-5, wd 0.01)"


def run_train(spec: RunSpec, args, clock) -> dict:
    """Runs 3, 5: value_and_grad of the teacher rollout's loss (dropout on, as in training) + the optimizer,
    one jit, params and optimizer state donated. Runs 9, 10 (kind 'dagger'): the same with the train loop's
    loss, ``duet_agent.dagger_loss`` (the teacher rollout, planned, + a sampled rollout of
    ``--argmax-steps`` steps, both with dropout)."""
    import jax
    import optax

    from imaginejax.agents import duet_agent as A

    dagger = spec.kind == "dagger"
    steps = args.argmax_steps if dagger else args.teacher_steps
    su = Setup(spec.size, args, pool=4 * BATCH, path_lengths=(5, 6), max_action_len=steps)
    su.compile = paper_training_compile(su, args)
    nb = len(su.device_batches)
    opt, opt_name = make_optimizer(args)
    cfg, agent, compiled = su.cfg, su.agent, su.compile

    dtype = args.dtype

    def loss_fn(params, batch, rng, env):
        if dtype != "float32":
            # as train/loop.make_train_step: params and the batch's floating leaves cast, float32 master
            # weights, gradients and optimizer (the cast's transpose returns float32 gradients)
            from imaginejax.train.loop import COMPUTE_DTYPES, cast_floating

            params, batch = cast_floating(params, COMPUTE_DTYPES[dtype]), cast_floating(batch, COMPUTE_DTYPES[dtype])
        if dagger:
            loss, metrics = A.dagger_loss(params, batch, rng, env=env, model_config=cfg, agent_config=agent,
                                          compile_config=compiled)
            return loss.astype("float32"), metrics["IL_loss"]
        out = A.rollout(params, batch, rng, env=env, model_config=cfg, agent_config=agent, mode="teacher",
                        train=True, compile_config=compiled)
        return out.loss.astype("float32"), out.il_loss

    def train_step(params, opt_state, batch, rng, env):
        (loss, il), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch, rng, env)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    step = jax.jit(train_step, donate_argnums=(0, 1))
    key = jax.random.PRNGKey(args.seed + 1)
    state = {"params": su.params, "opt": opt.init(su.params)}
    su.params = None   # donated from here on
    losses = []

    def fn(i):
        p, o, loss = step(state["params"], state["opt"], su.device_batches[i % nb], jax.random.fold_in(key, i), su.env)
        state["params"], state["opt"] = p, o
        losses.append(loss)
        return loss

    res = timed(fn, args.repeats_for(spec), args.warmup, clock)
    loss_values = [float(x) for x in losses]
    record = {"setup": su.describe(), "timing": res, "optimizer": opt_name, "compute_dtype": dtype,
              "losses": [round(x, 5) for x in loss_values],
              "loss_finite": all(math.isfinite(x) for x in loss_values)}
    if dagger:   # the sampled rollout's steps depend on the model: no analytic count; XLA's of the program
        record["flops"] = {"xla": F.compiled_cost(step, state["params"], state["opt"], su.device_batches[0], key,
                                                  su.env)}
    else:
        record["flops"] = train_flops(step, state, su, key, args)
    if args.breakdown:
        record["breakdown"] = train_breakdown(su, state, loss_fn, opt, args, spec, clock, key)
    return record


def train_flops(step, state, su, key, args) -> dict:
    """XLA's cost analysis of the compiled train step (the executable already built: nothing compiles
    again) against the analytic count of its teacher rollout x 3 (forward + backward). With the unrolled
    step loop the program is straight-line code, so XLA's count is the FLOPs of a call; a rolled loop's
    body is counted once, and the analytic count is used instead."""
    agent, compiled = su.agent, su.compile
    cost = F.compiled_cost(step, state["params"], state["opt"], su.device_batches[0], key, su.env)
    P = panorama_width(su)
    if compiled.teacher_map_widths:
        steps = [(P, int(w)) for w in compiled.teacher_map_widths]
    else:
        from imaginejax.agents import duet_agent as A

        full = agent.n_max + 1
        steps = [(P, A.map_width_cap(t, su.world.max_candidates, full) if compiled.unrolls_steps(True) else full)
                 for t in range(agent.max_action_len)]
    analytic = F.duet_rollout_flops(su.cfg, BATCH, args.text_len, NUM_SUB, steps, backward=True)
    whole = compiled.unrolls_steps(True)
    out = {"xla": cost, "analytic": analytic, "per_call": cost.get("xla_flops") if whole else analytic["total"],
           "per_call_source": "xla (straight-line program)" if whole else
           "analytic (XLA counts a rolled step loop's body once)"}
    if whole:
        out["xla_over_analytic"] = F.agreement(cost.get("xla_flops"), analytic["total"])
    else:   # the rolled program: the per-batch part + one step at its widest width, x3
        static = F.duet_rollout_flops(su.cfg, BATCH, args.text_len, NUM_SUB, [(P, max(n for _, n in steps))],
                                      backward=True)
        out["analytic_static_program"] = static["total"]
        out["xla_over_analytic"] = F.agreement(cost.get("xla_flops"), static["total"])
        out["xla_over_analytic_what"] = ("XLA's count of the program / the analytic count of the per-batch part + "
                                         "one step at the widest width, x3")
    return out


def train_breakdown(su, state, loss_fn, opt, args, spec, clock, key) -> dict:
    """The train step in parts, each its own jit: forward (dropout on), forward + backward, optimizer."""
    import jax
    import optax

    nb = len(su.device_batches)
    params = state["params"]
    fwd = jax.jit(lambda p, b, r, e: loss_fn(p, b, r, e)[0])
    vg = jax.jit(lambda p, b, r, e: jax.value_and_grad(lambda q: loss_fn(q, b, r, e)[0])(p))
    n = args.repeats_for(spec)
    t_fwd = timed(lambda i: fwd(params, su.device_batches[i % nb], jax.random.fold_in(key, i), su.env), n, args.warmup, clock)
    t_vg = timed(lambda i: vg(params, su.device_batches[i % nb], jax.random.fold_in(key, i), su.env), n, args.warmup, clock)
    _, grads = vg(params, su.device_batches[0], key, su.env)

    def upd(g, s, p):
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s

    upd_j = jax.jit(upd)
    opt_state = state["opt"]
    t_opt = timed(lambda i: upd_j(grads, opt_state, params), n, args.warmup, clock)
    f, g, o = (summarise(t["samples_ms"])["ms_per_batch"] for t in (t_fwd, t_vg, t_opt))
    return {"forward_ms": f, "forward_backward_ms": g, "backward_ms": round(g - f, 2), "optimizer_ms": o,
            "forward": t_fwd, "forward_backward": t_vg, "optimizer": t_opt}


def run_eval(spec: RunSpec, args, clock) -> dict:
    """``--eval N``: N val_unseen-sized episodes (the sample's val_unseen paths, 5-7 viewpoints, cycled),
    batched on the host per batch (make_batch), compiled argmax rollout, trajectories decoded
    (``duet_agent.predictions``), one batch after the other as an evaluator does."""
    from imaginejax.agents import duet_agent as A

    n = args.eval
    su = Setup(spec.size, args, pool=max(n, BATCH), path_lengths=(5, 6, 7), max_action_len=15, batches=1)
    kw = dict(env=su.env, model_config=su.cfg, agent_config=su.agent, compile_config=su.compile, mode="argmax",
              train=False)
    chunks = [su.episodes[i:min(i + BATCH, n)] for i in range(0, n, BATCH)]
    with clock:
        t0 = time.perf_counter()
        b, meta = su.make_batch(chunks[0])
        A.predictions(A.jit_rollout(su.params, b, None, **kw), su.world, meta)
        first = time.perf_counter() - t0
    comp = clock.summary()
    host_s = device_s = 0.0
    done = 0
    t_all = time.perf_counter()
    for chunk in chunks:
        t0 = time.perf_counter()
        b, meta = su.make_batch(chunk)
        t1 = time.perf_counter()
        preds = A.predictions(A.jit_rollout(su.params, b, None, **kw), su.world, meta)
        host_s += t1 - t0
        device_s += time.perf_counter() - t1
        done += len(preds)
    total = time.perf_counter() - t_all
    eps = done / total
    return {"setup": su.describe(), "timing": {"first_call_s": round(first, 3), **comp},
            "episodes": done, "batches": len(chunks), "total_s": round(total, 3),
            "episodes_per_s": round(eps, 3), "make_batch_s": round(host_s, 3),
            "rollout_and_decode_s": round(device_s, 3),
            "projected_val_unseen_s": round(VAL_UNSEEN_EPISODES / eps, 1)}


# ------------------------------------------------------------------------------------------ driver


def run_one(run_id: str, args) -> dict:
    spec = RUNS[run_id]
    if args.cpu_devices > 1:
        use_cpu_devices(args.cpu_devices)
    clock = CompileClock()
    # on a CPU the matmul peak is measured before and after the run (the best of both: a busy phase of a
    # shared machine lowers one of them); on an accelerator after the run only, once its peak device
    # memory is read (the peak loop's buffers would count in it)
    import jax

    peak0 = F.matmul_peak(dtype=args.peak_dtype, seconds=args.peak_s) \
        if spec.kind != "eval" and jax.default_backend() == "cpu" else None
    la0 = load_average()
    rss0 = peak_rss_mb()
    t0 = time.perf_counter()
    if spec.kind in ("argmax", "teacher"):
        rec = run_rollout(spec, args, clock)
    elif spec.kind in ("train", "dagger"):
        rec = run_train(spec, args, clock)
    else:
        rec = run_eval(spec, args, clock)
    if "samples_ms" in rec.get("timing", {}):
        rec["summary"] = summarise(rec["timing"]["samples_ms"])
    rec.update({
        "run": run_id, "name": spec.name, "what": spec.what, "size": spec.size, "kind": spec.kind,
        "wall_s": round(time.perf_counter() - t0, 2),
        "peak_rss_mb": round(peak_rss_mb(), 1), "peak_rss_mb_before_run": round(rss0, 1),
        "rss_mb_end": current_rss_mb(),
        "peak_rss_scope": "process-wide ru_maxrss of a process that ran only this run"
        if args.child_out or len(args.run_ids) == 1
        else "process-wide ru_maxrss (in-process: includes every earlier run of this process)",
        "load_avg_start": la0, "load_avg_end": load_average(),
    })
    try:
        import jax
        stats = jax.devices()[0].memory_stats()
        if stats:
            rec["device_memory"] = {k: stats[k] for k in ("peak_bytes_in_use", "bytes_limit") if k in stats}
    except Exception:  # noqa: BLE001 - CPU backends may not report memory stats
        pass
    rec["compile_s"] = rec.get("timing", {}).get("compile_s")
    if "flops" in rec:
        add_roofline(rec, F.matmul_peak(dtype=args.peak_dtype, seconds=args.peak_s, before=peak0))
    return rec


def use_cpu_devices(n: int) -> None:
    """``--cpu-devices``: the CPU as n XLA devices, in the process that runs the rollouts (before JAX starts)."""
    import jax

    from imaginejax.runtime import set_cpu_devices

    set_cpu_devices(n)
    if jax.default_backend() != "cpu":
        raise SystemExit("error: --cpu-devices is for a CPU backend")


def add_roofline(rec: dict, peak: dict) -> dict:
    """``rec['flops']`` += the device's dense-matmul peak (measured in this process) and the run's achieved
    FLOP/s (its per-call FLOPs / its median time) as a fraction of it; the table's ``FLOP frac``."""
    fl = rec["flops"]
    seconds = rec.get("summary", {}).get("ms_per_batch")
    fl["matmul_peak"] = peak
    fl.update(F.roofline(fl.get("per_call"), None if seconds is None else seconds / 1e3, peak))
    return rec


def child_argv(run_id: str, args, out: str) -> list[str]:
    argv = [sys.executable, str(Path(__file__).resolve()), "--runs", run_id, "--child-out", out,
            "--warmup", str(args.warmup), "--seed", str(args.seed), "--split", args.split,
            "--text-len", str(args.text_len), "--teacher-steps", str(args.teacher_steps),
            "--argmax-steps", str(args.argmax_steps),
            "--n-max", str(args.n_max), "--optimizer", args.optimizer, "--eval", str(args.eval or 0),
            "--peak-s", str(args.peak_s), "--peak-dtype", args.peak_dtype, "--batch", str(args.batch),
            "--dtype", args.dtype, "--cpu-devices", str(args.cpu_devices)]
    if args.repeats is not None:
        argv += ["--repeats", str(args.repeats)]
    if args.quick:
        argv.append("--quick")
    if args.breakdown:
        argv.append("--breakdown")
    for flag, pairs in (("--full-set", args.full_set), ("--tiny-set", args.tiny_set), ("--agent-set", args.agent_set)):
        for p in pairs or ():
            argv += [flag, p]
    return argv


def run_isolated(run_id: str, args, timeout_s: float | None = None, env: dict | None = None) -> dict:
    """Run ``run_id`` in a child process of its own (its peak RSS / device memory are its own); the child's
    record, or ``{'error'}`` when it failed or ran past ``timeout_s``."""
    fd, path = tempfile.mkstemp(prefix=f"duet_speed_{run_id}_", suffix=".json")
    os.close(fd)
    try:
        try:
            proc = subprocess.run(child_argv(run_id, args, path), cwd=str(REPO), timeout=timeout_s, env=env)
        except subprocess.TimeoutExpired:
            return {"run": run_id, "name": RUNS[run_id].name, "error": f"killed after {timeout_s} s"}
        if proc.returncode != 0:
            return {"run": run_id, "name": RUNS[run_id].name, "error": f"child exited with {proc.returncode}"}
        return json.loads(Path(path).read_text())
    finally:
        try:
            os.unlink(path)
        except OSError:
            pass


def write_json_atomic(path: Path, obj) -> None:
    """A benchmark record: indent 1, a final newline, written atomically (imaginejax.atomic)."""
    atomic_write_json(path, obj, indent=1, newline=True)


def fmt(x, nd=0):
    if x is None:
        return "-"
    if isinstance(x, float) and not math.isfinite(x):
        return "-"
    return f"{x:,.{nd}f}"


def print_table(records: dict, load_start, load_end) -> None:
    print()
    print(f"load average (1/5/15 min): start {load_start}, end {load_end}   "
          "(the original's figures were taken on these 2-core CPUs; compare on a quiet machine)")
    head = f"{'run':<14}{'ms/batch':>10}{'IQR':>8}{'eps/s':>9}{'compile s':>11}{'peak RSS MB':>13}" \
           f"{'GFLOP':>8}{'FLOP frac':>10}{'orig ms':>9}{'orig eps/s':>11}{'speed-up':>10}{'target':>9}  ok"
    print(head)
    print("-" * len(head))
    for rec in records.values():
        name = rec.get("name", rec.get("run"))
        if "error" in rec:
            print(f"{name:<14}  ERROR: {rec['error']}")
            continue
        orig = ORIGINAL.get(name, {})
        if rec.get("kind") == "eval":
            eps = rec["episodes_per_s"]
            ms = BATCH / eps * 1e3
            iqr = None
        else:
            s = rec["summary"]
            ms, eps, iqr = s["ms_per_batch"], s["episodes_per_s"], s["ms_iqr"]
        speed = orig["ms_per_batch"] / ms if orig else None
        target = TARGETS.get(name)
        ok = "" if target is None else ("yes" if eps >= target else "no")
        fl = rec.get("flops", {})
        gflop = fl["per_call"] / 1e9 if fl.get("per_call") else None
        print(f"{name:<14}{fmt(ms):>10}{fmt(iqr):>8}{fmt(eps, 2):>9}{fmt(rec['timing'].get('compile_s'), 1):>11}"
              f"{fmt(rec['peak_rss_mb']):>13}{fmt(gflop, 1):>8}{fmt(fl.get('fraction_of_peak'), 3):>10}"
              f"{fmt(orig.get('ms_per_batch')):>9}{fmt(orig.get('episodes_per_s'), 2):>11}"
              f"{(fmt(speed, 2) + 'x') if speed else '-':>10}{fmt(target, 2) if target else '-':>9}  {ok}")
    for rec in records.values():
        if "breakdown" in rec:
            b = rec["breakdown"]
            print(f"  {rec['name']}: forward {fmt(b['forward_ms'])} ms, backward {fmt(b['backward_ms'])} ms, "
                  f"optimizer {fmt(b['optimizer_ms'])} ms (original: backward 3,960 ms, AdamW 830 ms at full size)")
        if "rollout" in rec:
            r = rec["rollout"]
            print(f"  {rec['name']}: {r['steps_computed']} of {r['scan_steps']} steps computed, map widths "
                  f"{r.get('gmap_widths')} of {r['gmap_slots'] + 1} entries; "
                  f"episodes took {r['steps_taken_mean']} steps on average (max {r['steps_taken_max']}), "
                  f"used at most {r['gmap_nodes_used_max']} map nodes"
                  + (f"; teacher plan {r['teacher_plan']}" if r.get("teacher_plan") else ""))
        # the speed options: the record's compile_config (older records kept them in agent_config)
        setup = rec.get("setup", {})
        compiled = setup.get("compile_config", setup.get("agent_config", {}))
        plan = compiled.get("teacher_map_widths")
        if rec.get("kind") in ("train", "dagger") and plan:
            unrolled = setup.get("training_steps_unrolled", compiled.get("unroll_steps"))
            print(f"  {rec['name']}: teacher plan {list(plan)} (steps x GraphMap widths; unrolled loop: "
                  f"{unrolled}, unroll_steps={compiled.get('unroll_steps')})")
        if rec.get("kind") == "eval":
            print(f"  {rec['name']}: {rec['episodes']} episodes in {rec['total_s']} s "
                  f"(make_batch {rec['make_batch_s']} s, rollout + decode {rec['rollout_and_decode_s']} s); "
                  f"{VAL_UNSEEN_EPISODES} val_unseen episodes ~ {rec['projected_val_unseen_s']} s")
    peaks = [r["flops"]["matmul_peak"]["gflops"] for r in records.values() if r.get("flops", {}).get("matmul_peak")]
    for rec in records.values():
        fl = rec.get("flops")
        if fl and fl.get("analytic"):
            print(f"  {rec['name']}: {fmt(fl['per_call'] / 1e9, 2)} GFLOP per call ({fl['per_call_source']}); "
                  f"XLA / analytic matmul count {fl.get('xla_over_analytic')}"
                  + (" (the static program: one step at the widest widths)" if "analytic_static_program" in fl else "")
                  + f"; {fmt(fl.get('achieved_gflops'), 1)} GFLOP/s")
    print("ms/batch: median over the timed repeats after warm-up; eps/s = 8 / median; compile s: JAX trace + "
          "lowering + XLA compile of the first call; peak RSS: ru_maxrss of the process that ran the run; "
          "GFLOP: per call (benchmarks/flops.py); FLOP frac: achieved FLOP/s / the dense f32 matmul peak "
          f"measured in the run's process ({', '.join(fmt(p, 0) for p in peaks)} GFLOP/s).")


def parse_args(argv=None):
    global BATCH
    p = argparse.ArgumentParser(
        description="Benchmark: compiled DUET-Imagine rollouts and train step vs the original PyTorch figures.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--runs", default="1,2,3,4,5,6,7",
                   help="comma list of runs: 1-7, names (" + ", ".join(s.name for s in RUNS.values()) + ") or none")
    p.add_argument("--repeats", type=int, default=None,
                   help="timed calls per run (default: 5 at full size, 30 at tiny size; --quick: 2)")
    p.add_argument("--warmup", type=int, default=2, help="untimed calls before timing (the first compiles)")
    p.add_argument("--quick", action="store_true", help="smoke check: 2 repeats, 1 warm-up call, --eval 16 if --eval")
    p.add_argument("--eval", type=int, nargs="?", const=VAL_UNSEEN_EPISODES, default=0, metavar="N",
                   help=f"also time evaluating N val_unseen-sized episodes end to end (no N: {VAL_UNSEEN_EPISODES})")
    p.add_argument("--eval-sizes", default="full,tiny", help="model sizes of the --eval runs")
    p.add_argument("--breakdown", action="store_true",
                   help="train runs: also time forward, forward+backward and the optimizer as separate programs")
    p.add_argument("--teacher-steps", type=int, default=6, help="max_action_len of the teacher / train runs")
    p.add_argument("--argmax-steps", type=int, default=15,
                   help="max_action_len of the argmax runs (15: the original's timing; fewer only for smoke checks)")
    p.add_argument("--text-len", type=int, default=80, help="instruction tokens (all real, no padding)")
    p.add_argument("--n-max", default="auto",
                   help="GraphMap slots; auto: the bound a rollout can never overflow on the episodes' scans")
    p.add_argument("--split", default="val_unseen", help="sample-world split whose real paths are used")
    p.add_argument("--optimizer", choices=("adamw", "three_stage"), default="adamw")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=BATCH, help="episodes per batch (the original was timed at 8)")
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32",
                   help="compute dtype of the train runs (train/loop.py's compute_dtype: bf16 forward / backward, "
                        "float32 master weights and optimizer); the rollouts have no dtype switch (float32 only)")
    p.add_argument("--peak-s", type=float, default=1.0,
                   help="seconds of the dense-matmul loop that measures the device's peak FLOP/s after each run")
    p.add_argument("--peak-dtype", default="float32", help="dtype of that matmul loop (the models run in float32)")
    p.add_argument("--full-set", action="append", metavar="KEY=VALUE", help="override a DuetConfig field (full size)")
    p.add_argument("--tiny-set", action="append", metavar="KEY=VALUE", help="override a DuetConfig field (tiny size)")
    p.add_argument("--agent-set", action="append", metavar="KEY=VALUE",
                   help="override an AgentConfig or CompileConfig field (all runs)")
    p.add_argument("--cpu-devices", type=int, default=1,
                   help="rollout runs on a CPU: split it into N XLA:CPU devices (jax_num_cpu_devices) and the batch "
                        "over them as a data mesh (parallel.py), so N shards run at once; 1: one device, as the "
                        "records before had it")
    p.add_argument("--in-process", action="store_true",
                   help="run everything in this process (default: one subprocess per run, so peak RSS is per run)")
    p.add_argument("--out", default=None, help="JSON record path (default: benchmarks/results/<host>-<date>.json)")
    p.add_argument("--no-write", action="store_true", help="print only, write no JSON record")
    p.add_argument("--child-out", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    # a bad --*-set key or value is refused here, before any run starts
    from imaginejax.agents.duet_agent import AgentConfig, CompileConfig
    from imaginejax.models.duet import DuetConfig
    agent_pairs, compile_pairs = split_agent_set(args.agent_set)
    for flag, cls, pairs in (("--full-set", DuetConfig, args.full_set), ("--tiny-set", DuetConfig, args.tiny_set),
                             ("--agent-set", AgentConfig, agent_pairs), ("--agent-set", CompileConfig, compile_pairs)):
        try:
            parse_overrides(cls, pairs or ())
        except ConfigError as e:
            # an --agent-set key of neither config is reported against AgentConfig: name the other too
            also = (f"; CompileConfig fields: {sorted(f.name for f in dataclasses.fields(CompileConfig))}"
                    if cls is AgentConfig and flag == "--agent-set" else "")
            p.error(f"{flag}: {e}{also}")
    ids = []
    for tok in args.runs.split(","):
        tok = tok.strip()
        if not tok or tok == "none":
            continue
        rid = tok if tok in RUNS else BY_NAME.get(tok)
        if rid is None:
            p.error(f"unknown run {tok!r}")
        ids.append(rid)
    if args.eval and not args.child_out:
        for size in args.eval_sizes.split(","):
            rid = f"eval_{size.strip()}"
            if rid not in RUNS:
                p.error(f"--eval-sizes: unknown size {size!r} (full, tiny)")
            if rid not in ids:
                ids.append(rid)
    args.run_ids = list(dict.fromkeys(ids))
    if args.dtype != "float32" and any(RUNS[r].kind not in ("train", "dagger") for r in args.run_ids):
        p.error(f"--dtype {args.dtype}: only the train runs have a dtype switch (the rollouts run in float32)")
    if args.batch < 1:
        p.error("--batch must be >= 1")
    if args.cpu_devices < 1:
        p.error("--cpu-devices must be >= 1")
    if args.cpu_devices > 1:
        if any(RUNS[r].kind not in ("argmax", "teacher") for r in args.run_ids):
            p.error("--cpu-devices: only the rollout runs (argmax, teacher) split their batch over devices")
        if args.batch % args.cpu_devices:
            p.error(f"--cpu-devices {args.cpu_devices}: --batch {args.batch} is not a multiple of it")
    BATCH = args.batch
    if not args.run_ids:
        p.error("nothing to run (--runs none needs --eval)")
    if args.quick:
        args.warmup = 1
        if args.eval:
            args.eval = min(args.eval, 16)
    if args.warmup < 1:
        p.error("--warmup must be >= 1 (the first call compiles)")
    if args.text_len < 2 + NUM_SUB * 4:
        p.error(f"--text-len must be >= {2 + NUM_SUB * 4}")
    Setup._text_len = args.text_len

    def repeats_for(spec):
        if args.repeats is not None:
            return max(1, args.repeats)
        if args.quick:
            return 2
        return 5 if spec.size == "full" else 30
    args.repeats_for = repeats_for
    return args


def main(argv=None) -> int:
    if argv is None:
        reexec_with_jemalloc()   # XLA:CPU on jemalloc when installed (imaginejax/runtime.py); child runs inherit it
    args = parse_args(argv)
    if args.child_out:
        rec = run_one(args.run_ids[0], args)
        write_json_atomic(Path(args.child_out), rec)
        return 0

    started = _dt.datetime.now(_dt.timezone.utc)
    load_start = load_average()
    isolate = not args.in_process and len(args.run_ids) > 1
    records = {}
    for rid in args.run_ids:
        spec = RUNS[rid]
        print(f"[{_dt.datetime.now(_dt.timezone.utc):%H:%M:%S}] run {rid} {spec.name}: {spec.what} "
              f"(load {load_average()})", file=sys.stderr, flush=True)
        rec = run_isolated(rid, args) if isolate else run_one(rid, args)
        records[spec.name] = rec
        if "error" not in rec:
            shown = rec.get("summary", {}).get("ms_per_batch", rec.get("episodes_per_s"))
            print(f"    -> {shown} ({'ms/batch' if 'summary' in rec else 'episodes/s'}), "
                  f"compile {rec['timing'].get('compile_s')} s, peak RSS {rec['peak_rss_mb']} MB",
                  file=sys.stderr, flush=True)
    load_end = load_average()
    print_table(records, load_start, load_end)

    record = {
        "schema": "imaginejax.benchmarks.duet_speed/1",
        "created_utc": started.isoformat(timespec="seconds"),
        "finished_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "machine": machine_info(),
        "load_avg_start": load_start, "load_avg_end": load_end,
        "git": git_info(),
        "command": " ".join([Path(sys.argv[0]).name] + (sys.argv[1:] if argv is None else list(argv))),
        "options": {"argmax_steps": args.argmax_steps, "batch": args.batch, "dtype": args.dtype, "quick": args.quick, "warmup": args.warmup, "repeats": args.repeats, "eval": args.eval,
                    "teacher_steps": args.teacher_steps, "text_len": args.text_len, "n_max": args.n_max,
                    "split": args.split, "optimizer": args.optimizer, "seed": args.seed,
                    "isolated_processes": isolate, "full_set": args.full_set, "tiny_set": args.tiny_set,
                    "agent_set": args.agent_set, "cpu_devices": args.cpu_devices},
        "original_pytorch": ORIGINAL,
        "targets_episodes_per_s": TARGETS,
        "runs": records,
    }
    if not args.no_write:
        out = Path(args.out) if args.out else \
            RESULTS_DIR / f"{socket.gethostname()}-{started:%Y-%m-%d-%H%M%S}.json"
        write_json_atomic(out, record)
        print(f"\nJSON record: {out}")
    return 0 if all("error" not in r for r in records.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
