"""The splats' optimisation tile by tile (``splat.tiled_optimise``) on the lund photos (29 real
photos, fixtures/flights/lund/images) and their georeferenced SfM model (fixtures/splats/lund_model):
the tiled splats are made from that model's 977 dense points with the colours COLMAP gave them
(derived: the SfM cloud stands in for a LiDAR file), in one tile of 400 m or five of 40 m (no halo:
the splats' covariances need none here, their 20 neighbours lie within the tiles' 15 m halo)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io import write_las
from gaussianfusion_core.io.las_tiles import load_tiled, tile_las
from gaussianfusion_core.splat.files import read_splats
from gaussianfusion_core.splat.frames import PosedFrame, image_reader, posed_frames, read_colmap_model
from gaussianfusion_core.splat.initialise import SplatParams
from gaussianfusion_core.splat.optimise import OptimiseParams, held_out_scores, optimise, split_frames
from gaussianfusion_core.splat.tiled import splat_tiles, splats_frame
from gaussianfusion_core.splat.tiled_optimise import load_optimised, optimise_tiles, tiled_held_out_scores
from gaussianfusion_core.tiled_stages import fuse_tiles
from tests.test_tiled_splats import every_splat

FIXTURES = Path(__file__).parent.parent / "fixtures"
MODEL = FIXTURES / "splats" / "lund_model"
PHOTOS = FIXTURES / "flights" / "lund" / "images"
HALO = 15.0


def lund_tiled_splats(root: Path, size: float, temperature: bool = False) -> Path:
    """Tiled splats of lund's SfM cloud (its dense points, COLMAP's colours; with ``temperature``,
    a derived °C of each point's luminance, ``derived_celsius``) in tiles of ``size`` m."""
    from scipy.spatial import cKDTree

    model = read_colmap_model(MODEL)
    points = list(model.reconstruction.points3D.values())
    xyz = np.array([point.xyz for point in points])
    rgb = np.array([point.color for point in points], dtype=np.float64) / 255
    dense = cKDTree(xyz).query(xyz, k=21)[0][:, 20] < 10.0
    attrs = {"red": rgb[dense, 0], "green": rgb[dense, 1], "blue": rgb[dense, 2]}
    if temperature:
        attrs = {"temperature": derived_celsius(rgb[dense]).astype(np.float32)}
    write_las(PointCloud(xyz[dense], model.origin, model.crs, attrs), root / "cloud.laz")
    tile_las(root / "cloud.laz", root / "tiles", size, HALO)
    fuse_tiles(root / "tiles", root / "fused", [], "bilinear", model.crs)
    splat_tiles(root / "tiles", root / "fused", root / "splats", SplatParams(colour="thermal" if temperature else "rgb"))
    return root / "splats"


def derived_celsius(rgb: np.ndarray) -> np.ndarray:
    """(N, 3) or (H, W, 3) RGB 0–1 → °C: 5 + 40 × the Rec. 601 luminance (derived, not a measurement)."""
    return 5.0 + 40.0 * (rgb[..., 0] * 0.299 + rgb[..., 1] * 0.587 + rgb[..., 2] * 0.114)


@pytest.fixture(scope="module")
def five_tiles(tmp_path_factory):
    return lund_tiled_splats(tmp_path_factory.mktemp("lund-five"), 40.0)


@pytest.fixture(scope="module")
def lund_frames(five_tiles):
    """Every photo read 64 px wide in the tiled splats' frame, split by name (training, held out)."""
    return split_frames(_frames(five_tiles, 64), 8)


def _frames(folder: Path, width: int) -> list[PosedFrame]:
    origin, crs = splats_frame(folder)
    return posed_frames(read_colmap_model(MODEL), image_reader(PHOTOS)[1], origin, crs, width)


def _same_frame(frames, folder: Path, reference: Path):
    """``frames`` (read in the frame of the splats of ``reference``), checked to be in that of ``folder``'s too."""
    assert np.array_equal(splats_frame(folder)[0], splats_frame(reference)[0])
    return frames


