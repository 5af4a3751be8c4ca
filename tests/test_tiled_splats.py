"""Splats tile by tile (``splat.tiled.splat_tiles``) on the IGN fixture flight (60,653 real LiDAR
points in 16 tiles of 15 m with 8 m halos, its RGB and infrared orthophotos): the tiles' 3DGS PLY
files against ``splats_from_cloud`` of the whole fused cloud, and a fused cloud of other tiles refused."""

from __future__ import annotations

import numpy as np
import pytest

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.flight import load_manifest
from gaussianfusion_core.integrate import fuse, raster_sources
from gaussianfusion_core.io import read_cloud, read_las, write_las
from gaussianfusion_core.io.las_tiles import load_tiled, tile_las
from gaussianfusion_core.splat.files import read_splats, write_splats
from gaussianfusion_core.splat.gaussians import covariance
from gaussianfusion_core.splat.initialise import SplatParams, splats_from_cloud
from gaussianfusion_core.splat.tiled import SPLATS_INDEX, load_tiled_splats, splat_tiles
from gaussianfusion_core.tiled_stages import fuse_tiles
from tests.conftest import FLIGHTS
from tests.test_tiled_stages import HALO, IGN_LAZ, SIZE

IGN = FLIGHTS / "ign-77055-627760"


@pytest.fixture(scope="module")
def fused(tmp_path_factory):
    """The LiDAR's tiles, their fused cloud (the flight's orthophotos) and the whole cloud's fused
    product as the fused_cloud asset writes it (LAZ 1.4)."""
    root = tmp_path_factory.mktemp("tiled-splats")
    manifest = load_manifest(IGN)
    tile_las(IGN_LAZ, root / "tiles", SIZE, HALO)
    fuse_tiles(root / "tiles", root / "fused", raster_sources(manifest), "bilinear", manifest.crs)
    whole = read_las(write_las(fuse(manifest, {"lidar": read_cloud(IGN_LAZ)}, manifest.params("fused_cloud")),
                               root / "whole.laz", las14=True))
    return root / "tiles", root / "fused", whole


def near_ties(xyz: np.ndarray, k: int) -> np.ndarray:
    """(N,) bool: points whose k-th and (k+1)-th nearest neighbours lie within 1 µm of the same distance."""
    from scipy.spatial import cKDTree

    distance = cKDTree(xyz).query(xyz, k=k + 1)[0]
    return distance[:, k] - distance[:, k - 1] < 1e-6


def _tiled_splats(folder):
    """Every tile's splats read back, in the LiDAR file's point order."""
    index = load_tiled(folder)
    parts = [read_splats(folder / entry.path) for entry in index.tiles]
    numbers = np.concatenate([np.load(folder / entry.numbers_path) for entry in index.tiles])
    order = np.argsort(numbers)
    return {name: np.concatenate([getattr(part, name) for part in parts])[order]
            for name in ("centres", "log_scales", "quaternions", "opacity_logits", "sh_dc")}, numbers[order], parts[0]


@pytest.mark.parametrize("colour", ["auto", "elevation"])
def test_tiled_splats_equal_the_whole_fused_clouds_at_every_point(tmp_path, fused, colour):
    """Both written as 3DGS PLY: the centres, colours (RGB by ``auto``; ``elevation`` spans the
    flight's 2nd–98th z percentiles, taken over the tiles) and opacities (density over the flight's
    95th percentile, from the tiles' densities) identical; the covariances within 1e-9 CRS units²
    but where a point's 20th and 21st nearest neighbours lie within 1 µm of the same distance (the
    search runs on float32 coordinates, so either may be the 20th)."""
    tiles, fused_folder, whole = fused
    params = SplatParams(colour=colour)
    expected = read_splats(write_splats(splats_from_cloud(whole, params), tmp_path / "whole.ply"))
    record = splat_tiles(tiles, fused_folder, tmp_path / "splats", params)
    assert record == load_tiled_splats(tmp_path / "splats") and record.splats == len(whole)
    assert record.colour == ("rgb" if colour == "auto" else "elevation")
    assert (record.colour_span is None) == (colour == "auto")
    got, numbers, first = _tiled_splats(tmp_path / "splats")
    np.testing.assert_array_equal(numbers, np.arange(len(whole)))
    np.testing.assert_array_equal(first.origin, expected.origin)
    for name in ("centres", "opacity_logits", "sh_dc"):
        np.testing.assert_array_equal(got[name], getattr(expected, name), err_msg=name)
    tied = near_ties(whole.xyz, params.k)
    assert tied.mean() < 0.01
    np.testing.assert_allclose(covariance(got["quaternions"], np.exp(got["log_scales"]))[~tied],
                               covariance(expected.quaternions, np.exp(expected.log_scales))[~tied], rtol=0, atol=1e-9)
    assert (tmp_path / "splats" / SPLATS_INDEX).is_file()


def test_splats_of_a_fused_cloud_of_other_tiles_are_refused_in_one_line(tmp_path, fused):
    """Splats over LiDAR tiles of 30 m from a fused cloud of the 15 m tiles: the stage refuses,
    naming the fused cloud's index, and leaves no folder."""
    _, fused_folder, _ = fused
    tile_las(IGN_LAZ, tmp_path / "coarse", 30.0, HALO)
    with pytest.raises(InputError, match=r"tiles.json: the tiled fused cloud is not over the LiDAR tiles of "
                                         r".*coarse \(another file or grid\)") as error:
        splat_tiles(tmp_path / "coarse", fused_folder, tmp_path / "splats")
    assert "\n" not in str(error.value) and not (tmp_path / "splats").exists()
