"""What a decoded radiometric frame is (``ThermalFrame``) and how a flight asks for it to be
decoded (``ThermalParams``: the radiometry backend and the measurement parameters).

Measurement parameters, with the names and units used everywhere in GaussianFusion:
``emissivity`` (0–1), ``distance`` (m, to the object), ``humidity`` (relative, %),
``reflected_temperature`` (°C, of the surroundings the object reflects) and
``ambient_temperature`` (°C, of the air). Each frame's embedded values are read; the manifest
(``[sensor_clouds.thermal]``) or the CLI may override any of them for every frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.exif import FramePose

KELVIN = 273.15
#: Measurement parameter → (unit, lowest, highest accepted value; None = unbounded). A camera's
#: own ranges (narrower, e.g. distance 1–25 m on DJI iirp cameras) are checked at decoding.
MEASUREMENT_PARAMETERS: dict[str, tuple[str, float | None, float | None]] = {
    "emissivity": ("(fraction)", 0.0, 1.0),
    "distance": ("m", 0.0, None),
    "humidity": ("%", 0.0, 100.0),
    "reflected_temperature": ("°C", -KELVIN, None),
    "ambient_temperature": ("°C", -KELVIN, None),
}
#: ``backend`` choices for DJI R-JPEGs; ``auto`` takes DJI's own SDK when a path to it is set,
#: else dji-thermal-cli when installed.
DJI_BACKEND_CHOICES = ("auto", "dji_sdk", "dji_thermal_cli")
#: ``distance = "rangefinder"``: each frame's laser-rangefinder distance where it has a valid one.
RANGEFINDER = "rangefinder"


@dataclass(frozen=True)
class ThermalFrame:
    """One decoded frame: ``celsius`` (H, W) float32 °C (NaN where the camera gives no
    temperature), ``counts`` (H, W) the sensor's raw counts when the format has them (structure
    from motion finds features in them, so measurement parameters never move the geometry),
    ``camera`` (make and model), ``pose`` (EXIF/XMP position and attitude) and ``metadata``:
    format, backend, conversion, the measurement parameters ``embedded`` in the file and those
    ``measurement`` used, ``approximate``, notes."""

    path: Path
    celsius: np.ndarray
    camera: str
    metadata: dict = field(default_factory=dict)
    pose: FramePose = field(default_factory=FramePose)
    counts: np.ndarray | None = None

    @property
    def feature_image(self) -> np.ndarray:
        """What features are found in: the raw counts, else the temperatures."""
        return self.celsius if self.counts is None else self.counts


@dataclass(frozen=True)
class ThermalParams:
    """How radiometric frames become °C (the manifest's ``[sensor_clouds.thermal]``).

    ``backend``: auto | dji_sdk | dji_thermal_cli, for DJI R-JPEGs. ``dji_sdk``: the folder of
    DJI Thermal SDK's ``libdirp`` ("" = the ``DJI_THERMAL_SDK`` environment variable).
    ``approximate``: decode DJI frames with the approximation °C = (raw >> 2) × 0.0625 − 273.15
    instead (no measurement parameters; carried visibly in every product). The measurement
    parameters (see the module) override each frame's embedded values when set; ``distance``
    may also be ``"rangefinder"``."""

    backend: str = "auto"
    dji_sdk: str = ""
    approximate: bool = False
    emissivity: float | None = None
    distance: float | str | None = None
    humidity: float | None = None
    reflected_temperature: float | None = None
    ambient_temperature: float | None = None

    def __post_init__(self):
        if self.backend not in DJI_BACKEND_CHOICES:
            raise InputError(None, f"unknown thermal backend {self.backend!r} (use {', '.join(DJI_BACKEND_CHOICES)})")
        if not isinstance(self.dji_sdk, str) or not isinstance(self.approximate, bool):
            raise InputError(None, "dji_sdk must be a path (text) and approximate true or false")
        for name, (unit, low, high) in MEASUREMENT_PARAMETERS.items():
            value = getattr(self, name)
            if value is None or (name == "distance" and value == RANGEFINDER):
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not _within(name, value):
                bounds = f"{low if low is not None else '−∞'} – {high if high is not None else '∞'}"
                allowed = f" or {RANGEFINDER!r}" if name == "distance" else ""
                raise InputError(None, f"{name} must be a number in {bounds} {unit}{allowed}, got {value!r}")
            object.__setattr__(self, name, float(value))

    def overrides(self) -> dict[str, float | str]:
        """The measurement parameters set here (name → value), the others keep each frame's own."""
        return {name: getattr(self, name) for name in MEASUREMENT_PARAMETERS if getattr(self, name) is not None}


def _within(name: str, value: float) -> bool:
    """``value`` inside the bounds of ``MEASUREMENT_PARAMETERS``; emissivity and distance above 0."""
    _, low, high = MEASUREMENT_PARAMETERS[name]
    if not math.isfinite(value) or (high is not None and value > high):
        return False
    return low is None or (value > low if name in ("emissivity", "distance") else value >= low)


def frame_row(frame: ThermalFrame) -> dict:
    """A frame's camera, radiometry and measurement parameters (used and embedded) and its °C
    range, as one flat table row."""
    meta = frame.metadata
    row = {"camera": frame.camera, "format": meta.get("format"), "backend": meta.get("backend"),
           "conversion": meta.get("conversion"), "approximate": bool(meta.get("approximate")),
           "distance_source": meta.get("distance_source")}
    for prefix in ("measurement", "embedded"):
        row.update({f"{prefix}_{name}": meta.get(prefix, {}).get(name) for name in MEASUREMENT_PARAMETERS})
    finite = frame.celsius[np.isfinite(frame.celsius)]
    row.update(width=int(frame.celsius.shape[1]), height=int(frame.celsius.shape[0]),
               pixels_without_temperature=int(frame.celsius.size - finite.size),
               min_celsius=float(finite.min()) if finite.size else None,
               max_celsius=float(finite.max()) if finite.size else None,
               mean_celsius=float(finite.mean()) if finite.size else None,
               notes="; ".join(meta.get("notes", [])))
    return row


def flight_radiometry(frames: list[ThermalFrame]) -> dict:
    """How a flight's frames were decoded: camera, backend, conversion, whether approximate, and
    the measurement parameters (one set when every frame used the same, else each frame's)."""
    settings = [frame.metadata.get("measurement", {}) for frame in frames]
    same = all(s == settings[0] for s in settings)
    return {"camera": sorted({frame.camera for frame in frames}),
            "backend": sorted({str(frame.metadata.get("backend")) for frame in frames}),
            "conversion": sorted({str(frame.metadata.get("conversion")) for frame in frames}),
            "approximate": any(frame.metadata.get("approximate") for frame in frames),
            "frames": len(frames),
            "measurement": settings[0] if same else {frame.path.name: s for frame, s in zip(frames, settings)}}


def radiometry_vlr(radiometry: dict) -> dict:
    """A LAS VLR record (the layout ``write_las`` copies) carrying ``radiometry`` as JSON."""
    import json

    return {"user_id": "GaussianFusion", "record_id": 1, "description": "thermal radiometry (JSON)",
            "data": json.dumps(radiometry, sort_keys=True).encode()}
