"""Flights larger than memory, streamed: a LAZ mosaic of real tiles at 1M, 5M, 20M and 50M points
cut into tiles with halos (``io.las_tiles.tile_las``), every tile read back (``read_tile``), and
the geometric descriptors of every point computed tile by tile (``tiled_stages.embed_tiles``:
pgeof's features at k = 10/30/60 and the height above ground, standardised over the mosaic), the
outliers and normals tile by tile (``tiled_stages.prepare_tiles``: 8 and 20 neighbours), and
those descriptors clustered tile by tile (``tiled_stages.cluster_tiles``: k-means at the
clusterer's defaults, fitted on a 50,000-point sample, K chosen over 3–10, every point labelled and
voted over its 15 nearest), each stage in a fresh process: seconds, points/s and the peak RSS of every process it ran (the
stage's own and, for the descriptors on a Dask LocalCluster of 1 or 2 single-threaded workers
(``--dask-at``), its workers'); and, for contrast, the whole mosaic read at once (``read_las``) up
to ``--whole-up-to`` million points.

Data, derived and disclosed as such: a mosaic of real measurements. One unit is the shared 1 × 1 km
IGN LiDAR HD tile (289,055 points, decimated by IGN) with the four 50 m IGN fixture tiles
(262,813 points, as a 100 × 100 m block) beside it; units are laid side by side on a grid of
1.1 × 1 km cells (shifted by whole centimetres, so every coordinate stays a real one), as many as
the size needs, the last one cut short. Point format 6 (the 50 m tiles' RGB and NIR are left out:
the 1 km tile has none). The mosaic is built outside the timed stages and is not committed.
The halo (32 m by default) is as wide as the descriptors' ground reaches (a 30 m window on 1 m
cells, plus a cell).
Usage: ``python benchmarks/mosaic.py [--sizes 1 5 20 50] [--tile 250] [--halo 32] [--dask-at 5] [--folder DIR]``.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.run import SHARED, table  # noqa: E402

KILOMETRE = SHARED / "ign-lidarhd" / "test_semis_2023_0292_6833_LA93_IGN69.laz"
BLOCK = sorted((SHARED / "ign-lidarhd").glob("test_data_*_LA93_IGN69.laz"))
UNIT_STEP = (1100.0, 1000.0)   # m between units
SCALE = 0.01


def _unit_records():
    """The unit's point records in format 6, each with its displacement (m) inside the unit."""
    import laspy

    kilometre = laspy.read(KILOMETRE)
    parts = [(kilometre, (0.0, 0.0))]
    block_low = np.min([laspy.open(path).header.mins[:2] for path in BLOCK], axis=0)
    for path in BLOCK:
        tile = laspy.convert(laspy.read(path), point_format_id=6)
        # the block beside the kilometre: its lower-left corner at (1000, 450) m from the kilometre's
        shift = kilometre.header.mins[:2] + [1000.0, 450.0] - block_low
        parts.append((tile, tuple(np.round(shift, 2))))
    return kilometre.header, parts


