"""Splats and real cameras: COLMAP models as posed frames, undistortion, optimisation against the
frames and scores on frames held out (``gaussianfusion_core.splat.frames`` / ``optimise``), the
SfM matching plan, and the commands ``render --colmap`` and ``optimise-splats``.

The model is the georeferenced SfM of the lund photos (fixtures/splats/lund_model, made by
``gaussianfusion_core.sfm.reconstruct`` from fixtures/flights/lund/images; see its PROVENANCE)."""

import json
from pathlib import Path

import numpy as np
import pytest

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.exif import FramePose
from gaussianfusion_core.sfm import EXHAUSTIVE_UP_TO, matching_plan
from gaussianfusion_core.splat.files import write_splats
from gaussianfusion_core.splat.frames import (image_reader, model_cameras, posed_frames, read_colmap_model,
                                              registered, undistorted)
from gaussianfusion_core.splat.initialise import splats_from_cloud
from gaussianfusion_core.splat.optimise import OptimiseParams, held_out_scores, optimise, split_frames

FIXTURES = Path(__file__).parent.parent / "fixtures"
MODEL = FIXTURES / "splats" / "lund_model"
PHOTOS = FIXTURES / "flights" / "lund" / "images"


@pytest.fixture(scope="module")
def model():
    return read_colmap_model(MODEL)


