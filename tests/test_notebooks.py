"""The notebooks run end to end on a small grid (nbclient), and are stored executed, pictures included.

``python docs/execute_notebooks.py`` stores them so; here each stored picture must come back when
the notebook runs again.

Each notebook is executed in a temporary folder with ``GPI_NOTEBOOK_TABLE`` pointing at a missing file,
so it solves its own small table first (``GPI_NOTEBOOK_NX``, 9 here). The PNG figures of the executed
notebooks are written next to them; set ``GPI_NOTEBOOK_FIGS`` to a folder to keep copies.
"""

from __future__ import annotations

import base64
import os
import pathlib
import shutil

import pytest

pytestmark = pytest.mark.slow  # see pyproject's markers: left out by -m 'not slow'

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

ROOT = pathlib.Path(__file__).resolve().parents[1]
NOTEBOOKS = ("value_slices", "closed_loop", "own_vehicle", "any_mdp", "horizons_and_probabilities")


def save_figures(nb, folder: pathlib.Path, stem: str) -> list[pathlib.Path]:
    """Writes every ``image/png`` output of ``nb`` as ``stem_<cell>_<n>.png``; returns the paths."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, cell in enumerate(nb.cells):
        for j, out in enumerate(cell.get("outputs", [])):
            data = out.get("data", {})
            if "image/png" in data:
                path = folder / f"{stem}_cell{i:02d}_{j}.png"
                path.write_bytes(base64.b64decode(data["image/png"]))
                paths.append(path)
    return paths


def _images(nb) -> list[int]:
    """The indices of the code cells that show a picture."""
    return [i for i, cell in enumerate(nb.cells) if cell.cell_type == "code"
            and any("image/png" in out.get("data", {}) for out in cell.get("outputs", []))]


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_is_stored_executed_with_its_pictures(name):
    nb = nbformat.read(ROOT / "notebooks" / f"{name}.ipynb", as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert all(c.execution_count is not None for c in code), f"{name}: stored unexecuted"
    assert not [o for c in code for o in c.outputs if o.get("output_type") == "error"], f"{name}: stored with an error"
    assert _images(nb), f"{name}: stored without a picture"
    assert any(c.cell_type == "markdown" for c in nb.cells)


def test_the_stored_notebooks_are_modest():
    total = sum((ROOT / "notebooks" / f"{name}.ipynb").stat().st_size for name in NOTEBOOKS)
    assert total < 5 * 2**20, f"the notebooks take {total / 2**20:.1f} MiB"


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs(name, tmp_path, monkeypatch):
    monkeypatch.setenv("GPI_NOTEBOOK_TABLE", str(tmp_path / "missing.h5"))
    monkeypatch.setenv("GPI_NOTEBOOK_NX", "9")
    monkeypatch.setenv("GPI_NOTEBOOK_STEPS", "60")
    monkeypatch.setenv("GPI_NOTEBOOK_SEEDS", "2")
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    src = ROOT / "notebooks" / f"{name}.ipynb"
    nb = nbformat.read(src, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError on the first failing cell
    errors = [out for cell in nb.cells if cell.cell_type == "code" for out in cell.outputs
              if out.get("output_type") == "error"]
    assert not errors, errors
    assert not list(tmp_path.glob("*.png")), "the notebook left a picture in its working folder"
    stored = _images(nbformat.read(src, as_version=4))
    assert set(stored) <= set(_images(nb)), f"{name}: cells {sorted(set(stored) - set(_images(nb)))} lost their picture"
    nbformat.write(nb, tmp_path / f"{name}.executed.ipynb")
    figs = save_figures(nb, tmp_path / "figures", name)
    assert figs, f"{name} produced no figure"
    keep = os.environ.get("GPI_NOTEBOOK_FIGS")
    if keep:
        pathlib.Path(keep).mkdir(parents=True, exist_ok=True)
        for f in figs:
            shutil.copy(f, pathlib.Path(keep) / f.name)
