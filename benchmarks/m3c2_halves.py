"""M3C2's false detections explained: two random halves of one real tile hold no true change,
yet a share of their defined core points is flagged significant. This compares that share with
what the level of detection itself gives two independent Gaussian samples of the same sizes.

For each real tile (the IGN fixture tile, 60,653 points, and the decimated 1 km tile of
../shared/data, 289,055 points), the points are split into two halves (seeded, as
``benchmarks/mosaic.py``'s derived epochs are), ``compare.m3c2`` of one half against the other at
the default scales (from the first half's spacing) and its default core points; then, for every
defined core point, the test ``|mean₂ − mean₁| > 1.96 √(σ₁²/n₁ + σ₂²/n₂)`` (σ the population
standard deviation, as M3C2 and CloudCompare compute it) is run on Gaussian samples of that core's
counts (``PREDICTION_DRAWS`` draws per pair of counts): no geometry, only the counts. Printed by
the smaller count: cores, observed and predicted share. Usage: ``python benchmarks/m3c2_halves.py``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.run import table  # noqa: E402

TILES = (REPO / "fixtures" / "flights" / "ign-77055-627760" / "test_data_77055_627760_LA93_IGN69.laz",
         REPO.parent / "shared" / "data" / "ign-lidarhd" / "test_semis_2023_0292_6833_LA93_IGN69.laz")
#: Gaussian draws per pair of counts in the prediction, and the smaller count's bins.
PREDICTION_DRAWS, BINS = 4000, ((2, 4), (4, 8), (8, 16), (16, 32), (32, None))


def predicted_false_rates(count1: np.ndarray, count2: np.ndarray, seed: int = 0) -> np.ndarray:
    """(N,): for each pair of counts, the share of pairs of independent standard Gaussian samples
    of those sizes whose mean difference exceeds 1.96 √(σ₁²/n₁ + σ₂²/n₂) (population σ)."""
    rng = np.random.default_rng(seed)
    pairs, inverse = np.unique(np.stack([count1, count2], axis=1), axis=0, return_inverse=True)
    rates = np.empty(len(pairs))
    for index, (first, second) in enumerate(pairs):      # a loop over distinct count pairs, not points
        x, y = rng.normal(size=(PREDICTION_DRAWS, first)), rng.normal(size=(PREDICTION_DRAWS, second))
        level = 1.96 * np.sqrt(x.var(axis=1) / first + y.var(axis=1) / second)
        rates[index] = float((np.abs(y.mean(axis=1) - x.mean(axis=1)) > level).mean())
    return rates[inverse.ravel()]


def halves_m3c2(path: Path, seed: int = 1):
    """M3C2 of one seeded random half of the tile at ``path`` against the other: the defined
    cores' (significant (N,) bool, count1, count2) and the tile's point count."""
    from gaussianfusion_core.compare import M3C2Params, SIGNIFICANT_UNDEFINED, default_core_points, m3c2
    from gaussianfusion_core.io import read_cloud
    from gaussianfusion_core.register import estimate_spacing

    cloud = read_cloud(path)
    first = np.random.default_rng(seed).random(len(cloud)) < 0.5
    previous, current = cloud.select(np.flatnonzero(first)), cloud.select(np.flatnonzero(~first))
    params = M3C2Params().resolved(estimate_spacing(previous))
    result = m3c2(previous, current, default_core_points(previous, params), params)
    defined = result.attrs["significant"] != SIGNIFICANT_UNDEFINED
    return (result.attrs["significant"][defined] == 1, result.attrs["count1"][defined].astype(np.int64),
            result.attrs["count2"][defined].astype(np.int64), len(cloud))


def main() -> None:
    for path in TILES:
        significant, count1, count2, points = halves_m3c2(path)
        predicted = predicted_false_rates(count1, count2)
        smaller = np.minimum(count1, count2)
        rows = [["all", f"{len(smaller):,}", f"{significant.mean():.2%}", f"{predicted.mean():.2%}"]]
        for low, high in BINS:
            chosen = (smaller >= low) & (smaller < (high or np.iinfo(np.int64).max))
            if chosen.any():
                rows.append([f"{low}–{high - 1}" if high else f"≥ {low}", f"{chosen.sum():,}",
                             f"{significant[chosen].mean():.2%}", f"{predicted[chosen].mean():.2%}"])
        table(f"M3C2 of two random halves of {path.name} ({points:,} real points, halves derived): "
              "significant share of defined cores", ["smaller count", "cores", "observed", "predicted"], rows)


if __name__ == "__main__":
    main()
