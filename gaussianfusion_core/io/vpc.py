"""Virtual point clouds (``.vpc``): one index of many LAS/LAZ files that QGIS (3.32 and later)
opens as a single point-cloud layer and PDAL's tools (wrench, ``readers.stac``) read as one
dataset. The format is PDAL wrench's specification: a STAC ItemCollection (a GeoJSON
FeatureCollection of STAC 1.0.0 Items with the pointcloud and projection extensions), one Item
per file with its point count, its dimensions, its 3D bounds in its own CRS (``proj:bbox``,
``proj:geometry``, ``proj:wkt2``) and in WGS 84 (``bbox``, ``geometry``), and its file as the
``data`` asset, relative to the index.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import laspy
import numpy as np

from gaussianfusion_core.io.atomic import atomic_path

STAC_VERSION = "1.0.0"
STAC_EXTENSIONS = ("https://stac-extensions.github.io/pointcloud/v1.0.0/schema.json",
                   "https://stac-extensions.github.io/projection/v1.1.0/schema.json")


def write_vpc(files: Sequence[str | Path], path: str | Path, crs: str | None) -> Path:
    """Write the virtual point cloud ``path`` over the LAS/LAZ ``files`` (in the CRS ``crs``,
    WKT or None: then the WGS 84 bounds repeat the native ones, as wrench does), reading each
    file's header only; atomically."""
    path = Path(path)
    features = [_item(Path(file), path.parent, crs) for file in files]
    with atomic_path(path) as temporary:
        Path(temporary).write_text(json.dumps({"type": "FeatureCollection", "features": features}, indent=1))
    return path


def _item(file: Path, folder: Path, crs: str | None) -> dict:
    """One file's STAC Item, its asset's href relative to ``folder``."""
    with laspy.open(file) as reader:
        header = reader.header
    low, high = np.asarray(header.mins, dtype=float), np.asarray(header.maxs, dtype=float)
    native_box = [*low.tolist(), *high.tolist()]
    native_ring = _ring(low[0], low[1], high[0], high[1])
    box, ring = native_box, native_ring
    if crs is not None:
        from pyproj import CRS, Transformer

        to_wgs84 = Transformer.from_crs(CRS.from_user_input(crs), "EPSG:4326", always_xy=True)
        west, south, east, north = to_wgs84.transform_bounds(low[0], low[1], high[0], high[1], densify_pts=21)
        box, ring = [west, south, float(low[2]), east, north, float(high[2])], _ring(west, south, east, north)
    dimensions = header.point_format.dimensions
    return {
        "type": "Feature",
        "stac_version": STAC_VERSION,
        "stac_extensions": list(STAC_EXTENSIONS),
        "id": file.name.split(".")[0],
        "geometry": {"type": "Polygon", "coordinates": [ring]},
        "bbox": box,
        "properties": {
            "datetime": f"{header.creation_date.isoformat()}T00:00:00Z" if header.creation_date else None,
            "pc:count": int(header.point_count),
            "pc:type": "lidar",
            "pc:encoding": "application/vnd.laszip+copc" if file.name.endswith(".copc.laz") else
                           "application/vnd.laszip" if file.suffix.lower() == ".laz" else "application/vnd.las",
            "pc:schemas": [{"name": dimension.name, "size": dimension.num_bits * dimension.num_elements // 8 or 1,
                            "type": _schema_type(dimension.kind)} for dimension in dimensions],
            "proj:wkt2": crs,
            "proj:bbox": native_box,
            "proj:geometry": {"type": "Polygon", "coordinates": [native_ring]},
        },
        "links": [],
        "assets": {"data": {"href": f"./{file.resolve().relative_to(folder.resolve()).as_posix()}",
                            "roles": ["data"]}},
    }


def _ring(west: float, south: float, east: float, north: float) -> list[list[float]]:
    """A bounding box's closed polygon ring, counter-clockwise (GeoJSON's right-hand rule)."""
    return [[west, south], [east, south], [east, north], [west, north], [west, south]]


def _schema_type(kind) -> str:
    """The pointcloud extension's schema type of a laspy dimension kind."""
    return {"FloatingPoint": "floating", "SignedInteger": "signed", "UnsignedInteger": "unsigned"}.get(
        kind.name, "unsigned")

