"""The tiled group, for flights larger than memory: the LiDAR file cut into tiles with halos
(``lidar_tiles``), a second cloud's (RGB or thermal, given or reconstructed whole from the
modality's images) cut into its own and registered onto the LiDAR on seeded flight-level samples
(``aligned_cloud_tiles``) and measured against it before and after (``tiled_integration_metrics``),
then the point-local stages tile by tile on the tile workers (Dask distributed, ``TileWorkers``):
the fused cloud (``fused_tiles``: the second clouds' attributes and the raster inputs moved onto the
LiDAR, LAZ per tile with a virtual point cloud) and each modality combination's
(``fused_<combination>_tiles``: RGB-T's on its reference cloud's tiles, moved into the LiDAR's
frame), its Gaussian splats (``tiled_splats``: a 3DGS PLY per tile) and
their nadir render (``tiled_orthomosaic``: a GeoTIFF per tile's window and a VRT) and, where a
modality came from images, their renders through its cameras (``tiled_renders``) and the splats
fitted to its frames tile by tile (``tiled_splats_optimised``), scored on the frames held out
(``tiled_render_metrics``), outliers and normals (``prepared_tiles``), the embeddings
(``tiled_embeddings_<encoder>``: the descriptors of the LiDAR tiles, or a learned encoder's of the
fused tiles, trained once on a seeded sample of them by ``tiled_encoder_<encoder>``) and their
clusters (``tiled_clusters_<encoder>_<clusterer>``, fitted once on the flight-level seeded sample a
whole cloud's clustering draws), and the fused cloud with every clustering's labels
(``labelled_tiles``); and the M3C2 distances of the LiDAR against its previous epoch
(``tiled_change_distances``, over ``previous_epoch_tiles``: that epoch cut as the LiDAR is). The
clusterings' scores and projections are ``tiled_evaluation``'s. Each product is a folder of one
file per tile and an index (``ProductFolder``), written whole and never held in memory whole. A
flight makes them when its
``[tiles] size`` > 0 (``common.assets_not_made``).
"""

import json
from concurrent.futures import Executor
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Iterator, NamedTuple

import dagster as dg
import numpy as np

from gaussianfusion_assets.assets.common import (
    CODE_VERSIONS,
    FLIGHTS,
    INPUTS_SOURCE,
    TILED_COMBINATIONS,
    TILED_ENCODERS,
    WARNINGS,
    comparison_metrics,
    encoder_source_name,
    log_progress,
    params_source_name,
    registration_metadata,
    registration_metrics,
    report,
    step_started,
)
from gaussianfusion_assets.assets.encoders import report_training
from gaussianfusion_assets.io_manager import TIMING_PART, ProductFolder, ProductsIOManager
from gaussianfusion_assets.measure import measured
from gaussianfusion_assets.resources import FlightsResource, MlflowTracker, TileWorkers
from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.cluster import CLUSTERERS, cost_row, metric_names
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.encoders import ENCODERS, LEARNED
from gaussianfusion_core.flight import FlightManifest
from gaussianfusion_core.figures import MAX_PLOTTED_POINTS, plan_view_png
from gaussianfusion_core.io import tile_cloud, write_cloud
from gaussianfusion_core.io.las_tiles import load_tiled
from gaussianfusion_core.integrate import COMBINATION_LABELS, COMBINATIONS, raster_sources
from gaussianfusion_core.splat.orthomosaic import orthomosaic_preview, render_orthomosaic
from gaussianfusion_core.splat.files import write_splats
from gaussianfusion_core.splat.tiled import SPLAT_SAMPLE, sampled_splats, splat_tiles, splats_frame
from gaussianfusion_core.splat.tiled_optimise import PosedImages, optimise_tiles, tiled_held_out_scores
from gaussianfusion_core.splat.tiled_views import reconstruction_models, reconstruction_views, render_views, views_sheet
from gaussianfusion_core.tiled_change import change_tiles
from gaussianfusion_core.tiled_compare import RESIDUAL_POINTS, RESIDUAL_SAMPLE, tiled_metrics_table
from gaussianfusion_core.tiled_encoders import TRAINING_RECORD, TiledTraining, embed_learned_tiles, train_on_tiles
from gaussianfusion_core.tiled_transfer import (
    align_cloud_tiles,
    fusion_reference,
    fusion_tiles,
    load_reconstruction,
    second_modalities,
)
from gaussianfusion_core.tiled_stages import (
    TiledFusion,
    cluster_tiles,
    embed_tiles,
    fuse_tiles,
    label_tiles,
    prepare_tiles,
    sample_numbers,
    tiled_sample,
)

#: An input that takes an upstream tiled product's folder.
FOLDER = {"kind": "folder"}
#: An input that takes an upstream tiled product's folder, or nothing (``{}``) when the flight does not make it.
FOLDER_IF_MADE = {"kind": "folder", "if_made": True}
#: The figure in a tiled product's folder: a plan view of a seeded sample of its points.
PLAN_VIEW = "plan_view.png"
#: The seeded sample of a tiled cloud's points kept in its folder (``keep_sample``): the plan view's.
SAMPLE = "sample.laz"
#: A tiled product's run measures (seconds, peak RAM): left out of its bytes' comparison (``TIMING_PART``).
TIMING_FILE = f"{TIMING_PART}.json"
TILES_IN = {"lidar_tiles": dg.AssetIn(metadata=FOLDER)}


class TiledStep(NamedTuple):
    """What a tiled step works with: its start (``step_started``), the flight's manifest, where it
    writes its product (``made``, a ``ProductFolder`` once written) and the tile workers' executor."""

    started: float
    manifest: FlightManifest
    made: Path
    executor: Executor | None


