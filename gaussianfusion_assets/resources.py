"""Dagster resources: the flights on disk, the MLflow tracker every asset reports to, and the tile
workers (Dask distributed) that tiled stages run on."""

from __future__ import annotations

import fcntl
import json
import os
import tempfile
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Mapping

import dagster as dg
from pydantic import PrivateAttr

from gaussianfusion_core.flight import FlightManifest, load_manifest


METRICS_PER_BATCH = 1000  # MLflow's limit per log_batch call


class FlightsResource(dg.ConfigurableResource):
    """The folder holding one sub-folder per flight."""

    flights_root: str

    def manifest(self, flight_id: str) -> FlightManifest:
        return load_manifest(Path(self.flights_root) / flight_id)


class TileWorkers(dg.ConfigurableResource):
    """Where a tiled stage's tiles run: Dask distributed, on the scheduler at ``scheduler_address``
    (a cluster's: dask-kubernetes, dask-jobqueue, or ``dask scheduler`` and ``dask worker`` by
    hand), or, when that is empty, on a LocalCluster of ``workers`` processes (one thread each),
    started by a run's first tiled step and closed when the run ends (per call outside a Dagster
    run); ``workers`` 0: in the step's own process. A tile whose worker dies is run again
    (``retries``); a step's tiles still out when it ends (it failed) are cancelled."""

    scheduler_address: str = ""
    workers: int = 2
    retries: int = 2
    #: Seconds a step waits for the scheduler's first worker.
    worker_timeout: float = 120.0
    _run: ExitStack | None = PrivateAttr(default=None)
    _client: object = PrivateAttr(default=None)

    def setup_for_execution(self, context: dg.InitResourceContext) -> None:
        self._run = ExitStack()

    def teardown_after_execution(self, context: dg.InitResourceContext) -> None:
        if self._run is not None:
            self._run.close()
            self._run, self._client = None, None

    @contextmanager
    def executor(self):
        """A ``concurrent.futures.Executor`` on the Dask cluster for the ``with`` block (None: here)."""
        if not self.scheduler_address and self.workers == 0:
            yield None
            return
        with ExitStack() as call:
            client = self._client or self._connect(self._run if self._run is not None else call)
            executor = client.get_executor(retries=self.retries, pure=False)
            try:
                yield executor
            finally:
                executor.shutdown(wait=False)

    def _connect(self, stack: ExitStack):
        """A client of the scheduler, or of a new LocalCluster, closed with ``stack``."""
        from distributed import Client, LocalCluster

        if self.scheduler_address:
            client = stack.enter_context(Client(self.scheduler_address))
        else:
            cluster = stack.enter_context(LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                                       dashboard_address=None, host="127.0.0.1"))
            client = stack.enter_context(Client(cluster))
        check_workers(client, self.scheduler_address or "the LocalCluster", self.worker_timeout)
        client.register_plugin(code_check_plugin(), name=CODE_CHECK_PLUGIN)
        if stack is self._run:
            self._client = client
        return client


def check_workers(client, where: str, timeout: float) -> None:
    """Refuse, in one line, tile workers that would not run this process's tile functions: none
    joining within ``timeout`` s, or one that cannot import ``gaussianfusion_core`` or holds other
    sources of it (``tiles.code_digest``). Such a worker drops its connection on the first tile it
    cannot unpickle, and the step would wait for ever. Workers that join later are closed by
    ``code_check_plugin`` when they hold other sources."""
    from gaussianfusion_core.errors import GaussianFusionError
    from gaussianfusion_core.tiles import code_digest

    try:
        client.wait_for_workers(1, timeout=timeout)
    except TimeoutError:
        raise GaussianFusionError(f"{where}: no tile worker joined within {timeout:g} s") from None
    try:
        found = client.run(code_digest)
    except Exception as error:   # raised on a worker: it cannot import the tile functions
        raise GaussianFusionError(f"{where}: a tile worker cannot run gaussianfusion's tile functions "
                                  f"({error}); install this project on every worker") from None
    stale = sorted(worker for worker, digest in found.items() if digest != code_digest())
    if stale:
        raise GaussianFusionError(f"{where}: {len(stale)} of {len(found)} tile workers ({', '.join(stale)}) hold other "
                                  "gaussianfusion_core sources than this process; install the same version on every "
                                  "worker")


