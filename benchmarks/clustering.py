"""Clustering benchmarks, each in the same run as its peer.

1. Descriptors on 1,000,000 real points (the IGN tiles replicated with 1 cm jitter, as in
   ``benchmarks/run.py``): ``geometric_descriptors`` (k-NN at k = 60, pgeof at k = 10/30/60, the
   derived features, density, height above ground, relative height) against calling pgeof
   directly (``knn_search`` + ``compute_features_multiscale``, the same k-NN and scales).
2. A whole ``clusters`` step on the same 1M points, in a fresh child process: geometric embedding +
   HDBSCAN fitted on the 50k sample + assignment of every point + spatial vote; seconds, peak RSS.
3. Every encoder × clusterer on each IGN tile (seed 42, automatic K / eps): ARI and mIoU against the
   ASPRS classes (1, 7, 18 and 64+ not scored).

Usage: ``python benchmarks/clustering.py [--skip-tiles]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.run import JITTERED, million_point_cloud, table  # noqa: E402

CHILD = r"""
import json, sys, time
sys.path.insert(0, {repo!r})
from benchmarks.run import million_point_cloud
from gaussianfusion_assets.measure import measured
from gaussianfusion_core.cluster import ClusterParams, cluster
from gaussianfusion_core.features import embed
cloud = million_point_cloud(1)
with measured() as cost:
    started = time.perf_counter()
    embedding = embed(cloud, "geometric")
    described = time.perf_counter() - started
    clustering = cluster(embedding.values, cloud.xyz, ClusterParams(method="hdbscan"))
print(json.dumps({{"points": len(cloud), "descriptors_s": described, "seconds": cost["seconds"],
                   "peak_mb": cost["peak_ram_mb"], "clusters": clustering.clusters,
                   "noise": clustering.noise_percent}}))
"""


def descriptors_against_pgeof(cloud) -> None:
    import pgeof
    from gaussianfusion_core.features import DescriptorParams, geometric_descriptors

    def direct():
        xyz = (cloud.xyz - cloud.xyz.mean(axis=0)).astype(np.float32)
        index, _ = pgeof.knn_search(xyz, xyz, 60)
        offsets = np.arange(0, len(xyz) * 60 + 1, 60, dtype=np.uint32)
        return pgeof.compute_features_multiscale(xyz, index.ravel(), offsets, [10, 30, 60])

    rows = []
    timings = {}
    for name, function in (("pgeof directly (knn_search + multiscale features)", direct),
                           ("GaussianFusion geometric_descriptors", lambda: geometric_descriptors(cloud, DescriptorParams()))):
        started = time.perf_counter()
        function()
        timings[name] = time.perf_counter() - started
    peer = timings["pgeof directly (knn_search + multiscale features)"]
    for name, seconds in timings.items():
        rows.append([name, f"{seconds:.2f}", f"{len(cloud) / seconds / 1000:.0f}k", f"{seconds / peer:.2f}×"])
    table(f"descriptors on {len(cloud):,} points ({JITTERED}; k = 10/30/60, 2 cores)",
          ["implementation", "seconds", "points/s", "vs pgeof"], rows)


def whole_clusters_step() -> None:
    output = subprocess.run([sys.executable, "-c", CHILD.format(repo=str(REPO))], capture_output=True, text=True,
                            check=True).stdout
    report = json.loads(output.strip().splitlines()[-1])
    table(f"clusters step on 1M points ({JITTERED}): geometric embedding + HDBSCAN on a 50k sample + "
          "assignment + vote",
          ["points", "descriptors s", "total s", "peak RSS MB", "clusters", "noise %"],
          [[f"{report['points']:,}", f"{report['descriptors_s']:.1f}", f"{report['seconds']:.1f}",
            f"{report['peak_mb']:.0f}", report["clusters"], f"{report['noise']:.1f}"]])


def tiles_table() -> None:
    from gaussianfusion_core.cluster import CLUSTERERS, ClusterParams, cluster, external_metrics
    from gaussianfusion_core.features import DESCRIPTORS, embed
    from gaussianfusion_core.io import read_cloud
    from tests.conftest import IGN_TILES

    rows = []
    for path in IGN_TILES:
        tile = read_cloud(path)
        for encoder in DESCRIPTORS:
            embedding = embed(tile, encoder)
            for method in CLUSTERERS:
                started = time.perf_counter()
                clustering = cluster(embedding.values, tile.xyz, ClusterParams(method=method))
                scores = external_metrics(clustering.labels, tile.attrs["classification"])
                rows.append([path.name[10:22], encoder, method, clustering.clusters, f"{clustering.noise_percent:.1f}",
                             f"{scores['ari']:.3f}", f"{scores['nmi']:.3f}", f"{scores['miou']:.3f}",
                             f"{scores['miou_majority']:.3f}", f"{time.perf_counter() - started:.1f}"])
    table("every encoder × clusterer on each IGN tile (seed 42; ARI, NMI, mIoU after Hungarian matching)",
          ["tile", "encoder", "clusterer", "clusters", "noise %", "ARI", "NMI", "mIoU", "mIoU majority", "seconds"],
          rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-tiles", action="store_true", help="leave out the per-tile table")
    args = parser.parse_args()
    descriptors_against_pgeof(million_point_cloud(1))
    whole_clusters_step()
    if not args.skip_tiles:
        tiles_table()


if __name__ == "__main__":
    main()
