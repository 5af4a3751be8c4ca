"""The flight assets through Dagster: caching, products, MLflow runs, sensor and schedule, bad input."""

import shutil
from datetime import datetime, timezone

import dagster as dg
import laspy
import numpy as np
import pandas as pd
import pytest
import rasterio

from gaussianfusion_assets.assets import ALL_ASSETS
from gaussianfusion_assets.automation import flight_job, new_flights_sensor, nightly_refresh
from gaussianfusion_assets.engine import materialize_flights, resources_for
from gaussianfusion_assets.resources import FlightsResource
from gaussianfusion_assets.settings import Settings
from gaussianfusion_core.io import read_cloud
from tests.conftest import FIXTURES

IGN = "ign-77055-627760"
ALL = ["sensor_clouds", "aligned_clouds", "change_distances", "fused_cloud", "integration_metrics"]


@pytest.fixture(scope="session")
def mlflow_store(tmp_path_factory):
    folder = tmp_path_factory.mktemp("mlflow")
    return f"sqlite:///{folder / 'mlflow.db'}", folder / "artifacts"


@pytest.fixture
def settings(tmp_path, flights_root, mlflow_store):
    uri, artifacts = mlflow_store
    return Settings(flights_root, tmp_path / "products", tmp_path / "dagster", uri, artifacts)


@pytest.fixture
def instance():
    with dg.DagsterInstance.ephemeral() as instance:
        yield instance


def statuses(instance, settings, flight=IGN):
    return {o.asset: o.status for o in materialize_flights(instance, settings, [flight])}


def outcomes(instance, settings, flight=IGN):
    return {o.asset: o for o in materialize_flights(instance, settings, [flight])}


def snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def edit_manifest(settings, flight, old, new):
    path = settings.flights_root / flight / "flight.toml"
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new))


def test_second_run_over_unchanged_inputs_recomputes_nothing(instance, settings):
    assert statuses(instance, settings) == dict.fromkeys(ALL, "materialized")
    before = snapshot(settings.products_root)
    assert statuses(instance, settings) == dict.fromkeys(ALL, "up to date")
    assert snapshot(settings.products_root) == before


def test_changing_a_stage_parameter_recomputes_that_stage_and_downstream_only(instance, settings):
    statuses(instance, settings)
    edit_manifest(settings, IGN, 'sampling = "bilinear"', 'sampling = "nearest"')
    assert statuses(instance, settings) == {
        "sensor_clouds": "up to date", "aligned_clouds": "up to date", "change_distances": "up to date",
        "fused_cloud": "materialized", "integration_metrics": "materialized"}
    edit_manifest(settings, IGN, "fscore_threshold = 0.05", "fscore_threshold = 0.1")
    assert statuses(instance, settings) == {**dict.fromkeys(ALL, "up to date"), "integration_metrics": "materialized"}
    table = pd.read_parquet(settings.products_root / IGN / "integration_metrics" / "integration_metrics.parquet")
    assert (table["threshold"] == 0.1).all()


def test_changing_an_input_files_bytes_recomputes_everything_downstream(instance, settings):
    statuses(instance, settings)
    raster = settings.flights_root / IGN / "test_data_irc.tif"
    with rasterio.open(raster, "r+") as dataset:  # a real edit of the pixels, not just of the name
        band = dataset.read(1)
        band[:10, :10] = 0
        dataset.write(band, 1)
    assert statuses(instance, settings) == dict.fromkeys(ALL, "materialized")


