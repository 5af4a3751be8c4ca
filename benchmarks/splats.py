"""Rasteriser benchmark: forward and backward seconds and peak RAM, per splat count and image size.

Splats are made from the four real IGN LiDAR HD tiles (``splats_from_cloud``, k = 20), replicated
with 1 cm Gaussian jitter to 1M points (``run.million_point_cloud``: derived data) and sampled
down (seeded) to 100k and 300k; coloured by height through ``inferno`` (the tiles carry no RGB).
The camera is the first oblique view (45° elevation, 60° field of view) around them. Backward is
the gradient of Σ image × w (w a fixed random image) with respect to means, log-scales,
quaternions, opacity logits and colours. Each case runs in its own process (peak RSS from
``getrusage``), the splats built and the compiled loops loaded (one render) before the timed
region (``make kernels`` compiles them once); best of ``--repeat``.

Peer in the same run: the compositing written out per pixel (``tests/test_splat.py``'s
reference, plain Python loops) on a small real scene (a 6 m crop of one tile, 40 × 30 px) against
our renderer on the same scene. gsplat's CUDA rasteriser runs only where a GPU is lent (none here).
Usage: ``python benchmarks/splats.py [--repeat N] [--sizes 100000,300000,1000000]``.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

IMAGES = ((640, 512), (1024, 768))


def _splats(count: int):
    from matplotlib import colormaps
    from run import million_point_cloud

    from gaussianfusion_core.cloud import PointCloud
    from gaussianfusion_core.splat.initialise import splats_from_cloud

    cloud = million_point_cloud(seed=0)
    if count < len(cloud):
        keep = np.sort(np.random.default_rng(0).choice(len(cloud), count, replace=False))
        cloud = PointCloud(cloud.xyz[keep], cloud.origin, cloud.crs, {})
    height = (cloud.xyz[:, 2] - cloud.xyz[:, 2].min()) / np.ptp(cloud.xyz[:, 2])
    rgb = colormaps["inferno"](height)[:, :3]
    cloud = PointCloud(cloud.xyz, cloud.origin, cloud.crs, {"red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2]})
    return splats_from_cloud(cloud)


def case(count: int, width: int, height: int, repeat: int) -> dict:
    import torch

    from gaussianfusion_core.splat.camera import oblique_views
    from gaussianfusion_core.splat.rasterise import gaussians_from_splats, render

    splats = _splats(count)
    camera = oblique_views(splats.centres, width=width, height=height)[0]
    base = gaussians_from_splats(splats, splats.colours())
    weights = torch.as_tensor(np.random.default_rng(1).normal(size=(height, width, 3)), dtype=torch.float32)
    forward, backward, pairs = [], [], 0
    with torch.no_grad():
        render(base, camera)                       # loads the compiled loops, outside the timed region
    for _ in range(repeat):
        leaves = {name: getattr(base, name).clone().requires_grad_(True)
                  for name in ("means", "log_scales", "quaternions", "opacity_logits", "colours")}
        started = time.perf_counter()
        with torch.no_grad():
            render(base, camera)
        forward.append(time.perf_counter() - started)
        out = render(base._replace(**leaves), camera)
        pairs = out.pairs
        loss = (out.image * weights).sum()
        started = time.perf_counter()
        loss.backward()
        backward.append(time.perf_counter() - started)
    return {"splats": len(splats), "width": width, "height": height, "pairs": pairs,
            "forward_s": min(forward), "backward_s": min(backward),
            "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20}


def reference_peer() -> dict:
    import torch
    from conftest import IGN_LAZ, IGN_RGB
    from test_splat import _crop, _per_pixel_reference

    from gaussianfusion_core.cloud import PointCloud
    from gaussianfusion_core.io import read_cloud
    from gaussianfusion_core.io.raster import read_raster
    from gaussianfusion_core.splat.camera import oblique_views
    from gaussianfusion_core.splat.initialise import splats_from_cloud
    from gaussianfusion_core.splat.rasterise import gaussians_from_splats, render
    from gaussianfusion_core.transfer import sample_raster

    cloud = read_cloud(IGN_LAZ)
    sample = sample_raster(cloud, read_raster(IGN_RGB), ["red", "green", "blue"])
    cloud = _crop(PointCloud(cloud.xyz, cloud.origin, cloud.crs, {**cloud.attrs, **sample.values}), 6.0)
    splats = splats_from_cloud(cloud)
    gaussians = gaussians_from_splats(splats, splats.colours(), dtype=torch.float64)
    camera = oblique_views(splats.centres, width=40, height=30)[2]
    render(gaussians, camera)                      # loads the compiled loops, outside the timed region
    started = time.perf_counter()
    ours = render(gaussians, camera).image.numpy()
    ours_s = time.perf_counter() - started
    started = time.perf_counter()
    theirs = _per_pixel_reference(gaussians, camera, "alpha")
    reference_s = time.perf_counter() - started
    return {"splats": len(splats), "pixels": 40 * 30, "ours_s": ours_s, "reference_s": reference_s,
            "max_difference": float(np.abs(ours - theirs).max())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--sizes", default="100000,300000,1000000")
    parser.add_argument("--case", nargs=3, type=int, metavar=("SPLATS", "WIDTH", "HEIGHT"), help=argparse.SUPPRESS)
    parser.add_argument("--peer", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.case:
        print(json.dumps(case(*args.case, args.repeat)))
        return
    if args.peer:
        print(json.dumps(reference_peer()))
        return
    print("splats from the real IGN tiles (1M: the tiles copied with 1 cm jitter, derived)")
    print("splats | image | pairs | forward s | backward s | backward / forward | peak RSS GB")
    for count in (int(size) for size in args.sizes.split(",")):
        for width, height in IMAGES:
            done = subprocess.run([sys.executable, __file__, "--case", str(count), str(width), str(height),
                                   "--repeat", str(args.repeat)], capture_output=True, text=True)
            if done.returncode:
                print(f"{count} | {width} × {height} | failed: {done.stderr.strip().splitlines()[-1]}")
                continue
            row = json.loads(done.stdout.strip().splitlines()[-1])
            print(f"{row['splats']:,} | {width} × {height} | {row['pairs']:,} | {row['forward_s']:.2f} | "
                  f"{row['backward_s']:.2f} | {row['backward_s'] / row['forward_s']:.1f} | {row['peak_rss_gb']:.2f}",
                  flush=True)
    done = subprocess.run([sys.executable, __file__, "--peer"], capture_output=True, text=True, check=True)
    peer = json.loads(done.stdout.strip().splitlines()[-1])
    print(f"\nper-pixel reference (plain loops), {peer['splats']} real splats, {peer['pixels']} px: "
          f"{peer['reference_s']:.2f} s; ours {peer['ours_s']:.3f} s "
          f"({peer['reference_s'] / peer['ours_s']:.0f}× faster), max |difference| {peer['max_difference']:.1e}")


if __name__ == "__main__":
    main()
