"""Temperature TIFFs: float rasters in °C, or integers with a scale (and offset) from the manifest:
°C = value × scale + offset."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.exif import FramePose, read_pose
from gaussianfusion_core.thermal.frame import ThermalFrame


def read_temperature_tiff(path: Path, scale: float | None, offset: float) -> ThermalFrame:
    """A temperature TIFF frame in °C (no-data pixels NaN)."""
    from gaussianfusion_core.io.raster import read_raster_pixels

    values, nodata = read_raster_pixels(path)
    if values.dtype.kind in "iu":
        if scale is None:
            raise InputError(path, "integer temperature TIFF needs a scale (°C = value × scale + offset)")
        celsius = values.astype(np.float64) * scale + offset
    else:
        celsius = values.astype(np.float64) if scale is None else values * scale + offset
    if nodata is not None:
        celsius[values == nodata] = np.nan
    metadata = {"format": "temperature TIFF", "backend": "tiff", "approximate": False,
                "conversion": "°C as stored" if scale is None else f"°C = value × {scale:g} + {offset:g}",
                "scale": scale, "offset": offset}
    try:
        pose = read_pose(path.read_bytes())  # TIFF frames made from DJI frames keep their EXIF/XMP
    except OSError:
        pose = FramePose()
    return ThermalFrame(path, celsius.astype(np.float32), "temperature TIFF", metadata, pose)
