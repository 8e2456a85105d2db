"""Safe table writes: what a target may be, the temporary's name, free space, and stale temporaries.

A table is written to a temporary file beside its target and renamed into place. The temporary is
named with its writer's host, boot and PID, so that a later write can tell a dead writer's
leftover from a live writer's file, even on a folder shared between hosts or containers.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path

import numpy as np

from gpi_jax.dp.grid import Grid
from gpi_jax.io.seal import USERBLOCK, is_sealed, seal
from gpi_jax.tempfiles import owner_tag, path_kind, remove_stale_temporaries, temporary_file, temporary_name, unwritable

__all__ = ["check_free_space", "check_target", "owner_tag", "policy_index_dtype", "remove_stale_temporaries",
           "sealed_hdf5", "table_bytes", "temporary_file", "temporary_name"]


def policy_index_dtype(n_controls: int) -> np.dtype:
    """The smallest unsigned integer type that holds ``n_controls - 1``: the stored policy index's."""
    return np.dtype(np.min_scalar_type(max(n_controls - 1, 0)))


def table_bytes(grid: Grid) -> int:
    """Bytes a table of ``grid`` takes on disk, uncompressed (values, policy index, axes, attributes)."""
    index = policy_index_dtype(grid.n_controls).itemsize
    return grid.n_states * (4 + index) + 16 * grid.n_controls + 8 * (grid.nt + grid.nx + grid.ny + grid.nth) + 2**16


@contextlib.contextmanager
def sealed_hdf5(path: Path, *, shared: bool = True):
    """An HDF5 file open for writing on a temporary beside ``path``; sealed and renamed into place on success.

    The file has the seal's user block (:mod:`gpi_jax.io.seal`). On any failure, the temporary is removed
    and the target left as it was. ``shared`` gives the file the umask's permissions (a table others
    read); else it keeps the temporary's 0600 (a checkpoint).
    """
    import h5py

    fd, tmp = temporary_file(path)
    os.close(fd)
    try:
        with h5py.File(tmp, "w", userblock_size=USERBLOCK) as f:
            yield f
        seal(Path(tmp))
        if shared:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would make every table private
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def check_target(path: Path, *, force: bool = False) -> None:
    """Raises ``ValueError`` unless a table may be written at ``path``.

    A non-regular file (a device, a FIFO, a folder, a link to one) is never replaced; an existing
    file that is not a gpi_jax table only with ``force``; the temporary's name must fit the folder.
    """
    try:
        folder_there = path_kind(path) == "dir"  # named below as what a table never replaces
    except OSError:
        folder_there = False  # a name the system refuses: unwritable says why
    problem = None if folder_there else unwritable(path)
    if problem:
        raise ValueError(f"{path} {problem}")
    if path.is_symlink() or (path.exists() and not path.is_file()):
        raise ValueError(f"{path} exists and is not a regular file; a table never replaces it")
    if path.exists() and not force and not is_sealed(path):
        raise ValueError(f"{path} exists and is not a gpi_jax table; pass force=True (--force) to replace it")
    folder = next((q for q in path.parents if q.is_dir()), Path("."))  # the nearest that exists
    try:
        limit = os.pathconf(folder, "PC_NAME_MAX")
    except (OSError, ValueError):
        limit = 255
    if len(temporary_name(path).encode()) > limit:
        raise ValueError(f"the name {path.name!r} is too long: its temporary file would pass the folder's "
                         f"{limit}-byte name limit")


def check_free_space(path: Path, need: int | Grid) -> None:
    """Raises ``OSError`` (ENOSPC) unless the folder of ``path`` has room for ``need`` bytes.

    Args:
        path: the file to be written (its folder need not exist yet: the nearest existing one is asked).
        need: a byte count, or a :class:`Grid`, whose table takes :func:`table_bytes`.
    """
    if isinstance(need, Grid):
        what, need = f"a table of {need.shape}", table_bytes(need)
    elif isinstance(need, (int, np.integer)) and not isinstance(need, bool) and need >= 0:
        what, need = f"{path.name!r}", int(need)
    else:
        raise TypeError(f"need must be a byte count >= 0 or a Grid, got {need!r}")
    folder = path.parent
    while not folder.exists():
        folder = folder.parent
    free = shutil.disk_usage(folder).free
    if free < need:
        raise OSError(28, f"not enough free space in {folder}: {what} needs about {need / 2**20:.1f} MiB, "
                          f"{free / 2**20:.1f} MiB are free")
