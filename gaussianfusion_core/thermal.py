"""Radiometric thermal frames → temperature in °C, and the per-flight normalised attribute τ.

DJI R-JPEG (e.g. Mavic 2 Enterprise Advanced, H20T, M3T): the raw 16-bit frame lies in the JPEG's
APP3 segments, width × height little-endian uint16. Temperature uses the widely used
approximation °C = (raw >> 2) × 0.0625 − 273.15 — an approximation: exact radiometry needs DJI's
own SDK, which applies emissivity, distance and humidity. The APP4 measurement-parameter floats and
the DJI XMP tags (GPS, altitudes, gimbal and flight angles) are kept as metadata.

Temperature TIFFs: float rasters in °C, or integers with a ``scale`` (and ``offset``) given by the
manifest: °C = value × scale + offset.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gaussianfusion_core.errors import InputError

KELVIN = 273.15
DJI_RAW_SHIFT, DJI_KELVIN_PER_COUNT = 2, 0.0625
XMP_NUMBER = re.compile(rb'drone-dji:(\w+)="([+-]?[0-9.]+)"')
XMP_MODEL = re.compile(rb'tiff:Model="([^"]*)"')
SOF_MARKERS = {0xC0, 0xC1, 0xC2}


@dataclass(frozen=True)
class ThermalFrame:
    """``celsius`` (H, W) float32 °C; ``camera`` the camera model; ``metadata`` what the file says."""

    path: Path
    celsius: np.ndarray
    camera: str
    metadata: dict = field(default_factory=dict)

    @property
    def gps(self) -> tuple[float, float, float] | None:
        """(latitude °, longitude °, absolute altitude m) from the DJI XMP tags, when present."""
        keys = ("GpsLatitude", "GpsLongitude", "AbsoluteAltitude")
        if all(key in self.metadata for key in keys):
            return tuple(float(self.metadata[key]) for key in keys)
        return None


def read_thermal(path: str | Path, scale: float | None = None, offset: float = 0.0) -> ThermalFrame:
    """Read a DJI R-JPEG or a temperature TIFF into °C; anything else raises ``InputError``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    suffix = path.suffix.lower()
    if suffix in (".tif", ".tiff"):
        return _read_temperature_tiff(path, scale, offset)
    data = path.read_bytes()
    if not data.startswith(b"\xff\xd8"):
        raise InputError(path, "not a radiometric thermal frame (neither a JPEG nor a TIFF)")
    segments = _jpeg_segments(data, path)
    raw = b"".join(payload for marker, payload in segments if marker == 0xE3)
    if not raw:
        raise InputError(path, "JPEG without radiometric data (no DJI APP3 thermal segments; a plain photo?)")
    width, height = _frame_size(segments, path)
    if len(raw) != width * height * 2:
        raise InputError(path, f"corrupt thermal data: APP3 holds {len(raw)} bytes, "
                               f"{width} × {height} × 2 = {width * height * 2} expected")
    counts = np.frombuffer(raw, dtype="<u2").reshape(height, width)
    celsius = ((counts >> DJI_RAW_SHIFT) * DJI_KELVIN_PER_COUNT - KELVIN).astype(np.float32)
    metadata = {key.decode(): float(value) for key, value in XMP_NUMBER.findall(data)}
    app4 = next((payload for marker, payload in segments if marker == 0xE4), b"")
    if len(app4) >= 20:
        metadata["dji_measurement_params"] = [round(v, 6) for v in struct.unpack("<5f", app4[:20])]
    model = XMP_MODEL.search(data)
    camera = f"DJI {model.group(1).decode()}" if model else "DJI R-JPEG"
    metadata["conversion"] = "approximation: °C = (raw >> 2) × 0.0625 − 273.15"
    return ThermalFrame(path, celsius, camera, metadata)


def is_radiometric(path: str | Path) -> bool:
    """True for a temperature TIFF or a JPEG carrying DJI APP3 thermal segments."""
    path = Path(path)
    if path.suffix.lower() in (".tif", ".tiff"):
        return True
    data = path.read_bytes() if path.is_file() else b""
    if not data.startswith(b"\xff\xd8"):
        return False
    try:
        return any(marker == 0xE3 for marker, _ in _jpeg_segments(data, path))
    except InputError:
        return False


def read_thermal_frames(paths, scale: float | None = None, offset: float = 0.0) -> list[ThermalFrame]:
    """Read several frames; a mix of thermal cameras is refused (one camera per flight)."""
    frames = [read_thermal(path, scale, offset) for path in paths]
    cameras = sorted({frame.camera for frame in frames})
    if len(cameras) > 1:
        raise InputError(frames[0].path.parent, f"a mix of thermal cameras ({', '.join(cameras)}): "
                                                "give each camera a flight of its own")
    return frames


def normalised_temperature(celsius: np.ndarray, method: str = "percentile",
                           low: float = 1.0, high: float = 99.0) -> np.ndarray:
    """τ in 0–1 over the flight: ``minmax`` (as in the method) or ``percentile`` (robust, default:
    the low–high percentiles map to 0–1, values beyond are clipped). NaN stays NaN."""
    values = np.asarray(celsius, dtype=np.float64)
    finite = values[np.isfinite(values)]
    if not len(finite):
        raise InputError(None, "no finite temperature to normalise")
    if method == "minmax":
        bottom, top = finite.min(), finite.max()
    elif method == "percentile":
        bottom, top = np.percentile(finite, [low, high])
    else:
        raise InputError(None, f"unknown τ normalisation {method!r} (use percentile or minmax)")
    span = top - bottom if top > bottom else 1.0
    return np.clip((values - bottom) / span, 0, 1).astype(np.float32)


def _jpeg_segments(data: bytes, path: Path) -> list[tuple[int, bytes]]:
    """(marker, payload) of each JPEG header segment up to the start of scan."""
    segments, position = [], 2
    while position + 4 <= len(data):
        if data[position] != 0xFF:
            raise InputError(path, f"corrupt JPEG: no segment marker at byte {position}")
        marker = data[position + 1]
        if marker == 0xDA:  # start of scan: the header is over
            return segments
        length = struct.unpack(">H", data[position + 2:position + 4])[0]
        if position + 2 + length > len(data):
            raise InputError(path, "corrupt JPEG: a segment runs past the end of the file")
        segments.append((marker, data[position + 4:position + 2 + length]))
        position += 2 + length
    raise InputError(path, "corrupt JPEG: truncated before the image data")


def _frame_size(segments, path: Path) -> tuple[int, int]:
    for marker, payload in segments:
        if marker in SOF_MARKERS:
            height, width = struct.unpack(">HH", payload[1:5])
            return width, height
    raise InputError(path, "corrupt JPEG: no frame header")


def _read_temperature_tiff(path: Path, scale: float | None, offset: float) -> ThermalFrame:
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
    return ThermalFrame(path, celsius.astype(np.float32), "temperature TIFF", {"scale": scale, "offset": offset})
