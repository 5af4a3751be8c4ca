"""The sample flights through real servers the tests start on 127.0.0.1 (``tests/servers.py``):
Dagster's instance and MLflow's store on PostgreSQL, and tiles on a Dask scheduler's workers, give
the products of the embedded default (SQLite, one process, a LocalCluster per tiled step), byte
for byte, and the same caching; tiles whose worker is killed mid-run are run on the other."""

from __future__ import annotations

import dagster as dg
import pytest

from gaussianfusion_assets.assets.common import TILED_CHAIN
from gaussianfusion_assets.engine import materialize_flights
from gaussianfusion_assets.io_manager import product_hashes
from gaussianfusion_assets.settings import Settings
from gaussianfusion_core.cluster import CLUSTERERS
from tests.conftest import REPO
from tests.servers import DaskServers, PostgresServer, WorkerKiller

IGN = "ign-77055-627760"
FLIGHTS = [IGN, "autzen-bmx"]
#: What IGN's tiled group makes with the geometric encoder (no second cloud: no aligned_cloud_tiles).
IGN_TILED = ("lidar_tiles", "fused_tiles", "tiled_splats", "tiled_orthomosaic", "prepared_tiles", "tiled_embeddings_geometric",
             *(f"tiled_clusters_geometric_{method}" for method in CLUSTERERS), "labelled_tiles",
             "tiled_clustering_metrics", "tiled_projections_geometric")
GROUPS = ("integration", "change", "tiled")


@pytest.fixture(scope="module")
def postgres():
    server = PostgresServer()
    yield server
    server.stop()


@pytest.fixture
def dask_servers():
    servers = DaskServers(workers=2)
    yield servers
    servers.stop()


@pytest.mark.slow  # ≈ 80 s (the flights twice: PostgreSQL and the embedded default); CI runs it with test-slow
def test_flights_through_postgresql_and_dask_make_the_embedded_products_and_a_rerun_recomputes_nothing(
        postgres, dask_servers, flights_root, tmp_path, monkeypatch):
    """Two flights in two worker processes (``jobs=2``), with the Dagster instance of
    ``docs/dagster-postgres.yaml``, MLflow on PostgreSQL, autzen-bmx's M3C2 in 20 tiles and IGN's
    tiled group (25 m tiles, the geometric encoder) on the Dask scheduler's two workers, one of
    which is killed (SIGKILL) as soon as it holds a tile of the tiled embedding: every asset
    materialized, runs and MLflow runs in the databases, a second run finds everything up to date
    without a run, and the products are the bytes that SQLite, one process and a LocalCluster per
    tiled step make."""
    from dagster_postgres import PostgresEventLogStorage, PostgresRunStorage
    from mlflow.tracking import MlflowClient

    postgres.create_database("dagster")
    monkeypatch.setenv("DAGSTER_POSTGRES_URL", postgres.url("dagster", driver="postgresql+psycopg2"))
    mlflow_url = postgres.create_database("mlflow")
    home = tmp_path / "dagster"
    home.mkdir()
    (home / "dagster.yaml").write_text((REPO / "docs" / "dagster-postgres.yaml").read_text())
    manifest = flights_root / "autzen-bmx" / "flight.toml"
    manifest.write_text(manifest.read_text().replace("registration_error = 0.0", "registration_error = 0.0\ntile_size = 10.0"))
    (flights_root / IGN / "flight.toml").write_text((flights_root / IGN / "flight.toml").read_text()
                                               + '\n[tiles]\nsize = 25.0\nencoders = ["geometric"]\n')
    settings = Settings(flights_root, tmp_path / "products", home, mlflow_url, tmp_path / "artifacts",
                        dask_scheduler=dask_servers.address)
    with dg.DagsterInstance.from_config(str(home)) as instance:
        assert isinstance(instance.run_storage, PostgresRunStorage)
        assert isinstance(instance.event_log_storage, PostgresEventLogStorage)
        killer = WorkerKiller(dask_servers, "tile_columns")
        killer.start()
        try:
            outcomes = materialize_flights(instance, settings, FLIGHTS, GROUPS, jobs=2)
        finally:
            killer.stop()
        assert {(o.flight_id, o.asset) for o in outcomes if o.status != "materialized"} \
            == {("autzen-bmx", asset) for asset in TILED_CHAIN} \
            | {(IGN, asset) for asset in TILED_CHAIN if asset not in IGN_TILED}, \
            [o for o in outcomes if o.error]
        assert killer.killed and len(dask_servers.worker_pids()) == 1   # killed holding a tile, mid-run
        runs = instance.get_run_records()
        assert len(runs) == 2 and {r.dagster_run.status for r in runs} == {dg.DagsterRunStatus.SUCCESS}
        again = materialize_flights(instance, settings, FLIGHTS, GROUPS, jobs=2)
        assert {o.status for o in again} - {"not made"} == {"up to date"} and len(instance.get_run_records()) == 2
    client = MlflowClient(tracking_uri=mlflow_url)
    for flight in FLIGHTS:
        experiment = client.get_experiment_by_name(f"gaussianfusion/{flight}")
        assets = {run.data.tags["asset"] for run in client.search_runs([experiment.experiment_id])}
        assert {"aligned_clouds", "integration_metrics"} <= assets

    embedded = Settings(flights_root, tmp_path / "embedded", tmp_path / "dagster-embedded",
                        f"sqlite:///{tmp_path / 'mlflow.db'}", tmp_path / "embedded-artifacts")
    with dg.DagsterInstance.ephemeral() as one_process:
        materialize_flights(one_process, embedded, FLIGHTS, GROUPS)
    made = product_hashes(settings.products_root)
    assert made and made == product_hashes(embedded.products_root)


