"""What every asset group shares: the flight partitions, the code versions, the observed sources
(a flight's inputs, each stage's parameters, each learned encoder's parameters), and ``report``,
the one helper that owns the timing, the Dagster metadata and the MLflow run of a finished step.
"""

import hashlib
import time
import warnings
from pathlib import Path

import dagster as dg
import numpy as np

from gaussianfusion_assets.io_manager import MLFLOW_RUN_ID
from gaussianfusion_assets.measure import peak_rss_mb, reset_peak
from gaussianfusion_assets.resources import FlightsResource, MlflowTracker, params_json
from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.cluster import CLUSTERERS
from gaussianfusion_core.encoders import ENCODERS, LEARNED
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.features import DESCRIPTORS
from gaussianfusion_core.flight import (
    MANIFEST_NAME,
    STAGE_PARAMS,
    FlightManifest,
    encoder_fingerprint,
    inputs_fingerprint,
    load_manifest,
    stage_fingerprint,
)
from gaussianfusion_core.integrate import COMBINATION_LABELS, COMBINATIONS, reference_modality, unsupported_reason
from gaussianfusion_core.tiled_transfer import second_modalities

warnings.filterwarnings("ignore", message="Function `observable_source_asset` is currently in beta")

FLIGHTS = dg.DynamicPartitionsDefinition(name="flights")
INPUTS_SOURCE = "flight_inputs"
#: The tiled group's assets (``assets.tiled``), which a flight makes only with ``[tiles] size`` > 0.
#: The modality combinations fused tile by tile: those with the LiDAR on the LiDAR's tiles, RGB–T on its
#: reference cloud's own tiles (``tiled_transfer.fusion_reference``), moved into the LiDAR's frame.
TILED_COMBINATIONS = tuple(COMBINATIONS)
TILED_CHAIN = ("lidar_tiles", "aligned_cloud_tiles", "tiled_integration_metrics", "fused_tiles",
               *(f"fused_{combination}_tiles" for combination in TILED_COMBINATIONS), "tiled_splats", "prepared_tiles",
               *(f"tiled_encoder_{name}" for name in LEARNED), *(f"tiled_embeddings_{encoder}" for encoder in ENCODERS),
               *(f"tiled_clusters_{encoder}_{method}" for encoder in ENCODERS for method in CLUSTERERS),
               "labelled_tiles", "tiled_clustering_metrics", *(f"tiled_projections_{encoder}" for encoder in ENCODERS),
               "previous_epoch_tiles", "tiled_change_distances", "tiled_orthomosaic", "tiled_renders",
               "tiled_splats_optimised", "tiled_render_metrics")
