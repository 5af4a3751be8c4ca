"""FLIR radiometric JPEGs and bare FLIR ``.fff`` frames → °C.

The FFF file rides in APP1 segments headed ``FLIR\\0`` (bare ``.fff`` files are the FFF file
itself); its RawData record holds the 16-bit counts and its CameraInfo record the Planck
constants R1, R2, B, F, O and the measurement conditions (emissivity, object distance, reflected
and atmospheric temperature, relative humidity, IR window). Temperature inverts Planck's law
after removing what the atmosphere, the window and the reflected surroundings add to the counts
(``FlirRadiometry``). DJI's Zenmuse XT/XT2 write FLIR data in DJI files: their position and
attitude come from EXIF GPS and DJI XMP, as for every DJI frame.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.exif import FramePose, camera_and_pose
from gaussianfusion_core.thermal.frame import KELVIN, RANGEFINDER, ThermalFrame, ThermalParams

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
#: A frame with more of its pixels than this outside the Planck range is refused (their counts
#: cannot be a temperature under its measurement parameters); fewer are NaN, counted in a note.
MAX_OUT_OF_RANGE = 0.5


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
        with np.errstate(all="ignore"):             # a count no temperature gives is NaN, counted by the reader
            tau1 = tau2 = self.transmission(self.object_distance / 2)
            atmosphere = self.counts(self.atmospheric_temperature)
            own = (raw.astype(np.float64)
                   - (1 - tau2) * atmosphere
                   - tau2 * (1 - window) * self.counts(self.window_temperature)
                   - tau2 * window * (1 - tau1) * atmosphere
                   - tau2 * window * tau1 * (1 - emissivity) * self.counts(self.reflected_temperature)) \
                / (tau2 * window * tau1 * emissivity)
            return (self.kelvin(own) - KELVIN).astype(np.float32)


def flir_fff(segments, path: Path) -> bytes | None:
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


#: Our measurement parameters → (FlirRadiometry field, our value → FLIR's: K for °C, 0–1 for %).
FLIR_MEASUREMENT = {
    "emissivity": ("emissivity", lambda v: v, lambda v: v),
    "distance": ("object_distance", lambda v: v, lambda v: v),
    "humidity": ("relative_humidity", lambda v: v / 100, lambda v: v * 100),
    "reflected_temperature": ("reflected_temperature", lambda v: v + KELVIN, lambda v: v - KELVIN),
    "ambient_temperature": ("atmospheric_temperature", lambda v: v + KELVIN, lambda v: v - KELVIN),
}


def read_fff(path: Path, fff: bytes, params: ThermalParams = ThermalParams(), jpeg: bytes | None = None,
             kind: str = "FLIR FFF") -> ThermalFrame:
    """Decode FFF data (a bare ``.fff`` file, or what a FLIR JPEG's APP1 segments carry — ``jpeg``
    its bytes, for the EXIF/XMP pose and camera) with ``params``' measurement overrides; a record
    shorter than its fields, or a raw image PIL cannot read, is an error naming the file."""
    from PIL import UnidentifiedImageError

    try:
        return _decoded_fff(path, fff, params, jpeg, kind)
    except (struct.error, UnidentifiedImageError, OSError) as error:    # OSError: PIL's truncated image data
        raise InputError(path, f"corrupt FLIR data ({error})") from None


def _decoded_fff(path: Path, fff: bytes, params: ThermalParams, jpeg: bytes | None, kind: str) -> ThermalFrame:
    records = _fff_records(fff, path)
    if FFF_RAW_DATA not in records or FFF_CAMERA_INFO not in records:
        raise InputError(path, "FLIR file without radiometric data (no raw thermal image or no camera "
                               "calibration in its FFF records)")
    raw, info = records[FFF_RAW_DATA], records[FFF_CAMERA_INFO]
    counts = _raw_counts(path, raw)
    info_order = _record_order(info)
    values = {name: struct.unpack_from(info_order + code, info, offset)[0]
              for name, (offset, code) in FLIR_CAMERA_FIELDS.items()}
    embedded_radiometry = FlirRadiometry(**values)
    notes = []
    overrides = params.overrides()
    if overrides.get("distance") == RANGEFINDER:
        notes.append("FLIR frames have no rangefinder reading: embedded distance kept")
        del overrides["distance"]
    radiometry = replace(embedded_radiometry, **{FLIR_MEASUREMENT[name][0]: FLIR_MEASUREMENT[name][1](value)
                                                 for name, value in overrides.items()})
    offset, size = FLIR_MODEL_FIELD
    model = info[offset:offset + size].split(b"\x00")[0].decode("ascii", "replace").strip()
    make, exif_model, pose = camera_and_pose(jpeg) if jpeg is not None else (None, None, FramePose())
    if not pose.has_position:
        pose = _fff_gps_pose(records.get(FFF_GPS_INFO), info_order) or pose
    if model:
        camera = model if model.upper().startswith("FLIR") else f"FLIR {model}"
    else:
        camera = " ".join(part for part in (make, exif_model) if part) or "FLIR"
    celsius = radiometry.celsius(counts)
    missing = ~np.isfinite(celsius)
    share = float(missing.mean())
    if share > MAX_OUT_OF_RANGE:
        raise InputError(path, f"{100 * share:.0f} % of the pixels' counts lie outside the Planck range of the "
                               f"measurement parameters (emissivity {radiometry.emissivity:g}, reflected "
                               f"{radiometry.reflected_temperature - KELVIN:.1f} °C): no temperature; check them")
    if missing.any():
        notes.append(f"{int(missing.sum())} of {missing.size} pixels ({100 * share:.1f} %) have counts outside the "
                     "Planck range of the measurement parameters: no temperature (NaN)")
    metadata = {
        "format": kind, "model": model or exif_model, "backend": "flir_planck",
        "conversion": "Planck inversion with emissivity, reflected, atmospheric and window terms",
        "approximate": False, "embedded": _measurement(embedded_radiometry), "measurement": _measurement(radiometry),
        "distance_source": "manifest" if "distance" in overrides else "embedded",
        "calibration": {name: round(float(value), 6) for name, value in values.items()},
        "raw_width": int(counts.shape[1]), "raw_height": int(counts.shape[0]),
        "pixels_without_temperature": int(missing.sum()), "notes": notes,
    }
    return ThermalFrame(path, celsius, camera, metadata, pose, counts)


def _raw_counts(path: Path, raw: bytes) -> np.ndarray:
    """The RawData record's 16-bit counts (H, W): raw words or a PNG of byte-swapped words."""
    order = _record_order(raw)
    width, height = struct.unpack(order + "HH", raw[2:6])
    if not width or not height:
        raise InputError(path, f"corrupt FLIR data: a raw image of {width} × {height} pixels")
    pixels = raw[32:]
    if pixels.startswith(b"\x89PNG"):
        import io

        from PIL import Image

        counts = np.asarray(Image.open(io.BytesIO(pixels)))
        if counts.ndim != 2:
            raise InputError(path, f"FLIR raw thermal image is {' × '.join(map(str, counts.shape))}, "
                                   "not a single band of 16-bit counts")
        return counts.astype(np.uint16).byteswap()  # FLIR writes the PNG's 16-bit words swapped
    if len(pixels) >= width * height * 2:
        return np.frombuffer(pixels[:width * height * 2], dtype=order + "u2").reshape(height, width)
    raise InputError(path, f"corrupt FLIR data: raw image holds {len(pixels)} bytes, {width} × {height} × 2 expected")


def _measurement(radiometry: FlirRadiometry) -> dict[str, float]:
    """The measurement parameters of ``radiometry`` in our names and units."""
    return {name: round(float(back(getattr(radiometry, field))), 6)
            for name, (field, _, back) in FLIR_MEASUREMENT.items()}


def _fff_gps_pose(gps: bytes | None, order: str) -> FramePose | None:
    """Position from the FFF GPS record (when valid), for bare FLIR frames."""
    if gps is None or len(gps) < 0x24 or struct.unpack_from(order + "I", gps, 0)[0] != 1:
        return None
    latitude, longitude = struct.unpack_from(order + "dd", gps, 0x10)
    altitude = float(struct.unpack_from(order + "f", gps, 0x20)[0])
    return FramePose(latitude=latitude, longitude=longitude, absolute_altitude=altitude, position_source="FLIR FFF GPS")
