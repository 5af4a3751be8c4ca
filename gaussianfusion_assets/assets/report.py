"""The report group: one self-contained HTML page per flight (``report/report.html``), read from the
flight's products by ``gaussianfusion_core.report``, with each stage's costs from the Dagster
instance's materializations. ``stage_costs`` and ``flight_report_page`` serve the command line too.
"""

import time
from pathlib import Path
from typing import Callable, Sequence

import dagster as dg
import pandas as pd

from dagster._core.definitions.data_version import DATA_VERSION_TAG

from gaussianfusion_assets.assets.common import CODE_VERSIONS, FLIGHTS, NOT_MADE_VERSION, report, step_started
from gaussianfusion_assets.io_manager import ProductsIOManager
from gaussianfusion_assets.resources import FlightsResource, MlflowTracker
from gaussianfusion_core.report import FlightPage, flight_page, page_html

REPORT_FILE = "report.html"


def stage_costs(instance: dg.DagsterInstance, flight_id: str, keys: Sequence[dg.AssetKey]) -> pd.DataFrame:
    """One row per asset of ``keys`` the flight made: seconds, peak RAM (MB) and points/s of its
    last materialization (undefined where the asset reported no point count); none for an asset
    never made or marked not made (``NOT_MADE_VERSION``)."""
    rows = []
    for key in keys:
        records = instance.fetch_materializations(
            dg.AssetRecordsFilter(asset_key=key, asset_partitions=[flight_id]), limit=1).records
        if not records or records[0].asset_materialization.tags.get(DATA_VERSION_TAG) == NOT_MADE_VERSION:
            continue
        metadata = records[0].asset_materialization.metadata
        value = {name: getattr(entry, "value", entry) for name, entry in metadata.items()}
        seconds = float(value.get("seconds", float("nan")))
        points = value.get("points", value.get("reference_points"))
        rows.append({"asset": key.to_user_string(), "seconds": seconds,
                     "peak RAM MB": float(value.get("peak_ram_mb", float("nan"))),
                     "points": int(points) if points is not None else None,
                     "points/s": float(points) / seconds if points and seconds > 0 else float("nan"),
                     "materialized": time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(records[0].timestamp))})
    return pd.DataFrame(rows)


def flight_report_page(flight_id: str, title: str, products_root: str | Path, instance: dg.DagsterInstance,
                       keys: Sequence[dg.AssetKey], mlflow: MlflowTracker,
                       link_base: Callable[[Path], str] | None = None,
                       progress: Callable[[str], None] | None = None) -> FlightPage:
    """The page of one flight from its products, its costs and its MLflow experiment."""
    return flight_page(flight_id, title, Path(products_root) / flight_id,
                       stage_costs=stage_costs(instance, flight_id, keys), mlflow_url=mlflow.experiment_url(flight_id),
                       link_base=link_base, progress=progress)


def report_asset(upstream: Sequence[dg.AssetKey]) -> dg.AssetsDefinition:
    """The ``report`` asset, after every asset of ``upstream`` (all other flight assets)."""

    @dg.asset(
        name="report", group_name="report", partitions_def=FLIGHTS, code_version=CODE_VERSIONS["report"],
        deps=list(upstream),
        description="One self-contained HTML page of the flight (report.html, opens from file:// with no "
                    "server): inputs, registration, integration tables, change map, clustering table and "
                    "plan views, UMAP / t-SNE, renders and held-out PSNR, the tiled products, per-stage costs, a 3D view "
                    "(plotly, inlined) and links to every product and the MLflow experiment.",
    )
    def flight_report(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                      io_manager: dg.ResourceParam[ProductsIOManager]) -> dict:
        started = step_started()
        manifest = flights.manifest(context.partition_key)
        page = flight_report_page(manifest.flight_id, manifest.name, io_manager.products_root,
                                  context.instance, upstream, mlflow)
        document = page_html(page, f"made {time.strftime('%Y-%m-%d %H:%M')}", index_href=None).encode()
        report(context, mlflow, manifest, "report", started, {"bytes": len(document), "sections": len(page.sections)},
               settings={}, extra_metadata={"sections": ", ".join(section.title for section in page.sections)})
        return {REPORT_FILE: document}

    return flight_report
