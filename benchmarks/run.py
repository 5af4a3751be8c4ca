"""Foundation benchmarks, each against its peer in the same run; prints one table per measure.

1. ``compare`` on two real 1M-point clouds vs Open3D's ``compute_point_cloud_distance`` both ways.
2. LAZ read + write of 1M real points vs plain laspy.
3. ``gaussianfusion materialize`` over the sample flights (what ``make demo`` runs after the
   install), first run and second (cached) run, in fresh stores.

The 1M-point clouds are the four real IGN LiDAR HD tiles of ../shared/data, replicated with
1 cm Gaussian jitter (a different seed per cloud) until they pass 10⁶ points.
Usage: ``python benchmarks/run.py [--repeat N]``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import laspy
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from gaussianfusion_core.cloud import PointCloud, concat  # noqa: E402
from gaussianfusion_core.compare import compare_clouds  # noqa: E402
from gaussianfusion_core.io import read_cloud, read_las, write_las  # noqa: E402

SHARED = REPO.parent / "shared" / "data"
TILES = sorted((SHARED / "ign-lidarhd").glob("test_data_*_LA93_IGN69.laz"))


#: How every table built on ``million_point_cloud`` names its data: derived, not a 1M-point survey.
JITTERED = "the real IGN tiles copied with 1 cm jitter: derived"


def million_point_cloud(seed: int, target: int = 1_000_000) -> PointCloud:
    """The real IGN tiles, replicated with 1 cm jitter until at least ``target`` points."""
    tiles = concat([read_cloud(path) for path in TILES])
    rng = np.random.default_rng(seed)
    copies = -(-target // len(tiles))
    xyz = np.concatenate([tiles.xyz + rng.normal(0, 0.01, tiles.xyz.shape) for _ in range(copies)])
    attrs = {name: np.concatenate([values] * copies) for name, values in tiles.attrs.items()}
    return PointCloud(xyz[:target], tiles.origin, tiles.crs, {k: v[:target] for k, v in attrs.items()},
                      tiles.meta)


def timed_runs(repeat: int, function) -> tuple[float, list]:
    """The best wall time (s) of ``repeat`` calls and every call's result."""
    times, results = [], []
    for _ in range(repeat):
        started = time.perf_counter()
        results.append(function())
        times.append(time.perf_counter() - started)
    return min(times), results


def best_of(repeat: int, function) -> tuple[float, object]:
    """The best wall time (s) of ``repeat`` calls and the last call's result."""
    seconds, results = timed_runs(repeat, function)
    return seconds, results[-1]


def table(title: str, header: list[str], rows: list[list[str]]) -> None:
    widths = [max(len(str(cell)) for cell in column) for column in zip(header, *rows)]
    print(f"\n{title}")
    print("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    print("  ".join("-" * w for w in widths))
    for row in rows:
        print("  ".join(str(c).ljust(w) for c, w in zip(row, widths)))


def bench_compare(repeat: int) -> None:
    import open3d as o3d

    first, second = million_point_cloud(1), million_point_cloud(2)
    ours_seconds, ours = best_of(repeat, lambda: compare_clouds(first, second, threshold=0.05))

    pcd_1 = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(first.xyz))
    pcd_2 = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(second.xyz_relative_to(first.origin)))

    def open3d_both_ways():
        forward = np.asarray(pcd_1.compute_point_cloud_distance(pcd_2))
        backward = np.asarray(pcd_2.compute_point_cloud_distance(pcd_1))
        return forward, backward

    o3d_seconds, (forward, backward) = best_of(repeat, open3d_both_ways)
    o3d_rmse = float(np.sqrt(np.mean(forward**2)))
    o3d_hausdorff = float(max(forward.max(), backward.max()))
    table(f"compare: {len(first):,} vs {len(second):,} points ({JITTERED}; best of {repeat})",
          ["implementation", "seconds", "RMSE m", "Hausdorff m", "ratio to Open3D"],
          [["gaussianfusion compare_clouds (all metrics)", f"{ours_seconds:.2f}", f"{ours.rmse:.6f}",
            f"{ours.hausdorff:.6f}", f"{ours_seconds / o3d_seconds:.2f}x"],
           ["Open3D compute_point_cloud_distance x2", f"{o3d_seconds:.2f}", f"{o3d_rmse:.6f}",
            f"{o3d_hausdorff:.6f}", "1.00x"]])


def bench_laz(repeat: int) -> None:
    cloud = million_point_cloud(3)
    with tempfile.TemporaryDirectory() as folder:
        source = Path(folder) / "million.laz"
        write_las(cloud, source)
        ours_out, plain_out = Path(folder) / "ours.laz", Path(folder) / "plain.laz"
        ours_seconds, _ = best_of(repeat, lambda: write_las(read_las(source), ours_out))

        def plain():
            las = laspy.read(source, laz_backend=laspy.LazBackend.LazrsParallel)
            las.write(plain_out, laz_backend=laspy.LazBackend.LazrsParallel)

        plain_seconds, _ = best_of(repeat, plain)
        same = np.array_equal(laspy.read(ours_out).X, laspy.read(plain_out).X)
        table(f"LAZ read + write: {len(cloud):,} points ({JITTERED}), point format {cloud.meta['las']['point_format']} "
              f"(best of {repeat})", ["implementation", "seconds", "ratio to laspy", "same X"],
              [["gaussianfusion read_las + write_las", f"{ours_seconds:.2f}",
                f"{ours_seconds / plain_seconds:.2f}x", str(same)],
               ["plain laspy read + write", f"{plain_seconds:.2f}", "1.00x", "—"]])


def bench_demo() -> None:
    executable = REPO / ".venv" / "bin" / "gaussianfusion"
    with tempfile.TemporaryDirectory() as folder:
        env = {**os.environ,
               "GAUSSIANFUSION_FLIGHTS": str(REPO / "fixtures" / "flights"),
               "GAUSSIANFUSION_PRODUCTS": f"{folder}/products", "DAGSTER_HOME": f"{folder}/dagster",
               "MLFLOW_TRACKING_URI": f"sqlite:///{folder}/mlflow.db",
               "GAUSSIANFUSION_MLFLOW_ARTIFACTS": f"{folder}/artifacts"}
        rows = []
        for label in ("first run", "second run (cached)"):
            started = time.perf_counter()
            result = subprocess.run([str(executable), "materialize"], cwd=REPO, env=env,
                                    capture_output=True, text=True)
            seconds = time.perf_counter() - started
            statuses = {status: result.stdout.count(status) for status in ("materialized", "up to date")}
            rows.append([label, f"{seconds:.1f}", str(statuses["materialized"]), str(statuses["up to date"]),
                         str(result.returncode)])
        table("gaussianfusion materialize over the sample flights (= make demo after install)",
              ["run", "seconds", "materialized", "up to date", "exit"], rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    print(f"cores: {os.cpu_count()}, numpy {np.__version__}, laspy {laspy.__version__}")
    bench_compare(args.repeat)
    bench_laz(args.repeat)
    bench_demo()


if __name__ == "__main__":
    main()
