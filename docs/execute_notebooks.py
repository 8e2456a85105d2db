"""Executes the notebooks and stores them with their outputs, so that the repository page shows the plots.

    python docs/execute_notebooks.py [NAME ...]     # default: every notebook under notebooks/

Each runs in a temporary folder (its own small table solved there, ``GPI_NOTEBOOK_TABLE`` a missing
file), with matplotlib's inline backend; cell timings are not recorded, so a rerun changes only
what the code prints. ``tests/test_notebooks.py`` re-executes them and checks every stored picture
comes back.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str]) -> None:
    import nbclient
    import nbformat

    names = argv or sorted(p.stem for p in (ROOT / "notebooks").glob("*.ipynb"))
    # No progress bars in the stored outputs (the page shows them as lines of text).
    os.environ.update(MPLBACKEND="module://matplotlib_inline.backend_inline", JAX_PLATFORMS="cpu",
                      GPI_NOTEBOOK_TABLE="notebook_table.h5", TQDM_DISABLE="1",
                      PYTHONWARNINGS="ignore:IProgress not found")
    for name in names:
        path = ROOT / "notebooks" / f"{name}.ipynb"
        nb = nbformat.read(path, as_version=4)
        with tempfile.TemporaryDirectory() as folder:
            nbclient.NotebookClient(nb, timeout=1200, kernel_name="python3", record_timing=False,
                                    resources={"metadata": {"path": folder}}).execute()
        nbformat.write(nb, path)
        print(f"{path.relative_to(ROOT)}: {path.stat().st_size / 2**20:.2f} MiB")


if __name__ == "__main__":
    main(sys.argv[1:])
