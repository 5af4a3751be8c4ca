"""Point-to-point attribute transfer, held out on real attributes of the IGN LiDAR tile."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.integrate import colorize
from gaussianfusion_core.io import read_cloud, read_raster
from gaussianfusion_core.transfer import InterpolationParams, interpolate
from tests.conftest import IGN_IRC, IGN_LAZ, IGN_RGB

BANDS = ["red", "green", "blue", "nir"]


@pytest.fixture(scope="module")
def held_out():
    """The tile with orthophoto RGB and NIR sampled on (real values), 20 % of points hidden (seeded)."""
    tile = read_cloud(IGN_LAZ)
    tile, _ = colorize(tile, read_raster(IGN_RGB), ["red", "green", "blue"])
    tile, _ = colorize(tile, read_raster(IGN_IRC), ["nir", "", ""])
    tile = tile.with_attrs(building=(tile.attrs["classification"] == 6).astype(np.float32))
    hidden = np.random.default_rng(0).random(len(tile)) < 0.2
    return tile.select(~hidden), tile.select(hidden)


def _mae(source, target, names, method, **params):
    result = interpolate(source, target, names, method, InterpolationParams(**params))
    predicted = np.column_stack([result.values[n] for n in names])
    truth = np.column_stack([target.attrs[n] for n in names])
    return np.abs(predicted - truth), result


def test_adaptive_gaussian_beats_nearest_neighbour_by_10_percent_on_held_out_orthophoto_values(held_out):
    source, target = held_out
    nearest, _ = _mae(source, target, BANDS, "nearest")
    gaussian, result = _mae(source, target, BANDS, "gaussian")
    assert gaussian.mean() <= 0.9 * nearest.mean()
    assert (result.confidence == 1).mean() > 0.99


def test_bilateral_beats_isotropic_gaussian_across_a_real_binary_edge(held_out):
    source, target = held_out
    _, index = cKDTree(source.xyz).query(target.xyz, k=8)
    neighbours = source.attrs["building"][index]
    edge = neighbours.max(axis=1) != neighbours.min(axis=1)  # the neighbourhood spans a building edge
    gaussian, _ = _mae(source, target, ["building"], "gaussian")
    bilateral, _ = _mae(source, target, ["building"], "bilateral")
    assert edge.sum() > 100
    assert bilateral[edge].mean() < gaussian[edge].mean()


def test_far_points_are_unassigned_and_vanishing_weights_fall_back_or_stay_empty(held_out):
    source, target = held_out
    _, result = _mae(source, target, ["red"], "gaussian", max_distance=0.05)
    far = cKDTree(source.xyz).query(target.xyz, k=1)[0] > 0.05
    assert np.isnan(result.values["red"][far]).all() and (result.confidence[far] == 0).all()
    _, strict = _mae(source, target, ["red"], "gaussian", min_weight=10.0, fallback="unassigned")
    assert (strict.confidence == 0).all()  # weights never sum to 10: every point unassigned
    _, lenient = _mae(source, target, ["red"], "gaussian", min_weight=10.0, fallback="nearest")
    assert (lenient.confidence == 0.5).all() and np.isfinite(lenient.values["red"]).all()


def test_unknown_method_or_attribute_is_refused(held_out):
    source, target = held_out
    with pytest.raises(InputError, match="unknown transfer method"):
        interpolate(source, target, ["red"], "kriging")
    with pytest.raises(InputError, match="no attribute temperature"):
        interpolate(source, target, ["temperature"], "gaussian")


def test_mahalanobis_metric_stretches_distances_across_an_anisotropic_neighbourhood():
    from gaussianfusion_core.transfer import _mahalanobis_distances

    along = np.column_stack([np.linspace(-1, 1, 9), np.zeros(9), np.zeros(9)])  # a wire along x
    neighbours = (along + np.random.default_rng(0).normal(0, 0.01, along.shape))[None]
    probe_along, probe_across = np.array([[0.5, 0, 0]]), np.array([[0, 0.5, 0]])
    assert _mahalanobis_distances(probe_across, neighbours, 0.1).mean() > \
        2 * _mahalanobis_distances(probe_along, neighbours, 0.1).mean()


def test_mahalanobis_gaussian_beats_nearest_on_held_out_orthophoto_values(held_out):
    source, target = held_out
    nearest, _ = _mae(source, target, BANDS, "nearest")
    mahalanobis, _ = _mae(source, target, BANDS, "gaussian", metric="mahalanobis")
    assert mahalanobis.mean() < nearest.mean()