def test_one_tile_is_fitted_as_the_whole_optimisation_fits_it_and_scored_as_held_out_scores_scores_it(
        tmp_path, five_tiles, lund_frames):
    """With one tile, its windows are the frames (every footprint's box inside) and its block every
    splat, so 100 steps (one densification, at step 50) give the whole optimisation's splats up to
    float32 rounding, and the held-out scores from the tiles are ``held_out_scores``'."""
    folder = lund_tiled_splats(tmp_path, 400.0)
    training, held_out = _same_frame(lund_frames, folder, five_tiles)
    params = OptimiseParams(steps=100, max_width=64)
    record = optimise_tiles(folder, iter(training), tmp_path / "fitted", params)
    initial = read_splats(folder / load_tiled(folder).tiles[0].path)        # one tile: every splat
    whole = optimise(initial, training, params)
    fitted = read_splats(tmp_path / "fitted" / load_tiled(tmp_path / "fitted").tiles[0].path)
    assert len(record.tiles) == 1 and record.tiles[0].frames == len(training) and record.tiles[0].steps == 100
    assert len(fitted) == len(whole.splats) > len(initial)
    np.testing.assert_allclose(fitted.centres, whole.splats.centres, atol=1e-3)          # metres
    np.testing.assert_allclose(fitted.colours(), whole.splats.colours(), atol=1 / 255)     # within an 8-bit level
    tiled_rows = tiled_held_out_scores(folder, tmp_path / "fitted", iter(held_out))
    whole_rows = held_out_scores(initial, whole.splats, held_out, None, training)
    assert [row["frame"] for row in tiled_rows] == [frame.name for frame in held_out]
    for key in ("init_psnr_db", "optimised_psnr_db", "init_ssim", "optimised_ssim"):
        np.testing.assert_allclose([row[key] for row in tiled_rows], [row[key] for row in whole_rows], atol=2e-3)


def test_each_tile_is_fitted_on_the_frames_its_splats_draw_in_keeps_those_in_it_and_an_unseen_tile_keeps_its_own(
        tmp_path, five_tiles, lund_frames):
    """Three training frames down the street (18–20.jpg, which see two of the five tiles): a tile's frames are exactly those in which
    ``rasterise.project`` gives one of its splats a footprint (counted on all the splats at once),
    every splat a tile keeps has its centre in it (the grid's cell, written out plainly, edge
    cells taking what lies beyond), and a tile none of the frames sees keeps its splats as they were."""
    import torch

    from gaussianfusion_core.splat.rasterise import gaussians_from_splats, project

    training = [frame for frame in lund_frames[0] if frame.name in ("18.jpg", "19.jpg", "20.jpg")]
    record = optimise_tiles(five_tiles, iter(training), tmp_path / "fitted", OptimiseParams(steps=15, max_width=64))
    initial_index, index = load_tiled(five_tiles), load_tiled(tmp_path / "fitted")
    initial = every_splat(five_tiles)
    grid = initial_index.grid
    cell = lambda xy: np.clip(np.floor((xy - np.array(grid.corner)) / grid.size).astype(int), 0,  # noqa: E731
                              np.array(grid.shape) - 1) @ np.array([1, grid.shape[0]])
    owner = cell(initial.centres[:, :2])
    for fit in record.tiles:
        with torch.no_grad():
            seeing = sum(bool((project(gaussians_from_splats(initial), frame.camera).radii[:, 0].numpy()[owner == fit.tile]
                               > 0).any()) for frame in training)
        assert fit.frames == seeing, fit
        entry = next(entry for entry in index.tiles if entry.tile == fit.tile)
        kept = read_splats(tmp_path / "fitted" / entry.path)
        assert (cell(kept.centres[:, :2]) == fit.tile).all() and len(kept) == fit.splats == entry.points
        if fit.ended_by == "unseen":
            own = read_splats(five_tiles / next(e.path for e in initial_index.tiles if e.tile == fit.tile))
            np.testing.assert_array_equal(kept.centres, own.centres)
            np.testing.assert_array_equal(kept.sh_dc, own.sh_dc)
        else:
            assert fit.steps == 15 and fit.block_splats >= (owner == fit.tile).sum()
    assert {fit.ended_by for fit in record.tiles} == {"steps", "unseen"}
    assert load_optimised(tmp_path / "fitted") == record
    assert record.training_frames == tuple(frame.name for frame in training)