#: The tiled group's assets that need a second modality from images (its cameras and frames).
TILED_FROM_IMAGES = ("tiled_renders", "tiled_splats_optimised", "tiled_render_metrics")
#: Bumped with issue 9 (DJI radiometry through DJI's SDK) from sensor_clouds down; with issue 10
#: (learned encoders) the clustering products gained the stage timings and the encoder registry;
#: then the encoders' faster layers (encoder 2) and the clusterers' own parameter tables and PCA
#: reduction of wide embeddings (clusters 4); with issue 11 (splats) a thermal SfM cloud no longer
#: carries COLMAP's grey point colours as RGB (sensor_clouds 4), then matching chosen from the image
#: set, relaxed mapping and the georeferenced COLMAP model kept (sensor_clouds 5); registration.json
#: in aligned_clouds' product (4), so the splat assets move a registered modality's cameras with it (renders
#: 3, splats_optimised 2, render_metrics 2). Issue 12 (trust): Chamfer as the method's sum
#: (integration_metrics 5); M3C2 cores with < 2 points on a side undefined, not insignificant (change_distances 3).
#: Reproducible bytes: run measures in timing parts only (encoder_* 3, learned embeddings 5, clusters 5,
#: clustering_metrics 5, splats_optimised 3); SPZ without a gzip time stamp (splats 2); fine alignment
#: with fixed-order sums (aligned_clouds 5). Issue 13: the plan views name the ASPRS classes (clusters 6);
#: t-SNE in 3D only when [projections] views asks for it (projections 4); torch on one thread on any
#: machine (encoder_* 4, learned embeddings 6, renders 4, splats_optimised 4); k-means on one OpenMP
#: thread, K chosen by silhouettes on 2,000 points, plan views drawn as rasters (clusters 7); both UMAP
#: views from one exact neighbour graph (projections 5). Issue 14: the tiled group's assets (1), fused_tiles among them;
#: then a second cloud's transfer tile by tile (fused_tiles 2), and the plan views' sample in the file's order
#: (lidar_tiles 2, tiled_clusters 2); the learned encoders tile by tile (tiled_encoder_*, their
#: tiled_embeddings_* and tiled_clusters_*: 1); M3C2 tile by tile (previous_epoch_tiles, tiled_change_distances: 1); the splats' nadir render window by window (tiled_orthomosaic: 1); a second modality's images reconstructed whole and
#: tiled, its record naming the reconstruction (aligned_cloud_tiles 2), and the tiled splats seen through its cameras
#: (tiled_renders: 1); the splats fitted to its frames tile by tile and scored on those held out
#: (tiled_splats_optimised, tiled_render_metrics: 1), the registration's metrics tile by tile
#: (tiled_integration_metrics: 1) and a tiled section in the report (report 2), the frames' mean colour summed in float64
#: (splats_optimised 5, render_metrics 3, tiled_renders 2); the tiled clusterings scored and projected
#: (tiled_clustering_metrics, tiled_projections_*: 1), their embeddings' and clusterings' run measures
#: kept (tiled_embeddings_* 2, tiled_clusters_* 3), a seeded sample of the fused and labelled tiles kept
#: for the report's 3D view (fused_tiles 3, labelled_tiles 2, report 3); the combinations with the LiDAR
#: fused tile by tile (fused_<combination>_tiles: 1); the ARI between the [clusters] seeds of a tiled
#: clustering (tiled_clusters_* 4, tiled_clustering_metrics 2); the splats of the fused tiles' sample
#: kept for the report's 3D view (tiled_splats 2, report 4); a registered cloud's normals turned with it
#: (aligned_clouds 6); RGB-T fused in tiles, every tiled fusion's record naming its reference (fused_tiles 4,
#: fused_<combination>_tiles 2); each registered cloud's seeded sample with its residuals, shown in the
#: report's tiled section and 3D view (tiled_integration_metrics 2, report 5); every product of LAZ tiles
#: also one COPC file (fused_tiles 5, fused_<combination>_tiles 3, labelled_tiles 3, tiled_change_distances 2).
CODE_VERSIONS = {"sensor_clouds": "5", "aligned_clouds": "6", "change_distances": "3", "fused_cloud": "5",
                 **{f"fused_{combination}": "3" for combination in COMBINATIONS}, "integration_metrics": "5",
                 **{f"encoder_{name}": "4" for name in LEARNED},
                 **{f"embeddings_{encoder}": "6" if encoder in LEARNED else "3" for encoder in ENCODERS},
                 **{f"clusters_{encoder}_{method}": "7" for encoder in ENCODERS for method in CLUSTERERS},
                 "clustering_metrics": "5", **{f"projections_{encoder}": "5" for encoder in ENCODERS},
                 "splats": "2", "renders": "4", "splats_optimised": "5", "render_metrics": "3", "report": "5",
                 **{asset: "1" for asset in TILED_CHAIN}, "lidar_tiles": "2", "aligned_cloud_tiles": "2",
                 "tiled_change_distances": "2",
                 "tiled_integration_metrics": "2",
                 "fused_tiles": "5", **{f"fused_{combination}_tiles": "3" for combination in TILED_COMBINATIONS},
                 "labelled_tiles": "3", "tiled_renders": "2", "tiled_clustering_metrics": "2",
                 "tiled_splats": "2",
                 **{f"tiled_embeddings_{encoder}": "2" for encoder in ENCODERS},
                 **{f"tiled_clusters_{encoder}_{method}": "4" for encoder in ENCODERS for method in CLUSTERERS}}
