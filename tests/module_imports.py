"""Which project modules a test run imports: the fast tier (``-m "not slow"``) must import every module of
imaginejax/, train/ and checkpoints_convert/ (CONTRIBUTING, Tests). tests/conftest.py registers
:class:`ModuleImports`; a run of the whole suite or of the fast tier ends with one line naming the
modules that none of its selected tests imported, and fails when there is one.

Every import request (``import`` statements, ``importlib.import_module``) made by a project module or a
module of tests/ is recorded under who made it: a module's top level while that module initialises, else
the test that is running (its fixtures included). A module counts as imported when it is reached from the
file of a selected test or from a test that ran, through these requests. So a test file whose tests are all
deselected (slow) imports nothing for the fast tier, in whatever order the files were collected, and a
module that only a function imports counts only when a test ran that function. Subprocesses are not seen:
a module that only a subprocess imports is reported.
"""
from __future__ import annotations

import builtins
import importlib
import importlib.util
import pathlib
import sys
from collections import defaultdict

import pytest

REPO = pathlib.Path(__file__).resolve().parent.parent
TESTS = pathlib.Path(__file__).resolve().parent
# folder -> the package it installs as (pyproject's package-dir; imaginejax/__init__.py in a source tree)
FOLDERS = {"imaginejax": "imaginejax", "train": "imaginejax.train", "checkpoints_convert": "imaginejax.checkpoints_convert"}
OUTPUT_KEY = "imaginejax_imported_modules"


def project_modules() -> set[str]:
    """Every module of the three folders, by its import name."""
    names = set()
    for folder, package in FOLDERS.items():
        for path in (REPO / folder).rglob("*.py"):
            parts = path.relative_to(REPO / folder).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            names.add(".".join((package, *parts)))
    return names


class ModuleImports:
    def __init__(self, config):
        self.config = config
        self.project = project_modules()
        self.requests: dict[tuple, set] = defaultdict(set)   # who -> {(name, fromlist, level, package)}
        self.running: str | None = None                      # the nodeid of the test being run
        self.roots: set[tuple] = set()
        self.imported: set[str] | None = None                # the controller's union over the workers
        self._import, self._import_module = builtins.__import__, importlib.import_module
        builtins.__import__, importlib.import_module = self._record_import, self._record_import_module

    # ------------------------------------------------------------------ recording
    def _who(self, globals_) -> tuple | None:
        name = (globals_ or {}).get("__name__")
        if not name:
            return None
        ours = name.split(".")[0] == "imaginejax" or str(globals_.get("__file__", "")).startswith(str(TESTS))
        if not ours:
            return None
        spec = getattr(sys.modules.get(name), "__spec__", None)
        if getattr(spec, "_initializing", False):
            return ("module", name)
        return None if self.running is None else ("test", self.running)

    def _record(self, globals_, name, fromlist, level):
        who = self._who(globals_)
        if who is not None:
            self.requests[who].add((name, tuple(fromlist or ()), level, (globals_ or {}).get("__package__")))

    def _record_import(self, name, globals=None, locals=None, fromlist=(), level=0):
        self._record(globals, name, fromlist, level)
        return self._import(name, globals, locals, fromlist, level)

    def _record_import_module(self, name, package=None):
        absolute = importlib.util.resolve_name(name, package) if name.startswith(".") else name
        self._record(sys._getframe(1).f_globals, absolute, (), 0)
        return self._import_module(name, package)

    def pytest_unconfigure(self):
        builtins.__import__, importlib.import_module = self._import, self._import_module

    # ------------------------------------------------------------------ reaching
    @staticmethod
    def _targets(name, fromlist, level, package):
        try:
            base = importlib.util.resolve_name("." * level + name, package) if level else name
        except (ImportError, ValueError):
            return set()
        return {base, *(f"{base}.{x}" for x in fromlist if x != "*")}

    def reached(self) -> set[str]:
        """The project modules reached from this process's roots (and the packages above them)."""
        seen, todo = set(), list(self.roots)
        while todo:
            who = todo.pop()
            for request in self.requests.get(who, ()):
                for target in self._targets(*request):
                    if target not in seen:
                        seen.add(target)
                        todo.append(("module", target))
        found = {m for m in seen if m in self.project}
        return found | {p for m in found for p in self.project if m.startswith(p + ".")}

    # ------------------------------------------------------------------ hooks
    @pytest.hookimpl(trylast=True)
    def pytest_collection_modifyitems(self, items):
        # after -m / -k deselected theirs: the files that hold a selected test
        self.roots |= {("module", item.module.__name__) for item in items if getattr(item, "module", None)}

    @pytest.hookimpl(wrapper=True)
    def pytest_runtest_protocol(self, item):
        self.running = item.nodeid
        self.roots.add(("test", item.nodeid))
        try:
            return (yield)
        finally:
            self.running = None

    @pytest.hookimpl(optionalhook=True)
    def pytest_testnodedown(self, node, error):
        got = getattr(node, "workeroutput", {}).get(OUTPUT_KEY)
        if got is not None:
            self.imported = (self.imported or set()) | set(got)

    def checked(self) -> bool:
        """Only a run of the whole suite or of the fast tier is checked (a file, -k, --lf is a part; --co runs
        nothing)."""
        opt = self.config.option
        return (self.config.args_source == pytest.Config.ArgsSource.TESTPATHS and not opt.keyword
                and not opt.collectonly
                and not getattr(opt, "deselect", None) and not getattr(opt, "lf", False)
                and not getattr(opt, "failedfirst", False) and not getattr(opt, "stepwise", False)
                and (opt.markexpr or "") in ("", "not slow"))

    def missing(self) -> list[str] | None:
        imported = self.imported
        if imported is None and not hasattr(self.config, "workerinput"):
            imported = self.reached()
        return None if imported is None else sorted(self.project - imported)

    @pytest.hookimpl(trylast=True)
    def pytest_sessionfinish(self, session, exitstatus):
        if hasattr(self.config, "workerinput"):   # an xdist worker: its part goes to the controller
            self.config.workeroutput[OUTPUT_KEY] = sorted(self.reached())
            return
        missing = self.missing()
        if self.checked() and missing and session.exitstatus == pytest.ExitCode.OK:
            session.exitstatus = pytest.ExitCode.TESTS_FAILED

    def pytest_terminal_summary(self, terminalreporter):
        if hasattr(self.config, "workerinput") or not self.checked():
            return
        missing = self.missing()
        if missing is None:
            terminalreporter.write_line("project modules imported: not known (no worker reported them)")
        elif missing:
            terminalreporter.write_line(f"FAILED: {len(missing)} project modules imported by no selected test "
                                        f"(every module needs a fast test, CONTRIBUTING): {', '.join(missing)}",
                                        red=True)
        else:
            terminalreporter.write_line(f"project modules imported by the selected tests: all {len(self.project)}")
