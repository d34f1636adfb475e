"""Process set-up for CPU hosts: run XLA:CPU on jemalloc instead of glibc's malloc when it is installed.

Why: XLA:CPU allocates the buffers of every execution with malloc and frees them when it returns.
glibc hands large blocks back to the kernel (munmap; its per-thread arenas are deleted and re-created),
so the next call faults every page in again. The full-size DUET-Imagine train step touches ~3 GB of
fresh pages per call that way (786k minor page faults and 2 s of system time per step on the 2-core
project VM); glibc's tunables did not cure it (``mmap_threshold`` is capped at 32 MiB,
``mmap_max=0`` + ``arena_max=1`` removed the faults but serialised the threads: slower). jemalloc
keeps freed pages for reuse: the same step ran 9.6 s instead of 11.9 s, with 0.08 s of system time
(benchmarks/README.md, round 4).

The allocator of a process is fixed when it starts, so :func:`reexec_with_jemalloc` re-executes the
current command (``sys.orig_argv``) once with ``LD_PRELOAD`` set. The ``imaginejax`` command and the
benchmark scripts call it first thing; library code never does. ``IMAGINEJAX_ALLOCATOR``:
``auto`` (default: jemalloc if a libjemalloc.so.2 is found, else the system allocator), ``system``
(never re-execute), ``jemalloc`` (require it: a ConfigError if it is not installed). Debian / Ubuntu:
``apt install libjemalloc2``. ``MALLOC_CONF`` defaults to ``dirty_decay_ms:-1,muzzy_decay_ms:-1``
(freed pages are never returned, so the process stays at its peak RSS); a ``MALLOC_CONF`` of your own
is kept.
"""
from __future__ import annotations

import os
import sys
from typing import Mapping, Sequence

from imaginejax.errors import ConfigError

ENV_SWITCH = "IMAGINEJAX_ALLOCATOR"
MODES = ("auto", "system", "jemalloc")
DEFAULT_MALLOC_CONF = "dirty_decay_ms:-1,muzzy_decay_ms:-1"
JEMALLOC_CANDIDATES = (
    "/usr/lib/x86_64-linux-gnu/libjemalloc.so.2",
    "/usr/lib/aarch64-linux-gnu/libjemalloc.so.2",
    "/usr/lib64/libjemalloc.so.2",
    "/usr/lib/libjemalloc.so.2",
    "/usr/local/lib/libjemalloc.so.2",
)
_GUARD = "_IMAGINEJAX_ALLOCATOR_REEXEC"   # set in the re-executed process: never loop


def find_jemalloc(candidates: Sequence[str] = JEMALLOC_CANDIDATES) -> str | None:
    """The first existing libjemalloc.so.2 of ``candidates``, or None."""
    return next((c for c in candidates if os.path.isfile(c)), None)


def _asks_for_jemalloc(environ: Mapping[str, str]) -> bool:
    return "libjemalloc" in environ.get("LD_PRELOAD", "")


def allocator_in_use() -> str:
    """'jemalloc' when jemalloc is loaded in this process (its mappings in /proc/self/maps; where that
    cannot be read, whether LD_PRELOAD names it), else 'system'."""
    try:
        with open("/proc/self/maps") as f:
            return "jemalloc" if "libjemalloc" in f.read() else "system"
    except OSError:
        return "jemalloc" if _asks_for_jemalloc(os.environ) else "system"


def reexec_plan(environ: Mapping[str, str] = os.environ,
                candidates: Sequence[str] = JEMALLOC_CANDIDATES) -> dict[str, str] | None:
    """The environment to re-execute with, or None to go on as is (see the module docstring)."""
    mode = environ.get(ENV_SWITCH, "auto").strip().lower() or "auto"
    if mode not in MODES:
        raise ConfigError(f"{ENV_SWITCH}={environ[ENV_SWITCH]!r}: expected one of {', '.join(MODES)}")
    if mode == "system" or _asks_for_jemalloc(environ):
        return None
    if environ.get(_GUARD):
        # re-executed already and jemalloc is still not in LD_PRELOAD: the loader dropped it
        if mode == "jemalloc":
            raise ConfigError(f"{ENV_SWITCH}=jemalloc: LD_PRELOAD was set but the process runs without jemalloc")
        return None
    lib = find_jemalloc(candidates)
    if lib is None:
        if mode == "jemalloc":
            raise ConfigError(f"{ENV_SWITCH}=jemalloc but no libjemalloc.so.2 in {', '.join(candidates)} "
                              "(Debian / Ubuntu: apt install libjemalloc2)")
        return None
    env = dict(environ)
    env["LD_PRELOAD"] = lib + (":" + environ["LD_PRELOAD"] if environ.get("LD_PRELOAD") else "")
    env.setdefault("MALLOC_CONF", DEFAULT_MALLOC_CONF)
    env[_GUARD] = "1"
    return env


