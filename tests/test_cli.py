"""The gaussianfusion command line, run in-process on the sample data."""

import json
import subprocess
import sys

import laspy
import numpy as np
import pytest

from gaussianfusion_assets.assets import FLIGHT_ASSETS
from gaussianfusion_assets.cli import main
from tests.conftest import AUTZEN_JPG, AUTZEN_LAS, BMX_2010, BMX_2023, FIXTURES, IGN_LAZ, IGN_RGB, shared_data

FIXTURES_TILE_ELSEWHERE = FIXTURES / "ign-lidarhd" / "test_data_77050_627755_LA93_IGN69.laz"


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


def test_compare_of_a_cloud_without_a_crs_warns_on_stderr_and_still_compares(tmp_path, capsys):
    """A PLY has no CRS: compared with the CRS-bearing LAZ it came from, it is taken to be in that
    CRS — said in one warning line naming it — and the distances are 0 (the same points)."""
    from gaussianfusion_core.io import read_cloud, write_ply

    ply = tmp_path / "no_crs.ply"
    write_ply(read_cloud(IGN_LAZ), ply)
    assert main(["compare", str(IGN_LAZ), str(ply), "--json"]) == 0
    captured = capsys.readouterr()
    assert captured.err.count("\n") == 1 and f"warning: {ply}: no CRS; taken to be in the CRS of {IGN_LAZ}" in captured.err
    assert json.loads(captured.out)["hausdorff"] == pytest.approx(0, abs=1e-6)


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
    assert "property double x" in header and "property float scalar_confidence" in header
    assert "property ushort scalar_intensity" in header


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
    args = ["materialize", "--flights-root", str(flights_root), "--flight", "autzen",
            "--group", "integration", "--group", "change"]  # clustering has tests of its own
    assert main(args) == 0
    first = capsys.readouterr().out
    assets = len([asset for asset in FLIGHT_ASSETS if asset.group_names_by_key[asset.key] in ("integration", "change")])
    table_rows = [line for line in first.splitlines() if line.startswith("│")]
    assert sum("│ materialized │" in line for line in table_rows) == assets
    assert "Dagster instance" in first and "MLflow store" in first
    # piped, the progress came first: one line per finished asset, numbered
    progress = [line for line in first.splitlines() if line.startswith("[") and line.endswith(" materialized")]
    assert len(progress) == assets and progress[-1].split()[-3] == f"{assets}/{assets}"
    assert main([*args, "--report", str(tmp_path / "site")]) == 0
    second = capsys.readouterr().out
    assert sum("│ up to date │" in line for line in second.splitlines()) == assets
    assert "autzen: 0 assets to run" in second
    page = (tmp_path / "site" / "autzen.html").read_text(encoding="utf-8")  # what was made, and what was not
    assert "id='integration'" in page and "clustering_metrics was not made" in page
    assert "href='autzen.html'" in (tmp_path / "site" / "index.html").read_text(encoding="utf-8")
    assert main(["materialize", "--flights-root", str(flights_root), "--flight", "nope"]) == 2
    assert "nope: no such flight" in capsys.readouterr().err


