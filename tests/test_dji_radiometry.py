"""DJI R-JPEG radiometry as DJI's own SDK gives it: the shared M2EA frames against DJI Thermal SDK
v1.7's temperatures (``shared/data/thermal-m2ea-seq/sdk-reference``, made by DJI's ``libdirp``),
measurement parameters, backends, refusals, and the CLI."""

import json
import os
import subprocess
import sys
from importlib.metadata import metadata

import numpy as np
import pytest

from gaussianfusion_assets.cli import main
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.thermal import ThermalParams, read_thermal
from gaussianfusion_core.thermal.dji import SDK_ENVIRONMENT
from tests.conftest import FIXTURES, REPO, shared_data

SEQUENCE = shared_data() / "thermal-m2ea-seq"
REFERENCES = sorted((SEQUENCE / "sdk-reference").glob("*.celsius.npz"))
FRAME = SEQUENCE / "DJI_20250117111343_0139_T.JPG"


def reference_of(path):
    return np.load(SEQUENCE / "sdk-reference" / path.name.replace(".JPG", ".celsius.npz"))["celsius"]


def frames_of_references():
    return [SEQUENCE / p.name.replace(".celsius.npz", ".JPG") for p in REFERENCES]


def test_dji_thermal_cli_runs_on_this_python_although_its_release_declares_3_12():
    declared = metadata("dji-thermal-cli")["Requires-Python"]
    assert declared == ">=3.12"
    frame = read_thermal(FRAME, params=ThermalParams(backend="dji_thermal_cli"))
    assert frame.metadata["backend"] == "dji_thermal_cli"
    assert np.array_equal(frame.celsius, reference_of(FRAME))  # on Python 3.11 as well


