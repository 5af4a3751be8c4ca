"""Registration: bring a source cloud onto a target cloud without manual help, and say when it
could not be done.

1. Georeferencing: a source in another CRS is reprojected into the target's (pyproj) first.
2. Coarse alignment, from what the flight offers: a pinned transform, manual anchor pairs, or
   automatic global registration (FPFH features from Open3D, mutual matches, and a seeded,
   vectorised RANSAC over rigid hypotheses from three matches with edge-length checks).
3. Fine alignment, coarse to fine over voxel sizes: point-to-point, point-to-plane or GICP, each
   optionally with a Huber or Tukey kernel (``fine_alignment``: the same bytes on any number of
   threads), or coloured ICP with Open3D.
4. Diagnostics and verdict: overlap (fitness), inlier RMSE, residual percentiles and histogram,
   the rotation and translation found, and the conditioning of the point-to-plane normal
   equations. ``failed`` when the overlap is too small, ``degenerate`` when some directions are
   not constrained (named), else ``converged``.

All work happens in the target's origin frame, so projected coordinates keep their precision.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from gaussianfusion_core.cloud import PointCloud, in_common_crs
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.fine_alignment import KERNELS, METHODS, StageSettings, align_stage
from gaussianfusion_core.prep import check_cloud, local_shape, voxel_downsample
from gaussianfusion_core.progress import Progress, silent

FINE_METHODS = ("auto", *METHODS, "colored")
MOTION_NAMES = ("rotation about x", "rotation about y", "rotation about z",
                "translation along x", "translation along y", "translation along z")
RESIDUAL_PERCENTILES = (50, 90, 95, 99)


@dataclass(frozen=True)
class RegistrationParams:
    """Settings; lengths in CRS units. ``spacing`` None estimates the target's point spacing."""

    spacing: float | None = None
    global_voxel_factor: float = 4.0       # global registration voxel = factor × spacing
    fine_scales: tuple[float, ...] = (4.0, 2.0, 1.0)  # fine voxels, × spacing, coarse to fine
    fine_method: str = "auto"              # auto: coloured ICP when both clouds carry RGB, else GICP
    kernel: str = "none"
    hypotheses: int = 100_000              # RANSAC triplets drawn, before the edge-length checks
    scored_hypotheses: int = 5_000         # triplets passing the checks that are scored
    scored_matches: int = 1_000            # matches (seeded sample) each hypothesis is scored on
    min_fitness: float = 0.5               # below this overlap the verdict is failed
    min_feature_inliers: int = 12
    degeneracy_ratio: float = 0.02         # eigenvalue / largest below this: direction unconstrained
    normal_k: int = 20
    covariance_k: int = 10                 # neighbours of the GICP / point-to-plane covariances
    correspondence_factor: float = 3.0     # fine correspondences up to this × the stage's voxel
    seed: int = 0

    def __post_init__(self):
        if self.fine_method not in FINE_METHODS:
            raise InputError(None, f"unknown fine method {self.fine_method!r} (use {', '.join(FINE_METHODS)})")
        if self.kernel not in KERNELS:
            raise InputError(None, f"unknown robust kernel {self.kernel!r} (use {', '.join(KERNELS)})")


@dataclass(frozen=True)
class RegistrationResult:
    """``transform`` (4 × 4) maps source coordinates, in the target's CRS, onto the target."""

    transform: np.ndarray
    verdict: str
    reason: str
    fitness: float
    inlier_rmse: float
    residual_percentiles: dict[str, float]
    histogram_counts: np.ndarray
    histogram_edges: np.ndarray
    rotation_degrees: float
    translation: np.ndarray
    unconstrained: tuple[str, ...]
    conditioning: float
    coarse: str
    fine: str
    seconds: dict[str, float] = field(default_factory=dict)
    residuals: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,) per source point, CRS units

    def as_dict(self) -> dict:
        """JSON-ready: arrays as nested lists, the transform row-major; per-point residuals left out."""
        out = asdict(self)
        del out["residuals"]
        for key, value in out.items():
            if isinstance(value, np.ndarray):
                out[key] = value.tolist()
        out["unconstrained"] = list(self.unconstrained)
        return out


