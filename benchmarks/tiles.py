"""M3C2 in tiles with halos: the whole clouds at once against tile by tile in this process and on
a Dask LocalCluster of 1 and 2 worker processes (one thread each): seconds, core points/s, the
peak RSS of this process (and of each worker, from the workers themselves), and the largest
difference from the whole clouds' distances.

Data, derived: the shared 1 × 1 km IGN LiDAR HD tile (289k real points, decimated by IGN) split
at random (seed 0) into two halves, the "epochs" — every point a real measurement, the change
between them none but the sampling. M3C2 at D/2 = 3 s, d/2 = 2 s, half-length 5 m (s the spacing),
core points the first half voxel-subsampled at d/2. The cluster's start is outside the timed
region; the tiles' transfer to the workers is inside it. Usage:
``python benchmarks/tiles.py [--tile 250] [--repeat 2]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.run import SHARED, table  # noqa: E402
from gaussianfusion_assets.measure import peak_rss_mb, reset_peak  # noqa: E402
from gaussianfusion_core.compare import M3C2Params, default_core_points, m3c2, m3c2_halo, tiled_m3c2  # noqa: E402
from gaussianfusion_core.io import read_cloud  # noqa: E402
from gaussianfusion_core.register import estimate_spacing  # noqa: E402
from gaussianfusion_core.tiles import TileGrid  # noqa: E402

KILOMETRE = SHARED / "ign-lidarhd" / "test_semis_2023_0292_6833_LA93_IGN69.laz"


def _worker_peak_mb() -> float:
    return peak_rss_mb()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tile", type=float, default=250.0, help="tile edge, m")
    parser.add_argument("--repeat", type=int, default=2)
    args = parser.parse_args()
    from distributed import Client, LocalCluster

    cloud = read_cloud(KILOMETRE)
    half = np.random.default_rng(0).random(len(cloud)) < 0.5
    reference, compared = cloud.select(half), cloud.select(~half)
    params = M3C2Params(cylinder_halflength=5.0).resolved(estimate_spacing(reference))
    core = default_core_points(reference, params)

    def timed(run):
        best, result = np.inf, None
        for _ in range(args.repeat):
            reset_peak()
            started = time.perf_counter()
            result = run()
            best = min(best, time.perf_counter() - started)
        return best, peak_rss_mb(), result

    rows = []
    seconds, peak, whole = timed(lambda: m3c2(reference, compared, core, params))
    rows.append(["whole clouds, here", "1", f"{seconds:.2f}", f"{len(core) / seconds:,.0f}", f"{peak:.0f}", "—", "0"])
    seconds, peak, tiled = timed(lambda: tiled_m3c2(reference, compared, core, params, args.tile))
    difference = np.nanmax(np.abs(tiled.attrs["distance"] - whole.attrs["distance"]))
    rows.append(["tiles, here", "1", f"{seconds:.2f}", f"{len(core) / seconds:,.0f}", f"{peak:.0f}", "—",
                 f"{difference:.1e}"])
    for workers in (1, 2):
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                          host="127.0.0.1") as cluster, Client(cluster) as client:
            executor = client.get_executor(pure=False)
            seconds, peak, on_dask = timed(lambda: tiled_m3c2(reference, compared, core, params, args.tile, executor))
            worker_peaks = client.run(_worker_peak_mb)
        difference = np.nanmax(np.abs(on_dask.attrs["distance"] - whole.attrs["distance"]))
        rows.append([f"tiles, LocalCluster of {workers}", str(workers), f"{seconds:.2f}", f"{len(core) / seconds:,.0f}",
                     f"{peak:.0f}", ", ".join(f"{value:.0f}" for value in worker_peaks.values()), f"{difference:.1e}"])
    core_xy = core.xyz_relative_to(reference.origin)[:, :2]
    tiles = sum(1 for _ in TileGrid.covering(core_xy, args.tile, m3c2_halo(params)).partition(core_xy))
    table(f"M3C2 of the 1 km IGN tile's two random halves (derived epochs: {len(reference):,} and {len(compared):,} "
          f"real points, {len(core):,} core points), {tiles} tiles of {args.tile:g} m with a {m3c2_halo(params):.1f} m "
          f"halo; best of {args.repeat}",
          ["run", "processes", "s", "core points/s", "peak RSS here MB", "peak RSS per worker MB",
           "max |Δ distance| m"], rows)


if __name__ == "__main__":
    main()