def test_tiles_whose_worker_is_killed_mid_run_are_run_on_the_other_worker(dask_servers, ign_epochs):
    """M3C2 of the IGN epochs in tiles of 12.5 m (21 hold core points) on the scheduler's two workers; one worker killed
    (SIGKILL) as soon as the first tile is back: Dask runs the rest, and the lost worker's, on
    the survivor, and the result is the bytes of the tiles run in one process."""
    import os
    import signal

    from distributed import Client

    from gaussianfusion_core.compare import M3C2_FIELDS, tiled_m3c2

    reference, compared, core, params = ign_epochs
    here = tiled_m3c2(reference, compared, core, params, 12.5)
    workers = dask_servers.worker_pids()
    victim = sorted(workers)[0]
    killed = []

    def kill_after_the_first_tile(stage, done, total, loss):
        if not killed:
            os.kill(workers[victim], signal.SIGKILL)
            killed.append((done, total))

    with Client(dask_servers.address) as client:
        on_dask = tiled_m3c2(reference, compared, core, params, 12.5, client.get_executor(retries=2, pure=False),
                             kill_after_the_first_tile)
    assert killed == [(1, 21)]   # killed while 20 tiles were still out
    assert set(dask_servers.worker_pids()) == set(workers) - {victim}
    for name in M3C2_FIELDS:
        assert here.attrs[name].tobytes() == on_dask.attrs[name].tobytes(), name


def other_sources(folder, copy: str) -> dict[str, str]:
    """The environment of a worker whose ``gaussianfusion_core`` is not this process's: a copy in
    ``folder``, first on its PYTHONPATH, with one comment added (``changed``) or whose import fails
    (``broken``)."""
    import shutil

    package = folder / "gaussianfusion_core"
    shutil.copytree(REPO / "gaussianfusion_core", package, ignore=shutil.ignore_patterns("__pycache__"))
    if copy == "changed":
        (package / "tiles.py").write_text((package / "tiles.py").read_text() + "\n# another version\n")
    else:
        (package / "__init__.py").write_text("raise ImportError('not this version')\n")
    return {"PYTHONPATH": str(folder)}


@pytest.mark.parametrize("copy", ["changed", "broken"])
def test_tile_workers_that_would_not_run_these_tile_functions_are_refused_in_one_line(tmp_path, copy):
    """A worker whose ``gaussianfusion_core`` is not this process's (``other_sources``) drops its
    scheduler connection on the first tile it cannot unpickle, and the step would wait for ever:
    ``TileWorkers`` refuses it before any tile, in one line, and the worker is still there."""
    from gaussianfusion_assets.resources import TileWorkers
    from gaussianfusion_core.errors import GaussianFusionError

    servers = DaskServers(workers=1, worker_env=other_sources(tmp_path, copy))
    try:
        refused = "hold other gaussianfusion_core sources" if copy == "changed" else \
            r"a tile worker cannot run gaussianfusion's tile functions \(ImportError\('not this version'\)\)"
        with pytest.raises(GaussianFusionError, match=f"^{servers.address}: .*{refused}") as error:
            with TileWorkers(scheduler_address=servers.address, worker_timeout=30).executor():
                pass
        assert "\n" not in str(error.value) and len(servers.worker_pids()) == 1
    finally:
        servers.stop()


def test_tile_workers_joining_after_the_check_with_other_sources_are_closed_and_the_tiles_run_on_the_first(tmp_path):
    """One worker checked; then a changed and a broken copy (``other_sources``) join the scheduler
    while the step's executor is open: each ends (its process exits) before it takes a tile, its
    log says why, and 40 tiles run on the checked worker, each giving what it gives here (the
    plugin runs as a worker registers, before it reads a task: ``Worker._register_with_scheduler``)."""
    from gaussianfusion_assets.resources import TileWorkers
    from gaussianfusion_core.tiles import code_digest, map_tiles

    servers = DaskServers(workers=1)
    try:
        with TileWorkers(scheduler_address=servers.address, worker_timeout=30).executor() as executor:
            joining = {copy: servers.add_worker(f"late-{copy}", other_sources(tmp_path / copy, copy))
                       for copy in ("changed", "broken")}
            for copy, process in joining.items():
                assert process.wait(timeout=60) is not None, copy
            digests = map_tiles(code_digest, [()] * 40, executor)
        assert digests == [code_digest()] * 40
        for copy in joining:
            assert "is not the driver's" in (servers.folder / f"late-{copy}.log").read_text(), copy
        assert len(servers.worker_pids()) == 1
    finally:
        servers.stop()

