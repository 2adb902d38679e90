"""The notebooks: saved without outputs, and each runs top to bottom (tiny mode) without an error.

Every `notebooks/*.ipynb` is picked up. Execution uses nbclient with the `python3` kernel of the interpreter
running the tests (checked by a first injected cell), `AUVJAX_NOTEBOOK_TINY=1` so that each notebook shrinks to
toy sizes, and a temporary working directory so that nothing is written into the repository.
"""
import sys
from pathlib import Path

import nbformat
import pytest

pytestmark = pytest.mark.slow  # every notebook run in a kernel

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
STRIP_HINT = "strip them as notebooks/README.md shows"


def test_notebooks_are_saved_without_outputs():
    assert NOTEBOOKS, f"no notebooks in {NOTEBOOK_DIR}"
    dirty = []
    for path in NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        for i, c in enumerate(nb.cells):
            if c.cell_type == "code" and (c.get("outputs") or c.get("execution_count") is not None):
                dirty.append(f"{path.name} cell {i}")
    assert not dirty, f"notebooks must be committed with outputs stripped ({STRIP_HINT}): {', '.join(dirty)}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs_in_tiny_mode(path, tmp_path, monkeypatch):
    import nbclient

    monkeypatch.setenv("AUVJAX_NOTEBOOK_TINY", "1")
    # Prefer the kernelspec of this environment over a user-wide one named python3.
    monkeypatch.setenv("JUPYTER_PREFER_ENV_PATH", "1")
    # (conftest.py has set fast-compile XLA_FLAGS in os.environ; the kernel inherits them)
    nb = nbformat.read(path, as_version=4)
    nb.cells.insert(0, nbformat.v4.new_code_cell(
        "import sys\n"
        f"assert sys.prefix == {sys.prefix!r}, "
        f"f'kernel python3 runs {{sys.executable}}, not the interpreter of the tests ({sys.executable})'"))
    before = sorted(p.name for p in NOTEBOOK_DIR.iterdir())
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError (with the cell and its traceback) on the first failing cell
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors
    assert sorted(p.name for p in NOTEBOOK_DIR.iterdir()) == before, "the notebook wrote into notebooks/"
