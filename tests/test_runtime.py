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
