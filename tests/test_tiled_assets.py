"""The tiled group's assets (``assets.tiled``) on the IGN flight cut into tiles: each product a folder
of one file per tile and an index, the clusters those of the whole file's clustering, a rerun
recomputing nothing, a flight without ``[tiles]`` not making them, and a stage that fails leaving
no product and the earlier ones in place."""

from __future__ import annotations

import shutil

import dagster as dg
import laspy
import numpy as np
import pytest

from gaussianfusion_assets.assets.common import TILED_CHAIN, assets_not_made
from gaussianfusion_assets.engine import materialize_flights
from gaussianfusion_assets.settings import Settings
from gaussianfusion_core.cluster import cluster
from gaussianfusion_core.features import embed
from gaussianfusion_core.flight import load_manifest
from gaussianfusion_core.io import read_cloud
from gaussianfusion_core.io.las_tiles import load_tiled
from gaussianfusion_core.integrate import fuse
from gaussianfusion_core.tiled_stages import (
    CLUSTER_COLUMN,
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


def test_the_tiled_group_clusters_the_lidar_file_as_a_whole_clustering_does_and_a_rerun_recomputes_nothing(
        tmp_path, flights_root):
    """IGN's LiDAR in 25 m tiles with the default halo (the embeddings' ground reach, 31 m), the
    geometric encoder and k-means only: the clusters of the tiled embedding are those of ``cluster``
    over ``embed`` of the file read whole with the manifest's settings (its first seed), but where
    15 nearest spatial neighbours tie; the chains ``[tiles]`` does not name are not made, and
    autzen-bmx, without ``[tiles]``, makes none of the group."""
    chosen = ["lidar_tiles", "fused_tiles", "tiled_splats", "tiled_orthomosaic", "prepared_tiles", "tiled_embeddings_geometric",
              "tiled_clusters_geometric_kmeans", "labelled_tiles"]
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
    expected = cluster(embed(whole, "geometric", manifest.params("embeddings")).values, whole.xyz, params)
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
    np.testing.assert_array_equal(numbers, np.arange(len(whole)))
    np.testing.assert_allclose(fused.attrs["nir"], whole_fused.attrs["nir"], rtol=0, atol=1 / 65535)   # 16-bit LAZ
    labels_index = load_tiled(products / "labelled_tiles")   # the fused cloud with the one clustering made
    labelled = np.concatenate([laspy.read(products / "labelled_tiles" / entry.path)["cluster_geometric_kmeans"]
                               for entry in labels_index.tiles])
    numbers = np.concatenate([np.load(products / "labelled_tiles" / entry.numbers_path) for entry in labels_index.tiles])
    np.testing.assert_array_equal(labelled[np.argsort(numbers)], labels[CLUSTER_COLUMN].to_numpy())
    assert (products / "labelled_tiles" / "labelled.vpc").is_file()


@pytest.mark.parametrize("suffix", ["laz", pytest.param("ply", marks=pytest.mark.slow)])   # 38 s each
def test_a_tiled_flight_with_a_thermal_cloud_fuses_it_tile_by_tile_as_the_whole_clouds_fusion_does(
        tmp_path, flights_root, suffix):
    """A flight of the IGN tile's LiDAR and a thermal cloud derived from it (half its points with
    real draped °C, moved by a known motion; ``conftest.derived_thermal_cloud``; as LAZ, and as the
    same points written as PLY, which streams into PLY tiles), in 25 m tiles:
    ``aligned_cloud_tiles`` registers the thermal cloud onto the LiDAR (the whole clouds' transform,
    the samples holding every point) and ``fused_tiles`` carries its °C and τ, identical to
    ``fuse`` of the whole aligned clouds, and ``labelled_tiles`` carries them with the clusters."""
    from gaussianfusion_core.integrate import align_sensor_clouds, read_sensor_clouds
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
    settings = settings_for(tmp_path, flights_root)
    with dg.DagsterInstance.ephemeral() as instance:
        outcomes = {o.asset: o for o in materialize_flights(instance, settings, [folder.name], ["tiled"])}
    made = sorted(asset for asset, outcome in outcomes.items() if outcome.status == "materialized")
    assert made == ["aligned_cloud_tiles", "fused_tiles", "labelled_tiles", "lidar_tiles", "prepared_tiles",
                    "tiled_clusters_geometric_kmeans", "tiled_embeddings_geometric", "tiled_orthomosaic", "tiled_splats"], \
        [o.error for o in outcomes.values() if o.error]
    manifest = load_manifest(folder)
    sensor = read_sensor_clouds(manifest, manifest.params("sensor_clouds"))
    aligned, results = align_sensor_clouds(sensor.clouds, manifest.params("aligned_clouds"))
    products = settings.products_root / folder.name
    np.testing.assert_array_equal(load_alignments(products / "aligned_cloud_tiles")["thermal"].transform,
                                  results["thermal"].transform)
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


def test_a_tiled_flight_whose_second_cloud_comes_as_images_does_not_make_the_tiled_fusion_and_says_why(
        flights_root):
    """A cloud reconstructed from images is made whole: neither ``aligned_cloud_tiles`` nor
    ``fused_tiles`` is made (the rest of the tiled group is), with the line the materialize
    reports, while a PLY cloud streams into tiles; a flight with no second cloud makes no
    ``aligned_cloud_tiles``."""
    from dataclasses import replace

    from gaussianfusion_assets.assets.common import assets_not_made

    manifest = load_manifest(tiled_flights(flights_root, "size = 25.0") / IGN)
    assert "fused_tiles" not in assets_not_made(manifest)
    assert assets_not_made(manifest)["aligned_cloud_tiles"] == "the flight has no cloud besides the LiDAR's"
    photos = replace(manifest, inputs={**manifest.inputs, "rgb": replace(manifest.inputs["rgb"], images="photos")})
    ply = replace(manifest, inputs={**manifest.inputs, "rgb": replace(manifest.inputs["rgb"], cloud="rgb.ply")})
    assert not {"fused_tiles", "aligned_cloud_tiles"} & set(assets_not_made(ply))
    not_made = assets_not_made(photos)
    assert not_made["fused_tiles"] == not_made["aligned_cloud_tiles"] == \
        "the rgb cloud is reconstructed from images whole (sensor_clouds): fused_cloud fuses it"
    assert "lidar_tiles" not in not_made and "prepared_tiles" not in not_made
    assert not_made["labelled_tiles"] == "no tiled fused cloud to label (fused_tiles is not made)"
    assert not_made["tiled_splats"] == "no tiled fused cloud to make splats of (fused_tiles is not made)"
    assert not_made["tiled_orthomosaic"] == "no tiled splats to render (fused_tiles is not made)"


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
              "tiled_embeddings_pointnet", "tiled_clusters_pointnet_kmeans", "labelled_tiles"]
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
    photos = replace(manifest, inputs={**manifest.inputs, "rgb": replace(manifest.inputs["rgb"], images="photos")})
    learned = ("tiled_encoder_pointnet", "tiled_embeddings_pointnet", "tiled_clusters_pointnet_kmeans")
    not_made = assets_not_made(photos)
    assert {asset: not_made.get(asset) for asset in learned} \
        == {asset: "no tiled fused cloud to train pointnet on (fused_tiles is not made)" for asset in learned}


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
