"""The folders show the architecture: no folder imports a folder that imports it (directly or through
others), and the layers hold (the loaders never import the agents, the evaluator, the imagination
pipeline or the builders). Read from the sources' import statements (module level and function level)."""
from __future__ import annotations

import ast
import pathlib

REPO = pathlib.Path(__file__).resolve().parent.parent
# top-level folders installed inside the package (pyproject's package-dir)
MAPPED = {"train": "train", "checkpoints_convert": "checkpoints_convert"}


def unit_of(module: str) -> str | None:
    """The folder a module belongs to: ``imaginejax.<sub>`` for the package's folders and top-level modules,
    ``train`` / ``checkpoints_convert`` for the mapped folders (either spelling); None outside the project."""
    parts = module.split(".")
    if parts[0] in MAPPED:
        return parts[0]
    if parts[0] != "imaginejax" or len(parts) == 1:
        return None
    return parts[1] if parts[1] in MAPPED else f"imaginejax.{parts[1]}"


def module_name(path: pathlib.Path) -> str:
    rel = path.relative_to(REPO).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def import_edges() -> dict[str, dict[str, set[str]]]:
    """{folder: {imported folder: {importing modules}}}."""
    edges: dict[str, dict[str, set[str]]] = {}
    for top in ("imaginejax", *MAPPED):
        for path in sorted((REPO / top).rglob("*.py")):
            name = module_name(path)
            src = unit_of(name)
            package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    targets = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom):
                    if node.level:
                        base = package.split(".")[: len(package.split(".")) - node.level + 1]
                        targets = [".".join(base + ([node.module] if node.module else []))]
                    else:
                        targets = [node.module]
                else:
                    continue
                for t in targets:
                    dst = unit_of(t)
                    if dst and dst != src:
                        edges.setdefault(src, {}).setdefault(dst, set()).add(name)
    return edges


def test_no_import_cycle_between_folders():
    edges = import_edges()
    assert "imaginejax.data" in edges and "train" in edges   # the scan sees the project

    def reaches(a, b, seen):
        for n in edges.get(a, {}):
            if n == b:
                return True
            if n not in seen:
                seen.add(n)
                if reaches(n, b, seen):
                    return True
        return False

    cycles = sorted(f"{a} -> {b} ({', '.join(sorted(mods))})" for a, out in edges.items() for b, mods in out.items()
                    if reaches(b, a, set()))
    assert not cycles, "folders that import each other:\n" + "\n".join(cycles)


def test_the_loaders_and_the_models_stay_at_the_bottom():
    edges = import_edges()
    above = {"imaginejax.agents", "imaginejax.eval", "imaginejax.imagine", "imaginejax.builders", "imaginejax.viz",
             "imaginejax.analysis", "imaginejax.testing", "train", "checkpoints_convert"}
    for low in ("imaginejax.data", "imaginejax.models", "imaginejax.env", "imaginejax.optim"):
        bad = sorted(set(edges.get(low, {})) & above)
        assert not bad, f"{low} imports {bad}: {[sorted(edges[low][b]) for b in bad]}"


def test_pyproject_installs_every_folder_inside_the_package():
    import tomllib

    tool = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    folders = {module_name(p.parent) for p in (REPO / "imaginejax").rglob("__init__.py")
               if "assets" not in p.relative_to(REPO).parts}
    want = folders | {f"imaginejax.{m}" for m in MAPPED}
    assert sorted(tool["packages"]) == sorted(want)
    assert tool["package-dir"] == {f"imaginejax.{m}": folder for m, folder in MAPPED.items()}


def test_no_top_level_train_or_checkpoints_convert_when_installed(tmp_path):
    """After `pip install -e .`, outside the checkout: `import train` fails, imaginejax.train imports."""
    import json
    import os
    import subprocess
    import sys

    import pytest

    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}

    def run(code):
        return subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)

    where = run("import imaginejax; print(imaginejax.__file__)")
    if where.returncode != 0:
        pytest.skip("imaginejax is not installed (pip install -e .)")
    if pathlib.Path(where.stdout.strip()).resolve().parent.parent != REPO:
        pytest.skip(f"the installed imaginejax is another checkout ({where.stdout.strip()})")
    proc = run("import importlib.util as u, json, imaginejax.train.cli, imaginejax.checkpoints_convert.duet as d\n"
               "print(json.dumps({'train': u.find_spec('train') is not None,\n"
               "                  'checkpoints_convert': u.find_spec('checkpoints_convert') is not None, 'cc': d.__file__}))")
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    assert got["train"] is False and got["checkpoints_convert"] is False
    assert pathlib.Path(got["cc"]).resolve() == REPO / "checkpoints_convert" / "duet.py"
