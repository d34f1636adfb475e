"""Test-wide setup: 4 host CPU devices (sharding tests), a compilation cache shared by this run's
processes, and the in-repo data paths."""
import os
import pathlib
import shutil
import tempfile

# Must happen before jax is imported anywhere.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Many tests compile the same program (a module fixture in each xdist worker, the same tiny training
# program in several tests): JAX's persistent compilation cache lets the second compile be a load. The
# directory is made by the first process (the xdist controller, whose environment the workers and
# subprocesses inherit) and removed when its session ends, so every run starts cold, like a fresh
# machine. A JAX_COMPILATION_CACHE_DIR set by the user is used as it is and kept.
_OWN_CACHE = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _OWN_CACHE = tempfile.mkdtemp(prefix="imaginejax-tests-jax-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _OWN_CACHE
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")

import pytest  # noqa: E402


def pytest_configure(config):
    # which project modules the selected tests import: the fast tier must import every one
    from module_imports import ModuleImports
    config.pluginmanager.register(ModuleImports(config), "imaginejax-module-imports")


def pytest_sessionfinish(session, exitstatus):
    if _OWN_CACHE is not None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)

TESTS_DIR = pathlib.Path(__file__).resolve().parent
DATA_DIR = TESTS_DIR / "data"
REFERENCE_DIR = DATA_DIR / "reference"


@pytest.fixture(scope="module")
def cheap_xla_compile():
    """tests/cheap_compile.py's cheap XLA:CPU build for every program a module compiles (opt in with
    ``pytestmark = pytest.mark.usefixtures("cheap_xla_compile")``; read that module's limits first)."""
    from cheap_compile import cheap_compile

    with cheap_compile():
        yield


@pytest.fixture(scope="session")
def reference_dir() -> pathlib.Path:
    return REFERENCE_DIR


@pytest.fixture(scope="session")
def data_dir() -> pathlib.Path:
    return DATA_DIR
