"""Registration and change benchmarks, each against its peer in the same run; prints tables.

1. Fine alignment from the same start on the same real clouds, like with like: GICP against
   small-gicp's and Open3D's GICP, point-to-plane against theirs, over the same voxel schedule
   (4, 2, 1 × spacing), the same threads (every core), imports outside the timed region, best of 3;
   then how many distinct transforms five runs of each give. Clouds: two random halves of each
   IGN tile, one moved by a seeded small motion (≤ 3° yaw, ≤ 1 m).
2. Global registration (no initial guess) of two real 100k-point clouds: two disjoint random
   100k subsets of the decimated 1 × 1 km IGN tile, one moved by 10 seeded rigid motions (yaw up to
   180°, roll/pitch up to 5°, translation up to 30 m): seconds and success rate.
3. M3C2 of the Autzen BMX 2023 epoch against 2010: seconds and significant core points.

Usage: ``python benchmarks/registration.py``.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import open3d as o3d  # noqa: E402  (imported outside every timed region)
import small_gicp  # noqa: E402, F401  (imported outside every timed region)

from benchmarks.run import table, timed_runs  # noqa: E402
from gaussianfusion_core.compare import M3C2Params, default_core_points, m3c2  # noqa: E402
from gaussianfusion_core.io import read_cloud  # noqa: E402
from gaussianfusion_core.register import (  # noqa: E402
    RegistrationParams,
    _to_absolute,
    estimate_spacing,
    refine,
    register,
)
from tests.peers import small_gicp_stages  # noqa: E402
from tests.test_register import max_point_error, random_halves, random_motion  # noqa: E402

SHARED = REPO.parent / "shared" / "data" / "ign-lidarhd"
TILES = sorted(SHARED.glob("test_data_*_LA93_IGN69.laz"))
SEMIS = SHARED / "test_semis_2023_0292_6833_LA93_IGN69.laz"
BMX = REPO / "fixtures" / "flights" / "autzen-bmx"
#: Threads for every implementation: this machine's cores.
THREADS = os.cpu_count()
#: Success for the 1 km tile: the max point error over the whole kilometre within 20 cm.
SUCCESS_ERROR = 0.20


def small_motion(cloud, rng) -> np.ndarray:
    yaw = np.radians(rng.uniform(-3, 3))
    centre = cloud.absolute_xyz.mean(axis=0)
    rotation = np.eye(3)
    rotation[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    matrix = np.eye(4)
    matrix[:3, :3] = rotation
    matrix[:3, 3] = centre + rng.uniform(-1, 1, 3) - rotation @ centre
    return matrix


def open3d_stages(source_xyz, target_xyz, start, spacing, params, method) -> np.ndarray:
    """Open3D over the same voxel schedule (its voxel centroids at voxel / 4, covariances or normals
    from the same k neighbours, the same pairing distance, at most 50 iterations; its own stopping
    rule: relative fitness and RMSE change below 1e-6). Open3D runs on OpenMP's threads: this
    machine's ``THREADS`` cores."""
    registration = o3d.pipelines.registration
    current = start
    for scale in params.fine_scales:
        voxel = scale * spacing
        clouds = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz)).voxel_down_sample(voxel / 4)
                  for xyz in (source_xyz, target_xyz)]
        search = o3d.geometry.KDTreeSearchParamKNN(params.covariance_k)
        for cloud in clouds:
            if method == "gicp":
                cloud.estimate_covariances(search)
            else:
                cloud.estimate_normals(search)
        estimation = (registration.TransformationEstimationForGeneralizedICP() if method == "gicp"
                      else registration.TransformationEstimationPointToPlane())
        run = registration.registration_generalized_icp if method == "gicp" else registration.registration_icp
        current = np.asarray(run(clouds[0], clouds[1], params.correspondence_factor * voxel, current, estimation,
                                 registration.ICPConvergenceCriteria(max_iteration=50)).transformation)
    return current


