"""The flight assets through Dagster: caching, products, MLflow runs, sensor and schedule, bad input."""

import os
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
from gaussianfusion_assets.assets.common import flight_assets_not_made
from gaussianfusion_assets.engine import FLIGHT_ASSET_KEYS, materialize_flights, resources_for
from gaussianfusion_assets.resources import FlightsResource
from gaussianfusion_assets.settings import Settings
from gaussianfusion_core.encoders import LEARNED
from gaussianfusion_core.io import read_cloud
from tests.conftest import FIXTURES

IGN = "ign-77055-627760"
FUSED = ["fused_cloud", "fused_rgb_thermal", "fused_rgb_lidar", "fused_thermal_lidar", "fused_rgb_thermal_lidar"]
ALL = ["sensor_clouds", "aligned_clouds", "change_distances", *FUSED, "integration_metrics"]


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


#: The integration tests run the integration and change assets; clustering has tests of its own.
GROUPS = ("integration", "change")


def statuses(instance, settings, flight=IGN, groups=GROUPS):
    return {o.asset: o.status for o in materialize_flights(instance, settings, [flight], groups)}


def outcomes(instance, settings, flight=IGN):
    return {o.asset: o for o in materialize_flights(instance, settings, [flight], GROUPS)}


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


def test_an_unchanged_flight_skips_the_stale_check_until_the_instance_changes(instance, settings, monkeypatch):
    """After a run that left every asset of two flights up to date, the next finds nothing to run
    for either without asking Dagster's stale-status resolver (the second flight's run does not
    undo the first's mark); wiping an asset's materialization (the UI's Wipe) makes it ask again,
    and that asset runs."""
    import gaussianfusion_assets.engine as engine

    flights = [IGN, "autzen-bmx"]
    first = materialize_flights(instance, settings, flights, GROUPS)
    assert {outcome.status for outcome in first} == {"materialized"}
    resolve = engine.assets_to_run

    def refuse(*args, **kwargs):
        raise AssertionError("the stale-status check ran")

    monkeypatch.setattr(engine, "assets_to_run", refuse)
    assert {outcome.status for outcome in materialize_flights(instance, settings, flights, GROUPS)} == {"up to date"}
    instance.wipe_assets([dg.AssetKey("integration_metrics")])
    with pytest.raises(AssertionError, match="the stale-status check ran"):
        statuses(instance, settings)
    monkeypatch.setattr(engine, "assets_to_run", resolve)
    assert statuses(instance, settings) == {**dict.fromkeys(ALL, "up to date"), "integration_metrics": "materialized"}


@pytest.mark.slow   # 36–57 s: the default suite keeps under its 10 minutes
def test_flights_in_worker_processes_overlap_and_make_the_same_products_as_one_after_the_other(settings, tmp_path):
    """Two flights with ``jobs=2``, each in its own worker process: both runs succeed, their time
    spans overlap, every step is heard by the progress callback, the products are byte-identical
    to one-after-the-other in this process, and the second run finds both up to date."""
    from gaussianfusion_assets.io_manager import product_hashes

    flights = [IGN, "autzen-bmx"]
    heard = []
    with dg.instance_for_test() as parallel:
        outcomes = materialize_flights(parallel, settings, flights, GROUPS, progress=heard.append, jobs=2)
        assert [(o.flight_id, o.status) for o in outcomes] == [(f, "materialized") for f in flights for _ in ALL]
        runs = parallel.get_run_records()
        assert len(runs) == 2 and {r.dagster_run.status for r in runs} == {dg.DagsterRunStatus.SUCCESS}
        (a_start, a_end), (b_start, b_end) = [(r.start_time, r.end_time) for r in runs]
        assert a_start < b_end and b_start < a_end, "the two flights' runs did not overlap"
        assert {(e.flight_id, e.asset) for e in heard if e.kind == "materialized"} == {
            (f, a) for f in flights for a in ALL}
        again = materialize_flights(parallel, settings, flights, GROUPS, jobs=2)
        assert {o.status for o in again} == {"up to date"} and len(parallel.get_run_records()) == 2
    sequential = Settings(settings.flights_root, tmp_path / "sequential", tmp_path / "dagster-seq",
                          settings.mlflow_tracking_uri, settings.mlflow_artifacts)
    with dg.DagsterInstance.ephemeral() as one_process:
        materialize_flights(one_process, sequential, flights, GROUPS)
    assert product_hashes(settings.products_root) == product_hashes(sequential.products_root)


def test_flights_never_run_go_to_the_workers_by_the_assets_they_make_then_by_their_input_bytes(instance, settings):
    """A first run's order: the flight making the most assets (ign enables a learned encoder:
    its six assets) first, the others by the bytes under their folders, counted here with ``du``'s
    definition (every regular file's size)."""
    from gaussianfusion_assets.engine import run_order

    flights = sorted(path.name for path in settings.flights_root.iterdir() if (path / "flight.toml").is_file())
    made = {flight: len(FLIGHT_ASSET_KEYS) - len(flight_assets_not_made(settings.flights_root, flight)) for flight in flights}
    sizes = {flight: sum(os.path.getsize(os.path.join(folder, name))
                         for folder, _, names in os.walk(settings.flights_root / flight) for name in names)
             for flight in flights}
    assert max(made.values()) > min(made.values())  # otherwise this test would only test the byte order
    expected = sorted(flights, key=lambda flight: (-made[flight], -sizes[flight]))
    assert run_order(instance, settings, flights) == expected
    assert expected[0] == IGN


