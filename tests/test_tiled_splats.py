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


def every_splat(folder):
    """Every tile's splats read back as one ``Splats``, in the LiDAR file's point order."""
    values, _, first = _tiled_splats(folder)
    return first.__class__(**values, origin=first.origin, crs=first.crs)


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


def test_the_orthomosaic_of_tiled_splats_is_the_render_of_all_of_them_onto_its_grid_at_the_windows_edges_too(
        tmp_path, fused):
    """The splats' nadir render window by window at 0.2 m (a GeoTIFF per tile, a VRT over them,
    read by rasterio) against ``rasterise.render`` of every splat at once, in point order, through
    ``grid_view`` of the same grid: within one 8-bit step everywhere, equal at nearly every pixel
    (the windows' cameras round the projection in their own offsets), along the windows' edges too;
    no colour where no splat draws (alpha 0)."""
    import rasterio

    from gaussianfusion_core.splat.camera import grid_view
    from gaussianfusion_core.splat.files import render_rgba
    from gaussianfusion_core.splat.orthomosaic import ORTHOMOSAIC_VRT, load_orthomosaic, render_orthomosaic, window_of
    from gaussianfusion_core.splat.rasterise import gaussians_from_splats, render

    tiles, fused_folder, _ = fused
    splat_tiles(tiles, fused_folder, tmp_path / "splats")
    written = render_orthomosaic(tmp_path / "splats", tmp_path / "ortho", 0.2)
    assert load_orthomosaic(tmp_path / "ortho") == written and len(written.tiles) >= 12
    with rasterio.open(tmp_path / "ortho" / ORTHOMOSAIC_VRT) as raster:
        mosaic = raster.read()
        assert tuple(raster.transform)[:6] == written.transform and raster.crs is not None
    index = load_tiled(tmp_path / "splats")
    whole = every_splat(tmp_path / "splats")
    camera = grid_view(written.transform, written.width, written.height, whole.origin,
                       float(index.origin[2] + index.high[2]))
    out = render(gaussians_from_splats(whole, whole.colours()), camera)
    expected = np.moveaxis(render_rgba(out.image.numpy(), out.coverage.numpy()), 2, 0)
    difference = np.abs(mosaic.astype(int) - expected.astype(int))
    assert difference.max() <= 1 and (difference > 0).mean() < 1e-3
    assert (expected[3] > 0).mean() > 0.5 and (mosaic[:3][:, mosaic[3] == 0] == 0).all()
    edges = np.zeros(mosaic.shape[1:], dtype=bool)   # each window's first and last rows and columns
    for tile in written.tiles:
        column, row, columns, rows = window_of(index.grid, tile, written.gsd, written.height)
        edges[row, column:column + columns] = edges[row + rows - 1, column:column + columns] = True
        edges[row:row + rows, column] = edges[row:row + rows, column + columns - 1] = True
    assert (expected[3][edges] > 0).sum() > 1000
    assert difference[:, edges].max() <= 1 and (difference[:, edges] > 0).mean() < 1e-2


