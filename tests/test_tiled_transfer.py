"""A second cloud's transfer onto the LiDAR tile by tile (``tiled_transfer``) on derived data: the
IGN tile's LiDAR (60,653 real points) and a thermal cloud made from it (``conftest.derived_thermal_cloud``:
a random half of its points carrying real M2EA °C draped over the tile, moved by a known rigid
motion), with the tile's RGB orthophoto. The tiled registration and fusion against the whole
clouds' (``integrate.align_sensor_clouds`` and ``fuse``), the registration on samples against the
known motion, and the failures a user can meet."""

from __future__ import annotations

import shutil
from dataclasses import replace

import laspy
import numpy as np
import pytest

from gaussianfusion_core.cloud import PointCloud, same_crs
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.flight import load_manifest
from gaussianfusion_core.integrate import align_sensor_clouds, fuse, raster_sources, read_sensor_clouds
from gaussianfusion_core.io import read_cloud, read_las, write_las
from gaussianfusion_core.io.las_tiles import load_tiled, tile_las
from gaussianfusion_core.tiled_stages import fuse_tiles, load_tiled_fusion
from gaussianfusion_core.tiled_transfer import ALIGNMENT_INDEX, align_cloud_tiles, load_alignments, placed_clouds
from tests.conftest import FLIGHTS, derived_thermal_cloud
from tests.test_tiled_stages import HALO, IGN_LAZ, SIZE


def known_motion(cloud: PointCloud) -> np.ndarray:
    """A rigid motion (4 × 4, absolute) about the cloud's centre: 2° about z, 0.5° about x, then
    (4, −3, 1.5) m."""
    centre = cloud.origin + cloud.xyz.mean(axis=0)
    yaw, roll = np.radians(2.0), np.radians(0.5)
    rotation = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]) @ \
        np.array([[1, 0, 0], [0, np.cos(roll), -np.sin(roll)], [0, np.sin(roll), np.cos(roll)]])
    motion = np.eye(4)
    motion[:3, :3], motion[:3, 3] = rotation, centre - rotation @ centre + np.array([4.0, -3.0, 1.5])
    return motion


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """The flight folder (LiDAR, the moved thermal cloud, the RGB orthophoto), the LiDAR's tiles and
    the motion the thermal cloud was moved by."""
    root = tmp_path_factory.mktemp("tiled-transfer")
    folder = root / "lidar-thermal-cloud"
    folder.mkdir()
    shutil.copy(IGN_LAZ, folder / "tile.laz")
    shutil.copy(FLIGHTS / "ign-77055-627760" / "test_data_rgb.tif", folder / "rgb.tif")
    motion = known_motion(read_cloud(IGN_LAZ))
    derived_thermal_cloud(folder / "thermal_cloud.laz", motion)
    (folder / "flight.toml").write_text(
        '[inputs.lidar]\ncloud = "tile.laz"\n[inputs.thermal]\ncloud = "thermal_cloud.laz"\n'
        '[inputs.rgb]\nraster = "rgb.tif"\nbands = ["red", "green", "blue"]\n'
        '[sensor_clouds]\nlidar_classes = []\n')
    tile_las(folder / "tile.laz", root / "tiles", SIZE, HALO)
    return folder, root / "tiles", motion


