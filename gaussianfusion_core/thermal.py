"""Radiometric thermal frames → temperature in °C, and the per-flight normalised attribute τ.

DJI R-JPEG (e.g. Mavic 2 Enterprise Advanced, H20T, M3T): the raw 16-bit frame lies in the JPEG's
APP3 segments, width × height little-endian uint16. Temperature uses the widely used
approximation °C = (raw >> 2) × 0.0625 − 273.15 — an approximation: exact radiometry needs DJI's
own SDK, which applies emissivity, distance and humidity. The APP4 measurement-parameter floats and
the DJI XMP tags (GPS, altitudes, gimbal and flight angles) are kept as metadata.

FLIR radiometric JPEG (and the bare FLIR ``.fff`` frames): the FFF file rides in APP1 segments
headed ``FLIR\0``; its RawData record holds the 16-bit counts and its CameraInfo record the Planck
constants R1, R2, B, F, O and the measurement conditions (emissivity, object distance, reflected
and atmospheric temperature, relative humidity, IR window). Temperature inverts Planck's law
after removing what the atmosphere, the window and the reflected surroundings add to the counts
(``FlirRadiometry``).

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
    """Read a DJI R-JPEG, a FLIR radiometric JPEG or ``.fff`` frame, or a temperature TIFF into °C;
    anything else raises ``InputError``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    suffix = path.suffix.lower()
    if suffix in (".tif", ".tiff"):
        return _read_temperature_tiff(path, scale, offset)
    data = path.read_bytes()
    if data.startswith(FFF_MAGIC):
        return _read_fff(path, data)
    if not data.startswith(b"\xff\xd8"):
        raise InputError(path, "not a radiometric thermal frame (neither a JPEG, a FLIR FFF nor a TIFF)")
    segments = _jpeg_segments(data, path)
    flir = _flir_fff(segments, path)
    if flir is not None:
        return _read_fff(path, flir)
    raw = b"".join(payload for marker, payload in segments if marker == 0xE3)
    if not raw:
        raise InputError(path, "JPEG without radiometric data (neither DJI APP3 thermal segments nor FLIR "
                               "APP1 segments; a plain photo?)")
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
                   for marker, payload in _jpeg_segments(data, path))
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


TAU_METHODS = ("percentile", "minmax")


@dataclass(frozen=True)
class TauScale:
    """How °C maps to τ in 0–1 over a flight: ``percentile`` (robust, default: the ``low``–``high``
    percentiles of the flight's temperatures map to 0–1, values beyond clip) or ``minmax`` (as in
    the method: coldest → 0, hottest → 1)."""

    method: str = "percentile"
    low: float = 1.0
    high: float = 99.0

    def __post_init__(self):
        if self.method not in TAU_METHODS:
            raise InputError(None, f"unknown τ normalisation {self.method!r} (use percentile or minmax)")
        if not 0 <= self.low < self.high <= 100:
            raise InputError(None, f"τ percentiles must satisfy 0 ≤ low < high ≤ 100, got {self.low}, {self.high}")

    def bounds(self, celsius: np.ndarray) -> tuple[float, float]:
        """(°C that maps to 0, °C that maps to 1) over the finite values of ``celsius``."""
        values = np.asarray(celsius, dtype=np.float64).ravel()
        finite = values[np.isfinite(values)]
        if not len(finite):
            raise InputError(None, "no finite temperature to normalise")
        if self.method == "minmax":
            return float(finite.min()), float(finite.max())
        bottom, top = np.percentile(finite, [self.low, self.high])
        return float(bottom), float(top)


def normalised_temperature(celsius: np.ndarray, scale: TauScale = TauScale(),
                           over: np.ndarray | None = None) -> np.ndarray:
    """τ (float32, shape of ``celsius``) in 0–1, the bounds taken over ``over`` (the flight's
    temperatures; default ``celsius`` itself). NaN stays NaN."""
    bottom, top = scale.bounds(celsius if over is None else over)
    span = top - bottom if top > bottom else 1.0
    return np.clip((np.asarray(celsius, dtype=np.float64) - bottom) / span, 0, 1).astype(np.float32)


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


