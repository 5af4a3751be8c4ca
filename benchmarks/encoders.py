"""Encoder benchmarks, each peer in the same run, on this machine's cores.

1. Tokenisation of 1,000,000 real points (the IGN tiles replicated with 1 cm jitter, as in
   ``benchmarks/run.py``): the method's FPS 1,024 centres + kNN 32 through ``fps_knn``, against
   calling ``fpsample`` and scipy's ``cKDTree`` directly (same calls, same threads); and the whole
   patch + group tokenisation of ``tokenise``. The method reported 2,340 s for its tokenisation.
2. Inference on 1M points per learned encoder, in a fresh child process each: weights trained on
   the IGN flight tile (120 steps), then every patch of the 1M points embedded; seconds, points/s
   and peak RSS (target ≥ 100k points/s, ≤ 4 GB).
3. On each of the four IGN tiles, every encoder trained (120 steps, seed 0, one set of
   hyper-parameters for all tiles) → every clusterer (seed 42, automatic K / eps, fitted on 20,000
   points as in the sample flights, every point assigned): ARI, NMI, mIoU,
   silhouette, Davies–Bouldin, the method's per-stage seconds (tokenisation, training, embedding,
   clustering), the linear-probe mIoU of the trained encoder against the same architecture
   untrained (spatially blocked folds, ASPRS 2–6), and the participation ratio of each embedding
   (how many directions its standardised columns spread over; training that collapses the
   embedding shows here).

4. Each clusterer on the IGN flight tile's 256-column ``pointnet`` embedding, fitted on the
   columns as they are and on their first 32 principal components (``reduce_dims``).

Usage: ``python benchmarks/encoders.py [--skip-million] [--skip-tiles] [--skip-reduction] [--tiles N] [--first-tile I]
[--clusterers kmeans,…] [--steps S]``;
``--csv FILE`` also writes the per-tile table.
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

#: Points each clusterer is fitted on, as in the sample flights' manifests (HDBSCAN on 50k points of
#: 128 dimensions takes minutes per row on 2 cores).
CLUSTER_SAMPLE = 20_000

CHILD = r"""
import json, sys, time
sys.path.insert(0, {repo!r})
from benchmarks.run import million_point_cloud
from gaussianfusion_assets.measure import measured
from gaussianfusion_core.encoders import encoder_params, get_encoder, training
from gaussianfusion_core.io import read_cloud
from tests.conftest import IGN_LAZ
spec = get_encoder({name!r})
trained = training.train(spec, encoder_params({name!r}, steps={steps}), read_cloud(IGN_LAZ))
cloud = million_point_cloud(1)
cloud = cloud.__class__(cloud.xyz, cloud.origin, cloud.crs,
                        {{k: v for k, v in cloud.attrs.items() if k in ("red", "green", "blue", "nir", "intensity")}})
with measured() as cost:
    started = time.perf_counter()
    tokens = training.tokens_for(cloud, trained.params)
    tokenised = time.perf_counter() - started
    values = training.embed_points(trained, cloud, tokens)
print(json.dumps({{"points": len(cloud), "dims": int(values.shape[1]), "tokenisation_s": tokenised,
                   "seconds": cost["seconds"], "peak_mb": cost["peak_ram_mb"],
                   "training_s": trained.card["seconds"]}}))
