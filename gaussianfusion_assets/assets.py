"""The flight's asset graph, partitioned by flight.

``flight_inputs`` (observed: hash of the manifest's inputs and the input files' bytes) and one
``<stage>_params`` source per stage (observed: hash of that stage's parameters) feed
``sensor_clouds`` → ``aligned_clouds`` → ``fused_cloud`` and one ``fused_<combination>`` per
modality combination → ``integration_metrics``, with ``change_distances`` beside them. Because each
stage depends only on its own parameter source, changing one stage's parameter makes that stage
and what is downstream of it stale, and nothing upstream. Each asset is a thin call into ``gaussianfusion_core``.
"""


import hashlib
import json
import time
import warnings
from pathlib import Path

import dagster as dg
import numpy as np
import pandas as pd

from gaussianfusion_assets.resources import FlightsResource, MlflowTracker, params_json
from gaussianfusion_assets.measure import measured
from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.cluster import CLUSTERERS, clustering_row
from gaussianfusion_core.features import ENCODERS, embed
from gaussianfusion_core.project import project, projection_figure
from gaussianfusion_core.compare import batch_table
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.figures import plan_view_png
from gaussianfusion_core.flight import (
    MANIFEST_NAME,
    STAGE_PARAMS,
    FlightManifest,
    inputs_fingerprint,
    load_manifest,
    stage_fingerprint,
)
from gaussianfusion_core.integrate import (
    COMBINATION_LABELS,
    COMBINATIONS,
    align_sensor_clouds,
    change_against_previous_epoch,
    fuse,
    integration_batches,
    read_sensor_clouds,
    reference_modality,
    unsupported_reason,
)

warnings.filterwarnings("ignore", message="Function `observable_source_asset` is currently in beta")

FLIGHTS = dg.DynamicPartitionsDefinition(name="flights")
INPUTS_SOURCE = "flight_inputs"
#: Bumped with issue 9 (DJI radiometry through DJI's SDK) from sensor_clouds down: the thermal
#: cloud's °C and τ, every fused product and metric, and the clustering of the thermal flight change.
CODE_VERSIONS = {"sensor_clouds": "3", "aligned_clouds": "3", "change_distances": "2", "fused_cloud": "5",
                 **{f"fused_{combination}": "3" for combination in COMBINATIONS}, "integration_metrics": "4",
                 **{f"embeddings_{encoder}": "2" for encoder in ENCODERS},
                 **{f"clusters_{encoder}_{method}": "2" for encoder in ENCODERS for method in CLUSTERERS},
                 "clustering_metrics": "2", **{f"projections_{encoder}": "2" for encoder in ENCODERS}}
#: An input that takes only the clouds of a product that also holds tables (sensor_clouds' frames).
CLOUDS_ONLY = {"kind": "cloud"}


def params_source_name(stage: str) -> str:
    return f"{stage}_params"


def observed_versions(flights_root: str | Path, flight_id: str) -> dict[str, str]:
    """Data version of every source asset for one flight: inputs and each stage's parameters.

    A manifest that cannot be read gets versions derived from its bytes, so that the assets run
    again and fail with the manifest's error rather than silently keeping old products.
    """
    try:
        manifest = load_manifest(Path(flights_root) / flight_id)
    except InputError:
        path = Path(flights_root) / flight_id / MANIFEST_NAME
        broken = "invalid-" + hashlib.sha256(path.read_bytes() if path.is_file() else b"missing").hexdigest()
        return {name: broken for name in [INPUTS_SOURCE, *map(params_source_name, STAGE_PARAMS)]}
    versions = {INPUTS_SOURCE: inputs_fingerprint(manifest)}
    versions.update({params_source_name(stage): stage_fingerprint(manifest, stage) for stage in STAGE_PARAMS})
    return versions


def _observe(source: str):
    def observe(context: dg.OpExecutionContext, flights: FlightsResource) -> dg.DataVersionsByPartition:
        flight_ids = context.instance.get_dynamic_partitions(FLIGHTS.name)
        return dg.DataVersionsByPartition(
            {flight: observed_versions(flights.flights_root, flight)[source] for flight in flight_ids})

    return observe