def sample_plan_view(step: TiledStep, shown: PointCloud, what: str, attributes: list[str] | None = None) -> bytes:
    """``figures.plan_view_png`` of a sample of the product's points (``tiled_sample``), written into
    the product as ``PLAN_VIEW``; returns its bytes."""
    figure = plan_view_png(shown, f"{step.manifest.name}: {what} (a sample of {len(shown):,} points)", attributes=attributes)
    (step.made / PLAN_VIEW).write_bytes(figure)
    return figure


def keep_sample(step: TiledStep, shown: PointCloud) -> None:
    """A seeded sample of the product's points (``tiled_sample``) written into it as ``SAMPLE``
    (LAZ 1.4, every field), for what shows a flight too large to read whole (the report's 3D view)."""
    from gaussianfusion_core.io import write_las

    write_las(shown, step.made / SAMPLE, las14=True)


@contextmanager
def tiled_step(context: dg.AssetExecutionContext, flights: FlightsResource, io_manager: ProductsIOManager,
               tiles: TileWorkers | None = None) -> Iterator[TiledStep]:
    """A tiled step's start, its product's staging path and, given ``tiles``, the executor on them."""
    started = step_started()
    manifest = flights.manifest(context.partition_key)
    made = io_manager.staging_folder(manifest.flight_id, context.asset_key.path[-1])
    with tiles.executor() if tiles is not None else nullcontext() as executor:
        yield TiledStep(started, manifest, made, executor)


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["lidar_tiles"],
    deps=[INPUTS_SOURCE, params_source_name("tiles"), params_source_name("embeddings")],
    description="The flight's LiDAR file as it is (every point, every attribute) cut into [tiles] size tiles with "
                "halos ([tiles] halo, or the embeddings' ground reach): tile_<n>.laz with tile_<n>.points.npy "
                "(each point's number in the file), tiles.json and plan_view.png (a seeded sample), streamed chunk by chunk.",
)
def lidar_tiles(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                io_manager: dg.ResourceParam[ProductsIOManager]) -> ProductFolder:
    with tiled_step(context, flights, io_manager) as step:
        params = step.manifest.params("tiles")
        lidar = step.manifest.inputs.get("lidar")
        if lidar is None or lidar.cloud is None:
            raise InputError(step.manifest.path, "[tiles] size > 0 tiles the LiDAR cloud, and [inputs.lidar] has no cloud")
        halo = params.halo or step.manifest.params("embeddings").ground_reach
        tiled = tile_cloud(lidar.cloud, step.made, params.size, halo, progress=log_progress(context, "lidar_tiles"))
        shown = tiled_sample(step.made, MAX_PLOTTED_POINTS)
    figure = sample_plan_view(step, shown, f"{len(tiled.tiles)} tiles of {params.size:g}")
    report(context, mlflow, step.manifest, "tiles", step.started,
           {"points": tiled.points, "tiles": len(tiled.tiles), "halo": halo,
            "halo_points": sum(entry.points - entry.interior for entry in tiled.tiles)},
           artifacts={"lidar_tiles_plan_view.png": figure})
    return ProductFolder(step.made)


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["prepared_tiles"],
    deps=[params_source_name("prepared_tiles")], ins=TILES_IN,
    description="Each LiDAR point's statistical outlier flag and PCA normal ([prepared_tiles]), tile by tile on "
                "tile + halo: prepared_<tile>.parquet (point, outlier, normal_x/y/z) and preparation.json "
                "(the flight's threshold, from moments merged over the tiles).",
)
def prepared_tiles(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                   tiles: TileWorkers, io_manager: dg.ResourceParam[ProductsIOManager],
                   lidar_tiles: Path) -> ProductFolder:
    with tiled_step(context, flights, io_manager, tiles) as step:
        prepared = prepare_tiles(lidar_tiles, step.made, step.manifest.params("prepared_tiles"), executor=step.executor,
                                 progress=log_progress(context, "prepared_tiles"))
    report(context, mlflow, step.manifest, "prepared_tiles", step.started,
           {"points": prepared.points, "outliers": prepared.outliers, "outlier_threshold": prepared.threshold})
    return ProductFolder(step.made)


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["aligned_cloud_tiles"],
    deps=[INPUTS_SOURCE, params_source_name("aligned_clouds"), params_source_name("sensor_clouds")],   # SfM's
    ins=TILES_IN,
    description="Each second cloud of the flight (an RGB or thermal cloud, LAS/LAZ or PLY, or reconstructed whole from "
                "the modality's images as sensor_clouds reconstructs them, kept in <modality>_reconstruction/: "
                "cloud.laz in the LiDAR's CRS, frames.parquet, colmap/ and reconstruction.json) cut into tiles of the LiDAR's "
                "size and halo (<modality>/tile_<n>.laz, or .ply for a PLY cloud; tiles.json) and registered onto the LiDAR ([aligned_clouds]) "
                "on a seeded sample of each ([tiles] registration_sample points): alignment.json (each one's "
                "verdict, 4 × 4 transform onto the LiDAR and diagnostics). A failed registration fails the asset; "
                "not made for a flight without a second cloud or images.",
)
def aligned_cloud_tiles(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                        tiles: TileWorkers, io_manager: dg.ResourceParam[ProductsIOManager],
                        lidar_tiles: Path) -> ProductFolder:
    with tiled_step(context, flights, io_manager, tiles) as step:
        alignments = align_cloud_tiles(lidar_tiles, second_modalities(step.manifest), step.made,
                                       step.manifest.params("tiles").registration_sample,
                                       step.manifest.params("aligned_clouds"), step.manifest.crs, step.executor,
                                       log_progress(context, "aligned_cloud_tiles"), step.manifest.params("sensor_clouds"))
        reconstructions = {m: load_reconstruction(step.made, a) for m, a in alignments.items() if a.reconstruction}
    metrics, metadata = {}, registration_metadata({m: a.registration for m, a in alignments.items()})
    for modality, alignment in alignments.items():
        metrics.update(registration_metrics(modality, alignment.registration))
        metrics.update({f"{modality}_sampled_points": alignment.sampled[0], "lidar_sampled_points": alignment.sampled[1]})
    for modality, reconstruction in reconstructions.items():
        metrics.update({f"{modality}_registered_images": reconstruction["registered"],
                        f"{modality}_gps_residual_m": reconstruction["gps_residual_m"]})
        metadata[f"{modality}_reconstruction"] = reconstruction["message"]
    report(context, mlflow, step.manifest, "aligned_clouds", step.started, metrics, extra_metadata=metadata)
    return ProductFolder(step.made)


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["tiled_integration_metrics"],
    deps=[params_source_name("integration_metrics")],
    ins={**TILES_IN, "aligned_cloud_tiles": dg.AssetIn(metadata=FOLDER)},
    description="integration_metrics' registration and pairwise rows tile by tile: each second cloud of "
                "aligned_cloud_tiles before and after its registration against the LiDAR, then every pair of the "
                "registered clouds, the LiDAR first (RMSE, Chamfer, Hausdorff, percentiles, F-score at "
                "[integration_metrics] fscore_threshold), every distance found on a tile + halo of the row's "
                "second cloud: exact up to the halo, the points beyond it counted and the metrics they would "
                "change left unknown: integration_metrics.csv; and <modality>_residuals.laz, a seeded sample of "
                "200,000 points of each registered cloud (in the LiDAR's frame) with its residual, its distance to the "
                "nearest LiDAR point (m; empty past the halo), from the same pass. Not made for a flight without a "
                "second cloud or images.",
)
def tiled_integration_metrics(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                              tiles: TileWorkers, io_manager: dg.ResourceParam[ProductsIOManager], lidar_tiles: Path,
                              aligned_cloud_tiles: Path) -> ProductFolder:
    from gaussianfusion_core.io.atomic import atomic_folder

    with tiled_step(context, flights, io_manager, tiles) as step:
        table, residuals = tiled_metrics_table(lidar_tiles, aligned_cloud_tiles,
                                               step.manifest.params("integration_metrics").fscore_threshold,
                                               step.executor, log_progress(context, "tiled_integration_metrics"),
                                               RESIDUAL_POINTS, step.manifest.params("aligned_clouds").seed)
        with atomic_folder(step.made) as staging:
            (staging / "integration_metrics.csv").write_text(table.to_csv(index=False))
            for modality, sample in residuals.items():
                write_cloud(sample, staging / RESIDUAL_SAMPLE.format(modality=modality), las14=True)
    metrics = comparison_metrics(table)
    metrics.update({f"beyond_reach_{row['cloud 1']}_vs_{row['cloud 2']}".replace(" ", "_"): row["beyond 1"] + row["beyond 2"]
                    for row in table.to_dict("records")})
    report(context, mlflow, step.manifest, "integration_metrics", step.started, metrics,
           artifacts={"tiled_integration_metrics.csv": table.to_csv(index=False).encode()},
           extra_metadata={"table": dg.MetadataValue.md(table.to_markdown(index=False, floatfmt=".4g"))})
    return ProductFolder(step.made)


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["fused_tiles"],
    deps=[INPUTS_SOURCE, params_source_name("fused_cloud"), params_source_name("sensor_clouds")],   # τ's scale
    ins={**TILES_IN, "aligned_cloud_tiles": dg.AssetIn(metadata=FOLDER_IF_MADE)},
    description="The fused cloud tile by tile: each tile's own LiDAR points with the second clouds' attributes "
                "(aligned_cloud_tiles, placed onto the tile by their registration: Gaussian kNN as fused_cloud's) and "
                "every raster input's bands sampled "
                "from the raster's window around them ([fused_cloud] sampling), τ, confidence, source_modality and "
                "PCA normals on tile + halo: fused_<tile>.laz (LAZ 1.4, as fused_cloud's), tiles.json (a tiled file "
                "without halos), fusion.json, fused.vpc (one layer in QGIS, one dataset in PDAL), fused.copc.laz (every tile in one "
                "COPC file, which QGIS, PDAL and potree stream), plan_view.png "
                "(a seeded sample) and sample.laz (its points). Every LiDAR point, as the other tiled stages take "
                "them.",
)
def fused_tiles(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                tiles: TileWorkers, io_manager: dg.ResourceParam[ProductsIOManager], lidar_tiles: Path,
                aligned_cloud_tiles) -> ProductFolder:   # its folder, or {} where not made
    with tiled_step(context, flights, io_manager, tiles) as step:
        fusion, shown = fused_on_tiles(context, step, lidar_tiles, aligned_cloud_tiles)
    keep_sample(step, shown)
    report_fusion(context, mlflow, step, fusion, shown, "tiled fused cloud")
    return ProductFolder(step.made)


