"""The three research notebooks run top to bottom under SHWM_SMOKE=1 (nbclient, in memory).

The notebooks in git carry no outputs, and executing them must not modify them: each is read,
executed in memory by a fresh kernel whose working directory is ``notebooks/`` and whose
environment is this process's (so ``JAX_COMPILATION_CACHE_DIR`` from ``conftest.py`` is
inherited and programs compiled by ``test_experiments.py`` are reused), and thrown away.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NB_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = ("01_quickstart.ipynb", "02_paper_tables.ipynb", "03_uncertainty.ipynb")


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_is_stored_without_outputs(name):
    nb = nbformat.read(NB_DIR / name, as_version=4)
    nbformat.validate(nb)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{name}: outputs are not stripped"
    assert any("SHWM_SMOKE" in c.source for c in nb.cells), f"{name} has no SMOKE switch"


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs_under_smoke(name, monkeypatch):
    monkeypatch.setenv("SHWM_SMOKE", "1")
    path = NB_DIR / name
    before = hashlib.sha256(path.read_bytes()).hexdigest()
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(NB_DIR)}}
    )
    client.execute()  # raises CellExecutionError naming the cell on any error
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert any(o.output_type == "display_data" and "image/png" in o.get("data", {}) for o in outputs), (
        f"{name} displayed no figure"
    )
    assert hashlib.sha256(path.read_bytes()).hexdigest() == before, f"executing {name} modified the file"