@pytest.mark.slow   # 45–64 s
def test_a_killed_worker_fails_its_flight_with_one_line_and_the_next_run_completes_it(settings, tmp_path):
    import multiprocessing
    import os
    import signal

    flights = [IGN, "autzen-bmx"]

    def kill_the_workers(event):
        if event.kind == "started" and event.asset == "aligned_clouds":
            for worker in multiprocessing.active_children():   # the pool's, not the progress queue's manager
                if not worker.name.startswith("SyncManager"):
                    os.kill(worker.pid, signal.SIGKILL)

    with dg.instance_for_test() as instance:
        outcomes = materialize_flights(instance, settings, flights, GROUPS, progress=kill_the_workers, jobs=2)
        failed = [o for o in outcomes if o.status == "failed"]
        assert failed and all("worker process running flight" in o.error and "\n" not in o.error for o in failed)
        after = materialize_flights(instance, settings, flights, GROUPS, jobs=2)
        assert {o.status for o in after} <= {"materialized", "up to date"}
        assert {r.dagster_run.status for r in instance.get_run_records()} == {
            dg.DagsterRunStatus.SUCCESS, dg.DagsterRunStatus.FAILURE}  # the killed runs marked failed


def test_changing_a_stage_parameter_recomputes_that_stage_and_downstream_only(instance, settings):
    statuses(instance, settings)
    edit_manifest(settings, IGN, 'sampling = "bilinear"', 'sampling = "nearest"')
    assert statuses(instance, settings) == {
        "sensor_clouds": "up to date", "aligned_clouds": "up to date", "change_distances": "up to date",
        **dict.fromkeys(FUSED, "materialized"), "integration_metrics": "materialized"}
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
    lidar_vs_rgb_l = table[(table["cloud 1"] == "lidar") & (table["cloud 2"] == "RGB-L")].iloc[0]
    assert lidar_vs_rgb_l["RMSE"] == 0 and lidar_vs_rgb_l["points"] == 60653  # nothing moved or lost
    assert lidar_vs_rgb_l["batch"] == "pairwise"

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
    assert sorted(request.partition_key for request in result) == ["autzen", "autzen-bmx", IGN, "lund", "thermal-m2ea"]
    assert sorted(instance.get_dynamic_partitions("flights")) == ["autzen", "autzen-bmx", IGN, "lund", "thermal-m2ea"]
    again = evaluate()
    assert isinstance(again, dg.SkipReason)
    shutil.copytree(settings.flights_root / "autzen", settings.flights_root / "autzen-copy")
    third = evaluate()
    assert [request.partition_key for request in third] == ["autzen-copy"]

    job = dg.Definitions(assets=ALL_ASSETS, jobs=[flight_job], resources=resources_for(settings)) \
        .resolve_job_def("flight_job")
    integration = [dg.AssetKey(name) for name in ALL]
    assert job.execute_in_process(instance=instance, partition_key="autzen-copy", asset_selection=integration).success
    assert statuses(instance, settings, "autzen-copy") == dict.fromkeys(ALL, "up to date")


@pytest.fixture
def persistent_instance():
    with dg.instance_for_test() as instance:  # schedules need a persistent instance
        yield instance


@pytest.mark.slow  # about 50 s: the default suite stays under 10 minutes
def test_nightly_schedule_requests_only_the_stale_assets(persistent_instance, settings):
    """Every asset of the small BMX flight (clustering included), then two parameter edits."""
    instance = persistent_instance
    for folder in settings.flights_root.iterdir():
        if folder.name != "autzen-bmx":
            shutil.rmtree(folder)
    resources = {"flights": FlightsResource(flights_root=str(settings.flights_root))}
    edit_manifest(settings, "autzen-bmx", "fscore_threshold = 0.5", "fscore_threshold = 0.5\n[clusters]\n"
                  "sample_size = 4000\nseeds = [42]")  # quick clusters
    edit_manifest(settings, "autzen-bmx", "sample_size = 500 ", "sample_size = 300 ")
    materialize_flights(instance, settings)  # every flight under the root, every asset
    tonight = datetime(2026, 12, 15, 2, tzinfo=timezone.utc)

    def evaluate():
        with dg.build_schedule_context(instance=instance, resources=resources,
                                       scheduled_execution_time=tonight) as context:
            return nightly_refresh(context)

    def requested():
        requests = evaluate()
        assert [request.partition_key for request in requests] == ["autzen-bmx"]
        return [key.to_user_string() for key in requests[0].asset_selection]

    assert isinstance(evaluate(), dg.SkipReason)
    edit_manifest(settings, "autzen-bmx", "fscore_threshold = 0.5", "fscore_threshold = 0.6")
    assert requested() == ["integration_metrics", "report"]  # the report shows every product
    edit_manifest(settings, "autzen-bmx", "fscore_threshold = 0.6", "fscore_threshold = 0.5")
    edit_manifest(settings, "autzen-bmx", "seeds = [42]", "seeds = [42]\nregularise_k = 9")
    clustering = requested()  # a clustering parameter: the clusters and what is downstream of them
    assert clustering[0].startswith("clusters_") and "clustering_metrics" in clustering
    # renders show the clusters of clusters_geometric_kmeans; splats do not depend on clustering
    assert {name.split("_")[0] for name in clustering} == {"clusters", "clustering", "projections", "renders",
                                                           "report"}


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