def fused_on_tiles(context: dg.AssetExecutionContext, step: TiledStep, lidar_tiles: Path, aligned_cloud_tiles,
                   modalities: tuple[str, ...] | None = None) -> tuple[TiledFusion, PointCloud]:
    """``fuse_tiles`` of the second clouds of ``aligned_cloud_tiles`` (a folder, or ``{}``: none)
    and the raster inputs, of ``modalities`` (None: every modality), on the tiles of their
    reference (``fusion_reference``: the LiDAR's, or RGB-T's RGB cloud's) into the step's
    product; and the plan view's sample of it."""
    inputs = fusion_tiles(lidar_tiles, aligned_cloud_tiles or None, fusion_reference(step.manifest, modalities),
                          step.manifest.crs, step.manifest.params("sensor_clouds").tau_scale, step.executor, modalities)
    fusion = fuse_tiles(inputs.folder, step.made, raster_sources(step.manifest, modalities),
                        step.manifest.params("fused_cloud").sampling, step.manifest.crs, step.executor,
                        log_progress(context, context.asset_key.path[-1]), inputs.clouds, inputs.moved)
    return fusion, tiled_sample(step.made, MAX_PLOTTED_POINTS, executor=step.executor)


def report_fusion(context: dg.AssetExecutionContext, mlflow: MlflowTracker, step: TiledStep, fusion: TiledFusion,
                  shown: PointCloud, what: str) -> None:
    """A tiled fusion's plan view (``sample_plan_view``), counts and sources reported."""
    figure = sample_plan_view(step, shown, what)
    report(context, mlflow, step.manifest, "fused_cloud", step.started,
           {"points": fusion.points, "tiles": len(fusion.tiles),
            **{f"known_{number}": count for number, count in enumerate(fusion.known)},
            **{f"transferred_{cloud.split()[0]}": count for cloud, count in zip(fusion.clouds, fusion.transferred)}},
           artifacts={f"{context.asset_key.path[-1]}_plan_view.png": figure},
           extra_metadata={"sources": dg.MetadataValue.md("\n".join(
               f"- {source}: {count:,} points" for source, count in zip(fusion.clouds + fusion.sources,
                                                                        fusion.transferred + fusion.known)) or "none")})


