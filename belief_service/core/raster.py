"""Raster ground truths: reading a 2-D array from a file, refusing what cannot be a field,
and a per-seed window of it read by bilinear interpolation.

Coordinates: cell (row r, column c) of an H x W raster has its centre at x = c, y = H-1-r
in cell units (row 0 is the top, the north of a GeoTIFF). A window is a square of `side`
cells centred at a drawn point, rotated by a drawn angle and possibly mirrored; the unit
square maps onto it, and values between cell centres are bilinear. The window's values
are min-max normalised on the evaluation grid (to [0, 1], as the synthetic field is
normalised by its grid maximum).

Refused, with the file and the reason: a missing or unreadable file, an unknown suffix, an
array that is not 2-D or smaller than 4 x 4, more than MAX_CELLS cells (checked before the
data is read), NaN, infinite or nodata cells (fill or crop them first: the world has no
obstacles, so a hole cannot be masked), and a constant raster.
"""

from __future__ import annotations

import functools
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from belief_service.core.atomic import file_sha256

MAX_CELLS = 4096 * 4096  # 16.8 M cells, 134 MB as float64; downsample a larger raster first
MIN_SIDE = 4
SUFFIXES = (".npy", ".npz", ".tif", ".tiff")


class FieldError(ValueError):
    """A field source that cannot be used; the message names the file and the problem."""


def _check_shape(path: Path, shape: tuple) -> None:
    if len(shape) != 2:
        raise FieldError(f"{path}: the array has shape {tuple(shape)}, not 2-D (rows, cols)")
    if min(shape) < MIN_SIDE:
        raise FieldError(f"{path}: {shape[0]} x {shape[1]} cells is too small "
                         f"(at least {MIN_SIDE} x {MIN_SIDE})")
    if shape[0] * shape[1] > MAX_CELLS:
        raise FieldError(f"{path}: {shape[0]} x {shape[1]} cells is above the cap of "
                         f"{MAX_CELLS} cells (4096 x 4096); downsample it first")


def _npz_member(path: Path, key: str | None) -> str:
    with zipfile.ZipFile(path) as z:
        names = [n[:-4] for n in z.namelist() if n.endswith(".npy")]
        if key is None:
            if len(names) != 1:
                raise FieldError(f"{path}: holds arrays {names}; name one with key = ...")
            key = names[0]
        if key not in names:
            raise FieldError(f"{path}: no array named {key!r} (it holds {names})")
        with z.open(key + ".npy") as f:  # the header only: the shape before the data
            fmt = np.lib.format
            version = fmt.read_magic(f)
            header = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
            shape = header(f)[0]
    _check_shape(path, shape)
    return key


def _read_geotiff(path: Path, band: int) -> np.ndarray:
    try:
        import rasterio
    except ImportError:
        raise FieldError(f"{path}: reading a GeoTIFF needs rasterio: pip install 'aid[geo]' "
                         "(or save the band as .npy)") from None
    with rasterio.open(path) as ds:
        if not 1 <= band <= ds.count:
            raise FieldError(f"{path}: no band {band} (it has {ds.count})")
        _check_shape(path, (ds.height, ds.width))
        data = ds.read(band, masked=True)
    return np.ma.filled(data.astype(float), np.nan)  # nodata cells become NaN: refused below


def geotiff_cell_size(path: Path) -> float | None:
    """A projected GeoTIFF's cell side in its CRS units (square cells only), else None
    (a geographic CRS counts in degrees: give cell_size by hand)."""
    if path.suffix.lower() not in (".tif", ".tiff"):
        return None
    try:
        import rasterio
    except ImportError:
        return None
    with rasterio.open(path) as ds:
        dx, dy = (abs(float(v)) for v in ds.res)
        projected = ds.crs is not None and ds.crs.is_projected
    return dx if projected and np.isclose(dx, dy) else None


def read_raster(path: str | Path, key: str | None = None, band: int = 1) -> np.ndarray:
    """The raster's cells as float64, checked (module docstring); FieldError otherwise."""
    path = Path(path)
    if not path.is_file():
        raise FieldError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise FieldError(f"{path}: unknown raster format {suffix!r} (use {', '.join(SUFFIXES)})")
    try:
        if suffix == ".npy":
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
            _check_shape(path, arr.shape)
            cells = np.array(arr, dtype=float)
        elif suffix == ".npz":
            member = _npz_member(path, key)
            with np.load(path, allow_pickle=False) as z:
                cells = np.array(z[member], dtype=float)
        else:
            cells = _read_geotiff(path, band)
    except FieldError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, TypeError) as e:
        raise FieldError(f"{path}: cannot read it as a raster ({e})") from None
    bad = ~np.isfinite(cells)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise FieldError(f"{path}: {int(bad.sum())} of {cells.size} cells are NaN, infinite or "
                         f"nodata (first at row {r}, column {c}); fill or crop them first")
    if np.ptp(cells) == 0:
        raise FieldError(f"{path}: the raster is constant ({cells.flat[0]:g}): nothing to map")
    return cells


