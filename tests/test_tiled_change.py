"""M3C2 tile by tile on the Autzen BMX track's two real LiDAR epochs (2010: 829 points, 2023: 687;
PDAL's test data): the tiled change distances against ``compare.m3c2`` of the whole epochs at the
same core points, at every core point and along the tile borders; the tiled spacing against
``register.estimate_spacing`` on the IGN fixture tile (60,653 points, more than its sample)."""

from __future__ import annotations

import laspy
import numpy as np
import pytest

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.compare import M3C2_FIELDS, M3C2Params, m3c2
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io import read_cloud
from gaussianfusion_core.io.las_tiles import load_tiled, tile_las
from gaussianfusion_core.prep import voxel_downsample
from gaussianfusion_core.register import estimate_spacing
from gaussianfusion_core.tiled_change import change_tiles, load_tiled_change, tiled_spacing
from tests.conftest import FLIGHTS

BMX = FLIGHTS / "autzen-bmx"
PREVIOUS, CURRENT = BMX / "autzen-bmx-2010.las", BMX / "autzen-bmx-2023.las"
IGN_LAZ = FLIGHTS / "ign-77055-627760" / "test_data_77055_627760_LA93_IGN69.laz"
#: Scales (m) smaller than the spacing's: M3C2 reaches hypot(1.5, 5) + 1.5 = 6.72 m from a tile: 8 m
#: tiles with 7 m halos.
SMALL = M3C2Params(normal_radius=3.0, cylinder_radius=1.5, cylinder_halflength=5.0)
SIZE = 8.0


def whole_m3c2(params: M3C2Params):
    """``m3c2`` of the whole epochs at the previous epoch's voxels of the cylinder radius, with each
    core point's first point's number in the 2010 file; the scales resolved from its spacing."""
    previous, current = read_cloud(PREVIOUS), read_cloud(CURRENT)
    resolved = params.resolved(estimate_spacing(previous))
    numbered = previous.without_attrs(*previous.attrs).with_attrs(number=np.arange(len(previous)))
    core = voxel_downsample(numbered, resolved.cylinder_radius)
    result = m3c2(previous, current, core.without_attrs("number"), resolved)
    order = np.argsort(core.attrs["number"])
    return resolved, result.select(order), core.attrs["number"][order]


@pytest.mark.parametrize("scales, halo", [(SMALL, 7.0), (M3C2Params(), 20.0)], ids=["given", "from-spacing"])
def test_tiled_m3c2_equals_the_whole_epochs_at_every_core_point_and_along_tile_borders(tmp_path, scales, halo):
    """The current epoch on its own grid (11 m tiles, no halo): the compared points come from the
    tiles that own them. From the spacing, the scales are 3, 2 and 15 × the 2010 spacing."""
    resolved, expected, numbers = whole_m3c2(scales)
    tile_las(PREVIOUS, tmp_path / "previous", SIZE, halo)
    tile_las(CURRENT, tmp_path / "current", 11.0, 0.0)
    written = change_tiles(tmp_path / "previous", tmp_path / "current", tmp_path / "change", scales)
    change, cloud, found = load_tiled_change(tmp_path / "change")
    previous = load_tiled(tmp_path / "previous")
    assert change == written and change.params == resolved and len(change.tiles) >= 12
    np.testing.assert_array_equal(found, numbers)   # the same core points, each once
    np.testing.assert_allclose(cloud.absolute_xyz, expected.absolute_xyz, rtol=0, atol=0.005 + 1e-9)  # LAZ's 1 cm
    defined = expected.attrs["significant"] != 255
    assert defined.sum() > 300 and (~defined).sum() > 0
    for name in M3C2_FIELDS:
        np.testing.assert_allclose(cloud.attrs[name], expected.attrs[name], rtol=0, atol=1e-9, equal_nan=True,
                                   err_msg=name)
    near_border = previous.grid.distance_to_edge(expected.xyz[:, :2]) < change.reach
    assert near_border.sum() > len(expected) / 2
    if scales is SMALL:   # each tile with its halo lacks most of the epoch
        assert max(entry.points for entry in previous.tiles) < previous.points / 2
    assert change.points == len(expected) and change.undefined == int((~defined).sum())
    assert change.significant == int((expected.attrs["significant"] == 1).sum())
    assert change.mean_distance == pytest.approx(float(np.nanmean(expected.attrs["distance"])), abs=1e-12)
    copc = laspy.read(tmp_path / "change" / "change.copc.laz")   # the core points' tiles as one COPC file
    np.testing.assert_array_equal(np.sort(copc["distance"]), np.sort(cloud.attrs["distance"]))


def test_the_spacing_of_a_tiled_file_is_estimate_spacings_of_the_whole_file(tmp_path):
    tiled = tile_las(IGN_LAZ, tmp_path / "tiles", 15.0, 3.0)
    assert tiled.points > 20_000
    assert tiled_spacing(tmp_path / "tiles", tiled) == estimate_spacing(read_cloud(IGN_LAZ))


