"""Backend ``dji_thermal_cli``: the pure-Python port of DJI Thermal SDK v1.8 (PyPI
``dji-thermal-cli``, its ``tsdk`` module: ``open`` ≈ ``dirp_create_from_rjpeg``,
``measure_temperature_c`` ≈ ``dirp_measure_ex``), bit-identical to DJI's SDK on the cameras it
supports. AGPL-3.0: an optional extra, imported only here and only when a DJI frame is decoded.
Its releases declare Python ≥ 3.12 although 1.4.0 runs on 3.11; the Makefile installs that pin
with ``--ignore-requires-python``.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.thermal.dji.sdk_names import SDK_FIELDS, from_sdk, present_ranges


class DjiThermalCli:
    name = "dji_thermal_cli"
    approximate = False

    @staticmethod
    def installed() -> bool:
        try:
            import dji_thermal_cli.tsdk  # noqa: F401
        except ImportError:
            return False
        return True

    @property
    def description(self) -> str:
        try:
            release = version("dji-thermal-cli")
        except PackageNotFoundError:
            release = "?"
        return f"DJI Thermal SDK v1.8 measurement (dji-thermal-cli {release}, pure-Python port)"

    def open(self, data: bytes, path: Path) -> "_Handle":
        from dji_thermal_cli import tsdk

        try:
            return _Handle(tsdk.open(data), path)
        except tsdk.TsdkError as error:
            raise InputError(path, f"DJI R-JPEG not decodable by dji-thermal-cli: {error}") from None


class _Handle:
    def __init__(self, rjpeg, path: Path):
        self.rjpeg, self.path = rjpeg, path

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def _sdk(self, call, *args):
        from dji_thermal_cli import tsdk

        try:
            return call(*args)
        except tsdk.TsdkError as error:
            raise InputError(self.path, f"DJI Thermal SDK (dji-thermal-cli) refused: {error}") from None

    def embedded(self) -> dict[str, float]:
        return from_sdk(self._sdk(self.rjpeg.get_measurement_params).as_dict())

    def ranges(self) -> dict[str, tuple[float, float]]:
        return present_ranges(self._sdk(self.rjpeg.get_measurement_params_range))

    def set(self, parameters: dict[str, float]) -> None:
        from dji_thermal_cli import tsdk

        values = {theirs: parameters[ours] for ours, theirs in SDK_FIELDS.items()}
        self._sdk(self.rjpeg.set_measurement_params, tsdk.MeasurementParams(**values))

    def celsius(self) -> np.ndarray:
        return self._sdk(self.rjpeg.measure_temperature_c)

    def counts(self) -> np.ndarray | None:
        return self._sdk(self.rjpeg.get_original_raw)
