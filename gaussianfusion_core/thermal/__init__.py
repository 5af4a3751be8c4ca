"""Radiometric thermal frames → temperature in °C, and the per-flight normalised attribute τ.

The chapters: ``frame`` (what a decoded frame is; the flight's ``ThermalParams``: backend and
measurement parameters), ``dji`` (DJI R-JPEGs through a backend that reproduces DJI's Thermal
SDK: DJI's own SDK, dji-thermal-cli, or — only when asked — an approximation), ``flir`` (FLIR
radiometric JPEGs and ``.fff`` frames, Planck inversion), ``tiff`` (temperature TIFFs), ``jpeg``
(header segments), ``tau`` (τ over a flight). ``read_thermal`` picks the reader by content.
"""

from __future__ import annotations

from pathlib import Path

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.thermal.dji import dji_backend, is_dji_rjpeg, read_dji
from gaussianfusion_core.thermal.flir import FFF_MAGIC, FLIR_APP1, FlirRadiometry, flir_fff, read_fff
from gaussianfusion_core.thermal.frame import (
    DJI_BACKEND_CHOICES,
    MEASUREMENT_PARAMETERS,
    RANGEFINDER,
    ThermalFrame,
    ThermalParams,
    flight_radiometry,
    frame_row,
    radiometry_vlr,
)
from gaussianfusion_core.thermal.jpeg import jpeg_segments
from gaussianfusion_core.thermal.tau import TAU_METHODS, TauScale, normalised_temperature, tau_between
from gaussianfusion_core.thermal.tiff import read_temperature_tiff

__all__ = ["read_thermal", "read_thermal_frames", "check_one_camera", "is_radiometric", "ThermalFrame", "ThermalParams",
           "MEASUREMENT_PARAMETERS", "DJI_BACKEND_CHOICES", "RANGEFINDER", "FlirRadiometry", "TauScale",
           "TAU_METHODS", "normalised_temperature", "tau_between", "dji_backend", "frame_row", "flight_radiometry",
           "radiometry_vlr"]


def read_thermal(path: str | Path, scale: float | None = None, offset: float = 0.0,
                 params: ThermalParams = ThermalParams()) -> ThermalFrame:
    """Read a DJI R-JPEG, a FLIR radiometric JPEG or ``.fff`` frame, or a temperature TIFF
    (``scale``/``offset`` for integer ones) into °C, with ``params``' backend and measurement
    overrides; anything else raises ``InputError``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    if path.suffix.lower() in (".tif", ".tiff"):
        return read_temperature_tiff(path, scale, offset)
    data = path.read_bytes()
    if data.startswith(FFF_MAGIC):
        return read_fff(path, data, params)
    if not data.startswith(b"\xff\xd8"):
        raise InputError(path, "not a radiometric thermal frame (neither a JPEG, a FLIR FFF nor a TIFF)")
    segments = jpeg_segments(data, path)
    flir = flir_fff(segments, path)
    if flir is not None:
        return read_fff(path, flir, params, jpeg=data, kind="FLIR radiometric JPEG")
    if not is_dji_rjpeg(segments):
        raise InputError(path, "JPEG without radiometric data (neither DJI APP3 thermal segments nor FLIR "
                               "APP1 segments; a plain photo?)")
    return read_dji(path, data, params)


def is_radiometric(path: str | Path) -> bool:
    """True for a temperature TIFF, a FLIR FFF frame, or a JPEG carrying DJI APP3 thermal segments
    or FLIR APP1 segments."""
    path = Path(path)
    if path.suffix.lower() in (".tif", ".tiff"):
        return True
    data = path.read_bytes() if path.is_file() else b""
    if data.startswith(FFF_MAGIC):
        return True
    if not data.startswith(b"\xff\xd8"):
        return False
    try:
        return any(marker == 0xE3 or (marker == 0xE1 and payload.startswith(FLIR_APP1))
                   for marker, payload in jpeg_segments(data, path))
    except InputError:
        return False


def read_thermal_frames(paths, scale: float | None = None, offset: float = 0.0,
                        params: ThermalParams = ThermalParams()) -> list[ThermalFrame]:
    """Read several frames; a mix of thermal cameras is refused (one camera per flight)."""
    frames = [read_thermal(path, scale, offset, params) for path in paths]
    check_one_camera({frame.camera for frame in frames}, frames[0].path.parent if frames else None)
    return frames


def check_one_camera(cameras: set[str], folder: Path | None) -> None:
    """Refuse frames of more than one thermal camera (one camera per flight)."""
    if len(cameras) > 1:
        raise InputError(folder, f"a mix of thermal cameras ({', '.join(sorted(cameras))}): "
                                 "give each camera a flight of its own")
