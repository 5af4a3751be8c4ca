"""The tiled group's evaluation of its clusterings, for flights larger than memory:
``tiled_clustering_metrics`` (clustering_metrics' table over every tiled clustering the flight
made, scored tile by tile: ``tiled_evaluation.tiled_clustering_row``) and
``tiled_projections_<encoder>`` (UMAP and t-SNE of a seeded sample of a tiled embedding, coloured
by its tiled clusterings and by the fused tiles' height, RGB and temperature).
"""

import json
from pathlib import Path

import dagster as dg
import numpy as np

from gaussianfusion_assets.assets.common import (
    CODE_VERSIONS,
    FLIGHTS,
    TILED_ENCODERS,
    log_progress,
    params_source_name,
    report,
)
from gaussianfusion_assets.assets.tiled import (
    FOLDER,
    FOLDER_IF_MADE,
    TILED_CLUSTERS,
    TILED_EMBEDDINGS,
    TIMING_FILE,
    tiled_step,
)
from gaussianfusion_assets.io_manager import ProductFolder, ProductsIOManager
from gaussianfusion_assets.resources import FlightsResource, MlflowTracker, TileWorkers
from gaussianfusion_core.cluster import CLUSTERERS, metric_names
from gaussianfusion_core.io.atomic import atomic_folder
from gaussianfusion_core.project import Projections, cloud_colourings, projection_figure, views_table
from gaussianfusion_core.tiled_evaluation import sampled_clusters, tiled_clustering_row, tiled_projection
from gaussianfusion_core.tiled_stages import tiled_points

#: The tiled clustering table's files, in its folder: the scores, and the run measures.
METRICS_FILE, TIMING_TABLE = "clustering_metrics.csv", "timing.csv"


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["tiled_clustering_metrics"],
    ins={**{asset.key.path[-1]: dg.AssetIn(asset.key, metadata=FOLDER_IF_MADE) for asset in TILED_CLUSTERS},
         **{asset.key.path[-1]: dg.AssetIn(asset.key, metadata=FOLDER_IF_MADE) for asset in TILED_EMBEDDINGS}},
    description="clustering_metrics over the tiled clusterings, one row per encoder × clusterer the flight made, "
                "scored tile by tile: clustering_metrics.csv (points, clusters, noise %, silhouette on the same "
                "seeded sample as a whole cloud's, Davies–Bouldin and Calinski–Harabasz from per-cluster sums "
                "over the tiles, ARI, NMI, OA and mIoU from counts over the tiles, the ARI between every two "
                "[clusters] seeds from their labels' counts over the tiles) and timing.csv (seconds, peak RAM MB, "
                "points/s, per-stage seconds). Not made without a tiled clustering.",
)
def tiled_clustering_metrics(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                             tiles: TileWorkers, io_manager: dg.ResourceParam[ProductsIOManager],
                             **products: Path) -> ProductFolder:
    import pandas as pd

    with tiled_step(context, flights, io_manager, tiles) as step:
        rows, costs = [], []
        for encoder in TILED_ENCODERS:
            for method in CLUSTERERS:
                folder = products[f"tiled_clusters_{encoder}_{method}"]
                if folder:
                    rows.append({"encoder": encoder, "clusterer": method, **tiled_clustering_row(
                        products[f"tiled_embeddings_{encoder}"], folder, step.executor,
                        log_progress(context, f"tiled_clustering_metrics {encoder} {method}"))})
                    costs.append(json.loads((folder / TIMING_FILE).read_text()))
        table, timing = pd.DataFrame(rows), pd.DataFrame(costs)
        with atomic_folder(step.made) as staging:
            (staging / METRICS_FILE).write_text(table.to_csv(index=False))
            (staging / TIMING_TABLE).write_text(timing.to_csv(index=False))
    shown = table.merge(timing, on=["encoder", "clusterer"])
    metrics = {f"{key}_{row['encoder']}_{row['clusterer']}": value for row in shown.to_dict("records")
               for key, value in metric_names(row).items()}
    report(context, mlflow, step.manifest, "clusters", step.started, {"rows": len(table), **metrics},
           artifacts={"tiled_clustering_metrics.csv": shown.to_csv(index=False).encode()},
           extra_metadata={"table": dg.MetadataValue.md(shown.to_markdown(index=False, floatfmt=".3g"))})
    return ProductFolder(step.made)


def tiled_projections_asset(encoder: str) -> dg.AssetsDefinition:
    """``tiled_projections_<encoder>``: ``tiled_projection`` of ``tiled_embeddings_<encoder>``."""
    name = f"tiled_projections_{encoder}"
    ins = {"embedding": dg.AssetIn(f"tiled_embeddings_{encoder}", metadata=FOLDER),
           "fused_tiles": dg.AssetIn(metadata=FOLDER),
           **{method: dg.AssetIn(f"tiled_clusters_{encoder}_{method}", metadata=FOLDER_IF_MADE)
              for method in CLUSTERERS}}

    @dg.asset(
        name=name, partitions_def=FLIGHTS, code_version=CODE_VERSIONS[name],
        deps=[params_source_name("projections")], ins=ins,
        description=f"projections_{encoder} over the tiles: UMAP and t-SNE ([projections]) of the seeded sample of "
                    f"tiled_embeddings_{encoder} a whole cloud's projections draw (the same point numbers), read "
                    "from the tiles: views.parquet (point number and coordinates) and projections.png coloured by "
                    "each tiled clustering of it, and the fused tiles' height, RGB and temperature when present.",
    )
    def tiled_projections(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                          tiles: TileWorkers, io_manager: dg.ResourceParam[ProductsIOManager], embedding: Path,
                          fused_tiles: Path, **clusterings: Path) -> ProductFolder:
        with tiled_step(context, flights, io_manager, tiles) as step:
            views = tiled_projection(embedding, step.manifest.params("projections"), step.executor,
                                     log_progress(context, name))
            colourings = {method: sampled_clusters(folder, views.sample, step.executor)
                          for method, folder in clusterings.items() if folder}
            colourings.update(cloud_colourings(tiled_points(fused_tiles, views.sample, executor=step.executor)))
            figure = projection_figure(Projections(np.arange(len(views.sample)), views.views), colourings,
                                       f"{step.manifest.name}: tiled {encoder} embedding")
            with atomic_folder(step.made) as staging:
                views_table(views).to_parquet(staging / "views.parquet", index=False)
                (staging / "projections.png").write_bytes(figure)
        report(context, mlflow, step.manifest, "projections", step.started, {"sample_points": len(views.sample)},
               artifacts={f"{name}.png": figure}, extra_params={"encoder": encoder})
        return ProductFolder(step.made)

    return tiled_projections


TILED_PROJECTIONS = [tiled_projections_asset(encoder) for encoder in TILED_ENCODERS]
