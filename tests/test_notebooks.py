"""The notebooks run top to bottom (nbclient, the venv's python as the python3 kernel, matplotlib's
inline backend on the Agg canvas) with small settings, draw their figures, and are committed without outputs."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import nbformat
import pytest
from jupyter_client.manager import KernelManager
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
GRID_S1 = Path(__file__).resolve().parents[2] / "shared" / "data" / "grid_s1"

SMALL = {
    "01_walkthrough.ipynb": {"SECONDS": 6.0, "TEST_SECONDS": 2.0, "SIZE": 64, "STATES": 4},
    "02_gradient_parent_fitting.ipynb": {
        "SECONDS": 4.0,
        "SIZE": 64,
        "N_FRAMES": 6,
        "SIMPLEX_ITER": 60,
        "GRADIENT_ITER": 15,
    },
    "03_real_speaker.ipynb": {"GRID": str(GRID_S1), "N_TRAIN": 8, "N_TEST": 2},
}


FIGURES = {"01_walkthrough.ipynb": 8, "02_gradient_parent_fitting.ipynb": 4, "03_real_speaker.ipynb": 4}
"""Figures each notebook draws (at least)."""


def _with_parameters(book: nbformat.NotebookNode, values: dict[str, object]) -> nbformat.NotebookNode:
    """Insert an override cell after the cell tagged ``parameters`` (what papermill does)."""
    index = next(i for i, cell in enumerate(book.cells) if "parameters" in cell.metadata.get("tags", []))
    for name in values:
        assert f"{name} = " in book.cells[index].source, f"{name} is not a parameter"
    source = "\n".join(f"{name} = {value!r}" for name, value in values.items())
    book.cells.insert(index + 1, nbformat.v4.new_code_cell(source, id="test-parameters"))
    return book


@pytest.mark.parametrize("name", sorted(SMALL))
def test_notebook_runs_top_to_bottom(name, tmp_path):
    path = NOTEBOOKS / name
    book = nbformat.read(path, as_version=4)
    nbformat.validate(book)
    assert all(
        not cell.get("outputs") and cell.get("execution_count") is None
        for cell in book.cells
        if cell.cell_type == "code"
    )
    book = _with_parameters(book, SMALL[name])
    # matplotlib-inline: figures drawn by the Agg canvas and kept as PNG outputs (no display needed,
    # and the test can see that they were drawn); plain "Agg" would draw nothing on plt.show()
    env = dict(os.environ, MPLBACKEND="module://matplotlib_inline.backend_inline")
    manager = KernelManager(kernel_name="python3")
    manager.kernel_spec.argv = [
        sys.executable,
        "-m",
        "ipykernel_launcher",
        "-f",
        "{connection_file}",
    ]  # this venv's python
    client = NotebookClient(book, km=manager, timeout=600, resources={"metadata": {"path": str(tmp_path)}})
    try:
        client.execute(env=env)
    except CellExecutionError as e:  # pragma: no cover - the message is the failing cell and its traceback
        pytest.fail(f"{name}: {e}")
    errors = [o for cell in book.cells for o in cell.get("outputs", []) if o.output_type == "error"]
    assert errors == []
    figures = [o for cell in book.cells for o in cell.get("outputs", []) if "image/png" in o.get("data", {})]
    assert len(figures) >= FIGURES[name]
