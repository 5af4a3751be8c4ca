"""Gaussian splats: initialisation from real clouds, 3DGS PLY and SPZ files, projection and
compositing, each against something independent (plain NumPy definitions, plyfile, gsply, gsplat's
pure-torch reference helpers, a per-pixel loop written out, finite differences)."""

from __future__ import annotations

import gzip
import json
import struct

import numpy as np
import pytest
import torch
from conftest import FIXTURES, IGN_LAZ, IGN_RGB

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io import read_cloud
from gaussianfusion_core.io.raster import read_raster
from gaussianfusion_core.splat.camera import Camera, grid_view, look_at, nadir_view, oblique_views
from gaussianfusion_core.splat.files import read_splats, render_rgba, write_splats
from gaussianfusion_core.splat.gaussians import Splats, covariance, quaternion_to_rotation, rotation_to_quaternion
from gaussianfusion_core.splat.initialise import COLOURINGS, UNKNOWN_COLOUR, SplatParams, splats_from_cloud
from gaussianfusion_core.splat.composite import MAX_ALPHA, MIN_ALPHA, MIN_TRANSMITTANCE
from gaussianfusion_core.splat.rasterise import (
    Gaussians,
    gaussians_from_splats,
    project,
    render,
    spherical_harmonics,
)
from gaussianfusion_core.splat.spz import read_splats_spz, write_splats_spz
from gaussianfusion_core.transfer import sample_raster

FOURTH_ST = FIXTURES / "splats" / "fourth_st.spz"


@pytest.fixture(scope="module")
def ign_cloud() -> PointCloud:
    """The IGN flight's tile coloured from its own orthophoto (the fused cloud's RGB path)."""
    cloud = read_cloud(IGN_LAZ)
    sample = sample_raster(cloud, read_raster(IGN_RGB), ["red", "green", "blue"])
    return PointCloud(cloud.xyz, cloud.origin, cloud.crs, {**cloud.attrs, **sample.values})


@pytest.fixture(scope="module")
def ign_splats(ign_cloud) -> Splats:
    return splats_from_cloud(ign_cloud)


@pytest.fixture(scope="module")
def fourth_st() -> Splats:
    return read_splats_spz(FOURTH_ST)


def _crop(cloud: PointCloud, size: float) -> PointCloud:
    low = cloud.xyz.min(axis=0)
    keep = np.all(cloud.xyz[:, :2] < low[:2] + size, axis=1)
    return PointCloud(cloud.xyz[keep], cloud.origin, cloud.crs, {k: v[keep] for k, v in cloud.attrs.items()})


# --- initialisation -------------------------------------------------------------------------------

def test_splat_covariance_is_the_k_neighbourhood_covariance_plus_lambda(ign_cloud, ign_splats):
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    chosen = rng.choice(len(ign_cloud), 200, replace=False)
    _, neighbours = cKDTree(ign_cloud.xyz).query(ign_cloud.xyz[chosen], k=20)
    expected = np.stack([np.cov(ign_cloud.xyz[n].T, bias=True) for n in neighbours]) + 1e-4 * np.eye(3)
    got = ign_splats.covariances()[chosen]
    assert np.allclose(got, expected, rtol=1e-4, atol=1e-6)
    assert np.array_equal(ign_splats.centres, ign_cloud.xyz)
    assert np.array_equal(ign_splats.origin, ign_cloud.origin)


def test_splats_on_a_plane_and_a_line_are_proper_gaussians_with_the_lambda_floor(ign_cloud):
    flat = PointCloud(np.c_[ign_cloud.xyz[:, :2], np.zeros(len(ign_cloud))], ign_cloud.origin, attrs=ign_cloud.attrs)
    line = PointCloud(np.c_[ign_cloud.xyz[:, 0], np.zeros((len(ign_cloud), 2))], ign_cloud.origin, attrs=ign_cloud.attrs)
    for cloud, floors in ((flat, 1), (line, 2)):
        splats = splats_from_cloud(cloud)
        scales = np.sort(splats.scales(), axis=1)
        assert np.isfinite(splats.log_scales).all() and np.isfinite(splats.quaternions).all()
        assert np.allclose(scales[:, :floors], 0.01, rtol=1e-3)             # √λ = √1e-4
        assert np.allclose(np.linalg.det(quaternion_to_rotation(splats.quaternions.astype(float))), 1.0, atol=1e-5)