flight_inputs = dg.observable_source_asset(
    name=INPUTS_SOURCE, partitions_def=FLIGHTS, group_name="flight_sources",
    description="A flight's input files and the manifest tables naming them (data version: SHA-256).",
)(_observe(INPUTS_SOURCE))

STAGE_PARAM_SOURCES = [
    dg.observable_source_asset(
        name=params_source_name(stage), partitions_def=FLIGHTS, group_name="flight_sources",
        description=f"The [{stage}] table of the flight manifest, defaults filled in.",
    )(_observe(params_source_name(stage)))
    for stage in STAGE_PARAMS
]


def _report(
    context: dg.AssetExecutionContext,
    mlflow: MlflowTracker,
    manifest: FlightManifest,
    stage: str,
    started: float,
    metrics: dict[str, float],
    artifacts: dict[str, bytes] | None = None,
    extra_metadata: dict | None = None,
    extra_params: dict | None = None,
) -> None:
    """Dagster metadata and one MLflow run (named after the asset) for a finished stage."""
    asset = context.asset_key.path[-1]
    seconds = time.perf_counter() - started
    metrics = {**metrics, "seconds": seconds}
    context.add_output_metadata({**metrics, **(extra_metadata or {})})
    settings = manifest.settings(stage)
    params = _flat(stage, settings)
    params["inputs_fingerprint"] = inputs_fingerprint(manifest)[:16]
    params.update(extra_params or {})
    mlflow.log_run(
        manifest.flight_id, asset, params, metrics,
        tags={"code_version": CODE_VERSIONS[asset], "dagster_run_id": context.run.run_id},
        artifacts={f"{stage}_params.json": params_json(settings), **(artifacts or {})},
    )


def _flat(prefix: str, settings: dict) -> dict:
    """``{prefix.key: value}``, sub-tables flattened (``sensor_clouds.thermal.emissivity``)."""
    flat = {}
    for key, value in settings.items():
        flat.update(_flat(f"{prefix}.{key}", value) if isinstance(value, dict) else {f"{prefix}.{key}": value})
    return flat


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["sensor_clouds"], group_name="integration",
    deps=[flight_inputs, params_source_name("sensor_clouds")],
    description="Each modality that comes as a cloud, read with every attribute, or reconstructed from its "
                "images (LAZ 1.4 per modality); for an image folder also <modality>_frames.parquet: one row "
                "per image with camera, radiometry backend, measurement parameters used and embedded, "
                "position, attitude and GPS residual.",
)
def sensor_clouds(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker) -> dict:
    started = time.perf_counter()
    manifest = flights.manifest(context.partition_key)
    sensors = read_sensor_clouds(manifest, manifest.params("sensor_clouds"))
    tables = {f"{modality}_frames": pd.DataFrame(rows) for modality, rows in sensors.frames.items()}
    metrics = {f"{modality}_points": len(cloud) for modality, cloud in sensors.clouds.items()}
    metadata, artifacts = {}, {}
    for modality, report in sensors.reports.items():
        metrics.update({f"{modality}_registered_images": report["registered"],
                        f"{modality}_gps_residual_m": report["gps_residual_m"]})
        metadata[f"{modality}_reconstruction"] = report["message"]
        if report["radiometry"]:
            metadata[f"{modality}_radiometry"] = dg.MetadataValue.json(report["radiometry"])
            metadata[f"{modality}_conversion"] = "; ".join(report["radiometry"]["conversion"])
        artifacts[f"{modality}_reconstruction.json"] = json.dumps(report, indent=2, default=str).encode()
    for name, table in tables.items():
        artifacts[f"{name}.csv"] = table.to_csv(index=False).encode()
        shown = [c for c in ("frame", "registered", "camera", "backend", "measurement_emissivity",
                             "measurement_distance", "gps_residual_m", "mean_celsius") if c in table]
        metadata[name] = dg.MetadataValue.md(table[shown].to_markdown(index=False, floatfmt=".4g"))
    approximate = any(report["radiometry"].get("approximate") for report in sensors.reports.values())
    _report(context, mlflow, manifest, "sensor_clouds", started, metrics, artifacts=artifacts,
            extra_metadata=metadata, extra_params={"thermal_approximate": approximate})
    return {**sensors.clouds, **tables}


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["aligned_clouds"], group_name="integration",
    deps=[params_source_name("aligned_clouds")], ins={"sensor_clouds": dg.AssetIn(metadata=CLOUDS_ONLY)},
    description="Every modality registered onto the reference (LiDAR, else RGB), each with its "
                "distance to the reference as the scalar field 'residual'. A failed registration fails "
                "the asset: no aligned product.",
)
def aligned_clouds(
    context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
    sensor_clouds: dict[str, PointCloud],
) -> dict[str, PointCloud]:
    started = time.perf_counter()
    manifest = flights.manifest(context.partition_key)
    aligned, results = align_sensor_clouds(sensor_clouds, manifest.params("aligned_clouds"))
    metrics: dict[str, float] = {"reference_points": len(aligned[reference_modality(sensor_clouds)])}
    diagnostics = {}
    for modality, result in results.items():
        metrics.update({f"{modality}_fitness": result.fitness, f"{modality}_inlier_rmse": result.inlier_rmse,
                        f"{modality}_rotation_degrees": result.rotation_degrees,
                        f"{modality}_conditioning": result.conditioning,
                        **{f"{modality}_residual_{k}": v for k, v in result.residual_percentiles.items()}})
        diagnostics[modality] = result.as_dict()
        if result.verdict == "degenerate":
            context.log.warning(f"{modality}: {result.reason}")
    _report(context, mlflow, manifest, "aligned_clouds", started, metrics,
            artifacts={"registration.json": json.dumps(diagnostics, indent=2).encode()},
            extra_metadata={"reference": reference_modality(sensor_clouds),
                            **{f"{m}_verdict": f"{r.verdict}: {r.reason}" for m, r in results.items()},
                            **{f"{m}_transform": dg.MetadataValue.json(r.transform.tolist())
                               for m, r in results.items()}})
    return aligned


