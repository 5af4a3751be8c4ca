"""Cloud-to-cloud metrics checked against a direct (all pairs) computation on real clouds."""

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.compare import BATCH_COLUMNS, batch_table, compare_clouds
from gaussianfusion_core.io import read_cloud
from tests.conftest import IGN_LAZ, shared_data


def _direct(first: PointCloud, second: PointCloud, threshold: float) -> dict:
    """All-pairs distances in absolute coordinates: the definition, with no tree and no origin."""
    distances = cdist(first.absolute_xyz, second.absolute_xyz)
    forward, backward = distances.min(axis=1), distances.min(axis=0)
    precision, recall = np.mean(forward <= threshold), np.mean(backward <= threshold)
    return {
        "rmse": np.sqrt(np.mean(forward**2)),
        "chamfer": forward.mean() + backward.mean(),          # the method's Eq. 4.20: the sum
        "hausdorff": max(forward.max(), backward.max()),
        "p50": np.percentile(forward, 50), "p90": np.percentile(forward, 90),
        "p95": np.percentile(forward, 95), "p99": np.percentile(forward, 99),
        "precision": precision, "recall": recall,
        "fscore": 2 * precision * recall / (precision + recall),
    }


@pytest.fixture(scope="module")
def epochs():
    folder = shared_data() / "pdal-autzen"
    return read_cloud(folder / "autzen-bmx-2010.las"), read_cloud(folder / "autzen-bmx-2023.las")


def test_each_metric_matches_direct_computation_between_two_lidar_epochs(epochs):
    row = compare_clouds(*epochs, threshold=0.5).as_dict()
    expected = _direct(*epochs, threshold=0.5)
    for name, value in expected.items():
        assert row[name] == pytest.approx(value, rel=1e-9, abs=1e-9), name
    assert row["points_1"] == 829 and row["points_2"] == 687


def test_metrics_match_direct_computation_in_lambert93_coordinates():
    tile = read_cloud(IGN_LAZ)
    rng = np.random.default_rng(0)
    halves = rng.permutation(len(tile))
    first, second = tile.select(halves[:3000]), tile.select(halves[3000:6000])
    second = PointCloud(second.xyz - 1000.0, second.origin + 1000.0, second.crs, second.attrs)  # other origin
    row = compare_clouds(first, second, threshold=0.3).as_dict()
    expected = _direct(first, second, threshold=0.3)
    for name, value in expected.items():
        assert row[name] == pytest.approx(value, rel=1e-7, abs=1e-7), name


def test_identical_clouds_are_zero_apart_and_fully_matched(epochs):
    row = compare_clouds(epochs[0], epochs[0])
    assert row.rmse == 0 and row.hausdorff == 0 and row.fscore == 1


def test_second_cloud_in_another_crs_is_reprojected_before_comparing():
    tile = read_cloud(IGN_LAZ).subsample(4000, seed=2)
    in_degrees_then_back = tile.to_crs("EPSG:4326")
    row = compare_clouds(tile, in_degrees_then_back)
    assert row.hausdorff < 1e-3


def test_batch_table_has_the_method_columns_and_one_row_per_pair(epochs):
    table = batch_table({"2010": epochs[0], "2023": epochs[1]}, [("2010", "2023"), ("2023", "2010")])
    assert list(table.columns[:6]) == BATCH_COLUMNS
    assert table["points"].tolist() == [829, 687]
    assert table["Hausdorff"].iloc[0] == pytest.approx(table["Hausdorff"].iloc[1])