def test_failed_registration_fails_that_asset_alone_and_its_downstream_is_reported_not_run(instance, settings):
    other_tile = settings.flights_root.parent / "elsewhere.laz"
    shutil.copy(FIXTURES / "ign-lidarhd" / "test_data_77050_627755_LA93_IGN69.laz", other_tile)  # the diagonal tile
    flight, _ = _two_cloud_flight(settings, other_tile)
    result = outcomes(instance, settings, flight)
    assert result["aligned_clouds"].status == "failed"
    assert result["aligned_clouds"].error.startswith("registering rgb onto lidar failed")
    assert not (settings.products_root / flight / "aligned_clouds").exists()
    # the asset that materialized in the same run says so, and each downstream one names the failure
    assert result["sensor_clouds"].status == "materialized"
    assert (settings.products_root / flight / "sensor_clouds").is_dir()
    downstream = set(ALL) - {"sensor_clouds", "aligned_clouds"}
    assert {result[name].status for name in downstream} == {"not run"}
    assert {result[name].error for name in downstream} == {"upstream aligned_clouds failed"}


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
    assert (np.asarray(change.significant) == 1).sum() > len(change.points) / 2


def test_thermal_flight_reconstructs_a_georeferenced_cloud_with_temperature(instance, settings):
    assert statuses(instance, settings, "thermal-m2ea") == dict.fromkeys(ALL, "materialized")
    fused = laspy.read(settings.products_root / "thermal-m2ea" / "fused_cloud" / "fused_cloud.laz")
    assert {"temperature", "tau", "confidence"} <= set(fused.point_format.extra_dimension_names)
    assert "UTM zone 49N" in fused.header.parse_crs().name
    assert -5 < np.asarray(fused.temperature).min() < np.asarray(fused.temperature).max() < 50
    assert "red" not in read_cloud(settings.products_root / "thermal-m2ea" / "fused_cloud" / "fused_cloud.laz").attrs


def _sensor_product(settings, flight="thermal-m2ea"):
    folder = settings.products_root / flight / "sensor_clouds"
    return read_cloud(folder / "thermal.laz"), pd.read_parquet(folder / "thermal_frames.parquet")


@pytest.mark.slow  # about 50 s: the default suite stays under 10 minutes
def test_thermal_flight_decodes_as_dji_sdk_and_an_emissivity_change_recomputes_only_what_follows(instance, settings):
    """The flight's frames through sensor_clouds: the °C of the six frames DJI's SDK measured
    (``sdk-reference``) match, the radiometry is recorded in the products and metadata; changing
    ``[sensor_clouds.thermal] emissivity`` from 1.0 to 0.95 recomputes that flight's thermal
    products and what is downstream of them (all of its assets), not the other flight's, keeps the
    geometry, and moves every point's °C the way DJI's SDK moves a pixel's."""
    import json

    from dji_thermal_cli import tsdk

    edit_manifest(settings, "thermal-m2ea", "[integration_metrics]",
                  "[sensor_clouds.thermal]\nemissivity = 1.0\n\n[integration_metrics]")
    flights = ["thermal-m2ea", "autzen-bmx"]
    first = {(o.flight_id, o.asset): o.status for o in materialize_flights(instance, settings, flights, GROUPS)}
    assert set(first.values()) == {"materialized"}
    cloud, frames = _sensor_product(settings)
    assert len(frames) == 17 and frames["registered"].all() and (frames["backend"] == "dji_thermal_cli").all()
    assert (frames["measurement_emissivity"] == 1.0).all() and (frames["embedded_emissivity"] == 0.95).all()
    assert frames["camera"].eq("DJI MAVIC2-ENTERPRISE-ADVANCED").all()
    residuals = frames[["gps_residual_east_m", "gps_residual_north_m", "gps_residual_up_m"]].to_numpy()
    record = instance.fetch_materializations(
        dg.AssetRecordsFilter(dg.AssetKey("sensor_clouds"), asset_partitions=["thermal-m2ea"]), limit=1
    ).records[0].asset_materialization
    assert np.sqrt(np.mean(np.sum(residuals ** 2, axis=1))) == pytest.approx(record.metadata["thermal_gps_residual_m"].value)
    assert "absolute GNSS altitude" in record.metadata["thermal_reconstruction"].value
    radiometry = next(json.loads(v["data"]) for v in cloud.meta["las"]["vlrs"] if v["user_id"] == "GaussianFusion")
    assert radiometry["measurement"]["emissivity"] == 1.0 and radiometry["approximate"] is False

    edit_manifest(settings, "thermal-m2ea", "emissivity = 1.0", "emissivity = 0.95")
    second = {(o.flight_id, o.asset): o.status for o in materialize_flights(instance, settings, flights, GROUPS)}
    assert {a: s for (f, a), s in second.items() if f == "thermal-m2ea"} == dict.fromkeys(ALL, "materialized")
    assert {a: s for (f, a), s in second.items() if f == "autzen-bmx"} == dict.fromkeys(ALL, "up to date")
    again, frames = _sensor_product(settings)
    assert (frames["measurement_emissivity"] == 0.95).all()
    np.testing.assert_array_equal(again.xyz, cloud.xyz)  # features come from raw counts: same geometry
    # DJI's SDK called directly on the flight's frames gives the pixel map ε = 1.0 → ε = 0.95 (the 17
    # frames share their embedded parameters); a point's °C (the median over its views) follows it.
    by_emissivity = {1.0: [], 0.95: []}
    for path in sorted((settings.flights_root / "thermal-m2ea" / "frames").glob("*.JPG")):
        sdk = tsdk.open(path.read_bytes())
        for emissivity, values in by_emissivity.items():
            params = sdk.get_measurement_params()
            params.emissivity = emissivity
            sdk.set_measurement_params(params)
            values.append(sdk.measure_temperature_c().ravel())
    by_emissivity = {emissivity: np.concatenate(values) for emissivity, values in by_emissivity.items()}
    order = np.argsort(by_emissivity[1.0])
    expected = np.interp(cloud.attrs["temperature"], by_emissivity[1.0][order], by_emissivity[0.95][order])
    seen = np.isfinite(cloud.attrs["temperature"])
    assert np.abs(again.attrs["temperature"][seen] - expected[seen]).max() < 0.05
    assert np.abs(again.attrs["temperature"][seen] - cloud.attrs["temperature"][seen]).mean() > 0.1  # it did move


