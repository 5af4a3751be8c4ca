"""The integration group: each modality read or reconstructed (``sensor_clouds``), registered onto
the reference (``aligned_clouds``), fused (``fused_cloud`` and one ``fused_<combination>`` per
modality combination), and the method's geometry tables (``integration_metrics``). Each asset is a
thin call into ``gaussianfusion_core``.
"""

import json

import dagster as dg
import pandas as pd

from gaussianfusion_assets.assets.common import (
    CLOUDS_ONLY,
    CODE_VERSIONS,
    FLIGHTS,
    INPUTS_SOURCE,
    WARNINGS,
    comparison_metrics,
    empty_product,
    log_progress,
    params_source_name,
    registration_metadata,
    registration_metrics,
    report,
    step_started,
)
from gaussianfusion_assets.resources import FlightsResource, MlflowTracker
from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.compare import batch_table
from gaussianfusion_core.figures import plan_view_png
from gaussianfusion_core.integrate import (
    COMBINATION_LABELS,
    COMBINATIONS,
    align_sensor_clouds,
    fuse,
    integration_batches,
    read_sensor_clouds,
    reference_modality,
    unknown_crs_warnings,
    unsupported_reason,
)


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["sensor_clouds"],
    deps=[INPUTS_SOURCE, params_source_name("sensor_clouds")],
    description="Each modality that comes as a cloud, read with every attribute, or reconstructed from its "
                "images (LAZ 1.4 per modality); for an image folder also <modality>_frames.parquet: one row "
                "per image with camera, radiometry backend, measurement parameters used and embedded, "
                "position, attitude and GPS residual, and <modality>_colmap/: the georeferenced COLMAP "
                "model of its cameras and poses.",
)
def sensor_clouds(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker) -> dict:
    started = step_started()
    manifest = flights.manifest(context.partition_key)
    sensors = read_sensor_clouds(manifest, manifest.params("sensor_clouds"), log_progress(context, "SfM"))
    tables = {f"{modality}_frames": pd.DataFrame(rows) for modality, rows in sensors.frames.items()}
    metrics = {f"{modality}_points": len(cloud) for modality, cloud in sensors.clouds.items()}
    metadata, artifacts = {}, {}
    for modality, reconstruction in sensors.reports.items():
        metrics.update({f"{modality}_registered_images": reconstruction["registered"],
                        f"{modality}_gps_residual_m": reconstruction["gps_residual_m"]})
        metadata[f"{modality}_reconstruction"] = reconstruction["message"]
        metadata[f"{modality}_matching"] = reconstruction["matching"]["reason"]
        metadata[f"{modality}_models"] = dg.MetadataValue.md(pd.DataFrame(reconstruction["models"]).to_markdown(index=False))
        if reconstruction["radiometry"]:
            metadata[f"{modality}_radiometry"] = dg.MetadataValue.json(reconstruction["radiometry"])
            metadata[f"{modality}_conversion"] = "; ".join(reconstruction["radiometry"]["conversion"])
        artifacts[f"{modality}_reconstruction.json"] = json.dumps(reconstruction, indent=2, default=str).encode()
    for name, table in tables.items():
        artifacts[f"{name}.csv"] = table.to_csv(index=False).encode()
        shown = [c for c in ("frame", "registered", "camera", "backend", "measurement_emissivity",
                             "measurement_distance", "gps_residual_m", "mean_celsius") if c in table]
        metadata[name] = dg.MetadataValue.md(table[shown].to_markdown(index=False, floatfmt=".4g"))
    approximate = any(r["radiometry"].get("approximate") for r in sensors.reports.values())
    crs_warnings = unknown_crs_warnings(manifest, sensors.clouds)
    for line in crs_warnings:
        context.log.warning(line)
    if crs_warnings:
        metadata[WARNINGS] = "\n".join(crs_warnings)
    report(context, mlflow, manifest, "sensor_clouds", started, metrics, artifacts=artifacts,
            extra_metadata=metadata, extra_params={"thermal_approximate": approximate})
    models = {f"{modality}_colmap/{name}": data for modality, files in sensors.models.items()
              for name, data in files.items()}
    return {**sensors.clouds, **tables, **models}


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["aligned_clouds"],
    deps=[params_source_name("aligned_clouds")], ins={"sensor_clouds": dg.AssetIn(metadata=CLOUDS_ONLY)},
    description="Every modality registered onto the reference (LiDAR, else RGB), each with its "
                "distance to the reference as the scalar field 'residual', and registration.json (each "
                "modality's verdict and 4 × 4 transform onto the reference). A failed registration fails "
                "the asset: no aligned product.",
)
def aligned_clouds(
    context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
    sensor_clouds: dict[str, PointCloud],
) -> dict:
    started = step_started()
    manifest = flights.manifest(context.partition_key)
    aligned, results = align_sensor_clouds(sensor_clouds, manifest.params("aligned_clouds"))
    metrics: dict[str, float] = {"reference_points": len(aligned[reference_modality(sensor_clouds)])}
    diagnostics = {}
    for modality, result in results.items():
        diagnostics[modality] = result.as_dict()
        metrics.update(registration_metrics(modality, diagnostics[modality]))
        if result.verdict == "degenerate":
            context.log.warning(f"{modality}: {result.reason}")
    registration = json.dumps(diagnostics, indent=2).encode()
    report(context, mlflow, manifest, "aligned_clouds", started, metrics,
            artifacts={"registration.json": registration},
            extra_metadata={"reference": reference_modality(sensor_clouds), **registration_metadata(diagnostics)})
    return {**aligned, "registration.json": registration}


