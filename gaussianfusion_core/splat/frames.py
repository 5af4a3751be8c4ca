"""Posed frames: the real cameras of a flight's structure from motion, and the images they took.

A COLMAP model (``cameras``, ``images``, ``points3D``, read by pycolmap) gives each registered
image a camera model (pinhole, radial, OpenCV, fisheye …) and a pose. GaussianFusion's SfM writes
its models georeferenced: coordinates relative to an origin in a CRS, told by the model folder's
``georeference.json`` (``origin`` (3,), ``crs`` WKT or null); a model without it is in its own
frame (origin 0, no CRS), so only splats in that same frame fit it.

The rasteriser renders pinhole cameras, so every frame is **undistorted** onto the pinhole camera
with the model's focal lengths and principal point: each pinhole pixel centre's ray is mapped
through the model's own camera (pycolmap ``img_from_cam``, every COLMAP model) into the photo and
sampled bilinearly, any number of channels (RGB 0–1 or °C); pixels whose ray leaves the photo are
NaN (unknown, never scored). Frames can be read at a bounded width (an integer factor down, block
means, the camera rescaled) for optimisation on the CPU.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numba
import numpy as np

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.splat.camera import Camera

GEOREFERENCE_FILE = "georeference.json"
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")


@dataclass(frozen=True)
class WholeFrame:
    """For a window cut from a frame: the whole frame's ``width`` × ``height`` (px) and the
    window's share of the frame's known values (``value_share``) and of its SSIM windows
    (``ssim_share``); the optimisation counts the window's loss as that part of the frame's."""

    width: int
    height: int
    value_share: float
    ssim_share: float


@dataclass(frozen=True, eq=False)
class PosedFrame:
    """A frame to render into and score against: ``camera`` (pinhole, in the splats' frame),
    ``image`` (H, W, C) float32 — RGB 0–1 or °C, NaN where unknown — and the image's ``name``;
    ``whole``: for a window of a frame, the frame it was cut from (None: the frame itself)."""

    camera: Camera
    image: np.ndarray
    name: str
    whole: WholeFrame | None = None


@dataclass(frozen=True, eq=False)
class ColmapModel:
    """A pycolmap ``reconstruction`` and where it lies: ``origin`` (3,) float64 and ``crs``."""

    reconstruction: object
    origin: np.ndarray
    crs: str | None
    folder: Path

    def image_names(self) -> list[str]:
        """Names of the registered images, sorted (the order frames are held out in)."""
        return sorted(image.name for image in self.reconstruction.images.values() if image.has_pose)


def read_colmap_model(folder: str | Path) -> ColmapModel:
    """The COLMAP model in ``folder`` (binary or text), with its georeference when it has one."""
    import pycolmap

    folder = Path(folder)
    if not folder.is_dir() or not any((folder / f"cameras.{kind}").is_file() for kind in ("bin", "txt")):
        raise InputError(folder, "not a COLMAP model folder (no cameras.bin or cameras.txt)")
    _check_binary_counts(folder)
    try:
        reconstruction = pycolmap.Reconstruction(str(folder))
    except Exception as error:  # pycolmap raises its own types for unreadable models
        raise InputError(folder, f"COLMAP model does not read (a truncated or corrupt file?): {error}") from None
    georeference = folder / GEOREFERENCE_FILE
    origin, crs = np.zeros(3), None
    if georeference.is_file():
        try:
            told = json.loads(georeference.read_text())
            origin, crs = np.asarray(told["origin"], dtype=np.float64).reshape(3), told.get("crs")
        except (ValueError, KeyError) as error:
            raise InputError(georeference, f"georeference is not origin + crs JSON: {error}") from None
    if not reconstruction.num_reg_images():
        raise InputError(folder, "the COLMAP model has no registered image")
    return ColmapModel(reconstruction, origin, crs, folder)


#: Fewest bytes one record of a COLMAP binary file takes (cameras: ids, model, size, ≥ 1
#: parameter; points3D: id, xyz, colour, error, track length).
MIN_RECORD_BYTES = {"cameras.bin": 32, "points3D.bin": 51}


def _check_binary_counts(folder: Path) -> None:
    """Refuse counts in a binary model's headers that its file sizes cannot hold, before
    pycolmap reads them (it would allocate what they say): a file without its 8-byte count, the
    cameras, the 3D points and each one's track, the images and each image's 2D points (24 bytes each)."""
    for name in (*MIN_RECORD_BYTES, "images.bin", "rigs.bin", "frames.bin"):
        path = folder / name
        if path.is_file() and path.stat().st_size < 8:
            raise InputError(path, "truncated: no record count")
    for name, least in MIN_RECORD_BYTES.items():
        path = folder / name
        if path.is_file():
            with path.open("rb") as handle:
                (count,) = struct.unpack("<Q", handle.read(8))
            if count * least > path.stat().st_size:
                raise InputError(path, f"declares {count} records, more than its {path.stat().st_size} bytes hold "
                                       "(a corrupt file)")
    points = folder / "points3D.bin"
    if points.is_file():
        data = np.fromfile(points, dtype=np.uint8)
        end = _points3d_end(data)
        if end != len(data):
            raise InputError(points, "a 3D point's track runs past the end of the file (a corrupt file)" if end < 0
                             else f"its records end at byte {end} of {len(data)} (a corrupt file)")
    path = folder / "images.bin"
    if not path.is_file():
        return
    data = path.read_bytes()
    (images,), offset = struct.unpack_from("<Q", data), 8
    if images * 73 > len(data):                              # id, pose, camera, empty name, point count
        raise InputError(path, f"declares {images} images, more than its {len(data)} bytes hold (a corrupt file)")
    for _ in range(images):                                 # a loop over images, each skipped by its counts
        end = data.find(b"\0", offset + 64)
        if end < 0 or end + 9 > len(data):
            raise InputError(path, "truncated: an image record runs past the end of the file")
        (points,) = struct.unpack_from("<Q", data, end + 1)
        offset = end + 9 + 24 * points
        if offset > len(data):
            raise InputError(path, f"an image declares {points} 2D points, more than the file holds (a corrupt file)")


@numba.njit(cache=True)
def _points3d_end(data: np.ndarray) -> int:
    """Where the records of a points3D.bin (bytes (N,) uint8) end, walking each record by its
    track length (51 bytes + 8 per track element); −1 when a record runs past the end. Compiled:
    records have variable length, so the walk is sequential."""
    count = 0
    for shift in range(8):
        count |= np.int64(data[shift]) << (8 * shift)
    offset = 8
    for _ in range(count):
        if offset + 51 > len(data):
            return -1
        track = 0
        for shift in range(8):
            track |= np.int64(data[offset + 43 + shift]) << (8 * shift)
        if track < 0 or track > (len(data) - offset - 51) // 8:
            return -1
        offset += 51 + 8 * track
    return offset


def colmap_model_from_files(files: dict[str, bytes], source: str | Path = "COLMAP model") -> ColmapModel:
    """A model kept as a product's files (name → bytes, as ``sensor_clouds`` keeps it); errors
    name ``source`` (where the files are kept), not the temporary folder they are read from."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="gaussianfusion-colmap-") as folder:
        for name, data in files.items():
            (Path(folder) / Path(name).name).write_bytes(data)
        try:
            model = read_colmap_model(folder)
        except InputError as error:
            raise InputError(source, error.problem) from None
    return ColmapModel(model.reconstruction, model.origin, model.crs, Path(source))


def write_georeference(folder: str | Path, origin: np.ndarray, crs: str | None, **told) -> None:
    """Say in a model ``folder`` where its coordinates lie (and anything ``told`` beside)."""
    (Path(folder) / GEOREFERENCE_FILE).write_text(json.dumps(
        {"origin": [float(v) for v in np.asarray(origin).reshape(3)], "crs": crs, **told}, indent=2, default=str))


def registered(model: ColmapModel, transform: np.ndarray, crs: str | None) -> ColmapModel:
    """The model moved by ``transform`` (4 × 4, absolute coordinates of ``crs``: a registration
    onto another modality, as ``aligned_clouds`` reports it), its cameras and points alike, still
    relative to its own origin; a model in another CRS than ``crs``, or a transform that is not a
    similarity, is refused."""
    import pycolmap

    _check_same_frame(model, crs)
    matrix = np.asarray(transform, dtype=np.float64)
    if matrix.shape != (4, 4) or not np.isfinite(matrix).all() or not np.allclose(matrix[3], [0, 0, 0, 1]):
        raise InputError(model.folder, "a registration must be a finite 4 × 4 transform")
    linear, translation = matrix[:3, :3], matrix[:3, 3]
    scale = float(np.cbrt(np.linalg.det(linear)))
    if not scale > 0 or not np.allclose(linear.T @ linear, scale ** 2 * np.eye(3), atol=1e-9 * max(1.0, scale ** 2)):
        raise InputError(model.folder, "the registration is not a similarity (rotation, translation, scale): "
                                       "cameras cannot follow it")
    relative = linear @ model.origin + translation - model.origin      # as PointCloud.transform
    moved = pycolmap.Reconstruction(model.reconstruction)
    moved.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(linear / scale), relative))
    return ColmapModel(moved, model.origin, model.crs, model.folder)