def reexec_with_jemalloc() -> None:
    """Re-execute this process's command line with jemalloc preloaded when the plan says so (returns
    only when it does not). Call it before any work: everything done before is done twice."""
    env = reexec_plan()
    if env is None:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, list(sys.orig_argv), env)


# ----------------------------------------------------------------------------------------------
# Compile time, from JAX's own events


class CompileClock:
    """Sums JAX's own compile events (tracing, lowering to MLIR, XLA backend compile) while active.

        with CompileClock() as clock:
            run()
        clock.summary()   # {'trace_s', 'lower_s', 'backend_compile_s', 'compile_s'}

    One JAX listener serves every clock of the process (listeners cannot be removed), so clocks may be
    made as often as needed; nested or concurrent clocks each count the events while they are active.
    """

    EVENTS = {
        "/jax/core/compile/jaxpr_trace_duration": "trace_s",
        "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
        "/jax/core/compile/backend_compile_duration": "backend_compile_s",
    }
    _active: list["CompileClock"] = []
    _listening = False

    def __init__(self):
        self.totals = {v: 0.0 for v in self.EVENTS.values()}
        if not CompileClock._listening:
            # lazy: `imaginejax` imports this module before jax (the allocator re-exec and the cache variables
            # must come first), so jax is imported only where it is used
            import jax.monitoring

            jax.monitoring.register_event_duration_secs_listener(CompileClock._on_event)
            CompileClock._listening = True

    @staticmethod
    def _on_event(event, duration, **_):
        name = CompileClock.EVENTS.get(event)
        if name is not None:
            for clock in CompileClock._active:
                clock.totals[name] += float(duration)

    def __enter__(self):
        self.totals = {v: 0.0 for v in self.EVENTS.values()}
        CompileClock._active.append(self)
        return self

    def __exit__(self, *exc):
        CompileClock._active.remove(self)

    @property
    def seconds(self) -> float:
        return float(sum(self.totals.values()))

    def summary(self) -> dict:
        out = {k: round(v, 3) for k, v in self.totals.items()}
        out["compile_s"] = round(self.seconds, 3)
        return out


# ----------------------------------------------------------------------------------------------
# JAX's persistent compilation cache, on by default for the `imaginejax` command

CACHE_DIR_ENV = "IMAGINEJAX_CACHE_DIR"
JAX_CACHE_DIR_ENV = "JAX_COMPILATION_CACHE_DIR"
JAX_CACHE_ENABLE_ENV = "JAX_ENABLE_COMPILATION_CACHE"


def default_compile_cache_dir(environ: Mapping[str, str] = os.environ) -> tuple[str, str]:
    """The per-user cache folder and what chose it: ``$IMAGINEJAX_CACHE_DIR`` as it is, else
    ``$XDG_CACHE_HOME/imaginejax/jax``, else ``~/.cache/imaginejax/jax``."""
    if environ.get(CACHE_DIR_ENV):
        return os.path.abspath(os.path.expanduser(environ[CACHE_DIR_ENV])), CACHE_DIR_ENV
    if environ.get("XDG_CACHE_HOME"):
        return os.path.abspath(os.path.join(environ["XDG_CACHE_HOME"], "imaginejax", "jax")), "XDG_CACHE_HOME"
    home = environ.get("HOME") or os.path.expanduser("~")
    return os.path.abspath(os.path.join(home, ".cache", "imaginejax", "jax")), "home"


