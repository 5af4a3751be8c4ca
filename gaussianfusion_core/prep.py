"""Preparing clouds: crop, voxel downsampling, statistical outlier removal, PCA normals and the
LiDAR spherical → Cartesian conversion. Everything is vectorised; neighbourhoods come from
multi-threaded KD-tree queries processed in blocks so memory stays linear in the cloud.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from scipy.spatial import cKDTree

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.constraints import Between, Constrained
from gaussianfusion_core.errors import InputError

NEIGHBOUR_BLOCK = 200_000


@dataclass(frozen=True)
class PreparationParams(Constrained):
    """Outliers and normals: ``outlier_k`` neighbours of the outlier distance and its
    ``multiplier`` (``statistical_outliers``), ``normals_k`` neighbours of a normal (``local_shape``)."""

    normals_k: int = 20
    outlier_k: int = 8
    multiplier: float = 3.0

    constraints: ClassVar[dict] = {"normals_k": Between(int, 3), "outlier_k": Between(int, 1),
                                   "multiplier": Between(float, 0.01)}


def check_cloud(cloud: PointCloud, minimum_points: int = 1, what: str = "cloud", path=None) -> None:
    """Raise a clear ``InputError`` for an empty cloud, NaN/inf coordinates or too few points."""
    if not len(cloud):
        raise InputError(path, f"the {what} is empty")
    if not np.isfinite(cloud.xyz).all() or not np.isfinite(cloud.origin).all():
        raise InputError(path, f"the {what} has NaN or infinite coordinates")
    if len(cloud) < minimum_points:
        raise InputError(path, f"the {what} has {len(cloud)} points, fewer than the neighbourhood "
                               f"size {minimum_points}")


def crop(cloud: PointCloud, minimum: np.ndarray, maximum: np.ndarray) -> PointCloud:
    """The points inside an absolute axis-aligned box [minimum, maximum] (each (3,), CRS units)."""
    low = np.asarray(minimum, float) - cloud.origin
    high = np.asarray(maximum, float) - cloud.origin
    return cloud.select(np.all((cloud.xyz >= low) & (cloud.xyz <= high), axis=1))


def voxel_downsample(cloud: PointCloud, voxel: float) -> PointCloud:
    """One point per occupied voxel of edge ``voxel``: the centroid of its points, with the
    attributes of the voxel's first point. Voxels are aligned on the cloud's origin."""
    first, centroids = voxel_centroids(cloud.xyz, voxel)
    attrs = {name: values[first] for name, values in cloud.attrs.items()}
    return PointCloud(centroids, cloud.origin, cloud.crs, attrs, cloud.meta)


def voxel_centroids(xyz: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Each occupied voxel of edge ``voxel`` (aligned on the frame of ``xyz`` (N, 3)), in the
    order of their integer keys: the index of its first point (V,) and its points' centroid (V, 3)."""
    check_voxel(voxel)
    keys = np.floor(xyz / voxel).astype(np.int64)
    _, first, inverse, counts = np.unique(keys, axis=0, return_index=True, return_inverse=True,
                                          return_counts=True)
    inverse = inverse.reshape(-1)
    centroids = np.column_stack([np.bincount(inverse, weights=xyz[:, axis]) for axis in range(3)])
    return first, centroids / counts[:, None]


def check_voxel(voxel: float) -> None:
    """Raise a one-line ``InputError`` for a voxel edge that is not positive."""
    if not voxel > 0:
        raise InputError(None, f"the voxel size must be positive, got {voxel}")


def statistical_outliers(cloud: PointCloud, k: int = 8, multiplier: float = 3.0) -> np.ndarray:
    """Boolean mask (N,) of noise: points whose mean distance to their k neighbours exceeds
    μ + multiplier·σ of those means over the cloud."""
    check_cloud(cloud, k + 1)
    distances, _ = cKDTree(cloud.xyz).query(cloud.xyz, k=k + 1, workers=-1)
    mean_distance = distances[:, 1:].mean(axis=1)
    return mean_distance > mean_distance.mean() + multiplier * mean_distance.std()


def remove_statistical_outliers(cloud: PointCloud, k: int = 8, multiplier: float = 3.0) -> PointCloud:
    return cloud.select(~statistical_outliers(cloud, k, multiplier))


@dataclass(frozen=True)
class LocalShape:
    """Per-point PCA of the k-neighbourhood: ``normals`` (N, 3) unit vectors and ``eigenvalues``
    (N, 3) ascending, in CRS units²."""

    normals: np.ndarray
    eigenvalues: np.ndarray


def local_shape(
    cloud: PointCloud,
    k: int = 20,
    towards: np.ndarray | None = None,
    tree: cKDTree | None = None,
    at: np.ndarray | None = None,
    neighbours: np.ndarray | None = None,
) -> LocalShape:
    """PCA normals from the k nearest neighbours, oriented consistently.

    Normals point towards ``towards`` (an absolute sensor position (3,)) when given, else to +Z,
    the convention for aerial data. ``tree`` may be a KD-tree already built on ``cloud.xyz``;
    ``at`` (M,) restricts the result to those point indices (neighbours still from every point);
    ``neighbours`` (M, ≥ k): their neighbours' indices when already found, nearest first (no query).
    """
    check_cloud(cloud, k)
    if neighbours is None:
        tree = tree or cKDTree(cloud.xyz)
    points = cloud.xyz if at is None else cloud.xyz[at]
    normals = np.empty((len(points), 3))
    eigenvalues = np.empty((len(points), 3))
    for start in range(0, len(points), NEIGHBOUR_BLOCK):  # blocks of points, not a loop over points
        block = points[start:start + NEIGHBOUR_BLOCK]
        index = neighbours[start:start + len(block), :k] if neighbours is not None else \
            tree.query(block, k=k, workers=-1)[1]
        around = cloud.xyz[index]
        centred = around - around.mean(axis=1, keepdims=True)
        covariance = np.einsum("nki,nkj->nij", centred, centred) / k
        values, vectors = np.linalg.eigh(covariance)
        normals[start:start + len(block)] = vectors[:, :, 0]
        eigenvalues[start:start + len(block)] = np.maximum(values, 0)
    if towards is None:
        flip = normals[:, 2] < 0
    else:
        flip = np.einsum("ij,ij->i", normals, np.asarray(towards, float) - cloud.origin - points) < 0
    normals[flip] *= -1
    return LocalShape(normals, eigenvalues)


def estimate_normals(cloud: PointCloud, k: int = 20, towards: np.ndarray | None = None) -> PointCloud:
    """The cloud with ``normal_x/y/z`` attributes from ``local_shape``."""
    normals = local_shape(cloud, k, towards).normals
    return cloud.with_attrs(normal_x=normals[:, 0].astype(np.float32), normal_y=normals[:, 1].astype(np.float32),
                            normal_z=normals[:, 2].astype(np.float32))


def spherical_to_cartesian(r: np.ndarray, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """LiDAR range r (CRS units), polar angle θ from +Z and azimuth φ from +X towards +Y (radians,
    ISO 80000-2) → (N, 3) Cartesian offsets from the scanner."""
    r, theta, phi = (np.asarray(a, dtype=np.float64) for a in (r, theta, phi))
    sin_theta = np.sin(theta)
    return np.column_stack([r * sin_theta * np.cos(phi), r * sin_theta * np.sin(phi), r * np.cos(theta)])