#: The name the scheduler keeps ``code_check_plugin`` under (registered again, it replaces itself).
CODE_CHECK_PLUGIN = "gaussianfusion-tile-code"


def code_check_plugin():
    """A Dask ``WorkerPlugin`` that closes each worker, present or joining later, whose
    ``gaussianfusion_core`` is not this process's (``tiles.code_digest`` differs, or the import
    fails), before it takes a task: a worker runs its plugins' set-up before it reads the
    scheduler's messages. Its class is made here so that it travels by value: a worker that cannot
    import this project still unpickles and runs it."""
    from distributed.diagnostics.plugin import WorkerPlugin

    from gaussianfusion_core.tiles import code_digest

    class TileCodeCheck(WorkerPlugin):
        def __init__(self, expected: str) -> None:
            self.expected = expected

        def setup(self, worker) -> None:
            import logging

            try:
                from gaussianfusion_core.tiles import code_digest as worker_digest
                found = worker_digest()
            except Exception as error:   # this worker cannot import the tile functions
                found = f"none ({error!r})"
            if found != self.expected:
                logging.getLogger("distributed.worker").error(
                    "gaussianfusion: this worker's gaussianfusion_core (%s) is not the driver's (%s): closing it",
                    found, self.expected)
                worker.loop.add_callback(worker.close, reason="gaussianfusion_core sources differ from the driver's")

    return TileCodeCheck(code_digest())


class MlflowTracker(dg.ConfigurableResource):
    """Logs one MLflow run per asset materialization, in one experiment per flight."""

    tracking_uri: str
    artifact_root: str
    #: Where ``make mlflow`` serves the UI (the report links a flight's experiment there).
    ui_url: str = "http://127.0.0.1:5000"

    def experiment_url(self, flight_id: str) -> str | None:
        """The MLflow UI's page of a flight's experiment, or None when it has none yet."""
        from mlflow.tracking import MlflowClient

        with self.store_written():  # a store that does not exist yet is made whole first
            experiment = MlflowClient(tracking_uri=self.tracking_uri).get_experiment_by_name(f"gaussianfusion/{flight_id}")
        return f"{self.ui_url.rstrip('/')}/#/experiments/{experiment.experiment_id}/runs" if experiment else None

    def log_run(
        self,
        flight_id: str,
        asset: str,
        params: Mapping[str, object],
        metrics: Mapping[str, float],
        tags: Mapping[str, str],
        artifacts: Mapping[str, bytes] | None = None,
        curves: Mapping[str, list[float]] | None = None,
    ) -> str:
        """Create a run with its parameters, metrics, tags and small artifacts; returns its id. The
        run stays RUNNING until ``end_run``: the IO manager ends it once the product is in place
        (FINISHED), or as FAILED when the product could not be written. ``curves``: name → one
        value per step (a training loss), logged as a step metric so that the MLflow UI draws it."""
        from mlflow.entities import Metric, Param, RunTag
        from mlflow.tracking import MlflowClient

        with self.store_written():
            client = MlflowClient(tracking_uri=self.tracking_uri)
            experiment_name = f"gaussianfusion/{flight_id}"
            experiment = client.get_experiment_by_name(experiment_name)
            experiment_id = experiment.experiment_id if experiment else client.create_experiment(
                experiment_name, artifact_location=(Path(self.artifact_root) / flight_id).as_uri())
            run = client.create_run(experiment_id, run_name=asset,
                                    tags={"flight": flight_id, "asset": asset, **tags})
            run_id = run.info.run_id
            logged = [Metric(key, float(value), 0, 0) for key, value in metrics.items()] + [
                Metric(key, float(value), 0, step) for key, values in (curves or {}).items()
                for step, value in enumerate(values)]
            client.log_batch(
                run_id,
                metrics=logged[:METRICS_PER_BATCH],
                params=[Param(key, str(value)[:6000]) for key, value in params.items()],
                tags=[RunTag("mlflow.source.name", "gaussianfusion")],
            )
            for start in range(METRICS_PER_BATCH, len(logged), METRICS_PER_BATCH):
                client.log_batch(run_id, metrics=logged[start:start + METRICS_PER_BATCH])
            with tempfile.TemporaryDirectory() as folder:
                for name, content in (artifacts or {}).items():
                    (Path(folder) / name).write_bytes(content)
                    client.log_artifact(run_id, str(Path(folder) / name))
            return run_id

    def end_run(self, run_id: str, status: str) -> None:
        """End a run ``log_run`` made: ``FINISHED`` (its product is in place) or ``FAILED``."""
        from mlflow.tracking import MlflowClient

        with self.store_written():
            MlflowClient(tracking_uri=self.tracking_uri).set_terminated(run_id, status)

    @contextmanager
    def store_written(self):
        """Writers of one SQLite store take turns (an exclusive ``flock`` on ``<db>.lock``; ``materialize
        --jobs`` writes from several processes): SQLite has one writer at a time, and here none
        depends on how long SQLite's own lock waits. The first writer makes a new store whole
        (``_create_store``). A database server (PostgreSQL) takes concurrent writers itself; its
        store's tables are made once, by the first process, while the others wait
        (``_server_store_made``)."""
        if not self.tracking_uri.startswith("sqlite:///"):
            _server_store_made(self.tracking_uri)
            yield
            return
        database = Path(self.tracking_uri.removeprefix("sqlite:///"))
        database.parent.mkdir(parents=True, exist_ok=True)
        with database.with_name(database.name + ".lock").open("a") as handle:
            fcntl.flock(handle, fcntl.LOCK_EX)
            try:
                if not database.exists():
                    _create_store(database)
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)


