"""Readers and writers, chosen by file extension: LAS/LAZ, PLY, georeferenced rasters."""

from __future__ import annotations

from pathlib import Path

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.las import read_las, write_las
from gaussianfusion_core.io.ply import read_ply, write_ply
from gaussianfusion_core.io.raster import Raster, raster_crs, read_raster

CLOUD_SUFFIXES = {".las": "las", ".laz": "las", ".ply": "ply"}

__all__ = ["read_cloud", "write_cloud", "tile_cloud", "read_las", "write_las", "read_ply", "write_ply",
           "Raster", "raster_crs", "read_raster", "CLOUD_SUFFIXES"]


def read_cloud(path: str | Path) -> PointCloud:
    """Read a LAS, LAZ or PLY file."""
    path = Path(path)
    kind = CLOUD_SUFFIXES.get(path.suffix.lower())
    if kind is None:
        raise InputError(path, f"unknown cloud format {path.suffix!r} (expected .las, .laz or .ply)")
    return read_las(path) if kind == "las" else read_ply(path)


def tile_cloud(path: str | Path, folder: str | Path, size: float, halo: float, progress=None):
    """Cut a LAS, LAZ or PLY file of any size into tiles with halos as it streams
    (``las_tiles.tile_las``, ``ply_tiles.tile_ply``); the ``las_tiles.TiledFile`` index, which
    ``las_tiles.read_tile`` reads either kind of tile by."""
    from gaussianfusion_core.io.las_tiles import tile_las
    from gaussianfusion_core.io.ply_tiles import tile_ply

    path = Path(path)
    kind = CLOUD_SUFFIXES.get(path.suffix.lower())
    if kind is None:
        raise InputError(path, f"unknown cloud format {path.suffix!r} (expected .las, .laz or .ply)")
    return (tile_las if kind == "las" else tile_ply)(path, folder, size, halo, progress=progress)


def write_cloud(cloud: PointCloud, path: str | Path, *, las14: bool = False) -> Path:
    """Write a cloud as LAS, LAZ or PLY by extension, atomically."""
    path = Path(path)
    kind = CLOUD_SUFFIXES.get(path.suffix.lower())
    if kind is None:
        raise InputError(path, f"unknown cloud format {path.suffix!r} (expected .las, .laz or .ply)")
    return write_las(cloud, path, las14=las14) if kind == "las" else write_ply(cloud, path)
