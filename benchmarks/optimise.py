"""Splat optimisation on the two sample flights with posed frames: steps/s, wall time and the
held-out PSNR / SSIM it reaches, against the method's init-only render.

Each flight runs as the pipeline runs it: its images through structure from motion
(``read_sensor_clouds``, the manifest's settings), splats from the reconstructed cloud
(``[splats]``), frames of the georeferenced model at ``[splats_optimised] max_width``, every 8th
held out, optimisation with the manifest's ``[splats_optimised]`` budgets (``--steps`` overrides
them and lifts the time bound; ``--set NAME=VALUE`` any other field). Real data only: lund's 29 photos and thermal-m2ea's 17 radiometric
frames (°C). The SfM is outside the timed region.

With ``--tile SIZE`` (m), the optimisation tile by tile (``splat.tiled_optimise``) beside the whole
one, in the same process on the same threads, frames and schedule (each tile runs the whole
schedule): the reconstructed cloud cut into SIZE m tiles (its halo as wide as the farthest point's
20th neighbour, so the tiled splats are the whole cloud's), its splats made tile by tile, both
optimisations start from those splats and are scored on the same held-out frames. Usage:
``python benchmarks/optimise.py [--flight lund|thermal-m2ea] [--steps N] [--set NAME=VALUE]... [--tile SIZE]``.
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


def reconstructed(flight: str, steps: int | None, overrides: dict | None):
    """The flight's manifest, its SfM settings and reconstruction (outside any timed region), the
    modality reconstructed and the optimisation's settings (``--steps`` lifting the time bound)."""
    manifest = load_manifest(REPO / "fixtures" / "flights" / flight)
    settings = manifest.params("sensor_clouds")
    sensors = read_sensor_clouds(manifest, settings)
    params = manifest.params("splats_optimised")
    if steps is not None:
        params = replace(params, steps=steps, seconds=0.0)
    return manifest, settings, sensors, next(iter(sensors.models)), replace(params, **(overrides or {}))


def run(flight: str, steps: int | None, overrides: dict | None = None) -> dict:
    manifest, settings, sensors, modality, params = reconstructed(flight, steps, overrides)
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


def run_tiled(flight: str, steps: int | None, overrides: dict | None, size: float) -> dict:
    """The whole optimisation and the tiled one from the same tiled splats (see the module)."""
    import tempfile

    from scipy.spatial import cKDTree

    from gaussianfusion_core.io import write_las
    from gaussianfusion_core.io.las_tiles import load_tiled, tile_las
    from gaussianfusion_core.splat.files import read_splats
    from gaussianfusion_core.splat.frames import image_reader
    from gaussianfusion_core.splat.optimise import FrameValues
    from gaussianfusion_core.splat.tiled import joined_splats, splat_tiles, splats_frame
    from gaussianfusion_core.splat.tiled_optimise import PosedImages, optimise_tiles, tiled_held_out_scores
    from gaussianfusion_core.tiled_stages import fuse_tiles

    manifest, settings, sensors, modality, params = reconstructed(flight, steps, overrides)
    cloud, spec = sensors.clouds[modality], manifest.inputs[modality]
    with tempfile.TemporaryDirectory() as scratch:
        root = Path(scratch)
        halo = float(cKDTree(cloud.xyz).query(cloud.xyz, k=21)[0][:, 20].max()) + 1.0
        write_las(cloud, root / "cloud.laz")
        tile_las(root / "cloud.laz", root / "tiles", size, halo)
        fuse_tiles(root / "tiles", root / "fused", [], "bilinear", cloud.crs)
        splat_tiles(root / "tiles", root / "fused", root / "splats", manifest.params("splats"))
        index = load_tiled(root / "splats")
        initial = joined_splats([read_splats(root / "splats" / entry.path) for entry in index.tiles],
                                np.concatenate([np.load(root / "splats" / entry.numbers_path) for entry in index.tiles]))
        origin, crs = splats_frame(root / "splats")
        posed = PosedImages(colmap_model_from_files(sensors.models[modality]),
                            image_reader(spec.images, settings.thermal, spec.scale, spec.offset)[1], origin, crs,
                            params.max_width)
        training_names, held_names = posed.split(params.holdout_every)
        training, held_out = list(posed.frames(training_names)), list(posed.frames(held_names))
        values = FrameValues.of(training)
        started = time.perf_counter()
        whole = optimise(initial, training, params, values)
        whole_wall = time.perf_counter() - started
        whole_rows = held_out_scores(initial, whole.splats, held_out, values, training)
        started = time.perf_counter()
        record = optimise_tiles(root / "splats", iter(training), root / "fitted", params)
        tiled_wall = time.perf_counter() - started
        tiled_rows = tiled_held_out_scores(root / "splats", root / "fitted", iter(held_out))
    mean = lambda rows, key: float(np.mean([row[key] for row in rows]))  # noqa: E731
    return {"flight": flight, "frames": values.kind, "tile_m": size, "halo_m": halo, "tiles": len(index.tiles),
            "training": len(training), "held_out": len(held_out), "steps": params.steps, "splats_before": len(initial),
            "whole": {"wall_s": whole_wall, "splats_after": len(whole.splats),
                      **{key: mean(whole_rows, key) for key in ("init_psnr_db", "optimised_psnr_db", "optimised_ssim")}},
            "tiled": {"wall_s": tiled_wall, "fit_s": sum(fit.seconds for fit in record.tiles), "splats_after": record.splats,
                      "block_splats": [fit.block_splats for fit in record.tiles],
                      "frames_per_tile": [fit.frames for fit in record.tiles],
                      **{key: mean(tiled_rows, key) for key in ("init_psnr_db", "optimised_psnr_db", "optimised_ssim")}}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flight", choices=FLIGHTS, action="append")
    parser.add_argument("--steps", type=int)
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="override an OptimiseParams field (a number), e.g. --set colour_lr=0.01")
    parser.add_argument("--tile", type=float, metavar="SIZE", help="also fit tile by tile in SIZE m tiles")
    args = parser.parse_args()
    overrides = {name: (int if value.isdigit() else float)(value)
                 for name, value in (item.split("=", 1) for item in args.set)}
    if args.tile:
        results = [run_tiled(flight, args.steps, overrides, args.tile) for flight in args.flight or FLIGHTS]
        table(f"splat optimisation whole and in {args.tile:g} m tiles, held-out frames (every 8th), 2 cores", [
            "flight", "frames", "tiles", "train / held out", "steps", "whole: splats, wall s, PSNR dB, SSIM",
            "tiled: splats, wall s, PSNR dB, SSIM", "init PSNR dB"],
            [[r["flight"], r["frames"], str(r["tiles"]), f"{r['training']} / {r['held_out']}", str(r["steps"]),
              *(f"{r[way]['splats_after']:,}, {r[way]['wall_s']:.1f}, {r[way]['optimised_psnr_db']:.2f}, "
                f"{r[way]['optimised_ssim']:.3f}" for way in ("whole", "tiled")),
              f"{r['whole']['init_psnr_db']:.2f}"] for r in results])
        print(json.dumps(results, indent=2, default=float))
        return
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