def fused_combination_tiles_asset(combination: str) -> dg.AssetsDefinition:
    """``fused_<combination>_tiles``: the tiled fusion of one modality combination
    (``TILED_COMBINATIONS``), as ``fused_<combination>`` fuses it whole: on the LiDAR's tiles, or
    RGB-T's on its reference cloud's (``fusion_reference``)."""
    modalities, label = COMBINATIONS[combination], COMBINATION_LABELS[combination]
    name = f"fused_{combination}_tiles"

    @dg.asset(
        name=name, partitions_def=FLIGHTS, code_version=CODE_VERSIONS[name],
        deps=[INPUTS_SOURCE, params_source_name("fused_cloud"), params_source_name("sensor_clouds")],
        ins={**TILES_IN, "aligned_cloud_tiles": dg.AssetIn(metadata=FOLDER_IF_MADE)},
        description=f"The {label} integration tile by tile: fused_tiles made from {' + '.join(modalities)} alone "
                    f"(as fused_{combination} fuses them whole), the same files"
                    + ("" if "lidar" in modalities else
                       ", on the tiles of its reference cloud (the RGB's, else the thermal's: aligned_cloud_tiles), "
                       "each moved into the LiDAR's frame by its registration, with its points' registration residual "
                       "(m; empty past the halo)")
                    + "; not made for a flight that lacks one of them, or has no other (fused_tiles is then this "
                      "integration).",
    )
    def fused_combination_tiles(context: dg.AssetExecutionContext, flights: FlightsResource,
                                mlflow: MlflowTracker, tiles: TileWorkers,
                                io_manager: dg.ResourceParam[ProductsIOManager], lidar_tiles: Path,
                                aligned_cloud_tiles) -> ProductFolder:
        with tiled_step(context, flights, io_manager, tiles) as step:
            fusion, shown = fused_on_tiles(context, step, lidar_tiles, aligned_cloud_tiles, modalities)
        report_fusion(context, mlflow, step, fusion, shown, f"tiled {label} integration")
        return ProductFolder(step.made)

    return fused_combination_tiles