def test_cluster_writes_every_dimension_and_the_labels_and_prints_the_scores(tmp_path, capsys):
    out = tmp_path / "clusters.ply"
    assert main(["cluster", str(IGN_LAZ), "--encoder", "geometric", "--clusterer", "kmeans", "--k", "5",
                 "--sample-size", "10000", "-o", str(out), "--json"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["clusters"] == 5 and row["ari"] > 0.3 and 0 < row["miou"] <= 1 and row["points"] == 60653
    from gaussianfusion_core.io import read_cloud

    written, original = read_cloud(out), read_cloud(IGN_LAZ)
    assert set(original.attrs) | {"cluster"} == set(written.attrs)
    assert sorted(np.unique(written.attrs["cluster"]).tolist()) == [0, 1, 2, 3, 4]
    assert main(["cluster", str(IGN_LAZ), "--ignore-classes", "one", "-o", str(out)]) == 2
    assert "--ignore-classes" in capsys.readouterr().err
    assert main(["cluster", str(IGN_LAZ), "--clusterer", "dbscan", "--param", "k=3", "-o", str(out)]) == 2
    assert "unknown parameter 'k' of clusterer 'dbscan'" in capsys.readouterr().err
    assert main(["cluster", str(IGN_LAZ), "--clusterer", "dbscan", "--param", "eps", "-o", str(out)]) == 2
    assert "--param: expected NAME=VALUE" in capsys.readouterr().err
    assert main(["cluster", str(IGN_LAZ), "--clusterer", "hdbscan", "--param", "min_cluster_size=400",
                 "--sample-size", "5000", "-o", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["clusters"] >= 1


@pytest.mark.parametrize("command", ["info", "compare", "colorize", "register", "m3c2", "thermal", "transfer",
                                     "sfm", "cluster", "materialize"])
def test_every_command_has_help(command):
    result = subprocess.run([sys.executable, "-m", "gaussianfusion_assets.cli", command, "--help"],
                            capture_output=True, text=True)
    assert result.returncode == 0 and "usage: gaussianfusion" in result.stdout


def test_register_json_reports_transform_verdict_and_residuals_and_writes_the_aligned_cloud(tmp_path, capsys):
    from gaussianfusion_core.io import read_cloud, write_las
    from tests.test_register import random_halves, random_motion

    target, half = random_halves(read_cloud(IGN_LAZ), np.random.default_rng(1))
    write_las(target, tmp_path / "target.laz")
    write_las(half.transform(random_motion(half, np.random.default_rng(2))), tmp_path / "source.laz")
    out = tmp_path / "aligned.laz"
    code = main(["register", str(tmp_path / "source.laz"), str(tmp_path / "target.laz"), "-o", str(out), "--json"])
    report = json.loads(capsys.readouterr().out)
    assert code == 0 and report["verdict"] == "converged"
    assert np.asarray(report["transform"]).shape == (4, 4)
    assert {"reason", "fitness", "inlier_rmse", "p50", "p90", "p95", "p99"} <= set(report)
    aligned = laspy.read(out)
    assert "residual" in aligned.point_format.extra_dimension_names
    error = np.linalg.norm(np.column_stack([aligned.x, aligned.y, aligned.z]) - half.absolute_xyz, axis=1)
    assert error.max() < 0.05


def test_register_exits_3_for_degenerate_and_4_for_failed_writing_nothing(tmp_path, capsys):
    from gaussianfusion_core.io import read_cloud, write_las

    tile = read_cloud(IGN_LAZ)
    ground = tile.select(tile.attrs["classification"] == 2)
    shift = np.eye(4)
    shift[:3, 3] = [4.0, 3.0, 0.0]
    write_las(ground, tmp_path / "ground.laz")
    write_las(ground.transform(shift), tmp_path / "ground_shifted.laz")
    assert main(["register", str(tmp_path / "ground_shifted.laz"), str(tmp_path / "ground.laz")]) == 3
    assert "degenerate: under-constrained along" in capsys.readouterr().out
    out = tmp_path / "never.laz"
    other = FIXTURES_TILE_ELSEWHERE
    assert main(["register", str(other), str(IGN_LAZ), "-o", str(out)]) == 4
    assert "failed" in capsys.readouterr().out and not out.exists()


@pytest.mark.parametrize("anchors", ["1,2,3", "1,2,3,4,5,x"])
def test_register_refuses_anchor_pairs_that_are_not_two_by_three_numbers(anchors, capsys):
    assert main(["register", str(IGN_LAZ), str(IGN_LAZ), "--source-anchors", anchors,
                 "--target-anchors", "1,2,3,4,5,6"]) == 2
    assert "expected 2 × 3 numbers" in capsys.readouterr().err


def test_m3c2_writes_core_points_with_fields_and_json_per_core_point(tmp_path, capsys):
    out = tmp_path / "m3c2.laz"
    assert main(["m3c2", str(BMX_2010), str(BMX_2023), "-o", str(out)]) == 0
    assert "significant" in capsys.readouterr().out
    written = laspy.read(out)
    assert {"distance", "uncertainty", "significant", "std_dev1", "std_dev2", "count1", "count2"} <= set(
        written.point_format.extra_dimension_names)
    cores = tmp_path / "cores.txt"
    cores.write_text("X,Y,Z,name\n194490,259240,430,a\n194480,259230,428,b\n")
    assert main(["m3c2", str(BMX_2010), str(BMX_2023), "--core", str(cores), "--json",
                 "--normal-radius", "3", "--cylinder-radius", "2", "--cylinder-halflength", "10"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(rows) == 2 and rows[0]["x"] == 194490 and rows[0]["count1"] > 0
    assert set(rows[0]) >= {"distance", "uncertainty", "significant", "std_dev1", "std_dev2", "count1", "count2"}


def test_m3c2_refuses_a_core_file_without_xyz_rows(tmp_path, capsys):
    cores = tmp_path / "cores.txt"
    cores.write_text("X,Y,Z\nnot,numbers,here\n")
    assert main(["m3c2", str(BMX_2010), str(BMX_2023), "--core", str(cores)]) == 2
    assert "cores.txt: core points must be comma-separated X,Y,Z rows" in capsys.readouterr().err


def test_thermal_writes_celsius_tiffs_and_prints_json_per_frame(tmp_path, capsys):
    frames = sorted((shared_data() / "thermal-m2ea-seq").glob("*_T.JPG"))[:2]
    assert main(["thermal", *map(str, frames), "-o", str(tmp_path), "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [row["width"] for row in rows] == [640, 640] and rows[0]["camera"].startswith("DJI")
    assert rows[0]["min"] < rows[0]["mean"] < rows[0]["max"]
    assert sorted(p.name for p in tmp_path.glob("*_celsius.tif")) == sorted(f"{f.stem}_celsius.tif" for f in frames)


def test_thermal_reads_a_flir_frame_with_its_planck_calibration(tmp_path, capsys):
    frame = FIXTURES / "thermal-flir" / "duo-pro-r.fff"
    assert main(["thermal", str(frame), "-o", str(tmp_path), "--json"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["camera"] == "FLIR Duo Pro R" and (row["width"], row["height"]) == (640, 512)
    assert 0 < row["min"] < row["mean"] < row["max"] < 25
    assert (tmp_path / "duo-pro-r_celsius.tif").is_file()


def test_thermal_refuses_a_photo_that_is_not_radiometric(capsys):
    photo = shared_data() / "opensfm" / "lund" / "images" / "01.jpg"
    assert main(["thermal", str(photo)]) == 2
    assert "01.jpg: JPEG without radiometric data" in capsys.readouterr().err


def test_transfer_moves_attributes_onto_the_target_points(tmp_path, capsys):
    coloured = tmp_path / "coloured.laz"
    assert main(["colorize", str(IGN_LAZ), str(IGN_RGB), "-o", str(coloured)]) == 0
    out = tmp_path / "recoloured.laz"
    assert main(["transfer", str(coloured), str(IGN_LAZ), "--attrs", "red,green,blue",
                 "--method", "gaussian", "-k", "8", "-o", str(out)]) == 0
    written, original = laspy.read(out), laspy.read(coloured)
    assert np.abs(written.red.astype(int) - original.red.astype(int)).mean() < 2000
    assert "confidence" in written.point_format.extra_dimension_names


def test_sfm_writes_the_colmap_model_the_cloud_and_a_report(tmp_path, capsys):
    frames = sorted((shared_data() / "thermal-m2ea-seq").glob("*_T.JPG"))[:6]
    images = tmp_path / "frames"
    images.mkdir()
    for frame in frames:
        (images / frame.name).write_bytes(frame.read_bytes())
    out = tmp_path / "sfm"
    assert main(["sfm", str(images), "-o", str(out)]) == 0
    assert {"cameras.bin", "images.bin", "points3D.bin", "georeference.json"} <= {p.name for p in (out / "sparse").iterdir()}
    assert (out / "models" / "0" / "cameras.txt").is_file()
    report = json.loads((out / "report.json").read_text())
    assert report["registered"] >= 5 and report["georeferenced"]
    cloud = laspy.read(out / "cloud.laz")
    assert "temperature" in cloud.point_format.extra_dimension_names
    assert "registered" in capsys.readouterr().out
    # the georeferenced model's points are the cloud's points (origin + relative coordinates)
    from scipy.spatial import cKDTree

    from gaussianfusion_core.splat.frames import read_colmap_model

    model = read_colmap_model(out / "sparse")
    points = np.array([point.xyz for point in model.reconstruction.points3D.values()]) + model.origin
    distances, _ = cKDTree(np.column_stack([cloud.x, cloud.y, cloud.z])).query(points)
    assert len(points) == len(cloud.points) and distances.max() < 0.01


def _on_a_terminal(command: list[str]) -> tuple[int, str, str]:
    """Run ``command`` with its stderr on a pseudo-terminal (as in an interactive shell) and its
    stdout piped; returns the exit code, what stdout got and what the terminal showed."""
    import os
    import pty
    import threading

    leader, follower = pty.openpty()
    shown = bytearray()

    def drain():
        while True:
            try:
                chunk = os.read(leader, 4096)
            except OSError:
                return
            if not chunk:
                return
            shown.extend(chunk)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    process = subprocess.run(command, stdout=subprocess.PIPE, stderr=follower, timeout=300)
    os.close(follower)
    reader.join(10)
    os.close(leader)
    return process.returncode, process.stdout.decode(), shown.decode(errors="replace")


@pytest.mark.slow   # about 22 s (stop 37, in the suite): the default suite keeps under its 10 minutes
def test_register_draws_a_progress_bar_on_a_terminal_and_none_when_piped_or_with_json(tmp_path):
    from gaussianfusion_core.io import read_cloud, write_las
    from tests.test_register import random_halves, random_motion

    rng = np.random.default_rng(3)
    tile = read_cloud(IGN_LAZ).subsample(20_000, seed=3)
    target, source = random_halves(tile, rng)
    write_las(target, tmp_path / "target.laz")
    write_las(source.transform(random_motion(source, rng)), tmp_path / "source.laz")
    command = [sys.executable, "-m", "gaussianfusion_assets.cli", "register", str(tmp_path / "source.laz"),
               str(tmp_path / "target.laz")]
    code, out, terminal = _on_a_terminal(command)
    assert code == 0 and "register coarse (FPFH + RANSAC)" in terminal and "register fine" in terminal
    code, out, terminal = _on_a_terminal([*command, "--json"])
    assert code == 0 and "register coarse" not in terminal
    assert json.loads(out)["verdict"] == "converged"
    piped = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert piped.returncode == 0 and "register coarse" not in piped.stderr


def test_a_piped_materialize_prints_progress_and_keeps_library_log_lines_out(tmp_path, flights_root):
    """A fresh process (MLflow creates its database and logs it at INFO) into fresh stores."""
    from gaussianfusion_assets.settings import store_environment

    command = [sys.executable, "-m", "gaussianfusion_assets.cli", "materialize", "--flights-root", str(flights_root),
               "--flight", "autzen", "--group", "integration"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300, env=store_environment(tmp_path))
    assert done.returncode == 0, done.stderr
    assert "autzen: 8 assets to run" in done.stdout and "autzen 8/8" in done.stdout
    assert "INFO" not in done.stderr and "mlflow" not in done.stderr.lower(), done.stderr