#: The tiled group's encoders: the descriptors, then the learned encoders (trained on the tiled fused cloud).
TILED_ENCODERS = tuple(ENCODERS)
#: The metadata key of what a user should know about a product that is not an error (one line each):
#: the command line prints them after its summary.
WARNINGS = "warnings"
#: An input that takes only the clouds of a product that also holds tables (sensor_clouds' frames).
CLOUDS_ONLY = {"kind": "cloud"}
#: An input that takes only the byte files of a product (sensor_clouds' COLMAP models, aligned_clouds'
#: registration.json).
FILES_ONLY = {"kind": "files"}
#: An input that takes only the tables of a product (clusters' metrics and timing, not its cloud),
#: or an empty dict from an asset the flight does not make (``assets_not_made``).
TABLES_IF_MADE = {"kind": "tables", "if_made": True}
#: The data version of an asset a flight does not make (recorded as its materialization, so that
#: what reads it reruns once when it stops being made).
NOT_MADE_VERSION = "not-made"
#: The learned encoder each asset of an encoder's chain belongs to: ``encoder_<name>``,
#: ``embeddings_<name>``, ``clusters_<name>_<clusterer>`` and ``projections_<name>``.
ENCODER_CHAINS = {asset: name for name in LEARNED for asset in (
    f"encoder_{name}", f"embeddings_{name}", *(f"clusters_{name}_{method}" for method in CLUSTERERS),
    f"projections_{name}")}


def comparison_metrics(table) -> dict[str, float]:
    """MLflow metrics of a "cloud 1 vs cloud 2" table (``compare.batch_table``'s columns): RMSE,
    Chamfer and Hausdorff per row, named ``<metric>_<cloud 1>_vs_<cloud 2>``."""
    metrics = {}
    for row in table.to_dict("records"):
        key = f"{row['cloud 1']}_vs_{row['cloud 2']}".replace(" ", "_")
        metrics.update({f"rmse_{key}": row["RMSE"], f"chamfer_{key}": row["Chamfer"],
                        f"hausdorff_{key}": row["Hausdorff"]})
    return metrics


def params_source_name(stage: str) -> str:
    return f"{stage}_params"


def encoder_source_name(name: str) -> str:
    """The observed source of one learned encoder's settings (``encoder_pointnet_params``)."""
    return params_source_name(f"encoder_{name}")


SOURCE_NAMES = [INPUTS_SOURCE, *map(params_source_name, STAGE_PARAMS), *map(encoder_source_name, LEARNED)]


def observed_versions(flights_root: str | Path, flight_id: str) -> dict[str, str]:
    """Data version of every source asset for one flight: inputs, each stage's parameters and
    each learned encoder's settings.

    A manifest that cannot be read gets versions derived from its bytes, so that the assets run
    again and fail with the manifest's error rather than silently keeping old products.
    """
    try:
        manifest = load_manifest(Path(flights_root) / flight_id)
    except InputError:
        path = Path(flights_root) / flight_id / MANIFEST_NAME
        broken = "invalid-" + hashlib.sha256(path.read_bytes() if path.is_file() else b"missing").hexdigest()
        return {name: broken for name in SOURCE_NAMES}
    versions = {INPUTS_SOURCE: inputs_fingerprint(manifest)}
    versions.update({params_source_name(stage): stage_fingerprint(manifest, stage) for stage in STAGE_PARAMS})
    versions.update({encoder_source_name(name): encoder_fingerprint(manifest, name) for name in LEARNED})
    return versions


def assets_not_made(manifest: FlightManifest) -> dict[str, str]:
    """The assets a flight does not make, each with why (one line): the chains of the learned
    encoders its ``[encoders] enabled`` does not name (seven encoders' chains are 42 steps of a
    flight's 67), the tiled group when its ``[tiles] size`` is 0 (and its second clouds' alignment
    when it has none, its camera renders and fitted splats when none comes as images, its M3C2 when the LiDAR has no
    previous epoch). The materialize leaves them
    out of its runs."""
    enabled = manifest.params("encoders").enabled
    not_made = {asset: f"[encoders] enabled does not name {name}"
                for asset, name in ENCODER_CHAINS.items() if name not in enabled}
    tiles = manifest.params("tiles")
    if not tiles.size:
        not_made.update({asset: "[tiles] size is 0: the flight is not tiled" for asset in TILED_CHAIN})
        return not_made
    for combination in TILED_COMBINATIONS:
        modalities = COMBINATIONS[combination]
        why = unsupported_reason(manifest, modalities) or (
            f"{COMBINATION_LABELS[combination]} is every modality of the flight: fused_tiles is this integration"
            if set(modalities) == set(manifest.inputs) else None)
        if why:
            not_made[f"fused_{combination}_tiles"] = why
    lidar = manifest.inputs.get("lidar")
    if lidar is None or lidar.previous_epoch is None:
        not_made.update({asset: "[inputs.lidar] has no previous_epoch" for asset in ("previous_epoch_tiles",
                                                                                     "tiled_change_distances")})
    if not second_modalities(manifest):
        not_made.update({asset: "the flight has no cloud or images besides the LiDAR's"
                         for asset in ("aligned_cloud_tiles", "tiled_integration_metrics")})
    if not any(spec.images is not None for spec in second_modalities(manifest).values()):
        not_made.update({asset: "no second modality comes as images: no cameras or frames for the tiled splats"
                         for asset in TILED_FROM_IMAGES})
    for encoder in TILED_ENCODERS:
        why = f"[tiles] encoders does not name {encoder}" if encoder not in tiles.encoders else None
        for method in CLUSTERERS:
            if why or method not in tiles.clusterers:
                not_made[f"tiled_clusters_{encoder}_{method}"] = why or f"[tiles] clusterers does not name {method}"
        if why:
            not_made[f"tiled_embeddings_{encoder}"] = why
            not_made[f"tiled_projections_{encoder}"] = why
            if encoder in LEARNED:
                not_made[f"tiled_encoder_{encoder}"] = why
    if not (tiles.encoders and tiles.clusterers):
        why = "no tiled clustering ([tiles] encoders, clusterers)"
        not_made.update({"labelled_tiles": f"{why} to label the fused cloud with", "tiled_clustering_metrics": why})
    return not_made