@pytest.fixture(scope="module")
def lund_splats(model):
    points = list(model.reconstruction.points3D.values())
    xyz = np.array([point.xyz for point in points])
    rgb = np.array([point.color for point in points], dtype=np.float32) / 255
    cloud = PointCloud(xyz, model.origin, model.crs, {"red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2]})
    return splats_from_cloud(cloud)


def test_model_cameras_put_each_point_on_the_keypoint_colmap_observed(model):
    """Our pinhole camera, in a splat frame shifted from the model's, then SIMPLE_RADIAL's
    distortion written out plainly, lands each 3D point on its measured keypoint."""
    shift = np.array([120.0, -40.0, 5.0])
    cameras = {camera.name: camera for camera in model_cameras(model, model.origin + shift, model.crs)}
    errors = []
    for image in model.reconstruction.images.values():
        camera, colmap = cameras[image.name], model.reconstruction.cameras[image.camera_id]
        observed = [(p.xy, model.reconstruction.points3D[p.point3D_id].xyz) for p in image.points2D if p.has_point3D()]
        keypoints = np.array([xy for xy, _ in observed])
        xyz = np.array([xyz for _, xyz in observed]) - shift             # in the splats' frame
        local = xyz @ camera.world_to_camera[:3, :3].T + camera.world_to_camera[:3, 3]
        x, y = local[:, 0] / local[:, 2], local[:, 1] / local[:, 2]
        f, cx, cy, k = colmap.params
        radial = 1 + k * (x * x + y * y)
        errors.append(np.hypot(f * x * radial + cx - keypoints[:, 0], f * y * radial + cy - keypoints[:, 1]))
    errors = np.concatenate(errors)
    assert np.median(errors) < 1.0 and np.percentile(errors, 95) < 4.0


def _pixels(camera, xyz: np.ndarray) -> np.ndarray:
    """(N, 2) pixels of points (N, 3) in the camera's frame: K [R | t] x written out."""
    local = xyz @ camera.world_to_camera[:3, :3].T + camera.world_to_camera[:3, 3]
    return (local[:, :2] / local[:, 2:]) @ camera.intrinsics[:2, :2].T + camera.intrinsics[:2, 2]


def test_registered_model_cameras_see_the_registered_points_where_the_original_cameras_saw_them(model):
    """A registration (a known rigid motion in absolute coordinates, as aligned_clouds reports it)
    moves the cameras with the points: each point moved by it projects through the moved cameras
    onto the pixel it had before."""
    angle = np.radians(25.0)
    motion = np.eye(4)
    motion[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    motion[:3, 3] = [35.0, -12.0, 3.0]
    xyz = np.array([point.xyz for point in model.reconstruction.points3D.values()])   # relative to the origin
    absolute = xyz + model.origin
    moved = absolute @ motion[:3, :3].T + motion[:3, 3] - model.origin
    before = model_cameras(model, model.origin, model.crs)
    after = model_cameras(registered(model, motion, model.crs), model.origin, model.crs)
    assert [camera.name for camera in before] == [camera.name for camera in after]
    for old, new in zip(before, after):
        assert np.allclose(_pixels(old, xyz), _pixels(new, moved), atol=1e-6)
    assert not np.allclose(before[0].world_to_camera, after[0].world_to_camera)
    sheared = motion.copy()
    sheared[0, 1] += 0.2
    with pytest.raises(InputError, match="not a similarity"):
        registered(model, sheared, model.crs)
    with pytest.raises(InputError, match="do not share a frame"):
        registered(model, motion, None)


def test_undistorted_frame_samples_the_photo_where_the_radial_model_puts_each_ray(model):
    image = next(iter(model.reconstruction.images.values()))
    colmap = model.reconstruction.cameras[image.camera_id]
    photo = image_reader(PHOTOS)[1](image.name)
    result = undistorted(photo, colmap)
    f, cx, cy, k = colmap.params
    rows, columns = np.random.default_rng(0).integers(0, [colmap.height, colmap.width], (400, 2)).T
    x, y = (columns + 0.5 - cx) / f, (rows + 0.5 - cy) / f
    radial = 1 + k * (x * x + y * y)
    u, v = f * x * radial + cx, f * y * radial + cy
    inside = (u >= 1) & (u < colmap.width - 1) & (v >= 1) & (v < colmap.height - 1)
    assert inside.sum() > 300
    source = photo[np.floor(v[inside]).astype(int), np.floor(u[inside]).astype(int)]   # nearest pixel
    sampled = result[rows[inside], columns[inside]]
    assert np.median(np.abs(sampled - source)) < 0.03
    assert np.isnan(result).any(axis=2).sum() == (~np.isfinite(result)).any(axis=2).sum()


def test_posed_frames_refuse_splats_in_another_frame_and_name_the_model(model, lund_splats):
    with pytest.raises(InputError, match="lund_model.*splats are not"):
        model_cameras(model, np.zeros(3), None)
    with pytest.raises(InputError, match="different CRSs"):
        from pyproj import CRS

        model_cameras(model, np.zeros(3), CRS.from_epsg(2154).to_wkt())
    with pytest.raises(InputError, match="not a COLMAP model"):
        read_colmap_model(PHOTOS)


def test_a_truncated_model_is_one_clear_error(tmp_path):
    for path in MODEL.iterdir():
        data = path.read_bytes()
        (tmp_path / path.name).write_bytes(data[:3000] if path.name == "images.bin" else data)
    with pytest.raises(InputError, match=r"images.bin: an image declares 2592 2D points, more than the file holds"):
        read_colmap_model(tmp_path)


@pytest.mark.parametrize("edit, message", [
    (lambda data: b"", r"points3D.bin: truncated: no record count"),
    # the first point's track length (bytes 51–58) set to 2³⁰: 8 GiB that pycolmap would allocate
    (lambda data: data[:51] + (1 << 30).to_bytes(8, "little") + data[59:], r"points3D.bin: a 3D point's track runs past"),
    (lambda data: data + b"\0" * 5, r"points3D.bin: its records end at byte 88918 of 88923"),
])
def test_a_points3d_file_whose_tracks_do_not_fit_it_is_refused_before_pycolmap_reads_it(tmp_path, edit, message):
    for path in MODEL.iterdir():
        data = path.read_bytes()
        (tmp_path / path.name).write_bytes(edit(data) if path.name == "points3D.bin" else data)
    with pytest.raises(InputError, match=message):
        read_colmap_model(tmp_path)


def test_every_eighth_frame_is_held_out_from_the_first_by_name(model, lund_splats):
    frames = posed_frames(model, image_reader(PHOTOS)[1], lund_splats.origin, lund_splats.crs, max_width=64)
    training, held_out = split_frames(frames, 8)
    names = sorted(frame.name for frame in frames)
    assert [frame.name for frame in held_out] == names[::8]
    assert {frame.name for frame in training} == set(names) - set(names[::8])
    assert frames[0].image.shape == (48, 64, 3) and frames[0].camera.width == 64


def test_optimisation_is_deterministic_for_a_seed_and_densifies(model, lund_splats):
    frames = posed_frames(model, image_reader(PHOTOS)[1], lund_splats.origin, lund_splats.crs, max_width=64)
    training, held_out = split_frames(frames, 8)
    params = OptimiseParams(steps=8, max_width=64, densify_from=4, densify_every=4, densify_until=1.0)
    first, second = optimise(lund_splats, training, params), optimise(lund_splats, training, params)
    # the same schedule, densification and splats; values to float32 rounding (torch's threaded sums)
    assert [row["splats"] for row in first.history] == [row["splats"] for row in second.history]
    np.testing.assert_allclose(first.splats.centres, second.splats.centres, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(first.splats.sh_dc, second.splats.sh_dc, rtol=1e-5, atol=1e-5)
    assert first.history[-1]["splats"] != len(lund_splats)                 # densification changed the set
    assert first.ended_by == "steps" and first.steps == 8
    rows = held_out_scores(lund_splats, first.splats, held_out, training=training)
    assert [row["frame"] for row in rows] == [frame.name for frame in held_out]
    assert all(np.isfinite(row["optimised_psnr_db"]) and 0 < row["optimised_ssim"] <= 1 for row in rows)


def test_psnr_is_ten_log_of_one_over_the_mean_squared_error():
    import torch

    from gaussianfusion_core.splat.optimise import psnr

    target = torch.tensor([[[0.2], [0.4]], [[float("nan")], [0.8]]])
    image = torch.tensor([[[0.3], [0.4]], [[0.0], [0.6]]])
    assert psnr(image, target) == pytest.approx(10 * np.log10(1 / ((0.1 ** 2 + 0 + 0.2 ** 2) / 3)))


def test_matching_plan_is_exhaustive_for_small_sets_then_by_gps_then_sequential():
    with_gps = FramePose(latitude=55.7, longitude=13.2, absolute_altitude=30.0)
    without = FramePose()
    assert matching_plan([with_gps] * EXHAUSTIVE_UP_TO)["method"] == "exhaustive"
    assert matching_plan([with_gps] * (EXHAUSTIVE_UP_TO + 1))["method"] == "spatial"
    assert matching_plan([with_gps] * EXHAUSTIVE_UP_TO + [without])["method"] == "sequential"
    assert matching_plan([with_gps] * (EXHAUSTIVE_UP_TO + 1), positions_reach_colmap=False)["method"] == "sequential"
    # a flight's own thresholds (lund's: every pair up to 20 photos, else the 15 nearest)
    assert matching_plan([with_gps] * 20, True, 20, 15)["method"] == "exhaustive"
    assert matching_plan([with_gps] * 29, True, 20, 15) == {
        "method": "spatial", "neighbours": 15, "reason": "29 images with GPS: each is matched with its 15 nearest"}


def test_render_colmap_image_and_optimise_splats_from_the_command_line(tmp_path, lund_splats, capsys):
    from PIL import Image

    from gaussianfusion_assets.cli import main

    splats = write_splats(lund_splats, tmp_path / "lund.ply")
    out = tmp_path / "frame.png"
    assert main(["render", str(splats), "--colmap", str(MODEL), "--image", "05.jpg", "--width", "200",
                 "-o", str(out), "--json"]) == 0
    assert Image.open(out).size == (200, 150)
    assert json.loads(capsys.readouterr().out)["views"] == ["05.jpg"]
    assert main(["render", str(splats), "--colmap", str(MODEL), "--image", "nope.jpg", "-o", str(tmp_path / "x.png")]) == 2
    assert "nope.jpg" in capsys.readouterr().err and not (tmp_path / "x.png").exists()
    optimised = tmp_path / "optimised.ply"
    assert main(["optimise-splats", str(splats), "--colmap", str(MODEL), "--images", str(PHOTOS), "-o", str(optimised),
                 "--steps", "10", "--max-width", "48", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["held_out_frames"] == sorted(p.name for p in PHOTOS.iterdir())[::8]
    assert {"init_psnr_db", "optimised_psnr_db", "init_ssim", "optimised_ssim"} <= set(summary)
    assert optimised.is_file() and summary["steps"] == 10


@pytest.mark.slow
def test_optimised_splats_beat_the_init_only_render_by_3_db_on_held_out_lund_photos(model, lund_splats):
    params = OptimiseParams(steps=300, max_width=256)
    frames = posed_frames(model, image_reader(PHOTOS)[1], lund_splats.origin, lund_splats.crs, params.max_width)
    training, held_out = split_frames(frames, params.holdout_every)
    result = optimise(lund_splats, training, params)
    rows = held_out_scores(lund_splats, result.splats, held_out, training=training)
    gain = np.mean([row["optimised_psnr_db"] for row in rows]) - np.mean([row["init_psnr_db"] for row in rows])
    assert gain >= 3.0
    assert np.mean([row["optimised_ssim"] for row in rows]) > np.mean([row["init_ssim"] for row in rows])


def test_products_keep_a_model_folder_and_files_only_inputs_read_just_its_files(tmp_path, model):
    """sensor_clouds keeps ``<modality>_colmap/`` beside its clouds: written in a sub-folder, read
    back under the same names, and a files-only input gets the model files and no cloud."""
    from gaussianfusion_assets.io_manager import read_product, write_product

    files = {f"rgb_colmap/{path.name}": path.read_bytes() for path in sorted(MODEL.iterdir())}
    cloud = PointCloud(np.zeros((3, 3)), np.zeros(3), None, {})
    folder = tmp_path / "lund" / "sensor_clouds"
    written = write_product(folder, "sensor_clouds", {"rgb": cloud, **files})
    assert {path.relative_to(folder).as_posix() for path in written} == {"rgb.laz", *files}
    assert read_product(folder, "sensor_clouds", kind="files") == files
    assert set(read_product(folder, "sensor_clouds", kind="cloud")) == {"rgb"}


def test_a_frame_that_sees_no_splat_leaves_the_splats_as_they_are(model, lund_splats):
    from dataclasses import replace as replaced

    from gaussianfusion_core.splat.frames import PosedFrame

    frame = posed_frames(model, image_reader(PHOTOS)[1], lund_splats.origin, lund_splats.crs, max_width=32)[0]
    away = frame.camera.world_to_camera.copy()
    away[:3] = np.diag([-1.0, 1.0, -1.0]) @ away[:3]                       # turned round: everything behind
    blind = PosedFrame(replaced(frame.camera, world_to_camera=away), frame.image, frame.name)
    result = optimise(lund_splats, [blind], OptimiseParams(steps=3, max_width=32))
    assert result.steps == 3 and np.allclose(result.splats.centres, lund_splats.centres, atol=1e-4)
    assert np.isfinite(result.splats.sh_dc).all()
