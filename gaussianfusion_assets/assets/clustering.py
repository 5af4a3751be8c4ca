"""The clustering group: ``embeddings_<encoder>`` for every encoder of the registry (a descriptor
computed, or a learned encoder's weights run over every point), ``clusters_<encoder>_<clusterer>``
for every clusterer of its registry, ``clustering_metrics`` (one row per pair, with the method's
per-stage timings) and ``projections_<encoder>``. The chain of a learned encoder the flight does
not enable is not made (``common.assets_not_made``: the materialize leaves it out); a run that
asks for it anyway (the Dagster UI's "materialize all") gets empty products that say so, all the
way down.
"""

import json

import dagster as dg
import numpy as np
import pandas as pd

from gaussianfusion_assets.assets.common import (
    CODE_VERSIONS,
    FLIGHTS,
    TABLES_IF_MADE,
    encoder_source_name,
    laz_bytes,
    params_source_name,
    report,
    step_started,
)
from gaussianfusion_assets.io_manager import TIMING_PART
from gaussianfusion_assets.measure import measured
from gaussianfusion_assets.resources import FlightsResource, MlflowTracker
from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.cluster import CLUSTERERS, clustering_row, cost_row, metric_names
from gaussianfusion_core.encoders import ENCODERS, embed_cloud, training
from gaussianfusion_core.figures import plan_view_png
from gaussianfusion_core.project import cloud_colourings, project, projection_figure, views_table

EMBEDDING, TIMING = "embedding", TIMING_PART


def embeddings_asset(encoder: str) -> dg.AssetsDefinition:
    """``embeddings_<encoder>``: the fused cloud's per-point embedding, one row per point, and the
    seconds of its stages."""
    spec = ENCODERS[encoder]
    deps = [params_source_name("embeddings"), *([encoder_source_name(encoder)] if spec.learned else [])]
    ins = {"model": dg.AssetIn(f"encoder_{encoder}")} if spec.learned else {}

    @dg.asset(
        name=f"embeddings_{encoder}", partitions_def=FLIGHTS, code_version=CODE_VERSIONS[f"embeddings_{encoder}"],
        deps=deps, ins=ins,
        description=f"The {encoder} embedding ({spec.summary}) of every point of fused_cloud, standardised per "
                    "group: embedding.parquet (one column per feature) and timing.parquet (seconds per stage); "
                    "empty, saying so, for a learned encoder the flight does not enable.",
    )
    def embeddings(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                   fused_cloud: PointCloud, **model: dict) -> dict:
        started = step_started()
        manifest = flights.manifest(context.partition_key)
        trained = None
        if spec.learned:
            card = json.loads(model["model"]["model.json"])
            if not card.get("enabled"):
                context.add_output_metadata({"note": card["note"]})
                return {EMBEDDING: pd.DataFrame(), TIMING: pd.DataFrame()}
            trained = training.load(spec, model["model"]["weights.safetensors"], card)
        run = embed_cloud(fused_cloud, encoder, descriptors=manifest.params("embeddings"), trained=trained)
        seconds = dict(run.seconds, **(json.loads(model["model"]["timing.json"]) if trained else {"training": 0.0}))
        report(context, mlflow, manifest, "embeddings", started,
               {"points": len(fused_cloud), "dimensions": run.embedding.values.shape[1],
                **{f"{stage}_seconds": value for stage, value in seconds.items()}},
               extra_metadata={"columns": ", ".join(f"{g}/{n}" for g, n in zip(run.embedding.groups,
                                                                              run.embedding.names))},
               extra_params={"encoder": encoder})
        return {EMBEDDING: pd.DataFrame(run.embedding.values, columns=list(run.embedding.names)),
                TIMING: pd.DataFrame([{"encoder": encoder, **seconds}])}

    return embeddings


def clusters_asset(encoder: str, method: str) -> dg.AssetsDefinition:
    """``clusters_<encoder>_<clusterer>``: labels of every point (the first seed's) written into the
    fused cloud's ``cluster`` field, the metrics row, a plan view by cluster."""
    name = f"clusters_{encoder}_{method}"

    @dg.asset(
        name=name, partitions_def=FLIGHTS, code_version=CODE_VERSIONS[name], deps=[params_source_name("clusters")],
        ins={"embedded": dg.AssetIn(f"embeddings_{encoder}")},
        description=f"{method} on the {encoder} embedding, once per seed: labelled.laz (the fused cloud with "
                    "'cluster', −1 noise), metrics.parquet (one row of clustering_metrics), plan_view.png; "
                    "empty when the embedding is.",
    )
    def clusters(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                 fused_cloud: PointCloud, embedded: dict[str, pd.DataFrame]) -> dict:
        started = step_started()
        manifest = flights.manifest(context.partition_key)
        embedding, timing = embedded[EMBEDDING], embedded[TIMING]
        if embedding.empty:
            context.add_output_metadata({"note": f"no {encoder} embedding: nothing to cluster"})
            return {"labelled": fused_cloud.select(np.zeros(0, dtype=np.intp)), "metrics": pd.DataFrame(),
                    TIMING: pd.DataFrame()}
        params = manifest.params("clusters")
        classes = fused_cloud.attrs.get("classification")
        runs = [params.for_run(method, seed) for seed in params.seeds]
        with measured() as cost:
            clustering, row = clustering_row(embedding.to_numpy(np.float32), fused_cloud.xyz, classes, runs,
                                             tuple(params.ignore_classes))
        costs = cost_row(encoder, method, len(fused_cloud), cost["seconds"], cost["peak_ram_mb"],
                         timing.iloc[0].to_dict())
        labelled = fused_cloud.with_attrs(cluster=clustering.labels)
        panels = ["cluster", "classification"] if classes is not None else ["cluster"]
        figure = plan_view_png(labelled, f"{manifest.name}: {encoder} + {method}", attributes=panels)
        metrics = metric_names({**row, **costs})
        chosen = {f"chosen.{key}": value for key, value in clustering.chosen.items() if np.isscalar(value)}
        report(context, mlflow, manifest, "clusters", started, metrics,
               artifacts={f"{name}_plan_view.png": figure, f"{name}.laz": laz_bytes(labelled)},
               extra_params={"encoder": encoder, "clusterer": method, **chosen})
        return {"labelled": labelled, "metrics": pd.DataFrame([{"encoder": encoder, "clusterer": method, **row}]),
                TIMING: pd.DataFrame([costs]), "plan_view": figure}

    return clusters


