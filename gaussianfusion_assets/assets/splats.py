"""The splats group: ``splats`` (one Gaussian per point of the fused cloud, as the method's
Appendix C makes them: ``splats.ply`` in the standard 3DGS layout with the extras kept, and
``splats.spz``) and ``renders`` (every colouring the flight has — RGB, thermal, and the clusters of
``clusters_geometric_kmeans`` — through the nadir view and the oblique views, one PNG each, and
a contact sheet; where the flight has an RGB orthophoto, the nadir render on its pixel grid scored
against it by PSNR beside a flat mean-colour image); where a modality came from images through
SfM, ``splats_optimised`` (the splats fitted to its training frames) and ``render_metrics`` (PSNR
and SSIM on the held-out frames, init-only against optimised). MLflow logs the files and scores.
"""

import json
import tempfile
from pathlib import Path

import dagster as dg
import numpy as np
import pandas as pd

from gaussianfusion_assets.assets.common import (
    CODE_VERSIONS,
    FILES_ONLY,
    FLIGHTS,
    log_progress,
    params_source_name,
    report,
    step_started,
)
from gaussianfusion_assets.resources import FlightsResource, MlflowTracker
from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.flight import rgb_orthophoto
from gaussianfusion_core.integrate import scaled_raster
from gaussianfusion_core.io import read_raster
from gaussianfusion_core.splat.files import png_bytes, read_splats, write_splats
from gaussianfusion_core.splat.frames import ColmapModel, colmap_model_from_files, model_cameras, registered
from gaussianfusion_core.splat.initialise import recoloured, splats_from_cloud
from gaussianfusion_core.splat.optimise import held_out_scores, optimise, posed_split
from gaussianfusion_core.splat.renders import (comparison_strip, contact_sheet, flight_views, orthophoto_scores,
                                               render_colourings)

CLUSTER_COLOURING = "clusters_geometric_kmeans"  # the clustering whose labels the cluster renders show


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["splats"], deps=[params_source_name("splats")],
    description="One Gaussian splat per point of fused_cloud (PCA covariance of k neighbours + λ I, opacity "
                "from density × confidence, coloured by [splats] colour): splats.ply (3DGS layout; origin, CRS "
                "and the extras temperature / colour_known kept) and splats.spz.",
)
def splats(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
           fused_cloud: PointCloud) -> dict:
    started = step_started()
    manifest = flights.manifest(context.partition_key)
    made = splats_from_cloud(fused_cloud, manifest.params("splats"))
    files = {name: _splat_bytes(made, name) for name in ("splats.ply", "splats.spz")}
    report(context, mlflow, manifest, "splats", started,
           {"splats": len(made), "unknown_colour": int(len(made) - made.extras["colour_known"].sum()),
            "ply_bytes": len(files["splats.ply"]), "spz_bytes": len(files["splats.spz"])},
           artifacts=files)
    return files


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["renders"], deps=[params_source_name("renders")],
    ins={"splat_files": dg.AssetIn("splats"),
         "clustered": dg.AssetIn(CLUSTER_COLOURING, metadata={"part": "labelled"}),
         "sensor_files": dg.AssetIn("sensor_clouds", metadata=FILES_ONLY),
         "aligned_files": dg.AssetIn("aligned_clouds", metadata=FILES_ONLY)},
    description="The splats rendered in every colouring the flight has (rgb, thermal, the clusters of "
                f"{CLUSTER_COLOURING}) through the nadir and oblique views, or for a flight with SfM cameras "
                "through [renders] frames of its real frames' viewpoints: <colouring>_<view>.png "
                "(transparent where no splat is) and contact_sheet.png; with an RGB orthophoto, the nadir "
                "render's PSNR against it and a flat mean-colour image's.",
)
def renders(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
            fused_cloud: PointCloud, splat_files: dict, clustered: PointCloud, sensor_files: dict,
            aligned_files: dict) -> dict:
    started = step_started()
    manifest = flights.manifest(context.partition_key)
    params = manifest.params("renders")
    made = _splats_of(splat_files["splats.ply"])
    labels = clustered.attrs["cluster"] if len(clustered) == len(fused_cloud) and "cluster" in clustered.attrs else None
    posed = [camera for model in _posed_models(context, sensor_files, aligned_files, made.crs).values()
             for camera in model_cameras(model, made.origin, made.crs)]
    images, pairs = render_colourings(made, fused_cloud, labels, flight_views(made, params, posed), params.mode)
    files = {f"{colouring}_{view}": png_bytes(image) for (colouring, view), image in images.items()}
    if images:
        files["contact_sheet"] = contact_sheet(images, f"{manifest.name}: splats, {params.mode} compositing")
    metrics = {"renders": len(images), "pairs": pairs}
    orthophoto = rgb_orthophoto(manifest)
    if orthophoto is not None and all(name in fused_cloud.attrs for name in ("red", "green", "blue")):
        try:
            metrics.update(orthophoto_scores(recoloured(made, fused_cloud, "rgb"),
                                             scaled_raster(read_raster(orthophoto.path), orthophoto)))
        except InputError as error:
            context.log.info(f"no orthophoto score: {error}")
    report(context, mlflow, manifest, "renders", started, metrics,
           artifacts={f"{name}.png": content for name, content in files.items()})
    return files