def test_products_are_laz14_and_parquet_with_metadata_and_mlflow_runs(instance, settings, mlflow_store):
    statuses(instance, settings)
    product = settings.products_root / IGN
    fused = laspy.read(product / "fused_cloud" / "fused_cloud.laz")
    assert str(fused.header.version) == "1.4" and fused.header.point_format.id == 8
    assert {"confidence", "source_modality"} <= set(fused.point_format.extra_dimension_names)
    assert fused.red.max() > 0 and fused.nir.max() > 0
    assert sorted(p.name for p in (product / "sensor_clouds").iterdir()) == ["lidar.laz"]
    table = pd.read_parquet(product / "integration_metrics" / "integration_metrics.parquet")
    assert list(table.columns[:6]) == ["cloud 1", "cloud 2", "RMSE", "Chamfer", "Hausdorff", "points"]
    fused_vs_lidar = table[(table["cloud 1"] == "fused") & (table["cloud 2"] == "lidar")].iloc[0]
    assert fused_vs_lidar["RMSE"] == 0 and fused_vs_lidar["points"] == 60653  # nothing moved or lost

    record = instance.get_latest_materialization_event(dg.AssetKey("fused_cloud"))
    metadata = record.asset_materialization.metadata
    assert metadata["points"].value == 60653 and "seconds" in metadata and "path" in metadata

    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=mlflow_store[0])
    experiment = client.get_experiment_by_name(f"gaussianfusion/{IGN}")
    runs = client.search_runs([experiment.experiment_id],
                              filter_string=f"tags.dagster_run_id = '{record.run_id}'")
    assert sorted(run.data.tags["asset"] for run in runs) == sorted(ALL)
    fused_run = next(run for run in runs if run.data.tags["asset"] == "fused_cloud")
    assert fused_run.data.tags["flight"] == IGN
    assert fused_run.data.metrics["points"] == 60653
    assert fused_run.data.params["fused_cloud.sampling"] == "bilinear"
    artifacts = {item.path for item in client.list_artifacts(fused_run.info.run_id)}
    assert {"fused_cloud_params.json", "fused_cloud_plan_view.png"} <= artifacts


def _break_missing_lidar(settings):
    (settings.flights_root / IGN / "test_data_77055_627760_LA93_IGN69.laz").unlink()
    return IGN, "test_data_77055_627760_LA93_IGN69.laz: file not found"


def _break_truncated_las(settings):
    path = settings.flights_root / "autzen" / "autzen_trim.las"
    path.write_bytes(path.read_bytes()[:2_000_000])
    return "autzen", "autzen_trim.las: "


def _break_laz_not_laz(settings):
    (settings.flights_root / IGN / "test_data_77055_627760_LA93_IGN69.laz").write_text("not a point cloud\n")
    return IGN, "test_data_77055_627760_LA93_IGN69.laz: not a readable LAS/LAZ file"


