"""Fine alignment: one stage of ICP (point-to-point, point-to-plane or GICP, optionally with a
Huber or Tukey kernel) that gives the same bytes on any number of threads.

Why not a library's ICP: small-gicp and Open3D sum their normal equations over per-thread
partial sums whose split varies between runs (small-gicp schedules dynamically), so the transform
changes in its last bits from run to run with more than one thread (measured: five 2-thread
small-gicp runs on one IGN tile gave five different transforms). Here the parallel work is
neighbour search (SciPy's multi-threaded KD-tree: every query is answered alone, so its result does
not depend on the threads), and every sum runs over the points in their fixed order, in one thread.

One stage at voxel ``v`` (lengths in CRS units, points relative to one origin):
1. Both clouds become voxel centroids at ``v / 4`` (``prep.voxel_downsample``'s grid).
2. Each point gets the covariance of its ``k`` nearest centroids; GICP regularises it as Segal
   et al. (2009) do, eigenvalues replaced by (ε, 1, 1) with ε = 1e-3, and point-to-plane takes its
   smallest eigenvector as the normal.
3. Levenberg–Marquardt over a left perturbation about the target's centroid c:
   q ← c + exp([ω]×)(q − c) + v, Jacobian J = [−[q − c]×, I] (3 × 6). Each iteration pairs every
   source point with its nearest target point within ``max_distance``, weighs the residual
   e = q − y by W = I (point-to-point), n nᵀ (point-to-plane) or (C_y + R C_p Rᵀ)⁻¹ (GICP), and by
   the kernel's IRLS weight of √(eᵀ W e) (Huber: 1 up to k, then k / r; Tukey: (1 − (r / k)²)² up
   to k, then 0); solves (H + λI) δ = −g with H = Σ Jᵀ W J, g = Σ Jᵀ W e; accepts the step when the
   weighted error with the same pairs does not grow (λ / 10), else retries with λ × 10.
4. It stops when ‖ω‖ < ``rotation_epsilon`` (rad) and ‖v‖ < ``translation_epsilon``, after
   ``max_iterations``, or when fewer than 6 pairs are left.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.prep import voxel_downsample

METHODS = ("point_to_point", "point_to_plane", "gicp")
KERNELS = ("none", "huber", "tukey")
#: GICP's covariance regularisation: eigenvalues (ε, 1, 1), Segal et al. 2009.
PLANE_EPSILON = 1e-3
INITIAL_LAMBDA = 1e-3
LAMBDA_FACTOR = 10.0
MAX_LAMBDA_TRIES = 10
MIN_PAIRS = 6
#: KD-tree query threads (-1: every core). Results do not depend on it; tests set it to 1.
WORKERS = -1


@dataclass(frozen=True)
class StageSettings:
    """One stage: ``voxel`` (CRS units; points are downsampled at a quarter of it), the pairing
    distance ``max_distance``, the kernel and its width ``kernel_width`` (both in residual units)."""

    method: str
    voxel: float
    max_distance: float
    covariance_k: int = 10
    kernel: str = "none"
    kernel_width: float = 0.0
    max_iterations: int = 50
    rotation_epsilon: float = 2e-5
    translation_epsilon: float = 1e-4


@dataclass(frozen=True)
class _Surface:
    points: np.ndarray                 # (N, 3)
    covariances: np.ndarray | None     # (N, 3, 3), GICP only
    normals: np.ndarray | None         # (N, 3), point-to-plane only


def align_stage(source_xyz: np.ndarray, target_xyz: np.ndarray, initial: np.ndarray,
                settings: StageSettings) -> np.ndarray:
    """``initial`` (4 × 4, moving ``source_xyz`` (N, 3) onto ``target_xyz`` (M, 3), both relative
    to one origin) refined by one stage; returns the 4 × 4 transform."""
    source = _surface(source_xyz, settings, role="source")
    target = _surface(target_xyz, settings, role="target")
    tree = cKDTree(target.points)
    centre = target.points.mean(axis=0)
    current = np.array(initial, dtype=np.float64)
    damping = INITIAL_LAMBDA
    for _ in range(settings.max_iterations):
        moved = source.points @ current[:3, :3].T + current[:3, 3]
        distance, nearest = tree.query(moved, k=1, distance_upper_bound=settings.max_distance, workers=WORKERS)
        paired = np.isfinite(distance)
        if paired.sum() < MIN_PAIRS:
            break
        weights = _weights(source, target, current[:3, :3], np.flatnonzero(paired), nearest[paired], settings.method)
        anchors = target.points[nearest[paired]]
        points = moved[paired]
        residual = points - anchors
        kernel = _kernel_weights(np.sqrt(np.einsum("ni,nij,nj->n", residual, weights, residual)), settings)
        weights = weights * kernel[:, None, None]
        jacobian = _jacobian(points - centre)
        weighted = np.einsum("nij,njk->nik", weights, jacobian)           # W J, (n, 3, 6)
        hessian = np.einsum("nji,njk->ik", jacobian, weighted)            # Σ Jᵀ W J, fixed order
        gradient = np.einsum("nji,nj->i", weighted, residual)             # Σ Jᵀ W e
        error = np.einsum("ni,nij,nj->", residual, weights, residual)
        step = None
        for _ in range(MAX_LAMBDA_TRIES):
            try:
                delta = np.linalg.solve(hessian + damping * np.eye(6), -gradient)
            except np.linalg.LinAlgError:
                break
            candidate = _perturbed(current, delta, centre)
            moved_pairs = source.points[paired] @ candidate[:3, :3].T + candidate[:3, 3] - anchors
            if np.einsum("ni,nij,nj->", moved_pairs, weights, moved_pairs) <= error:
                damping /= LAMBDA_FACTOR
                step = delta
                current = candidate
                break
            damping *= LAMBDA_FACTOR
        if step is None or (np.linalg.norm(step[:3]) < settings.rotation_epsilon
                            and np.linalg.norm(step[3:]) < settings.translation_epsilon):
            break
    return current


def _surface(xyz: np.ndarray, settings: StageSettings, role: str) -> _Surface:
    cloud = voxel_downsample(PointCloud(np.asarray(xyz, dtype=np.float64), np.zeros(3)), settings.voxel / 4)
    points = cloud.xyz
    needs_covariance = settings.method == "gicp"
    needs_normals = settings.method == "point_to_plane" and role == "target"
    if not (needs_covariance or needs_normals) or len(points) < 3:
        return _Surface(points, None, None)
    k = min(settings.covariance_k, len(points))
    _, index = cKDTree(points).query(points, k=k, workers=WORKERS)
    neighbours = points[index]
    centred = neighbours - neighbours.mean(axis=1, keepdims=True)
    values, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred) / k)
    if needs_normals:
        return _Surface(points, None, vectors[:, :, 0])
    regularised = np.array([PLANE_EPSILON, 1.0, 1.0])
    return _Surface(points, np.einsum("nij,j,nkj->nik", vectors, regularised, vectors), None)


def _weights(source: _Surface, target: _Surface, rotation, source_index, target_index, method) -> np.ndarray:
    """Per-pair residual weights W (n, 3, 3)."""
    count = len(source_index)
    if method == "point_to_point":
        return np.broadcast_to(np.eye(3), (count, 3, 3)).copy()
    if method == "point_to_plane":
        normals = target.normals[target_index]
        return np.einsum("ni,nj->nij", normals, normals)
    combined = target.covariances[target_index] + np.einsum(
        "ij,njk,lk->nil", rotation, source.covariances[source_index], rotation)
    return np.linalg.inv(combined)


def _kernel_weights(residual: np.ndarray, settings: StageSettings) -> np.ndarray:
    if settings.kernel == "none":
        return np.ones_like(residual)
    width = settings.kernel_width
    if settings.kernel == "huber":
        return np.where(residual <= width, 1.0, width / np.maximum(residual, width))
    return np.where(residual <= width, (1 - (residual / width) ** 2) ** 2, 0.0)


def _jacobian(offsets: np.ndarray) -> np.ndarray:
    """∂q/∂(ω, v) (n, 3, 6) of q = c + exp([ω]×)(q − c) + v at zero: [−[q − c]×, I]."""
    x, y, z = offsets.T
    zero, one = np.zeros_like(x), np.ones_like(x)
    return np.stack([np.stack([zero, z, -y, one, zero, zero], axis=1),
                     np.stack([-z, zero, x, zero, one, zero], axis=1),
                     np.stack([y, -x, zero, zero, zero, one], axis=1)], axis=1)


def _perturbed(transform: np.ndarray, delta: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """exp(δ) applied on the left about ``centre``: x ↦ c + R(ω)(x − c) + v after ``transform``."""
    step = np.eye(4)
    step[:3, :3] = Rotation.from_rotvec(delta[:3]).as_matrix()
    step[:3, 3] = centre - step[:3, :3] @ centre + delta[3:]
    return step @ transform