def model_cameras(model: ColmapModel, splats_origin: np.ndarray, splats_crs: str | None = None,
                  names: list[str] | None = None) -> list[Camera]:
    """The pinhole cameras of the model's registered images (``names``, default all, sorted), in
    the frame of splats relative to ``splats_origin``; splats in another CRS than the model's
    are refused."""
    _check_same_frame(model, splats_crs)
    by_name = {image.name: image for image in model.reconstruction.images.values() if image.has_pose}
    shift = np.asarray(splats_origin, dtype=np.float64) - model.origin  # splat frame → model frame
    cameras = []
    for name in names if names is not None else sorted(by_name):
        if name not in by_name:
            raise InputError(model.folder, f"image {name!r} is not registered in the model "
                                           f"(registered: {', '.join(sorted(by_name)[:5])}…)")
        image = by_name[name]
        cameras.append(_pinhole(model.reconstruction.cameras[image.camera_id], image.cam_from_world().matrix(),
                                shift, name))
    return cameras


def _pinhole(colmap_camera, pose: np.ndarray, shift: np.ndarray, name: str) -> Camera:
    """Our pinhole camera of a pycolmap camera's size, focal lengths and principal point, posed by
    ``pose`` (3, 4) cam_from_world, for splats whose frame is the model's moved by ``shift`` (3,)."""
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = pose[:, :3], pose[:, 3] + pose[:, :3] @ shift
    intrinsics = np.array([[colmap_camera.focal_length_x, 0, colmap_camera.principal_point_x],
                           [0, colmap_camera.focal_length_y, colmap_camera.principal_point_y], [0, 0, 1]])
    return Camera(int(colmap_camera.width), int(colmap_camera.height), intrinsics, matrix, "pinhole", name)