FFF_MAGIC, FLIR_APP1 = b"FFF\x00", b"FLIR\x00"
FFF_RAW_DATA, FFF_CAMERA_INFO, FFF_GPS_INFO = 0x01, 0x20, 0x2B
#: CameraInfo record: (byte offset, struct code) of each value the conversion needs.
FLIR_CAMERA_FIELDS = {
    "emissivity": (0x20, "f"), "object_distance": (0x24, "f"), "reflected_temperature": (0x28, "f"),
    "atmospheric_temperature": (0x2C, "f"), "window_temperature": (0x30, "f"),
    "window_transmission": (0x34, "f"), "relative_humidity": (0x3C, "f"),
    "planck_r1": (0x58, "f"), "planck_b": (0x5C, "f"), "planck_f": (0x60, "f"),
    "atmospheric_alpha1": (0x70, "f"), "atmospheric_alpha2": (0x74, "f"),
    "atmospheric_beta1": (0x78, "f"), "atmospheric_beta2": (0x7C, "f"), "atmospheric_x": (0x80, "f"),
    "planck_o": (0x308, "i"), "planck_r2": (0x30C, "f"),
}
FLIR_MODEL_FIELD = (0xD4, 32)


@dataclass(frozen=True)
class FlirRadiometry:
    """A FLIR camera's calibration and the measurement conditions (temperatures in K, distance in
    m, humidity 0–1), as the CameraInfo record of its FFF data gives them."""

    planck_r1: float
    planck_r2: float
    planck_b: float
    planck_f: float
    planck_o: float
    emissivity: float = 1.0
    object_distance: float = 0.0
    reflected_temperature: float = 293.15
    atmospheric_temperature: float = 293.15
    window_temperature: float = 293.15
    window_transmission: float = 1.0
    relative_humidity: float = 0.5
    atmospheric_alpha1: float = 0.006569
    atmospheric_alpha2: float = 0.01262
    atmospheric_beta1: float = -0.002276
    atmospheric_beta2: float = -0.00667
    atmospheric_x: float = 1.9

    def counts(self, kelvin: np.ndarray | float) -> np.ndarray:
        """Planck's law in the camera's counts: R1 / (R2 (exp(B / T) − F)) − O."""
        return self.planck_r1 / (self.planck_r2 * (np.exp(self.planck_b / np.asarray(kelvin, float))
                                                   - self.planck_f)) - self.planck_o

    def kelvin(self, counts: np.ndarray) -> np.ndarray:
        """The inverse: T = B / ln(R1 / (R2 (counts + O)) + F)."""
        return self.planck_b / np.log(self.planck_r1 / (self.planck_r2 * (counts + self.planck_o))
                                      + self.planck_f)

    def transmission(self, distance: float) -> float:
        """Atmospheric transmission over ``distance`` m, FLIR's two-term model in the water
        content of the air (from humidity and air temperature)."""
        celsius = self.atmospheric_temperature - KELVIN
        water = self.relative_humidity * np.exp(1.5587 + 0.06939 * celsius - 0.00027816 * celsius ** 2
                                                + 0.00000068455 * celsius ** 3)
        root = np.sqrt(distance)
        return float(self.atmospheric_x * np.exp(-root * (self.atmospheric_alpha1 + self.atmospheric_beta1 * np.sqrt(water)))
                     + (1 - self.atmospheric_x)
                     * np.exp(-root * (self.atmospheric_alpha2 + self.atmospheric_beta2 * np.sqrt(water))))

    def celsius(self, raw: np.ndarray) -> np.ndarray:
        """Object temperature (°C, float32) from raw counts (H, W).

        The counts add up, camera-wards: the object (emissivity ε) and the surroundings it reflects
        (1 − ε), the air before the window (transmission τ₁ over half the distance, emitting 1 − τ₁),
        the window (transmission w, emitting 1 − w), the air after it (τ₂, half the distance). Solving
        that sum for the object's own counts and inverting Planck's law gives its temperature.
        """
        emissivity, window = self.emissivity, self.window_transmission
        tau1 = tau2 = self.transmission(self.object_distance / 2)
        atmosphere = self.counts(self.atmospheric_temperature)
        own = (raw.astype(np.float64)
               - (1 - tau2) * atmosphere
               - tau2 * (1 - window) * self.counts(self.window_temperature)
               - tau2 * window * (1 - tau1) * atmosphere
               - tau2 * window * tau1 * (1 - emissivity) * self.counts(self.reflected_temperature)) \
            / (tau2 * window * tau1 * emissivity)
        with np.errstate(invalid="ignore", divide="ignore"):
            return (self.kelvin(own) - KELVIN).astype(np.float32)