def _three_modality_flight(settings, extra=""):
    """LiDAR and RGB orthophoto: the real IGN tile. Thermal: a cloud derived from real data (half of
    the tile's points, moved by a known rigid motion, carrying real °C of an M2EA frame draped over
    the tile; see ``derived_thermal_cloud``) — no public scene has all three sensors. The manifest
    pins the inverse motion (registration itself is tested on its own above)."""
    from tests.conftest import derived_thermal_cloud

    folder = settings.flights_root / "ign-three-modalities"
    folder.mkdir()
    ign = settings.flights_root / IGN
    for name in ("test_data_77055_627760_LA93_IGN69.laz", "test_data_rgb.tif"):
        shutil.copy(ign / name, folder / name)
    motion = np.eye(4)
    motion[:3, 3] = [4.0, -3.0, 1.5]
    derived_thermal_cloud(folder / "thermal_cloud.laz", motion)
    rows = ", ".join("[" + ", ".join(repr(float(v)) for v in row) + "]" for row in np.linalg.inv(motion))
    (folder / "flight.toml").write_text(
        '[inputs.lidar]\ncloud = "test_data_77055_627760_LA93_IGN69.laz"\n'
        '[inputs.rgb]\nraster = "test_data_rgb.tif"\n'
        '[inputs.thermal]\ncloud = "thermal_cloud.laz"\n' + extra
        + f"[aligned_clouds.pinned]\nthermal = [{rows}]\n")
    return "ign-three-modalities"


def _product(settings, flight, asset):
    return read_cloud(settings.products_root / flight / asset / f"{asset}.laz")


def test_every_modality_combination_is_a_product_with_its_own_attributes(instance, settings):
    flight = _three_modality_flight(settings)
    assert statuses(instance, settings, flight) == dict.fromkeys(ALL, "materialized")
    rgb_t, rgb_l = _product(settings, flight, "fused_rgb_thermal"), _product(settings, flight, "fused_rgb_lidar")
    t_l, rgb_t_l = _product(settings, flight, "fused_thermal_lidar"), _product(settings, flight, "fused_rgb_thermal_lidar")
    lidar_points = len(read_cloud(settings.flights_root / flight / "test_data_77055_627760_LA93_IGN69.laz"))
    assert len(rgb_t) == lidar_points // 2  # the thermal cloud's geometry: no LiDAR in RGB-T
    assert len(rgb_l) == len(t_l) == len(rgb_t_l) == lidar_points
    assert "temperature" not in rgb_l.attrs and rgb_l.attrs["red"].std() > 0.05
    assert {"temperature", "tau"} <= set(t_l.attrs) and np.all(t_l.attrs["red"] == 0)  # the tile's own empty colour
    for cloud in (rgb_t, rgb_t_l):
        assert {"red", "green", "blue", "temperature", "tau", "normal_x", "normal_y", "normal_z",
                "confidence", "source_modality"} <= set(cloud.attrs)
        assert cloud.attrs["red"].std() > 0.05 and np.nanstd(cloud.attrs["temperature"]) > 1
    assert np.mean(rgb_t_l.attrs["source_modality"] == 0b111) > 0.95
    assert set(np.unique(rgb_l.attrs["source_modality"])) == {0b011}
    # the same temperatures wherever the thermal cloud is: RGB-T-L and T-L agree point for point
    np.testing.assert_array_equal(rgb_t_l.attrs["temperature"], t_l.attrs["temperature"])
    assert np.nanmin(rgb_t_l.attrs["tau"]) >= 0 and np.nanmax(rgb_t_l.attrs["tau"]) <= 1


