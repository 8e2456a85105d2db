"""The occupancy-grid obstacle: a bool image over a world extent (row 0 the top), from an array, a PNG or shapes.

Conventions as in :mod:`gpi_jax.problem.obstacles`.
"""

from __future__ import annotations

import base64
import dataclasses
import functools
import hashlib
import math
import os
import warnings
import zlib
from typing import Any, ClassVar

import numpy as np

from gpi_jax.problem.shapes import FAR, Shape, check_extent, finite_number

__all__ = ["MAX_MAP_PIXELS", "OccupancyGrid"]

#: The most pixels a map image may declare (4096 x 4096): checked from its header before decoding.
MAX_MAP_PIXELS = 2**24


def _as_shape(obj: Any) -> Any:
    from gpi_jax.problem.obstacles import as_shape  # the face imports this module

    return as_shape(obj)


def _bool_image(value: Any) -> np.ndarray:
    """``value`` as a ``[rows, cols]`` bool array; ValueError unless 2-D booleans (or 0/1 numbers)."""
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):
        arr = np.zeros(())
    if arr.ndim != 2 or min(arr.shape) < 1:
        raise ValueError(f"OccupancyGrid occupied must be a 2-D [rows >= 1, cols >= 1] bool array, got {arr.shape}")
    if arr.dtype != bool and (arr.dtype.kind not in "iuf" or not np.all((arr == 0) | (arr == 1))):
        raise ValueError(f"OccupancyGrid occupied must hold booleans (or 0/1), got dtype {arr.dtype}")
    return np.ascontiguousarray(arr, dtype=bool)