def _break_ply_without_xyz(settings):
    folder = settings.flights_root / IGN
    (folder / "points.ply").write_bytes(
        b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float u\nproperty float v\nend_header\n1 2\n3 4\n")
    edit_manifest(settings, IGN, 'cloud = "test_data_77055_627760_LA93_IGN69.laz"', 'cloud = "points.ply"')
    return IGN, "points.ply: PLY vertices have no x/y/z properties"


def _break_raster_not_overlapping(settings):
    world = settings.flights_root / "autzen" / "autzen.wld"
    values = world.read_text().split()
    values[4] = str(float(values[4]) + 100_000)
    world.write_text("\n".join(values) + "\n")
    return "autzen", "autzen.jpg: raster does not overlap the cloud"


def _break_unknown_modality(settings):
    edit_manifest(settings, IGN, "[inputs.rgb]", "[inputs.radar]")
    return IGN, "flight.toml: unknown modality in [inputs] 'radar'"


def _break_misspelt_key(settings):
    edit_manifest(settings, IGN, "[fused_cloud]", "[fused_clod]")
    return IGN, "flight.toml: unknown top-level key 'fused_clod' (did you mean 'fused_cloud'?)"


@pytest.mark.parametrize("break_flight", [
    _break_missing_lidar, _break_truncated_las, _break_laz_not_laz, _break_ply_without_xyz,
    _break_raster_not_overlapping, _break_unknown_modality, _break_misspelt_key,
], ids=lambda f: f.__name__.removeprefix("_break_"))
def test_bad_input_fails_with_one_clear_line_and_leaves_earlier_products_intact(instance, settings, break_flight):
    for flight in ("autzen", IGN):
        statuses(instance, settings, flight)
    before = snapshot(settings.products_root)
    flight, message = break_flight(settings)
    result = outcomes(instance, settings, flight)
    failed = [o for o in result.values() if o.status == "failed"]
    assert failed, result
    assert all(message in o.error and "\n" not in o.error for o in failed), failed[0].error
    assert snapshot(settings.products_root) == before  # nothing partial, nothing overwritten


def test_raster_in_another_crs_than_the_cloud_is_reprojected_for_sampling(instance, settings, tmp_path):
    from rasterio.warp import Resampling, calculate_default_transform, reproject

    folder = settings.flights_root / IGN
    with rasterio.open(folder / "test_data_rgb.tif") as source:
        transform, width, height = calculate_default_transform(
            source.crs, "EPSG:3857", source.width, source.height, *source.bounds)
        profile = source.profile | {"crs": "EPSG:3857", "transform": transform, "width": width, "height": height}
        with rasterio.open(folder / "rgb_3857.tif", "w", **profile) as target:
            for band in range(1, 4):
                reproject(rasterio.band(source, band), rasterio.band(target, band), resampling=Resampling.bilinear)
    edit_manifest(settings, IGN, 'path = "test_data_rgb.tif"', 'path = "rgb_3857.tif"')
    assert statuses(instance, settings)["fused_cloud"] == "materialized"
    fused = laspy.read(settings.products_root / IGN / "fused_cloud" / "fused_cloud.laz")
    assert np.mean(np.asarray(fused.confidence) > 0) > 0.95 and fused.red.std() > 1000


def test_sensor_registers_new_flight_folders_and_requests_their_runs(instance, settings):
    resources = {"flights": FlightsResource(flights_root=str(settings.flights_root))}
    def evaluate():
        with dg.build_sensor_context(instance=instance, resources=resources) as context:
            return new_flights_sensor(context)

    result = evaluate()
    assert sorted(request.partition_key for request in result) == ["autzen", "autzen-bmx", IGN, "thermal-m2ea"]
    assert sorted(instance.get_dynamic_partitions("flights")) == ["autzen", "autzen-bmx", IGN, "thermal-m2ea"]
    again = evaluate()
    assert isinstance(again, dg.SkipReason)
    shutil.copytree(settings.flights_root / "autzen", settings.flights_root / "autzen-copy")
    third = evaluate()
    assert [request.partition_key for request in third] == ["autzen-copy"]

    job = dg.Definitions(assets=ALL_ASSETS, jobs=[flight_job], resources=resources_for(settings)) \
        .resolve_job_def("flight_job")
    assert job.execute_in_process(instance=instance, partition_key="autzen-copy").success
    assert statuses(instance, settings, "autzen-copy") == dict.fromkeys(ALL, "up to date")


@pytest.fixture
def persistent_instance():
    with dg.instance_for_test() as instance:  # schedules need a persistent instance
        yield instance


def test_nightly_schedule_requests_only_the_stale_assets(persistent_instance, settings):
    instance = persistent_instance
    resources = {"flights": FlightsResource(flights_root=str(settings.flights_root))}
    materialize_flights(instance, settings)  # every flight under the root
    tonight = datetime(2026, 12, 15, 2, tzinfo=timezone.utc)

    def evaluate():
        with dg.build_schedule_context(instance=instance, resources=resources,
                                       scheduled_execution_time=tonight) as context:
            return nightly_refresh(context)

    quiet = evaluate()
    assert isinstance(quiet, dg.SkipReason)
    edit_manifest(settings, IGN, 'sampling = "bilinear"', 'sampling = "nearest"')
    requests = evaluate()
    assert [request.partition_key for request in requests] == [IGN]
    assert [key.to_user_string() for key in requests[0].asset_selection] == ["fused_cloud", "integration_metrics"]


def _two_cloud_flight(settings, rgb_source, motion=None, extra=""):
    """A flight whose RGB cloud is derived from real data: half of the IGN tile, coloured from the
    orthophoto and moved by a known rigid motion (no public scene has both a LiDAR and a
    photogrammetric cloud of the same place)."""
    from gaussianfusion_core.integrate import colorize
    from gaussianfusion_core.io import read_cloud, read_raster, write_las
    from tests.test_register import random_halves

    folder = settings.flights_root / "ign-two-clouds"
    folder.mkdir()
    tile_path = settings.flights_root / IGN / "test_data_77055_627760_LA93_IGN69.laz"
    lidar, half = random_halves(read_cloud(tile_path), np.random.default_rng(4))
    coloured, _ = colorize(half, read_raster(settings.flights_root / IGN / "test_data_rgb.tif"),
                           ["red", "green", "blue"])
    rgb = coloured if rgb_source is None else read_cloud(rgb_source)
    write_las(lidar, folder / "lidar.laz")
    write_las(rgb if motion is None else rgb.transform(motion), folder / "rgb_cloud.laz")
    (folder / "flight.toml").write_text(
        '[inputs.lidar]\ncloud = "lidar.laz"\n[inputs.rgb]\ncloud = "rgb_cloud.laz"\n' + extra)
    return "ign-two-clouds", half


def test_aligned_clouds_register_the_rgb_cloud_and_metrics_show_before_and_after(instance, settings):
    from tests.test_register import random_motion

    motion = random_motion(read_cloud(settings.flights_root / IGN / "test_data_77055_627760_LA93_IGN69.laz"),
                           np.random.default_rng(12))
    flight, truth = _two_cloud_flight(settings, None, motion)
    assert statuses(instance, settings, flight) == dict.fromkeys(ALL, "materialized")
    product = settings.products_root / flight
    aligned = laspy.read(product / "aligned_clouds" / "rgb.laz")
    assert "residual" in aligned.point_format.extra_dimension_names
    error = np.linalg.norm(np.column_stack([aligned.x, aligned.y, aligned.z]) - truth.absolute_xyz, axis=1)
    assert error.max() < 0.05  # products are quantised to the file's 1 cm scale
    record = instance.get_latest_materialization_event(dg.AssetKey("aligned_clouds"))
    assert record.asset_materialization.metadata["rgb_verdict"].value.startswith("converged")
    table = pd.read_parquet(product / "integration_metrics" / "integration_metrics.parquet").set_index(["cloud 1", "cloud 2"])
    before = table.loc[("rgb before registration", "lidar"), "RMSE"]
    after = table.loc[("rgb", "lidar"), "RMSE"]
    assert before > 10 * after
    fused = laspy.read(product / "fused_cloud" / "fused_cloud.laz")
    assert fused.red.max() > 0 and np.mean(np.asarray(fused.confidence) > 0) > 0.95


def test_failed_registration_fails_the_asset_and_leaves_no_aligned_product(instance, settings):
    other_tile = settings.flights_root.parent / "elsewhere.laz"
    shutil.copy(FIXTURES / "ign-lidarhd" / "test_data_77050_627755_LA93_IGN69.laz", other_tile)  # the diagonal tile
    flight, _ = _two_cloud_flight(settings, other_tile)
    result = outcomes(instance, settings, flight)
    assert result["aligned_clouds"].status == "failed"
    assert "registering rgb onto lidar failed" in result["aligned_clouds"].error
    assert not (settings.products_root / flight / "aligned_clouds").exists()


def test_pinned_registration_is_used_and_reported(instance, settings):
    motion = np.eye(4)
    motion[:3, 3] = [3.0, -2.0, 0.5]
    inverse = np.linalg.inv(motion)
    rows = ", ".join("[" + ", ".join(repr(float(v)) for v in row) + "]" for row in inverse)
    flight, truth = _two_cloud_flight(settings, None, motion, f"[aligned_clouds.pinned]\nrgb = [{rows}]\n")
    statuses(instance, settings, flight)
    aligned = laspy.read(settings.products_root / flight / "aligned_clouds" / "rgb.laz")
    error = np.linalg.norm(np.column_stack([aligned.x, aligned.y, aligned.z]) - truth.absolute_xyz, axis=1)
    assert error.max() < 0.01
    record = instance.get_latest_materialization_event(dg.AssetKey("aligned_clouds"))
    assert record.asset_materialization.metadata["rgb_transform"].value == inverse.tolist()


def test_change_distances_of_the_bmx_epochs_are_a_product(instance, settings):
    assert statuses(instance, settings, "autzen-bmx")["change_distances"] == "materialized"
    change = laspy.read(settings.products_root / "autzen-bmx" / "change_distances" / "change_distances.laz")
    names = set(change.point_format.extra_dimension_names)
    assert {"distance", "uncertainty", "significant", "std_dev1", "std_dev2", "count1", "count2"} <= names
    assert np.asarray(change.significant).sum() > len(change.points) / 2


def test_thermal_flight_reconstructs_a_georeferenced_cloud_with_temperature(instance, settings):
    assert statuses(instance, settings, "thermal-m2ea") == dict.fromkeys(ALL, "materialized")
    fused = laspy.read(settings.products_root / "thermal-m2ea" / "fused_cloud" / "fused_cloud.laz")
    assert {"temperature", "tau", "confidence"} <= set(fused.point_format.extra_dimension_names)
    assert "UTM zone 49N" in fused.header.parse_crs().name
    assert 5 < np.asarray(fused.temperature).min() < np.asarray(fused.temperature).max() < 45
