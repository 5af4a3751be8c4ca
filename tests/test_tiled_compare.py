"""Cloud-to-cloud metrics tile by tile (``tiled_compare``) on derived data: the IGN tile's LiDAR
(60,653 real points) in 15 m tiles and a thermal cloud made from it (``conftest.derived_thermal_cloud``:
a random half of its points, moved by a known rigid motion), against ``compare.compare_clouds``
of the whole clouds and distances computed plainly."""

from __future__ import annotations

import json
import math
from dataclasses import asdict

import numpy as np
import pytest
from scipy.spatial import cKDTree

from gaussianfusion_core.compare import compare_clouds
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io import read_cloud
from gaussianfusion_core.io.las_tiles import tile_las
from gaussianfusion_core.tiled_compare import compare_tiles
from tests.conftest import derived_thermal_cloud
from tests.test_tiled_stages import HALO, IGN_LAZ, SIZE
from tests.test_tiled_transfer import known_motion

METRICS = ("rmse", "chamfer", "hausdorff", "p50", "p90", "p95", "p99", "precision", "recall", "fscore")


@pytest.fixture(scope="module")
def clouds(tmp_path_factory):
    """The LiDAR's tiles (8 m halos) and the derived cloud's, the two clouds whole and the motion."""
    root = tmp_path_factory.mktemp("tiled-compare")
    lidar = read_cloud(IGN_LAZ)
    motion = known_motion(lidar)
    derived_thermal_cloud(root / "moved.laz", motion)
    tile_las(IGN_LAZ, root / "lidar_tiles", SIZE, HALO)
    tile_las(root / "moved.laz", root / "moved_tiles", SIZE, HALO)
    return root, lidar, read_cloud(root / "moved.laz"), motion


@pytest.mark.parametrize("registered", [True, False])
def test_the_tiled_metrics_are_the_whole_clouds_within_the_halo(clouds, registered):
    """Moved back by the motion's inverse (its registration) or as given (some 5 m off), every
    distance lies within the 8 m halo: each metric is ``compare_clouds``' of the whole clouds, the
    moved cloud as cloud 1, and no point lies beyond the reach."""
    root, lidar, moved, motion = clouds
    transform = np.linalg.inv(motion) if registered else None
    tiled = compare_tiles(root / "lidar_tiles", root / "moved_tiles", transform, threshold=0.5)
    whole = compare_clouds(moved.transform(transform) if registered else moved, lidar, threshold=0.5)
    assert (tiled.beyond_1, tiled.beyond_2, tiled.reach) == (0, 0, HALO)
    assert (tiled.comparison.points_1, tiled.comparison.points_2) == (whole.points_1, whole.points_2)
    for name in METRICS:
        assert getattr(tiled.comparison, name) == pytest.approx(getattr(whole, name), rel=1e-9, abs=1e-12), name


def test_distances_beyond_a_narrow_halo_are_counted_and_leave_the_metrics_they_would_change_unknown(tmp_path, clouds):
    """The LiDAR cut with 1 m halos, the cloud as given: the points whose nearest neighbour lies
    farther than 1 m (counted plainly on the whole clouds) are counted beyond the reach; RMSE,
    Chamfer and Hausdorff are NaN; each percentile is the whole distances' where the ranks it reads
    lie within 1 m and NaN where they do not; precision and recall at 0.5 m stay exact; a
    threshold wider than the halo is refused in one line."""
    root, lidar, moved, _ = clouds
    tile_las(IGN_LAZ, tmp_path / "narrow", SIZE, 1.0)
    tiled = compare_tiles(tmp_path / "narrow", root / "moved_tiles", threshold=0.5)
    forward = cKDTree(lidar.xyz).query(moved.xyz_relative_to(lidar.origin), k=1)[0]
    backward = cKDTree(moved.xyz_relative_to(lidar.origin)).query(lidar.xyz, k=1)[0]
    assert (tiled.beyond_1, tiled.beyond_2) == (int((forward > 1.0).sum()), int((backward > 1.0).sum()))
    assert tiled.beyond_1 > 0 and tiled.beyond_2 > 0
    assert all(math.isnan(getattr(tiled.comparison, name)) for name in ("rmse", "chamfer", "hausdorff"))
    ordered = np.sort(forward)
    for name, percentile in (("p50", 50), ("p90", 90), ("p95", 95), ("p99", 99)):
        rank = (len(ordered) - 1) * percentile / 100
        value = getattr(tiled.comparison, name)
        if ordered[math.ceil(rank)] <= 1.0:
            assert value == pytest.approx(np.percentile(forward, percentile), rel=1e-12), name
        else:
            assert math.isnan(value), name
    assert tiled.comparison.precision == pytest.approx(np.mean(forward <= 0.5), rel=1e-12)
    assert tiled.comparison.recall == pytest.approx(np.mean(backward <= 0.5), rel=1e-12)
    with pytest.raises(InputError, match=r"threshold of 2 reaches beyond the tiles' halo \(1\)"):
        compare_tiles(tmp_path / "narrow", root / "moved_tiles", threshold=2.0)


