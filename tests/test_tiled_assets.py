"""The tiled group's assets (``assets.tiled``) on the IGN flight cut into tiles: each product a folder
of one file per tile and an index, the clusters those of the whole file's clustering, a rerun
recomputing nothing, a flight without ``[tiles]`` not making them, and a stage that fails leaving
no product and the earlier ones in place."""

from __future__ import annotations

import shutil

import dagster as dg
import laspy
import numpy as np
import pandas as pd
import pytest
from sklearn.metrics import adjusted_rand_score

from gaussianfusion_assets.assets.common import TILED_CHAIN, assets_not_made
from gaussianfusion_assets.engine import materialize_flights
from gaussianfusion_assets.settings import Settings
from gaussianfusion_core.cluster import cluster, internal_metrics
from gaussianfusion_core.features import embed
from gaussianfusion_core.flight import load_manifest
from gaussianfusion_core.io import read_cloud
from gaussianfusion_core.io.las_tiles import load_tiled
from gaussianfusion_core.integrate import COMBINATIONS, MODALITY_BITS, fuse
from gaussianfusion_core.project import projection_sample
from gaussianfusion_core.report import tiled_section, view_section
from gaussianfusion_core.splat.files import read_splats
from gaussianfusion_core.tiled_stages import (
    CLUSTER_COLUMN,
    FUSION_COPC,
    FUSION_VPC,
    load_tiled_clustering,
    load_tiled_fusion,
    load_tiled_preparation,
)
from tests.test_tiled_stages import ambiguous_spatial_neighbourhoods, cKDTree_neighbours

IGN = "ign-77055-627760"
LAZ = "test_data_77055_627760_LA93_IGN69.laz"


def tiled_flights(flights_root, tiles: str):
    manifest = flights_root / IGN / "flight.toml"
    manifest.write_text(manifest.read_text() + f"\n[tiles]\n{tiles}\n")
    return flights_root


def settings_for(tmp_path, flights_root) -> Settings:
    """The tiles in the step's process (``tile_workers`` 0): the Dask paths have tests of their own."""
    return Settings(flights_root, tmp_path / "products", tmp_path / "dagster", f"sqlite:///{tmp_path / 'mlflow.db'}",
                    tmp_path / "artifacts", tile_workers=0)


def materialized_tiled(tmp_path, flights_root, flight: str):
    """The tiled group of ``flight`` materialized into fresh stores: the settings, asset → outcome
    and the materialized assets, sorted."""
    settings = settings_for(tmp_path, flights_root)
    with dg.DagsterInstance.ephemeral() as instance:
        outcomes = {o.asset: o for o in materialize_flights(instance, settings, [flight], ["tiled"])}
    return settings, outcomes, sorted(asset for asset, outcome in outcomes.items() if outcome.status == "materialized")


