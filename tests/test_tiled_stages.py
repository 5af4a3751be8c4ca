"""Stages tile by tile on the IGN fixture tile (60,653 real points): the descriptors of a tiled
file against those of the whole file read at once, point for point, at the tile borders too."""

from __future__ import annotations

import numpy as np
import pytest

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.features import DescriptorParams, embed
from gaussianfusion_core.io import read_cloud
from gaussianfusion_core.io.las_tiles import tile_las
from gaussianfusion_core.tiled_stages import POINT_COLUMN, embed_tiles, load_tiled_embedding
from tests.conftest import FLIGHTS

IGN_LAZ = FLIGHTS / "ign-77055-627760" / "test_data_77055_627760_LA93_IGN69.laz"
#: A ground window of 6 m on 1 m cells reaches 7 m: 15 m tiles with 8 m halos.
PARAMS = DescriptorParams(ground_cell=1.0, ground_window=6.0)
SIZE, HALO = 15.0, 8.0


@pytest.fixture(scope="module")
def tiles(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tiled-stages") / "tiles"
    return folder, tile_las(IGN_LAZ, folder, SIZE, HALO, chunk_points=20_000)


def ambiguous_neighbourhoods(cloud) -> np.ndarray:
    """(N,) bool: points whose k nearest neighbours are not one set at some scale k — the k-th and
    the (k+1)-th lie at the same float32 distance, so which one a KD-tree returns depends on the
    tree (the whole's, or a tile's). The coordinates as the descriptors take them: float32 from the
    mean."""
    import pgeof

    xyz = (cloud.xyz - cloud.xyz.mean(axis=0)).astype(np.float32)
    squared = pgeof.knn_search(xyz, xyz, max(PARAMS.scales) + 1)[1]
    return np.any([squared[:, k - 1] == squared[:, k] for k in PARAMS.scales], axis=0)


@pytest.mark.parametrize("encoder", ["raw", "geometric"])
def test_tiled_descriptors_equal_the_whole_files_point_for_point_and_along_tile_borders(tmp_path, tiles, encoder):
    """Equal within float32 rounding (1e-4 in standardised units), except at the few points whose
    neighbourhoods are ambiguous (a tie at a scale's k-th distance: 64 of 60,653 here)."""
    folder, tiled = tiles
    whole = read_cloud(IGN_LAZ)
    expected = embed(whole, encoder, PARAMS)
    written = embed_tiles(folder, tmp_path / "embedding", encoder, PARAMS)
    index, table = load_tiled_embedding(tmp_path / "embedding")
    assert index == written and len(tiled.tiles) > 9 and written.points == len(whole)
    np.testing.assert_array_equal(table[POINT_COLUMN].to_numpy(), np.arange(len(whole)))   # every point once
    assert index.names == expected.names and index.groups == expected.groups
    values = table[list(index.names)].to_numpy()
    near_border = tiled.grid.distance_to_edge(whole.xyz[:, :2]) < 1.0   # where a seam would show
    assert near_border.sum() > 5000
    kept = ~ambiguous_neighbourhoods(whole) if encoder == "geometric" else np.ones(len(whole), dtype=bool)
    assert kept.mean() > 0.998
    np.testing.assert_allclose(values[kept], expected.values[kept], rtol=0, atol=1e-4)
    np.testing.assert_allclose(values[kept & near_border], expected.values[kept & near_border], rtol=0, atol=1e-4)


def test_a_halo_narrower_than_the_grounds_reach_is_refused_before_any_work(tmp_path, tiles):
    folder, _ = tiles
    with pytest.raises(InputError, match=r"halo \(8\) is narrower than the ground's reach \(31"):
        embed_tiles(folder, tmp_path / "embedding", "geometric", DescriptorParams())
    assert not (tmp_path / "embedding").exists() and list(tmp_path.iterdir()) == []


def test_a_halo_narrower_than_the_neighbourhoods_is_refused_naming_the_tile(tmp_path):
    """Tiles of 15 m with 1 m halos: the 60 nearest neighbours of points near a border reach
    farther than 1 m (a ground window of 0 cells needs no halo of its own)."""
    folder = tmp_path / "tiles"
    tile_las(IGN_LAZ, folder, SIZE, 1.0)
    with pytest.raises(InputError, match=r"tile \d+: \d+ points have their 60 nearest neighbours farther than the "
                                         r"halo reaches .* away; halo 1\)"):
        embed_tiles(folder, tmp_path / "embedding", "geometric", DescriptorParams(ground_cell=0.5, ground_window=0.25))
    assert not (tmp_path / "embedding").exists()


def test_the_embed_command_embeds_a_folder_of_tiles_and_refuses_a_fused_cloud_for_a_descriptor_in_one_line(
        tmp_path, capsys):
    """``embed TILES --encoder geometric``: the whole file's descriptors but where neighbourhoods
    tie; ``--fused`` with a descriptor is one line, exit 2, no folder (a learned encoder over tiles
    has tests of its own, ``test_tiled_encoders.py``)."""
    import json

    from gaussianfusion_assets.cli import main

    assert main(["tile", str(IGN_LAZ), "-o", str(tmp_path / "tiles"), "--size", "25", "--halo", "32"]) == 0
    capsys.readouterr()
    assert main(["embed", str(tmp_path / "tiles"), "--encoder", "geometric", "-o", str(tmp_path / "out"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    index, table = load_tiled_embedding(tmp_path / "out")
    assert summary["points"] == len(table) == len(read_cloud(IGN_LAZ)) and summary["tiles"] == len(index.tiles) > 1
    whole = read_cloud(IGN_LAZ)
    kept = ~ambiguous_neighbourhoods(whole)
    np.testing.assert_allclose(table[list(index.names)].to_numpy()[kept], embed(whole, "geometric").values[kept],
                               rtol=0, atol=1e-4)
    assert main(["embed", str(tmp_path / "tiles"), "--encoder", "geometric", "--fused", str(tmp_path / "tiles"),
                 "-o", str(tmp_path / "other")]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "--fused applies to a learned encoder" in error[0]
    assert not (tmp_path / "other").exists()


@pytest.fixture(scope="module")
def tiled_embedding(tiles, tmp_path_factory):
    folder, _ = tiles
    out = tmp_path_factory.mktemp("tiled-embedding") / "embedding"
    embed_tiles(folder, out, "geometric", PARAMS)
    return out


def ambiguous_spatial_neighbourhoods(xyz: np.ndarray, k: int) -> np.ndarray:
    """(N,) bool: points whose k-th and (k+1)-th nearest neighbours lie at the same distance, so
    that which k vote depends on the KD-tree (the whole cloud's, or a tile's)."""
    from scipy.spatial import cKDTree

    distance = cKDTree(xyz).query(xyz, k=k + 1)[0]
    return distance[:, k - 1] == distance[:, k]


@pytest.mark.parametrize("method", ["kmeans", "dbscan", "hdbscan"])
def test_tiled_clusters_equal_the_whole_clouds_clustering_of_the_same_embedding(tmp_path, tiles, tiled_embedding, method):
    """The tiled clustering of a tiled embedding against ``cluster`` of that embedding read whole
    (the same features, so the stage alone is compared): the same sample, fit, K or eps, and
    every point's label after the spatial vote, renumbered alike, but where a point's 15 nearest
    spatial neighbours tie (and the points whose votes read theirs); the scores added up over the
    tiles equal those of the labels whole (ARI and NMI: scikit-learn's)."""
    from sklearn.metrics import adjusted_rand_score, normalized_mutual_info_score

    from gaussianfusion_core.cluster import cluster, cluster_params, external_metrics
    from gaussianfusion_core.tiled_stages import CLUSTER_COLUMN, cluster_tiles, load_tiled_clustering

    folder, tiled = tiles
    index, table = load_tiled_embedding(tiled_embedding)
    whole = read_cloud(IGN_LAZ)
    params = cluster_params(method, sample_size=5000, seed=3)
    expected = cluster(table[list(index.names)].to_numpy(np.float32), whole.xyz, params)
    written = cluster_tiles(folder, tiled_embedding, tmp_path / "clusters", params)
    result, labels = load_tiled_clustering(tmp_path / "clusters")
    assert result == written and result.points == len(whole) and result.tiles == index.tiles
    np.testing.assert_array_equal(labels["point"].to_numpy(), np.arange(len(whole)))
    assert result.clusters == expected.clusters >= 2
    for key in ("k", "eps", "min_cluster_size", "sample_points"):
        assert result.chosen.get(key) == expected.chosen.get(key)
    tied = ambiguous_spatial_neighbourhoods(whole.xyz, params.regularise_k)
    near_tie = tied | np.isin(np.arange(len(whole)),
                              cKDTree_neighbours(whole.xyz, params.regularise_k)[tied].ravel())
    got = labels[CLUSTER_COLUMN].to_numpy()
    assert near_tie.mean() < 0.02
    np.testing.assert_array_equal(got[~near_tie], expected.labels[~near_tie])
    assert (got == expected.labels).mean() > 0.995
    assert result.noise_percent == pytest.approx(expected.noise_percent)
    # the scores added up from each tile's (cluster, class) counts against the whole cloud's labels'
    truth = external_metrics(got, whole.attrs["classification"])
    assert result.scores.keys() == truth.keys()
    for key, value in truth.items():
        assert result.scores[key] == (pytest.approx(value, abs=1e-12) if isinstance(value, float) else value), key
    scored = ~np.isin(whole.attrs["classification"], (1, 7, 18)) & (whole.attrs["classification"] < 64)
    assert result.scores["ari"] == pytest.approx(adjusted_rand_score(whole.attrs["classification"][scored],
                                                                     got[scored]), abs=1e-12)
    assert result.scores["nmi"] == pytest.approx(normalized_mutual_info_score(whole.attrs["classification"][scored],
                                                                              got[scored]), abs=1e-12)


@pytest.mark.parametrize("method", ["kmeans", "hdbscan"])
def test_a_tiled_clusterings_other_seeds_agree_with_it_as_their_own_tiled_clusterings_do(
        tmp_path, tiles, tiled_embedding, method):
    """Seeds 3 (the product's), 11 and 5 in one tiled clustering: its labels are those of seed 3
    alone, byte for byte, and its ARI between every two seeds is scikit-learn's between the labels
    of those seeds' own tiled clusterings, keyed as a whole cloud's clustering table keys it."""
    from sklearn.metrics import adjusted_rand_score

    from gaussianfusion_core.cluster import cluster_params, seed_agreement
    from gaussianfusion_core.tiled_stages import CLUSTER_COLUMN, cluster_tiles, load_tiled_clustering

    folder, _ = tiles
    labels = {}
    for seed in (3, 11, 5):
        cluster_tiles(folder, tiled_embedding, tmp_path / f"seed_{seed}", cluster_params(method, sample_size=3000,
                                                                                          seed=seed))
        labels[seed] = load_tiled_clustering(tmp_path / f"seed_{seed}")[1][CLUSTER_COLUMN].to_numpy()
    together = cluster_tiles(folder, tiled_embedding, tmp_path / "together",
                             cluster_params(method, sample_size=3000, seed=3), other_seeds=(11, 5, 3))
    for name in (path.name for path in (tmp_path / "seed_3").glob("clusters_*.parquet")):
        assert (tmp_path / "together" / name).read_bytes() == (tmp_path / "seed_3" / name).read_bytes(), name
    assert sorted(path.name for path in (tmp_path / "together").iterdir()) == \
        sorted(path.name for path in (tmp_path / "seed_3").iterdir())
    assert list(together.seed_agreement) == list(seed_agreement(labels)) == \
        ["ari_seed_3_5", "ari_seed_3_11", "ari_seed_5_11"]
    for name, (first, second) in zip(together.seed_agreement, [(3, 5), (3, 11), (5, 11)]):
        assert together.seed_agreement[name] == pytest.approx(adjusted_rand_score(labels[first], labels[second]),
                                                              abs=1e-12)
    assert load_tiled_clustering(tmp_path / "seed_3")[0].seed_agreement is None


def cKDTree_neighbours(xyz: np.ndarray, k: int) -> np.ndarray:
    from scipy.spatial import cKDTree

    return cKDTree(xyz).query(xyz, k=k)[1]


def test_a_halo_narrower_than_the_votes_neighbourhoods_is_refused_naming_the_tile_and_leaves_no_folder(tmp_path):
    """Tiles with 0.05 m halos (the raw embedding needs none): the 15 nearest spatial neighbours of
    the points along a border reach past it."""
    from gaussianfusion_core.cluster import cluster_params
    from gaussianfusion_core.tiled_stages import cluster_tiles

    tile_las(IGN_LAZ, tmp_path / "tiles", SIZE, 0.05)
    embed_tiles(tmp_path / "tiles", tmp_path / "embedding", "raw")
    with pytest.raises(InputError, match=r"tile \d+: \d+ points have their 15 nearest neighbours farther than the "
                                         r"halo reaches .* away; halo 0.05\)"):
        cluster_tiles(tmp_path / "tiles", tmp_path / "embedding", tmp_path / "clusters",
                      cluster_params("kmeans", k=4, sample_size=2000))
    assert not (tmp_path / "clusters").exists()
    assert not [path for path in tmp_path.iterdir() if path.name.startswith(".clusters")]


def test_the_cluster_command_clusters_a_folder_of_tiles_over_its_embedding_and_needs_that_embedding(
        tmp_path, tiles, tiled_embedding, capsys):
    import json

    from gaussianfusion_assets.cli import main
    from gaussianfusion_core.cluster import cluster, cluster_params, internal_metrics
    from gaussianfusion_core.tiled_stages import CLUSTER_COLUMN, load_tiled_clustering

    folder, _ = tiles
    assert main(["cluster", str(folder), "--embedding", str(tiled_embedding), "--clusterer", "kmeans", "--k", "4",
                 "--sample-size", "3000", "--seed", "5", "-o", str(tmp_path / "clusters"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    index, table = load_tiled_embedding(tiled_embedding)
    result, labels = load_tiled_clustering(tmp_path / "clusters")
    whole = read_cloud(IGN_LAZ)
    expected = cluster(table[list(index.names)].to_numpy(np.float32), whole.xyz,
                       cluster_params("kmeans", k=4, sample_size=3000, seed=5))
    assert summary["points"] == len(whole) and summary["clusters"] == result.clusters == 4 and summary["k"] == 4
    assert summary["ari"] == result.scores["ari"] and summary["miou"] == result.scores["miou"]
    assert (labels[CLUSTER_COLUMN].to_numpy() == expected.labels).mean() > 0.995
    scores = internal_metrics(table[list(index.names)].to_numpy(np.float32), labels[CLUSTER_COLUMN].to_numpy(),
                              seed=5)   # as the whole cloud's command scores its labels
    assert summary["silhouette"] == pytest.approx(scores["silhouette"], abs=1e-6)
    assert summary["calinski_harabasz"] == pytest.approx(scores["calinski_harabasz"], rel=1e-6)
    assert main(["cluster", str(folder), "-o", str(tmp_path / "other")]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "give --embedding FOLDER" in error[0]
    assert not (tmp_path / "other").exists()


def test_tiled_outliers_and_normals_equal_the_whole_files(tmp_path, tiles):
    """``prepare_tiles`` against ``prep.statistical_outliers`` and ``prep.estimate_normals`` of the
    whole file: the same outliers but where a point's distance lies within 1e-9 of the threshold
    (the tiles merge moments, the whole takes NumPy's mean and std), and the same normals within
    1e-5 but where a point's 20 nearest neighbours tie; towards a sensor position too."""
    from gaussianfusion_core.prep import estimate_normals, statistical_outliers
    from gaussianfusion_core.tiled_stages import load_tiled_preparation, prepare_tiles

    folder, _ = tiles
    whole = read_cloud(IGN_LAZ)
    tied = ambiguous_spatial_neighbourhoods(whole.xyz, 20)
    assert tied.mean() < 0.02
    for towards in (None, whole.origin + whole.xyz.mean(axis=0) + np.array([0.0, 0.0, 500.0])):
        written = prepare_tiles(folder, tmp_path / "prepared", towards=towards)
        index, table = load_tiled_preparation(tmp_path / "prepared")
        assert index == written and index.points == len(whole)
        np.testing.assert_array_equal(table["point"].to_numpy(), np.arange(len(whole)))
        from scipy.spatial import cKDTree

        distance = cKDTree(whole.xyz).query(whole.xyz, k=9)[0][:, 1:].mean(axis=1)
        threshold = distance.mean() + 3.0 * distance.std()
        assert index.threshold == pytest.approx(threshold, abs=1e-9)
        expected = statistical_outliers(whole)
        clear = np.abs(distance - threshold) > 1e-9
        assert expected.sum() > 10
        np.testing.assert_array_equal(table["outlier"].to_numpy()[clear], expected[clear])
        assert index.outliers == int(table["outlier"].sum())
        normals = estimate_normals(whole, towards=towards)
        got = table[["normal_x", "normal_y", "normal_z"]].to_numpy()
        want = np.column_stack([normals.attrs[f"normal_{axis}"] for axis in "xyz"])
        np.testing.assert_allclose(got[~tied], want[~tied], rtol=0, atol=1e-5)


def test_the_prepare_command_writes_a_folder_of_tiles_outliers_and_normals_and_refuses_bad_settings(tmp_path, tiles,
                                                                                                      capsys):
    import json

    from gaussianfusion_assets.cli import main
    from gaussianfusion_core.prep import statistical_outliers
    from gaussianfusion_core.tiled_stages import load_tiled_preparation

    folder, _ = tiles
    assert main(["prepare", str(folder), "-o", str(tmp_path / "prepared"), "--outlier-k", "6", "--multiplier", "2.5",
                 "--towards", "0,0,10000", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    index, table = load_tiled_preparation(tmp_path / "prepared")
    whole = read_cloud(IGN_LAZ)
    expected = statistical_outliers(whole, 6, 2.5)
    assert summary["points"] == len(whole) and summary["outliers"] == index.outliers and summary["towards"] == [0, 0, 10000]
    assert abs(int(table["outlier"].sum()) - int(expected.sum())) <= 1
    assert main(["prepare", str(folder), "-o", str(tmp_path / "other"), "--normals-k", "2"]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "normals_k must be a int in [3 … ], got 2" in error[0]
    assert not (tmp_path / "other").exists()


def test_a_tiled_sample_is_the_whole_files_points_at_seeded_numbers_with_their_clusters(tmp_path, tiles, tiled_embedding):
    """``tiled_sample``: 3,000 points drawn by number over the whole file (NumPy's seeded choice,
    drawn here again), each with the coordinates and class the whole file gives it and the label
    the tiled clustering gave it; the same sample whatever the tiling."""
    from gaussianfusion_core.cluster import cluster_params
    from gaussianfusion_core.tiled_stages import CLUSTER_COLUMN, cluster_tiles, load_tiled_clustering, tiled_sample

    folder, tiled = tiles
    cluster_tiles(folder, tiled_embedding, tmp_path / "clusters", cluster_params("kmeans", k=4, sample_size=2000, seed=1))
    _, labels = load_tiled_clustering(tmp_path / "clusters")
    whole = read_cloud(IGN_LAZ)
    shown = tiled_sample(folder, 3000, seed=7, labels_folder=tmp_path / "clusters")
    chosen = np.sort(np.random.default_rng(7).choice(len(whole), 3000, replace=False))
    order = np.lexsort(shown.absolute_xyz.T)
    expected = whole.select(chosen)
    expected_order = np.lexsort(expected.absolute_xyz.T)
    np.testing.assert_array_equal(shown.absolute_xyz[order], expected.absolute_xyz[expected_order])
    np.testing.assert_array_equal(shown.attrs["classification"][order], expected.attrs["classification"][expected_order])
    np.testing.assert_array_equal(shown.attrs["cluster"][order],
                                  labels[CLUSTER_COLUMN].to_numpy()[chosen][expected_order])
    coarse = tile_las(IGN_LAZ, tmp_path / "coarse", 30.0, 1.0)
    assert len(coarse.tiles) != len(tiled.tiles)
    again = tiled_sample(tmp_path / "coarse", 3000, seed=7)
    np.testing.assert_array_equal(again.absolute_xyz[np.lexsort(again.absolute_xyz.T)], shown.absolute_xyz[order])
