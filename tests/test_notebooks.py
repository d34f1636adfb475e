"""Every notebook in notebooks/ (py:percent text) converts with jupytext, executes with nbclient on a
kernel that runs THIS interpreter (a kernelspec written to a temporary folder), raises no error and
shows at least one picture."""
import json
import os
import pathlib
import sys
import time

import pytest

jupytext = pytest.importorskip("jupytext")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

ROOT = pathlib.Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.py"))
KERNEL = "imaginejax-test-python"
# Notebooks that take more than 20 s on the 2-core CI machine.
SLOW = {"01_conversion_and_parity.py", "02_data_and_imaginations.py", "03_navigation.py",
        "04_attention_pivots.py"}


@pytest.fixture(scope="module")
def kernel_name(tmp_path_factory):
    """A kernelspec pointing at sys.executable, found first through JUPYTER_PATH, with this checkout first on
    its PYTHONPATH (the notebooks run from notebooks/, where an installed imaginejax, maybe another
    checkout's, would otherwise be imported)."""
    root = tmp_path_factory.mktemp("jupyter")
    spec = root / "kernels" / KERNEL
    spec.mkdir(parents=True)
    path = os.pathsep.join([str(ROOT)] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else []))
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "imaginejax tests", "language": "python", "env": {"PYTHONPATH": path},
    }))
    old = os.environ.get("JUPYTER_PATH")
    os.environ["JUPYTER_PATH"] = str(root) + (os.pathsep + old if old else "")
    yield KERNEL
    if old is None:
        os.environ.pop("JUPYTER_PATH", None)
    else:
        os.environ["JUPYTER_PATH"] = old


def test_notebooks_present():
    names = {p.name for p in NOTEBOOKS}
    assert {"01_conversion_and_parity.py", "02_data_and_imaginations.py", "03_navigation.py",
            "04_attention_pivots.py"} <= names


def _params():
    return [pytest.param(p, id=p.stem, marks=[pytest.mark.slow] if p.name in SLOW else []) for p in NOTEBOOKS]


@pytest.mark.parametrize("path", _params())
def test_notebook_executes_and_shows_pictures(path, kernel_name):
    nb = jupytext.read(path)
    assert any(c.cell_type == "code" for c in nb.cells), f"{path.name}: no code cells"
    client = nbclient.NotebookClient(nb, kernel_name=kernel_name, timeout=240,
                                     resources={"metadata": {"path": str(path.parent)}})
    t0 = time.perf_counter()
    client.execute()
    elapsed = time.perf_counter() - t0
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    errors = [o for o in outputs if o.get("output_type") == "error"]
    assert not errors, f"{path.name}: {errors[0].get('ename')}: {errors[0].get('evalue')}"
    images = [o for o in outputs if o.get("output_type") in ("display_data", "execute_result")
              and "image/png" in o.get("data", {})]
    assert images, f"{path.name}: no picture was shown"
    # the interpreter check: the kernel ran this venv's python
    exe = [o for o in outputs if o.get("output_type") == "stream" and "kernel python:" in o.get("text", "")]
    assert exe and sys.executable in exe[0]["text"], f"{path.name}: kernel interpreter not reported / not ours"
    print(f"{path.name}: {elapsed:.1f} s, {len(images)} pictures")