@functools.lru_cache(maxsize=4)
def cached_raster(path: str, sha256: str, key: str | None, band: int) -> np.ndarray:
    """A raster read once a process (a bench worker runs many episodes of it); a file whose
    hash is not the scenario's is refused, so a record's hash is the data it ran on."""
    cells = read_raster(path, key, band)
    if sha256 and file_sha256(Path(path)) != sha256:
        raise FieldError(f"{path}: the file changed since the scenario was made (sha256 is not "
                         f"{sha256[:12]}...); load the scenario again")
    cells.setflags(write=False)
    return cells


def largest_window(shape: tuple[int, int], rotate: bool) -> float:
    """The largest window side (cells) that fits inside the cell centres at any angle."""
    limit = float(min(shape) - 1)
    return limit / np.sqrt(2.0) if rotate else limit


def check_window(path, shape: tuple[int, int], side: float | None, rotate: bool) -> float:
    most = largest_window(shape, rotate)
    if side is None:
        return most
    if side > most + 1e-9:
        raise FieldError(f"{path}: a window of {side:g} cells does not fit the {shape[0]} x "
                         f"{shape[1]} raster{' at every rotation' if rotate else ''} (at most "
                         f"{most:.1f} cells; a smaller extent or rotate = false)")
    return side


def bilinear(cells: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Values at points in cell coordinates (x = column, y = H-1-row), bilinear between
    the four nearest cell centres; points outside are clamped to the edge."""
    h, w = cells.shape
    x = np.clip(xy[:, 0], 0.0, w - 1.0)
    y = np.clip((h - 1.0) - xy[:, 1], 0.0, h - 1.0)  # y up -> row down
    c0 = np.minimum(np.floor(x).astype(np.int64), w - 2)
    r0 = np.minimum(np.floor(y).astype(np.int64), h - 2)
    fx, fy = x - c0, y - r0
    top = cells[r0, c0] * (1 - fx) + cells[r0, c0 + 1] * fx
    bottom = cells[r0 + 1, c0] * (1 - fx) + cells[r0 + 1, c0 + 1] * fx
    return top * (1 - fy) + bottom * fy


@dataclass(frozen=True)
class RasterField:
    """A window of a raster, normalised: truth(p) = (raw(p) - offset) * scale."""

    cells: np.ndarray
    centre: np.ndarray  # (2,) cell coordinates of the window's centre
    side: float  # cells
    angle: float  # radians
    flip: bool  # mirror x before rotating
    offset: float = 0.0
    scale: float = 1.0

    def cell_coords(self, points: np.ndarray) -> np.ndarray:
        u = np.atleast_2d(np.asarray(points, dtype=float)) - 0.5
        if self.flip:
            u = u * np.array([-1.0, 1.0])
        c, s = np.cos(self.angle), np.sin(self.angle)
        rot = np.array([[c, -s], [s, c]])
        return self.centre + self.side * (u @ rot.T)

    def raw(self, points: np.ndarray) -> np.ndarray:
        return bilinear(self.cells, self.cell_coords(points))

    def __call__(self, points: np.ndarray) -> np.ndarray:
        return (self.raw(points) - self.offset) * self.scale

    @classmethod
    def draw(cls, cells: np.ndarray, rng: np.random.Generator, grid: np.ndarray,
             side: float | None = None, rotate: bool = True, flip: bool = True,
             name: str = "raster") -> RasterField:
        """A window drawn from rng (angle, mirror, centre, in that order), normalised by its
        min and max on the grid; a window that is flat there keeps the raster's range."""
        side = check_window(name, cells.shape, side, rotate)
        angle = float(rng.uniform(0.0, 2.0 * np.pi)) if rotate else 0.0
        mirror = bool(rng.integers(2)) if flip else False
        half = 0.5 * side * (abs(np.cos(angle)) + abs(np.sin(angle)))  # the rotated square's
        h, w = cells.shape  # half-width along each axis
        lo, hi_x, hi_y = half, (w - 1) - half, (h - 1) - half
        centre = np.array([rng.uniform(lo, max(lo, hi_x)), rng.uniform(lo, max(lo, hi_y))])
        window = cls(cells, centre, float(side), angle, mirror)
        g = window.raw(grid)
        low, span = float(g.min()), float(np.ptp(g))
        if span <= 1e-12 * max(1.0, abs(low)):  # a flat window: keep the raster's scale
            low, span = float(cells.min()), float(np.ptp(cells))
        return cls(cells, centre, float(side), angle, mirror, low, 1.0 / span)