def test_integration_metrics_has_the_methods_pairwise_and_compound_batches(instance, settings):
    flight = _three_modality_flight(settings)
    statuses(instance, settings, flight)
    table = pd.read_parquet(settings.products_root / flight / "integration_metrics" / "integration_metrics.parquet")
    assert list(table.columns[:6]) == ["cloud 1", "cloud 2", "RMSE", "Chamfer", "Hausdorff", "points"]
    rows = {batch: set(zip(group["cloud 1"], group["cloud 2"])) for batch, group in table.groupby("batch")}
    integrations = {"RGB-T", "RGB-L", "T-L", "RGB-T-L"}
    assert rows["pairwise"] == {("lidar", "thermal")} | {(m, i) for m in ("lidar", "thermal") for i in integrations}
    assert rows["compound"] == {("RGB-T-L", pair) for pair in ("RGB-T", "RGB-L", "T-L")}
    assert rows["registration"] == {("thermal before registration", "lidar"), ("thermal", "lidar")}
    indexed = table.set_index(["cloud 1", "cloud 2"])
    assert indexed.loc[("RGB-T-L", "RGB-L"), "Chamfer"] == 0  # same LiDAR geometry
    assert indexed.loc[("thermal", "RGB-T"), "Hausdorff"] == 0  # RGB-T keeps the thermal geometry
    # the thermal half sits on the LiDAR points once aligned (1 cm quantisation of the product)
    assert indexed.loc[("thermal", "lidar"), "RMSE"] < 0.01 < indexed.loc[("thermal before registration", "lidar"), "RMSE"]


def test_combination_the_flight_cannot_make_is_an_empty_product_that_says_why(instance, settings):
    statuses(instance, settings)
    assert len(_product(settings, IGN, "fused_thermal_lidar")) == 0
    record = instance.get_latest_materialization_event(dg.AssetKey("fused_thermal_lidar"))
    assert record.asset_materialization.metadata["note"].value == "T-L not made: the flight has no thermal input"
    assert len(_product(settings, IGN, "fused_rgb_lidar")) == 60653


@pytest.mark.slow  # about 20 s: the default suite stays under 10 minutes
def test_tau_parameter_switches_between_robust_percentiles_and_min_max(instance, settings):
    flight = _three_modality_flight(settings, '[sensor_clouds]\ntau = "minmax"\n')
    statuses(instance, settings, flight)
    thermal = read_cloud(settings.products_root / flight / "sensor_clouds" / "thermal.laz")
    temperature, tau = thermal.attrs["temperature"], thermal.attrs["tau"]
    assert tau[np.argmin(temperature)] == 0 and tau[np.argmax(temperature)] == 1
    edit_manifest(settings, flight, 'tau = "minmax"', 'tau = "percentile"\ntau_percentiles = [5, 95]')
    assert statuses(instance, settings, flight)["sensor_clouds"] == "materialized"
    tau = read_cloud(settings.products_root / flight / "sensor_clouds" / "thermal.laz").attrs["tau"]
    assert np.mean(tau == 0) == pytest.approx(0.05, abs=0.01) and np.mean(tau == 1) == pytest.approx(0.05, abs=0.01)