FUSED_COMBINATION_TILES = [fused_combination_tiles_asset(combination) for combination in TILED_COMBINATIONS]


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["tiled_splats"], deps=[params_source_name("splats")],
    ins={**TILES_IN, "fused_tiles": dg.AssetIn(metadata=FOLDER)},
    description="One Gaussian splat per point of fused_tiles, as the splats asset makes them from fused_cloud "
                "([splats]: PCA covariance of k neighbours found on the LiDAR tile + halo, opacity from density "
                "over the flight's 95th percentile × confidence, the colour map's span over the flight), tile by "
                "tile: splats_<tile>.ply (3DGS layout, origin and CRS kept), tiles.json, splats.json and sample.ply "
                "(the splats of fused_tiles' seeded sample of points: what the report's 3D view draws).",
)
def tiled_splats(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                 tiles: TileWorkers, io_manager: dg.ResourceParam[ProductsIOManager], lidar_tiles: Path,
                 fused_tiles: Path) -> ProductFolder:
    with tiled_step(context, flights, io_manager, tiles) as step:
        made = splat_tiles(lidar_tiles, fused_tiles, step.made, step.manifest.params("splats"), step.executor,
                           log_progress(context, "tiled_splats"))
        write_splats(sampled_splats(step.made, sample_numbers(made.splats, MAX_PLOTTED_POINTS), step.executor),
                     step.made / SPLAT_SAMPLE)
    report(context, mlflow, step.manifest, "splats", step.started,
           {"splats": made.splats, "tiles": len(made.tiles), "density_reference": made.density_reference},
           extra_metadata={"colour": made.colour})
    return ProductFolder(step.made)


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["tiled_orthomosaic"], deps=[params_source_name("orthomosaic")],
    ins={"tiled_splats": dg.AssetIn(metadata=FOLDER)},
    description="tiled_splats seen straight down onto one north-up grid of [orthomosaic] gsd (0: one pixel per "
                "splat on average), each tile's window rendered from the splats that reach it (alpha compositing, "
                "their DC colour): ortho_<tile>.tif (RGBA GeoTIFF, alpha the coverage, 0 where no splat draws), "
                "orthomosaic.vrt over them (one layer in QGIS), orthomosaic.json and plan_view.png (a decimated read).",
)
def tiled_orthomosaic(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                      tiles: TileWorkers, io_manager: dg.ResourceParam[ProductsIOManager],
                      tiled_splats: Path) -> ProductFolder:
    with tiled_step(context, flights, io_manager, tiles) as step:
        gsd = step.manifest.params("orthomosaic").gsd or None
        made = render_orthomosaic(tiled_splats, step.made, gsd, step.executor, log_progress(context, "tiled_orthomosaic"))
        figure = orthomosaic_preview(step.made, made) if made.tiles else None
        if figure:
            (step.made / PLAN_VIEW).write_bytes(figure)
    report(context, mlflow, step.manifest, "orthomosaic", step.started,
           {"gsd": made.gsd, "width": made.width, "height": made.height, "windows": len(made.tiles),
            "covered_pixels": made.covered},
           artifacts={"tiled_orthomosaic_plan_view.png": figure} if figure else None)
    return ProductFolder(step.made)


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["tiled_renders"], deps=[params_source_name("renders")],
    ins={"tiled_splats": dg.AssetIn(metadata=FOLDER), "aligned_cloud_tiles": dg.AssetIn(metadata=FOLDER)},
    description="tiled_splats seen through the cameras of each modality reconstructed from images "
                "(aligned_cloud_tiles' COLMAP model, moved by its registration onto the LiDAR): [renders] frames of "
                "its frames evenly spaced by name, [renders] width and mode, each rendered from the splats it can "
                "see, gathered from the tiles whose box it may see (the render of all of them, bit for bit): "
                "<modality>_<frame>.png (transparent where no splat is), views.json (tiles read, splats, coverage "
                "and, for photos, PSNR and SSIM against the photo) and contact_sheet.png. Not made for a flight "
                "without a second modality from images.",
)
def tiled_renders(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                  tiles: TileWorkers, io_manager: dg.ResourceParam[ProductsIOManager], tiled_splats: Path,
                  aligned_cloud_tiles: Path) -> ProductFolder:
    with tiled_step(context, flights, io_manager, tiles) as step:
        params = step.manifest.params("renders")
        cameras, photos, warnings = reconstruction_views(aligned_cloud_tiles, tiled_splats, params)
        for line in warnings:
            context.log.warning(line)
        if not cameras:
            raise InputError(aligned_cloud_tiles, "no reconstruction's cameras can see the splats: " + "; ".join(warnings))
        made = render_views(tiled_splats, cameras, step.made, params.mode, photos, step.executor,
                            log_progress(context, "tiled_renders"))
        sheet = views_sheet(step.made, made, f"{step.manifest.name}: tiled splats through {len(cameras)} frames, "
                                             f"{params.mode} compositing")
        (step.made / "contact_sheet.png").write_bytes(sheet)
    scored = [view for view in made.views if view.psnr_db is not None]
    metrics = {"views": len(made.views), "tiles_read_mean": float(np.mean([view.tiles_read for view in made.views])),
               "coverage_mean": float(np.mean([view.coverage for view in made.views]))}
    if scored:
        metrics.update({"psnr_db_mean": float(np.mean([view.psnr_db for view in scored])),
                        "ssim_mean": float(np.mean([view.ssim for view in scored]))})
    report(context, mlflow, step.manifest, "renders", step.started, metrics,
           artifacts={"tiled_renders_contact_sheet.png": sheet},
           extra_metadata={WARNINGS: "\n".join(warnings)} if warnings else None)
    return ProductFolder(step.made)


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["tiled_splats_optimised"],
    deps=[params_source_name("splats_optimised")],
    ins={"tiled_splats": dg.AssetIn(metadata=FOLDER), "aligned_cloud_tiles": dg.AssetIn(metadata=FOLDER)},
    description="tiled_splats fitted tile by tile to the training frames of each modality reconstructed from "
                "images (aligned_cloud_tiles' COLMAP model moved onto the LiDAR; [splats_optimised] schedule per "
                "tile): each tile fitted on the windows of the frames where its splats draw, with every splat "
                "those windows see, keeping its own (block by block, as VastGaussian): <modality>/splats_<tile>.ply, "
                "tiles.json and optimised.json (each tile's frames, steps, seconds and splats). Not made for a flight "
                "without a second modality from images.",
)
def tiled_splats_optimised(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                           tiles: TileWorkers, io_manager: dg.ResourceParam[ProductsIOManager], tiled_splats: Path,
                           aligned_cloud_tiles: Path) -> ProductFolder:
    with tiled_step(context, flights, io_manager, tiles) as step:
        params = step.manifest.params("splats_optimised")
        posed, warnings = _posed_images(context, step.manifest, aligned_cloud_tiles, tiled_splats, params.max_width)
        made = {modality: optimise_tiles(tiled_splats, images.frames(images.split(params.holdout_every)[0]),
                                         step.made / modality, params, step.executor,
                                         log_progress(context, f"tiled_splats_optimised {modality}"))
                for modality, images in posed.items()}
    metrics, curves = {}, {}
    for modality, record in made.items():
        fitted = [fit for fit in record.tiles if fit.ended_by != "unseen"]
        metrics.update({f"{modality}_splats": record.splats, f"{modality}_tiles_fitted": len(fitted),
                        f"{modality}_tiles_unseen": len(record.tiles) - len(fitted),
                        f"{modality}_fit_seconds": float(sum(fit.seconds for fit in fitted))})
        curves[f"{modality}_block_splats"] = [fit.block_splats for fit in record.tiles]
    report(context, mlflow, step.manifest, "splats_optimised", step.started, metrics, curves=curves,
           extra_metadata={WARNINGS: "\n".join(warnings)} if warnings else None)
    return ProductFolder(step.made)


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["tiled_render_metrics"],
    deps=[params_source_name("splats_optimised")],
    ins={"tiled_splats": dg.AssetIn(metadata=FOLDER), "tiled_splats_optimised": dg.AssetIn(metadata=FOLDER),
         "aligned_cloud_tiles": dg.AssetIn(metadata=FOLDER)},
    description="The held-out frames of each modality tiled_splats_optimised fitted (every [splats_optimised] "
                "holdout_every-th) scored from the tiles each frame sees: PSNR (dB) and SSIM of the method's "
                "init-only render (tiled_splats, normalised compositing) and of the fitted splats (alpha), as "
                "render_metrics scores them: render_metrics.csv (one row per frame) and "
                "heldout_<modality>_<frame>.png (frame | init | optimised).",
)
def tiled_render_metrics(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                         io_manager: dg.ResourceParam[ProductsIOManager], tiled_splats: Path,
                         tiled_splats_optimised: Path, aligned_cloud_tiles: Path) -> ProductFolder:
    import pandas as pd

    from gaussianfusion_core.io.atomic import atomic_folder
    from gaussianfusion_core.splat.files import png_bytes
    from gaussianfusion_core.splat.renders import comparison_strip

    with tiled_step(context, flights, io_manager) as step:
        params = step.manifest.params("splats_optimised")
        posed, warnings = _posed_images(context, step.manifest, aligned_cloud_tiles, tiled_splats, params.max_width)
        rows, metrics, figures = [], {}, {}
        for modality, images in posed.items():
            shown: dict = {}
            scores = tiled_held_out_scores(tiled_splats, tiled_splats_optimised / modality,
                                           images.frames(images.split(params.holdout_every)[1]), shown)
            rows += [{"modality": modality, **row} for row in scores]
            for name, (target, init, fitted) in shown.items():
                figures[f"heldout_{modality}_{Path(name).stem}.png"] = png_bytes(comparison_strip(target, init, fitted))
            for key in ("init_psnr_db", "optimised_psnr_db", "init_ssim", "optimised_ssim"):
                metrics[f"{modality}_{key}"] = float(np.mean([row[key] for row in scores]))
        table = pd.DataFrame(rows)
        with atomic_folder(step.made) as staging:
            (staging / "render_metrics.csv").write_text(table.to_csv(index=False))
            for name, content in figures.items():
                (staging / name).write_bytes(content)
    report(context, mlflow, step.manifest, "render_metrics", step.started, metrics,
           artifacts={"tiled_render_metrics.csv": table.to_csv(index=False).encode(), **figures},
           settings=step.manifest.settings("splats_optimised"),
           extra_metadata={"held_out": dg.MetadataValue.md(table.to_markdown(index=False, floatfmt=".3f")),
                           **({WARNINGS: "\n".join(warnings)} if warnings else {})})
    return ProductFolder(step.made)