def estimate_spacing(cloud: PointCloud, sample: int = 20_000, seed: int = 0, tree: cKDTree | None = None) -> float:
    """Median nearest-neighbour distance (CRS units) over a seeded sample; ``tree`` may be a
    KD-tree already built on ``cloud.xyz``."""
    check_cloud(cloud, 2)
    tree = tree or cKDTree(cloud.xyz)
    probe = cloud.subsample(sample, seed).xyz
    distances, _ = tree.query(probe, k=2, workers=-1)
    return float(np.median(distances[:, 1]))


def anchor_transform(source_anchors: np.ndarray, target_anchors: np.ndarray, min_angle_deg: float = 1.0) -> np.ndarray:
    """The reference-pair alignment: two corresponding points per cloud (each 2 × 3, absolute).

    Level by the difference of the anchors' mean Z, translate the source anchors' centroid onto
    the target's in XY, and rotate about Z by the angle between the XY reference vectors when it
    exceeds ``min_angle_deg``. Returns a 4 × 4 absolute transform.
    """
    source, target = (_anchors(a, name) for a, name in ((source_anchors, "source"), (target_anchors, "target")))
    angle = np.arctan2(*(target[1, 1::-1] - target[0, 1::-1])) - np.arctan2(*(source[1, 1::-1] - source[0, 1::-1]))
    angle = (angle + np.pi) % (2 * np.pi) - np.pi
    if abs(np.degrees(angle)) <= min_angle_deg:
        angle = 0.0
    rotation = np.eye(3)
    rotation[:2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
    source_centre, target_centre = source.mean(axis=0), target.mean(axis=0)
    matrix = np.eye(4)
    matrix[:3, :3] = rotation
    matrix[:3, 3] = target_centre - rotation @ source_centre
    return matrix


def _anchors(values, name: str) -> np.ndarray:
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(None, f"{name} anchors must be 2 × 3 numbers, got {values!r}") from None
    if array.shape != (2, 3) or not np.isfinite(array).all():
        raise InputError(None, f"{name} anchors must be 2 × 3 finite numbers, got shape {array.shape}")
    if np.linalg.norm(array[1, :2] - array[0, :2]) == 0:
        raise InputError(None, f"the two {name} anchors coincide in XY")
    return array


def register(
    source: PointCloud,
    target: PointCloud,
    params: RegistrationParams = RegistrationParams(),
    anchors: tuple[np.ndarray, np.ndarray] | None = None,
    pinned: np.ndarray | None = None,
    progress: Progress | None = None,
) -> RegistrationResult:
    """Register ``source`` onto ``target``; see the module text for the stages. ``progress``
    hears each: ``coarse`` (0/1, 1/1) and ``fine`` (one unit per scale of the schedule)."""
    report = progress or silent
    check_cloud(source, params.normal_k, "source cloud")
    check_cloud(target, params.normal_k, "target cloud")
    timings: dict[str, float] = {}
    started = time.perf_counter()
    source = in_common_crs(target, source)
    source_xyz = source.xyz_relative_to(target.origin)
    target_tree = cKDTree(target.xyz)
    spacing = params.spacing or estimate_spacing(target, seed=params.seed, tree=target_tree)

    coarse_started = time.perf_counter()
    if pinned is not None:
        relative = _to_relative(np.asarray(pinned, dtype=np.float64), target.origin)
        coarse, fine = "pinned", "none"
    else:
        if anchors is not None:
            relative, coarse = _to_relative(anchor_transform(*anchors), target.origin), "anchors"
        else:
            report("coarse (FPFH + RANSAC)", 0, 1, None)
            relative, inliers = global_registration(source_xyz, target.xyz, spacing * params.global_voxel_factor,
                                                    params)
            report("coarse (FPFH + RANSAC)", 1, 1, None)
            coarse = f"fpfh+ransac ({inliers} feature inliers)"
            if inliers < params.min_feature_inliers:
                return _failed(f"no consistent feature matches ({inliers} inliers, at least "
                               f"{params.min_feature_inliers} needed): the clouds do not seem to overlap",
                               relative, target.origin, coarse, timings)
        timings["coarse"] = time.perf_counter() - coarse_started
        fine_started = time.perf_counter()
        fine = _fine_method(params, source, target)
        relative = refine(source, source_xyz, target, relative, spacing, params, fine, report)
        timings["fine"] = time.perf_counter() - fine_started
    result = diagnose(source_xyz, target, target_tree, relative, spacing, params, coarse, fine, timings)
    timings["total"] = time.perf_counter() - started
    return result


def _to_relative(absolute: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """An absolute transform expressed in the frame whose origin is ``origin``."""
    if absolute.shape != (4, 4) or not np.isfinite(absolute).all():
        raise InputError(None, f"a transform must be 4 × 4 finite numbers, got shape {absolute.shape}")
    relative = absolute.copy()
    relative[:3, 3] = absolute[:3, :3] @ origin + absolute[:3, 3] - origin
    return relative


def _to_absolute(relative: np.ndarray, origin: np.ndarray) -> np.ndarray:
    absolute = relative.copy()
    absolute[:3, 3] = relative[:3, 3] + origin - relative[:3, :3] @ origin
    return absolute


def _fpfh(xyz: np.ndarray, voxel: float):
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
    cloud.orient_normals_to_align_with_direction(np.array([0.0, 0.0, 1.0]))
    feature = o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
    return np.asarray(feature.data).T


def global_registration(
    source_xyz: np.ndarray, target_xyz: np.ndarray, voxel: float, params: RegistrationParams
) -> tuple[np.ndarray, int]:
    """Rigid transform (4 × 4, same frame) from FPFH matches and RANSAC; returns it and its
    number of inlier matches. Deterministic for ``params.seed``."""
    origin = np.zeros(3)
    source_down = voxel_downsample(PointCloud(source_xyz, origin), voxel).xyz
    target_down = voxel_downsample(PointCloud(target_xyz, origin), voxel).xyz
    if min(len(source_down), len(target_down)) < 10:
        return np.eye(4), 0
    source_features, target_features = _fpfh(source_down, voxel), _fpfh(target_down, voxel)
    _, forward = cKDTree(target_features).query(source_features, k=1, workers=-1)
    _, backward = cKDTree(source_features).query(target_features, k=1, workers=-1)
    mutual = backward[forward] == np.arange(len(source_features))
    matched_source, matched_target = source_down[mutual], target_down[forward[mutual]]
    if len(matched_source) < 3:
        return np.eye(4), 0
    threshold = 1.5 * voxel
    rng = np.random.default_rng(params.seed)
    samples = rng.integers(0, len(matched_source), size=(params.hypotheses, 3))
    samples = samples[_edge_lengths_agree(matched_source[samples], matched_target[samples], 2 * voxel)]
    if not len(samples):
        return np.eye(4), 0
    samples = samples[:params.scored_hypotheses]
    rotations, translations = _kabsch(matched_source[samples], matched_target[samples])
    scored = rng.permutation(len(matched_source))[:params.scored_matches]
    counts = _count_inliers(rotations, translations, matched_source[scored], matched_target[scored], threshold)
    best = int(np.argmax(counts))
    rotation, translation = rotations[best], translations[best]
    for _ in range(3):  # refit on the inliers of the best hypothesis
        residual = np.linalg.norm(matched_source @ rotation.T + translation - matched_target, axis=1)
        inliers = residual < threshold
        if inliers.sum() < 3:
            break
        rotations, translations = _kabsch(matched_source[inliers][None], matched_target[inliers][None])
        rotation, translation = rotations[0], translations[0]
    residual = np.linalg.norm(matched_source @ rotation.T + translation - matched_target, axis=1)
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = rotation, translation
    return matrix, int((residual < threshold).sum())


def _edge_lengths_agree(source: np.ndarray, target: np.ndarray, minimum_edge: float, ratio: float = 0.9) -> np.ndarray:
    """Mask (M,) of triplets (M, 3, 3) whose three edges agree between clouds and are not tiny."""
    pairs = [(0, 1), (1, 2), (0, 2)]
    source_edges = np.stack([np.linalg.norm(source[:, i] - source[:, j], axis=1) for i, j in pairs], axis=1)
    target_edges = np.stack([np.linalg.norm(target[:, i] - target[:, j], axis=1) for i, j in pairs], axis=1)
    agree = np.minimum(source_edges, target_edges) >= ratio * np.maximum(source_edges, target_edges)
    return agree.all(axis=1) & (source_edges.min(axis=1) > minimum_edge)


def _kabsch(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched least-squares rigid fits: (M, k, 3) pairs → rotations (M, 3, 3), translations (M, 3)."""
    source_centre, target_centre = source.mean(axis=1), target.mean(axis=1)
    covariance = np.einsum("mki,mkj->mij", source - source_centre[:, None], target - target_centre[:, None])
    u, _, vt = np.linalg.svd(covariance)
    sign = np.sign(np.linalg.det(np.einsum("mij,mjk->mik", u, vt)))
    vt[:, 2, :] *= sign[:, None]
    rotations = np.einsum("mji,mkj->mik", vt, u)
    translations = target_centre - np.einsum("mij,mj->mi", rotations, source_centre)
    return rotations, translations


def _count_inliers(rotations, translations, source, target, threshold, block: int = 256) -> np.ndarray:
    counts = np.empty(len(rotations), dtype=np.int64)
    for start in range(0, len(rotations), block):  # blocks of hypotheses
        moved = np.einsum("mij,nj->mni", rotations[start:start + block], source) + translations[start:start + block, None]
        counts[start:start + block] = (np.sum((moved - target) ** 2, axis=2) < threshold**2).sum(axis=1)
    return counts


def _fine_method(params: RegistrationParams, source: PointCloud, target: PointCloud) -> str:
    if params.fine_method != "auto":
        return params.fine_method
    def has_colour(cloud):
        return all(c in cloud.attrs and np.nanstd(cloud.attrs[c]) > 0 for c in ("red", "green", "blue"))
    return "colored" if has_colour(source) and has_colour(target) else "gicp"


def refine(
    source: PointCloud, source_xyz: np.ndarray, target: PointCloud, initial: np.ndarray,
    spacing: float, params: RegistrationParams, method: str, progress: Progress | None = None,
) -> np.ndarray:
    """Coarse-to-fine ICP from ``initial`` (4 × 4, target frame); returns the refined transform.
    ``progress`` hears ``fine (<method>)`` once per scale done."""
    current = initial
    for done, scale in enumerate(params.fine_scales):
        if progress:
            progress(f"fine ({method})", done, len(params.fine_scales), None)
        voxel = scale * spacing
        if method == "colored":
            current = _coloured_icp(source, source_xyz, target, current, voxel, params)
            continue
        width = {"none": 0.0, "huber": voxel, "tukey": 3 * voxel}[params.kernel]
        current = align_stage(source_xyz, target.xyz, current, StageSettings(
            method, voxel, params.correspondence_factor * voxel, params.covariance_k, params.kernel, width,
            translation_epsilon=1e-4 * spacing))
    if progress:
        progress(f"fine ({method})", len(params.fine_scales), len(params.fine_scales), None)
    return current


def _coloured_icp(source, source_xyz, target, current, voxel, params):
    """Open3D's coloured ICP (Park et al. 2017) for one stage."""
    import open3d as o3d

    registration = o3d.pipelines.registration

    def as_open3d(cloud, xyz):
        points = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
        rgb = np.column_stack([np.nan_to_num(cloud.attrs[c]) for c in ("red", "green", "blue")])
        points.colors = o3d.utility.Vector3dVector(np.clip(rgb, 0, 1).astype(np.float64))
        points = points.voxel_down_sample(voxel / 2)
        points.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        points.orient_normals_to_align_with_direction(np.array([0.0, 0.0, 1.0]))
        return points

    source_o3d, target_o3d = as_open3d(source, source_xyz), as_open3d(target, target.xyz)
    loss = {"none": registration.L2Loss(), "huber": registration.HuberLoss(k=voxel),
            "tukey": registration.TukeyLoss(k=3 * voxel)}[params.kernel]
    result = registration.registration_colored_icp(
        source_o3d, target_o3d, 3 * voxel, current, registration.TransformationEstimationForColoredICP(kernel=loss),
        registration.ICPConvergenceCriteria(max_iteration=50))
    return np.asarray(result.transformation)


def diagnose(
    source_xyz: np.ndarray, target: PointCloud, target_tree: cKDTree, relative: np.ndarray,
    spacing: float, params: RegistrationParams, coarse: str, fine: str, timings: dict[str, float],
) -> RegistrationResult:
    """Residuals, overlap, conditioning and the verdict of a transform (target frame)."""
    moved = source_xyz @ relative[:3, :3].T + relative[:3, 3]
    distances, index = target_tree.query(moved, k=1, workers=-1)
    max_correspondence = 3 * spacing
    inliers = distances < max_correspondence
    fitness = float(inliers.mean())
    inlier_rmse = float(np.sqrt(np.mean(distances[inliers] ** 2))) if inliers.any() else float("nan")
    percentiles = {f"p{p}": float(v) for p, v in zip(RESIDUAL_PERCENTILES, np.percentile(distances, RESIDUAL_PERCENTILES))}
    counts, edges = np.histogram(distances, bins=50, range=(0, 3 * max_correspondence))
    absolute = _to_absolute(relative, target.origin)
    rotation_degrees = float(np.degrees(np.arccos(np.clip((np.trace(relative[:3, :3]) - 1) / 2, -1, 1))))

    conditioning, unconstrained = 1.0, ()
    if inliers.sum() >= 6:
        matched, position = np.unique(index[inliers], return_inverse=True)
        normals = local_shape(target, params.normal_k, tree=target_tree, at=matched).normals
        conditioning, unconstrained = _point_to_plane_conditioning(
            moved[inliers], normals[position.reshape(-1)], params.degeneracy_ratio)

    if fitness < params.min_fitness:
        verdict = "failed"
        reason = (f"overlap {fitness:.0%} is below the minimum {params.min_fitness:.0%} "
                  f"(points within {max_correspondence:.3g} of the target)")
    elif unconstrained:
        verdict = "degenerate"
        reason = (f"under-constrained along {', '.join(unconstrained)} (conditioning {conditioning:.2g} "
                  f"< {params.degeneracy_ratio:g}): the geometry cannot fix these directions")
    else:
        verdict = "converged"
        reason = f"overlap {fitness:.0%}, inlier RMSE {inlier_rmse:.3g}, conditioning {conditioning:.2g}"
    return RegistrationResult(absolute, verdict, reason, fitness, inlier_rmse, percentiles, counts, edges,
                              rotation_degrees, absolute[:3, 3],
                              tuple(unconstrained), float(conditioning), coarse, fine, timings, distances)


def _point_to_plane_conditioning(points: np.ndarray, normals: np.ndarray, ratio: float):
    """Eigen-analysis of the point-to-plane normal equations JᵀJ, J = [(p − c) × n / L, n].

    Points are centred on their centroid c and rotations scaled by the RMS radius L, so rotation
    and translation eigenvalues compare. Returns (λ_min/λ_max, names of the motions that lie in
    the span of the eigenvectors whose eigenvalue ratio is below ``ratio``).
    """
    centred = points - points.mean(axis=0)
    radius = np.sqrt(np.mean(np.sum(centred**2, axis=1))) or 1.0
    jacobian = np.hstack([np.cross(centred, normals) / radius, normals])
    values, vectors = np.linalg.eigh(jacobian.T @ jacobian / len(points))
    relative = values / values[-1]
    weak = vectors[:, relative < ratio]
    share = np.sum(weak**2, axis=1)  # how much of each motion axis lies in the weak subspace
    names = tuple(name for name, s in zip(MOTION_NAMES, share) if s > 0.5)
    if weak.shape[1] and not names:
        names = (MOTION_NAMES[int(np.argmax(share))],)
    return float(relative[0]), names


def _failed(reason: str, relative: np.ndarray, origin: np.ndarray, coarse: str, timings) -> RegistrationResult:
    absolute = _to_absolute(relative, origin)
    return RegistrationResult(absolute, "failed", reason, 0.0, float("nan"), {}, np.zeros(0, int), np.zeros(0),
                              0.0, absolute[:3, 3], (), 0.0, coarse, "none", timings)