def _empty_product(context, mlflow, manifest, stage: str, started: float, aligned_clouds: dict[str, PointCloud],
                   metrics: dict[str, float], note: str) -> PointCloud:
    """An empty cloud (the reference's CRS and layout) for a product the flight cannot make, with
    the reason as the ``note`` of its metadata."""
    _report(context, mlflow, manifest, stage, started, metrics, extra_metadata={"note": note})
    reference = aligned_clouds[reference_modality(aligned_clouds)]
    return reference.select(np.zeros(0, dtype=np.intp))


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["change_distances"], group_name="change",
    deps=[flight_inputs, params_source_name("change_distances")],
    description="M3C2 distances of the LiDAR against its previous epoch at core points (distance, "
                "uncertainty, significant, std_dev1/2, count1/2); an empty cloud when the flight has "
                "no previous epoch.",
)
def change_distances(
    context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
    aligned_clouds: dict[str, PointCloud],
) -> PointCloud:
    started = time.perf_counter()
    manifest = flights.manifest(context.partition_key)
    change = change_against_previous_epoch(manifest, aligned_clouds, manifest.params("change_distances"))
    if change is None:
        return _empty_product(context, mlflow, manifest, "change_distances", started, aligned_clouds,
                              {"core_points": 0}, "no previous epoch in the manifest")
    distance = change.attrs["distance"]
    _report(context, mlflow, manifest, "change_distances", started, {
        "core_points": len(change),
        "significant_points": int(change.attrs["significant"].sum()),
        "median_distance": float(np.nanmedian(distance)),
        "mean_uncertainty": float(np.nanmean(change.attrs["uncertainty"])),
        "undefined_points": int(np.isnan(distance).sum()),
    })
    return change


