"""Attribute transfer benchmark: 1M target points from 1M source points (k = 8), against peers.

Both clouds are the four real IGN tiles replicated with 1 cm jitter (different seeds, see
``benchmarks/run.py``): derived data, 262k real points each copied about four times. The
transferred attribute is the real LiDAR intensity. Ours (``interpolate``: nearest, adaptive
Gaussian, bilateral) runs beside two peers of the same algorithm families, written plainly:
CloudCompare's "interpolate scalar fields" (nearest neighbour, or a Gaussian-weighted mean of the
k nearest with one σ for the cloud) on SciPy's multi-threaded KD-tree, and the same two on
Open3D's tensor nearest-neighbour search. Every method runs in a fresh child process (so its peak
resident memory is its own: the interpreter, the imports and both clouds) on all cores, with the
imports and the clouds made before the timer starts. Usage: ``python benchmarks/transfer.py``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, resource, sys, time
sys.path.insert(0, {repo!r})
import numpy as np
from benchmarks.run import million_point_cloud
from gaussianfusion_core.transfer import interpolate
source = million_point_cloud(1)
target = million_point_cloud(2).without_attrs("intensity")
source = source.with_attrs(intensity=source.attrs["intensity"].astype(np.float32))
from benchmarks.transfer import PEERS
run = PEERS.get({method!r})
import scipy.spatial, open3d  # imports outside the timed region
started = time.perf_counter()
if run is None:
    values = interpolate(source, target, ["intensity"], {method!r}).values["intensity"]
else:
    values = run(source.xyz_relative_to(target.origin), source.attrs["intensity"], target.xyz)
seconds = time.perf_counter() - started
print(json.dumps({{"seconds": seconds, "points": len(target),
                   "assigned": float(np.isfinite(values).mean()),
                   "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}}))
"""
K = 8
#: CloudCompare's Gaussian interpolation takes one σ for the whole cloud; here the median distance
#: to the k-th neighbour of a 10,000-point sample of the targets, computed inside the timed region.
SIGMA_SAMPLE = 10_000


def _gaussian_mean(distances, index, values, sigma):
    weights = np.exp(-(distances / sigma) ** 2)
    return (weights * values[index]).sum(axis=1) / weights.sum(axis=1)


def scipy_nearest(source_xyz, values, target_xyz):
    from scipy.spatial import cKDTree

    _, index = cKDTree(source_xyz).query(target_xyz, k=1, workers=-1)
    return values[index]


def scipy_gaussian(source_xyz, values, target_xyz):
    from scipy.spatial import cKDTree

    distances, index = cKDTree(source_xyz).query(target_xyz, k=K, workers=-1)
    sigma = np.median(distances[:: max(1, len(target_xyz) // SIGMA_SAMPLE), -1])
    return _gaussian_mean(distances, index, values.astype(np.float64), sigma)


def _open3d_knn(source_xyz, target_xyz, k):
    import open3d as o3d

    search = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(source_xyz))
    search.knn_index()
    index, squared = search.knn_search(o3d.core.Tensor(target_xyz), k)
    return np.sqrt(squared.numpy()), index.numpy()


def open3d_nearest(source_xyz, values, target_xyz):
    _, index = _open3d_knn(source_xyz, target_xyz, 1)
    return values[index[:, 0]]


def open3d_gaussian(source_xyz, values, target_xyz):
    distances, index = _open3d_knn(source_xyz, target_xyz, K)
    sigma = np.median(distances[:: max(1, len(target_xyz) // SIGMA_SAMPLE), -1])
    return _gaussian_mean(distances, index, values.astype(np.float64), sigma)


#: Peer name → transfer(source_xyz (N, 3), values (N,), target_xyz (M, 3)) → (M,) values.
PEERS = {"SciPy kNN, nearest (CloudCompare-style)": scipy_nearest,
         "SciPy kNN, Gaussian k = 8, one σ (CloudCompare-style)": scipy_gaussian,
         "Open3D kNN, nearest": open3d_nearest,
         "Open3D kNN, Gaussian k = 8, one σ": open3d_gaussian}


def main() -> None:
    sys.path.insert(0, str(REPO))
    from benchmarks.run import JITTERED, table

    rows = []
    for method in ("nearest", "gaussian", "bilateral", *PEERS):
        output = subprocess.run([sys.executable, "-c", CHILD.format(repo=str(REPO), method=method)],
                                capture_output=True, text=True, check=True).stdout
        report = json.loads(output.strip().splitlines()[-1])
        rows.append([method, f"{report['points']:,}", f"{report['seconds']:.2f}", f"{report['peak_mb']:.0f}",
                     f"{report['assigned']:.3f}"])
    table(f"transfer: 1,000,000 target points from 1,000,000 source points ({JITTERED}), k = 8, every core",
          ["method", "targets", "seconds", "peak RSS MB (child)", "assigned share"], rows)


if __name__ == "__main__":
    main()
