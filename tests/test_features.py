"""Neighbourhood descriptors on the real IGN tile: what they say about roofs, trees and ground."""

import numpy as np
import pytest

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.features import PGEOF_COLUMNS, embed, geometric_descriptors, height_above_ground
from gaussianfusion_core.io import read_cloud
from tests.conftest import IGN_LAZ

GROUND, BUILDING, HIGH_VEGETATION = 2, 6, 5


@pytest.fixture(scope="module")
def tile():
    return read_cloud(IGN_LAZ)


@pytest.fixture(scope="module")
def descriptors(tile):
    return geometric_descriptors(tile)


def _median(values, classes, code):
    return float(np.median(values[classes == code]))


def test_roofs_are_planar_trees_scattered_and_ground_is_at_height_zero(tile, descriptors):
    classes = tile.attrs["classification"]
    planarity, scattering = descriptors["geometry", "planarity_k30"], descriptors["geometry", "scattering_k30"]
    assert _median(planarity, classes, BUILDING) > 1.5 * _median(planarity, classes, HIGH_VEGETATION)
    assert _median(scattering, classes, HIGH_VEGETATION) > 3 * _median(scattering, classes, BUILDING)
    height = descriptors["geometry", "height_above_ground"]
    assert abs(_median(height, classes, GROUND)) < 0.5
    assert _median(height, classes, BUILDING) > 3 and _median(height, classes, HIGH_VEGETATION) > 3


def test_descriptors_are_pgeofs_features_of_the_same_neighbourhoods(tile, descriptors):
    import pgeof

    xyz = (tile.xyz - tile.xyz.mean(axis=0)).astype(np.float32)
    neighbours = np.ascontiguousarray(pgeof.knn_search(xyz, xyz, 60)[0][:, :30])  # the 30 nearest
    direct = pgeof.compute_features(xyz, neighbours.ravel(), np.arange(0, len(xyz) * 30 + 1, 30, dtype=np.uint32))
    for name in ("linearity", "planarity", "scattering", "verticality", "curvature"):
        np.testing.assert_allclose(descriptors["geometry", f"{name}_k30"], direct[:, PGEOF_COLUMNS.index(name)],
                                   atol=1e-6, err_msg=name)


def test_every_modality_group_weighs_the_same_after_standardisation(tile):
    embedding = embed(tile, "raw")
    groups = np.array(embedding.groups)
    for group in set(embedding.groups):
        variance = embedding.values[:, groups == group].var(axis=0).sum()
        assert variance == pytest.approx(1.0, abs=1e-3) or variance == 0, group  # 0: constant (empty RGB)


def test_height_above_ground_ignores_absolute_elevation(tile):
    lifted = PointCloud(tile.xyz + [0, 0, 100.0], tile.origin, tile.crs, tile.attrs)
    np.testing.assert_allclose(height_above_ground(lifted), height_above_ground(tile), atol=1e-9)


def test_a_flat_plane_and_nan_attributes_give_finite_embeddings(tile):
    plane = PointCloud(np.column_stack([tile.xyz[:, :2], np.zeros(len(tile))]), tile.origin, tile.crs,
                       {"red": np.where(np.arange(len(tile)) % 3 == 0, np.nan, 0.5).astype(np.float32)})
    for encoder in ("raw", "geometric"):
        embedding = embed(plane, encoder)
        assert np.isfinite(embedding.values).all()
    assert (embed(plane, "geometric").values[:, 0] == 0).all()  # height above a flat ground: constant → 0


def test_unknown_encoder_and_a_single_point_are_refused(tile):
    with pytest.raises(InputError, match="unknown encoder 'pointnet'"):
        embed(tile, "pointnet")
    with pytest.raises(InputError, match="1 point"):
        embed(tile.select(np.array([0])), "geometric")


def test_gaussian_descriptor_of_a_roof_is_flat_and_of_a_tree_is_round(tile):
    from gaussianfusion_core.features import gaussian_descriptor

    descriptor = gaussian_descriptor(tile)
    classes = tile.attrs["classification"]
    assert {"mu_x", "eig_1", "eig_2", "eig_3", "alpha", "normal_z"} <= set(descriptor)
    flatness = descriptor["eig_3"] / descriptor["eig_1"]  # smallest over largest eigenvalue
    assert _median(flatness, classes, HIGH_VEGETATION) > 5 * _median(flatness, classes, BUILDING)
    assert (descriptor["eig_1"] >= descriptor["eig_2"]).all() and (descriptor["eig_2"] >= descriptor["eig_3"]).all()
    assert _median(descriptor["normal_z"], classes, GROUND) > 0.95
    assert 0 <= descriptor["alpha"].min() and descriptor["alpha"].max() == 1