@pytest.mark.slow  # ≈ 90 s: marked so the default suite stays under 10 minutes; CI runs it with test-slow
def test_clustering_assets_label_every_fused_point_and_fill_the_metrics_table(instance, settings, mlflow_store):
    """Also the encoder products: safetensors + card, the MLflow loss curve, and that changing one
    encoder's table retrains that encoder and recomputes only what is downstream of it."""
    import json

    from safetensors.torch import load_file

    edit_manifest(settings, IGN, "sample_size = 500 ", "sample_size = 400 ")
    edit_manifest(settings, IGN, 'enabled = ["hybrid_geometric"]', 'enabled = ["pointnet"]')
    edit_manifest(settings, IGN, "steps = 60", "steps = 6\nwidth = 8")  # 32 dims: quick to cluster
    groups = ("integration", "encoders", "clustering")
    result = statuses(instance, settings, IGN, groups=groups)
    assert set(result.values()) == {"materialized", "not made"}
    assert {asset for asset, status in result.items() if status == "not made"} == {
        asset for encoder in set(LEARNED) - {"pointnet"} for asset in (
            f"encoder_{encoder}", f"embeddings_{encoder}", f"projections_{encoder}",
            *(f"clusters_{encoder}_{method}" for method in ("kmeans", "dbscan", "hdbscan")))}
    product = settings.products_root / IGN
    fused = read_cloud(product / "fused_cloud" / "fused_cloud.laz")
    labelled = laspy.read(product / "clusters_geometric_kmeans" / "labelled.laz")
    assert "cluster" in labelled.point_format.extra_dimension_names and len(labelled.points) == len(fused)
    assert np.asarray(labelled.cluster).min() >= 0  # k-means leaves no noise
    table = pd.read_parquet(product / "clustering_metrics" / "clustering_metrics.parquet")
    assert len(table) == 9 and set(zip(table.encoder, table.clusterer)) == {
        (e, c) for e in ("raw", "geometric", "pointnet") for c in ("kmeans", "dbscan", "hdbscan")}
    for column in ("points", "clusters", "noise %", "silhouette", "davies_bouldin", "calinski_harabasz", "ari",
                   "nmi", "miou", "ari_seed_42_123"):
        assert column in table.columns, column
    costs = pd.read_parquet(product / "clustering_metrics" / "timing.parquet")  # what the run took, apart
    assert list(zip(costs.encoder, costs.clusterer)) == list(zip(table.encoder, table.clusterer))
    for column in ("seconds", "peak RAM MB", "points/s", "tokenisation s", "training s", "embedding s",
                   "clustering s", "total s"):
        assert column in costs.columns and column not in table.columns, column
    assert (table.points == len(fused)).all()
    pointnet = table[table.encoder == "pointnet"]
    assert pointnet["ari_seed_42_123"].notna().all()  # different seeds: the seed-ARI columns filled in
    assert (costs[costs.encoder == "pointnet"]["training s"] > 0).all()
    assert (costs[costs.encoder == "geometric"]["training s"] == 0).all()
    # an encoder the flight does not enable: no products, all the way down
    assert not any((product / name).exists() for name in ("encoder_dgcnn", "embeddings_dgcnn", "clusters_dgcnn_kmeans",
                                                           "projections_dgcnn"))
    assert (product / "projections_geometric" / "projections.png").stat().st_size > 10_000
    views = pd.read_parquet(product / "projections_geometric" / "views.parquet")
    assert len(views) == 400 and {"umap_2d_0", "umap_3d_2", "tsne_2d_1"} <= set(views.columns)

    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=mlflow_store[0])
    experiment = client.get_experiment_by_name(f"gaussianfusion/{IGN}")
    runs = client.search_runs([experiment.experiment_id], filter_string="tags.asset = 'clusters_geometric_hdbscan'")
    assert runs[0].data.params["encoder"] == "geometric" and runs[0].data.params["clusterer"] == "hdbscan"
    assert {"ari", "miou", "silhouette", "ari_seed_42_123"} <= set(runs[0].data.metrics)
    artifacts = {item.path for item in client.list_artifacts(runs[0].info.run_id)}
    assert {"clusters_geometric_hdbscan.laz", "clusters_geometric_hdbscan_plan_view.png"} <= artifacts

    card = json.loads((product / "encoder_pointnet" / "model.json").read_text())
    assert card["enabled"] and card["steps"] == 6 and len(card["loss"]) == 6 and card["params"]["steps"] == 6
    assert card["architecture"] == "PointNetAutoencoder" and card["device"] == "cpu" and card["seed"] == 0
    state = load_file(product / "encoder_pointnet" / "weights.safetensors")
    assert sum(value.numel() for value in state.values()) == card["parameters"]
    run = client.search_runs([experiment.experiment_id], filter_string="tags.asset = 'encoder_pointnet'")[0]
    history = client.get_metric_history(run.info.run_id, "loss")
    assert [m.step for m in history] == list(range(6)) and [m.value for m in history] == pytest.approx(card["loss"])
    assert run.data.params["encoders.pointnet.steps"] == "6"
    assert {"weights.safetensors", "model.json"} <= {item.path for item in client.list_artifacts(run.info.run_id)}

    edit_manifest(settings, IGN, "[encoders.pointnet]\nsteps = 6", "[encoders.pointnet]\nsteps = 7")
    rerun = {asset for asset, status in statuses(instance, settings, IGN, groups).items() if status == "materialized"}
    assert rerun == {"encoder_pointnet", "embeddings_pointnet", "projections_pointnet", "clustering_metrics",
                     *{f"clusters_pointnet_{method}" for method in ("kmeans", "dbscan", "hdbscan")}}

    # no longer enabled: its products are withdrawn and the metrics table loses its rows, once
    edit_manifest(settings, IGN, 'enabled = ["pointnet"]', "enabled = []")
    after = statuses(instance, settings, IGN, groups)
    assert {asset for asset, status in after.items() if status == "materialized"} == {"clustering_metrics"}
    assert after["encoder_pointnet"] == after["clusters_pointnet_hdbscan"] == "not made"
    assert not any(path.name.endswith("pointnet") or "pointnet_" in path.name for path in product.iterdir())
    table = pd.read_parquet(product / "clustering_metrics" / "clustering_metrics.parquet")
    assert set(table.encoder) == {"raw", "geometric"} and len(table) == 6
    assert "materialized" not in statuses(instance, settings, IGN, groups).values()



