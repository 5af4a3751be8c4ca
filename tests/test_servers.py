"""The sample flights through real servers the tests start on 127.0.0.1 (``tests/servers.py``):
Dagster's instance and MLflow's store on PostgreSQL give the products of the embedded default
(SQLite, one process), byte for byte, and the same caching."""

from __future__ import annotations

import dagster as dg
import pytest

from gaussianfusion_assets.engine import materialize_flights
from gaussianfusion_assets.io_manager import product_hashes
from gaussianfusion_assets.settings import Settings
from tests.conftest import REPO
from tests.servers import PostgresServer

IGN = "ign-77055-627760"
FLIGHTS = [IGN, "autzen-bmx"]
GROUPS = ("integration", "change")


@pytest.fixture(scope="module")
def postgres():
    server = PostgresServer()
    yield server
    server.stop()


@pytest.mark.slow  # ≈ 70 s (the flights twice: PostgreSQL and the embedded default); CI runs it with test-slow
def test_flights_through_postgresql_make_the_embedded_products_and_a_rerun_recomputes_nothing(
        postgres, flights_root, tmp_path, monkeypatch):
    """Two flights in two worker processes (``jobs=2``), with the Dagster instance of
    ``docs/dagster-postgres.yaml`` and MLflow on PostgreSQL: every asset materialized, runs and
    MLflow runs in the databases, a second run finds everything up to date without a run, and the
    products are the bytes that SQLite and one process make."""
    from dagster_postgres import PostgresEventLogStorage, PostgresRunStorage
    from mlflow.tracking import MlflowClient

    postgres.create_database("dagster")
    monkeypatch.setenv("DAGSTER_POSTGRES_URL", postgres.url("dagster", driver="postgresql+psycopg2"))
    mlflow_url = postgres.create_database("mlflow")
    home = tmp_path / "dagster"
    home.mkdir()
    (home / "dagster.yaml").write_text((REPO / "docs" / "dagster-postgres.yaml").read_text())
    settings = Settings(flights_root, tmp_path / "products", home, mlflow_url, tmp_path / "artifacts")
    with dg.DagsterInstance.from_config(str(home)) as instance:
        assert isinstance(instance.run_storage, PostgresRunStorage)
        assert isinstance(instance.event_log_storage, PostgresEventLogStorage)
        outcomes = materialize_flights(instance, settings, FLIGHTS, GROUPS, jobs=2)
        assert {o.status for o in outcomes} == {"materialized"}, [o for o in outcomes if o.status != "materialized"]
        runs = instance.get_run_records()
        assert len(runs) == 2 and {r.dagster_run.status for r in runs} == {dg.DagsterRunStatus.SUCCESS}
        again = materialize_flights(instance, settings, FLIGHTS, GROUPS, jobs=2)
        assert {o.status for o in again} == {"up to date"} and len(instance.get_run_records()) == 2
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