def test_a_thermal_clouds_transfer_tile_by_tile_equals_the_whole_aligned_clouds_point_for_point_and_along_borders(
        tmp_path, flight):
    """With samples as large as the clouds, the tiled registration is the whole clouds' (the same
    transform, exactly), and the tiled fused cloud is ``fuse`` of the whole aligned clouds: the
    thermal cloud's °C and τ, the orthophoto's colours, the confidence and the modality mask
    identical at every point, and on the points within 1 m of a tile border (both written as LAZ 1.4,
    as the assets write them)."""
    folder, tiles, _ = flight
    manifest = load_manifest(folder)
    sensor = read_sensor_clouds(manifest, manifest.params("sensor_clouds"))
    aligned, results = align_sensor_clouds(sensor.clouds, manifest.params("aligned_clouds"))
    whole = read_las(write_las(fuse(manifest, aligned, manifest.params("fused_cloud")), tmp_path / "whole.laz",
                               las14=True))   # as the fused_cloud asset writes it

    alignments = align_cloud_tiles(tiles, {"thermal": folder / "thermal_cloud.laz"}, tmp_path / "aligned", 200_000,
                                   manifest.params("aligned_clouds"), manifest.crs)
    assert alignments == load_alignments(tmp_path / "aligned")
    assert alignments["thermal"].sampled == (len(sensor.clouds["thermal"]), len(sensor.clouds["lidar"]))
    np.testing.assert_array_equal(alignments["thermal"].transform, results["thermal"].transform)
    placed = placed_clouds(tmp_path / "aligned", tiles, manifest.crs, manifest.params("sensor_clouds").tau_scale)
    assert [cloud.names for cloud in placed] == [("temperature", "tau")]
    fusion = fuse_tiles(tiles, tmp_path / "fused", raster_sources(manifest), "bilinear", manifest.crs, clouds=placed)
    _, tiled, numbers = load_tiled_fusion(tmp_path / "fused")
    np.testing.assert_array_equal(numbers, np.arange(len(whole)))
    assert fusion.clouds == ("thermal [temperature, tau]",)
    assert fusion.transferred == (int((whole.attrs["source_modality"] & 4 > 0).sum()),)
    assert 0 < fusion.transferred[0] < len(whole)   # the thermal cloud's edges leave some LiDAR points unassigned
    near_border = load_tiled(tiles).grid.distance_to_edge(whole.xyz[:, :2]) < 1.0
    assert near_border.sum() > 5000
    for name in ("temperature", "tau", "red", "green", "blue", "confidence", "source_modality", "intensity"):
        np.testing.assert_array_equal(tiled.attrs[name], whole.attrs[name], err_msg=name)
        np.testing.assert_array_equal(tiled.attrs[name][near_border], whole.attrs[name][near_border], err_msg=name)