def bench_fine(repeat: int = 3) -> None:
    rows = []
    for path in TILES:
        tile = read_cloud(path)
        rng = np.random.default_rng(7)
        target, half = random_halves(tile, rng)
        moved = half.transform(small_motion(half, rng))
        source_xyz = moved.xyz_relative_to(target.origin)
        spacing = estimate_spacing(target)
        start = np.eye(4)
        for method, registration_type in (("gicp", "GICP"), ("point_to_plane", "PLANE_ICP")):
            params = RegistrationParams(fine_method=method)
            runs = {
                "GaussianFusion": lambda: refine(moved, source_xyz, target, start, spacing, params, method),
                "small-gicp": lambda: small_gicp_stages(source_xyz, target.xyz, start, spacing, params,
                                                        registration_type, THREADS),
                "Open3D": lambda: open3d_stages(source_xyz, target.xyz, start, spacing, params, method),
            }
            timed = {name: timed_runs(repeat, run) for name, run in runs.items()}
            ours_seconds = timed["GaussianFusion"][0]
            for name, (seconds, results) in timed.items():
                error = max_point_error(moved, _to_absolute(results[0], target.origin), half)
                ratio = "" if name == "GaussianFusion" else f"{ours_seconds / seconds:.2f}"
                distinct = len({result.tobytes() for result in results})
                rows.append([path.stem[10:22], method, name, f"{len(source_xyz)}", f"{error * 100:.2f}",
                             f"{seconds:.3f}", ratio, str(distinct)])
    table(f"fine alignment from the same start, {THREADS} threads each, best of {repeat} (halves of each real "
          "IGN tile, one moved ≤ 3° / ≤ 1 m by a seeded motion)",
          ["tile", "method", "implementation", "source points", "max point error cm", "seconds",
           "ours / theirs time", f"distinct transforms in {repeat} runs"], rows)



def bench_global() -> None:
    full = read_cloud(SEMIS)
    rng = np.random.default_rng(2025)
    rows, successes, within_3cm, seconds = [], 0, 0, []
    for trial in range(10):
        order = rng.permutation(len(full))
        target, half = full.select(np.sort(order[:100_000])), full.select(np.sort(order[100_000:200_000]))
        moved = half.transform(random_motion(half, rng))
        started = time.perf_counter()
        result = register(moved, target, RegistrationParams(seed=trial))
        elapsed = time.perf_counter() - started
        error = max_point_error(moved, result.transform, half)
        success = result.verdict == "converged" and error <= SUCCESS_ERROR
        successes += success
        within_3cm += error <= 0.03
        seconds.append(elapsed)
        rows.append([str(trial), result.verdict, f"{error * 100:.2f}", f"{result.seconds['coarse']:.2f}",
                     f"{result.seconds['fine']:.2f}", f"{elapsed:.2f}", "yes" if success else "no"])
    table("global registration, no initial guess: two real 100k-point clouds (1 × 1 km IGN tile)",
          ["trial", "verdict", "max point error cm", "coarse s", "fine s", "total s", "success"], rows)
    spacing = estimate_spacing(full)
    print(f"point spacing {spacing:.2f} m; success (converged, max error ≤ {SUCCESS_ERROR * 100:.0f} cm) "
          f"{successes}/10; max error ≤ 3 cm {within_3cm}/10; median {np.median(seconds):.2f} s, "
          f"max {np.max(seconds):.2f} s")


def bench_m3c2() -> None:
    reference, compared = read_cloud(BMX / "autzen-bmx-2010.las"), read_cloud(BMX / "autzen-bmx-2023.las")
    started = time.perf_counter()
    params = M3C2Params().resolved(estimate_spacing(reference))
    result = m3c2(reference, compared, default_core_points(reference, params), params)
    elapsed = time.perf_counter() - started
    distance = result.attrs["distance"]
    table("M3C2, Autzen BMX 2023 against 2010 (defaults from the 2010 spacing)",
          ["core points", "significant", "undefined", "median distance", "seconds"],
          [[str(len(result)), str(int(result.attrs["significant"].sum())), str(int(np.isnan(distance).sum())),
            f"{np.nanmedian(distance):.3f}", f"{elapsed:.3f}"]])


if __name__ == "__main__":
    bench_fine()
    bench_global()
    bench_m3c2()
