"""Imports sit at the top of their module; one inside a function says why it is there (an optional
dependency, a heavy import kept out of `imaginejax --help`, a cycle) in a comment on its line or on the
line above it (one comment above a group of consecutive imports covers the group). Read from the sources:
no import, no compile."""
from __future__ import annotations

import ast
import io
import pathlib
import tokenize

REPO = pathlib.Path(__file__).resolve().parent.parent
FOLDERS = ("imaginejax", "train", "checkpoints_convert")

# Files with function-local imports that still lack the comment, and why they are not fixed yet.
KNOWN: dict[str, str] = {}


def _statement_lists(node):
    for name in ("body", "orelse", "finalbody"):
        stmts = getattr(node, name, None)
        if isinstance(stmts, list) and stmts and isinstance(stmts[0], ast.stmt):
            yield stmts
    for handler in getattr(node, "handlers", ()):
        yield handler.body
    for case in getattr(node, "cases", ()):
        yield case.body


def unexplained_imports(path: pathlib.Path) -> list[str]:
    """'line: statement' of every function-local import of ``path`` without a comment."""
    source = path.read_text()
    lines = source.splitlines()
    comments = {tok.start[0] for tok in tokenize.generate_tokens(io.StringIO(source).readline)
                if tok.type == tokenize.COMMENT}
    comment_only = {n for n in comments if lines[n - 1].lstrip().startswith("#")}
    bad = []

    def check(stmts):
        group_start = None   # the first statement of the current run of imports
        for s in stmts:
            if not isinstance(s, (ast.Import, ast.ImportFrom)):
                group_start = None
                continue
            if group_start is None:
                group_start = s
            own = any(n in comments for n in range(s.lineno, s.end_lineno + 1))
            above = group_start.lineno - 1 in comment_only
            if not (own or above):
                bad.append(f"{s.lineno}: {lines[s.lineno - 1].strip()}")

    def walk(node, in_function):
        for stmts in _statement_lists(node):
            if in_function:
                check(stmts)
            for s in stmts:
                walk(s, in_function or isinstance(s, (ast.FunctionDef, ast.AsyncFunctionDef)))

    walk(ast.parse(source, str(path)), False)
    return bad


def _sources():
    for folder in FOLDERS:
        yield from sorted((REPO / folder).rglob("*.py"))


def test_every_function_local_import_says_why():
    found = {str(p.relative_to(REPO)): unexplained_imports(p) for p in _sources()}
    assert "train/cli.py" in found and "imaginejax/cli.py" in found   # the scan sees the project
    bad = {f: lines for f, lines in found.items() if lines and f not in KNOWN}
    assert not bad, ("function-local imports without a comment saying why (optional, heavy, a cycle); "
                     "hoist them to the module's top or say why:\n"
                     + "\n".join(f"{f}:{line}" for f, lines in sorted(bad.items()) for line in lines))
    stale = sorted(f for f in KNOWN if not found.get(f))
    assert not stale, f"no longer exceptions (take them out of KNOWN): {stale}"


def test_the_check_reads_groups_and_comments(tmp_path):
    src = tmp_path / "m.py"
    src.write_text(
        "def f():\n"
        "    # lazy, heavy: the comment covers the group below\n"
        "    import json\n"
        "\n"
        "    import os\n"
        "    x = 1\n"
        "    import re\n"
        "    import sys  # lazy: its own comment\n"
        "    s = '# not a comment'; import glob\n"
        "    if x:\n"
        "        import math\n"
        "    return json, os, re, sys, glob, math\n"
        "import csv\n")
    assert unexplained_imports(src) == ["7: import re", "9: s = '# not a comment'; import glob",
                                        "11: import math"]