@pytest.mark.slow
def test_five_tiles_fit_lund_s_held_out_photos_as_well_as_the_whole_optimisation(tmp_path, five_tiles):
    """150 steps per tile at 256 px (the lund flight's schedule), against the whole optimisation's
    150: the tiles' held-out PSNR is within 0.5 dB of the whole's (measured: 13.52 against 13.35 dB)
    and 2 dB above the init-only render's."""
    training, held_out = split_frames(_frames(five_tiles, 256), 8)
    params = OptimiseParams(steps=150, max_width=256)
    optimise_tiles(five_tiles, iter(training), tmp_path / "fitted", params)
    tiled = tiled_held_out_scores(five_tiles, tmp_path / "fitted", iter(held_out))
    initial = every_splat(five_tiles)
    whole = held_out_scores(initial, optimise(initial, training, params).splats, held_out, None, training)
    mean = lambda rows, key: float(np.mean([row[key] for row in rows]))  # noqa: E731
    assert mean(tiled, "optimised_psnr_db") > mean(whole, "optimised_psnr_db") - 0.5
    assert mean(tiled, "optimised_psnr_db") > mean(tiled, "init_psnr_db") + 2.0


def test_thermal_frames_are_fitted_in_celsius_tile_by_tile_as_the_whole_optimisation_fits_them(tmp_path, five_tiles,
                                                                                                lund_frames):
    """Frames in °C (derived: ``derived_celsius`` of the photos) and splats carrying °C: one tile
    is fitted as the whole optimisation fits them, its temperatures kept per splat and its colours
    over the initial splats' thermal span."""
    folder = lund_tiled_splats(tmp_path, 400.0, temperature=True)
    training, _ = _same_frame(lund_frames, folder, five_tiles)
    celsius = [PosedFrame(frame.camera, derived_celsius(frame.image)[..., None].astype(np.float32), frame.name)
               for frame in training]
    params = OptimiseParams(steps=30, max_width=64)
    record = optimise_tiles(folder, iter(celsius), tmp_path / "fitted", params)
    initial = read_splats(folder / load_tiled(folder).tiles[0].path)        # one tile: every splat, extras too
    whole = optimise(initial, celsius, params)
    fitted = read_splats(tmp_path / "fitted" / load_tiled(tmp_path / "fitted").tiles[0].path)
    known = np.concatenate([frame.image[np.isfinite(frame.image)] for frame in celsius])
    assert record.kind == "thermal" and record.low == pytest.approx(known.min()) and \
        record.low + record.span == pytest.approx(known.max())
    spanned = json.loads((folder / "splats.json").read_text())["colour_span"]
    assert record.colour_span == pytest.approx(tuple(spanned))
    np.testing.assert_allclose(fitted.extras["temperature"], whole.splats.extras["temperature"], atol=1e-2)
    np.testing.assert_allclose(fitted.centres, whole.splats.centres, atol=1e-3)


def test_frames_that_cannot_be_fitted_are_refused_in_one_line_and_leave_no_product(tmp_path, five_tiles, lund_frames):
    training = lund_frames[0]
    grey = PosedFrame(training[1].camera, training[1].image[..., :1], training[1].name)
    for frames, message in (([], "no training frames"), ([training[0], grey], "must all be RGB")):
        with pytest.raises(InputError, match=message):
            optimise_tiles(five_tiles, iter(frames), tmp_path / "fitted")
        assert not (tmp_path / "fitted").exists()
    with pytest.raises(InputError, match="tiles.json: no tile index"):
        optimise_tiles(tmp_path, iter(training), tmp_path / "fitted")


def test_optimise_splats_fits_a_folder_of_tiled_splats_into_a_folder_from_the_command_line(
        tmp_path, five_tiles, capsys):
    from gaussianfusion_assets.cli import main

    out = tmp_path / "fitted"
    assert main(["optimise-splats", str(five_tiles), "--colmap", str(MODEL), "--images", str(PHOTOS), "-o",
                 str(tmp_path / "fitted.ply")]) == 2
    assert "folder" in capsys.readouterr().err and not (tmp_path / "fitted.ply").exists()
    assert main(["optimise-splats", str(five_tiles), "--colmap", str(MODEL), "--images", str(PHOTOS), "-o", str(out),
                 "--steps", "5", "--max-width", "48", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["held_out_frames"] == sorted(p.name for p in PHOTOS.iterdir())[::8]
    assert summary["tiles"] == len(load_tiled(five_tiles).tiles) and summary["splats_after"] == load_optimised(out).splats
    assert {"init_psnr_db", "optimised_psnr_db", "init_ssim", "optimised_ssim"} <= set(summary)