def test_opacity_is_density_over_its_95th_percentile_times_confidence(ign_cloud):
    from scipy.spatial import cKDTree

    confidence = np.linspace(0, 1, len(ign_cloud))
    cloud = PointCloud(ign_cloud.xyz, ign_cloud.origin, attrs={**ign_cloud.attrs, "confidence": confidence})
    splats = splats_from_cloud(cloud)
    distance, _ = cKDTree(cloud.xyz).query(cloud.xyz, k=20)
    density = 20 / (4 / 3 * np.pi * distance[:, -1] ** 3)
    expected = np.clip(np.clip(density / np.percentile(density, 95), 0, 1) * confidence, 1 / 255, 254 / 255)
    assert np.allclose(splats.opacities(), expected, atol=1e-5)


def test_cloud_smaller_than_k_is_refused_in_one_line(ign_cloud):
    small = PointCloud(ign_cloud.xyz[:10], ign_cloud.origin, attrs={k: v[:10] for k, v in ign_cloud.attrs.items()})
    with pytest.raises(InputError, match="fewer than k = 20"):
        splats_from_cloud(small)


def test_unknown_colour_is_magenta_and_flagged_never_black(ign_cloud):
    red = ign_cloud.attrs["red"].copy()
    red[:100] = np.nan
    cloud = PointCloud(ign_cloud.xyz, ign_cloud.origin, attrs={**ign_cloud.attrs, "red": red})
    splats = splats_from_cloud(cloud)
    assert np.allclose(splats.colours()[:100], UNKNOWN_COLOUR, atol=1e-6)
    assert splats.extras["colour_known"][:100].sum() == 0 and splats.extras["colour_known"][100:].all()


def test_thermal_colouring_keeps_celsius_and_cluster_colouring_keeps_labels(ign_cloud):
    from matplotlib import colormaps

    celsius = 10 + ign_cloud.xyz[:, 2] - ign_cloud.xyz[:, 2].min()       # a temperature field derived from height
    labels = (np.arange(len(ign_cloud)) % 7) - 1                          # −1 … 5
    cloud = PointCloud(ign_cloud.xyz, ign_cloud.origin, attrs={"temperature": celsius, "cluster": labels})
    thermal = splats_from_cloud(cloud, SplatParams(colour="thermal"))
    assert np.array_equal(thermal.extras["temperature"], celsius.astype(np.float32))
    low, high = np.percentile(celsius, [2, 98])
    hottest = np.argmax(celsius)
    assert np.allclose(thermal.colours()[hottest], colormaps["inferno"](1.0)[:3], atol=1e-5)
    assert np.allclose(thermal.colours()[np.argmin(np.abs(celsius - low))], colormaps["inferno"](0.0)[:3], atol=1e-2)
    clusters = splats_from_cloud(cloud, SplatParams(colour="cluster"))
    assert np.array_equal(clusters.extras["cluster"], labels)
    assert np.allclose(clusters.colours()[labels == -1], 0.5, atol=1e-6)
    assert np.allclose(clusters.colours()[labels == 3], colormaps["tab20"].colors[3], atol=1e-6)
    assert set(COLOURINGS) == {"rgb", "thermal", "cluster", "elevation"}
    assert "temperature" in splats_from_cloud(cloud).extras                 # auto: thermal here, °C kept


def test_rotation_quaternion_round_trip_on_real_principal_axes(ign_splats):
    rotations = quaternion_to_rotation(ign_splats.quaternions.astype(np.float64))
    again = quaternion_to_rotation(rotation_to_quaternion(rotations))
    assert np.allclose(again, rotations, atol=1e-6)


# --- files ---------------------------------------------------------------------------------------

def test_ply_we_write_reads_back_identically_with_plyfile_and_gsply(ign_splats, tmp_path):
    import gsply
    from plyfile import PlyData

    path = write_splats(ign_splats, tmp_path / "ign.ply")
    vertex = PlyData.read(str(path))["vertex"].data
    assert list(vertex.dtype.names[:17]) == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2",
                                            "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    assert np.array_equal(vertex["opacity"], ign_splats.opacity_logits)
    assert np.array_equal(vertex["rot_0"], ign_splats.quaternions[:, 0])
    peer = gsply.plyread(str(path))
    assert np.array_equal(peer.means, ign_splats.centres.astype(np.float32))
    assert np.array_equal(peer.scales, ign_splats.log_scales) and np.array_equal(peer.sh0, ign_splats.sh_dc)
    back = read_splats(path)
    assert np.allclose(back.centres, ign_splats.centres, atol=1e-4)      # float32 offsets from the origin
    assert np.array_equal(back.origin, ign_splats.origin) and back.crs == ign_splats.crs
    from dataclasses import replace

    accented = replace(ign_splats, crs=ign_splats.crs.replace("Lambert-93", "Lambert-93 « réseau géodésique »\n"))
    assert read_splats(write_splats(accented, tmp_path / "accented.ply")).crs == accented.crs
    assert np.array_equal(back.extras["colour_known"], ign_splats.extras["colour_known"])


