"""Cameras that splats are rendered into: pinhole and orthographic, and the views made for a scene.

A camera maps the splats' frame (CRS axes, relative to the splats' origin) to the camera frame
(x right, y down, z forward, as OpenCV and COLMAP have it) by ``world_to_camera`` (4, 4), then
to pixels by ``intrinsics`` (3, 3): pinhole u = fx x / z + cx, orthographic u = fx x + cx (fx in
pixels per CRS unit); the centre of the top-left pixel is (0.5, 0.5), as in COLMAP.

Views for flights without photos: ``nadir_view`` (orthographic, looking straight down, north up,
square pixels, the scene's xy extent filling the image) and ``oblique_views`` (pinhole cameras
on a circle around the scene, looking at its centre from ``elevation`` degrees above the horizon).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gaussianfusion_core.errors import InputError

MODELS = ("pinhole", "orthographic")


@dataclass(frozen=True, eq=False)
class Camera:
    """``width`` × ``height`` pixels; ``intrinsics`` (3, 3) [[fx, 0, cx], [0, fy, cy], [0, 0, 1]];
    ``world_to_camera`` (4, 4) rigid; ``model`` pinhole or orthographic; ``name`` (a frame's file
    name, or the view's)."""

    width: int
    height: int
    intrinsics: np.ndarray
    world_to_camera: np.ndarray
    model: str = "pinhole"
    name: str = ""
    near: float = field(default=0.01)

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise InputError(None, f"camera model {self.model!r} is not one of {', '.join(MODELS)}")
        if self.width < 1 or self.height < 1:
            raise InputError(None, f"a camera of {self.width} × {self.height} pixels has no image")
        for name, shape in (("intrinsics", (3, 3)), ("world_to_camera", (4, 4))):
            values = np.asarray(getattr(self, name), dtype=np.float64)
            if values.shape != shape or not np.isfinite(values).all():
                raise InputError(None, f"camera {name} must be a finite {shape} matrix")
            object.__setattr__(self, name, values)

    @property
    def centre(self) -> np.ndarray:
        """(3,) the camera's position in the splats' frame (for an orthographic camera, a point on
        its image plane's axis)."""
        rotation, translation = self.world_to_camera[:3, :3], self.world_to_camera[:3, 3]
        return -rotation.T @ translation

    def resized(self, width: int) -> "Camera":
        """The same view ``width`` px wide (the height and intrinsics scaled to match)."""
        factor = width / self.width
        intrinsics = self.intrinsics.copy()
        intrinsics[:2] *= factor
        return Camera(width, max(1, int(round(self.height * factor))), intrinsics, self.world_to_camera,
                      self.model, self.name, self.near)

    def cropped(self, left: int, top: int, width: int, height: int) -> "Camera":
        """The window of ``width`` × ``height`` px whose top-left pixel is (``left``, ``top``) of
        this image, as a camera of its own (the principal point moved; pose and focal lengths kept)."""
        if left < 0 or top < 0 or left + width > self.width or top + height > self.height:
            raise InputError(None, f"a window of {width} × {height} px at ({left}, {top}) leaves the "
                                   f"{self.width} × {self.height} px image")
        intrinsics = self.intrinsics.copy()
        intrinsics[0, 2] -= left
        intrinsics[1, 2] -= top
        return Camera(width, height, intrinsics, self.world_to_camera, self.model, self.name, self.near)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """(4, 4) world → camera for a camera at ``eye`` looking at ``target``, ``up`` up in the image."""
    forward = np.asarray(target, float) - np.asarray(eye, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        right = np.cross(forward, np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = rotation, -rotation @ np.asarray(eye, float)
    return matrix


def nadir_view(centres: np.ndarray, width: int = 1024, height: int | None = None, margin: float = 0.02) -> Camera:
    """An orthographic camera looking straight down on ``centres`` (N, 3): east right, north up,
    square pixels; ``height`` defaults to the extent's aspect."""
    low, high = centres.min(axis=0), centres.max(axis=0)
    extent = np.maximum(high - low, 1e-6) * (1 + 2 * margin)
    height = height or max(1, int(round(width * extent[1] / extent[0])))
    scale = min(width / extent[0], height / extent[1])                    # pixels per CRS unit
    middle = (low + high) / 2
    rotation = np.diag([1.0, -1.0, -1.0])                                 # x east, y south, z down
    matrix = np.eye(4)
    matrix[:3, :3] = rotation
    matrix[:3, 3] = -rotation @ np.array([middle[0], middle[1], high[2] + 1.0])
    intrinsics = np.array([[scale, 0, width / 2], [0, scale, height / 2], [0, 0, 1]])
    return Camera(width, height, intrinsics, matrix, "orthographic", "nadir")


def grid_view(transform, width: int, height: int, origin: np.ndarray, top: float) -> Camera:
    """An orthographic nadir camera on a raster's pixel grid (an affine ``transform`` from pixel
    to CRS, north up, as rasterio gives it), for splats relative to ``origin`` (3,) whose highest
    point is below ``top`` (CRS units): a render that lies on the raster pixel for pixel."""
    a, b, c, d, e, f = (float(v) for v in tuple(transform)[:6])
    if b != 0 or d != 0 or a <= 0 or e >= 0:
        raise InputError(None, "the raster is not north-up with square pixels: no nadir grid view of it")
    rotation = np.diag([1.0, -1.0, -1.0])
    matrix = np.eye(4)
    matrix[:3, :3] = rotation
    matrix[:3, 3] = -rotation @ np.array([c - origin[0], f - origin[1], top - origin[2] + 1.0])
    intrinsics = np.array([[1 / a, 0, 0], [0, -1 / e, 0], [0, 0, 1]])
    return Camera(width, height, intrinsics, matrix, "orthographic", "grid")


def oblique_views(centres: np.ndarray, count: int = 4, elevation: float = 45.0, width: int = 1024,
                  height: int = 768, field_of_view: float = 60.0) -> list[Camera]:
    """``count`` pinhole cameras evenly around ``centres`` (N, 3), ``elevation`` degrees above the
    horizon, far enough that the bounding sphere fills ``field_of_view`` degrees (horizontal)."""
    low, high = centres.min(axis=0), centres.max(axis=0)
    middle, radius = (low + high) / 2, max(float(np.linalg.norm(high - low)) / 2, 1e-6)
    focal = width / 2 / np.tan(np.radians(field_of_view) / 2)
    distance = radius / np.sin(np.radians(field_of_view) / 2)
    intrinsics = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
    cameras = []
    for index in range(count):
        azimuth = 2 * np.pi * index / count
        direction = np.array([np.cos(azimuth) * np.cos(np.radians(elevation)),
                              np.sin(azimuth) * np.cos(np.radians(elevation)), np.sin(np.radians(elevation))])
        cameras.append(Camera(width, height, intrinsics, look_at(middle + distance * direction, middle),
                              "pinhole", f"oblique_{int(round(np.degrees(azimuth))):03d}"))
    return cameras