def compile_cache_plan(enabled: bool = True, environ: Mapping[str, str] = os.environ) -> dict:
    """Where this command's compiled programs are cached: ``{'enabled', 'dir', 'source'}``.

    ``enabled=False`` (``--no-compile-cache``) turns JAX's persistent cache off, also one that
    ``JAX_COMPILATION_CACHE_DIR`` names; a set ``JAX_COMPILATION_CACHE_DIR`` is used as it is (JAX reads
    it itself; the test suite gives each run its own that way); else the per-user folder of
    :func:`default_compile_cache_dir`."""
    if not enabled:
        return {"enabled": False, "dir": None, "source": "--no-compile-cache"}
    if environ.get(JAX_CACHE_ENABLE_ENV, "").strip().lower() in ("0", "false", "no", "off"):
        return {"enabled": False, "dir": None, "source": JAX_CACHE_ENABLE_ENV}
    if environ.get(JAX_CACHE_DIR_ENV):
        return {"enabled": True, "dir": environ[JAX_CACHE_DIR_ENV], "source": JAX_CACHE_DIR_ENV}
    path, source = default_compile_cache_dir(environ)
    return {"enabled": True, "dir": path, "source": source}


def use_compile_cache(enabled: bool = True, environ=os.environ) -> dict:
    """Apply :func:`compile_cache_plan` to this process before anything compiles, and return the plan.

    Sets the environment (JAX reads it when it is imported; subprocesses of the command inherit it) and,
    when JAX is imported already, its config. A per-user folder that cannot be made is reported on
    stderr and the command runs without the cache (``'enabled': False``, ``'error'``). JAX caches a
    program whose compile took at least ``jax_persistent_cache_min_compile_time_secs`` (1 s by default;
    ``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS``); the folder has no size limit unless
    ``JAX_COMPILATION_CACHE_MAX_SIZE`` (bytes, needs the ``filelock`` package) is set, and may be
    deleted at any time."""
    plan = compile_cache_plan(enabled, environ)
    if plan["enabled"] and plan["source"] != JAX_CACHE_DIR_ENV:
        try:
            os.makedirs(plan["dir"], exist_ok=True)
        except OSError as e:
            print(f"imaginejax: warning: compilation cache {plan['dir']} cannot be made ({e.strerror or e}); "
                  "running without it", file=sys.stderr)
            plan = {"enabled": False, "dir": None, "source": plan["source"], "error": str(e)}
    if plan["enabled"]:
        environ[JAX_CACHE_DIR_ENV] = plan["dir"]
    else:
        environ[JAX_CACHE_ENABLE_ENV] = "false"
    if "jax" in sys.modules:
        import jax   # only when already loaded: otherwise the variables above configure it when it is imported

        jax.config.update("jax_enable_compilation_cache", plan["enabled"])
        if plan["enabled"]:
            jax.config.update("jax_compilation_cache_dir", plan["dir"])
    return plan


def set_cpu_devices(n: int) -> int:
    """Split this process's CPU into ``n`` XLA:CPU devices (``jax_num_cpu_devices``) before JAX starts its
    backends, so a data mesh over them (``parallel.data_mesh``) runs ``n`` shards of a batch at once.

    Why: XLA:CPU runs a program's kernels one after another on its one device; a small model's kernels are
    too small to spread over the cores (the tiny DUET-Imagine argmax rollout keeps 1.03 kernels running on
    average on 2 cores: benchmarks/kernel_profile.py), so a core idles. Two devices on the 2-core VM, batch
    8 split 4 + 4, one device and two alternated (benchmarks/README.md, round 9): the tiny argmax rollout
    with 15 decisions 62.6 -> 44.1 ms (medians of 4 runs each); the full-size one no faster (4,031-4,811
    vs 4,058-4,248 ms) with peak RSS 1.9 -> 2.8 GB (params and feature table on each device); the tiny
    DAgger train step no faster (0.97 -> 0.93 iterations/s). Returns the number of CPU devices JAX has."""
    if int(n) < 1:
        raise ConfigError(f"--cpu-devices must be >= 1, got {n}")
    # here, not at the top: this module runs before JAX is imported (the jemalloc re-exec comes first)
    import jax
    from jax._src import xla_bridge   # (same reason) no public API says whether the backends have started

    if xla_bridge.backends_are_initialized():
        have = len(jax.devices("cpu"))
        if have != int(n):
            raise ConfigError(f"--cpu-devices {n}: JAX has started with {have} CPU device(s) already "
                              "(set it before anything runs on a device)")
        return have
    jax.config.update("jax_num_cpu_devices", int(n))
    return len(jax.devices("cpu"))