def derived_rgb_cloud(path, motion: np.ndarray, seed: int = 5) -> None:
    """An RGB cloud derived from real data: another random half of the IGN tile's points with their
    own colours, each jittered by 2 cm (seeded) so that its registration leaves residuals, moved
    by ``motion``."""
    cloud = read_cloud(IGN_LAZ)
    rng = np.random.default_rng(seed)
    half = cloud.select(np.sort(rng.permutation(len(cloud))[: len(cloud) // 2]))
    jittered = PointCloud(half.xyz + rng.normal(0.0, 0.02, half.xyz.shape), half.origin, half.crs,
                          {name: half.attrs[name] for name in ("red", "green", "blue")})
    write_las(jittered.transform(motion), path)


def test_rgb_t_fused_on_the_rgb_clouds_own_tiles_equals_the_whole_rgb_t_fusion_moved_into_the_lidars_frame(
        tmp_path, flight):
    """The derived thermal cloud (moved by the known motion) and a derived RGB cloud (moved by its
    inverse; both registrations pinned to the motions' inverses), in 15 m tiles with 8 m halos:
    RGB-T fused on the RGB cloud's tiles (the thermal placed on them by its registration and the
    RGB's inverse, each tile then moved into the LiDAR's frame) is ``fuse`` of the whole aligned
    clouds for RGB-T: the RGB cloud's points where its registration puts them and their colours,
    the thermal's °C and τ, the confidence, the modality mask and the registration's residual at
    every point, as written in LAZ 1.4; its index holds the moved points' extent and its record
    the motion; its COPC holds every point, and a box query finds those the box holds."""
    from gaussianfusion_core.integrate import COMBINATIONS
    from gaussianfusion_core.tiled_transfer import fusion_reference, fusion_tiles

    source, _, motion = flight
    folder = tmp_path / "rgb-thermal"
    folder.mkdir()
    for name in ("tile.laz", "thermal_cloud.laz"):
        shutil.copy(source / name, folder / name)
    derived_rgb_cloud(folder / "rgb_cloud.laz", np.linalg.inv(motion))
    (folder / "flight.toml").write_text(
        (source / "flight.toml").read_text().replace('raster = "rgb.tif"\nbands = ["red", "green", "blue"]',
                                                     'cloud = "rgb_cloud.laz"'))
    manifest = load_manifest(folder)
    modalities = COMBINATIONS["rgb_thermal"]
    assert fusion_reference(manifest, modalities) == "rgb" and fusion_reference(manifest) == "lidar"
    sensor = read_sensor_clouds(manifest, manifest.params("sensor_clouds"))
    # both registrations pinned to the known motions' inverses (registration has tests of its own)
    params = replace(manifest.params("aligned_clouds"), pinned={"thermal": np.linalg.inv(motion), "rgb": motion})
    aligned, results = align_sensor_clouds(sensor.clouds, params)
    whole = read_las(write_las(fuse(manifest, aligned, manifest.params("fused_cloud"), modalities),
                               tmp_path / "whole.laz", las14=True))
    tiles = tmp_path / "lidar_tiles"
    tile_las(folder / "tile.laz", tiles, SIZE, HALO)
    align_cloud_tiles(tiles, {"thermal": folder / "thermal_cloud.laz", "rgb": folder / "rgb_cloud.laz"},
                      tmp_path / "aligned", 200_000, params, manifest.crs)
    inputs = fusion_tiles(tiles, tmp_path / "aligned", "rgb", manifest.crs,
                          manifest.params("sensor_clouds").tau_scale, modalities=modalities)
    assert inputs.folder == tmp_path / "aligned" / "rgb" and [cloud.modality for cloud in inputs.clouds] == ["thermal"]
    fusion = fuse_tiles(inputs.folder, tmp_path / "fused", raster_sources(manifest, modalities), "bilinear",
                        manifest.crs, clouds=inputs.clouds, moved=inputs.moved)
    _, tiled, numbers = load_tiled_fusion(tmp_path / "fused")
    np.testing.assert_array_equal(numbers, np.arange(len(whole)))
    assert fusion.reference == "rgb" and np.allclose(fusion.moved_by, results["rgb"].transform, atol=0)
    assert fusion.transferred == (int((whole.attrs["source_modality"] & 4 > 0).sum()),) and fusion.transferred[0] > 0
    # the same LAZ coordinates: what differs is float64's rounding of each file's origin + offset
    np.testing.assert_allclose(tiled.absolute_xyz, whole.absolute_xyz, rtol=0, atol=1e-8)
    assert set(tiled.attrs) == set(whole.attrs)
    residual = whole.attrs["residual"]
    assert 0.01 < np.median(residual) < 0.06   # the 2 cm jitter, seen from the LiDAR
    np.testing.assert_allclose(tiled.attrs["residual"], residual, rtol=1e-5, atol=1e-6)
    for name in ("temperature", "tau", "red", "green", "blue", "confidence", "source_modality"):
        np.testing.assert_allclose(tiled.attrs[name], whole.attrs[name], rtol=1e-6, atol=0, err_msg=name)
    for axis in "xyz":
        np.testing.assert_allclose(tiled.attrs[f"normal_{axis}"], whole.attrs[f"normal_{axis}"], atol=1e-4)
    index = load_tiled(tmp_path / "fused")
    moved = tiled.xyz_relative_to(np.asarray(index.origin))
    np.testing.assert_allclose(index.low, moved.min(axis=0), rtol=0, atol=1e-8)
    np.testing.assert_allclose(index.high, moved.max(axis=0), rtol=0, atol=1e-8)
    np.testing.assert_allclose(index.mean, moved.mean(axis=0), rtol=0, atol=1e-3)
    with laspy.CopcReader.open(tmp_path / "fused" / "fused.copc.laz") as copc:   # moved points off their cells
        assert len(copc.query()) == len(whole)
        inside = copc.query(bounds=laspy.copc.Bounds(mins=copc.header.mins, maxs=copc.header.mins + [20.0, 20.0, 1e3]))
        low = copc.header.mins
        assert len(inside) == int(((tiled.absolute_xyz[:, :2] >= low[:2])
                                   & (tiled.absolute_xyz[:, :2] <= low[:2] + 20.0)).all(axis=1).sum()) > 0


def test_registrations_not_rigid_together_are_refused_for_a_fusion_on_the_rgb_clouds_tiles(flight):
    """A thermal registration scaled by 2 (as an unscaled reconstruction's could be) against a
    rigid RGB one: placing the thermal cloud on the RGB cloud's grid would change its distances,
    so ``relative_motion`` refuses in one line naming the thermal cloud; with both rigid, it maps
    each thermal point where the RGB's inverse takes its registered position (computed plainly)."""
    from gaussianfusion_core.tiled_transfer import relative_motion

    _, _, motion = flight
    scaled = motion.copy()
    scaled[:3, :3] *= 2.0
    rgb, names = np.linalg.inv(motion), ("thermal", "rgb")
    point = np.array([770_550.0, 6_277_600.0, 80.0, 1.0])
    expected = np.linalg.solve(rgb, motion @ point)
    np.testing.assert_allclose(relative_motion(rgb, motion, names) @ point, expected, rtol=0, atol=1e-6)
    with pytest.raises(InputError, match="thermal_cloud.laz: the registrations of thermal and rgb are not rigid"):
        relative_motion(rgb, scaled, names, "thermal_cloud.laz")


def sfm_stand_in(cloud: PointCloud):
    """``integrate.reconstruct_images`` replaced: it gives ``cloud`` as the reconstruction of any
    folder, with two frames and a one-file model (structure from motion itself is tested on real
    photos in ``test_tiled_assets``)."""
    from gaussianfusion_core.sfm import SfmResult

    frames = [{"frame": "a_T.JPG", "registered": True}, {"frame": "b_T.JPG", "registered": True}]
    return lambda spec, params, seed=0, progress=None: SfmResult(
        cloud, 2, 2, 0.4, True, 1.0, 0.2, 0.0, message="2 of 2 frames", frames=frames, model_files={"cameras.bin": b"\0"})


@pytest.mark.slow   # about 28 s (stop 37, in the suite): the default suite keeps under its 10 minutes
def test_a_thermal_cloud_reconstructed_from_frames_is_kept_tiled_and_fused_with_the_tau_its_frames_gave_it(
        tmp_path, flight, monkeypatch):
    """A thermal modality given as frames, its reconstruction stood in for by the derived thermal
    cloud with a τ of its own (°C / 40, as a scale over the frames' pixels would give, unlike its
    °C scaled over the cloud): ``align_cloud_tiles`` keeps the reconstruction (cloud.laz, frames,
    model, record), tiles and registers it, and the fused tiles carry that τ, equal to ``fuse`` of
    the whole aligned clouds as ``sensor_clouds`` would hand them over (written as LAZ 1.4 and read
    back). A reconstruction georeferenced in another CRS (UTM 31N) is kept in the LiDAR's."""
    import json

    from gaussianfusion_core import integrate
    from gaussianfusion_core.flight import ModalityInput
    from gaussianfusion_core.thermal import TauScale, normalised_temperature

    folder, tiles, _ = flight
    manifest = load_manifest(folder)
    thermal = read_cloud(folder / "thermal_cloud.laz")
    tau = np.clip(thermal.attrs["temperature"] / 40.0, 0.0, 1.0).astype(np.float32)
    assert not np.allclose(tau, normalised_temperature(thermal.attrs["temperature"], TauScale()), atol=0.05)
    monkeypatch.setattr(integrate, "reconstruct_images", sfm_stand_in(thermal.with_attrs(tau=tau)))
    frames = ModalityInput("thermal", images=folder / "frames")
    alignments = align_cloud_tiles(tiles, {"thermal": frames}, tmp_path / "aligned", 200_000,
                                   manifest.params("aligned_clouds"), manifest.crs)
    kept = tmp_path / "aligned" / "thermal_reconstruction"
    assert alignments["thermal"].reconstruction == kept.name and alignments["thermal"].source == str(folder / "frames")
    assert sorted(path.name for path in kept.iterdir()) == ["cloud.laz", "colmap", "frames.parquet", "reconstruction.json"]
    assert json.loads((kept / "reconstruction.json").read_text())["registered"] == 2
    placed = placed_clouds(tmp_path / "aligned", tiles, manifest.crs, manifest.params("sensor_clouds").tau_scale)
    assert [(cloud.names, cloud.tau_bounds) for cloud in placed] == [(("temperature", "tau"), None)]
    fuse_tiles(tiles, tmp_path / "fused", [], crs=manifest.crs, clouds=placed)
    reconstructed = read_las(write_las(thermal.with_attrs(tau=tau), tmp_path / "thermal.laz", las14=True))
    lidar = read_sensor_clouds(manifest, manifest.params("sensor_clouds")).clouds["lidar"]
    aligned, _ = align_sensor_clouds({"lidar": lidar, "thermal": reconstructed}, manifest.params("aligned_clouds"))
    whole = read_las(write_las(fuse(manifest, aligned, manifest.params("fused_cloud"), ["lidar", "thermal"]),
                               tmp_path / "whole.laz", las14=True))
    fused = load_tiled_fusion(tmp_path / "fused")[1]
    for name in ("temperature", "tau", "confidence", "source_modality"):
        np.testing.assert_array_equal(fused.attrs[name], whole.attrs[name], err_msg=name)

    monkeypatch.setattr(integrate, "reconstruct_images", sfm_stand_in(thermal.to_crs("EPSG:32631")))
    align_cloud_tiles(tiles, {"thermal": frames}, tmp_path / "utm", 200_000, manifest.params("aligned_clouds"), manifest.crs)
    back = read_las(tmp_path / "utm" / "thermal_reconstruction" / "cloud.laz")
    assert same_crs(back.crs, lidar.crs) and not same_crs(back.crs, "EPSG:32631")
    assert np.abs(back.xyz_relative_to(thermal.origin) - thermal.xyz).max() < 0.002


def test_a_registration_on_seeded_samples_recovers_the_known_motion_within_a_centimetre(tmp_path, flight):
    """15,000 points of each cloud (half the thermal cloud, a quarter of the LiDAR): the thermal
    cloud moved by the registration lies within 1 cm RMS and 2 cm at worst of where the known
    motion's inverse puts it; the record says converged and how many points each sample held."""
    folder, tiles, motion = flight
    manifest = load_manifest(folder)
    alignment = align_cloud_tiles(tiles, {"thermal": folder / "thermal_cloud.laz"}, tmp_path / "aligned", 15_000,
                                  manifest.params("aligned_clouds"), manifest.crs)["thermal"]
    assert alignment.sampled == (15_000, 15_000) and alignment.registration["verdict"] == "converged"
    thermal = read_cloud(folder / "thermal_cloud.laz")
    error = np.linalg.norm(thermal.transform(alignment.transform).xyz - thermal.transform(np.linalg.inv(motion)).xyz,
                           axis=1)
    assert np.sqrt(np.mean(error**2)) < 0.01 and error.max() < 0.02
    assert (tmp_path / "aligned" / ALIGNMENT_INDEX).is_file() and (tmp_path / "aligned" / "thermal" / "tiles.json").is_file()


def test_a_halo_narrower_than_the_transfer_reach_fails_naming_the_tile_and_leaves_no_folder(tmp_path, flight):
    """The thermal cloud as a sparser one would be (unassigned beyond 9 m, where its spacing gives
    about 0.6 m) over LiDAR tiles with 8 m halos: a point 8–9 m past a tile's edge could still give
    it a value, so the fusion fails in one line naming the tile and the halo, and no folder is left."""

    folder, tiles, _ = flight
    manifest = load_manifest(folder)
    align_cloud_tiles(tiles, {"thermal": folder / "thermal_cloud.laz"}, tmp_path / "aligned", 200_000,
                      manifest.params("aligned_clouds"), manifest.crs)
    placed = placed_clouds(tmp_path / "aligned", tiles, manifest.crs)
    assert 0.5 < placed[0].max_distance < 0.7
    with pytest.raises(InputError, match=r"tile \d+: the halo \(8\) is narrower than the thermal cloud's transfer "
                                         r"reach \(9, 3 × its spacing\): cut the file again with a wider halo"):
        fuse_tiles(tiles, tmp_path / "fused", [], clouds=[replace(placed[0], max_distance=9.0)])
    assert not (tmp_path / "fused").exists()


def test_a_second_cloud_in_another_crs_is_refused_in_one_line(tmp_path, flight):
    """A thermal cloud that names UTM 31N while the LiDAR names Lambert-93: the tiled transfer
    places clouds on the LiDAR's grid as they are, so it refuses, naming the file, and leaves no folder."""
    folder, tiles, _ = flight
    thermal = read_cloud(folder / "thermal_cloud.laz")
    other = write_las(PointCloud(thermal.xyz, thermal.origin, "EPSG:32631", thermal.attrs), tmp_path / "utm.laz")
    manifest = load_manifest(folder)
    with pytest.raises(InputError, match="utm.laz: the cloud's CRS differs from the LiDAR's") as error:
        align_cloud_tiles(tiles, {"thermal": other}, tmp_path / "aligned", 200_000, manifest.params("aligned_clouds"))
    assert "\n" not in str(error.value)
    assert not (tmp_path / "aligned").exists()


def test_the_fuse_command_registers_and_fuses_a_flights_thermal_cloud_and_refuses_frames_it_cannot_reconstruct(
        tmp_path, flight, capsys):
    """``gaussianfusion fuse TILES --flight F -o OUT --json``: the thermal cloud cut into tiles and
    registered into ``OUT-aligned`` (its verdict in the record), its °C on the fused tiles equal to
    ``fuse_tiles``' with that alignment; a flight whose thermal frames cannot be reconstructed (an
    empty folder) is one line naming the folder, exit 2, and no folder."""
    import json

    from gaussianfusion_assets.cli import main

    folder, tiles, _ = flight
    assert main(["fuse", str(tiles), "--flight", str(folder), "-o", str(tmp_path / "fused"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["registrations"]["thermal"]["verdict"] == "converged"
    assert summary["clouds"] == ["thermal [temperature, tau]"] and (tmp_path / "fused-aligned" / ALIGNMENT_INDEX).is_file()
    manifest = load_manifest(folder)
    placed = placed_clouds(tmp_path / "fused-aligned", tiles, manifest.crs)
    fuse_tiles(tiles, tmp_path / "again", raster_sources(manifest), "bilinear", manifest.crs, clouds=placed)
    np.testing.assert_array_equal(load_tiled_fusion(tmp_path / "fused")[1].attrs["temperature"],
                                  load_tiled_fusion(tmp_path / "again")[1].attrs["temperature"])
    frames = tmp_path / "frames-flight"
    frames.mkdir()
    (frames / "flight.toml").write_text('[inputs.lidar]\ncloud = "tile.laz"\n[inputs.thermal]\nimages = "frames"\n')
    shutil.copy(folder / "tile.laz", frames / "tile.laz")
    (frames / "frames").mkdir()
    assert main(["fuse", str(tiles), "--flight", str(frames), "-o", str(tmp_path / "other")]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "frames: need a folder with at least two images" in error[0], error
    assert not (tmp_path / "other").exists() and not (tmp_path / "other-aligned").exists()