def test_views_of_tiled_splats_are_the_render_of_all_of_them_bit_for_bit_reading_only_the_tiles_they_may_see(
        tmp_path, fused):
    """Four pinhole cameras over the IGN flight's tiled splats (15 m tiles): 120 m up looking down
    at the middle (every tile seen), 30 m above a corner looking down through a narrow lens (the
    tiles around it), inside
    the scene 2 m above its lowest point looking across it (tile boxes through its near plane),
    and one looking away from the scene (none). Each view's PNG is the RGBA of
    ``rasterise.render`` of every splat at once, in point order, through the same camera, byte for
    byte, in both compositing modes; a photo (the whole render over its mean colour with seeded
    noise) scores the PSNR computed plainly from the two images."""
    from PIL import Image

    from gaussianfusion_core.splat.camera import Camera, look_at
    from gaussianfusion_core.splat.files import render_rgba
    from gaussianfusion_core.splat.rasterise import gaussians_from_splats, render
    from gaussianfusion_core.splat.tiled_views import load_views, render_views

    tiles, fused_folder, _ = fused
    splat_tiles(tiles, fused_folder, tmp_path / "splats")
    index, whole = load_tiled(tmp_path / "splats"), every_splat(tmp_path / "splats")
    low, high = np.asarray(index.low), np.asarray(index.high)
    middle = (low + high) / 2
    wide, narrow = (np.array([[focal, 0, 160], [0, focal, 120], [0, 0, 1]]) for focal in (200.0, 800.0))
    views = {"above": (wide, middle + [0, 0, 120], middle), "corner": (narrow, low + [4, 4, 30], low + [4.1, 4, 0]),
             "inside": (wide, np.array([middle[0], low[1] + 1, low[2] + 2]), np.array([middle[0], high[1], low[2] + 2])),
             "away": (wide, middle + [0, 0, 120], middle + [0, 0, 240])}
    cameras = [Camera(320, 240, intrinsics, look_at(eye, target), "pinhole", name)
               for name, (intrinsics, eye, target) in views.items()]
    rng = np.random.default_rng(5)
    for mode in ("alpha", "normalised"):
        expected, photos = {}, {}
        for camera in cameras:
            out = render(gaussians_from_splats(whole, whole.colours()), camera, mode)
            expected[camera.name] = render_rgba(out.image.numpy(), out.coverage.numpy(), mode)
            if camera.name == "above" and mode == "alpha":
                image, coverage = out.image.numpy(), out.coverage.numpy()
                photo = np.clip(image + (1 - coverage)[..., None] * 0.5 + rng.normal(0, 0.05, image.shape), 0, 1)
                photos["above"] = photo.astype(np.float32)
                shown = image + (1 - coverage)[..., None] * photos["above"].reshape(-1, 3).mean(axis=0)
                expected_psnr = 10 * np.log10(1 / np.mean((shown - photos["above"]) ** 2))
        record = render_views(tmp_path / "splats", cameras, tmp_path / mode, mode, photos)
        assert load_views(tmp_path / mode) == record
        for camera in cameras:
            with Image.open(tmp_path / mode / f"{camera.name}.png") as image:
                np.testing.assert_array_equal(np.asarray(image), expected[camera.name], err_msg=f"{mode} {camera.name}")
        read = {view.name: view.tiles_read for view in record.views}
        assert read["above"] == len(index.tiles) and 0 < read["corner"] < len(index.tiles) / 3 and read["away"] == 0
        assert {view.name for view in record.views if view.splats} == {"above", "corner", "inside"}
        scored = {view.name: (view.psnr_db, view.ssim) for view in record.views if view.psnr_db is not None}
        if mode == "alpha":
            assert list(scored) == ["above"] and scored["above"][0] == pytest.approx(expected_psnr, abs=1e-3)
            assert 0 < scored["above"][1] < 1
        else:
            assert scored == {}


def test_the_render_command_makes_the_orthomosaic_of_a_folder_of_tiled_splats_and_refuses_a_view_or_other_frame_for_it(
        tmp_path, fused, capsys):
    import json

    from gaussianfusion_assets.cli import main
    from gaussianfusion_core.splat.orthomosaic import ORTHOMOSAIC_VRT, load_orthomosaic

    tiles, fused_folder, _ = fused
    splat_tiles(tiles, fused_folder, tmp_path / "splats")
    assert main(["render", str(tmp_path / "splats"), "-o", str(tmp_path / "ortho"), "--gsd", "0.5", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    made = load_orthomosaic(tmp_path / "ortho")
    assert summary["windows"] == len(made.tiles) > 0 and made.gsd == 0.5 and (tmp_path / "ortho" / ORTHOMOSAIC_VRT).is_file()
    assert main(["render", str(tmp_path / "splats"), "-o", str(tmp_path / "other"), "--view", "oblique"]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "--view does not apply" in error[0] and not (tmp_path / "other").exists()
    model = FLIGHTS.parent / "splats" / "lund_model"   # georeferenced in UTM 33N, the splats in Lambert-93
    for extra, said in ((["--gsd", "0.5"], "--gsd does not apply"), ([], "the splats and the COLMAP model are in "
                                                                       "different CRSs")):
        assert main(["render", str(tmp_path / "splats"), "--colmap", str(model), "-o", str(tmp_path / "other"),
                     *extra]) == 2
        error = capsys.readouterr().err.strip().splitlines()
        assert len(error) == 1 and said in error[0] and not (tmp_path / "other").exists()