def build_mosaic(path: Path, points: int) -> int:
    """Write a mosaic of ``points`` points (see the module's doc) to ``path``; returns its count."""
    import laspy

    source_header, parts = _unit_records()
    header = laspy.LasHeader(version="1.4", point_format=6)
    header.scales = np.full(3, SCALE)
    header.offsets = np.floor(source_header.offsets)
    header.vlrs.extend(vlr for vlr in source_header.vlrs)
    unit_points = sum(len(las.points) for las, _ in parts)
    units = math.ceil(points / unit_points)
    columns = math.ceil(math.sqrt(units))
    written = 0
    with laspy.open(path, mode="w", header=header, do_compress=True,
                    laz_backend=laspy.LazBackend.LazrsParallel) as writer:
        for unit in range(units):
            column, row = unit % columns, unit // columns
            for las, (dx, dy) in parts:
                if written >= points:
                    break
                record = laspy.ScaleAwarePointRecord(las.points.array.copy(), las.points.point_format,
                                                     header.scales, header.offsets)
                for name, axis, move in (("X", 0, dx + column * UNIT_STEP[0]), ("Y", 1, dy + row * UNIT_STEP[1]),
                                         ("Z", 2, 0.0)):
                    counts = (las.header.offsets[axis] + move - header.offsets[axis]) / SCALE
                    assert abs(counts - round(counts)) < 1e-6 and las.header.scales[axis] == SCALE
                    record.array[name] = las.points.array[name] + int(round(counts))
                take = min(len(record), points - written)
                writer.write_points(record[:take])
                written += take
    return written


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def stage(name: str, mosaic: Path, folder: Path, tile: float, halo: float) -> dict:
    """One stage, in this process (a fresh one): seconds and peak RSS (MB) of this process and of
    its largest child (Dask's workers)."""
    from gaussianfusion_core.io import read_cloud
    from gaussianfusion_core.io.las_tiles import load_tiled, read_tile, tile_las

    if name.startswith("descriptors"):
        return _descriptors(folder, int(name.split(" ")[-1]) if "dask" in name else 0)
    if name == "clusters":
        return _clusters(folder)
    if name == "prepare":
        return _prepare(folder)
    started = time.perf_counter()
    if name == "tile":
        tiled = tile_las(mosaic, folder, tile, halo)
        extra = {"tiles": len(tiled.tiles), "points_in_tiles": sum(entry.points for entry in tiled.tiles)}
    elif name == "read tiles":
        tiled = load_tiled(folder)
        extra = {"points_in_tiles": sum(len(read_tile(folder, tiled, entry.tile).cloud) for entry in tiled.tiles)}
    else:
        extra = {"points_in_tiles": len(read_cloud(mosaic))}
    return {"seconds": time.perf_counter() - started, "peak_rss_mb": _peak_mb(), **extra}


def _descriptors(folder: Path, dask_workers: int) -> dict:
    """The geometric embedding of every tile, here or on a LocalCluster of ``dask_workers``
    single-threaded worker processes (started before the timer)."""
    import shutil
    from contextlib import nullcontext

    from gaussianfusion_core.tiled_stages import embed_tiles

    out = folder.parent / f"{folder.name}_embedding"
    if dask_workers:
        from distributed import Client, LocalCluster

        cluster = LocalCluster(n_workers=dask_workers, threads_per_worker=1, processes=True,
                               dashboard_address=None, host="127.0.0.1")
        client = Client(cluster)
        context = client.get_executor(pure=False)
    else:
        cluster = client = None
        context = nullcontext(None)
    started = time.perf_counter()
    with context as executor:
        embedding = embed_tiles(folder, out, "geometric", executor=executor)
    seconds = time.perf_counter() - started
    if client is not None:
        client.close()
        cluster.close()
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return {"seconds": seconds, "peak_rss_mb": _peak_mb(), "children_peak_rss_mb": children,
            "points_in_tiles": embedding.points, "columns": len(embedding.names)}


def _prepare(folder: Path) -> dict:
    """The outliers and normals of every tile, in this process; the product is removed after."""
    import shutil

    from gaussianfusion_core.tiled_stages import prepare_tiles

    out = folder.parent / f"{folder.name}_prepared"
    started = time.perf_counter()
    prepared = prepare_tiles(folder, out)
    seconds = time.perf_counter() - started
    shutil.rmtree(out)
    return {"seconds": seconds, "peak_rss_mb": _peak_mb(), "points_in_tiles": prepared.points,
            "outliers": prepared.outliers}


