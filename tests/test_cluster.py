"""Clustering on the real IGN tiles, scored against their ASPRS classes; scores, votes, determinism."""

import numpy as np
import pytest

from gaussianfusion_core.cluster import (
    ClusterParams,
    cluster,
    clustering_row,
    external_metrics,
    knee,
    relabelled,
    spatial_vote,
)
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.features import embed
from gaussianfusion_core.io import read_cloud, write_cloud
from tests.conftest import IGN_LAZ, IGN_TILES


def _scores(tile, encoder, method="kmeans", **params):
    embedding = embed(tile, encoder)
    clustering = cluster(embedding.values, tile.xyz, ClusterParams(method=method, **params))
    return external_metrics(clustering.labels, tile.attrs["classification"])


@pytest.mark.parametrize("tile_path", IGN_TILES, ids=lambda p: p.name[10:22])
def test_geometric_kmeans_beats_the_raw_kmeans_baseline_by_a_tenth_of_ari_and_miou(tile_path):
    """Automatic K on both. The best combination is at least as good as geometric + k-means, so it
    beats the baseline too (benchmarks/clustering.py prints every combination per tile)."""
    tile = read_cloud(tile_path)
    baseline, geometric = _scores(tile, "raw"), _scores(tile, "geometric")
    print(f"{tile_path.name}: raw ARI {baseline['ari']:.3f} mIoU {baseline['miou']:.3f}; "
          f"geometric ARI {geometric['ari']:.3f} mIoU {geometric['miou']:.3f}")
    assert geometric["ari"] >= baseline["ari"] + 0.10
    assert geometric["miou"] >= baseline["miou"] + 0.10


def test_hungarian_and_majority_scores_on_a_worked_example():
    classes = np.array([2, 2, 2, 6, 6, 6, 5, 5, 1, 65])  # 1 and 65 are not scored
    labels = np.array([0, 0, 1, 1, 1, 1, 2, -1, 0, 2])
    scores = external_metrics(labels, classes)
    assert scores["scored_points"] == 8 and scores["scored_classes"] == [2, 5, 6]
    # Hungarian: 0→2, 1→6, 2→5; IoU 2/3 (ground), 1/2 (veg: one point is noise), 3/4 (building)
    assert scores["miou_hungarian"] == pytest.approx((2 / 3 + 1 / 2 + 3 / 4) / 3)
    assert scores["oa_hungarian"] == pytest.approx(6 / 8)
    assert scores["oa_majority"] == pytest.approx(6 / 8)


def test_same_seed_gives_identical_labels_and_other_seeds_agree(tmp_path):
    tile = read_cloud(IGN_LAZ)
    features = embed(tile, "geometric").values
    for method in ("kmeans", "hdbscan"):
        params = ClusterParams(method=method, seed=42, sample_size=8_000)
        np.testing.assert_array_equal(cluster(features, tile.xyz, params).labels,
                                      cluster(features, tile.xyz, params).labels)
        runs = [ClusterParams(method=method, seed=seed, sample_size=8_000) for seed in (42, 123)]
        _, row = clustering_row(features, tile.xyz, tile.attrs["classification"], runs)
        assert row["ari_seed_42_123"] > 0.5, method


def test_every_point_gets_a_label_that_survives_laz_and_ply(tmp_path):
    tile = read_cloud(IGN_LAZ)
    labels = cluster(embed(tile, "raw").values, tile.xyz, ClusterParams(method="dbscan", sample_size=5_000)).labels
    assert len(labels) == len(tile) and labels.dtype == np.int32
    labelled = tile.with_attrs(cluster=labels)
    for suffix in (".laz", ".ply"):
        again = read_cloud(write_cloud(labelled, tmp_path / f"labelled{suffix}"))
        np.testing.assert_array_equal(again.attrs["cluster"], labels)
        np.testing.assert_array_equal(again.attrs["classification"], tile.attrs["classification"])


def test_fewer_points_than_the_sample_and_constant_features_are_handled():
    tile = read_cloud(IGN_LAZ).select(np.arange(300))
    features = embed(tile, "geometric").values
    clustering = cluster(features, tile.xyz, ClusterParams(sample_size=50_000))
    assert clustering.chosen["sample_points"] == 300 and clustering.clusters >= 2
    flat = cluster(np.zeros((300, 4)), tile.xyz, ClusterParams(method="hdbscan"))
    assert flat.clusters == 1 and "constant features" in flat.chosen["note"]
    with pytest.raises(InputError, match="NaN"):
        cluster(np.full((10, 2), np.nan), tile.xyz[:10])


def test_spatial_vote_removes_isolated_labels():
    tile = read_cloud(IGN_LAZ)
    labels = np.zeros(len(tile), dtype=np.int32)
    labels[::50] = 1  # salt and pepper
    assert (spatial_vote(tile.xyz, labels, 15) == 0).all()


def test_knee_of_a_sorted_k_distance_curve_and_relabelling_by_size():
    curve = np.concatenate([np.linspace(0.1, 0.2, 90), np.linspace(0.3, 3.0, 10)])
    assert 88 <= knee(curve, decreasing=False) <= 91
    np.testing.assert_array_equal(relabelled(np.array([5, 5, 9, 9, 9, -1])), [1, 1, 0, 0, 0, -1])


def test_scores_from_counts_equal_scikit_learns_and_add_up_over_disjoint_parts():
    """ARI and NMI from the (cluster, class) table against scikit-learn's on the labels, on a real
    clustering of the IGN tile; the tables of two halves of the points merged give the same scores
    as the whole (what tiles rely on)."""
    from sklearn.metrics import adjusted_rand_score, normalized_mutual_info_score

    from gaussianfusion_core.cluster import Contingency, contingency_metrics, scored_classes

    tile = read_cloud(IGN_LAZ)
    classes = tile.attrs["classification"]
    labels = cluster(embed(tile, "raw").values, tile.xyz, ClusterParams(method="kmeans", sample_size=5_000)).labels
    scores = external_metrics(labels, classes)
    scored = scored_classes(classes)
    assert scores["ari"] == pytest.approx(adjusted_rand_score(classes[scored], labels[scored]), abs=1e-12)
    assert scores["nmi"] == pytest.approx(normalized_mutual_info_score(classes[scored], labels[scored]), abs=1e-12)
    half = tile.xyz[:, 0] < np.median(tile.xyz[:, 0])
    merged = Contingency.of(labels[half], classes[half]).merged(Contingency.of(labels[~half], classes[~half]))
    again = contingency_metrics(merged)
    assert again.keys() == scores.keys()
    for key, value in scores.items():
        assert again[key] == (pytest.approx(value, abs=1e-12) if isinstance(value, float) else value), key
