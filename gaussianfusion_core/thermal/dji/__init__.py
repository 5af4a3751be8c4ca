"""DJI R-JPEGs → °C through a backend that reproduces DJI's Thermal SDK.

DJI's thermal cameras keep the raw frame in APP3 segments and the calibration and measurement
parameters in APP4; how counts become °C differs per camera family (DJI's ``iirp``, ``girp``,
``dirp`` and ``hirp`` plug-ins: M2EA, M3T, M3TD, M30T, M4T, H20N, H30T, H20T, XT S). No formula
does it for all of them, so a backend does:

- ``dji_sdk`` (``native_sdk``): DJI's own Thermal SDK (``libdirp``) through ctypes, when a user
  has it (``DJI_THERMAL_SDK`` or the manifest's ``dji_sdk`` names its folder); chosen first.
- ``dji_thermal_cli`` (``thermal_cli``): the pure-Python port of DJI Thermal SDK v1.8 on PyPI —
  AGPL-3.0, so an optional extra of this MIT project (``pip install 'gaussianfusion[dji]'``).
- ``approximate`` (``approximation``): °C = (raw >> 2) × 0.0625 − 273.15, only when a flight
  asks for it with ``approximate = true``; it applies no measurement parameter and says so.

With neither SDK available a DJI frame is refused with one line naming both. Every backend
offers the same ``DjiHandle``: the embedded measurement parameters and the camera's accepted
range of each, setting them, the °C image (``dirp_measure_ex``) and the raw counts.
"""

from __future__ import annotations

import os
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Protocol

import numpy as np

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.exif import camera_and_pose
from gaussianfusion_core.thermal.frame import RANGEFINDER, ThermalFrame, ThermalParams

SDK_ENVIRONMENT = "DJI_THERMAL_SDK"
#: Below this the SDK writes its "no temperature" floor (about −273 °C): such pixels become NaN.
NO_TEMPERATURE_BELOW = -273.0
NO_BACKEND = ("DJI R-JPEG needs DJI's radiometry: install the optional extra dji-thermal-cli "
              "(AGPL-3.0; `make install-dji`, or pip install 'gaussianfusion[dji]') or point "
              f"{SDK_ENVIRONMENT} (or [sensor_clouds.thermal] dji_sdk) at DJI Thermal SDK's libdirp "
              "folder; `approximate = true` accepts the approximation instead")


class DjiHandle(AbstractContextManager, Protocol):
    """One opened R-JPEG (measurement parameters by the names of ``MEASUREMENT_PARAMETERS``)."""

    def embedded(self) -> dict[str, float]: ...
    def ranges(self) -> dict[str, tuple[float, float]]: ...
    def set(self, parameters: dict[str, float]) -> None: ...
    def celsius(self) -> np.ndarray: ...
    def counts(self) -> np.ndarray | None: ...


class DjiBackend(Protocol):
    """A way to DJI's radiometry: ``name``, a ``description`` for reports, ``open``."""

    name: str
    description: str
    approximate: bool

    def open(self, data: bytes, path: Path) -> DjiHandle: ...


def dji_backend(params: ThermalParams, path: Path | None = None) -> DjiBackend:
    """The backend ``params`` asks for (``auto``: DJI's SDK when its folder is set, else
    dji-thermal-cli); raises ``InputError`` naming ``path`` when none is available."""
    if params.approximate:
        from gaussianfusion_core.thermal.dji.approximation import Approximation

        return Approximation()
    folder = params.dji_sdk or os.environ.get(SDK_ENVIRONMENT, "")
    if params.backend in ("auto", "dji_sdk") and folder:
        from gaussianfusion_core.thermal.dji.native_sdk import DjiThermalSdk

        return DjiThermalSdk.load(Path(folder))
    if params.backend == "dji_sdk":
        raise InputError(path, f"backend dji_sdk needs the SDK's folder in {SDK_ENVIRONMENT} or "
                               "[sensor_clouds.thermal] dji_sdk")
    from gaussianfusion_core.thermal.dji.thermal_cli import DjiThermalCli

    if DjiThermalCli.installed():
        return DjiThermalCli()
    raise InputError(path, NO_BACKEND)


def is_dji_rjpeg(segments) -> bool:
    """A JPEG with DJI's APP3 thermal segments."""
    return any(marker == 0xE3 for marker, _ in segments)


def read_dji(path: Path, data: bytes, params: ThermalParams = ThermalParams()) -> ThermalFrame:
    """Decode one DJI R-JPEG with the chosen backend and the measurement parameters: the
    embedded ones, overridden by ``params``; ``distance = "rangefinder"`` takes the frame's laser
    rangefinder distance (clamped to the camera's range, with a note) where it has a valid one."""
    backend = dji_backend(params, path)
    make, model, pose = camera_and_pose(data)
    notes: list[str] = []
    with backend.open(data, path) as handle:
        ranges = handle.ranges()
        embedded = {name: value for name, value in handle.embedded().items() if name in ranges}
        wanted, distance_source = _requested(params, pose, notes)
        accepted = {}
        for name, value in wanted.items():
            if name not in ranges:
                notes.append(f"{name} not applied: {backend.name} measures {model or 'this camera'} without it")
                continue
            low, high = ranges[name]
            if distance_source == RANGEFINDER and name == "distance" and not low <= value <= high:
                notes.append(f"rangefinder distance {value:.2f} m outside the camera's {low:g}–{high:g} m: clamped")
                value = min(max(value, low), high)
            if not low - 1e-6 <= value <= high + 1e-6:
                raise InputError(path, f"{name} {value:g} is outside what {model or 'this camera'} accepts "
                                       f"({low:g}–{high:g}, DJI Thermal SDK)")
            accepted[name] = value
        if accepted:
            handle.set({**embedded, **accepted})
        used = {name: value for name, value in handle.embedded().items() if name in ranges}
        celsius = handle.celsius().astype(np.float32, copy=False)
        counts = handle.counts()
    missing = ~np.isfinite(celsius) | (celsius < NO_TEMPERATURE_BELOW)
    if missing.any():
        celsius = np.where(missing, np.float32(np.nan), celsius)
    metadata = {
        "format": "DJI R-JPEG", "model": model, "backend": backend.name, "conversion": backend.description,
        "approximate": backend.approximate, "embedded": _rounded(embedded), "measurement": _rounded(used),
        "distance_source": distance_source if "distance" in accepted else "embedded",
        "raw_width": int(celsius.shape[1]), "raw_height": int(celsius.shape[0]),
        "pixels_without_temperature": int(missing.sum()), "notes": notes,
    }
    camera = " ".join(part for part in (make or "DJI", model) if part) if model else "DJI R-JPEG"
    return ThermalFrame(path, celsius, camera, metadata, pose, counts)


def _requested(params: ThermalParams, pose, notes: list[str]) -> tuple[dict[str, float], str]:
    """The overrides to apply and where the distance comes from (manifest, rangefinder, embedded)."""
    wanted = params.overrides()
    source = "manifest" if "distance" in wanted else "embedded"
    if wanted.get("distance") == RANGEFINDER:
        if pose.rangefinder_distance is None:
            notes.append(f"no valid rangefinder reading (status {pose.rangefinder_status or 'absent'}): "
                         "embedded distance kept")
            del wanted["distance"]
            source = "embedded"
        else:
            wanted["distance"], source = pose.rangefinder_distance, RANGEFINDER
    return wanted, source


def _rounded(parameters: dict[str, float]) -> dict[str, float]:
    """Float32 values from the SDK as the decimals they stand for (0.949999988 → 0.95)."""
    return {name: float(f"{value:.6g}") for name, value in parameters.items()}