def test_stray_points_whose_neighbour_lies_beyond_the_halo_leave_the_spacing_exact_and_a_thin_halo_is_refused(tmp_path):
    """The IGN tile with 2,000 of its points also lifted 100 m (derived: strays, as a
    reconstruction's are, each 100 m from any other point) in 15 m tiles with 3 m halos: their
    neighbours lie beyond every halo, yet the spacing is still ``estimate_spacing``'s of the whole
    file, exactly; with 0.05 m halos, under the spacing, it is refused in one line naming the index."""
    from gaussianfusion_core.cloud import concat
    from gaussianfusion_core.io import write_cloud

    cloud = read_cloud(IGN_LAZ)
    lifted = cloud.select(np.random.default_rng(3).choice(len(cloud), 2_000, replace=False))
    lifted = PointCloud(lifted.xyz + [0.0, 0.0, 100.0], lifted.origin, lifted.crs, lifted.attrs)
    strays = write_cloud(concat([cloud, lifted]), tmp_path / "strays.laz")
    tiled = tile_las(strays, tmp_path / "tiles", 15.0, 3.0)
    assert tiled_spacing(tmp_path / "tiles", tiled) == estimate_spacing(read_cloud(strays))
    thin = tile_las(strays, tmp_path / "thin", 15.0, 0.05)
    with pytest.raises(InputError, match=r"thin/tiles.json: half the points probed for the spacing may have their "
                                         r"nearest neighbour beyond the halo \(0.05\)") as error:
        tiled_spacing(tmp_path / "thin", thin)
    assert "\n" not in str(error.value)


def test_a_previous_halo_narrower_than_m3c2_reaches_is_refused_before_any_tile_is_read(tmp_path):
    tile_las(PREVIOUS, tmp_path / "previous", SIZE, 5.0)
    tile_las(CURRENT, tmp_path / "current", SIZE, 0.0)
    with pytest.raises(InputError, match=r"previous epoch's halo \(5\) is narrower than M3C2 reaches \(6\.72"):
        change_tiles(tmp_path / "previous", tmp_path / "current", tmp_path / "change", SMALL)
    assert not (tmp_path / "change").exists()


def test_a_tile_with_no_current_point_near_it_is_undefined_throughout(tmp_path):
    """The 2023 survey's points west of x = 194485 only: the core points east of it have no
    compared point in their cylinders (count2 = 0, distance NaN), as the whole epochs' M3C2 says."""
    from gaussianfusion_core.io import write_cloud

    current = read_cloud(CURRENT)
    west = current.select(np.flatnonzero(current.absolute_xyz[:, 0] < 194485.0))
    write_cloud(west, tmp_path / "west.las")
    tile_las(PREVIOUS, tmp_path / "previous", SIZE, 7.0)
    tile_las(tmp_path / "west.las", tmp_path / "current", SIZE, 0.0)
    change_tiles(tmp_path / "previous", tmp_path / "current", tmp_path / "change", SMALL)
    _, cloud, _ = load_tiled_change(tmp_path / "change")
    east = cloud.absolute_xyz[:, 0] > 194485.0 + 6.72
    assert east.sum() > 50
    assert (cloud.attrs["count2"][east] == 0).all() and np.isnan(cloud.attrs["distance"][east]).all()
    assert (cloud.attrs["significant"][east] == 255).all()
    previous = read_cloud(PREVIOUS)
    expected = m3c2(previous, read_cloud(tmp_path / "west.las"),
                    voxel_downsample(previous.without_attrs(*previous.attrs), SMALL.cylinder_radius), SMALL)
    assert int(np.isnan(cloud.attrs["distance"]).sum()) == int(np.isnan(expected.attrs["distance"]).sum())


def test_the_m3c2_command_takes_two_folders_of_tiles_and_refuses_core_points_for_them_in_one_line(tmp_path, capsys):
    """``m3c2 PREVIOUS_TILES CURRENT_TILES -o FOLDER``: the product ``change_tiles`` writes, the
    whole epochs' M3C2 values; ``--core`` with tiles, or a cloud beside a folder, is one line, exit 2,
    and no folder."""
    import json

    from gaussianfusion_assets.cli import main

    for epoch, cloud, halo in (("previous", PREVIOUS, "7"), ("current", CURRENT, "0")):
        assert main(["tile", str(cloud), "-o", str(tmp_path / epoch), "--size", "8", "--halo", halo]) == 0
    capsys.readouterr()
    assert main(["m3c2", str(tmp_path / "previous"), str(tmp_path / "current"), "-o", str(tmp_path / "change"),
                 "--normal-radius", "3", "--cylinder-radius", "1.5", "--cylinder-halflength", "5", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    resolved, expected, _ = whole_m3c2(SMALL)
    change, cloud, _ = load_tiled_change(tmp_path / "change")
    assert summary["core_points"] == change.points == len(expected) and summary["reach"] == pytest.approx(6.7202, abs=1e-4)
    np.testing.assert_allclose(cloud.attrs["distance"], expected.attrs["distance"], rtol=0, atol=1e-9, equal_nan=True)
    for extra, line in ((["--core", str(CURRENT)], "--core does not apply to tiles"),
                        ([], "not a folder of tiles")):
        compared = str(CURRENT) if not extra else str(tmp_path / "current")
        assert main(["m3c2", str(tmp_path / "previous"), compared, "-o", str(tmp_path / "other"), *extra]) == 2
        error = capsys.readouterr().err.strip().splitlines()
        assert len(error) == 1 and line in error[0]
    assert not (tmp_path / "other").exists()
