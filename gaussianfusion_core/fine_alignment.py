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
4. It stops when ‖ω‖ < ``rotation_epsilon`` (rad) and ‖v‖ < ``translation_epsilon``; when
   ``PATIENCE`` (3) iterations in a row bring no mean weighted error (eᵀWe over each iteration's
   own pairs) lower than the lowest so far by ``relative_error`` (near the optimum the pairing
   flips a few pairs back and forth and the steps would alternate without end: seen on an IGN
   tile, 50 iterations of ± 5e-5 m); after ``max_iterations``; or when fewer than 6 pairs are left.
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
#: Iterations in a row without a new lowest mean error (by ``relative_error``) that end a stage.
PATIENCE = 3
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
    relative_error: float = 1e-4


@dataclass(frozen=True)
class _Surface:
    points: np.ndarray                 # (N, 3)
    tree: cKDTree | None               # on ``points``: the target's always, the source's for GICP
    covariances: np.ndarray | None     # (N, 3, 3), GICP only
    normals: np.ndarray | None         # (N, 3), point-to-plane only


def align_stage(source_xyz: np.ndarray, target_xyz: np.ndarray, initial: np.ndarray,
                settings: StageSettings) -> np.ndarray:
    """``initial`` (4 × 4, moving ``source_xyz`` (N, 3) onto ``target_xyz`` (M, 3), both relative
    to one origin) refined by one stage; returns the 4 × 4 transform."""
    source = _surface(source_xyz, settings, role="source")
    target = _surface(target_xyz, settings, role="target")
    tree = target.tree
    centre = target.points.mean(axis=0)
    current = np.array(initial, dtype=np.float64)
    lowest, stalled = np.inf, 0
    damping = INITIAL_LAMBDA
    for _ in range(settings.max_iterations):
        moved = source.points @ current[:3, :3].T + current[:3, 3]
        distance, nearest = tree.query(moved, k=1, distance_upper_bound=settings.max_distance, workers=WORKERS)
        paired = np.flatnonzero(np.isfinite(distance))
        if len(paired) < MIN_PAIRS:
            break
        anchors = target.points[nearest[paired]]
        residual = moved[paired] - anchors
        weights = _weights(source, target, current[:3, :3], paired, nearest[paired], settings.method)
        weights *= _kernel_weights(np.sqrt(_quadratic(weights, residual)), settings)[:, None, None]
        error = _quadratic(weights, residual).sum()
        if error / len(paired) < lowest * (1 - settings.relative_error):
            lowest, stalled = error / len(paired), 0
        else:
            stalled += 1
            if stalled == PATIENCE:
                break
        jacobian = _jacobian(moved[paired] - centre)
        weighted = np.einsum("nij,njk->nik", weights, jacobian)           # W J, (n, 3, 6)
        hessian = np.einsum("nji,njk->ik", jacobian, weighted)            # Σ Jᵀ W J, fixed order
        gradient = np.einsum("nji,nj->i", weighted, residual)             # Σ Jᵀ W e
        step = None
        for _ in range(MAX_LAMBDA_TRIES):
            try:
                delta = np.linalg.solve(hessian + damping * np.eye(6), -gradient)
            except np.linalg.LinAlgError:
                break
            candidate = _perturbed(current, delta, centre)
            candidate_residual = source.points[paired] @ candidate[:3, :3].T + candidate[:3, 3] - anchors
            if _quadratic(weights, candidate_residual).sum() <= error:
                damping /= LAMBDA_FACTOR
                step, current = delta, candidate
                break
            damping *= LAMBDA_FACTOR
        if step is None or (np.linalg.norm(step[:3]) < settings.rotation_epsilon
                            and np.linalg.norm(step[3:]) < settings.translation_epsilon):
            break
    return current


def _quadratic(weights: np.ndarray, residual: np.ndarray) -> np.ndarray:
    """eᵀ W e per pair (n,) for W (n, 3, 3) and e (n, 3)."""
    return (np.einsum("nij,nj->ni", weights, residual) * residual).sum(axis=1)


def _surface(xyz: np.ndarray, settings: StageSettings, role: str) -> _Surface:
    cloud = voxel_downsample(PointCloud(np.asarray(xyz, dtype=np.float64), np.zeros(3)), settings.voxel / 4)
    points = cloud.xyz
    needs_covariance = settings.method == "gicp"
    needs_normals = settings.method == "point_to_plane" and role == "target"
    tree = cKDTree(points) if role == "target" or needs_covariance else None
    if not (needs_covariance or needs_normals) or len(points) < 3:
        return _Surface(points, tree, None, None)
    k = min(settings.covariance_k, len(points))
    _, index = tree.query(points, k=k, workers=WORKERS)
    neighbours = points[index]
    centred = neighbours - neighbours.mean(axis=1, keepdims=True)
    values, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred) / k)
    if needs_normals:
        return _Surface(points, tree, None, vectors[:, :, 0])
    regularised = np.array([PLANE_EPSILON, 1.0, 1.0])
    return _Surface(points, tree, np.einsum("nij,j,nkj->nik", vectors, regularised, vectors), None)


def _weights(source: _Surface, target: _Surface, rotation, source_index, target_index, method) -> np.ndarray:
    """Per-pair residual weights W (n, 3, 3)."""
    count = len(source_index)
    if method == "point_to_point":
        return np.broadcast_to(np.eye(3), (count, 3, 3)).copy()
    if method == "point_to_plane":
        normals = target.normals[target_index]
        return np.einsum("ni,nj->nij", normals, normals)
    rotated = np.einsum("ij,njk->nik", rotation, source.covariances[source_index])
    return _symmetric_inverse(target.covariances[target_index] + np.einsum("nik,lk->nil", rotated, rotation))


def _symmetric_inverse(matrices: np.ndarray) -> np.ndarray:
    """Inverses (n, 3, 3) of symmetric positive-definite 3 × 3 matrices, by their adjugates."""
    a, b, c = matrices[:, 0, 0], matrices[:, 0, 1], matrices[:, 0, 2]
    d, e, f = matrices[:, 1, 1], matrices[:, 1, 2], matrices[:, 2, 2]
    cofactors = np.stack([d * f - e * e, c * e - b * f, b * e - c * d,
                          c * e - b * f, a * f - c * c, b * c - a * e,
                          b * e - c * d, b * c - a * e, a * d - b * b], axis=1).reshape(-1, 3, 3)
    determinant = a * cofactors[:, 0, 0] + b * cofactors[:, 0, 1] + c * cofactors[:, 0, 2]
    return cofactors / determinant[:, None, None]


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
    jacobian = np.zeros((len(offsets), 3, 6))
    jacobian[:, 0, 1], jacobian[:, 0, 2] = z, -y
    jacobian[:, 1, 0], jacobian[:, 1, 2] = -z, x
    jacobian[:, 2, 0], jacobian[:, 2, 1] = y, -x
    jacobian[:, [0, 1, 2], [3, 4, 5]] = 1.0
    return jacobian


def _perturbed(transform: np.ndarray, delta: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """exp(δ) applied on the left about ``centre``: x ↦ c + R(ω)(x − c) + v after ``transform``."""
    step = np.eye(4)
    step[:3, :3] = Rotation.from_rotvec(delta[:3]).as_matrix()
    step[:3, 3] = centre - step[:3, :3] @ centre + delta[3:]
    return step @ transform