"""


def tokenisation(cloud) -> None:
    import fpsample
    from scipy.spatial import cKDTree

    from gaussianfusion_core.encoders.tokenise import fps_knn, tokenise

    xyz = cloud.xyz - cloud.xyz.mean(axis=0)
    points = np.ascontiguousarray(xyz, dtype=np.float32)

    def plain():
        centres = fpsample.bucket_fps_kdline_sampling(points, 1024, h=7)
        return cKDTree(xyz).query(xyz[centres], k=32, workers=-1)[1]

    rows, timings = [], {}
    for name, function in (("fpsample + cKDTree called directly", plain),
                           ("GaussianFusion fps_knn (1,024 × 32)", lambda: fps_knn(xyz, 1024, 32)),
                           ("GaussianFusion tokenise (patches 512, groups 32 × 32)",
                            lambda: tokenise(xyz, 512, 32, 32))):
        started = time.perf_counter()
        function()
        timings[name] = time.perf_counter() - started
    peer = timings["fpsample + cKDTree called directly"]
    for name, seconds in timings.items():
        rows.append([name, f"{seconds:.2f}", f"{seconds / peer:.2f}×", f"{2340 / seconds:,.0f}×"])
    table(f"tokenisation of {len(cloud):,} points ({JITTERED}; 2 cores)",
          ["implementation", "seconds", "vs direct calls", "faster than the method's 2,340 s"], rows)


def inference(steps: int) -> None:
    from gaussianfusion_core.encoders import LEARNED

    rows = []
    for name in LEARNED:
        output = subprocess.run([sys.executable, "-c", CHILD.format(repo=str(REPO), name=name, steps=steps)],
                                capture_output=True, text=True, check=True).stdout
        report = json.loads(output.strip().splitlines()[-1])
        rows.append([name, f"{report['points']:,}", report["dims"], f"{report['training_s']:.1f}",
                     f"{report['tokenisation_s']:.1f}", f"{report['seconds']:.1f}",
                     f"{report['points'] / report['seconds'] / 1000:.0f}k", f"{report['peak_mb']:.0f}"])
        print(rows[-1], flush=True)
    table(f"inference on 1M points ({JITTERED}; RGB + NIR + intensity inputs), "
          f"weights from {steps} steps on the IGN flight tile; 2 cores",
          ["encoder", "points", "dims", "training s (60,653 pts)", "tokenisation s", "tokenise + embed s",
           "points/s", "peak RSS MB"], rows)


def reduction(steps: int) -> None:
    """Each clusterer on the IGN flight tile's ``pointnet`` embedding (256 columns), fitted on the
    embedding as it is and on its first 32 principal components (``reduce_dims``): seconds, ARI, mIoU."""
    from gaussianfusion_core.cluster import CLUSTERERS, cluster_params, clustering_row
    from gaussianfusion_core.encoders import embed_cloud, encoder_params
    from gaussianfusion_core.io import read_cloud
    from tests.conftest import IGN_LAZ

    tile = read_cloud(IGN_LAZ)
    values = embed_cloud(tile, "pointnet", encoder_params("pointnet", steps=steps)).embedding.values
    rows = []
    for method in CLUSTERERS:
        for dims in (0, 32):
            started = time.perf_counter()
            _, row = clustering_row(values, tile.xyz, tile.attrs["classification"],
                                    [cluster_params(method, sample_size=CLUSTER_SAMPLE, reduce_dims=dims)])
            rows.append([method, dims or values.shape[1], f"{time.perf_counter() - started:.1f}", row["clusters"],
                         f"{row['ari']:.3f}", f"{row['miou']:.3f}"])
            print(rows[-1], flush=True)
    table(f"clusterers on the IGN flight tile's pointnet embedding ({values.shape[1]} columns, {steps} steps), "
          f"fitted on {CLUSTER_SAMPLE:,} points as they are and on 32 principal components; 2 cores",
          ["clusterer", "dims fitted", "seconds", "clusters", "ARI", "mIoU"], rows)


def participation_ratio(values: np.ndarray) -> float:
    """(Σλ)² / Σλ² of the eigenvalues λ of the z-scored columns' covariance: how many directions
    the embedding really spreads over (1 = collapsed onto one; at most its width)."""
    spread = values.std(axis=0)
    z = (values[:, spread > 0] - values[:, spread > 0].mean(axis=0)) / spread[spread > 0]
    eigenvalues = np.linalg.eigvalsh(np.cov(z[::4].T))
    return float(eigenvalues.sum() ** 2 / (eigenvalues ** 2).sum())


def tiles(count: int, steps: int, csv: Path | None, first: int = 0, clusterers: list[str] | None = None) -> None:
    import pandas as pd

    from gaussianfusion_core.cluster import CLUSTERERS, ClusterParams, clustering_row, stage_timings
    from gaussianfusion_core.encoders import ENCODERS, embed_cloud, encoder_params, training
    from gaussianfusion_core.encoders.probe import probe_miou
    from gaussianfusion_core.io import read_cloud
    from tests.conftest import IGN_TILES

    records = []
    for path in IGN_TILES[first:first + count]:
        tile = read_cloud(path)
        classes = tile.attrs["classification"]
        for name, spec in ENCODERS.items():
            params = encoder_params(name, steps=steps) if spec.learned else None
            run = embed_cloud(tile, name, params)
            probe = {"probe mIoU": probe_miou(run.embedding.values, tile.xyz, classes),
                     "participation": participation_ratio(run.embedding.values)}
            if spec.learned:
                untrained = embed_cloud(tile, name, trained=training.train(spec, params, tile, steps=0))
                probe["probe mIoU untrained"] = probe_miou(untrained.embedding.values, tile.xyz, classes)
                probe["participation untrained"] = participation_ratio(untrained.embedding.values)
                probe["loss first"], probe["loss last"] = run.trained.card["loss"][0], run.trained.card["loss"][-1]
            for method in clusterers or CLUSTERERS:
                started = time.perf_counter()
                _, row = clustering_row(run.embedding.values, tile.xyz, classes,
                                        [ClusterParams(method=method, sample_size=CLUSTER_SAMPLE)])
                seconds = time.perf_counter() - started
                records.append({"tile": path.name[10:22], "encoder": name, "clusterer": method, **row, **probe,
                                **stage_timings(run.seconds, seconds)})
                print(json.dumps(records[-1], default=float), flush=True)
    frame = pd.DataFrame(records)
    if csv:
        frame.to_csv(csv, index=False)
    columns = ["tile", "encoder", "clusterer", "clusters", "ari", "nmi", "miou", "silhouette", "davies_bouldin",
               "probe mIoU", "probe mIoU untrained", "participation", "participation untrained", "tokenisation s", "training s", "embedding s",
               "clustering s", "total s"]
    table(f"every encoder × clusterer on each IGN tile ({steps} training steps, seed 0; clusterers seed 42)",
          columns, [[f"{v:.3f}" if isinstance(v, float) else str(v) for v in row] for row in
                    frame[columns].itertuples(index=False)])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-million", action="store_true", help="leave out the 1M-point sections")
    parser.add_argument("--skip-tiles", action="store_true", help="leave out the per-tile table")
    parser.add_argument("--tiles", type=int, default=4, help="how many IGN tiles")
    parser.add_argument("--first-tile", type=int, default=0, help="index of the first tile (sorted by name)")
    parser.add_argument("--clusterers", help="comma-separated subset of the clusterers (default all)")
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument("--csv", type=Path)
    parser.add_argument("--skip-reduction", action="store_true",
                        help="leave out the clusterers with and without the PCA reduction")
    args = parser.parse_args()
    if not args.skip_million:
        tokenisation(million_point_cloud(1))
        inference(args.steps)
    if not args.skip_reduction:
        reduction(args.steps)
    if not args.skip_tiles:
        tiles(args.tiles, args.steps, args.csv, args.first_tile,
              args.clusterers.split(",") if args.clusterers else None)


if __name__ == "__main__":
    main()