def _fused_report(context, mlflow, manifest, started, fused: PointCloud, title: str) -> None:
    confidence = fused.attrs["confidence"]
    report(context, mlflow, manifest, "fused_cloud", started, {
        "points": len(fused),
        "mean_confidence": float(confidence.mean()),
        "unassigned_percent": float(100 * (confidence == 0).mean()),
    }, artifacts={f"{context.asset_key.path[-1]}_plan_view.png": plan_view_png(fused, f"{manifest.name}: {title}")},
        extra_metadata={"attributes": ", ".join(sorted(fused.attrs))})


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["fused_cloud"],
    deps=[INPUTS_SOURCE, params_source_name("fused_cloud")], ins={"aligned_clouds": dg.AssetIn(metadata=CLOUDS_ONLY)},
    description="Every modality of the flight fused: the reference cloud with the other aligned clouds' "
                "attributes and the flight's raster bands moved onto it, plus per-point confidence and "
                "source modality. The input of the later stages.",
)
def fused_cloud(
    context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
    aligned_clouds: dict[str, PointCloud],
) -> PointCloud:
    started = step_started()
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
        deps=[INPUTS_SOURCE, params_source_name("fused_cloud")], ins={"aligned_clouds": dg.AssetIn(metadata=CLOUDS_ONLY)},
        description=f"The {label} integration: {' + '.join(modalities)} fused onto the reference among them "
                    "(same attributes as fused_cloud); an empty cloud when the flight lacks one of them.",
    )
    def fused_combination(
        context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
        aligned_clouds: dict[str, PointCloud],
    ) -> PointCloud:
        started = step_started()
        manifest = flights.manifest(context.partition_key)
        reason = unsupported_reason(manifest, modalities)
        if reason is not None:
            return empty_product(context, mlflow, manifest, "fused_cloud", started, aligned_clouds,
                                  {"points": 0}, f"{label} not made: {reason}")
        fused = fuse(manifest, aligned_clouds, manifest.params("fused_cloud"), modalities)
        _fused_report(context, mlflow, manifest, started, fused, f"{label} integration")
        return fused

    return fused_combination


FUSED_COMBINATIONS = [fused_combination_asset(combination) for combination in COMBINATIONS]


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["integration_metrics"],
    deps=[params_source_name("integration_metrics")],
    ins={"sensor_clouds": dg.AssetIn(metadata=CLOUDS_ONLY), "aligned_clouds": dg.AssetIn(metadata=CLOUDS_ONLY)},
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
    started = step_started()
    manifest = flights.manifest(context.partition_key)
    made = {"rgb_thermal": fused_rgb_thermal, "rgb_lidar": fused_rgb_lidar, "thermal_lidar": fused_thermal_lidar,
            "rgb_thermal_lidar": fused_rgb_thermal_lidar}
    integrations = {COMBINATION_LABELS[name]: cloud for name, cloud in made.items() if len(cloud)} \
        or {"fused": fused_cloud}
    clouds, rows = integration_batches(sensor_clouds, aligned_clouds, integrations)
    table = batch_table(clouds, [(first, second) for _, first, second in rows],
                        manifest.params("integration_metrics").fscore_threshold)
    table["batch"] = [batch for batch, _, _ in rows]
    report(context, mlflow, manifest, "integration_metrics", started, comparison_metrics(table),
            artifacts={"integration_metrics.csv": table.to_csv(index=False).encode()},
            extra_metadata={"table": dg.MetadataValue.md(table.to_markdown(index=False, floatfmt=".4g"))})
    return table