def _posed_images(context, manifest: FlightManifest, alignment_folder: Path, splats_folder: Path,
                  max_width: int) -> tuple[dict[str, PosedImages], list[str]]:
    """modality → its posed images (``tiled_optimise.PosedImages``) for every modality
    reconstructed from images, read as ``sensor_clouds`` reads them; a model that cannot follow
    its registration is left out with a warning, and none at all is refused in one line."""
    from gaussianfusion_core.splat.frames import image_reader

    origin, crs = splats_frame(splats_folder)
    models, warnings = reconstruction_models(alignment_folder, crs)
    for line in warnings:
        context.log.warning(line)
    if not models:
        raise InputError(alignment_folder, "no reconstruction's frames can be fitted: " + ("; ".join(warnings) or
                                                                                            "none was made"))
    thermal = manifest.params("sensor_clouds").thermal
    posed = {}
    for modality, (model, source) in models.items():
        spec = manifest.inputs[modality]
        posed[modality] = PosedImages(model, image_reader(source, thermal, spec.scale, spec.offset)[1], origin, crs,
                                      max_width)
    return posed, warnings


def tiled_encoder_asset(name: str) -> dg.AssetsDefinition:
    """``tiled_encoder_<name>``: ``train_on_tiles`` over ``fused_tiles``."""
    asset = f"tiled_encoder_{name}"

    @dg.asset(
        name=asset, partitions_def=FLIGHTS, code_version=CODE_VERSIONS[asset],
        deps=[encoder_source_name(name), params_source_name("tiles")],
        ins={"fused_tiles": dg.AssetIn(metadata=FOLDER)},
        description=f"{ENCODERS[name].summary}, trained ([encoders.{name}]) on a seeded sample of whole tiles of "
                    "fused_tiles ([tiles] training_sample points) with its inputs standardised over the flight: "
                    "weights.safetensors, model.json, timing.json and tiled_training.json (the sample, the "
                    "inputs' moments and the local tokenisation's scale and reach).",
    )
    def tiled_encoder(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                      tiles: TileWorkers, fused_tiles: Path) -> dict:
        started = step_started()
        manifest = flights.manifest(context.partition_key)
        with tiles.executor() as executor:
            trained, record = train_on_tiles(fused_tiles, name, manifest.params("encoders").params(name),
                                             manifest.params("tiles").training_sample, executor,
                                             log_progress(context, asset))
        return report_training(context, mlflow, manifest, name, started, trained,
                               {"sample_points": record.points, "sample_tiles": len(record.tiles),
                                "patch_cell": record.cell, "patch_radius": record.radius, "reach": record.reach},
                               {TRAINING_RECORD: record.to_json()})

    return tiled_encoder


