"""The change group: M3C2 distances of the LiDAR against its previous epoch (``change_distances``)."""

from contextlib import nullcontext

import dagster as dg
import numpy as np

from gaussianfusion_assets.assets.common import (
    CLOUDS_ONLY,
    CODE_VERSIONS,
    FLIGHTS,
    INPUTS_SOURCE,
    empty_product,
    log_progress,
    params_source_name,
    report,
    step_started,
)
from gaussianfusion_assets.resources import FlightsResource, MlflowTracker, TileWorkers
from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.integrate import change_against_previous_epoch


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["change_distances"],
    deps=[INPUTS_SOURCE, params_source_name("change_distances")], ins={"aligned_clouds": dg.AssetIn(metadata=CLOUDS_ONLY)},
    description="M3C2 distances of the LiDAR against its previous epoch at core points (distance, "
                "uncertainty, significant, std_dev1/2, count1/2), in tiles on the tile workers (Dask) "
                "when [change_distances] tile_size > 0; an empty cloud when the flight has no previous epoch.",
)
def change_distances(
    context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker, tiles: TileWorkers,
    aligned_clouds: dict[str, PointCloud],
) -> PointCloud:
    started = step_started()
    manifest = flights.manifest(context.partition_key)
    params = manifest.params("change_distances")
    with tiles.executor() if params.tile_size > 0 else nullcontext() as executor:
        change = change_against_previous_epoch(manifest, aligned_clouds, params, executor,
                                               log_progress(context, "change_distances"))
    if change is None:
        return empty_product(context, mlflow, manifest, "change_distances", started, aligned_clouds,
                              {"core_points": 0}, "no previous epoch in the manifest")
    distance = change.attrs["distance"]
    report(context, mlflow, manifest, "change_distances", started, {
        "core_points": len(change),
        "significant_points": int((change.attrs["significant"] == 1).sum()),
        "median_distance": float(np.nanmedian(distance)),
        "mean_uncertainty": float(np.nanmean(change.attrs["uncertainty"])),
        "undefined_points": int(np.isnan(distance).sum()),
    })
    return change