def _fused_report(context, mlflow, manifest, started, fused: PointCloud, title: str) -> None:
    confidence = fused.attrs["confidence"]
    _report(context, mlflow, manifest, "fused_cloud", started, {
        "points": len(fused),
        "mean_confidence": float(confidence.mean()),
        "unassigned_percent": float(100 * (confidence == 0).mean()),
    }, artifacts={f"{context.asset_key.path[-1]}_plan_view.png": plan_view_png(fused, f"{manifest.name}: {title}")},
        extra_metadata={"attributes": ", ".join(sorted(fused.attrs))})


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["fused_cloud"], group_name="integration",
    deps=[flight_inputs, params_source_name("fused_cloud")],
    description="Every modality of the flight fused: the reference cloud with the other aligned clouds' "
                "attributes and the flight's raster bands moved onto it, plus per-point confidence and "
                "source modality. The input of the later stages.",
)
def fused_cloud(
    context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
    aligned_clouds: dict[str, PointCloud],
) -> PointCloud:
    started = time.perf_counter()
    manifest = flights.manifest(context.partition_key)
    fused = fuse(manifest, aligned_clouds, manifest.params("fused_cloud"))
    _fused_report(context, mlflow, manifest, started, fused, "fused cloud")
    return fused


def fused_combination_asset(combination: str) -> dg.AssetsDefinition:
    """The fusion of one modality combination (e.g. ``fused_rgb_lidar``, RGB–L) as an asset: an
    empty cloud, said so in its metadata, when the flight lacks one of the modalities."""
    modalities, label = COMBINATIONS[combination], COMBINATION_LABELS[combination]

    @dg.asset(
        name=f"fused_{combination}", partitions_def=FLIGHTS, code_version=CODE_VERSIONS[f"fused_{combination}"],
        group_name="integration", deps=[flight_inputs, params_source_name("fused_cloud")],
        description=f"The {label} integration: {' + '.join(modalities)} fused onto the reference among them "
                    "(same attributes as fused_cloud); an empty cloud when the flight lacks one of them.",
    )
    def fused_combination(
        context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
        aligned_clouds: dict[str, PointCloud],
    ) -> PointCloud:
        started = time.perf_counter()
        manifest = flights.manifest(context.partition_key)
        reason = unsupported_reason(manifest, modalities)
        if reason is not None:
            return _empty_product(context, mlflow, manifest, "fused_cloud", started, aligned_clouds,
                                  {"points": 0}, f"{label} not made: {reason}")
        fused = fuse(manifest, aligned_clouds, manifest.params("fused_cloud"), modalities)
        _fused_report(context, mlflow, manifest, started, fused, f"{label} integration")
        return fused

    return fused_combination


FUSED_COMBINATIONS = [fused_combination_asset(combination) for combination in COMBINATIONS]


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["integration_metrics"], group_name="integration",
    deps=[params_source_name("integration_metrics")], ins={"sensor_clouds": dg.AssetIn(metadata=CLOUDS_ONLY)},
    description="The method's tables (cloud 1, cloud 2, RMSE, Chamfer, Hausdorff, points, percentiles, "
                "F-score, batch): registration (each modality before/after vs the reference), pairwise "
                "(sensor clouds vs each other and vs each integration) and compound (RGB-T-L vs each pair).",
)
def integration_metrics(
    context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
    sensor_clouds: dict[str, PointCloud], aligned_clouds: dict[str, PointCloud], fused_cloud: PointCloud,
    fused_rgb_thermal: PointCloud, fused_rgb_lidar: PointCloud, fused_thermal_lidar: PointCloud,
    fused_rgb_thermal_lidar: PointCloud,
):
    started = time.perf_counter()
    manifest = flights.manifest(context.partition_key)
    made = {"rgb_thermal": fused_rgb_thermal, "rgb_lidar": fused_rgb_lidar, "thermal_lidar": fused_thermal_lidar,
            "rgb_thermal_lidar": fused_rgb_thermal_lidar}
    integrations = {COMBINATION_LABELS[name]: cloud for name, cloud in made.items() if len(cloud)} \
        or {"fused": fused_cloud}
    clouds, rows = integration_batches(sensor_clouds, aligned_clouds, integrations)
    table = batch_table(clouds, [(first, second) for _, first, second in rows],
                        manifest.params("integration_metrics").fscore_threshold)
    table["batch"] = [batch for batch, _, _ in rows]
    metrics = {}
    for row in table.itertuples():
        key = f"{row[1]}_vs_{row[2]}".replace(" ", "_")
        metrics.update({f"rmse_{key}": row.RMSE, f"chamfer_{key}": row.Chamfer,
                        f"hausdorff_{key}": row.Hausdorff})
    _report(context, mlflow, manifest, "integration_metrics", started, metrics,
            artifacts={"integration_metrics.csv": table.to_csv(index=False).encode()},
            extra_metadata={"table": dg.MetadataValue.md(table.to_markdown(index=False, floatfmt=".4g"))})
    return table


