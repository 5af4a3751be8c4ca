"""Registration on real LiDAR: recovery from no initial guess, verdicts, anchors, bad input."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gaussianfusion_core.cloud import PointCloud, in_common_crs
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io import read_cloud
from gaussianfusion_core.register import RegistrationParams, anchor_transform, register
from tests.conftest import IGN_LAZ, IGN_TILES


def random_halves(cloud: PointCloud, rng) -> tuple[PointCloud, PointCloud]:
    order = rng.permutation(len(cloud))
    half = len(cloud) // 2
    return cloud.select(np.sort(order[:half])), cloud.select(np.sort(order[half:]))


def random_motion(cloud: PointCloud, rng) -> np.ndarray:
    """Yaw up to 180°, roll and pitch up to 5°, translation up to 30 m, about the cloud's centre."""
    rotation = Rotation.from_euler("zyx", [rng.uniform(-180, 180), *rng.uniform(-5, 5, 2)], degrees=True)
    centre = cloud.absolute_xyz.mean(axis=0)
    matrix = np.eye(4)
    matrix[:3, :3] = rotation.as_matrix()
    matrix[:3, 3] = centre + rng.uniform(-30, 30, 3) - rotation.as_matrix() @ centre
    return matrix


def max_point_error(moved: PointCloud, transform: np.ndarray, truth: PointCloud) -> float:
    return float(np.linalg.norm(moved.transform(transform).absolute_xyz - truth.absolute_xyz, axis=1).max())


@pytest.fixture(scope="module")
def tile():
    return read_cloud(IGN_LAZ)


@pytest.mark.slow
@pytest.mark.parametrize("path", IGN_TILES, ids=lambda p: p.stem[10:22])
def test_recovers_random_rigid_motions_of_each_ign_tile_to_3cm_from_no_guess(path):
    cloud = read_cloud(path)
    rng = np.random.default_rng(2025)
    errors = []
    for trial in range(10):
        target, half = random_halves(cloud, rng)
        moved = half.transform(random_motion(half, rng))
        result = register(moved, target, RegistrationParams(seed=trial))
        errors.append(max_point_error(moved, result.transform, half))
        assert result.verdict == "converged", result.reason
    assert sum(error <= 0.03 for error in errors) >= 9, np.round(errors, 4)


def test_ground_only_against_itself_shifted_is_degenerate_and_names_the_free_directions(tile):
    ground = tile.select(tile.attrs["classification"] == 2)
    shift = np.eye(4)
    shift[:3, 3] = [4.0, -3.0, 0.0]
    result = register(ground.transform(shift), ground)
    assert result.verdict == "degenerate"
    assert set(result.unconstrained) == {"translation along x", "translation along y", "rotation about z"}
    assert "translation along x" in result.reason


def test_two_tiles_that_do_not_overlap_fail():
    first, second = read_cloud(IGN_TILES[0]), read_cloud(IGN_TILES[3])
    result = register(first, second)
    assert result.verdict == "failed"
    assert "overlap" in result.reason


def test_same_seed_gives_the_same_transform(tile):
    rng = np.random.default_rng(5)
    target, half = random_halves(tile, rng)
    moved = half.transform(random_motion(half, rng))
    first = register(moved, target, RegistrationParams(seed=3))
    second = register(moved, target, RegistrationParams(seed=3))
    np.testing.assert_array_equal(first.transform, second.transform)


@pytest.mark.parametrize("fine_method, kernel, tolerance", [
    ("point_to_plane", "none", 0.15), ("point_to_plane", "huber", 0.15), ("point_to_plane", "tukey", 0.15),
    ("point_to_point", "none", 0.5),  # point-to-point is biased between two samplings of a surface
])
def test_fine_methods_refine_a_coarse_start(tile, fine_method, kernel, tolerance):
    rng = np.random.default_rng(11)
    target, half = random_halves(tile, rng)
    moved = half.transform(random_motion(half, rng))
    result = register(moved, target, RegistrationParams(fine_method=fine_method, kernel=kernel, seed=1))
    assert result.verdict == "converged"
    assert max_point_error(moved, result.transform, half) < tolerance


def test_source_in_another_crs_is_brought_into_the_targets_first(tile):
    rng = np.random.default_rng(8)
    target, half = random_halves(tile, rng)
    in_web_mercator = half.to_crs("EPSG:3857")
    result = register(in_web_mercator, target, RegistrationParams(seed=0))
    assert result.verdict == "converged" and result.rotation_degrees < 0.01
    back_in_lambert93 = in_common_crs(target, in_web_mercator)
    assert max_point_error(back_in_lambert93, result.transform, half) < 0.03


