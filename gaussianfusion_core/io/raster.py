"""Georeferenced rasters: GeoTIFF, or any image GDAL reads with a world file (``.wld``/``.jgw``)."""

from __future__ import annotations

import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gaussianfusion_core.errors import InputError


@dataclass(frozen=True, eq=False)
class Raster:
    """Bands ``data`` (B, H, W) in the file's type, ``transform`` the affine (a, b, c, d, e, f).

    A pixel (col, row) corner maps to x = a·col + b·row + c, y = d·col + e·row + f (GDAL's
    convention); ``nodata`` is the file's no-data value or None; ``crs`` is WKT or None.

    A window of the file (``read_raster(path, window)``) keeps the file's ``transform``: its
    ``data`` are the file's pixels from (row, col) ``offset`` on, and ``shape`` is the file's
    (H, W); the whole file has offset (0, 0) and its data's shape.
    """

    data: np.ndarray
    transform: tuple[float, float, float, float, float, float]
    crs: str | None
    nodata: float | None
    path: Path
    offset: tuple[int, int] = (0, 0)
    file_shape: tuple[int, int] | None = None

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the file (of ``data`` itself when it is the whole file)."""
        return self.file_shape if self.file_shape is not None else self.data.shape[1:]

    @property
    def band_count(self) -> int:
        return self.data.shape[0]

    @property
    def full_scale(self) -> float:
        """The value that means 1.0: the integer type's maximum, or 1 for float rasters."""
        if self.data.dtype.kind in "ui":
            return float(np.iinfo(self.data.dtype).max)
        return 1.0

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool: False where every band holds the no-data value (GDAL's dataset mask)."""
        if self.nodata is None:
            return np.ones(self.data.shape[1:], dtype=bool)
        return ~np.all(self.data == self.nodata, axis=0)

    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the file's footprint in its CRS."""
        height, width = self.shape
        a, b, c, d, e, f = self.transform
        cols, rows = np.array([0, width, 0, width]), np.array([0, 0, height, height])
        xs, ys = a * cols + b * rows + c, d * cols + e * rows + f
        return xs.min(), ys.min(), xs.max(), ys.max()


def raster_sidecars(path: Path) -> list[Path]:
    """Files beside a raster that GDAL reads with it: world file, .prj, .aux.xml."""
    suffix = path.suffix.lower()
    world_suffixes = {".wld", f".{suffix[1:2]}{suffix[-1:]}w", f"{suffix}w"} if suffix else {".wld"}
    candidates = [path.with_suffix(s) for s in sorted(world_suffixes)]
    candidates += [path.with_suffix(".prj"), path.with_name(path.name + ".aux.xml")]
    return [candidate for candidate in candidates if candidate.is_file() and candidate != path]


@contextmanager
def _opened(path: Path):
    """The rasterio dataset of ``path``, GDAL's "not georeferenced" warning silenced (every
    reader here decides itself what a raster without georeferencing means)."""
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        with rasterio.open(path) as dataset:
            yield dataset


def read_raster(path: str | Path, window: tuple[tuple[int, int], tuple[int, int]] | None = None) -> Raster:
    """Read every band of a georeferenced raster with rasterio: the whole file, or the pixels of
    ``window`` ((row start, row stop), (col start, col stop)), clipped to the file."""
    from rasterio.errors import CRSError, RasterioIOError
    from rasterio.windows import Window

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    try:
        with _opened(path) as dataset:
            shape = (dataset.height, dataset.width)
            if window is None:
                offset, data = (0, 0), dataset.read()
            else:
                (row_start, row_stop), (col_start, col_stop) = (
                    (min(max(start, 0), size), min(max(stop, 0), size)) for (start, stop), size in zip(window, shape))
                offset = (row_start, col_start)
                data = dataset.read(window=Window(col_start, row_start, max(col_stop - col_start, 0),
                                                  max(row_stop - row_start, 0)))
            transform = tuple(dataset.transform)[:6]
            crs = None if dataset.crs is None else dataset.crs.to_wkt()
            nodata = dataset.nodata
    except (RasterioIOError, UnicodeDecodeError) as error:      # UnicodeDecodeError: a corrupt text tag
        raise InputError(path, f"not a readable raster ({error})") from None
    except CRSError as error:
        raise InputError(path, f"its CRS cannot be read ({error})") from None
    if transform == (1.0, 0.0, 0.0, 0.0, 1.0, 0.0):
        raise InputError(path, "raster has no georeferencing (no GeoTIFF tags and no world file)")
    return Raster(data, transform, crs, nodata, path, offset, shape)


def raster_crs(path: str | Path) -> str | None:
    """A raster's CRS (WKT) from its header alone, or None when it has none (or cannot be read:
    reading it whole says why)."""
    from rasterio.errors import CRSError, RasterioIOError

    try:
        with _opened(Path(path)) as dataset:
            return None if dataset.crs is None else dataset.crs.to_wkt()
    except (RasterioIOError, UnicodeDecodeError, CRSError):
        return None


def read_raster_pixels(path: str | Path) -> tuple[np.ndarray, float | None]:
    """The first band (H, W) and no-data value of any raster GDAL reads, georeferenced or not."""
    from rasterio.errors import RasterioIOError

    path = Path(path)
    try:
        with _opened(path) as dataset:
            return dataset.read(1), dataset.nodata
    except RasterioIOError as error:
        raise InputError(path, f"not a readable raster ({error})") from None


def write_single_band_tiff(values: np.ndarray, path: str | Path, tags: dict | None = None) -> Path:
    """Write a (H, W) array as a one-band GeoTIFF (no georeferencing), atomically, with text tags."""
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning

    from gaussianfusion_core.io.atomic import atomic_path

    path = Path(path)
    with atomic_path(path) as temporary, warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        with rasterio.open(temporary, "w", driver="GTiff", width=values.shape[1], height=values.shape[0],
                           count=1, dtype=values.dtype, compress="deflate") as dataset:
            dataset.write(values, 1)
            dataset.update_tags(**{key: str(value) for key, value in (tags or {}).items()})
    return path