def embeddings_asset(encoder: str) -> dg.AssetsDefinition:
    """``embeddings_<encoder>``: the fused cloud's per-point embedding, one row per point."""

    @dg.asset(
        name=f"embeddings_{encoder}", partitions_def=FLIGHTS, code_version=CODE_VERSIONS[f"embeddings_{encoder}"],
        group_name="clustering", deps=[params_source_name("embeddings")],
        description=f"The {encoder} embedding of every point of fused_cloud (standardised per modality group; "
                    "one column per feature) → Parquet.",
    )
    def embeddings(
        context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker, fused_cloud: PointCloud,
    ):
        started = time.perf_counter()
        manifest = flights.manifest(context.partition_key)
        embedding = embed(fused_cloud, encoder, manifest.params("embeddings"))
        _report(context, mlflow, manifest, "embeddings", started,
                {"points": len(fused_cloud), "dimensions": embedding.values.shape[1]},
                extra_metadata={"columns": ", ".join(f"{g}/{n}" for g, n in zip(embedding.groups, embedding.names))},
                extra_params={"encoder": encoder})
        return pd.DataFrame(embedding.values, columns=list(embedding.names))

    return embeddings


def clusters_asset(encoder: str, method: str) -> dg.AssetsDefinition:
    """``clusters_<encoder>_<clusterer>``: labels of every point (the first seed's) written into the
    fused cloud's ``cluster`` field, the metrics row, a plan view by cluster."""
    name = f"clusters_{encoder}_{method}"

    @dg.asset(
        name=name, partitions_def=FLIGHTS, code_version=CODE_VERSIONS[name], group_name="clustering",
        deps=[params_source_name("clusters")],
        ins={"embedding": dg.AssetIn(f"embeddings_{encoder}")},
        description=f"{method} on the {encoder} embedding, once per seed: labelled.laz (the fused cloud with "
                    "'cluster', −1 noise), metrics.parquet (one row of clustering_metrics), plan_view.png.",
    )
    def clusters(
        context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
        fused_cloud: PointCloud, embedding: pd.DataFrame,
    ) -> dict:
        started = time.perf_counter()
        manifest = flights.manifest(context.partition_key)
        params = manifest.params("clusters")
        classes = fused_cloud.attrs.get("classification")
        runs = [params.for_run(method, seed) for seed in params.seeds]
        with measured() as cost:
            clustering, row = clustering_row(embedding.to_numpy(np.float32), fused_cloud.xyz, classes, runs,
                                             tuple(params.ignore_classes))
        row = {"encoder": encoder, "clusterer": method, **row, "seconds": cost["seconds"],
               "peak RAM MB": cost["peak_ram_mb"], "points/s": len(fused_cloud) / max(cost["seconds"], 1e-9)}
        labelled = fused_cloud.with_attrs(cluster=clustering.labels)
        panels = ["cluster", "classification"] if classes is not None else ["cluster"]
        figure = plan_view_png(labelled, f"{manifest.name}: {encoder} + {method}", attributes=panels)
        metrics = {key.replace(" ", "_").replace("%", "percent").replace("/", "_per_"): float(value)
                   for key, value in row.items() if isinstance(value, (int, float, np.floating, np.integer))}
        chosen = {f"chosen.{key}": value for key, value in clustering.chosen.items() if np.isscalar(value)}
        _report(context, mlflow, manifest, "clusters", started, metrics,
                artifacts={f"{name}_plan_view.png": figure, f"{name}.laz": laz_bytes(labelled)},
                extra_params={"encoder": encoder, "clusterer": method, **chosen})
        return {"labelled": labelled, "metrics": pd.DataFrame([row]), "plan_view": figure}

    return clusters


def laz_bytes(cloud: PointCloud) -> bytes:
    """The cloud as LAZ 1.4 bytes (an MLflow artifact)."""
    import tempfile

    from gaussianfusion_core.io import write_las

    with tempfile.TemporaryDirectory() as folder:
        return write_las(cloud, Path(folder) / "cloud.laz", las14=True).read_bytes()


