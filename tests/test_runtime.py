"""imaginejax.runtime: when the command re-executes itself on jemalloc, and that it really does."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from imaginejax import runtime as R
from imaginejax.errors import ConfigError


@pytest.fixture
def fake_lib(tmp_path):
    lib = tmp_path / "libjemalloc.so.2"
    lib.write_bytes(b"")
    return str(lib)


def test_plan_preloads_jemalloc_and_keeps_the_rest_of_the_environment(fake_lib):
    env = R.reexec_plan({"PATH": "/bin", "LD_PRELOAD": "/opt/other.so"}, candidates=("/nonexistent.so", fake_lib))
    assert env["LD_PRELOAD"] == f"{fake_lib}:/opt/other.so"  # jemalloc first, the user's preload kept
    assert env["MALLOC_CONF"] == R.DEFAULT_MALLOC_CONF and env["PATH"] == "/bin" and env[R._GUARD] == "1"
    own = R.reexec_plan({"MALLOC_CONF": "narenas:2"}, candidates=(fake_lib,))
    assert own["MALLOC_CONF"] == "narenas:2" and own["LD_PRELOAD"] == fake_lib


def test_plan_goes_on_as_is_when_it_should(fake_lib):
    assert R.reexec_plan({R.ENV_SWITCH: "system"}, candidates=(fake_lib,)) is None
    assert R.reexec_plan({"LD_PRELOAD": "/usr/lib/libjemalloc.so.2"}, candidates=(fake_lib,)) is None
    assert R.reexec_plan({}, candidates=("/nonexistent/libjemalloc.so.2",)) is None   # auto: not installed
    assert R.reexec_plan({R._GUARD: "1"}, candidates=(fake_lib,)) is None            # never loops
    # this test process was not started on jemalloc (pytest is not the imaginejax command)
    assert R.allocator_in_use() == ("jemalloc" if "libjemalloc" in os.environ.get("LD_PRELOAD", "") else "system")


def test_plan_errors_name_the_variable():
    with pytest.raises(ConfigError, match="IMAGINEJAX_ALLOCATOR='tcmalloc'"):
        R.reexec_plan({R.ENV_SWITCH: "tcmalloc"})
    with pytest.raises(ConfigError, match="apt install libjemalloc2"):
        R.reexec_plan({R.ENV_SWITCH: "jemalloc"}, candidates=("/nonexistent/libjemalloc.so.2",))
    with pytest.raises(ConfigError, match="runs without jemalloc"):
        R.reexec_plan({R.ENV_SWITCH: "jemalloc", R._GUARD: "1"}, candidates=("/nonexistent.so",))


def test_cli_reports_a_bad_allocator_setting():
    env = dict(os.environ, **{R.ENV_SWITCH: "bogus"})
    proc = subprocess.run([sys.executable, "-c", "import sys; from imaginejax.cli import main; sys.argv = ['imaginejax']; "
                           "sys.exit(main())"], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "IMAGINEJAX_ALLOCATOR='bogus'" in proc.stderr


@pytest.mark.skipif(R.find_jemalloc() is None, reason="libjemalloc.so.2 is not installed on this machine")
def test_reexec_runs_the_same_command_on_jemalloc():
    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", R.ENV_SWITCH, R._GUARD, "MALLOC_CONF")}
    code = ("import os, sys; from imaginejax.runtime import reexec_with_jemalloc; reexec_with_jemalloc(); "
            "from imaginejax.runtime import allocator_in_use; "
            "print(sys.argv[1:], allocator_in_use(), os.environ['MALLOC_CONF'])")
    proc = subprocess.run([sys.executable, "-c", code, "a", "b c"], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"['a', 'b c'] jemalloc {R.DEFAULT_MALLOC_CONF}"


# ---------------------------------------------------------------------------- the compilation cache


def test_compile_cache_plan_chooses_the_per_user_folder_in_order(tmp_path):
    home = str(tmp_path / "home")
    assert R.default_compile_cache_dir({"HOME": home}) == (f"{home}/.cache/imaginejax/jax", "home")
    assert R.default_compile_cache_dir({"HOME": home, "XDG_CACHE_HOME": "/xdg"}) == ("/xdg/imaginejax/jax",
                                                                                   "XDG_CACHE_HOME")
    env = {"HOME": home, "XDG_CACHE_HOME": "/xdg", R.CACHE_DIR_ENV: "/mine/c"}
    assert R.compile_cache_plan(True, env) == {"enabled": True, "dir": "/mine/c", "source": R.CACHE_DIR_ENV}
    # a JAX_COMPILATION_CACHE_DIR already set (the test suite's own) is used as it is
    env[R.JAX_CACHE_DIR_ENV] = "/tests/c"
    assert R.compile_cache_plan(True, env) == {"enabled": True, "dir": "/tests/c", "source": R.JAX_CACHE_DIR_ENV}
    # --no-compile-cache turns off every cache, that one too; so does JAX's own switch
    assert R.compile_cache_plan(False, env) == {"enabled": False, "dir": None, "source": "--no-compile-cache"}
    assert R.compile_cache_plan(True, {**env, R.JAX_CACHE_ENABLE_ENV: "false"})["enabled"] is False


def test_use_compile_cache_sets_the_environment_and_makes_the_folder(tmp_path):
    env = {"HOME": str(tmp_path)}
    plan = R.use_compile_cache(True, env)
    assert plan == {"enabled": True, "dir": f"{tmp_path}/.cache/imaginejax/jax", "source": "home"}
    assert env[R.JAX_CACHE_DIR_ENV] == plan["dir"] and os.path.isdir(plan["dir"])
    off = {"HOME": str(tmp_path / "other")}
    assert R.use_compile_cache(False, off)["enabled"] is False
    assert off[R.JAX_CACHE_ENABLE_ENV] == "false" and R.JAX_CACHE_DIR_ENV not in off
    assert not (tmp_path / "other").exists()
    # a folder that cannot be made: a warning, and the command runs without the cache
    (tmp_path / "file").write_text("")
    bad = {R.CACHE_DIR_ENV: str(tmp_path / "file" / "c")}
    plan = R.use_compile_cache(True, bad)
    assert plan["enabled"] is False and "error" in plan and bad[R.JAX_CACHE_ENABLE_ENV] == "false"


def _attention_command(tmp_path, reference_dir, name, *flags, cache=None):
    """`imaginejax [flags] analyze attention` on the duet_tiny recording (a small command that compiles a few
    dozen programs) in a fresh process, every compile cached (min compile time 0), compiles and cache hits
    logged. Returns the process and the pivots file it writes."""
    env = {k: v for k, v in os.environ.items() if k not in (R.JAX_CACHE_DIR_ENV, R.JAX_CACHE_ENABLE_ENV)}
    env.update({R.CACHE_DIR_ENV: str(cache or tmp_path / "cache"), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
                "JAX_LOG_COMPILES": "1"})
    out = tmp_path / name
    cmd = [sys.executable, "-m", "imaginejax.cli", *flags, "analyze", "attention", "--recording",
           str(reference_dir / "duet_tiny"), "--run", "teacher", "--out", str(out)]
    return (subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True),
            out / "pivots_teacher.json")


def _finish(proc):
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr[-2000:]
    return stderr.count("Persistent compilation cache hit")


@pytest.mark.slow   # three runs of a real command (~40 s on 2 busy cores)
def test_cli_second_run_is_a_cache_hit_and_no_compile_cache_writes_nothing(tmp_path, reference_dir):
    cache = tmp_path / "cache"
    first, out1 = _attention_command(tmp_path, reference_dir, "first")
    off_cache = tmp_path / "off_cache"
    off, out_off = _attention_command(tmp_path, reference_dir, "off", "--no-compile-cache", cache=off_cache)  # alongside the first
    assert _finish(first) == 0
    entries = sorted(p.name for p in cache.iterdir())
    assert len(entries) > 10 and all(e.endswith("-cache") for e in entries)
    second, out2 = _attention_command(tmp_path, reference_dir, "second")
    hits = _finish(second)
    assert hits == len(entries)                                 # every program loaded, none compiled again
    assert sorted(p.name for p in cache.iterdir()) == entries   # and nothing new written
    assert out2.read_bytes() == out1.read_bytes()
    assert _finish(off) == 0 and not off_cache.exists()
    assert out_off.read_bytes() == out1.read_bytes()


# ------------------------------------------------------------------------------ --cpu-devices


def test_cpu_devices_split_the_cpu_and_a_data_mesh_runs_on_them():
    # XLA_FLAGS of the suite ask for 4 host devices: the setting wins, as it does for the command
    code = ("import jax, jax.numpy as jnp, numpy as np; from imaginejax.runtime import set_cpu_devices; "
            "from imaginejax import parallel; n = set_cpu_devices(2); mesh = parallel.data_mesh(); "
            "x = parallel.shard_batch(np.arange(8.0).reshape(4, 2), mesh); "
            "y = jax.jit(lambda a: a * 2)(x); "
            "print(n, jax.device_count(), parallel.data_size(mesh), len(y.sharding.device_set), float(y.sum()), "
            "set_cpu_devices(2))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu"))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["2", "2", "2", "2", "56.0", "2"]


def test_cpu_devices_refused_once_jax_has_started(tmp_path, capsys):
    import jax

    from imaginejax import cli

    have = len(jax.devices("cpu"))
    assert R.set_cpu_devices(have) == have   # what JAX has already: nothing to change
    with pytest.raises(ConfigError, match=f"JAX has started with {have} CPU device"):
        R.set_cpu_devices(have + 1)
    with pytest.raises(ConfigError, match="must be >= 1"):
        R.set_cpu_devices(0)
    # the command: one error line naming the option, before the sub-command runs
    assert cli.main(["--cpu-devices", str(have + 1), "data", "check",
                     "--data-dir", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: --cpu-devices {have + 1}: JAX has started with {have} CPU device(s) already "
                   "(set it before anything runs on a device)"]