@pytest.mark.slow
def test_splats_and_renders_are_products_scored_against_the_orthophoto(instance, settings, mlflow_store):
    """The splats group on the IGN flight: 3DGS PLY + SPZ of every fused point, renders in every
    colouring the flight has (rgb, and the clusters of clusters_geometric_kmeans), the nadir
    render's PSNR against the orthophoto above a flat colour's, and a [renders] change re-rendering
    only the renders."""
    from matplotlib import image as mpimg
    from mlflow.tracking import MlflowClient

    from gaussianfusion_core.splat.files import read_splats

    edit_manifest(settings, IGN, 'enabled = ["hybrid_geometric"]', "enabled = []")
    edit_manifest(settings, IGN, "sample_size = 6000 ", "sample_size = 5000 ")
    edit_manifest(settings, IGN, "sample_size = 500 ", "sample_size = 300 ")
    groups = ("integration", "encoders", "clustering", "splats")
    assert set(statuses(instance, settings, IGN, groups).values()) == {"materialized", "not made"}
    product = settings.products_root / IGN
    fused = read_cloud(product / "fused_cloud" / "fused_cloud.laz")
    splats = read_splats(product / "splats" / "splats.ply")
    assert len(splats) == len(fused) == len(read_splats(product / "splats" / "splats.spz"))
    assert np.allclose(splats.centres + splats.origin, fused.xyz + fused.origin, atol=1e-3)
    renders = {path.stem for path in (product / "renders").iterdir()}
    assert renders == {"contact_sheet", *{f"{colouring}_{view}" for colouring in ("rgb", "cluster")
                                          for view in ("nadir", "oblique_000", "oblique_090", "oblique_180", "oblique_270")}}
    nadir = mpimg.imread(product / "renders" / "rgb_nadir.png")
    assert nadir.shape[1] == 512 and nadir.shape[2] == 4 and nadir[..., 3].mean() > 0.5
    client = MlflowClient(tracking_uri=mlflow_store[0])
    experiment = client.get_experiment_by_name(f"gaussianfusion/{IGN}")
    run = client.search_runs([experiment.experiment_id], filter_string="tags.asset = 'renders'")[0]
    assert run.data.metrics["orthophoto_psnr_db"] > run.data.metrics["flat_colour_psnr_db"] + 5
    assert "contact_sheet.png" in {item.path for item in client.list_artifacts(run.info.run_id)}
    edit_manifest(settings, IGN, "[projections]", "[renders]\nwidth = 256\n[projections]")
    rerun = {asset for asset, status in statuses(instance, settings, IGN, groups).items() if status == "materialized"}
    assert rerun == {"renders"}
    assert mpimg.imread(product / "renders" / "rgb_nadir.png").shape[1] == 256


@pytest.mark.slow
def test_a_posed_flight_fits_splats_to_its_photos_and_scores_the_held_out_ones(lund_copy):
    """The lund flight (29 real photos through SfM; every asset made once per session, here a copy
    of its stores): sensor_clouds keeps the georeferenced COLMAP model, renders show the real
    frames' viewpoints, splats_optimised fits the splats to the training photos and render_metrics
    scores every 8th photo (init-only and optimised, one row each, PNG strips, MLflow); a
    [splats_optimised] change reruns only those two."""
    from mlflow.tracking import MlflowClient

    from gaussianfusion_core.splat.files import read_splats
    from gaussianfusion_core.splat.frames import read_colmap_model

    settings, instance = lund_copy
    flight = "lund"
    groups = ("integration", "encoders", "clustering", "splats")
    assert set(statuses(instance, settings, flight, groups).values()) == {"up to date", "not made"}
    product = settings.products_root / flight
    model = read_colmap_model(product / "sensor_clouds" / "rgb_colmap")
    rgb = read_cloud(product / "sensor_clouds" / "rgb.laz")
    assert model.reconstruction.num_reg_images() == 29 and model.reconstruction.num_points3D() == len(rgb)
    renders = {path.stem for path in (product / "renders").iterdir()}
    assert renders == {"contact_sheet", *{f"{colouring}_{frame}" for colouring in ("rgb", "cluster")
                                          for frame in ("01", "10", "20", "29")}}
    assert read_splats(product / "splats_optimised" / "rgb.ply").extras.keys() >= {"colour_known"}
    table = pd.read_parquet(product / "render_metrics" / "render_metrics.parquet")
    assert list(table["frame"]) == ["01.jpg", "09.jpg", "17.jpg", "25.jpg"]
    assert np.isfinite(table[["init_psnr_db", "optimised_psnr_db", "init_ssim", "optimised_ssim"]].to_numpy()).all()
    assert {f"heldout_rgb_{stem}" for stem in ("01", "09", "17", "25")} <= {p.stem for p in (product / "render_metrics").iterdir()}
    client = MlflowClient(tracking_uri=settings.mlflow_tracking_uri)
    experiment = client.get_experiment_by_name(f"gaussianfusion/{flight}")
    run = client.search_runs([experiment.experiment_id], filter_string="tags.asset = 'render_metrics'")[0]
    assert run.data.metrics["rgb_optimised_psnr_db"] == pytest.approx(table["optimised_psnr_db"].mean())
    edit_manifest(settings, flight, "steps = 100", "steps = 25")
    rerun = {asset for asset, status in statuses(instance, settings, flight, groups).items() if status == "materialized"}
    assert rerun == {"splats_optimised", "render_metrics"}