EMBEDDINGS = [embeddings_asset(encoder) for encoder in ENCODERS]
CLUSTERS = [clusters_asset(encoder, method) for encoder in ENCODERS for method in CLUSTERERS]


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["clustering_metrics"], group_name="clustering",
    ins={asset.key.path[-1]: dg.AssetIn(asset.key, metadata={"part": "metrics"}) for asset in CLUSTERS},
    description="One row per encoder × clusterer: points, clusters, noise %, silhouette, Davies–Bouldin, "
                "Calinski–Harabasz, ARI, NMI, mIoU (Hungarian; OA and the majority mapping too), seconds, peak RAM "
                "MB, points/s, and the ARI between seeds.",
)
def clustering_metrics(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                       **clusters: pd.DataFrame) -> pd.DataFrame:
    started = time.perf_counter()
    manifest = flights.manifest(context.partition_key)
    table = pd.concat([clusters[asset.key.path[-1]] for asset in CLUSTERS], ignore_index=True)
    _report(context, mlflow, manifest, "clusters", started, {"rows": len(table)},
            artifacts={"clustering_metrics.csv": table.to_csv(index=False).encode()},
            extra_metadata={"table": dg.MetadataValue.md(table.to_markdown(index=False, floatfmt=".3g"))})
    return table


def projections_asset(encoder: str) -> dg.AssetsDefinition:
    """``projections_<encoder>``: UMAP and t-SNE of a sample of the embedding, and the figure."""
    inputs = {"embedding": dg.AssetIn(f"embeddings_{encoder}"),
              **{method: dg.AssetIn(f"clusters_{encoder}_{method}", metadata={"part": "labelled"})
                 for method in CLUSTERERS}}

    @dg.asset(
        name=f"projections_{encoder}", partitions_def=FLIGHTS, code_version=CODE_VERSIONS[f"projections_{encoder}"],
        group_name="clustering", deps=[params_source_name("projections")], ins=inputs,
        description=f"UMAP and t-SNE (2D and 3D) of a seeded sample of the {encoder} embedding: views.parquet "
                    "(sample index and coordinates) and projections.png coloured by each clusterer, height, "
                    "RGB and temperature when present.",
    )
    def projections(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                    fused_cloud: PointCloud, embedding: pd.DataFrame, **clusters: PointCloud) -> dict:
        started = time.perf_counter()
        manifest = flights.manifest(context.partition_key)
        views = project(embedding.to_numpy(np.float32), manifest.params("projections"))
        colourings = {method: clusters[method].attrs["cluster"].astype(np.int32) for method in CLUSTERERS}
        colourings["height"] = fused_cloud.xyz[:, 2] + fused_cloud.origin[2]
        if all(band in fused_cloud.attrs for band in ("red", "green", "blue")):
            colourings["RGB"] = np.column_stack([fused_cloud.attrs[band] for band in ("red", "green", "blue")])
        if "temperature" in fused_cloud.attrs:
            colourings["temperature"] = fused_cloud.attrs["temperature"]
        figure = projection_figure(views, colourings, f"{manifest.name}: {encoder} embedding")
        table = pd.DataFrame({"point": views.sample})
        for view, coordinates in views.views.items():
            for axis in range(coordinates.shape[1]):
                table[f"{view}_{axis}"] = coordinates[:, axis]
        _report(context, mlflow, manifest, "projections", started, {"sample_points": len(views.sample)},
                artifacts={f"projections_{encoder}.png": figure}, extra_params={"encoder": encoder})
        return {"views": table, "projections": figure}

    return projections


PROJECTIONS = [projections_asset(encoder) for encoder in ENCODERS]
SOURCE_ASSETS = [flight_inputs, *STAGE_PARAM_SOURCES]
FLIGHT_ASSETS = [sensor_clouds, aligned_clouds, change_distances, fused_cloud, *FUSED_COMBINATIONS,
                 integration_metrics, *EMBEDDINGS, *CLUSTERS, clustering_metrics, *PROJECTIONS]
ALL_ASSETS = [*SOURCE_ASSETS, *FLIGHT_ASSETS]