def test_the_tiled_group_clusters_the_lidar_file_as_a_whole_clustering_does_and_a_rerun_recomputes_nothing(
        tmp_path, flights_root):
    """IGN's LiDAR in 25 m tiles with the default halo (the embeddings' ground reach, 31 m), the
    geometric encoder and k-means only: the clusters of the tiled embedding are those of ``cluster``
    over ``embed`` of the file read whole with the manifest's settings (its first seed), but where
    15 nearest spatial neighbours tie; the chains ``[tiles]`` does not name are not made, and
    autzen-bmx, without ``[tiles]``, makes none of the group."""
    chosen = ["lidar_tiles", "fused_tiles", "tiled_splats", "tiled_orthomosaic", "prepared_tiles", "tiled_embeddings_geometric",
              "tiled_clusters_geometric_kmeans", "labelled_tiles", "tiled_clustering_metrics",
              "tiled_projections_geometric"]
    settings = settings_for(tmp_path, tiled_flights(flights_root, 'size = 25.0\nencoders = ["geometric"]\n'
                                                                  'clusterers = ["kmeans"]'))
    with dg.DagsterInstance.ephemeral() as instance:
        first = materialize_flights(instance, settings, [IGN, "autzen-bmx"], ["tiled"])
        made = {o.asset: o.status for o in first if o.flight_id == IGN}
        assert made == {asset: "materialized" if asset in chosen else "not made" for asset in TILED_CHAIN}, \
            [o.error for o in first if o.error]
        assert {o.status for o in first if o.flight_id == "autzen-bmx"} == {"not made"}
        again = materialize_flights(instance, settings, [IGN], ["tiled"])
        assert {o.status for o in again} == {"up to date", "not made"}

    products = settings.products_root / IGN
    assert sorted(path.name for path in products.iterdir()) == sorted(chosen)   # nothing staged left
    tiled = load_tiled(products / "lidar_tiles")
    whole = read_cloud(flights_root / IGN / LAZ)
    assert tiled.grid.size == 25.0 and tiled.grid.halo == 31.0
    assert tiled.points == sum(entry.interior for entry in tiled.tiles) == len(whole)
    manifest = load_manifest(flights_root / IGN)
    params = manifest.params("clusters").for_run("kmeans", manifest.params("clusters").seeds[0])
    features = embed(whole, "geometric", manifest.params("embeddings")).values
    expected = cluster(features, whole.xyz, params)
    result, labels = load_tiled_clustering(products / "tiled_clusters_geometric_kmeans")
    assert result.clusters == expected.clusters and result.chosen["k"] == expected.chosen["k"]
    tied = ambiguous_spatial_neighbourhoods(whole.xyz, params.regularise_k)
    near_tie = tied | np.isin(np.arange(len(whole)), cKDTree_neighbours(whole.xyz, params.regularise_k)[tied].ravel())
    np.testing.assert_array_equal(labels["point"].to_numpy(), np.arange(len(whole)))
    np.testing.assert_array_equal(labels[CLUSTER_COLUMN].to_numpy()[~near_tie], expected.labels[~near_tie])
    for product in ("lidar_tiles", "fused_tiles", "tiled_clusters_geometric_kmeans"):   # a plan view of a sample
        assert (products / product / "plan_view.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    preparation, _ = load_tiled_preparation(products / "prepared_tiles")
    assert preparation.points == len(whole) and preparation.normals_k == manifest.params("prepared_tiles").normals_k
    fusion, fused, numbers = load_tiled_fusion(products / "fused_tiles")
    whole_fused = fuse(manifest, {"lidar": whole}, manifest.params("fused_cloud"))
    assert fusion.points == len(whole) and len(fusion.sources) == 2 and (products / "fused_tiles" / FUSION_VPC).is_file()
    with laspy.open(products / "fused_tiles" / FUSION_COPC) as copc:   # the tiles as one COPC file
        assert copc.header.point_count == fusion.points and copc.header.vlrs[0].user_id == "copc"
    np.testing.assert_array_equal(numbers, np.arange(len(whole)))
    np.testing.assert_allclose(fused.attrs["nir"], whole_fused.attrs["nir"], rtol=0, atol=1 / 65535)   # 16-bit LAZ
    labels_index = load_tiled(products / "labelled_tiles")   # the fused cloud with the one clustering made
    labelled = np.concatenate([laspy.read(products / "labelled_tiles" / entry.path)["cluster_geometric_kmeans"]
                               for entry in labels_index.tiles])
    numbers = np.concatenate([np.load(products / "labelled_tiles" / entry.numbers_path) for entry in labels_index.tiles])
    np.testing.assert_array_equal(labelled[np.argsort(numbers)], labels[CLUSTER_COLUMN].to_numpy())
    assert (products / "labelled_tiles" / "labelled.vpc").is_file()
    # the clustering's row: the whole cloud's internal scores of these labels, its own class scores, its costs
    table = pd.read_csv(products / "tiled_clustering_metrics" / "clustering_metrics.csv")
    costs = pd.read_csv(products / "tiled_clustering_metrics" / "timing.csv")
    assert table[["encoder", "clusterer"]].values.tolist() == [["geometric", "kmeans"]] == \
        costs[["encoder", "clusterer"]].values.tolist()
    internal = internal_metrics(features, labels[CLUSTER_COLUMN].to_numpy(), params.silhouette_sample, params.seed)
    for key, value in internal.items():
        assert table[key][0] == pytest.approx(value, rel=1e-3), key
    assert table["ari"][0] == pytest.approx(result.scores["ari"]) and table["points"][0] == len(whole)
    # the ARI between the manifest's two seeds: scikit-learn's between the whole cloud's labelings of
    # each, but for the near ties (a few hundredths of the points, above)
    other = cluster(features, whole.xyz, manifest.params("clusters").for_run("kmeans", manifest.params("clusters").seeds[1]))
    assert [column for column in table if column.startswith("ari_seed")] == ["ari_seed_42_123"]
    assert table["ari_seed_42_123"][0] == pytest.approx(adjusted_rand_score(expected.labels, other.labels), abs=0.01)
    assert costs["clustering s"][0] > 0 and costs["embedding s"][0] > 0 and costs["training s"][0] == 0
    # the projections of the sample a whole cloud's projections draw, coloured by the tiled clustering
    views = pd.read_parquet(products / "tiled_projections_geometric" / "views.parquet")
    projections = manifest.params("projections")
    np.testing.assert_array_equal(views["point"].to_numpy(), projection_sample(len(whole), projections))
    assert [column for column in views if column != "point"] == \
        [f"{view}_{axis}" for view in projections.views for axis in range(int(view[-2]))]
    assert (products / "tiled_projections_geometric" / "projections.png").read_bytes()[:4] == b"\x89PNG"
    # the report of a flight fused only in tiles: its 3D view draws the labelled tiles' sample (here every
    # point, in the file's order, with its tiled cluster), its tiled section the scores and the projections
    sample = read_cloud(products / "labelled_tiles" / "sample.laz")
    np.testing.assert_array_equal(sample.attrs["cluster_geometric_kmeans"], labels[CLUSTER_COLUMN].to_numpy())
    np.testing.assert_allclose(sample.absolute_xyz, whole.absolute_xyz, rtol=0, atol=1e-9)
    view, tiled_page = view_section(products), tiled_section(products)
    assert "60,000 of 60,653 fused points (a seeded sample of labelled_tiles)" in view.body
    assert "cluster (geometric_kmeans)" in view.body and "ASPRS class" in view.body
    # and the splats of that sample, which tiled_splats keeps: one per sampled point, centred on it
    splat_sample = read_splats(products / "tiled_splats" / "sample.ply")
    fused_sample = read_cloud(products / "fused_tiles" / "sample.laz")
    np.testing.assert_allclose(splat_sample.centres + splat_sample.origin, fused_sample.absolute_xyz, rtol=0, atol=1e-3)
    assert "splats (centres, splat colour)" in view.body
    assert "the clusterings in tiles" in tiled_page.body
    assert "UMAP and t-SNE of the 1 tiled embeddings" in tiled_page.body


@pytest.mark.parametrize("suffix", ["laz", pytest.param("ply", marks=pytest.mark.slow)])   # 38 s each
def test_a_tiled_flight_with_a_thermal_cloud_fuses_it_tile_by_tile_as_the_whole_clouds_fusion_does(
        tmp_path, flights_root, suffix):
    """A flight of the IGN tile's LiDAR and a thermal cloud derived from it (half its points with
    real draped °C, moved by a known motion; ``conftest.derived_thermal_cloud``; as LAZ, and as the
    same points written as PLY, which streams into PLY tiles), in 25 m tiles:
    ``aligned_cloud_tiles`` registers the thermal cloud onto the LiDAR (the whole clouds' transform,
    the samples holding every point), ``tiled_integration_metrics`` measures it before and after
    as ``compare_clouds`` measures the whole clouds (and the report's tiled section shows it with
    the plan views and the residuals of the registered cloud's sample, which are the whole
    registration's, as the 3D view colours them), and ``fused_tiles`` carries its °C and τ, identical to
    ``fuse`` of the whole aligned clouds, and ``labelled_tiles`` carries them with the clusters."""
    import pandas as pd

    from gaussianfusion_core.compare import compare_clouds
    from gaussianfusion_core.integrate import align_sensor_clouds, read_sensor_clouds
    from gaussianfusion_core.report import tiled_section, tiled_view_section
    from gaussianfusion_core.io import read_las, write_las, write_ply
    from gaussianfusion_core.tiled_transfer import load_alignments
    from tests.conftest import derived_thermal_cloud
    from tests.test_tiled_transfer import known_motion

    folder = flights_root / "lidar-thermal-cloud"
    folder.mkdir()
    shutil.copy(flights_root / IGN / LAZ, folder / LAZ)
    derived_thermal_cloud(folder / "thermal.laz", known_motion(read_cloud(folder / LAZ)))
    if suffix == "ply":
        write_ply(read_cloud(folder / "thermal.laz"), folder / "thermal.ply")
    (folder / "flight.toml").write_text(f'[inputs.lidar]\ncloud = "{LAZ}"\n[inputs.thermal]\ncloud = "thermal.{suffix}"\n'
                                        '[sensor_clouds]\nlidar_classes = []\n'
                                        '[tiles]\nsize = 25.0\nencoders = ["geometric"]\nclusterers = ["kmeans"]\n')
    settings, outcomes, made = materialized_tiled(tmp_path, flights_root, folder.name)
    assert made == ["aligned_cloud_tiles", "fused_tiles", "labelled_tiles", "lidar_tiles", "prepared_tiles",
                    "tiled_clustering_metrics", "tiled_clusters_geometric_kmeans", "tiled_embeddings_geometric",
                    "tiled_integration_metrics", "tiled_orthomosaic", "tiled_projections_geometric", "tiled_splats"], \
        [o.error for o in outcomes.values() if o.error]
    manifest = load_manifest(folder)
    sensor = read_sensor_clouds(manifest, manifest.params("sensor_clouds"))
    aligned, results = align_sensor_clouds(sensor.clouds, manifest.params("aligned_clouds"))
    products = settings.products_root / folder.name
    np.testing.assert_array_equal(load_alignments(products / "aligned_cloud_tiles")["thermal"].transform,
                                  results["thermal"].transform)
    table = pd.read_csv(products / "tiled_integration_metrics" / "integration_metrics.csv")
    threshold = manifest.params("integration_metrics").fscore_threshold
    for row, cloud in zip(table.to_dict("records"), (sensor.clouds["thermal"], aligned["thermal"])):
        whole = compare_clouds(cloud, sensor.clouds["lidar"], threshold)
        assert (row["beyond 1"], row["beyond 2"], row["points"]) == (0, 0, whole.points_1)
        for column, name in (("RMSE", "rmse"), ("Chamfer", "chamfer"), ("Hausdorff", "hausdorff"), ("p95", "p95"),
                             ("F-score", "fscore")):
            assert row[column] == pytest.approx(getattr(whole, name), rel=1e-9, abs=1e-12), (row["cloud 1"], column)
    assert table[["batch", "cloud 1", "cloud 2"]].values.tolist() == [
        ["registration", "thermal before registration", "lidar"], ["registration", "thermal", "lidar"],
        ["pairwise", "lidar", "thermal"]]
    pairwise, whole = table.iloc[2], compare_clouds(aligned["lidar"], aligned["thermal"], threshold)   # its table's
    assert (pairwise["beyond 1"], pairwise["beyond 2"], pairwise["points"]) == (0, 0, whole.points_1)
    assert pairwise["RMSE"] == pytest.approx(whole.rmse, rel=1e-9) and pairwise["p95"] == pytest.approx(whole.p95, rel=1e-9)
    section = tiled_section(products)        # the report's: read from the products' small files
    lidar_index = load_tiled(products / "lidar_tiles")
    assert f"{lidar_index.points:,} LiDAR points in {len(lidar_index.tiles)} tiles of 25" in section.body
    assert "<td>thermal before registration</td>" in section.body
    # the plan views of lidar_tiles, fused_tiles, the orthomosaic and the clusters, the projections, and the
    # residuals' histogram and map
    assert section.body.count("<img") == 7 and "UMAP and t-SNE of the 1 tiled embeddings" in section.body
    assert "alt='thermal: residual map of the sample (seen from above)'" in section.body
    # the sample holds every point of the thermal cloud (fewer than 200,000): its residuals are the whole registration's
    residuals = read_cloud(products / "tiled_integration_metrics" / "thermal_residuals.laz")
    np.testing.assert_allclose(residuals.absolute_xyz, aligned["thermal"].absolute_xyz, rtol=0, atol=1e-3)
    np.testing.assert_allclose(residuals.attrs["residual"], aligned["thermal"].attrs["residual"], rtol=1e-5, atol=1e-8)
    view = tiled_view_section(products).body
    assert '"label": "residual (' in view or '"label":"residual (' in view
    whole = read_las(write_las(fuse(manifest, aligned, manifest.params("fused_cloud")), tmp_path / "whole.laz", las14=True))
    fusion, fused, numbers = load_tiled_fusion(products / "fused_tiles")
    np.testing.assert_array_equal(numbers, np.arange(len(whole)))
    assert fusion.clouds == ("thermal [temperature, tau]",) and fusion.transferred[0] > len(whole) // 2
    for name in ("temperature", "tau", "confidence", "source_modality"):
        np.testing.assert_array_equal(fused.attrs[name], whole.attrs[name], err_msg=name)
    labels_index = load_tiled(products / "labelled_tiles")
    temperature = np.concatenate([laspy.read(products / "labelled_tiles" / entry.path)["temperature"]
                                  for entry in labels_index.tiles])
    numbers = np.concatenate([np.load(products / "labelled_tiles" / entry.numbers_path) for entry in labels_index.tiles])
    np.testing.assert_array_equal(temperature[np.argsort(numbers)], whole.attrs["temperature"])


def test_a_tiled_flight_of_three_modalities_fuses_each_combination_with_the_lidar_as_its_whole_fusion(
        tmp_path, flights_root):
    """IGN's LiDAR and RGB and NIR orthophotos with the thermal cloud derived from the LiDAR (as
    above), in 25 m tiles: ``fused_rgb_lidar_tiles``, ``fused_thermal_lidar_tiles`` and
    ``fused_rgb_thermal_tiles`` are ``fuse`` of just those modalities' whole aligned clouds and
    rasters (RGB-L with the orthophotos' colours and no °C, T-L with °C and the LiDAR's own colour
    fields, RGB-T the registered thermal cloud with the orthophotos' colours and its residuals),
    point for point; RGB-T-L is every modality, so ``fused_tiles`` is it and its tiled twin is not made,
    saying so; a flight without thermal makes neither thermal one."""
    from dataclasses import replace

    from gaussianfusion_core.integrate import align_sensor_clouds, read_sensor_clouds
    from gaussianfusion_core.io import read_las, write_las
    from tests.conftest import derived_thermal_cloud
    from tests.test_tiled_transfer import known_motion

    folder = flights_root / IGN
    derived_thermal_cloud(folder / "thermal.laz", known_motion(read_cloud(folder / LAZ)))
    manifest = folder / "flight.toml"
    manifest.write_text(manifest.read_text().replace("[sensor_clouds]", '[inputs.thermal]\ncloud = "thermal.laz"\n\n'
                                                                        "[sensor_clouds]", 1)
                        + '\n[tiles]\nsize = 25.0\nencoders = ["raw"]\nclusterers = ["kmeans"]\n')
    settings, outcomes, made = materialized_tiled(tmp_path, flights_root, IGN)
    assert {"fused_tiles", "fused_rgb_lidar_tiles", "fused_thermal_lidar_tiles",
            "fused_rgb_thermal_tiles"} <= set(made), \
        [o.error for o in outcomes.values() if o.error]
    assert outcomes["fused_rgb_thermal_lidar_tiles"].status == "not made"
    flight = load_manifest(folder)
    assert assets_not_made(flight)["fused_rgb_thermal_lidar_tiles"] == \
        "RGB-T-L is every modality of the flight: fused_tiles is this integration"
    sensor = read_sensor_clouds(flight, flight.params("sensor_clouds"))
    aligned, _ = align_sensor_clouds(sensor.clouds, flight.params("aligned_clouds"))
    products = settings.products_root / IGN
    for combination, present, absent in (("rgb_lidar", ("red", "green", "blue", "nir"), "thermal"),
                                         ("thermal_lidar", ("temperature", "tau", "red", "nir"), "rgb"),
                                         ("rgb_thermal", ("temperature", "tau", "red", "nir", "residual"), "lidar")):
        whole = read_las(write_las(fuse(flight, aligned, flight.params("fused_cloud"), COMBINATIONS[combination]),
                                   tmp_path / f"{combination}.laz", las14=True))
        fusion, fused, numbers = load_tiled_fusion(products / f"fused_{combination}_tiles")
        np.testing.assert_array_equal(numbers, np.arange(len(whole)))
        assert set(fused.attrs) == set(whole.attrs) and ("temperature" in fused.attrs) == (absent != "thermal")
        assert not np.any(fused.attrs["source_modality"] & MODALITY_BITS[absent])   # nothing from the other one
        # RGB-T is the thermal cloud (the orthophotos' colours and NIR on it) moved into the LiDAR's frame, its
        # rasters sampled where the moved points lie: float64 rounding apart from the whole aligned cloud's
        moved = absent == "lidar"
        assert fusion.reference == ("thermal" if moved else "lidar")
        np.testing.assert_allclose(fused.absolute_xyz, whole.absolute_xyz, rtol=0, atol=1e-8)
        for name in (*present, "confidence", "source_modality"):
            np.testing.assert_allclose(fused.attrs[name], whole.attrs[name], rtol=1e-6 if moved else 0,
                                       atol=1e-8 if name == "residual" else 0, err_msg=f"{combination} {name}")
    without = replace(flight, inputs={m: spec for m, spec in flight.inputs.items() if m != "thermal"})
    assert assets_not_made(without)["fused_thermal_lidar_tiles"] == \
        assets_not_made(without)["fused_rgb_thermal_tiles"] == "the flight has no thermal input"
    assert assets_not_made(without)["fused_rgb_lidar_tiles"] == \
        "RGB-L is every modality of the flight: fused_tiles is this integration"


def test_a_tiled_flight_aligns_a_second_cloud_given_as_a_file_or_as_images_and_says_why_not_without_one(
        flights_root):
    """A second modality as a LAS/LAZ or PLY cloud or as images (reconstructed whole, then tiled)
    makes ``aligned_cloud_tiles`` and ``fused_tiles``; a flight with neither (IGN's RGB is an
    orthophoto) makes ``fused_tiles`` from its rasters and no ``aligned_cloud_tiles``, with the line
    the materialize reports; raster-only inputs do not count as a second cloud. Only images bring
    cameras and frames for ``tiled_renders``, ``tiled_splats_optimised`` and ``tiled_render_metrics``."""
    from dataclasses import replace

    from gaussianfusion_assets.assets.common import assets_not_made
    from gaussianfusion_core.tiled_transfer import second_modalities

    manifest = load_manifest(tiled_flights(flights_root, "size = 25.0") / IGN)
    assert second_modalities(manifest) == {}
    assert "fused_tiles" not in assets_not_made(manifest)
    assert assets_not_made(manifest)["aligned_cloud_tiles"] == assets_not_made(manifest)["tiled_integration_metrics"] \
        == "the flight has no cloud or images besides the LiDAR's"
    photos = replace(manifest, inputs={**manifest.inputs, "rgb": replace(manifest.inputs["rgb"], images="photos")})
    ply = replace(manifest, inputs={**manifest.inputs, "rgb": replace(manifest.inputs["rgb"], cloud="rgb.ply")})
    for flight in (photos, ply):
        assert list(second_modalities(flight)) == ["rgb"]
        assert not {"fused_tiles", "aligned_cloud_tiles", "tiled_splats", "tiled_orthomosaic"} & set(assets_not_made(flight))
    for asset in ("tiled_renders", "tiled_splats_optimised", "tiled_render_metrics"):
        assert asset not in assets_not_made(photos)
        assert assets_not_made(ply)[asset] == assets_not_made(manifest)[asset] == \
            "no second modality comes as images: no cameras or frames for the tiled splats"


@pytest.mark.slow   # structure from motion of 29 photos, twice: 60–90 s
def test_a_tiled_flight_whose_rgb_comes_as_photos_reconstructs_them_as_sensor_clouds_does_and_fuses_their_colours(
        tmp_path, flights_root):
    """The lund photos beside a LiDAR stand-in (``conftest.lund_lidar_stand_in``: our SfM cloud of
    those photos, derived, its 977 dense points moved by a known rigid motion, pinned as the
    registration's start) in 25 m tiles with 15 m halos: ``aligned_cloud_tiles`` reconstructs the
    photos whole, the same cloud and frames ``read_sensor_clouds`` reconstructs, keeps the COLMAP
    model and the record, registers the cloud onto the LiDAR with the whole clouds' transform
    (every point in both samples), and ``fused_tiles`` carries its colours, identical to ``fuse`` of
    the whole aligned clouds (the reconstruction written as LAZ 1.4 and read back, as
    ``sensor_clouds`` keeps it); the splats, their orthomosaic and the labelled tiles follow, and
    ``tiled_renders`` shows the splats through four of the photos' cameras (the frames ``renders``
    picks, 512 px wide), each the render of every splat through that camera, byte for byte, scored
    against its photo; ``gaussianfusion render SPLATS --colmap`` of the model moved by the
    registration does so through any of its cameras; ``tiled_splats_optimised`` fits the splats
    to the training photos tile by tile (20 steps per tile at 64 px) and ``tiled_render_metrics``
    scores every 8th photo from the first, above the init-only render."""
    import json

    import pandas as pd

    from PIL import Image

    from gaussianfusion_assets.cli import main as cli_main
    from gaussianfusion_core.integrate import align_sensor_clouds, read_sensor_clouds
    from gaussianfusion_core.io import read_las, write_las
    from gaussianfusion_core.splat.files import render_rgba
    from gaussianfusion_core.splat.frames import model_cameras, read_colmap_model, registered, write_georeference
    from gaussianfusion_core.splat.rasterise import gaussians_from_splats, render
    from gaussianfusion_core.splat.tiled_optimise import load_optimised
    from gaussianfusion_core.splat.tiled_views import load_views, reconstruction_views
    from gaussianfusion_core.tiled_transfer import load_alignments
    from tests.conftest import lund_lidar_stand_in, pinned_motion_toml
    from tests.test_tiled_splats import every_splat

    folder = flights_root / "lund-tiled"
    folder.mkdir()
    shutil.copytree(flights_root / "lund" / "images", folder / "images")
    motion = lund_lidar_stand_in(folder / "lidar.laz", dense_only=True)
    (folder / "flight.toml").write_text(
        '[inputs.lidar]\ncloud = "lidar.laz"\n[inputs.rgb]\nimages = "images"\n[sensor_clouds]\nmax_image_size = 640\n'
        f'{pinned_motion_toml("rgb", motion)}[tiles]\nsize = 25.0\nhalo = 15.0\nencoders = ["raw"]\n'
        'clusterers = ["kmeans"]\n[splats_optimised]\nsteps = 20\nmax_width = 64\n')
    settings, outcomes, made = materialized_tiled(tmp_path, flights_root, folder.name)
    assert made == ["aligned_cloud_tiles", "fused_tiles", "labelled_tiles", "lidar_tiles", "prepared_tiles",
                    "tiled_clustering_metrics", "tiled_clusters_raw_kmeans", "tiled_embeddings_raw",
                    "tiled_integration_metrics", "tiled_orthomosaic", "tiled_projections_raw", "tiled_render_metrics",
                    "tiled_renders", "tiled_splats", "tiled_splats_optimised"], \
        [o.error for o in outcomes.values() if o.error]
    products = settings.products_root / folder.name / "aligned_cloud_tiles"
    alignment = load_alignments(products)["rgb"]
    assert alignment.reconstruction == "rgb_reconstruction" and alignment.source.endswith("images")

    manifest = load_manifest(folder)
    sensor = read_sensor_clouds(manifest, manifest.params("sensor_clouds"))
    rgb = read_las(write_las(sensor.clouds["rgb"], tmp_path / "rgb.laz", las14=True))   # as sensor_clouds keeps it
    kept = read_las(products / "rgb_reconstruction" / "cloud.laz")
    np.testing.assert_array_equal(kept.xyz_relative_to(rgb.origin), rgb.xyz)
    for name in ("red", "green", "blue"):
        np.testing.assert_array_equal(kept.attrs[name], rgb.attrs[name], err_msg=name)
    pd.testing.assert_frame_equal(pd.read_parquet(products / "rgb_reconstruction" / "frames.parquet"),
                                  pd.DataFrame(sensor.frames["rgb"]))
    record = json.loads((products / "rgb_reconstruction" / "reconstruction.json").read_text())
    assert record["registered"] == sensor.reports["rgb"]["registered"] == 29
    assert read_colmap_model(products / "rgb_reconstruction" / "colmap").reconstruction.num_points3D() == len(rgb)

    aligned, results = align_sensor_clouds({"lidar": sensor.clouds["lidar"], "rgb": rgb}, manifest.params("aligned_clouds"))
    assert results["rgb"].verdict == "converged"
    np.testing.assert_array_equal(alignment.transform, results["rgb"].transform)
    assert alignment.sampled == (len(rgb), len(sensor.clouds["lidar"]))
    whole = read_las(write_las(fuse(manifest, aligned, manifest.params("fused_cloud")), tmp_path / "whole.laz", las14=True))
    fusion, fused, numbers = load_tiled_fusion(settings.products_root / folder.name / "fused_tiles")
    np.testing.assert_array_equal(numbers, np.arange(len(whole)))
    assert len(load_tiled(settings.products_root / folder.name / "lidar_tiles").tiles) > 4
    assert fusion.clouds == ("rgb [red, green, blue]",) and 0 < fusion.transferred[0] <= len(whole)
    for name in ("red", "green", "blue", "confidence", "source_modality"):
        np.testing.assert_array_equal(fused.attrs[name], whole.attrs[name], err_msg=name)

    renders = settings.products_root / folder.name / "tiled_renders"
    views = load_views(renders)
    assert [view.name for view in views.views] == ["rgb_01", "rgb_10", "rgb_20", "rgb_29"]   # as renders picks them
    assert all(np.isfinite(view.psnr_db) and 0 < view.ssim < 1 for view in views.views)
    cameras, photos, _ = reconstruction_views(products, settings.products_root / folder.name / "tiled_splats",
                                              manifest.params("renders"))
    every = every_splat(settings.products_root / folder.name / "tiled_splats")
    for camera in cameras:
        assert photos[camera.name].shape == (camera.height, camera.width, 3) and camera.width == 512
        out = render(gaussians_from_splats(every, every.colours()), camera)
        with Image.open(renders / f"{camera.name}.png") as image:
            np.testing.assert_array_equal(np.asarray(image), render_rgba(out.image.numpy(), out.coverage.numpy()))
    moved = registered(read_colmap_model(products / "rgb_reconstruction" / "colmap"), alignment.transform, every.crs)
    (tmp_path / "moved").mkdir()
    moved.reconstruction.write(str(tmp_path / "moved"))
    write_georeference(tmp_path / "moved", moved.origin, moved.crs)
    assert cli_main(["render", str(settings.products_root / folder.name / "tiled_splats"), "--colmap",
                     str(tmp_path / "moved"), "--image", "10.jpg", "--width", "256", "-o", str(tmp_path / "cli")]) == 0
    camera = model_cameras(moved, every.origin, every.crs, ["10.jpg"])[0].resized(256)
    out = render(gaussians_from_splats(every, every.colours()), camera)
    with Image.open(tmp_path / "cli" / "10.png") as image:
        np.testing.assert_array_equal(np.asarray(image), render_rgba(out.image.numpy(), out.coverage.numpy()))

    optimised = load_optimised(settings.products_root / folder.name / "tiled_splats_optimised" / "rgb")
    held_out = sorted(p.name for p in (folder / "images").iterdir())[::8]
    assert set(optimised.training_frames) == {f"{n:02d}.jpg" for n in range(1, 30)} - set(held_out)
    assert {fit.steps for fit in optimised.tiles if fit.ended_by != "unseen"} == {20}
    scores = pd.read_csv(settings.products_root / folder.name / "tiled_render_metrics" / "render_metrics.csv")
    assert scores["frame"].tolist() == held_out and (scores["modality"] == "rgb").all()
    assert scores["optimised_psnr_db"].mean() > scores["init_psnr_db"].mean()


def test_a_tiled_stage_that_fails_names_the_tile_leaves_no_product_and_keeps_the_earlier_ones(tmp_path, flights_root):
    """A 2 m halo cannot hold the ground's reach: ``lidar_tiles`` is made, every stage over it fails
    with one line naming the tiles' index, and no product or staging folder of theirs is left."""
    settings = settings_for(tmp_path, tiled_flights(flights_root, 'size = 25.0\nhalo = 2.0\nencoders = ["geometric"]'))
    with dg.DagsterInstance.ephemeral() as instance:
        outcomes = {o.asset: o for o in materialize_flights(instance, settings, [IGN], ["tiled"])}
    assert outcomes["lidar_tiles"].status == "materialized"
    failed = outcomes["tiled_embeddings_geometric"]
    assert failed.status == "failed" and "tiles.json" in failed.error and "halo (2)" in failed.error
    assert "\n" not in failed.error
    assert {outcomes[f"tiled_clusters_geometric_{method}"].status for method in ("kmeans", "dbscan", "hdbscan")} \
        == {"not run"}
    left = sorted(path.name for path in (settings.products_root / IGN).iterdir())
    assert "tiled_embeddings_geometric" not in left and not [name for name in left if name.startswith(".")]
    assert "lidar_tiles" in left


def test_the_tiled_group_holds_exactly_the_chain_that_flights_make_or_not():
    """``TILED_CHAIN`` (what ``assets_not_made`` leaves out) names the tiled group's assets, no more, no fewer."""
    from gaussianfusion_assets.engine import ASSET_GROUPS

    assert sorted(key.path[-1] for key, group in ASSET_GROUPS.items() if group == "tiled") == sorted(TILED_CHAIN)


@pytest.mark.slow   # about 37 s (stop 37, in the suite): the default suite keeps under its 10 minutes
def test_a_tiled_flight_trains_a_learned_encoder_on_its_tiles_and_clusters_its_embedding_as_the_whole_clouds(
        tmp_path, flights_root):
    """IGN in 25 m tiles with 20 m halos, pointnet (a short training on 64-point patches) and
    k-means: ``tiled_encoder_pointnet`` trains on every tile (the sample holds the whole cloud),
    ``tiled_embeddings_pointnet`` is the whole fused cloud embedded in one piece under the local
    tokenisation, and its clusters agree with ``cluster`` over that embedding (ARI ≥ 0.99, by
    scikit-learn); a rerun recomputes nothing, and a flight whose fusion is not tiled makes none of them."""
    from dataclasses import replace

    from sklearn.metrics import adjusted_rand_score

    from gaussianfusion_assets.assets.common import assets_not_made
    from gaussianfusion_core.encoders import get_encoder, training
    from gaussianfusion_core.tiled_encoders import TRAINING_RECORD, TiledTraining
    from gaussianfusion_core.tiled_stages import load_tiled_embedding
    from tests.test_tiled_encoders import whole_embedding

    path = flights_root / IGN / "flight.toml"
    text = path.read_text().replace("[encoders.pointnet]\nsteps = 60",
                                    "[encoders.pointnet]\nsteps = 5\npatch_points = 64\ngroups = 16\ngroup_points = 16")
    path.write_text(text + '\n[tiles]\nsize = 25.0\nhalo = 20.0\nencoders = ["pointnet"]\nclusterers = ["kmeans"]\n')
    chosen = ["lidar_tiles", "fused_tiles", "tiled_splats", "tiled_orthomosaic", "prepared_tiles", "tiled_encoder_pointnet",
              "tiled_embeddings_pointnet", "tiled_clusters_pointnet_kmeans", "labelled_tiles",
              "tiled_clustering_metrics", "tiled_projections_pointnet"]
    settings = settings_for(tmp_path, flights_root)
    with dg.DagsterInstance.ephemeral() as instance:
        first = materialize_flights(instance, settings, [IGN], ["tiled"])
        assert {o.asset: o.status for o in first} == \
            {asset: "materialized" if asset in chosen else "not made" for asset in TILED_CHAIN}, \
            [o.error for o in first if o.error]
        assert {o.status for o in materialize_flights(instance, settings, [IGN], ["tiled"])} == {"up to date", "not made"}
    products = settings.products_root / IGN
    model = products / "tiled_encoder_pointnet"
    trained = training.load(get_encoder("pointnet"), (model / "weights.safetensors").read_bytes())
    record = TiledTraining.from_json((model / TRAINING_RECORD).read_bytes())
    expected, whole = whole_embedding(products / "fused_tiles", trained, record)
    assert record.points == len(whole) and record.reach < 20.0
    _, table = load_tiled_embedding(products / "tiled_embeddings_pointnet")
    np.testing.assert_allclose(table.drop(columns="point").to_numpy(), expected, rtol=0, atol=1e-5)
    manifest = load_manifest(flights_root / IGN)
    params = manifest.params("clusters").for_run("kmeans", manifest.params("clusters").seeds[0])
    _, labels = load_tiled_clustering(products / "tiled_clusters_pointnet_kmeans")
    assert adjusted_rand_score(cluster(expected, whole.xyz, params).labels, labels[CLUSTER_COLUMN].to_numpy()) >= 0.99
    costs = pd.read_csv(products / "tiled_clustering_metrics" / "timing.csv")   # tokenisation: within the embedding
    assert costs["training s"][0] > 0 and np.isnan(costs["tokenisation s"][0]) and costs["embedding s"][0] > 0
    assert costs["total s"][0] == pytest.approx(costs[["training s", "embedding s", "clustering s"]].iloc[0].sum())
    photos = replace(manifest, inputs={**manifest.inputs, "rgb": replace(manifest.inputs["rgb"], images="photos")})
    learned = {"tiled_encoder_pointnet", "tiled_embeddings_pointnet", "tiled_clusters_pointnet_kmeans"}
    assert not learned & set(assets_not_made(photos))   # a second modality from images is fused tile by tile too


@pytest.mark.slow   # about 27 s (stop 37, in the suite): the default suite keeps under its 10 minutes
def test_a_tiled_flight_with_a_previous_epoch_makes_the_change_groups_m3c2_tile_by_tile(tmp_path, flights_root):
    """The Autzen BMX track's two real epochs (2023 against 2010) in 8 m tiles with 20 m halos and its
    manifest's scales (0: from the 2010 spacing): ``tiled_change_distances`` holds the core points of
    ``change_distances`` (``integrate.change_against_previous_epoch`` of the epochs read whole) with
    the same M3C2 fields; a rerun recomputes nothing; IGN, without a previous epoch, makes neither."""
    from scipy.spatial import cKDTree

    from gaussianfusion_core.compare import M3C2_FIELDS
    from gaussianfusion_core.integrate import change_against_previous_epoch
    from gaussianfusion_core.tiled_change import load_tiled_change

    manifest = flights_root / "autzen-bmx" / "flight.toml"
    manifest.write_text(manifest.read_text() + '\n[tiles]\nsize = 8.0\nhalo = 20.0\nencoders = ["raw"]\n'
                                                'clusterers = ["kmeans"]\n')
    settings = settings_for(tmp_path, flights_root)
    chain = ("lidar_tiles", "previous_epoch_tiles", "tiled_change_distances")
    with dg.DagsterInstance.ephemeral() as instance:
        first = {o.asset: o for o in materialize_flights(instance, settings, ["autzen-bmx"], ["tiled"])}
        assert {asset: first[asset].status for asset in chain} == dict.fromkeys(chain, "materialized"), \
            [o.error for o in first.values() if o.error]
        again = materialize_flights(instance, settings, ["autzen-bmx"], ["tiled"])
        assert {o.status for o in again} <= {"up to date", "not made"}
    products = settings.products_root / "autzen-bmx"
    flight = load_manifest(flights_root / "autzen-bmx")
    whole = change_against_previous_epoch(flight, {"lidar": read_cloud(flight.inputs["lidar"].cloud)},
                                          flight.params("change_distances"))
    change, tiled, _ = load_tiled_change(products / "tiled_change_distances")
    assert len(change.tiles) >= 12 and change.points == len(whole) > 300 and change.spacing > 0
    offset, nearest = cKDTree(whole.xyz).query(tiled.xyz_relative_to(whole.origin))
    assert offset.max() <= 0.005 * np.sqrt(3) + 1e-9   # the LAZ's 1 cm
    np.testing.assert_array_equal(np.sort(nearest), np.arange(len(whole)))   # each core point once
    for name in M3C2_FIELDS:
        np.testing.assert_allclose(tiled.attrs[name], whole.attrs[name][nearest], rtol=0, atol=1e-9, equal_nan=True,
                                   err_msg=name)
    assert (products / "tiled_change_distances" / "change.vpc").is_file()
    assert (products / "tiled_change_distances" / "plan_view.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    not_made = assets_not_made(load_manifest(tiled_flights(flights_root, "size = 25.0") / IGN))
    assert not_made["previous_epoch_tiles"] == not_made["tiled_change_distances"] == "[inputs.lidar] has no previous_epoch"
