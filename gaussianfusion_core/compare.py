"""Cloud-to-cloud geometry: how far apart two clouds are, in the first cloud's CRS units.

Every metric rests on nearest-neighbour distances found with a multi-threaded KD-tree, computed
on coordinates relative to the first cloud's origin so projected coordinates keep millimetres.
Directed metrics (RMSE, percentiles) run from cloud 1 to cloud 2; symmetric ones use both ways:

- RMSE: sqrt(mean(d₁₂²)), d₁₂ the distance of each cloud-1 point to its nearest cloud-2 point;
- Chamfer: (mean(d₁₂) + mean(d₂₁)) / 2, the mean nearest-neighbour distance in both directions;
- Hausdorff: max(max(d₁₂), max(d₂₁));
- F-score at threshold t: precision = share of d₁₂ ≤ t, recall = share of d₂₁ ≤ t, F = 2PR/(P+R).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Mapping, Sequence

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from gaussianfusion_core.cloud import PointCloud, in_common_crs
from gaussianfusion_core.errors import InputError

PERCENTILES = (50, 90, 95, 99)
DEFAULT_FSCORE_THRESHOLD = 0.05
BATCH_COLUMNS = ["cloud 1", "cloud 2", "RMSE", "Chamfer", "Hausdorff", "points"]


@dataclass(frozen=True)
class CloudComparison:
    """One row of metrics between two clouds (distances in CRS units, shares in 0–1)."""

    rmse: float
    chamfer: float
    hausdorff: float
    p50: float
    p90: float
    p95: float
    p99: float
    precision: float
    recall: float
    fscore: float
    threshold: float
    points_1: int
    points_2: int

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)


class IndexedCloud:
    """A cloud with its KD-tree, built once and queried from any other cloud."""

    def __init__(self, cloud: PointCloud):
        if not len(cloud):
            raise InputError(None, "cannot compare an empty cloud")
        self.cloud = cloud
        self.tree = cKDTree(cloud.xyz, balanced_tree=False, compact_nodes=False)

    def distances_from(self, other: PointCloud) -> np.ndarray:
        """Distance (M,) from each point of ``other`` to its nearest point of this cloud."""
        other = in_common_crs(self.cloud, other)
        distances, _ = self.tree.query(other.xyz_relative_to(self.cloud.origin), k=1, workers=-1)
        return distances


def nearest_distances(source: PointCloud, target: PointCloud) -> np.ndarray:
    """Distance (N,) from each source point to its nearest target point."""
    return IndexedCloud(target).distances_from(source)


def compare_indexed(
    first: IndexedCloud, second: IndexedCloud, threshold: float = DEFAULT_FSCORE_THRESHOLD
) -> CloudComparison:
    """The metric row between two already indexed clouds."""
    if not threshold > 0:
        raise InputError(None, f"the F-score threshold must be positive, got {threshold}")
    forward = second.distances_from(first.cloud)
    backward = first.distances_from(second.cloud)
    precision = float(np.mean(forward <= threshold))
    recall = float(np.mean(backward <= threshold))
    fscore = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    percentiles = np.percentile(forward, PERCENTILES)
    return CloudComparison(
        rmse=float(np.sqrt(np.mean(forward**2))),
        chamfer=float((forward.mean() + backward.mean()) / 2),
        hausdorff=float(max(forward.max(), backward.max())),
        p50=float(percentiles[0]), p90=float(percentiles[1]),
        p95=float(percentiles[2]), p99=float(percentiles[3]),
        precision=precision, recall=recall, fscore=float(fscore), threshold=float(threshold),
        points_1=len(first.cloud), points_2=len(second.cloud),
    )


def compare_clouds(
    cloud_1: PointCloud, cloud_2: PointCloud, threshold: float = DEFAULT_FSCORE_THRESHOLD
) -> CloudComparison:
    """All metrics between two clouds; cloud 2 is reprojected into cloud 1's CRS if they differ."""
    return compare_indexed(IndexedCloud(cloud_1), IndexedCloud(cloud_2), threshold)


def batch_table(
    clouds: Mapping[str, PointCloud],
    pairs: Sequence[tuple[str, str]],
    threshold: float = DEFAULT_FSCORE_THRESHOLD,
) -> pd.DataFrame:
    """The "cloud 1 vs cloud 2" table: one row per named pair, each cloud indexed only once.

    Columns: cloud 1, cloud 2, RMSE, Chamfer, Hausdorff, points (cloud 1's), then points 2,
    the percentiles of d₁₂, precision, recall and F-score.
    """
    indexed: dict[str, IndexedCloud] = {}
    rows = []
    for name_1, name_2 in pairs:
        for name in (name_1, name_2):
            if name not in indexed:
                indexed[name] = IndexedCloud(clouds[name])
        row = compare_indexed(indexed[name_1], indexed[name_2], threshold)
        rows.append({
            "cloud 1": name_1, "cloud 2": name_2, "RMSE": row.rmse, "Chamfer": row.chamfer,
            "Hausdorff": row.hausdorff, "points": row.points_1, "points 2": row.points_2,
            "p50": row.p50, "p90": row.p90, "p95": row.p95, "p99": row.p99,
            "precision": row.precision, "recall": row.recall, "F-score": row.fscore,
            "threshold": row.threshold,
        })
    return pd.DataFrame(rows)
