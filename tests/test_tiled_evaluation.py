"""A tiled clustering scored and projected tile by tile (``tiled_evaluation``) on the IGN fixture
tile (60,653 real points) in 15 m tiles: the row of a whole cloud's clustering table for the same
embedding and labels read whole, the projections of the same sample."""

from __future__ import annotations

import numpy as np
import pytest

from gaussianfusion_core.cluster import cluster_params, internal_metrics
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.las_tiles import tile_las
from gaussianfusion_core.project import ProjectionParams, project
from gaussianfusion_core.tiled_evaluation import sampled_clusters, tiled_clustering_row, tiled_projection
from gaussianfusion_core.tiled_stages import (
    CLUSTER_COLUMN,
    cluster_tiles,
    embed_tiles,
    load_tiled_clustering,
    load_tiled_embedding,
)
from tests.test_tiled_stages import IGN_LAZ, PARAMS, tiled_embedding, tiles  # noqa: F401  (fixtures)


@pytest.fixture(scope="module")
def whole_embedding(tiled_embedding):   # noqa: F811
    index, table = load_tiled_embedding(tiled_embedding)
    return table[list(index.names)].to_numpy(np.float32)


@pytest.mark.parametrize("method", ["kmeans", "dbscan", "hdbscan"])
def test_a_tiled_clusterings_row_scores_its_labels_as_a_whole_clouds_row_does(
        tmp_path, tiles, tiled_embedding, whole_embedding, method):   # noqa: F811
    """The silhouette on the same seeded sample (so equal), Davies–Bouldin and Calinski–Harabasz
    from per-cluster sums over the tiles: ``cluster.internal_metrics`` (scikit-learn's scores) of
    the embedding and labels read whole, to float32 rounding; the scores against the classes are
    the clustering's own."""
    from sklearn.metrics import calinski_harabasz_score, davies_bouldin_score

    folder, tiled = tiles
    params = cluster_params(method, sample_size=5000, seed=3)
    clustering = cluster_tiles(folder, tiled_embedding, tmp_path / "clusters", params)
    _, labels = load_tiled_clustering(tmp_path / "clusters")
    labels = labels[CLUSTER_COLUMN].to_numpy()
    row = tiled_clustering_row(tiled_embedding, tmp_path / "clusters")
    expected = internal_metrics(whole_embedding, labels, params.silhouette_sample, params.seed)
    assert len(tiled.tiles) > 9 and clustering.clusters >= 2
    assert row["silhouette"] == pytest.approx(expected["silhouette"], abs=1e-6)
    assert row["davies_bouldin"] == pytest.approx(expected["davies_bouldin"], rel=1e-4)
    assert row["calinski_harabasz"] == pytest.approx(expected["calinski_harabasz"], rel=1e-6)
    kept = labels >= 0
    assert row["davies_bouldin"] == pytest.approx(davies_bouldin_score(whole_embedding[kept].astype(np.float64),
                                                                       labels[kept]), rel=1e-9)
    assert row["calinski_harabasz"] == pytest.approx(calinski_harabasz_score(
        whole_embedding[kept].astype(np.float64), labels[kept]), rel=1e-9)
    assert {key: row[key] for key in ("points", "clusters", "noise %")} == {
        "points": clustering.points, "clusters": clustering.clusters, "noise %": clustering.noise_percent}
    assert {key: row[key] for key in clustering.scores if key != "scored_classes"} == \
        {key: value for key, value in clustering.scores.items() if key != "scored_classes"}
    assert not any(key.startswith("ari_seed") for key in row)


def test_a_tiled_clustering_of_one_cluster_has_no_internal_scores_and_another_tilings_is_refused(
        tmp_path, tiles, tiled_embedding):   # noqa: F811
    """One cluster: the internal scores are unknown (NaN), as a whole cloud's; labels of another
    tiling of the file do not score this embedding."""
    folder, tiled = tiles
    cluster_tiles(folder, tiled_embedding, tmp_path / "one", cluster_params("kmeans", k=1, sample_size=2000))
    row = tiled_clustering_row(tiled_embedding, tmp_path / "one")
    assert row["clusters"] == 1 and all(np.isnan(row[key]) for key in ("silhouette", "davies_bouldin",
                                                                        "calinski_harabasz"))
    coarse = tile_las(IGN_LAZ, tmp_path / "coarse", 30.0, 8.0)
    embed_tiles(tmp_path / "coarse", tmp_path / "coarse-embedding", "geometric", PARAMS)
    refused = (rf"clustering\.json: a clustering of 60653 points in {len(tiled.tiles)} tiles, for an embedding "
               rf"of 60653 in {len(coarse.tiles)} ")
    with pytest.raises(InputError, match=refused):
        tiled_clustering_row(tmp_path / "coarse-embedding", tmp_path / "one")


def test_a_tiled_projection_is_the_projection_of_the_embedding_read_whole_with_the_sampled_points_clusters(
        tmp_path, tiles, tiled_embedding, whole_embedding):   # noqa: F811
    """The same seeded sample (point numbers) and the same views as ``project`` of the rows read
    whole; each sampled point's cluster is the one the clustering read whole gives it."""
    folder, _ = tiles
    params = ProjectionParams(sample_size=400, views=("umap_2d", "tsne_2d"), seed=5)
    views = tiled_projection(tiled_embedding, params)
    expected = project(whole_embedding, params)
    np.testing.assert_array_equal(views.sample, expected.sample)
    assert views.views.keys() == expected.views.keys()
    for name, coordinates in expected.views.items():
        np.testing.assert_allclose(views.views[name], coordinates, rtol=0, atol=1e-5)
    cluster_tiles(folder, tiled_embedding, tmp_path / "clusters", cluster_params("kmeans", k=4, sample_size=2000))
    _, labels = load_tiled_clustering(tmp_path / "clusters")
    np.testing.assert_array_equal(sampled_clusters(tmp_path / "clusters", views.sample),
                                  labels[CLUSTER_COLUMN].to_numpy()[views.sample])