def _clusters(folder: Path) -> dict:
    """k-means (the clusterer's defaults) of the embedding the descriptors stage left beside the
    tiles, tile by tile in this process; the embedding and the clusters are removed after."""
    import shutil

    from gaussianfusion_core.cluster import cluster_params
    from gaussianfusion_core.tiled_stages import cluster_tiles

    embedding, out = folder.parent / f"{folder.name}_embedding", folder.parent / f"{folder.name}_clusters"
    started = time.perf_counter()
    clustering = cluster_tiles(folder, embedding, out, cluster_params("kmeans"))
    seconds = time.perf_counter() - started
    shutil.rmtree(embedding)
    shutil.rmtree(out)
    return {"seconds": seconds, "peak_rss_mb": _peak_mb(), "points_in_tiles": clustering.points,
            "clusters": clustering.clusters}


def _in_fresh_process(name: str, mosaic: Path, folder: Path, tile: float, halo: float) -> dict:
    done = subprocess.run([sys.executable, __file__, "--stage", name, "--mosaic", str(mosaic), "--tiles", str(folder),
                           "--tile", str(tile), "--halo", str(halo)], capture_output=True, text=True, check=True)
    return json.loads(done.stdout.splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=float, nargs="+", default=[1, 5, 20, 50], help="million points")
    parser.add_argument("--tile", type=float, default=250.0, help="tile edge, m")
    parser.add_argument("--halo", type=float, default=32.0, help="halo width, m")
    parser.add_argument("--dask-at", type=float, nargs="*", default=[5], help="sizes (M) whose descriptors also "
                        "run on a LocalCluster of 1 and of 2 workers")
    parser.add_argument("--whole-up-to", type=float, default=20, help="read the whole mosaic up to this size (M)")
    parser.add_argument("--folder", type=Path, default=None, help="where the mosaics go (default: a temporary one)")
    parser.add_argument("--stage", choices=["tile", "read tiles", "whole", "descriptors", "descriptors dask 1",
                                            "descriptors dask 2", "clusters", "prepare"], help=argparse.SUPPRESS)
    parser.add_argument("--mosaic", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--tiles", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.stage:
        print(json.dumps(stage(args.stage, args.mosaic, args.tiles, args.tile, args.halo)))
        return
    folder = args.folder or Path(tempfile.mkdtemp(prefix="mosaic-"))
    folder.mkdir(parents=True, exist_ok=True)
    rows, first = [], {}
    for size in args.sizes:
        mosaic = folder / f"mosaic_{size:g}M.laz"
        started = time.perf_counter()
        points = build_mosaic(mosaic, int(size * 1_000_000))
        built = time.perf_counter() - started
        print(f"{points:,} points: mosaic built in {built:.1f} s ({mosaic.stat().st_size / 2**20:.0f} MB)", flush=True)
        stages = ["tile", "read tiles", "prepare", "descriptors"] + (["descriptors dask 1", "descriptors dask 2"]
                                                          if size in args.dask_at else []) \
            + ["clusters"] + (["whole"] if size <= args.whole_up_to else [])
        for name in stages:
            result = _in_fresh_process(name, mosaic, folder / f"tiles_{size:g}M", args.tile, args.halo)
            first.setdefault(name, (points, result["seconds"]))
            n0, t0 = first[name]
            growth = math.log(result["seconds"] / t0) / math.log(points / n0) if points != n0 else float("nan")
            workers = f" / {result['children_peak_rss_mb']:.0f}" if "dask" in name else ""
            rows.append({"points": f"{points:,}", "stage": name, "seconds": f"{result['seconds']:.1f}",
                         "points/s": f"{points / result['seconds']:,.0f}",
                         "peak RSS MB (stage / a worker)": f"{result['peak_rss_mb']:.0f}{workers}",
                         "tiles": result.get("tiles", ""), "time exponent vs first": f"{growth:.2f}"})
            print(rows[-1], flush=True)
        if not args.folder:
            mosaic.unlink()
    header = list(rows[0])
    table(f"streamed tiling of a mosaic of real tiles (derived), {args.tile:g} m tiles, {args.halo:g} m halos",
          header, [[row[column] for column in header] for row in rows])


if __name__ == "__main__":
    main()