def _check_same_frame(model: ColmapModel, splats_crs: str | None) -> None:
    """Refuse splats whose CRS is not the model's (or that are georeferenced when it is not)."""
    if splats_crs and model.crs and _crs_differs(splats_crs, model.crs):
        raise InputError(model.folder, "the splats and the COLMAP model are in different CRSs")
    if bool(splats_crs) != bool(model.crs):
        where = "georeferenced" if model.crs else "in its own SfM frame"
        raise InputError(model.folder, f"the COLMAP model is {where} but the splats are "
                                       f"{'not' if model.crs else 'georeferenced'}: they do not share a frame")


def _crs_differs(first: str, second: str) -> bool:
    from pyproj import CRS

    return not CRS.from_user_input(first).equals(CRS.from_user_input(second))


def undistorted(values: np.ndarray, colmap_camera) -> np.ndarray:
    """``values`` (H, W) or (H, W, C) taken by ``colmap_camera`` → (H, W, C) float32 on the pinhole
    camera of the same focal lengths and principal point (NaN where the ray leaves the photo)."""
    from gaussianfusion_core.transfer import bilinear_pixels

    values = np.asarray(values, dtype=np.float32)
    values = values[..., None] if values.ndim == 2 else values
    height, width = values.shape[:2]
    if colmap_camera.model.name in PINHOLE_MODELS:
        return values
    v, u = np.mgrid[0:height, 0:width].astype(np.float64) + 0.5
    rays = np.stack([(u.ravel() - colmap_camera.principal_point_x) / colmap_camera.focal_length_x,
                     (v.ravel() - colmap_camera.principal_point_y) / colmap_camera.focal_length_y,
                     np.ones(u.size)], axis=1)
    source = colmap_camera.img_from_cam(rays)
    inside = np.isfinite(source).all(1) & (source[:, 0] >= 0) & (source[:, 0] <= width) \
        & (source[:, 1] >= 0) & (source[:, 1] <= height)
    result = np.full((u.size, values.shape[2]), np.nan, dtype=np.float32)
    for channel in range(values.shape[2]):  # a loop over channels, vectorised over pixels
        result[inside, channel] = bilinear_pixels(values[..., channel], source[inside, 0] - 0.5, source[inside, 1] - 0.5)
    return result.reshape(height, width, values.shape[2])


def posed_frames(model: ColmapModel, images: Callable[[str], np.ndarray], splats_origin: np.ndarray,
                 splats_crs: str | None = None, max_width: int | None = None,
                 names: Sequence[str] | None = None) -> list[PosedFrame]:
    """Every registered image of ``model`` (or those of ``names``) as a posed, undistorted frame,
    in name order (``each_posed_frame``, in a list)."""
    return list(each_posed_frame(model, images, splats_origin, splats_crs, max_width, names))


