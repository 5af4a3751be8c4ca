"""The splats group: ``splats`` (one Gaussian per point of the fused cloud, as the method's
Appendix C makes them: ``splats.ply`` in the standard 3DGS layout with the extras kept, and
``splats.spz``) and ``renders`` (every colouring the flight has — RGB, thermal, and the clusters of
``clusters_geometric_kmeans`` — through the nadir view and the oblique views, one PNG each, and
a contact sheet; where the flight has an RGB orthophoto, the nadir render on its pixel grid scored
against it by PSNR beside a flat mean-colour image). MLflow logs the files and the scores.
"""

import tempfile
import time
from pathlib import Path

import dagster as dg

from gaussianfusion_assets.assets.common import CODE_VERSIONS, FLIGHTS, params_source_name, report
from gaussianfusion_assets.resources import FlightsResource, MlflowTracker
from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.flight import rgb_orthophoto
from gaussianfusion_core.integrate import scaled_raster
from gaussianfusion_core.io import read_raster
from gaussianfusion_core.splat.files import png_bytes, read_splats, write_splats
from gaussianfusion_core.splat.initialise import recoloured, splats_from_cloud
from gaussianfusion_core.splat.renders import contact_sheet, flight_views, orthophoto_scores, render_colourings

CLUSTER_COLOURING = "clusters_geometric_kmeans"  # the clustering whose labels the cluster renders show


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["splats"], deps=[params_source_name("splats")],
    description="One Gaussian splat per point of fused_cloud (PCA covariance of k neighbours + λ I, opacity "
                "from density × confidence, coloured by [splats] colour): splats.ply (3DGS layout; origin, CRS "
                "and the extras temperature / colour_known kept) and splats.spz.",
)
def splats(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
           fused_cloud: PointCloud) -> dict:
    started = time.perf_counter()
    manifest = flights.manifest(context.partition_key)
    made = splats_from_cloud(fused_cloud, manifest.params("splats"))
    with tempfile.TemporaryDirectory() as folder:
        files = {name: write_splats(made, Path(folder) / name).read_bytes() for name in ("splats.ply", "splats.spz")}
    report(context, mlflow, manifest, "splats", started,
           {"splats": len(made), "unknown_colour": int(len(made) - made.extras["colour_known"].sum()),
            "ply_bytes": len(files["splats.ply"]), "spz_bytes": len(files["splats.spz"])},
           artifacts=files)
    return files


@dg.asset(
    partitions_def=FLIGHTS, code_version=CODE_VERSIONS["renders"], deps=[params_source_name("renders")],
    ins={"splat_files": dg.AssetIn("splats"),
         "clustered": dg.AssetIn(CLUSTER_COLOURING, metadata={"part": "labelled"})},
    description="The splats rendered in every colouring the flight has (rgb, thermal, the clusters of "
                f"{CLUSTER_COLOURING}) through the nadir and oblique views: <colouring>_<view>.png "
                "(transparent where no splat is) and contact_sheet.png; with an RGB orthophoto, the nadir "
                "render's PSNR against it and a flat mean-colour image's.",
)
def renders(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
            fused_cloud: PointCloud, splat_files: dict, clustered: PointCloud) -> dict:
    started = time.perf_counter()
    manifest = flights.manifest(context.partition_key)
    params = manifest.params("renders")
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "splats.ply"
        path.write_bytes(splat_files["splats.ply"])
        made = read_splats(path)
    labels = clustered.attrs["cluster"] if len(clustered) == len(fused_cloud) and "cluster" in clustered.attrs else None
    images, pairs = render_colourings(made, fused_cloud, labels, flight_views(made, params), params.mode)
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