def test_fourth_st_spz_reads_as_gsply_reads_it(fourth_st):
    import gsply

    peer = gsply.read_spz(str(FOURTH_ST))
    assert len(fourth_st) == 131_199 and fourth_st.sh_degree == 3 and fourth_st.antialiased
    assert np.array_equal(fourth_st.centres.astype(np.float32), peer.means)
    assert np.array_equal(fourth_st.log_scales, peer.scales)
    assert np.allclose(fourth_st.sh_dc, peer.sh0, atol=1e-6) and np.array_equal(fourth_st.sh_rest, peer.shN)
    peer_quaternions = peer.quats / np.linalg.norm(peer.quats, axis=1, keepdims=True)
    assert np.abs(np.abs((fourth_st.quaternions * peer_quaternions).sum(axis=1)) - 1).max() < 1e-5
    finite = np.abs(peer.opacities) < 6                                  # bytes 0 and 255: see the spz module
    assert np.allclose(fourth_st.opacity_logits[finite], peer.opacities[finite], atol=1e-5)


@pytest.mark.parametrize("version", [2, 3, 4])
def test_spz_round_trip_is_within_quantisation_and_gsply_reads_ours(fourth_st, tmp_path, version):
    import gsply

    path = write_splats_spz(fourth_st, tmp_path / "scene.spz", version=version)
    back = read_splats_spz(path)
    # fourth_st is already quantised: writing it again must give the same values
    assert np.array_equal(back.centres, fourth_st.centres) and np.array_equal(back.log_scales, fourth_st.log_scales)
    assert np.allclose(back.sh_dc, fourth_st.sh_dc, atol=1e-6) and np.array_equal(back.sh_rest, fourth_st.sh_rest)
    assert np.abs(np.abs((back.quaternions * fourth_st.quaternions).sum(axis=1)) - 1).max() < 1e-5
    peer = gsply.read_spz(str(path))
    assert np.array_equal(peer.means, back.centres.astype(np.float32))
    # a fresh (unquantised) set of splats comes back within one quantisation step
    rng = np.random.default_rng(1)
    n = 5000
    fresh = Splats(centres=rng.uniform(-50, 50, (n, 3)), log_scales=rng.uniform(-6, 1, (n, 3)),
                   quaternions=rng.normal(size=(n, 4)), opacity_logits=rng.uniform(-4, 4, n),
                   sh_dc=rng.uniform(-1.5, 1.5, (n, 3)), sh_rest=rng.uniform(-0.5, 0.5, (n, 3, 3)))
    again = read_splats_spz(write_splats_spz(fresh, tmp_path / "fresh.spz", version=version))
    assert np.abs(again.centres - fresh.centres).max() <= 0.5 / 4096 + 1e-12
    assert np.abs(again.log_scales - fresh.log_scales).max() <= 0.5 / 16 + 1e-6
    assert np.abs(again.sh_dc - fresh.sh_dc).max() <= 0.5 / (0.15 * 255) + 1e-6
    assert np.abs(again.sh_rest - fresh.sh_rest).max() <= 4.5 / 128 + 1e-6      # rounding, then buckets of 8 / 128
    assert np.abs(again.opacities() - fresh.opacities()).max() <= 0.5 / 255 + 1e-6
    angle = 2 * np.degrees(np.arccos(np.clip(np.abs((again.quaternions * fresh.quaternions).sum(axis=1)), 0, 1)))
    if version == 2:  # x, y, z bytes with w derived: imprecise where |w| is small (why version 3 exists);
        # |Δxyz| ≤ √3 · 0.5 / 127.5, |Δw| ≤ |Δxyz| / w, angle ≤ 2 |Δq| rad: 2.6° for w > 0.3
        assert angle[np.abs(fresh.quaternions[:, 0]) > 0.3].max() < 2.6
    else:
        assert angle.max() < 0.5


