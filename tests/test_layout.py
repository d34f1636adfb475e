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
             "imaginejax.analysis", "train", "checkpoints_convert"}
    for low in ("imaginejax.data", "imaginejax.models", "imaginejax.env", "imaginejax.optim"):
        bad = sorted(set(edges.get(low, {})) & above)
        assert not bad, f"{low} imports {bad}: {[sorted(edges[low][b]) for b in bad]}"
