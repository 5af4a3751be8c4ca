"""The gaussianfusion command line, run in-process on the sample data."""

import json
import subprocess
import sys

import laspy
import numpy as np
import pytest

from gaussianfusion_assets.cli import main
from tests.conftest import AUTZEN_JPG, AUTZEN_LAS, IGN_LAZ, IGN_RGB, shared_data


def test_info_prints_points_attributes_crs_bounds_and_origin(capsys):
    assert main(["info", str(IGN_LAZ), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["points"] == 60653
    assert "Lambert-93" in report["crs"] and "EPSG:2154" in report["crs"]
    assert report["origin"] == [770550.0, 6277550.0, 20.0]
    assert report["attributes"]["classification"]["type"] == "uint8"
    assert report["bounds_max"][0] == pytest.approx(770600.0)


def test_compare_json_prints_one_object_with_every_metric(capsys):
    folder = shared_data() / "pdal-autzen"
    args = ["compare", str(folder / "autzen-bmx-2023.las"), str(folder / "autzen-bmx-2010.las"), "--json"]
    assert main(args + ["--threshold", "0.5"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert {"rmse", "chamfer", "hausdorff", "p50", "p90", "p95", "p99", "fscore", "points_1", "points_2"} <= set(row)
    assert row["points_1"] == 687 and row["threshold"] == 0.5 and row["rmse"] > 0


def test_colorize_writes_the_cloud_with_colour_and_confidence(tmp_path, capsys):
    out = tmp_path / "coloured.laz"
    assert main(["colorize", str(IGN_LAZ), str(IGN_RGB), "-o", str(out)]) == 0
    written = laspy.read(out)
    assert len(written.points) == 60653 and written.red.max() > 0
    assert "confidence" in written.point_format.extra_dimension_names
    np.testing.assert_array_equal(written.X, laspy.read(IGN_LAZ).X)
    assert "0 points outside" in capsys.readouterr().out


def test_colorize_to_ply_keeps_lidar_dimensions(tmp_path):
    out = tmp_path / "autzen.ply"
    assert main(["colorize", str(AUTZEN_LAS), str(AUTZEN_JPG), "-o", str(out)]) == 0
    header = out.read_bytes()[:2000].decode("ascii", "replace")
    assert "property double x" in header and "property float confidence" in header
    assert "property ushort intensity" in header


@pytest.mark.parametrize("args, message", [
    (["info", "missing.laz"], "missing.laz: file not found"),
    (["compare", str(IGN_LAZ), "nowhere.ply"], "nowhere.ply: file not found"),
    (["colorize", str(IGN_LAZ), str(AUTZEN_JPG), "-o", "never.laz"], "autzen.jpg: raster does not overlap"),
])
def test_bad_input_exits_2_with_one_line_on_stderr(args, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(args) == 2
    error = capsys.readouterr().err
    assert message in error and error.count("\n") == 1
    assert not (tmp_path / "never.laz").exists()


def _truncated_las(folder):
    path = folder / "cut.las"
    path.write_bytes(AUTZEN_LAS.read_bytes()[:1_000_000])
    return path, "cut.las: truncated"


def _laz_not_laz(folder):
    path = folder / "text.laz"
    path.write_text("1,2,3\n")
    return path, "text.laz: not a readable LAS/LAZ file"


def _ply_without_xyz(folder):
    path = folder / "uv.ply"
    path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float u\nend_header\n1\n")
    return path, "uv.ply: PLY vertices have no x/y/z properties"


@pytest.mark.parametrize("make_bad_file", [_truncated_las, _laz_not_laz, _ply_without_xyz],
                         ids=lambda f: f.__name__.strip("_"))
@pytest.mark.parametrize("command", ["info", "compare", "colorize"])
def test_bad_cloud_file_fails_every_command_with_one_line(tmp_path, capsys, make_bad_file, command):
    bad, message = make_bad_file(tmp_path)
    out = tmp_path / "out.laz"
    args = {"info": ["info", str(bad)], "compare": ["compare", str(bad), str(IGN_LAZ)],
            "colorize": ["colorize", str(bad), str(IGN_RGB), "-o", str(out)]}[command]
    assert main(args) == 2
    error = capsys.readouterr().err
    assert message in error and error.count("\n") == 1
    assert not out.exists()


def _point_materialize_at(tmp_path, monkeypatch):
    monkeypatch.setenv("GAUSSIANFUSION_PRODUCTS", str(tmp_path / "products"))
    monkeypatch.setenv("DAGSTER_HOME", str(tmp_path / "dagster"))
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    monkeypatch.setenv("GAUSSIANFUSION_MLFLOW_ARTIFACTS", str(tmp_path / "artifacts"))


def test_materialize_with_a_broken_manifest_exits_2_with_one_line(tmp_path, flights_root, monkeypatch, capsys):
    _point_materialize_at(tmp_path, monkeypatch)
    manifest = flights_root / "autzen" / "flight.toml"
    manifest.write_text(manifest.read_text().replace("[inputs.rgb]", "[inputs.rbg]"))
    assert main(["materialize", "--flights-root", str(flights_root), "--flight", "autzen"]) == 2
    error = capsys.readouterr().err
    assert "flight.toml: unknown modality in [inputs] 'rbg' (did you mean 'rgb'?)" in error
    assert error.count("\n") == 1


def test_materialize_prints_the_summary_and_reports_up_to_date_on_the_second_run(
        tmp_path, flights_root, monkeypatch, capsys):
    _point_materialize_at(tmp_path, monkeypatch)
    args = ["materialize", "--flights-root", str(flights_root), "--flight", "autzen"]
    assert main(args) == 0
    first = capsys.readouterr().out
    assert first.count("materialized") == 5 and "Dagster instance" in first and "MLflow store" in first
    assert main(args) == 0
    assert capsys.readouterr().out.count("up to date") == 5
    assert main(["materialize", "--flights-root", str(flights_root), "--flight", "nope"]) == 2
    assert "nope: no such flight" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["info", "compare", "colorize", "materialize"])
def test_every_command_has_help(command):
    result = subprocess.run([sys.executable, "-m", "gaussianfusion_assets.cli", command, "--help"],
                            capture_output=True, text=True)
    assert result.returncode == 0 and "usage: gaussianfusion" in result.stdout