def test_a_registered_clouds_sampled_residuals_are_its_points_nearest_lidar_distances_or_unknown_past_the_halo(
        tmp_path, clouds):
    """A seeded sample of 5,000 of the moved cloud's points, registered by the motion's inverse
    (then 3 m off along x, so the residuals are metres), in the comparison's pass: each point is
    the moved cloud's point of that number moved back, and its residual is its distance to the
    nearest point of the whole LiDAR (found plainly) where that is within the halo: all of them
    with 8 m halos; with 1 m halos exactly those within 1 m, the others NaN. The comparison is
    the one without a sample."""
    from gaussianfusion_core.tiled_compare import compare_moved_tiles
    from gaussianfusion_core.tiled_stages import sample_numbers

    root, lidar, moved, motion = clouds
    shifted = np.eye(4)
    shifted[0, 3] = 3.0
    transform = shifted @ np.linalg.inv(motion)
    numbers = sample_numbers(len(moved), 5000, seed=3)
    expected = moved.select(numbers).transform(transform)
    plain = cKDTree(lidar.xyz).query(expected.xyz_relative_to(lidar.origin), k=1)[0]
    tile_las(IGN_LAZ, tmp_path / "narrow", SIZE, 1.0)
    for tiles, halo in ((root / "lidar_tiles", HALO), (tmp_path / "narrow", 1.0)):
        sampled, = compare_moved_tiles(tiles, root / "moved_tiles", [transform], threshold=0.5, samples=(5000,), seed=3)
        np.testing.assert_equal(asdict(sampled.comparison),   # NaN where unknown, in both
                                asdict(compare_tiles(tiles, root / "moved_tiles", transform, threshold=0.5).comparison))
        sample = sampled.sample
        np.testing.assert_allclose(sample.absolute_xyz, expected.absolute_xyz, rtol=0, atol=1e-6)
        residual = sample.attrs["residual"]
        assert residual.dtype == np.float32
        np.testing.assert_array_equal(np.isnan(residual), plain > halo)
        np.testing.assert_allclose(residual[plain <= halo], plain[plain <= halo], rtol=1e-6)
    assert 0 < np.sum(plain > 1.0) < len(plain) and np.median(plain) > 0.5


def test_every_pair_of_registered_clouds_is_compared_in_tiles_as_the_whole_registered_clouds(tmp_path, clouds):
    """Two clouds derived from the LiDAR (the thermal half above and another random half moved by
    the inverse motion; their registrations pinned to the motions' inverses): the table's
    registration rows, then its pairwise rows LiDAR–thermal, LiDAR–rgb and thermal–rgb, each
    ``compare_clouds`` of the whole registered clouds (cloud 1 against cloud 2), nothing beyond
    the reach; a pair whose registrations are not rigid together is refused in one line."""
    from gaussianfusion_core.flight import AlignedCloudsParams
    from gaussianfusion_core.tiled_compare import tiled_metrics_table
    from gaussianfusion_core.tiled_transfer import align_cloud_tiles

    root, lidar, moved, motion = clouds
    other = np.linalg.inv(motion)
    derived_thermal_cloud(tmp_path / "other.laz", other, seed=9)
    pinned = {"thermal": np.linalg.inv(motion).tolist(), "rgb": motion.tolist()}
    align_cloud_tiles(root / "lidar_tiles", {"thermal": root / "moved.laz", "rgb": tmp_path / "other.laz"},
                      tmp_path / "aligned", 200_000, AlignedCloudsParams(pinned=pinned))
    table = tiled_metrics_table(root / "lidar_tiles", tmp_path / "aligned", threshold=0.5).table
    assert table[["batch", "cloud 1", "cloud 2"]].values.tolist() == [
        ["registration", "thermal before registration", "lidar"], ["registration", "thermal", "lidar"],
        ["registration", "rgb before registration", "lidar"], ["registration", "rgb", "lidar"],
        ["pairwise", "lidar", "thermal"], ["pairwise", "lidar", "rgb"], ["pairwise", "thermal", "rgb"]]
    registered = {"lidar": lidar, "thermal": moved.transform(np.linalg.inv(motion)),
                  "rgb": read_cloud(tmp_path / "other.laz").transform(motion)}
    for row in table[table["batch"] == "pairwise"].to_dict("records"):
        whole = compare_clouds(registered[row["cloud 1"]], registered[row["cloud 2"]], threshold=0.5)
        assert (row["beyond 1"], row["beyond 2"], row["points"], row["points 2"]) == (0, 0, whole.points_1, whole.points_2)
        # distances to 1e-8 m: coordinates near 6.6e6 m (Lambert-93) carry 1e-9 m of float64 rounding when moved
        for column, name in (("RMSE", "rmse"), ("Chamfer", "chamfer"), ("Hausdorff", "hausdorff"), ("p50", "p50"),
                             ("p99", "p99")):
            assert row[column] == pytest.approx(getattr(whole, name), rel=1e-9, abs=1e-8), (row["cloud 1"], column)
        assert (row["precision"], row["recall"]) == pytest.approx((whole.precision, whole.recall), rel=1e-12)
    record = json.loads((tmp_path / "aligned" / "alignment.json").read_text())
    scaled = (2 * np.asarray(record["rgb"]["registration"]["transform"])).tolist()
    scaled[3] = [0.0, 0.0, 0.0, 1.0]
    record["rgb"]["registration"]["transform"] = scaled
    (tmp_path / "aligned" / "alignment.json").write_text(json.dumps(record))
    with pytest.raises(InputError, match="the registrations of lidar and rgb are not rigid together"):
        tiled_metrics_table(root / "lidar_tiles", tmp_path / "aligned", threshold=0.5)


def test_the_compare_command_takes_two_folders_of_tiles_and_says_what_is_unknown(tmp_path, clouds, capsys):
    from gaussianfusion_assets.cli import main

    root, lidar, moved, _ = clouds
    tile_las(IGN_LAZ, tmp_path / "narrow", SIZE, 1.0)
    assert main(["compare", str(root / "moved_tiles"), str(tmp_path / "narrow"), "--threshold", "0.5", "--json"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["rmse"] is None and row["beyond_1"] > 0 and row["reach"] == 1.0
    assert row["precision"] == pytest.approx(compare_clouds(moved, lidar, 0.5).precision, rel=1e-12)
    assert main(["compare", str(root / "moved_tiles"), str(IGN_LAZ)]) == 2
    assert "not one of each" in capsys.readouterr().err
