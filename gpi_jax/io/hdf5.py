"""Reading an HDF5 file that may be damaged or hostile: one-line errors, and no data from outside it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["check_storage", "plain_attrs", "read_hdf5"]


def read_hdf5(path: Path, where: str, read, error: type[Exception]):
    """``read(f)`` on ``path`` open in HDF5; any failure of a damaged file becomes a one-line ``error``."""
    import h5py

    try:
        f = h5py.File(path, "r")
    except Exception as exc:  # noqa: BLE001 - h5py raises several kinds on a damaged file
        raise error(f"{where} is not a readable HDF5 file (truncated or corrupt?): "
                    f"{' '.join(str(exc).split())}") from None
    try:
        with f:
            return read(f)
    except error:
        raise
    except Exception as exc:  # noqa: BLE001 - a damaged file fails in many places; all are the file's fault
        raise error(f"{where} could not be read (corrupt?): {type(exc).__name__}: "
                    f"{' '.join(str(exc).split())}") from None


def check_storage(f, where: str, error: type[Exception]) -> None:
    """Raises ``error`` unless every object of the open HDF5 file ``f`` is stored in the file itself.

    Links (soft, external) are refused before they are followed, so that one to a FIFO or a device
    cannot block the reader; so are datasets stored elsewhere (external raw storage, virtual) and
    objects that are neither groups nor datasets (committed datatypes).
    """
    import h5py

    def visit(group, prefix):
        for name in group:
            link = group.get(name, getlink=True)
            if not isinstance(link, h5py.HardLink):
                raise error(f"{where}: {prefix}{name} is a {type(link).__name__}; tables hold their data themselves")
            obj = group[name]
            if isinstance(obj, h5py.Group):
                visit(obj, f"{prefix}{name}/")
            elif not isinstance(obj, h5py.Dataset):
                raise error(f"{where}: {prefix}{name} is a {type(obj).__name__}, expected a group or a dataset")
            elif obj.external or obj.is_virtual:
                raise error(f"{where}: dataset {prefix}{name} is stored outside the file")

    visit(f, "")


def plain_attrs(attrs) -> dict[str, Any]:
    """HDF5 attributes as plain Python values (text decoded, arrays as lists, numpy scalars as Python ones)."""
    return {k: (v.decode("utf-8", "replace") if isinstance(v, bytes) else v.tolist() if isinstance(v, np.ndarray)
                else v.item() if isinstance(v, np.generic) else v) for k, v in attrs.items()}