def _posed_models(context, sensor_files: dict, aligned_files: dict, crs: str | None) -> dict[str, ColmapModel]:
    """modality → its georeferenced COLMAP model in the splats' frame (``crs``): the reference
    modality's as it is (the fused cloud, and so the splats, lie in its frame), another modality's
    moved by its registration onto the reference (``aligned_clouds``' registration.json). A model
    that cannot follow (another CRS than the reference's) is left out with a warning."""
    folders: dict[str, dict[str, bytes]] = {}
    for name, data in sensor_files.items():
        folder, _, file_name = name.partition("_colmap/")
        if file_name:
            folders.setdefault(folder, {})[file_name] = data
    registration = json.loads(aligned_files["registration.json"])
    models = {}
    for modality, files in sorted(folders.items()):
        model = colmap_model_from_files(files, f"sensor_clouds/{modality}_colmap")
        try:
            models[modality] = (registered(model, np.array(registration[modality]["transform"]), crs)
                                if modality in registration else model)
        except InputError as error:
            context.log.warning(f"{modality}: its SfM cameras cannot follow its registration ({error}); not used")
    return models


def _flight_frames(manifest, modality: str, model: ColmapModel, made, params):
    settings = manifest.params("sensor_clouds")
    spec = manifest.inputs[modality]
    return posed_split(model, spec.images, made, params, settings.thermal, spec.scale, spec.offset)


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["splats_optimised"], deps=[params_source_name("splats_optimised")],
    ins={"splat_files": dg.AssetIn("splats"), "sensor_files": dg.AssetIn("sensor_clouds", metadata=FILES_ONLY),
         "aligned_files": dg.AssetIn("aligned_clouds", metadata=FILES_ONLY)},
    description="For each modality with posed frames (an image folder reconstructed by SfM): the splats fitted "
                "to its training frames — RGB photos, or radiometric frames in °C — by 3DGS optimisation "
                "(Adam, L1 + 0.2 D-SSIM, densification and pruning; [splats_optimised] budgets): "
                "<modality>.ply, <modality>_history.json (loss and splats per 50 steps) and timing.json "
                "(seconds in all and at each history row). Flights without posed frames get only "
                "summary.json saying so.",
)
def splats_optimised(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                     splat_files: dict, sensor_files: dict, aligned_files: dict) -> dict:
    started = step_started()
    manifest = flights.manifest(context.partition_key)
    params = manifest.params("splats_optimised")
    made = _splats_of(splat_files["splats.ply"])
    files, metrics, curves, timing = {}, {}, {}, {}
    models = _posed_models(context, sensor_files, aligned_files, made.crs)
    for modality, model in models.items():
        training, _, values = _flight_frames(manifest, modality, model, made, params)
        fitted = optimise(made, training, params, values,
                          progress=lambda step, steps, loss, log=log_progress(context, modality): log(
                              "steps", step, steps, loss))
        files[f"{modality}.ply"] = _splat_bytes(fitted.splats, "splats.ply")
        files[f"{modality}_history.json"] = json.dumps(
            {"steps": fitted.steps, "ended_by": fitted.ended_by, "training_frames": [frame.name for frame in training],
             "history": [{k: v for k, v in row.items() if k != "seconds"} for row in fitted.history]},
            indent=2).encode()
        timing[modality] = {"seconds": fitted.seconds, "history_seconds": [row["seconds"] for row in fitted.history]}
        metrics.update({f"{modality}_steps": fitted.steps, f"{modality}_steps_per_second": fitted.steps_per_second,
                        f"{modality}_splats": len(fitted.splats)})
        curves[f"{modality}_splats"] = [row["splats"] for row in fitted.history]
        curves[f"{modality}_loss"] = [row["loss"] for row in fitted.history]
    summary = {"modalities": sorted(models), "note": "" if models else "no posed frames: nothing to optimise against"}
    files["summary.json"] = json.dumps(summary).encode()
    if timing:
        files["timing.json"] = json.dumps(timing, indent=2).encode()
    report(context, mlflow, manifest, "splats_optimised", started, metrics, artifacts=files, curves=curves,
           extra_metadata={"note": summary["note"]} if not models else None)
    return files


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["render_metrics"], deps=[params_source_name("splats_optimised")],
    ins={"splat_files": dg.AssetIn("splats"), "optimised_files": dg.AssetIn("splats_optimised"),
         "sensor_files": dg.AssetIn("sensor_clouds", metadata=FILES_ONLY),
         "aligned_files": dg.AssetIn("aligned_clouds", metadata=FILES_ONLY)},
    description="The held-out frames (every [splats_optimised] holdout_every-th) scored: PSNR (dB) and SSIM of "
                "the method's init-only render (normalised compositing) and of the optimised splats (alpha), "
                "one row per frame in render_metrics.parquet, and heldout_<frame>.png (frame | init | "
                "optimised). Flights without posed frames: an empty table.",
)
def render_metrics(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                   splat_files: dict, optimised_files: dict, sensor_files: dict, aligned_files: dict) -> dict:
    started = step_started()
    manifest = flights.manifest(context.partition_key)
    params = manifest.params("splats_optimised")
    made = _splats_of(splat_files["splats.ply"])
    rows, files, metrics = [], {}, {}
    for modality, model in _posed_models(context, sensor_files, aligned_files, made.crs).items():
        training, held_out, values = _flight_frames(manifest, modality, model, made, params)
        images: dict = {}
        scores = held_out_scores(made, _splats_of(optimised_files[f"{modality}.ply"]), held_out, values, training, images)
        rows += [{"modality": modality, **row} for row in scores]
        for name, (target, init, fitted) in images.items():
            files[f"heldout_{modality}_{Path(name).stem}"] = png_bytes(comparison_strip(target, init, fitted))
        for key in ("init_psnr_db", "optimised_psnr_db", "init_ssim", "optimised_ssim"):
            metrics[f"{modality}_{key}"] = float(np.mean([row[key] for row in scores]))
    table = pd.DataFrame(rows, columns=None if rows else ["modality", "frame", "init_psnr_db", "optimised_psnr_db",
                                                          "init_ssim", "optimised_ssim"])
    report(context, mlflow, manifest, "render_metrics", started, metrics,
           artifacts={"render_metrics.csv": table.to_csv(index=False).encode(),
                      **{f"{name}.png": content for name, content in files.items()}},
           settings=manifest.settings("splats_optimised"),
           extra_metadata={"held_out": dg.MetadataValue.md(table.to_markdown(index=False, floatfmt=".3f"))} if rows else
           {"note": "no posed frames: nothing to score"})
    return {"render_metrics": table, **files}


def _splats_of(data: bytes):
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "splats.ply"
        path.write_bytes(data)
        return read_splats(path)


def _splat_bytes(made, name: str) -> bytes:
    with tempfile.TemporaryDirectory() as folder:
        return write_splats(made, Path(folder) / name).read_bytes()