def _flir_fff(segments, path: Path) -> bytes | None:
    """The FFF file that a FLIR JPEG carries in its APP1 ``FLIR`` segments, or None."""
    chunks = [payload for marker, payload in segments if marker == 0xE1 and payload.startswith(FLIR_APP1)]
    if not chunks:
        return None
    ordered = sorted(chunks, key=lambda payload: payload[6])
    if [payload[6] for payload in ordered] != list(range(ordered[0][7] + 1)):
        raise InputError(path, f"corrupt FLIR JPEG: {len(chunks)} of {ordered[0][7] + 1} FLIR segments")
    return b"".join(payload[8:] for payload in ordered)


def _fff_records(fff: bytes, path: Path) -> dict[int, bytes]:
    """Record type → record bytes from an FFF file's index (big- or little-endian index)."""
    if len(fff) < 64 or not fff.startswith(FFF_MAGIC):
        raise InputError(path, "corrupt FLIR data: no FFF header")
    order = ">" if 100 <= struct.unpack(">I", fff[20:24])[0] < 200 else "<"
    index, count = struct.unpack(order + "II", fff[24:32])
    records = {}
    for entry in range(count):
        start = index + 32 * entry
        if start + 20 > len(fff):
            raise InputError(path, "corrupt FLIR data: the FFF index runs past the end")
        kind, _, _, _, offset, length = struct.unpack(order + "HHIIII", fff[start:start + 20])
        if kind and offset + length > len(fff):
            raise InputError(path, f"corrupt FLIR data: record 0x{kind:02x} runs past the end (truncated file?)")
        if kind and kind not in records:
            records[kind] = fff[offset:offset + length]
    return records


def _record_order(record: bytes) -> str:
    """Each FFF record starts with the word 2 in its own byte order."""
    return "<" if struct.unpack("<H", record[:2])[0] == 2 else ">"


def _read_fff(path: Path, fff: bytes) -> ThermalFrame:
    records = _fff_records(fff, path)
    if FFF_RAW_DATA not in records or FFF_CAMERA_INFO not in records:
        raise InputError(path, "FLIR file without radiometric data (no raw thermal image or no camera "
                               "calibration in its FFF records)")
    raw, info = records[FFF_RAW_DATA], records[FFF_CAMERA_INFO]
    order = _record_order(raw)
    width, height = struct.unpack(order + "HH", raw[2:6])
    pixels = raw[32:]
    if pixels.startswith(b"\x89PNG"):
        import io

        from PIL import Image

        counts = np.asarray(Image.open(io.BytesIO(pixels)))
        if counts.ndim != 2:
            raise InputError(path, f"FLIR raw thermal image is {' × '.join(map(str, counts.shape))}, "
                                   "not a single band of 16-bit counts")
        counts = counts.astype(np.uint16).byteswap()  # FLIR writes the PNG's 16-bit words swapped
    elif len(pixels) >= width * height * 2:
        counts = np.frombuffer(pixels[:width * height * 2], dtype=order + "u2").reshape(height, width)
    else:
        raise InputError(path, f"corrupt FLIR data: raw image holds {len(pixels)} bytes, "
                               f"{width} × {height} × 2 expected")
    info_order = _record_order(info)
    values = {name: struct.unpack_from(info_order + code, info, offset)[0]
              for name, (offset, code) in FLIR_CAMERA_FIELDS.items()}
    radiometry = FlirRadiometry(**values)
    offset, size = FLIR_MODEL_FIELD
    model = info[offset:offset + size].split(b"\x00")[0].decode("ascii", "replace").strip()
    metadata = {name: round(float(value), 6) for name, value in values.items()}
    metadata["conversion"] = "Planck inversion with emissivity, reflected, atmospheric and window terms"
    gps = records.get(FFF_GPS_INFO)
    if gps is not None and len(gps) >= 0x24 and struct.unpack_from(info_order + "I", gps, 0)[0] == 1:
        latitude, longitude = struct.unpack_from(info_order + "dd", gps, 0x10)
        metadata.update(GpsLatitude=latitude, GpsLongitude=longitude,
                        AbsoluteAltitude=float(struct.unpack_from(info_order + "f", gps, 0x20)[0]))
    camera = model if model.upper().startswith("FLIR") else f"FLIR {model}".strip()
    return ThermalFrame(path, radiometry.celsius(counts), camera, metadata)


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
