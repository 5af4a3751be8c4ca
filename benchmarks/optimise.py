"""Splat optimisation on the two sample flights with posed frames: steps/s, wall time and the
held-out PSNR / SSIM it reaches, against the method's init-only render.

Each flight runs as the pipeline runs it: its images through structure from motion
(``read_sensor_clouds``, the manifest's settings), splats from the reconstructed cloud
(``[splats]``), frames of the georeferenced model at ``[splats_optimised] max_width``, every 8th
held out, optimisation with the manifest's ``[splats_optimised]`` budgets (``--steps`` overrides
them and lifts the time bound; ``--set NAME=VALUE`` any other field). Real data only: lund's 29 photos and thermal-m2ea's 17 radiometric
frames (°C). The SfM is outside the timed region. Usage:
``python benchmarks/optimise.py [--flight lund|thermal-m2ea] [--steps N] [--set NAME=VALUE]...``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.run import table  # noqa: E402
from gaussianfusion_core.flight import load_manifest  # noqa: E402
from gaussianfusion_core.integrate import read_sensor_clouds  # noqa: E402
from gaussianfusion_core.splat.frames import colmap_model_from_files  # noqa: E402
from gaussianfusion_core.splat.initialise import splats_from_cloud  # noqa: E402
from gaussianfusion_core.splat.optimise import held_out_scores, optimise, posed_split  # noqa: E402

FLIGHTS = ("lund", "thermal-m2ea")


def run(flight: str, steps: int | None, overrides: dict | None = None) -> dict:
    manifest = load_manifest(REPO / "fixtures" / "flights" / flight)
    settings = manifest.params("sensor_clouds")
    sensors = read_sensor_clouds(manifest, settings)
    modality = next(iter(sensors.models))
    params = manifest.params("splats_optimised")
    if steps is not None:
        params = replace(params, steps=steps, seconds=0.0)
    params = replace(params, **(overrides or {}))
    initial = splats_from_cloud(sensors.clouds[modality], manifest.params("splats"))
    spec = manifest.inputs[modality]
    training, held_out, values = posed_split(colmap_model_from_files(sensors.models[modality]), spec.images,
                                             initial, params, settings.thermal, spec.scale, spec.offset)
    started = time.perf_counter()
    result = optimise(initial, training, params, values)
    wall = time.perf_counter() - started
    rows = held_out_scores(initial, result.splats, held_out, values, training)
    mean = lambda key: float(np.mean([row[key] for row in rows]))  # noqa: E731
    return {"flight": flight, "frames": values.kind, "size": f"{training[0].camera.width} × {training[0].camera.height}",
            "training": len(training), "held_out": len(rows), "splats_before": len(initial),
            "splats_after": len(result.splats), "steps": result.steps, "ended_by": result.ended_by,
            "steps_per_second": result.steps_per_second, "wall_s": wall,
            "init_psnr_db": mean("init_psnr_db"), "optimised_psnr_db": mean("optimised_psnr_db"),
            "init_ssim": mean("init_ssim"), "optimised_ssim": mean("optimised_ssim"), "per_frame": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flight", choices=FLIGHTS, action="append")
    parser.add_argument("--steps", type=int)
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="override an OptimiseParams field (a number), e.g. --set colour_lr=0.01")
    args = parser.parse_args()
    overrides = {name: (int if value.isdigit() else float)(value)
                 for name, value in (item.split("=", 1) for item in args.set)}
    results = [run(flight, args.steps, overrides) for flight in args.flight or FLIGHTS]
    table("splat optimisation, held-out frames (every 8th), 2 cores", [
        "flight", "frames", "px", "train / held out", "splats", "steps (ended by)", "steps/s", "wall s",
        "PSNR init → optimised dB", "SSIM init → optimised"],
        [[r["flight"], r["frames"], r["size"], f"{r['training']} / {r['held_out']}",
          f"{r['splats_before']:,} → {r['splats_after']:,}", f"{r['steps']} ({r['ended_by']})",
          f"{r['steps_per_second']:.2f}", f"{r['wall_s']:.1f}",
          f"{r['init_psnr_db']:.2f} → {r['optimised_psnr_db']:.2f} ({r['optimised_psnr_db'] - r['init_psnr_db']:+.2f})",
          f"{r['init_ssim']:.3f} → {r['optimised_ssim']:.3f}"] for r in results])
    print(json.dumps(results, indent=2, default=float))


if __name__ == "__main__":
    main()
