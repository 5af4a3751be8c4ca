"""Thermal structure from motion of the 33 real DJI M2EA frames: seconds per stage and the
acceptance figures (registered frames, reprojection error, GPS scale, temperatures across views).
Usage: ``python benchmarks/sfm.py``."""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.run import table  # noqa: E402
from gaussianfusion_core.sfm import reconstruct  # noqa: E402

FRAMES = REPO.parent / "shared" / "data" / "thermal-m2ea-seq"


def main() -> None:
    with tempfile.TemporaryDirectory() as work:
        result = reconstruct(FRAMES, Path(work))
    table("thermal SfM, 33 real frames (pycolmap, CPU, one thread per stage)", ["stage", "seconds"],
          [[stage, f"{seconds:.2f}"] for stage, seconds in result.seconds.items()])
    temperature = result.cloud.attrs["temperature"]
    table("reconstruction", ["registered", "points", "mean reprojection px", "scale / GPS baseline",
                             "GPS residual m (RMS)", "°C range of points", "median spread across views °C"],
          [[f"{result.registered}/{result.images}", f"{len(result.cloud):,}", f"{result.mean_reprojection_error:.3f}",
            f"{result.scale_ratio:.4f}", f"{result.gps_residual_m:.2f}",
            f"{np.nanmin(temperature):.2f}–{np.nanmax(temperature):.2f}", f"{result.temperature_spread_median:.2f}"]])


if __name__ == "__main__":
    main()