def each_posed_frame(model: ColmapModel, images: Callable[[str], np.ndarray], splats_origin: np.ndarray,
                     splats_crs: str | None = None, max_width: int | None = None,
                     names: Sequence[str] | None = None) -> Iterator[PosedFrame]:
    """Every registered image of ``model`` (or those of ``names``) as a posed, undistorted frame,
    in name order, one at a time; ``images(name)`` gives
    the (H, W[, C]) values of the image the model calls ``name`` (RGB 0–1 or °C). ``max_width``:
    each image first scaled down by the smallest integer factor that brings it to at most that
    many pixels wide (block means, NaN-aware), its camera rescaled to match (pycolmap), then
    undistorted."""
    import copy

    _check_same_frame(model, splats_crs)
    shift = np.asarray(splats_origin, dtype=np.float64) - model.origin
    wanted = None if names is None else set(names)
    for image in sorted((image for image in model.reconstruction.images.values()
                         if image.has_pose and (wanted is None or image.name in wanted)), key=lambda image: image.name):
        colmap_camera = copy.copy(model.reconstruction.cameras[image.camera_id])
        values = np.asarray(images(image.name), dtype=np.float32)
        values = values[..., None] if values.ndim == 2 else values
        if values.shape[:2] != (colmap_camera.height, colmap_camera.width):
            raise InputError(model.folder, f"image {image.name!r} is {values.shape[1]} × {values.shape[0]} px, "
                                           f"its camera {colmap_camera.width} × {colmap_camera.height}")
        factor = 1 if max_width is None else max(1, -(-colmap_camera.width // max_width))
        if factor > 1:
            values = block_means(values, factor)
            colmap_camera.rescale(values.shape[1], values.shape[0])
        camera = _pinhole(colmap_camera, image.cam_from_world().matrix(), shift, image.name)
        yield PosedFrame(camera, undistorted(values, colmap_camera), image.name)


def image_reader(folder: str | Path, thermal=None, tiff_scale: float | None = None,
                 tiff_offset: float = 0.0) -> tuple[str, Callable[[str], np.ndarray]]:
    """(``rgb`` | ``thermal``, ``images(name)``) for a folder of photos (RGB 0–1, (H, W, 3)) or of
    radiometric frames (°C, (H, W), decoded with ``thermal`` ``ThermalParams``), each read when
    asked for (frames of a second thermal camera refused then); a model's image name is matched
    to a file by name, else by stem (SfM names thermal frames ``<stem>.png``)."""
    from gaussianfusion_core.sfm import IMAGE_SUFFIXES
    from gaussianfusion_core.thermal import ThermalParams, check_one_camera, is_radiometric, read_thermal

    folder = Path(folder)
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES) if folder.is_dir() else []
    if not paths:
        raise InputError(folder, "no images in the folder")
    by_name = {**{path.stem: path for path in paths}, **{path.name: path for path in paths}}

    def path_of(name: str) -> Path:
        path = by_name.get(name) or by_name.get(Path(name).stem)
        if path is None:
            raise InputError(folder / name, "the model's image is not in the images folder")
        return path

    if is_radiometric(paths[0]):
        cameras: set[str] = set()

        def celsius(name: str) -> np.ndarray:
            frame = read_thermal(path_of(name), tiff_scale, tiff_offset, thermal or ThermalParams())
            cameras.add(frame.camera)
            check_one_camera(cameras, folder)
            return frame.celsius
        return "thermal", celsius

    def photo(name: str) -> np.ndarray:
        from PIL import Image

        path = path_of(name)
        try:
            with Image.open(path) as image:
                return np.asarray(image.convert("RGB"), dtype=np.float32) / 255
        except OSError as error:
            raise InputError(path, f"image does not read: {error}") from None
    return "rgb", photo


def block_means(values: np.ndarray, factor: int) -> np.ndarray:
    """(H, W, C) → (H // factor, W // factor, C): the mean of each factor × factor block, NaN-aware
    (NaN where a whole block is unknown)."""
    height, width = values.shape[0] // factor, values.shape[1] // factor
    blocks = values[:height * factor, :width * factor].reshape(height, factor, width, factor, -1)
    known = np.isfinite(blocks)
    count = known.sum(axis=(1, 3))
    total = np.where(known, blocks, 0).sum(axis=(1, 3))
    return np.where(count > 0, total / np.maximum(count, 1), np.nan).astype(np.float32)