def tiled_embeddings_asset(encoder: str) -> dg.AssetsDefinition:
    """``tiled_embeddings_<encoder>``: ``embed_tiles`` over ``lidar_tiles`` for a descriptor,
    ``embed_learned_tiles`` over ``fused_tiles`` with ``tiled_encoder_<encoder>`` for a learned encoder."""
    name = f"tiled_embeddings_{encoder}"
    learned = ENCODERS[encoder].learned
    ins = {**TILES_IN, **({"fused_tiles": dg.AssetIn(metadata=FOLDER), "model": dg.AssetIn(f"tiled_encoder_{encoder}")}
                          if learned else {})}
    what = (f"The {encoder} embedding of every point of fused_tiles, by tiled_encoder_{encoder} on each tile + halo "
            "cut into patches locally (tokenise.local_tokens)") if learned else \
        f"The {encoder} embedding ([embeddings]) of every LiDAR point, tile by tile on tile + halo in the flight's frame"

    @dg.asset(
        name=name, partitions_def=FLIGHTS, code_version=CODE_VERSIONS[name],
        deps=[params_source_name("embeddings")], ins=ins,
        description=f"{what}, standardised with moments merged over the tiles: embedding_<tile>.parquet "
                    "(point, then the columns), embedding.json and timing.json (seconds of the training and of the "
                    "embedding; a learned encoder's tokenisation is within the embedding's).",
    )
    def tiled_embeddings(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                         tiles: TileWorkers, io_manager: dg.ResourceParam[ProductsIOManager],
                         lidar_tiles: Path, **learning) -> ProductFolder:
        with tiled_step(context, flights, io_manager, tiles) as step, measured() as cost:
            descriptors, progress = step.manifest.params("embeddings"), log_progress(context, name)
            if learned:
                model = learning["model"]
                embedding = embed_learned_tiles(lidar_tiles, learning["fused_tiles"], step.made,
                                                model["weights.safetensors"],
                                                TiledTraining.from_json(model[TRAINING_RECORD]), descriptors,
                                                step.executor, progress)
            else:
                embedding = embed_tiles(lidar_tiles, step.made, encoder, descriptors, step.executor, progress)
        # a learned encoder's local tokenisation runs within each tile's embedding: not timed on its own
        seconds = {"training": json.loads(learning["model"]["timing.json"])["training"], "tokenisation": None,
                   "embedding": cost["seconds"]} if learned else {"training": 0.0, "embedding": cost["seconds"]}
        (step.made / TIMING_FILE).write_text(json.dumps(seconds))
        report(context, mlflow, step.manifest, "embeddings", step.started,
               {"points": embedding.points, "dimensions": len(embedding.names), "tiles": len(embedding.tiles),
                **{f"{stage}_seconds": value for stage, value in seconds.items() if value is not None}},
               extra_params={"encoder": encoder})
        return ProductFolder(step.made)

    return tiled_embeddings


def tiled_clusters_asset(encoder: str, method: str) -> dg.AssetsDefinition:
    """``tiled_clusters_<encoder>_<method>``: ``cluster_tiles`` over ``tiled_embeddings_<encoder>``."""
    name = f"tiled_clusters_{encoder}_{method}"

    @dg.asset(
        name=name, partitions_def=FLIGHTS, code_version=CODE_VERSIONS[name],
        deps=[params_source_name("clusters")],
        ins={**TILES_IN, "embedding": dg.AssetIn(f"tiled_embeddings_{encoder}", metadata=FOLDER)},
        description=f"{CLUSTERERS[method].summary}, over tiled_embeddings_{encoder} ([clusters], its first seed): "
                    "fitted once on the flight's seeded sample, every tile labelled and spatially voted on its own "
                    "with its halo's labels, numbered by the flight's cluster sizes: clusters_<tile>.parquet "
                    "(point, cluster; −1 noise), clustering.json (what was chosen, the scores against the "
                    "LiDAR's classes and the ARI between the [clusters] seeds, each fitted and run over every "
                    "tile in the same passes, from counts added over the tiles), timing.json (the clustering's row of "
                    "tiled_clustering_metrics' timing) and plan_view.png (a seeded sample).",
    )
    def tiled_clusters(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                       tiles: TileWorkers, io_manager: dg.ResourceParam[ProductsIOManager],
                       lidar_tiles: Path, embedding: Path) -> ProductFolder:
        with tiled_step(context, flights, io_manager, tiles) as step:
            params = step.manifest.params("clusters")
            with measured() as cost:
                clustering = cluster_tiles(lidar_tiles, embedding, step.made, params.for_run(method, params.seeds[0]),
                                           step.executor, log_progress(context, name), tuple(params.ignore_classes),
                                           other_seeds=params.seeds[1:])
            costs = cost_row(encoder, method, clustering.points, cost["seconds"], cost["peak_ram_mb"],
                             json.loads((embedding / TIMING_FILE).read_text()))
            (step.made / TIMING_FILE).write_text(json.dumps(costs))
            shown = tiled_sample(lidar_tiles, MAX_PLOTTED_POINTS, params.seeds[0], step.made, step.executor)
        figure = sample_plan_view(step, shown, f"tiled {encoder} + {method}", ["cluster", "classification"])
        report(context, mlflow, step.manifest, "clusters", step.started, metric_names({
                   "points": clustering.points, "clusters": clustering.clusters, "noise %": clustering.noise_percent,
                   **{f"chosen.{key}": value for key, value in clustering.chosen.items()}, **(clustering.scores or {}),
                   **(clustering.seed_agreement or {})}),
               artifacts={f"{name}_plan_view.png": figure}, extra_params={"encoder": encoder, "clusterer": method})
        return ProductFolder(step.made)

    return tiled_clusters


