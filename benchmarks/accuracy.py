"""Held-out transfer accuracy on real attributes: hide 20 % of the points' values (``--seed``),
predict them from the other 80 %, report MAE — over all hidden points and over those whose
neighbourhood spans an attribute edge.

- IGN tile 77055_627760: orthophoto RGB and NIR sampled onto the LiDAR points (0–1). Edge: the
  8 nearest known points span more than ``COLOUR_EDGE`` in some band.
- Thermal cloud: the 33 real M2EA frames reconstructed by ``sfm`` (°C per point). Edge: the 8
  nearest known points span more than ``THERMAL_EDGE`` °C.

Usage: ``python benchmarks/accuracy.py [--skip-thermal] [--seed N]``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

COLOUR_EDGE, THERMAL_EDGE, HIDDEN_SHARE = 0.25, 6.0, 0.2
BANDS = ("red", "green", "blue", "nir")
#: (label, method, InterpolationParams keyword arguments)
SETTINGS = [
    ("nearest", "nearest", {}),
    ("gaussian f=0.4", "gaussian", {"sigma_factor": 0.4}),
    ("gaussian f=0.5 (default)", "gaussian", {}),
    ("gaussian f=0.7", "gaussian", {"sigma_factor": 0.7}),
    ("gaussian f=1.0", "gaussian", {"sigma_factor": 1.0}),
    ("gaussian k=16", "gaussian", {"k": 16}),
    ("gaussian mahalanobis", "gaussian", {"metric": "mahalanobis"}),
    ("bilateral", "bilateral", {}),
    ("bilateral guide z", "bilateral", {"guide": "z"}),
]


def held_out(cloud, seed):
    hidden = np.random.default_rng(seed).random(len(cloud)) < HIDDEN_SHARE
    return cloud.select(~hidden), cloud.select(hidden)


def edge_mask(source, target, names, threshold, k=8):
    _, index = cKDTree(source.xyz).query(target.xyz, k=k, workers=-1)
    values = np.stack([np.asarray(source.attrs[n], float)[index] for n in names], axis=2)  # (n, k, c)
    return (values.max(axis=1) - values.min(axis=1)).max(axis=1) > threshold


def rows_for(source, target, names, edge, settings, extra=()):
    from gaussianfusion_core.transfer import InterpolationParams, interpolate

    truth = np.column_stack([target.attrs[n] for n in names])
    rows, nearest = [], None
    for label, method, params in [*settings, *extra]:
        result = interpolate(source, target, list(names), method, InterpolationParams(**params))
        error = np.abs(np.column_stack([result.values[n] for n in names]) - truth)
        mae, mae_edge = float(np.nanmean(error)), float(np.nanmean(error[edge]))
        if nearest is None:
            nearest = (mae, mae_edge)
        rows.append([label, f"{mae:.4f}", f"{100 * (1 - mae / nearest[0]):+.1f} %",
                     f"{mae_edge:.4f}", f"{100 * (1 - mae_edge / nearest[1]):+.1f} %"])
    return rows


def orthophoto_table(args):
    from benchmarks.run import table
    from gaussianfusion_core.integrate import colorize
    from gaussianfusion_core.io import read_cloud, read_raster
    from tests.conftest import IGN_IRC, IGN_LAZ, IGN_RGB

    tile = read_cloud(IGN_LAZ)
    tile, _ = colorize(tile, read_raster(IGN_RGB), ["red", "green", "blue"])
    tile, _ = colorize(tile, read_raster(IGN_IRC), ["nir", "", ""])
    source, target = held_out(tile, args.seed)
    edge = edge_mask(source, target, BANDS, COLOUR_EDGE)
    rows = rows_for(source, target, BANDS, edge, SETTINGS, [("bilateral guide intensity", "bilateral",
                                                            {"guide": "intensity"})])
    table(f"held-out orthophoto RGB + NIR on the IGN LiDAR ({len(target):,} hidden points, "
          f"{edge.sum():,} at colour edges), MAE in 0–1",
          ["method", "MAE", "vs nearest", "MAE at edges", "vs nearest at edges"], rows)


def thermal_table(args):
    from benchmarks.run import table
    from gaussianfusion_core.sfm import reconstruct
    from tests.conftest import shared_data

    with tempfile.TemporaryDirectory() as work:
        cloud = reconstruct(shared_data() / "thermal-m2ea-seq", Path(work)).cloud
    cloud = cloud.select(np.isfinite(cloud.attrs["temperature"]))
    source, target = held_out(cloud, args.seed)
    edge = edge_mask(source, target, ["temperature"], THERMAL_EDGE)
    rows = rows_for(source, target, ["temperature"], edge, SETTINGS)
    table(f"held-out °C on the 33-frame thermal SfM cloud ({len(target):,} hidden points, "
          f"{edge.sum():,} at thermal edges), MAE in °C",
          ["method", "MAE", "vs nearest", "MAE at edges", "vs nearest at edges"], rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-thermal", action="store_true", help="leave out the SfM of the 33 frames")
    parser.add_argument("--seed", type=int, default=0,
                        help="which points are hidden (0 reports; 1 is the validation split that chose f)")
    args = parser.parse_args()
    orthophoto_table(args)
    if not args.skip_thermal:
        thermal_table(args)


if __name__ == "__main__":
    main()