@pytest.mark.slow
def test_photos_registered_onto_lidar_lend_their_moved_cameras_to_renders_and_scores(instance, settings):
    """A flight whose photos are not the reference: the lund photos beside a LiDAR stand-in — our
    SfM cloud of those photos (fixtures/splats/lund_model, derived) moved by a known rigid motion,
    every point a real reconstruction, the motion disclosed here. aligned_clouds registers the
    photos' cloud onto it (pinned motion, then ICP) and keeps the transform in registration.json;
    renders and render_metrics then see through the photos' cameras moved by it, so the held-out
    photos are covered and fitted as in the lund flight, not missed."""
    import json

    from tests.conftest import lund_lidar_stand_in, pinned_motion_toml

    folder = settings.flights_root / "lund-on-lidar"
    folder.mkdir()
    shutil.copytree(settings.flights_root / "lund" / "images", folder / "images")
    motion = lund_lidar_stand_in(folder / "lidar.laz")
    (folder / "flight.toml").write_text(
        '[inputs.lidar]\ncloud = "lidar.laz"\n[inputs.rgb]\nimages = "images"\n'
        "[sensor_clouds]\nmax_image_size = 640\n[splats_optimised]\nsteps = 40\nmax_width = 96\n"
        f"[projections]\nsample_size = 300\n{pinned_motion_toml('rgb', motion)}")
    groups = ("integration", "encoders", "clustering", "splats")
    assert set(statuses(instance, settings, "lund-on-lidar", groups).values()) == {"materialized", "not made"}
    product = settings.products_root / "lund-on-lidar"
    registration = json.loads((product / "aligned_clouds" / "registration.json").read_text())
    assert registration["rgb"]["verdict"] == "converged"
    assert np.allclose(registration["rgb"]["transform"], motion, atol=0.05)
    renders = {path.stem for path in (product / "renders").iterdir()}
    assert {f"rgb_{frame}" for frame in ("01", "10", "20", "29")} <= renders
    table = pd.read_parquet(product / "render_metrics" / "render_metrics.parquet")
    assert list(table["frame"]) == ["01.jpg", "09.jpg", "17.jpg", "25.jpg"]
    # cameras left where SfM put them would look 40 m away from every splat: coverage 0, nothing fitted
    assert (table["optimised_coverage"] > 0.1).all(), table
    assert table["optimised_coverage"].mean() > 0.4 and (table["optimised_psnr_db"] > table["init_psnr_db"] + 1).all(), table


def test_mlflow_runs_finish_after_their_product_is_written_and_a_failed_write_leaves_its_run_failed(
        instance, settings, mlflow_store, monkeypatch):
    """Every run of a materialization ends FINISHED only once its product is in place; a write
    that fails (here: the disk full when integration_metrics is written) ends that asset's run
    FAILED, fails the asset with the write's error, and leaves the previous product as it was."""
    from mlflow.tracking import MlflowClient

    import gaussianfusion_assets.io_manager as io_manager

    import time

    started = time.time() * 1000                               # the MLflow store is shared by the module's tests
    assert set(statuses(instance, settings).values()) == {"materialized"}
    client = MlflowClient(tracking_uri=mlflow_store[0])
    experiment = client.get_experiment_by_name(f"gaussianfusion/{IGN}")
    finished = client.search_runs([experiment.experiment_id], f"attributes.start_time >= {int(started)}")
    assert len(finished) == len(ALL) and {run.info.status for run in finished} == {"FINISHED"}
    product = settings.products_root / IGN / "integration_metrics"
    (run,) = [run for run in finished if run.data.tags["asset"] == "integration_metrics"]
    assert run.info.end_time / 1000 >= max(path.stat().st_mtime for path in product.iterdir()) - 1e-3
    before = snapshot(product)
    written = io_manager.write_product

    def disk_full(folder, asset, obj):
        if asset == "integration_metrics":
            raise OSError(28, "No space left on device")
        return written(folder, asset, obj)

    monkeypatch.setattr(io_manager, "write_product", disk_full)
    edit_manifest(settings, IGN, "fscore_threshold = 0.05", "fscore_threshold = 0.1")
    result = outcomes(instance, settings)
    assert result["integration_metrics"].status == "failed"
    assert "No space left on device" in result["integration_metrics"].error
    latest = client.search_runs([experiment.experiment_id], "tags.asset = 'integration_metrics'",
                                order_by=["attributes.start_time DESC"])[0]
    assert latest.info.status == "FAILED" and latest.data.params["integration_metrics.fscore_threshold"] == "0.1"
    assert snapshot(product) == before


def test_a_run_dagster_launches_waits_while_a_materialize_holds_the_products_root(instance, settings):
    """A UI / sensor / schedule run (no command line around it) holds the lock shared: while another
    process holds it exclusively, as ``materialize`` does, the run's step waits, then writes."""
    import subprocess
    import sys
    import threading

    from gaussianfusion_assets.engine import materialize_flight, register_flights

    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from gaussianfusion_assets.locks import products_lock\n"
         f"with products_lock({str(settings.products_root)!r}):\n    print('held', flush=True); time.sleep(6)"],
        stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    register_flights(instance, settings.flights_root)
    done = []
    run = threading.Thread(target=lambda: done.extend(
        materialize_flight(instance, settings, "autzen-bmx", list(GROUPS))))
    run.start()
    run.join(timeout=3)
    assert run.is_alive() and not (settings.products_root / "autzen-bmx" / "sensor_clouds").exists()
    holder.wait()
    run.join(timeout=120)
    assert {outcome.status for outcome in done} == {"materialized"}, [outcome.error for outcome in done]