TILED_ENCODER_ASSETS = [tiled_encoder_asset(name) for name in LEARNED]
TILED_EMBEDDINGS = [tiled_embeddings_asset(encoder) for encoder in TILED_ENCODERS]
TILED_CLUSTERS = [tiled_clusters_asset(encoder, method) for encoder in TILED_ENCODERS for method in CLUSTERERS]


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["labelled_tiles"],
    ins={"fused_tiles": dg.AssetIn(metadata=FOLDER),
         **{asset.key.path[-1]: dg.AssetIn(asset.key, metadata=FOLDER_IF_MADE) for asset in TILED_CLUSTERS}},
    description="The tiled fused cloud with every tiled clustering the flight made, one int32 field each "
                "(cluster_<encoder>_<clusterer>, −1 noise): labelled_<tile>.laz (LAZ 1.4), tiles.json, labels.json, "
                "labelled.vpc and labelled.copc.laz (the flight's one product to open in QGIS: every tile in one COPC "
                "file) and sample.laz (a seeded sample: what the "
                "report's 3D view draws); not made without a tiled clustering.",
)
def labelled_tiles(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                   tiles: TileWorkers, io_manager: dg.ResourceParam[ProductsIOManager], fused_tiles: Path,
                   **clusterings: Path) -> ProductFolder:
    with tiled_step(context, flights, io_manager, tiles) as step:
        made = {name.replace("tiled_clusters_", "cluster_", 1): folder for name, folder in clusterings.items() if folder}
        labels = label_tiles(fused_tiles, made, step.made, step.executor, log_progress(context, "labelled_tiles"))
        keep_sample(step, tiled_sample(step.made, MAX_PLOTTED_POINTS, executor=step.executor))
    report(context, mlflow, step.manifest, "clusters", step.started,
           {"points": labels.points, "tiles": len(labels.tiles), "labellings": len(labels.names)},
           extra_metadata={"fields": ", ".join(labels.names)})
    return ProductFolder(step.made)


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["previous_epoch_tiles"],
    deps=[INPUTS_SOURCE, params_source_name("tiles")], ins=TILES_IN,
    description="The LiDAR's previous epoch ([inputs.lidar] previous_epoch) as it is, cut as lidar_tiles cuts the "
                "LiDAR (its [tiles] size and halo, its own grid): tile_<n>.laz with tile_<n>.points.npy, tiles.json "
                "and plan_view.png; not made for a LiDAR without a previous epoch.",
)
def previous_epoch_tiles(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                         io_manager: dg.ResourceParam[ProductsIOManager], lidar_tiles: Path) -> ProductFolder:
    with tiled_step(context, flights, io_manager) as step:
        halo = load_tiled(lidar_tiles).grid.halo
        tiled = tile_cloud(step.manifest.inputs["lidar"].previous_epoch, step.made, step.manifest.params("tiles").size,
                         halo, progress=log_progress(context, "previous_epoch_tiles"))
        shown = tiled_sample(step.made, MAX_PLOTTED_POINTS)
    figure = sample_plan_view(step, shown, f"the previous epoch in {len(tiled.tiles)} tiles")
    report(context, mlflow, step.manifest, "tiles", step.started,
           {"points": tiled.points, "tiles": len(tiled.tiles), "halo": halo},
           artifacts={"previous_epoch_tiles_plan_view.png": figure})
    return ProductFolder(step.made)


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["tiled_change_distances"],
    deps=[params_source_name("change_distances")],
    ins={**TILES_IN, "previous_epoch_tiles": dg.AssetIn(metadata=FOLDER)},
    description="change_distances tile by tile: M3C2 of the LiDAR against its previous epoch ([change_distances] "
                "scales, 0 from the previous epoch's spacing) at that epoch's voxels of the cylinder radius, each "
                "previous tile with its halo against the LiDAR points near it: change_<tile>.laz (the core points "
                "with distance, uncertainty, significant, std_dev1/2, count1/2, normal_x/y/z), tiles.json, "
                "change.json (scales, reach, counts), change.vpc, change.copc.laz (one COPC file) and plan_view.png (the distances of a sample). "
                "A halo narrower than M3C2 reaches fails it in one line.",
)
def tiled_change_distances(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                           tiles: TileWorkers, io_manager: dg.ResourceParam[ProductsIOManager], lidar_tiles: Path,
                           previous_epoch_tiles: Path) -> ProductFolder:
    with tiled_step(context, flights, io_manager, tiles) as step:
        change = change_tiles(previous_epoch_tiles, lidar_tiles, step.made,
                              step.manifest.params("change_distances").scales, step.executor,
                              log_progress(context, "tiled_change_distances"))
        shown = tiled_sample(step.made, MAX_PLOTTED_POINTS, executor=step.executor)
    figure = sample_plan_view(step, shown, "M3C2 distance against the previous epoch", ["distance"])
    report(context, mlflow, step.manifest, "change_distances", step.started,
           {"core_points": change.points, "tiles": len(change.tiles), "significant_points": change.significant,
            "undefined_points": change.undefined, "mean_distance": change.mean_distance,
            "mean_uncertainty": change.mean_uncertainty, "reach": change.reach},
           artifacts={"tiled_change_distances_plan_view.png": figure},
           extra_metadata={"scales": f"normal radius {change.normal_radius:.4g}, cylinder radius "
                                     f"{change.cylinder_radius:.4g}, half-length {change.cylinder_halflength:.4g}"})
    return ProductFolder(step.made)