def test_anchor_pairs_level_translate_and_rotate_about_z(tile):
    anchors = tile.absolute_xyz[[100, 40_000]]
    yaw = np.radians(30)
    motion = np.eye(4)
    motion[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    motion[:3, 3] = [-2e5, 3e5, 12.0]  # large offsets, as between two CRSs' frames
    moved_anchors = anchors @ motion[:3, :3].T + motion[:3, 3]
    recovered = anchor_transform(moved_anchors, anchors)
    np.testing.assert_allclose(tile.transform(motion).transform(recovered).absolute_xyz, tile.absolute_xyz, atol=1e-6)
    small = np.eye(4)
    small[:3, 3] = [1.0, 2.0, 0.5]
    tiny_yaw = np.radians(0.5)
    small[:2, :2] = [[np.cos(tiny_yaw), -np.sin(tiny_yaw)], [np.sin(tiny_yaw), np.cos(tiny_yaw)]]
    level_only = anchor_transform(anchors @ small[:3, :3].T + small[:3, 3], anchors)
    np.testing.assert_array_equal(level_only[:3, :3], np.eye(3))  # ≤ 1°: translate, do not rotate


def test_pinned_transform_is_used_and_reported_not_recomputed(tile):
    rng = np.random.default_rng(9)
    target, half = random_halves(tile, rng)
    motion = random_motion(half, rng)
    pinned = np.linalg.inv(motion)
    result = register(half.transform(motion), target, pinned=pinned)
    np.testing.assert_allclose(result.transform, pinned, atol=1e-6)
    assert result.coarse == "pinned" and result.verdict == "converged"


@pytest.mark.parametrize("make, message", [
    (lambda c: c.select(np.zeros(0, dtype=int)), "source cloud is empty"),
    (lambda c: PointCloud(np.where(np.arange(len(c))[:, None] == 3, np.nan, c.xyz), c.origin), "NaN or infinite"),
    (lambda c: c.select(np.arange(5)), "fewer than the neighbourhood size 20"),
])
def test_bad_clouds_are_refused_with_one_clear_error(tile, make, message):
    with pytest.raises(InputError, match=message):
        register(make(tile), tile)


@pytest.mark.parametrize("anchors", [[[0, 0, 0]], [[0, 0], [1, 1]], [[0, 0, 0], [1, 1, "x"]], "two points"])
def test_anchor_pairs_that_are_not_two_by_three_numbers_are_refused(anchors):
    with pytest.raises(InputError, match="anchors must be 2 × 3"):
        anchor_transform(anchors, [[0, 0, 0], [1, 1, 1]])


def test_coloured_icp_is_chosen_when_both_clouds_carry_rgb(tile):
    from gaussianfusion_core.integrate import colorize
    from gaussianfusion_core.io import read_raster
    from tests.conftest import IGN_RGB

    coloured, _ = colorize(tile, read_raster(IGN_RGB), ["red", "green", "blue"])
    rng = np.random.default_rng(13)
    target, half = random_halves(coloured, rng)
    moved = half.transform(random_motion(half, rng))
    result = register(moved, target, RegistrationParams(seed=2))
    assert result.fine == "colored" and result.verdict == "converged"
    assert max_point_error(moved, result.transform, half) < 0.15


def _small_motion_pair(tile, seed):
    rng = np.random.default_rng(seed)
    target, half = random_halves(tile, rng)
    motion = np.eye(4)
    motion[:3, :3] = Rotation.from_euler("z", rng.uniform(-3, 3), degrees=True).as_matrix()
    centre = half.absolute_xyz.mean(axis=0)
    motion[:3, 3] = centre + rng.uniform(-1, 1, 3) - motion[:3, :3] @ centre
    moved = half.transform(motion)
    return target, half, moved, moved.xyz_relative_to(target.origin)


@pytest.mark.parametrize("method", ["gicp", "point_to_plane"])
def test_fine_alignment_gives_the_same_bytes_on_one_thread_and_on_every_thread(tile, method, monkeypatch):
    from gaussianfusion_core import fine_alignment
    from gaussianfusion_core.register import estimate_spacing, refine

    target, _, moved, source_xyz = _small_motion_pair(tile, 21)
    params = RegistrationParams(fine_method=method, kernel="huber")
    spacing = estimate_spacing(target)
    every_thread = refine(moved, source_xyz, target, np.eye(4), spacing, params, method)
    monkeypatch.setattr(fine_alignment, "WORKERS", 1)
    one_thread = refine(moved, source_xyz, target, np.eye(4), spacing, params, method)
    assert every_thread.tobytes() == one_thread.tobytes()


@pytest.mark.parametrize("method, registration_type", [("gicp", "GICP"), ("point_to_plane", "PLANE_ICP")])
def test_fine_alignment_lands_at_least_as_close_as_small_gicp_from_the_same_start(tile, method, registration_type):
    """small-gicp (one thread, its own downsampling and covariances) as the peer, the known motion
    as the truth: our largest point error is at most the peer's + 1 mm (GICP: the two land within
    1 cm of each other; point-to-plane: measured 1.4 cm for us, 5.2 cm for small-gicp)."""
    from gaussianfusion_core.register import _to_absolute, estimate_spacing, refine
    from tests.peers import small_gicp_stages

    target, half, moved, source_xyz = _small_motion_pair(tile, 22)
    params = RegistrationParams(fine_method=method)
    spacing = estimate_spacing(target)
    ours = refine(moved, source_xyz, target, np.eye(4), spacing, params, method)
    peer = small_gicp_stages(source_xyz, target.xyz, np.eye(4), spacing, params, registration_type)
    ours, peer = _to_absolute(ours, target.origin), _to_absolute(np.asarray(peer), target.origin)
    assert max_point_error(moved, ours, half) <= max_point_error(moved, peer, half) + 0.001
    if method == "gicp":
        assert np.linalg.norm(moved.transform(ours).absolute_xyz - moved.transform(peer).absolute_xyz, axis=1).max() < 0.01
