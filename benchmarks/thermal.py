"""DJI radiometry: seconds per 640 × 512 frame for each backend on the 33 real M2EA frames (2
cores, decoding only: file read, R-JPEG parse, measurement), and how far each backend is from DJI
Thermal SDK v1.7's own temperatures in ``shared/data/thermal-m2ea-seq/sdk-reference`` (six frames).

Backends: ``dji_thermal_cli`` (installed by ``make install-dji``), ``dji_sdk`` (only when
``DJI_THERMAL_SDK`` names a DJI Thermal SDK folder), ``approximate`` (the old formula, for the
record). Usage: ``python benchmarks/thermal.py [--repeat N]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.run import table  # noqa: E402
from gaussianfusion_core.thermal import ThermalParams, read_thermal  # noqa: E402
from gaussianfusion_core.thermal.dji import SDK_ENVIRONMENT  # noqa: E402

FRAMES = REPO.parent / "shared" / "data" / "thermal-m2ea-seq"


def backends() -> dict[str, ThermalParams]:
    chosen = {"dji_thermal_cli": ThermalParams(backend="dji_thermal_cli")}
    if os.environ.get(SDK_ENVIRONMENT):
        chosen["dji_sdk"] = ThermalParams(backend="dji_sdk")
    chosen["approximate"] = ThermalParams(approximate=True)
    return chosen


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3, help="passes over the 33 frames; the best is kept")
    args = parser.parse_args()
    paths = sorted(FRAMES.glob("*_T.JPG"))
    references = {p.name.replace(".celsius.npz", ".JPG"): np.load(p)["celsius"]
                  for p in sorted((FRAMES / "sdk-reference").glob("*.celsius.npz"))}
    rows = []
    for name, params in backends().items():
        read_thermal(paths[0], params=params)  # imports and tables outside the timed passes
        best = min(_timed_pass(paths, params) for _ in range(args.repeat))
        differences = [np.abs(read_thermal(FRAMES / frame, params=params).celsius - reference)
                       for frame, reference in references.items()]
        rows.append([name, f"{1000 * best / len(paths):.1f}", f"{len(paths) / best:.1f}",
                     f"{max(float(d.mean()) for d in differences):.4f}", f"{max(float(d.max()) for d in differences):.4f}"])
    table(f"DJI radiometry, {len(paths)} real M2EA 640 × 512 frames, best of {args.repeat} passes (2 cores)",
          ["backend", "ms / frame", "frames / s", "worst frame's mean |Δ| vs SDK °C", "max |Δ| vs SDK °C"], rows)


def _timed_pass(paths: list[Path], params: ThermalParams) -> float:
    started = time.perf_counter()
    for path in paths:
        read_thermal(path, params=params)
    return time.perf_counter() - started


if __name__ == "__main__":
    main()
