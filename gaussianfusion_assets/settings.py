"""Where things live: flights, products, the Dagster instance and the MLflow store.

Each path comes from an environment variable, with a project-local default under the current
directory (the Makefile runs from the repository root):

| variable | default | what |
|---|---|---|
| ``GAUSSIANFUSION_FLIGHTS`` | ``fixtures/flights`` | one folder per flight, each with a ``flight.toml`` |
| ``GAUSSIANFUSION_PRODUCTS`` | ``products`` | products, ``<flight>/<asset>/…`` |
| ``DAGSTER_HOME`` | ``.dagster`` | Dagster's SQLite instance storage |
| ``MLFLOW_TRACKING_URI`` | ``sqlite:///.mlflow/mlflow.db`` | MLflow backend store |
| ``GAUSSIANFUSION_MLFLOW_ARTIFACTS`` | ``.mlflow/artifacts`` | MLflow artifact root |
| ``DASK_SCHEDULER_ADDRESS`` | (none) | tile work on that Dask scheduler; none: a LocalCluster per step |
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Settings:
    flights_root: Path
    products_root: Path
    dagster_home: Path
    mlflow_tracking_uri: str
    mlflow_artifacts: Path
    #: The Dask scheduler that tile work goes to (``tcp://host:8786``); "": a LocalCluster per run.
    dask_scheduler: str = ""
    #: Without a scheduler: the processes of the LocalCluster a run's tiled steps share; 0: each
    #: step's tiles in its own process.
    tile_workers: int = 2


def settings_from_environment() -> Settings:
    """Read the paths from the environment, falling back to project-local defaults."""
    base = Path.cwd()
    mlflow_dir = base / ".mlflow"
    return Settings(
        flights_root=Path(os.environ.get("GAUSSIANFUSION_FLIGHTS", base / "fixtures" / "flights")).resolve(),
        products_root=Path(os.environ.get("GAUSSIANFUSION_PRODUCTS", base / "products")).resolve(),
        dagster_home=Path(os.environ.get("DAGSTER_HOME", base / ".dagster")).resolve(),
        mlflow_tracking_uri=os.environ.get("MLFLOW_TRACKING_URI", f"sqlite:///{mlflow_dir / 'mlflow.db'}"),
        mlflow_artifacts=Path(os.environ.get("GAUSSIANFUSION_MLFLOW_ARTIFACTS", mlflow_dir / "artifacts")).resolve(),
        dask_scheduler=os.environ.get("DASK_SCHEDULER_ADDRESS", ""),
        tile_workers=int(os.environ.get("GAUSSIANFUSION_TILE_WORKERS", "2")),
    )


def store_environment(folder: str | Path, products: str | Path | None = None) -> dict[str, str]:
    """This process's environment with every store in fresh places under ``folder``: the Dagster
    instance (``dagster/``, created), MLflow (``mlflow.db``, ``artifacts/``) and the products
    (``products`` when given, else ``folder/products``), for a ``gaussianfusion`` child process."""
    folder = Path(folder)
    (folder / "dagster").mkdir(parents=True, exist_ok=True)
    return {**os.environ, "GAUSSIANFUSION_PRODUCTS": str(products or folder / "products"),
            "DAGSTER_HOME": str(folder / "dagster"), "MLFLOW_TRACKING_URI": f"sqlite:///{folder / 'mlflow.db'}",
            "GAUSSIANFUSION_MLFLOW_ARTIFACTS": str(folder / "artifacts")}