EMBEDDINGS = [embeddings_asset(encoder) for encoder in ENCODERS]
CLUSTERS = [clusters_asset(encoder, method) for encoder in ENCODERS for method in CLUSTERERS]


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["clustering_metrics"],
    ins={asset.key.path[-1]: dg.AssetIn(asset.key, metadata=TABLES_IF_MADE) for asset in CLUSTERS},
    description="One row per encoder × clusterer the flight made. clustering_metrics.parquet: points, clusters, "
                "noise %, silhouette, Davies–Bouldin, Calinski–Harabasz, ARI, NMI, mIoU (Hungarian; OA and the "
                "majority mapping too), the ARI between seeds; timing.parquet: seconds, peak RAM MB, points/s "
                "and the method's per-stage timing (tokenisation, training, embedding, clustering, total seconds).",
)
def clustering_metrics(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                       **clusters: dict[str, pd.DataFrame]) -> dict[str, pd.DataFrame]:
    started = step_started()
    manifest = flights.manifest(context.partition_key)
    made = [parts for parts in (clusters[asset.key.path[-1]] for asset in CLUSTERS)
            if parts and not parts["metrics"].empty]
    tables = {part: pd.concat([parts[part] for parts in made], ignore_index=True) if made else pd.DataFrame()
              for part in ("metrics", TIMING)}
    shown = tables["metrics"].merge(tables[TIMING], on=["encoder", "clusterer"]) if made else pd.DataFrame()
    report(context, mlflow, manifest, "clusters", started, {"rows": len(shown)},
           artifacts={"clustering_metrics.csv": shown.to_csv(index=False).encode()},
           extra_metadata={"table": dg.MetadataValue.md(shown.to_markdown(index=False, floatfmt=".3g"))})
    return {"clustering_metrics": tables["metrics"], TIMING: tables[TIMING]}


def projections_asset(encoder: str) -> dg.AssetsDefinition:
    """``projections_<encoder>``: UMAP and t-SNE of a sample of the embedding, and the figure."""
    inputs = {"embedding": dg.AssetIn(f"embeddings_{encoder}", metadata={"part": EMBEDDING}),
              **{method: dg.AssetIn(f"clusters_{encoder}_{method}", metadata={"part": "labelled"})
                 for method in CLUSTERERS}}

    @dg.asset(
        name=f"projections_{encoder}", partitions_def=FLIGHTS, code_version=CODE_VERSIONS[f"projections_{encoder}"],
        deps=[params_source_name("projections")], ins=inputs,
        description=f"UMAP and t-SNE (2D and 3D) of a seeded sample of the {encoder} embedding: views.parquet "
                    "(sample index and coordinates) and projections.png coloured by each clusterer, height, "
                    "RGB and temperature when present; empty when the embedding is.",
    )
    def projections(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                    fused_cloud: PointCloud, embedding: pd.DataFrame, **clusters: PointCloud) -> dict:
        started = step_started()
        manifest = flights.manifest(context.partition_key)
        if embedding.empty:
            context.add_output_metadata({"note": f"no {encoder} embedding: nothing to project"})
            return {"views": pd.DataFrame()}
        views = project(embedding.to_numpy(np.float32), manifest.params("projections"))
        colourings = {method: clusters[method].attrs["cluster"].astype(np.int32) for method in CLUSTERERS}
        colourings.update(cloud_colourings(fused_cloud))
        figure = projection_figure(views, colourings, f"{manifest.name}: {encoder} embedding")
        table = views_table(views)
        report(context, mlflow, manifest, "projections", started, {"sample_points": len(views.sample)},
               artifacts={f"projections_{encoder}.png": figure}, extra_params={"encoder": encoder})
        return {"views": table, "projections": figure}

    return projections


PROJECTIONS = [projections_asset(encoder) for encoder in ENCODERS]