def registration_metrics(modality: str, registration: dict) -> dict[str, float]:
    """A registration's metrics (``RegistrationResult.as_dict``), each named ``<modality>_<metric>``."""
    return {f"{modality}_fitness": registration["fitness"], f"{modality}_inlier_rmse": registration["inlier_rmse"],
            f"{modality}_rotation_degrees": registration["rotation_degrees"],
            f"{modality}_conditioning": registration["conditioning"],
            **{f"{modality}_residual_{k}": v for k, v in registration["residual_percentiles"].items()}}


def registration_metadata(registrations: dict[str, dict]) -> dict:
    """Each registration's verdict (with its reason) and 4 × 4 transform as Dagster metadata, by
    modality (``RegistrationResult.as_dict`` records)."""
    return {**{f"{m}_verdict": f"{r['verdict']}: {r['reason']}" for m, r in registrations.items()},
            **{f"{m}_transform": dg.MetadataValue.json(r["transform"]) for m, r in registrations.items()}}


def flight_assets_not_made(flights_root: str | Path, flight_id: str) -> dict[str, str]:
    """``assets_not_made`` of a flight folder's manifest; none when the manifest cannot be read
    (every asset then runs, and fails with the manifest's error)."""
    try:
        manifest = load_manifest(Path(flights_root) / flight_id)
    except InputError:
        return {}
    return assets_not_made(manifest)


def _observe(source: str):
    def observe(context: dg.OpExecutionContext, flights: FlightsResource) -> dg.DataVersionsByPartition:
        flight_ids = context.instance.get_dynamic_partitions(FLIGHTS.name)
        return dg.DataVersionsByPartition(
            {flight: observed_versions(flights.flights_root, flight)[source] for flight in flight_ids})

    return observe


def _source(name: str, description: str) -> dg.AssetsDefinition:
    return dg.observable_source_asset(name=name, partitions_def=FLIGHTS, group_name="flight_sources",
                                      description=description)(_observe(name))


SOURCE_ASSETS = [
    _source(INPUTS_SOURCE, "A flight's input files and the manifest tables naming them (data version: SHA-256)."),
    *[_source(params_source_name(stage), f"The [{stage}] table of the flight manifest, defaults filled in.")
      for stage in STAGE_PARAMS],
    *[_source(encoder_source_name(name), f"Whether [encoders] enabled names {name}, and [encoders.{name}], "
                                         "defaults filled in.") for name in LEARNED],
]


def log_progress(context: dg.AssetExecutionContext, label: str, seconds: float = 3.0):
    """A core ``Progress`` callback that logs into the run (a Dagster log event, which the command
    line shows live) at most every ``seconds`` per stage, and at each stage's end."""
    from gaussianfusion_core.progress import throttled

    def log(stage: str, done: int, total: int, loss: float | None) -> None:
        context.log.info(f"{label} {stage}: {done}/{total}" + (f", loss {loss:.4f}" if loss is not None else ""))

    return throttled(log, seconds)