@pytest.mark.parametrize("damage", ["truncated", "magic", "version", "not gzip"])
def test_corrupt_spz_is_an_error_naming_the_file(tmp_path, damage):
    payload = gzip.decompress(FOURTH_ST.read_bytes())
    if damage == "truncated":
        data = gzip.compress(payload[:len(payload) // 2], compresslevel=1)
    elif damage == "magic":
        data = gzip.compress(b"XXXX" + payload[4:], compresslevel=1)
    elif damage == "version":
        data = gzip.compress(payload[:4] + struct.pack("<I", 9) + payload[8:], compresslevel=1)
    else:
        data = b"not a splat file at all"
    path = tmp_path / "bad.spz"
    path.write_bytes(data)
    with pytest.raises(InputError, match="bad.spz"):
        read_splats(path)


def test_corrupt_ply_is_an_error_naming_the_file(ign_splats, tmp_path):
    path = write_splats(ign_splats, tmp_path / "good.ply")
    bad = tmp_path / "bad.ply"
    bad.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    with pytest.raises(InputError, match="bad.ply"):
        read_splats(bad)
    (tmp_path / "cloud.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n")
    with pytest.raises(InputError, match="not a 3DGS splat PLY"):
        read_splats(tmp_path / "cloud.ply")


# --- projection ----------------------------------------------------------------------------------

def _cameras(splats: Splats) -> list[Camera]:
    return [oblique_views(splats.centres, width=320, height=240)[1], nadir_view(splats.centres, 256)]


def test_projection_agrees_with_gsplats_pure_torch_reference(ign_splats):
    from gsplat.cuda._torch_impl import _fully_fused_projection

    gaussians = gaussians_from_splats(ign_splats, dtype=torch.float64)
    sigma = covariance(gaussians.quaternions, torch.exp(gaussians.log_scales))
    for camera in _cameras(ign_splats):
        ours = project(gaussians, camera)
        radii, means2d, depths, conics, compensations = _fully_fused_projection(
            gaussians.means, sigma, torch.tensor(camera.world_to_camera)[None], torch.tensor(camera.intrinsics)[None],
            camera.width, camera.height, eps2d=0.3, calc_compensations=True,
            camera_model="pinhole" if camera.model == "pinhole" else "ortho")
        seen = radii[0, :, 0] > 0
        assert seen.sum() > 1000
        assert torch.allclose(ours.means2d[seen], means2d[0][seen], atol=1e-9)
        assert torch.allclose(ours.conics[seen], conics[0][seen], rtol=1e-9, atol=1e-12)
        assert torch.allclose(ours.depths[seen], depths[0][seen], atol=1e-9)
        assert torch.allclose(ours.compensations[seen], compensations[0][seen], rtol=1e-9)


def test_spherical_harmonics_agree_with_gsplats_reference(fourth_st):
    from gsplat.cuda._torch_impl import _spherical_harmonics

    coefficients = torch.as_tensor(np.concatenate([fourth_st.sh_dc[:, None], fourth_st.sh_rest], axis=1)[:5000],
                                   dtype=torch.float64)
    directions = torch.as_tensor(np.random.default_rng(2).normal(size=(5000, 3)))
    for degree in range(4):
        count = (degree + 1) ** 2
        ours = spherical_harmonics(coefficients[:, :count], directions)
        theirs = _spherical_harmonics(degree, directions, coefficients[:, :count])
        assert torch.allclose(ours, theirs, atol=1e-12)


# --- compositing ---------------------------------------------------------------------------------

def _per_pixel_reference(gaussians: Gaussians, camera: Camera, mode: str) -> np.ndarray:
    """The compositing written out: for each pixel, every splat whose 3σ ellipse holds it, nearest
    first, accumulated one by one."""
    projected = project(gaussians, camera, 0.3 if mode == "alpha" else 1.8 ** 2)
    means2d, conics, depths = (t.detach().numpy() for t in (projected.means2d, projected.conics, projected.depths))
    visible = projected.radii[:, 0].numpy() > 0
    opacity = torch.sigmoid(gaussians.opacity_logits).detach().numpy()
    colours = gaussians.colours.detach().numpy()
    order = [i for i in np.argsort(depths, kind="stable") if visible[i]]
    image = np.zeros((camera.height, camera.width, colours.shape[1]))
    for row in range(camera.height):
        for column in range(camera.width):
            transmittance, total, summed, used = 1.0, 0.0, np.zeros(colours.shape[1]), 0
            for i in order:
                dx, dy = column + 0.5 - means2d[i, 0], row + 0.5 - means2d[i, 1]
                power = 0.5 * (conics[i, 0] * dx * dx + conics[i, 2] * dy * dy) + conics[i, 1] * dx * dy
                if power > 4.5:
                    continue
                if mode == "alpha":
                    alpha = min(MAX_ALPHA, opacity[i] * np.exp(-power))
                    if alpha < MIN_ALPHA:
                        continue
                    if transmittance * (1 - alpha) < MIN_TRANSMITTANCE:
                        break
                    summed += colours[i] * alpha * transmittance
                    transmittance *= 1 - alpha
                elif used < 12:
                    weight = opacity[i] * np.exp(-power)
                    summed, total, used = summed + weight * colours[i], total + weight, used + 1
            image[row, column] = summed if mode == "alpha" else (summed / total if total > 0 else np.nan)
    return image


@pytest.mark.parametrize("mode", ["alpha", "normalised"])
def test_compositing_agrees_with_a_per_pixel_reference_on_a_real_scene(ign_cloud, mode):
    splats = splats_from_cloud(_crop(ign_cloud, 6.0))
    gaussians = gaussians_from_splats(splats, splats.colours(), dtype=torch.float64)
    camera = oblique_views(splats.centres, width=40, height=30)[2]
    ours = render(gaussians, camera, mode).image.numpy()
    expected = _per_pixel_reference(gaussians, camera, mode)
    assert np.isfinite(expected).any(axis=2).mean() > 0.3
    assert np.array_equal(np.isnan(ours), np.isnan(expected))
    assert np.allclose(np.nan_to_num(ours), np.nan_to_num(expected), atol=1e-9)


@pytest.mark.parametrize("mode", ["alpha", "normalised"])
def test_gradients_of_image_and_coverage_agree_with_finite_differences(ign_cloud, mode):
    splats = splats_from_cloud(_crop(ign_cloud, 3.0))
    base = gaussians_from_splats(splats, splats.colours(), dtype=torch.float64)
    camera = oblique_views(splats.centres, width=24, height=18)[0]
    rng = np.random.default_rng(3)
    weights, coverage_weights = torch.as_tensor(rng.normal(size=(18, 24, 3))), torch.as_tensor(rng.normal(size=(18, 24)))
    background = torch.tensor([0.2, 0.5, 0.7], dtype=torch.float64)

    def loss(fields: dict) -> torch.Tensor:
        out = render(base._replace(**{name: value for name, value in fields.items() if name != "background"}),
                     camera, mode, background=fields.get("background", background))
        return (out.image * weights).sum() + (out.coverage * coverage_weights).sum()

    def numeric(name: str, value: torch.Tensor, flat: int, step: float) -> float:
        plus, minus = value.detach().clone().reshape(-1), value.detach().clone().reshape(-1)
        plus[flat] += step
        minus[flat] -= step
        return float(loss({name: plus.reshape(value.shape)}) - loss({name: minus.reshape(value.shape)})) / (2 * step)

    for name in ("means", "log_scales", "quaternions", "opacity_logits", "colours", "background"):
        value = (background if name == "background" else getattr(base, name)).clone().requires_grad_(True)
        loss({name: value}).backward()
        analytic = value.grad.reshape(-1).numpy()
        checked, wanted = 0, min(6, analytic.size)
        for flat in rng.permutation(analytic.size)[:40]:
            coarse, fine = numeric(name, value, flat, 1e-6), numeric(name, value, flat, 5e-7)
            # a pair crossing the 3σ edge, the α floor or the termination between the two steps is a
            # jump, not a slope: such a coordinate says nothing about the gradient
            if abs(coarse - fine) > 1e-3 * max(1.0, abs(fine)):
                continue
            assert abs(fine - analytic[flat]) <= 1e-5 + 1e-4 * abs(fine), (name, flat, fine, analytic[flat])
            checked += 1
            if checked == wanted:
                break
        assert checked == wanted, name


def test_fourth_st_renders_an_image_whose_colours_come_from_its_splats(fourth_st):
    camera = oblique_views(fourth_st.centres, width=160, height=120)[0]
    out = render(gaussians_from_splats(fourth_st), camera)
    covered = out.coverage.numpy() > 0.5
    assert covered.mean() > 0.05 and np.isfinite(out.image.numpy()).all()
    red = fourth_st.with_colours(np.tile([[1.0, 0.0, 0.0]], (len(fourth_st), 1)))
    recoloured = render(gaussians_from_splats(red), camera).image.numpy()
    assert np.allclose(recoloured[..., 1:], 0, atol=1e-6) and recoloured[covered, 0].min() > 0.45
    assert np.allclose(out.coverage.numpy(), render(gaussians_from_splats(red), camera).coverage.numpy(), atol=1e-6)


def test_nadir_render_of_the_ign_flight_resembles_its_orthophoto_better_than_a_flat_colour(ign_splats, ign_cloud):
    raster = read_raster(IGN_RGB)
    photo = np.moveaxis(raster.data[:3], 0, 2) / 255.0
    camera = grid_view(raster.transform, photo.shape[1], photo.shape[0], ign_splats.origin,
                       float(ign_splats.origin[2] + ign_splats.centres[:, 2].max()))
    out = render(gaussians_from_splats(ign_splats), camera)
    rendered = np.clip(out.image.numpy() / np.clip(out.coverage.numpy(), 1e-6, None)[..., None], 0, 1)

    def psnr(image):
        return 10 * np.log10(1 / np.mean((image - photo) ** 2))

    assert psnr(rendered) > psnr(np.broadcast_to(photo.mean(axis=(0, 1)), photo.shape)) + 5


def _image_and_gradient(splats: Splats, camera: Camera) -> tuple[bytes, bytes]:
    gaussians = gaussians_from_splats(splats)
    means = gaussians.means.clone().requires_grad_(True)
    image = render(gaussians._replace(means=means), camera).image
    (image * torch.linspace(-1, 1, image.numel()).reshape(image.shape)).sum().backward()
    return image.detach().numpy().tobytes(), means.grad.numpy().tobytes()


def test_same_inputs_render_identical_bytes_and_gradients_and_a_camera_seeing_nothing_gives_no_nan(ign_splats):
    camera = _cameras(ign_splats)[0]
    assert _image_and_gradient(ign_splats, camera) == _image_and_gradient(ign_splats, camera)
    away = Camera(64, 48, np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]),
                  look_at(ign_splats.centres.mean(axis=0) + [0, 0, 500], ign_splats.centres.mean(axis=0) + [0, 0, 1000]))
    for mode in ("alpha", "normalised"):
        nothing = render(gaussians_from_splats(ign_splats), away, mode)
        assert nothing.pairs == 0 and nothing.coverage.sum() == 0
        assert np.all(render_rgba(nothing.image.numpy(), nothing.coverage.numpy(), mode)[..., 3] == 0)
    assert np.isfinite(render(gaussians_from_splats(ign_splats), away).image.numpy()).all()