def _create_store(database: Path) -> None:
    """A new SQLite MLflow store, its tables made in a temporary file and then renamed into place:
    a process killed while MLflow migrates a new store's tables (about a second) leaves no half-made
    store behind (which MLflow would refuse ever after: "table _alembic_tmp_experiments already
    exists")."""
    from mlflow.tracking import MlflowClient

    making = database.with_name(f".{database.name}.{os.getpid()}.making")
    making.unlink(missing_ok=True)
    try:
        MlflowClient(tracking_uri=f"sqlite:///{making}").search_experiments(max_results=1)
        os.replace(making, database)
    finally:
        making.unlink(missing_ok=True)


_SERVER_STORES_MADE: set[str] = set()   # tracking URIs whose tables this process has seen made
#: The PostgreSQL advisory lock under which a new MLflow store's tables are made (any 64-bit key
#: that nothing else on the server takes).
STORE_LOCK_KEY = 0x47464D4C   # "GFML"


def _server_store_made(uri: str) -> None:
    """A new MLflow store on PostgreSQL made by one process at a time: MLflow migrates an empty
    database's tables on its first connection, and two workers doing so at once collide (one fails
    on tables the other made). The first call per process and URI takes a server-wide advisory lock
    around that first connection; other database servers are left to MLflow."""
    if uri in _SERVER_STORES_MADE or not uri.startswith(("postgresql", "postgres:")):
        return
    import sqlalchemy
    from mlflow.tracking import MlflowClient

    engine = sqlalchemy.create_engine(uri.replace("postgres://", "postgresql://", 1), poolclass=sqlalchemy.pool.NullPool)
    try:
        with engine.connect() as connection:
            connection.execute(sqlalchemy.text("SELECT pg_advisory_lock(:key)"), {"key": STORE_LOCK_KEY})
            try:
                MlflowClient(tracking_uri=uri).search_experiments(max_results=1)
            finally:
                connection.execute(sqlalchemy.text("SELECT pg_advisory_unlock(:key)"), {"key": STORE_LOCK_KEY})
    finally:
        engine.dispose()
    _SERVER_STORES_MADE.add(uri)


def params_json(settings: dict) -> bytes:
    """Stage parameters as a small JSON artifact."""
    return json.dumps(settings, indent=2, default=str).encode()