@dataclasses.dataclass(frozen=True)
class OccupancyGrid(Shape):
    """Occupied cells of a bool image over the world rectangle ``extent`` (row 0 = top = largest y).

    ``occupied`` is given as any array-like and stored as bytes: equality and hash are by content.
    Cell size ``dx = (xmax - xmin) / cols`` by ``dy = (ymax - ymin) / rows``.
    """

    occupied: bytes = dataclasses.field(repr=False)  # [rows, cols] bool, C-order bytes (given as an array)
    extent: tuple[float, float, float, float]  # (xmin, xmax, ymin, ymax) [m] of the whole array
    shape: tuple[int, int] = dataclasses.field(init=False)  # (rows, cols)
    kind: ClassVar[str] = "occupancy"

    def __post_init__(self):
        arr = _bool_image(self.occupied)
        object.__setattr__(self, "extent", check_extent("OccupancyGrid", self.extent))
        object.__setattr__(self, "occupied", arr.tobytes())
        object.__setattr__(self, "shape", (int(arr.shape[0]), int(arr.shape[1])))

    @property
    def array(self) -> np.ndarray:
        """``[rows, cols]`` read-only bool array, row 0 at the top (largest y)."""
        return np.frombuffer(self.occupied, dtype=bool).reshape(self.shape)

    @property
    def cell(self) -> tuple[float, float]:
        """Cell size ``(dx, dy)`` [m]."""
        xmin, xmax, ymin, ymax = self.extent
        return ((xmax - xmin) / self.shape[1], (ymax - ymin) / self.shape[0])

    @property
    def digest(self) -> str:
        """SHA-256 hex of the shape, the extent and the bits."""
        return hashlib.sha256(repr((self.shape, self.extent)).encode() + self.occupied).hexdigest()

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Cell-centre coordinates ``xs [cols]``, ``ys [rows]`` [m], both increasing (``ys[0]``: bottom row)."""
        (xmin, _, ymin, _), (dx, dy) = self.extent, self.cell
        return xmin + (np.arange(self.shape[1]) + 0.5) * dx, ymin + (np.arange(self.shape[0]) + 0.5) * dy

    @classmethod
    def from_png(cls, path: str | os.PathLike, extent: Any, threshold: float = 0.5) -> OccupancyGrid:
        """Reads an image (any format matplotlib reads): dark, grey < ``threshold`` (0..1 scale), is occupied.

        RGB(A) becomes grey as ``0.299 R + 0.587 G + 0.114 B`` (alpha ignored); integer images are scaled to 0..1.
        """
        import matplotlib.image
        from PIL import Image

        threshold = finite_number("OccupancyGrid", "threshold", threshold)
        if not os.path.isfile(path):
            raise ValueError(f"occupancy image {str(path)!r} does not exist or is not a regular file")
        guard = Image.MAX_IMAGE_PIXELS
        try:  # the header alone (our limit below, not Pillow's, which would hide the size)
            Image.MAX_IMAGE_PIXELS = None
            with warnings.catch_warnings(), Image.open(path) as im:
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                cols, rows = im.size
        except (OSError, SyntaxError, ValueError) as exc:
            raise ValueError(f"occupancy image {str(path)!r} cannot be read as an image: {exc}") from None
        finally:
            Image.MAX_IMAGE_PIXELS = guard
        if cols * rows > MAX_MAP_PIXELS:
            raise ValueError(f"occupancy image {str(path)!r} declares {cols} x {rows} pixels, more than the "
                             f"{MAX_MAP_PIXELS} a map may have (decoded it would take about "
                             f"{16 * cols * rows / 2**30:.1f} GiB): downscale it")
        try:
            img = np.asarray(matplotlib.image.imread(path))
        except (OSError, SyntaxError, ValueError) as exc:
            raise ValueError(f"occupancy image {str(path)!r} cannot be read as an image: {exc}") from None
        img = img / np.iinfo(img.dtype).max if img.dtype.kind in "iu" else img
        if img.ndim == 3:
            img = img[..., :3] @ np.array([0.299, 0.587, 0.114]) if img.shape[2] >= 3 else img[..., 0]
        if img.ndim != 2:
            raise ValueError(f"occupancy image {str(path)!r} has shape {img.shape}, expected a 2-D image")
        return cls(img < threshold, extent)

    @classmethod
    def from_shapes(cls, shapes: Any, extent: Any, resolution: float) -> OccupancyGrid:
        """Rasterises shapes (or ``(cx, cy, r)`` triples): a cell is occupied if its centre is inside one.

        ``resolution`` [m] is the largest cell side: ``cols = ceil((xmax - xmin) / resolution)``, same for rows.
        """
        xmin, xmax, ymin, ymax = check_extent("OccupancyGrid", extent)
        res = finite_number("OccupancyGrid", "resolution", resolution, positive=True)
        cols, rows = (max(1, math.ceil(length / res - 1e-9)) for length in (xmax - xmin, ymax - ymin))
        xs = xmin + (np.arange(cols) + 0.5) * (xmax - xmin) / cols
        ys = ymax - (np.arange(rows) + 0.5) * (ymax - ymin) / rows  # row 0 at the top
        occ = np.zeros((rows, cols), dtype=bool)
        for shape in shapes:
            occ |= _as_shape(shape).inside(xs[None, :], ys[:, None])
        return cls(occ, (xmin, xmax, ymin, ymax))

    def inside(self, px: Any, py: Any, margin: float = 0.0, xp: Any = np) -> Any:
        """True where ``(px, py)`` [m] is in an occupied cell, or within ``margin`` [m] >= 0 of one.

        Margin 0: exact (outside the extent is free). Margin > 0: the exact distance from the point to the
        occupied cell whose centre is nearest to the centre of the point's (clipped) cell is < margin. That
        distance is never below the true distance to the occupied cells and is typically within half a
        cell of it (worst case 1.5 cell diagonals).
        """
        margin = float(margin)
        if not margin >= 0:
            raise ValueError(f"OccupancyGrid margin must be >= 0 [m], got {margin}")
        px, py = xp.asarray(px), xp.asarray(py)
        (rows, cols), (xmin, _, _, ymax), (dx, dy) = self.shape, self.extent, self.cell
        c, r = xp.floor((px - xmin) / dx), xp.floor((ymax - py) / dy)
        within = (c >= 0) & (c < cols) & (r >= 0) & (r < rows)
        r, c = xp.clip(r, 0, rows - 1).astype(xp.int32), xp.clip(c, 0, cols - 1).astype(xp.int32)
        if margin == 0 or not self.array.any():
            return within & xp.asarray(self.array)[r, c]
        nearest = _fields(self)[0]
        x0, y1 = xmin + xp.asarray(nearest[1])[r, c] * dx, ymax - xp.asarray(nearest[0])[r, c] * dy
        gx = xp.maximum(xp.maximum(x0 - px, px - (x0 + dx)), 0.0)
        gy = xp.maximum(xp.maximum((y1 - dy) - py, py - y1), 0.0)
        return gx**2 + gy**2 < margin**2

    def signed_distance(self, px: Any, py: Any) -> np.ndarray:
        """Approximate signed distance [m] (float64): within the extent, within about one cell of the truth.

        Bilinear interpolation of a cell-centre field: a free cell holds the centre-to-centre distance to the
        nearest occupied cell minus half the smaller cell side, an occupied cell minus the same towards the
        nearest free cell (outside the extent is free). Beyond the centres: the value at the nearest centre
        plus the distance to it. Exact across cell-aligned straight edges; no occupied cell: about +1e6.
        """
        from scipy import ndimage
        px, py = np.asarray(px, dtype=np.float64), np.asarray(py, dtype=np.float64)
        (xs, ys), (dx, dy) = self.centres(), self.cell
        qx, qy = np.clip(px, xs[0], xs[-1]), np.clip(py, ys[0], ys[-1])
        index = np.stack(np.broadcast_arrays((qx - xs[0]) / dx, (qy - ys[0]) / dy))
        value = ndimage.map_coordinates(_fields(self)[1], index.reshape(2, -1), order=1, mode="nearest")
        return value.reshape(index.shape[1:]) + np.hypot(px - qx, py - qy)

    def casadi_clearance(self, px: Any, py: Any) -> Any:
        """Cubic B-spline (C^2) interpolant of :meth:`signed_distance`'s cell-centre field at ``(px, py)``.

        Not conservative (errors of about a cell). The point is first clamped to the box of cell centres (keep
        the map border as its own constraint). Needs >= 4 cells each way; built once per grid and cached.
        """
        import casadi
        xs, ys = self.centres()
        qx, qy = casadi.fmin(casadi.fmax(px, xs[0]), xs[-1]), casadi.fmin(casadi.fmax(py, ys[0]), ys[-1])
        return _interpolant(self)(casadi.vertcat(qx, qy))

    def bounds(self) -> tuple[float, float, float, float]:
        """The extent ``(xmin, xmax, ymin, ymax)`` [m]."""
        return self.extent

    def outline(self) -> None:
        """None: plot ``array`` with ``imshow(array, extent=extent)`` (origin "upper", the default)."""
        return None

    def record(self) -> dict:
        """JSON-able dict; ``bits`` is ``base64(zlib(packbits(array)))``, checked against ``digest`` on reading."""
        bits = base64.b64encode(zlib.compress(np.packbits(self.array.ravel()).tobytes())).decode("ascii")
        return {"kind": self.kind, "shape": list(self.shape), "extent": list(self.extent), "digest": self.digest,
                "bits": bits}

    @classmethod
    def _from_record(cls, record: dict) -> OccupancyGrid:
        try:
            rows, cols = (int(n) for n in record["shape"])
            packed = np.frombuffer(zlib.decompress(base64.b64decode(record["bits"], validate=True)), dtype=np.uint8)
            grid = cls(np.unpackbits(packed, count=rows * cols).reshape(rows, cols).astype(bool), record["extent"])
            digest = record["digest"]
        except (KeyError, TypeError, ValueError, zlib.error) as exc:
            raise ValueError(f"occupancy record is malformed ({type(exc).__name__}: {exc}); expected keys "
                             "shape, extent, digest, bits") from None
        if grid.digest != digest:
            raise ValueError(f"occupancy record digest {digest!r} does not match its content ({grid.digest})")
        return grid


@functools.lru_cache(maxsize=16)
def _fields(grid: OccupancyGrid) -> tuple[np.ndarray, np.ndarray, bool]:
    """``nearest [2, rows, cols]`` (row, col) of the nearest occupied cell, the signed-distance field on the
    cell centres ``[cols, rows]`` indexed ``(x, y)`` with y increasing, and whether any cell is occupied."""
    from scipy import ndimage
    occ, (dx, dy) = grid.array, grid.cell
    nearest = np.zeros((2, *occ.shape), dtype=np.int32)
    to_occ = np.full(occ.shape, FAR)
    if occ.any():
        to_occ, nearest = ndimage.distance_transform_edt(~occ, sampling=(dy, dx), return_indices=True)
    to_free = ndimage.distance_transform_edt(np.pad(occ, 1), sampling=(dy, dx))[1:-1, 1:-1]  # outside is free
    half = 0.5 * min(dx, dy)
    field = np.where(occ, half - to_free, to_occ - half)[::-1].T.copy()
    nearest = nearest.astype(np.int32)
    nearest.flags.writeable = field.flags.writeable = False
    return nearest, field, bool(occ.any())


@functools.lru_cache(maxsize=16)
def _interpolant(grid: OccupancyGrid) -> Any:
    """CasADi bspline interpolant of the field: casadi takes the values flattened column-major (x fastest)."""
    import casadi
    if min(grid.shape) < 4:
        raise ValueError(f"OccupancyGrid casadi_clearance needs >= 4 cells each way, got shape {grid.shape}")
    xs, ys = grid.centres()
    return casadi.interpolant(f"occupancy_{grid.digest[:12]}", "bspline", [xs, ys], _fields(grid)[1].ravel(order="F"))