def step_started() -> float:
    """Mark a step's start: the clock ``report`` measures seconds from, and the peak RSS it
    reports (``peak_ram_mb``) started afresh."""
    reset_peak()
    return time.perf_counter()


def report(
    context: dg.AssetExecutionContext,
    mlflow: MlflowTracker,
    manifest: FlightManifest,
    stage: str,
    started: float,
    metrics: dict[str, float],
    artifacts: dict[str, bytes] | None = None,
    extra_metadata: dict | None = None,
    extra_params: dict | None = None,
    settings: dict | None = None,
    curves: dict[str, list[float]] | None = None,
) -> None:
    """Dagster metadata and one MLflow run (named after the asset) for a finished stage: the
    stage's settings (``settings``, default the manifest's ``[stage]``) as parameters, ``metrics``
    plus the seconds since ``started`` (``step_started``) and the step's peak RSS, ``curves`` as
    step metrics, ``artifacts`` as files. The run's id goes into the metadata (``mlflow_run_id``),
    and each PNG artifact as a figure (``figure_markdown``, keyed by its name less the asset's:
    ``plan_view``); the IO manager ends the run FINISHED once the product is written, FAILED if it
    is not — so the last thing an asset does is this call."""
    asset = context.asset_key.path[-1]
    seconds = time.perf_counter() - started
    metrics = {**metrics, "seconds": seconds, "peak_ram_mb": peak_rss_mb()}
    settings = manifest.settings(stage) if settings is None else settings
    params = flat(stage, settings)
    params["inputs_fingerprint"] = inputs_fingerprint(manifest)[:16]
    params.update(extra_params or {})
    figures = {name.removesuffix(".png").removeprefix(f"{asset}_"): figure_markdown(content, name)
               for name, content in (artifacts or {}).items() if name.endswith(".png")}
    run_id = mlflow.log_run(
        manifest.flight_id, asset, params, metrics,
        tags={"code_version": CODE_VERSIONS[asset], "dagster_run_id": context.run.run_id},
        artifacts={f"{stage}_params.json": params_json(settings), **(artifacts or {})}, curves=curves,
    )
    context.add_output_metadata({**metrics, **figures, **(extra_metadata or {}), MLFLOW_RUN_ID: run_id})


#: The longest side (px) of a figure shown in the Dagster UI; the product keeps the full figure.
FIGURE_THUMBNAIL_PX = 560


def figure_markdown(png: bytes, caption: str) -> dg.MetadataValue:
    """A figure for the Dagster UI: markdown holding a JPEG thumbnail as a data URI (about 20 kB,
    so the instance's event log stays small), which the asset's metadata shows as the image."""
    import base64
    import io

    from PIL import Image

    with Image.open(io.BytesIO(png)) as image:
        image.thumbnail((FIGURE_THUMBNAIL_PX, FIGURE_THUMBNAIL_PX))
        buffer = io.BytesIO()
        image.convert("RGB").save(buffer, format="JPEG", quality=82)
    data = base64.b64encode(buffer.getvalue()).decode("ascii")
    return dg.MetadataValue.md(f"![{caption}](data:image/jpeg;base64,{data})")


def flat(prefix: str, settings: dict) -> dict:
    """``{prefix.key: value}``, sub-tables flattened (``sensor_clouds.thermal.emissivity``)."""
    out = {}
    for key, value in settings.items():
        out.update(flat(f"{prefix}.{key}", value) if isinstance(value, dict) else {f"{prefix}.{key}": value})
    return out


def empty_product(context, mlflow, manifest, stage: str, started: float, aligned_clouds: dict[str, PointCloud],
                  metrics: dict[str, float], note: str) -> PointCloud:
    """An empty cloud (the reference's CRS and layout) for a product the flight cannot make, with
    the reason as the ``note`` of its metadata."""
    report(context, mlflow, manifest, stage, started, metrics, extra_metadata={"note": note})
    reference = aligned_clouds[reference_modality(aligned_clouds)]
    return reference.select(np.zeros(0, dtype=np.intp))


def laz_bytes(cloud: PointCloud) -> bytes:
    """The cloud as LAZ 1.4 bytes (an MLflow artifact)."""
    import tempfile

    from gaussianfusion_core.io import write_las

    with tempfile.TemporaryDirectory() as folder:
        return write_las(cloud, Path(folder) / "cloud.laz", las14=True).read_bytes()