def test_a_worker_beside_others_renders_the_same_bytes_on_its_share_of_the_cores(ign_splats):
    """``share_cores`` (a ``materialize --jobs`` worker's numba threads): cores // workers threads,
    and the render and its gradient are the same bytes on one numba thread as on every core."""
    import os

    import numba

    from gaussianfusion_core.threads import share_cores

    camera = _cameras(ign_splats)[0]
    before = numba.get_num_threads()
    try:
        every_core = _image_and_gradient(ign_splats, camera)
        assert share_cores(len(os.sched_getaffinity(0))) == numba.get_num_threads() == 1
        assert _image_and_gradient(ign_splats, camera) == every_core
        assert share_cores(1) == min(len(os.sched_getaffinity(0)), numba.config.NUMBA_NUM_THREADS)
    finally:
        numba.set_num_threads(before)


def test_cli_splats_and_render_write_files_and_refuse_bad_input(ign_cloud, tmp_path, capsys):
    from gaussianfusion_assets.cli import main
    from gaussianfusion_core.io import write_cloud

    cloud_path = write_cloud(_crop(ign_cloud, 20.0), tmp_path / "tile.laz")
    assert main(["splats", str(cloud_path), "-o", str(tmp_path / "s.spz"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["splats"] == len(read_splats(tmp_path / "s.spz")) and summary["sh_degree"] == 0
    assert main(["render", str(tmp_path / "s.spz"), "--view", "oblique_090", "-o", str(tmp_path / "r.png"),
                 "--width", "64", "--json"]) == 0
    from matplotlib import image as mpimg

    png = mpimg.imread(tmp_path / "r.png")
    assert png.shape == (48, 64, 4) and png[..., 3].max() > 0 and png[..., 3].min() == 0
    capsys.readouterr()
    assert main(["splats", str(cloud_path), "-o", str(tmp_path / "t.ply"), "--colour", "thermal"]) == 2
    assert "no temperature or tau" in capsys.readouterr().err
    assert main(["render", str(tmp_path / "s.spz"), "--view", "sideways", "-o", str(tmp_path / "x.png")]) == 2
    assert not (tmp_path / "t.ply").exists() and not (tmp_path / "x.png").exists()
