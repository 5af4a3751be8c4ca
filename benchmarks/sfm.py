"""Structure from motion benchmarks on real images.

1. **Thermal**: the 33 real DJI M2EA frames — seconds per stage and the acceptance figures
   (registered frames, reprojection error, GPS scale, temperatures across views).
2. **RGB photos, ours against pycolmap's defaults in the same run**: the 29 lund photos through
   ``gaussianfusion_core.sfm.reconstruct`` (matching chosen from the set, relaxed mapping, every
   model kept) and through pycolmap's own defaults (SIFT, exhaustive matching, incremental
   mapping with default options) — both with one thread per stage (ours needs it to be
   reproducible; the peer gets the same), imports outside the timed region.

Usage: ``python benchmarks/sfm.py [--only thermal|lund]``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.run import table  # noqa: E402
from gaussianfusion_core.sfm import SFM_THREADS, reconstruct  # noqa: E402

FRAMES = REPO.parent / "shared" / "data" / "thermal-m2ea-seq"
PHOTOS = REPO / "fixtures" / "flights" / "lund" / "images"


def thermal() -> None:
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


def pycolmap_defaults(images: Path, work: Path) -> tuple[list[tuple[int, int]], float]:
    """pycolmap's defaults (threads set to ours): [(registered, points)] per model, seconds."""
    import pycolmap

    pycolmap.logging.minloglevel = 3
    started = time.perf_counter()
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = SFM_THREADS
    pycolmap.extract_features(work / "database.db", images, extraction_options=extraction, device=pycolmap.Device.cpu)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = SFM_THREADS
    pycolmap.match_exhaustive(work / "database.db", matching_options=matching, device=pycolmap.Device.cpu)
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = SFM_THREADS
    models = pycolmap.incremental_mapping(work / "database.db", images, work / "sparse", mapping)
    seconds = time.perf_counter() - started
    return [(int(m.num_reg_images()), int(m.num_points3D())) for m in models.values()], seconds


def lund() -> None:
    import pycolmap  # noqa: F401  (imported outside the timed region)

    rows = []
    with tempfile.TemporaryDirectory() as work:
        started = time.perf_counter()
        ours = reconstruct(PHOTOS, Path(work) / "ours")
        seconds = time.perf_counter() - started
        rows.append(["gaussianfusion (" + ours.matching["method"] + ", relaxed mapping)",
                     ", ".join(f"{m['registered']} / {m['points']}" for m in ours.models),
                     f"{ours.registered}/{ours.images}", f"{seconds:.1f}"])
        (Path(work) / "peer").mkdir()
        models, seconds = pycolmap_defaults(PHOTOS, Path(work) / "peer")
        best = max(models, default=(0, 0))
        rows.append(["pycolmap defaults (exhaustive)", ", ".join(f"{r} / {p}" for r, p in models) or "none",
                     f"{best[0]}/{ours.images}", f"{seconds:.1f}"])
        shutil.rmtree(Path(work) / "peer")
    table(f"RGB SfM, 29 real lund photos (1024 × 768), {SFM_THREADS} thread per stage, same run",
          ["pipeline", "models (registered / points)", "registered in the largest", "seconds"], rows)
    print(f"ours: {ours.message}; GPS residual {ours.gps_residual_m:.1f} m RMS (phone GPS, ≈ 10 m), "
          f"scale / GPS baseline {ours.scale_ratio:.3f}; stages {ours.seconds}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=("thermal", "lund"))
    args = parser.parse_args()
    if args.only in (None, "thermal"):
        thermal()
    if args.only in (None, "lund"):
        lund()


if __name__ == "__main__":
    main()