def test_the_six_m2ea_frames_match_dji_sdk_through_the_thermal_command(tmp_path, capsys):
    assert len(REFERENCES) == 6
    assert main(["thermal", *map(str, frames_of_references()), "-o", str(tmp_path), "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    from gaussianfusion_core.io.raster import read_raster_pixels

    for row, path in zip(rows, frames_of_references()):
        celsius, _ = read_raster_pixels(tmp_path / f"{path.stem}_celsius.tif")
        difference = np.abs(celsius.astype(np.float64) - reference_of(path))
        assert difference.mean() <= 0.05 and difference.max() <= 0.15
        assert row["backend"] in ("dji_thermal_cli", "dji_sdk") and row["approximate"] is False


def test_thermal_json_prints_the_camera_model_and_the_measurement_parameters_used(capsys):
    assert main(["thermal", str(FRAME), "--json", "--emissivity", "0.9", "--distance", "20"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["camera"] == "DJI MAVIC2-ENTERPRISE-ADVANCED" and row["model"] == "MAVIC2-ENTERPRISE-ADVANCED"
    # the embedded values DJI's SDK reads from this frame's APP4 block (the reference was made with them)
    assert row["embedded"] == {"distance": 5.0, "humidity": 50.0, "emissivity": 0.95,
                               "reflected_temperature": 25.0, "ambient_temperature": 25.0}
    assert row["measurement"] == {**row["embedded"], "emissivity": 0.9, "distance": 20.0}
    assert row["distance_source"] == "manifest"
    assert row["pose"]["latitude"] == pytest.approx(23.0639912) and row["pose"]["gimbal_pitch"] == -90.0
    assert (row["width"], row["height"]) == (640, 512)


def test_emissivity_override_changes_temperatures_exactly_as_the_sdk_called_directly():
    from dji_thermal_cli import tsdk

    rjpeg = tsdk.open(FRAME.read_bytes())
    params = rjpeg.get_measurement_params()
    params.emissivity = 0.8
    rjpeg.set_measurement_params(params)
    direct = rjpeg.measure_temperature_c()
    ours = read_thermal(FRAME, params=ThermalParams(emissivity=0.8))
    assert np.array_equal(ours.celsius, direct)
    # a lower emissivity reads a scene warmer than its surroundings (25 °C reflected) warmer
    warm = reference_of(FRAME) > 25
    assert (ours.celsius[warm] > reference_of(FRAME)[warm]).all()


def test_a_parameter_outside_the_cameras_range_is_refused_naming_the_frame_and_range():
    with pytest.raises(InputError, match=r"0139_T.JPG: distance 30 is outside what MAVIC2-ENTERPRISE-ADVANCED "
                                         r"accepts \(1–25"):
        read_thermal(FRAME, params=ThermalParams(distance=30.0))
    with pytest.raises(InputError, match="emissivity must be a number"):
        ThermalParams(emissivity=1.5)


def test_rangefinder_distance_without_a_reading_keeps_the_embedded_distance_and_says_so():
    frame = read_thermal(FRAME, params=ThermalParams(distance="rangefinder"))
    assert frame.metadata["distance_source"] == "embedded" and frame.metadata["measurement"]["distance"] == 5.0
    assert "no valid rangefinder reading" in frame.metadata["notes"][0]
    assert np.array_equal(frame.celsius, reference_of(FRAME))


def test_the_approximation_only_when_asked_and_it_says_so():
    approximate = read_thermal(FRAME, params=ThermalParams(approximate=True))
    assert approximate.metadata["approximate"] is True and "APPROXIMATION" in approximate.metadata["conversion"]
    assert approximate.metadata["measurement"] == {}  # no measurement parameter applies to it
    expected = ((approximate.counts >> 2) * 0.0625 - 273.15).astype(np.float32)  # the formula, computed plainly
    assert np.array_equal(approximate.celsius, expected)
    assert np.abs(approximate.celsius - reference_of(FRAME)).mean() > 1  # and it is not DJI's °C


def _cli_without_backends(args, tmp_path):
    """The CLI in a Python where dji_thermal_cli cannot be imported and no DJI SDK is set."""
    code = ("import sys; sys.modules['dji_thermal_cli'] = None; "
            "from gaussianfusion_assets.cli import main; sys.exit(main(sys.argv[1:]))")
    environment = {k: v for k, v in os.environ.items() if k != SDK_ENVIRONMENT}
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=REPO,
                          env=environment, timeout=120)


def test_without_a_backend_dji_frames_are_refused_in_one_line_and_flir_frames_still_decode(tmp_path):
    refused = _cli_without_backends(["thermal", str(FRAME)], tmp_path)
    assert refused.returncode == 2 and refused.stdout == ""
    line, = refused.stderr.strip().splitlines()
    assert "0139_T.JPG: DJI R-JPEG needs DJI's radiometry" in line
    assert "dji-thermal-cli" in line and SDK_ENVIRONMENT in line and "approximate = true" in line
    flir = _cli_without_backends(["thermal", str(FIXTURES / "thermal-flir" / "duo-pro-r.fff"), "--json"], tmp_path)
    assert flir.returncode == 0 and json.loads(flir.stdout)["backend"] == "flir_planck"


def test_a_dji_sdk_folder_without_libdirp_is_refused_naming_it(tmp_path):
    with pytest.raises(InputError, match=f"{tmp_path}: DJI Thermal SDK folder without libdirp"):
        read_thermal(FRAME, params=ThermalParams(dji_sdk=str(tmp_path)))


@pytest.mark.skipif(not os.environ.get(SDK_ENVIRONMENT), reason=f"{SDK_ENVIRONMENT} names no DJI Thermal SDK here")
def test_dji_sdk_backend_gives_the_reference_temperatures_and_parameters():
    for path in frames_of_references():
        native = read_thermal(path, params=ThermalParams(backend="dji_sdk"))
        assert native.metadata["backend"] == "dji_sdk"
        assert np.array_equal(native.celsius, reference_of(path))
        port = read_thermal(path, params=ThermalParams(backend="dji_thermal_cli", emissivity=0.9))
        again = read_thermal(path, params=ThermalParams(backend="dji_sdk", emissivity=0.9))
        assert np.array_equal(port.celsius, again.celsius) and port.metadata["measurement"] == again.metadata["measurement"]
