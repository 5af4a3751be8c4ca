"""Flights larger than memory, streamed: a LAZ mosaic of real tiles at 1M, 5M, 20M and 50M points
cut into tiles with halos (``io.las_tiles.tile_las``), every tile read back (``read_tile``), and
the geometric descriptors of every point computed tile by tile (``tiled_stages.embed_tiles``:
pgeof's features at k = 10/30/60 and the height above ground, standardised over the mosaic), the
outliers and normals tile by tile (``tiled_stages.prepare_tiles``: 8 and 20 neighbours), the
fused cloud tile by tile (``tiled_stages.fuse_tiles``: the mosaic's RGB and infrared orthophotos
sampled bilinearly from each tile's window of them, PCA normals on 20 neighbours, a LAZ 1.4 per
tile, a virtual point cloud and one COPC file), those fused tiles written again as one COPC file,
timed alone (``copc``: ``io.copc.write_copc``), its Gaussian splats tile by tile (``splat.tiled.splat_tiles``: a
3DGS PLY per tile, RGB, the defaults) and their orthomosaic window by window (``ortho``:
``splat.orthomosaic.render_orthomosaic`` at one pixel per splat on average, a GeoTIFF per window),
a learned encoder trained on a seeded sample of whole fused tiles and every point embedded on its
tile + halo (``train`` then ``learned``: ``tiled_encoders``, pointnet with 128-point patches, see
``ENCODER``), a second cloud registered onto the mosaic and fused tile by tile (``align`` then ``transfer``, below), and
those descriptors clustered tile by tile (``tiled_stages.cluster_tiles``: k-means at the
clusterer's defaults, fitted on a 50,000-point sample, K chosen over 3–10, every point labelled and
voted over its 15 nearest), again with the ``[clusters]`` seeds 42, 123 and 2025 in one
clustering (``seeds``: the ARI between them, as the ``tiled_clusters_*`` assets run it), that clustering scored (``scores``:
``tiled_evaluation.tiled_clustering_row``) and projected (``projections``: UMAP and t-SNE of a
1,000-point sample), the registered second cloud measured against the mosaic as given and
registered (``compare``: ``tiled_compare.tiled_metrics_table``), each stage in a fresh process:
seconds, points/s and the peak RSS of every process it ran (the
stage's own and, for a tiled stage also run on a Dask LocalCluster of 1 or 2 single-threaded
workers (``--dask-at`` sizes), its workers'); and, for contrast, the whole mosaic read at once
(``read_las``) up to ``--whole-up-to`` million points.

Data, derived and disclosed as such: a mosaic of real measurements. One unit is the shared 1 × 1 km
IGN LiDAR HD tile (289,055 points, decimated by IGN) with the four 50 m IGN fixture tiles
(262,813 points, as a 100 × 100 m block) beside it; units are laid side by side on a grid of
1.1 × 1 km cells (shifted by whole centimetres, so every coordinate stays a real one), as many as
the size needs, the last one cut short. Point format 6 (the 50 m tiles' RGB and NIR are left out:
the 1 km tile has none). The mosaic is built outside the timed stages and is not committed.
The orthophotos are the IGN fixture's RGB and IRC GeoTIFFs (0.2 m pixels over the 50 m tile
77055_627760) placed with that tile in every unit, as two GDAL VRTs (``<mosaic>_rgb.vrt``,
``<mosaic>_irc.vrt``, 255 no-data elsewhere): 11 % of the points lie under them (6 % at 1M).
The halo (32 m by default) is as wide as the descriptors' ground reaches (a 30 m window on 1 m
cells, plus a cell); the mosaic's sparsest points need 64 m for their 20 and 60 nearest
neighbours (``--halo 64``), or the stages over them stop in one line.
The second cloud, derived and disclosed as such (``build_second_cloud``): a seeded half of the
mosaic's points (real positions) moved by a known rigid motion (0.5° about z around the mosaic's
centre, then (2, −1.5, 0.5) m; re-quantised to the file's centimetre) and carrying the LiDAR's
intensity in a ``temperature`` field — a stand-in for °C, since no real thermal data covers the
mosaic: its values only feed the timing. ``align``: that cloud cut into tiles and registered
onto the mosaic on 200,000-point seeded samples of each (``tiled_transfer.align_cloud_tiles``;
coarse from two anchor pairs, since FPFH features match in every copied unit alike), with the
registration's worst displacement from the known motion over the mosaic's corners;
``transfer``: the fused cloud with that cloud's "temperature" and τ moved onto every LiDAR point
(``tiled_transfer.placed_clouds`` + ``fuse_tiles``, with the two orthophotos as in ``fuse``);
``rgb-t``: RGB-T tile by tile, the second cloud its reference (the RGB being orthophotos), fused
on its own tiles and moved into the mosaic's frame, with each point's residual (``compare`` also
keeps a 200,000-point sample of the registered cloud with its residuals, as the asset does).
The two epochs of ``change``, derived and disclosed as such (``build_epoch_halves``): the mosaic's
points split at random (seeded) into two halves, their records as they are, the first half the
previous epoch and the second the current one: real positions with no true change between them, so
the distances measure the halves' sampling and the significant ones are false detections.
``change``: both halves cut into tiles (the previous one with the halo, the current one without),
then M3C2 of the current against the previous at the previous one's voxels of the cylinder radius,
the scales from its spacing (``tiled_change.change_tiles``); its seconds are the M3C2's alone.
Usage: ``python benchmarks/mosaic.py [--sizes 1 5 20 50] [--tile 250] [--halo 32] [--dask-at 5] [--folder DIR]
[--stages tile fuse ...]``.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.run import SHARED, table  # noqa: E402

KILOMETRE = SHARED / "ign-lidarhd" / "test_semis_2023_0292_6833_LA93_IGN69.laz"
BLOCK = sorted((SHARED / "ign-lidarhd").glob("test_data_*_LA93_IGN69.laz"))
#: The orthophotos of one 50 m tile of the block (its file, its bands), and that tile.
ORTHOPHOTOS = {"rgb": ("test_data_rgb.tif", ("red", "green", "blue")), "irc": ("test_data_irc.tif", ("nir", "", ""))}
ORTHOPHOTO_TILE = SHARED / "ign-lidarhd" / "test_data_77055_627760_LA93_IGN69.laz"
STAGES = ("tile", "read tiles", "prepare", "fuse", "copc", "splats", "ortho", "train", "learned", "align", "compare",
          "transfer", "rgb-t", "descriptors", "clusters", "seeds", "scores", "projections", "change", "whole")
#: The learned encoder of the ``train`` and ``learned`` stages: patches of 128 points (the mosaic's
#: decimated kilometre holds 0.29 points/m², so 512-point patches reach past any useful halo), the
#: rest at its defaults, trained on the tiled groups' default sample.
ENCODER, PATCH_POINTS, TRAINING_SAMPLE = "pointnet", 128, 500_000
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
    block_shift = dict(zip(BLOCK, (shift for _, shift in parts[1:])))[ORTHOPHOTO_TILE]
    for name in ORTHOPHOTOS:
        _orthophoto_vrt(orthophoto_path(path, name), ORTHOPHOTOS[name][0], block_shift, units, columns)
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


def orthophoto_path(mosaic: Path, name: str) -> Path:
    """The mosaic's orthophoto ``name`` (``ORTHOPHOTOS``), a VRT beside it."""
    return mosaic.with_name(f"{mosaic.stem}_{name}.vrt")


def _orthophoto_vrt(path: Path, file_name: str, shift: tuple[float, float], units: int, columns: int) -> None:
    """A GDAL VRT placing the fixture orthophoto ``file_name`` under its tile in each of ``units``
    units (``columns`` to a row of the mosaic's grid), 255 (its no-data) elsewhere."""
    import rasterio

    source = SHARED / "ign-lidarhd" / file_name
    with rasterio.open(source) as dataset:
        width, height, pixel = dataset.width, dataset.height, dataset.res[0]
        left, top, count, dtype = dataset.bounds.left, dataset.bounds.top, dataset.count, dataset.dtypes[0]
    step = [round(metres / 0.2) for metres in UNIT_STEP]   # whole pixels between units
    rows = math.ceil(units / columns)
    origin = (float(left + shift[0]), float(top + shift[1] + (rows - 1) * UNIT_STEP[1]))
    placed = [(unit % columns * step[0], (rows - 1 - unit // columns) * step[1]) for unit in range(units)]
    bands = "".join(
        f'<VRTRasterBand dataType="{"Byte" if dtype == "uint8" else dtype}" band="{band}"><NoDataValue>255</NoDataValue>'
        + "".join(f'<SimpleSource><SourceFilename relativeToVRT="0">{source}</SourceFilename>'
                  f'<SourceBand>{band}</SourceBand><SrcRect xOff="0" yOff="0" xSize="{width}" ySize="{height}"/>'
                  f'<DstRect xOff="{x}" yOff="{y}" xSize="{width}" ySize="{height}"/></SimpleSource>'
                  for x, y in placed) + "</VRTRasterBand>" for band in range(1, count + 1))
    path.write_text(f'<VRTDataset rasterXSize="{columns * step[0]}" rasterYSize="{rows * step[1]}">'
                    f"<GeoTransform>{origin[0]!r}, {pixel!r}, 0.0, {origin[1]!r}, 0.0, {-pixel!r}</GeoTransform>"
                    f"{bands}</VRTDataset>")


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def stage(name: str, mosaic: Path, folder: Path, tile: float, halo: float) -> dict:
    """One stage, in this process (a fresh one): seconds and peak RSS (MB) of this process and of
    its largest child (Dask's workers). ``<stage> dask <n>``: a tiled stage on a Dask LocalCluster
    of n single-threaded worker processes, started before the timer."""
    from gaussianfusion_core.io import read_cloud
    from gaussianfusion_core.io.las_tiles import load_tiled, read_tile, tile_las

    base, _, workers = name.partition(" dask ")
    if base in TILED_STAGES:
        with _executor(int(workers or 0)) as executor:
            result = TILED_STAGES[base](mosaic, folder, executor)
        if workers:
            result["children_peak_rss_mb"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        return result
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


@contextmanager
def _executor(dask_workers: int):
    """An executor on a new Dask LocalCluster of ``dask_workers`` single-threaded worker
    processes, closed after; None (this process) for 0."""
    if not dask_workers:
        yield None
        return
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=dask_workers, threads_per_worker=1, processes=True, dashboard_address=None,
                      host="127.0.0.1") as cluster, Client(cluster) as client:
        executor = client.get_executor(pure=False)
        yield executor
        executor.shutdown(wait=True)


def _descriptors(mosaic: Path, folder: Path, executor) -> dict:
    """The geometric embedding of every tile, kept beside the tiles for the clusters stage."""
    from gaussianfusion_core.tiled_stages import embed_tiles

    started = time.perf_counter()
    embedding = embed_tiles(folder, _product(folder, "embedding"), "geometric", executor=executor)
    return {"seconds": time.perf_counter() - started, "peak_rss_mb": _peak_mb(), "points_in_tiles": embedding.points,
            "columns": len(embedding.names)}


def _prepare(mosaic: Path, folder: Path, executor) -> dict:
    """The outliers and normals of every tile; the product is removed after."""
    from gaussianfusion_core.tiled_stages import prepare_tiles

    out = _product(folder, "prepared")
    started = time.perf_counter()
    prepared = prepare_tiles(folder, out, executor=executor)
    seconds = time.perf_counter() - started
    shutil.rmtree(out)
    return {"seconds": seconds, "peak_rss_mb": _peak_mb(), "points_in_tiles": prepared.points,
            "outliers": prepared.outliers}


def _fuse(mosaic: Path, folder: Path, executor) -> dict:
    """The fused cloud of every tile with the mosaic's two orthophotos, kept beside the tiles for the
    splats stage."""
    from gaussianfusion_core.tiled_stages import fuse_tiles

    out = _product(folder, "fused")
    started = time.perf_counter()
    fusion = fuse_tiles(folder, out, _orthophoto_sources(mosaic), executor=executor)
    seconds = time.perf_counter() - started
    megabytes = sum(path.stat().st_size for path in out.iterdir()) / 2**20
    return {"seconds": seconds, "peak_rss_mb": _peak_mb(), "points_in_tiles": fusion.points,
            "coloured_points": fusion.known[0], "product_mb": megabytes}


def _copc(mosaic: Path, folder: Path, executor) -> dict:
    """The fused tiles the fuse stage left (its own COPC among them) written again as one COPC
    file, timed alone; removed after."""
    from gaussianfusion_core.io.copc import write_copc

    out = _product(folder, "copc.laz")
    started = time.perf_counter()
    made = write_copc(_product(folder, "fused"), out, executor=executor)
    seconds = time.perf_counter() - started
    megabytes = out.stat().st_size / 2**20
    out.unlink()
    return {"seconds": seconds, "peak_rss_mb": _peak_mb(), "points_in_tiles": made.points, "nodes": made.nodes,
            "depth": made.depth, "product_mb": megabytes}


def _splats(mosaic: Path, folder: Path, executor) -> dict:
    """The splats of the fused cloud the fuse stage left beside the tiles (RGB, the defaults), kept
    beside the tiles for the ortho stage."""
    from gaussianfusion_core.splat.tiled import splat_tiles

    out = _product(folder, "splats")
    started = time.perf_counter()
    made = splat_tiles(folder, _product(folder, "fused"), out, executor=executor)
    seconds = time.perf_counter() - started
    megabytes = sum(path.stat().st_size for path in out.iterdir()) / 2**20
    return {"seconds": seconds, "peak_rss_mb": _peak_mb(), "points_in_tiles": made.splats, "product_mb": megabytes}


def _ortho(mosaic: Path, folder: Path, executor) -> dict:
    """The orthomosaic of the splats the splats stage left (the default pixel: one per splat on
    average); removed after. The compositing loops are compiled (or loaded from numba's cache)
    before the clock starts, as an import would be."""
    from gaussianfusion_core.splat.composite import compile_kernels
    from gaussianfusion_core.splat.orthomosaic import render_orthomosaic

    compile_kernels()
    out = _product(folder, "ortho")
    started = time.perf_counter()
    made = render_orthomosaic(_product(folder, "splats"), out, executor=executor)
    seconds = time.perf_counter() - started
    megabytes = sum(path.stat().st_size for path in out.iterdir()) / 2**20
    shutil.rmtree(out)
    return {"seconds": seconds, "peak_rss_mb": _peak_mb(), "points_in_tiles": _tiled_points(folder),
            "product_mb": megabytes, "pixels": made.width * made.height, "covered_pixels": made.covered,
            "gsd_m": made.gsd, "windows": len(made.tiles)}


def second_cloud_path(mosaic: Path) -> Path:
    """The mosaic's derived second cloud (``build_second_cloud``), beside it."""
    return mosaic.with_name(f"{mosaic.stem}_second.laz")


def second_cloud_motion(mosaic: Path) -> np.ndarray:
    """The known motion (4 × 4, absolute) the second cloud was moved by: 0.5° about z around the
    mosaic's centre, then (2, −1.5, 0.5) m."""
    import laspy

    header = laspy.open(mosaic).header
    centre = (header.mins + header.maxs) / 2
    angle = np.radians(0.5)
    rotation = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    motion = np.eye(4)
    motion[:3, :3], motion[:3, 3] = rotation, centre - rotation @ centre + np.array([2.0, -1.5, 0.5])
    return motion


def build_second_cloud(mosaic: Path, seed: int = 0) -> int:
    """Write the mosaic's derived second cloud (see the module's doc), chunk by chunk; its count."""
    import laspy

    motion = second_cloud_motion(mosaic)
    rng = np.random.default_rng(seed)
    written = 0
    with laspy.open(mosaic) as reader:
        header = laspy.LasHeader(version="1.4", point_format=6)
        header.scales, header.offsets = reader.header.scales, reader.header.offsets
        header.vlrs.extend(vlr for vlr in reader.header.vlrs)
        header.add_extra_dim(laspy.ExtraBytesParams("temperature", np.float32))
        with laspy.open(second_cloud_path(mosaic), mode="w", header=header, do_compress=True,
                        laz_backend=laspy.LazBackend.LazrsParallel) as writer:
            for chunk in reader.chunk_iterator(1_000_000):
                kept = chunk[rng.random(len(chunk)) < 0.5]
                xyz = np.column_stack([kept.x, kept.y, kept.z]) @ motion[:3, :3].T + motion[:3, 3]
                points = laspy.ScaleAwarePointRecord.zeros(len(kept), header=header)
                points.x, points.y, points.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
                points.intensity = kept.intensity
                points.temperature = np.asarray(kept.intensity, dtype=np.float32)
                writer.write_points(points)
                written += len(kept)
    return written


def _align(mosaic: Path, folder: Path, executor) -> dict:
    """The second cloud tiled and registered onto the mosaic's tiles on 200,000-point samples; kept
    beside the tiles for the transfer stage. The coarse step is two anchor pairs (the mosaic's
    lower-left and upper-right corners and where the known motion puts them, as a surveyor's
    control points would give them): the mosaic's units are copies of one another, so FPFH
    features match in every unit alike. Its error: the largest distance, over the mosaic's
    eight corners, between where the registration and the known motion's inverse put them."""
    import laspy

    from gaussianfusion_core.flight import AlignedCloudsParams
    from gaussianfusion_core.tiled_transfer import align_cloud_tiles

    header = laspy.open(mosaic).header
    corners = np.array([[x, y, z, 1.0] for x in (header.mins[0], header.maxs[0]) for y in (header.mins[1], header.maxs[1])
                        for z in (header.mins[2], header.maxs[2])])
    motion = second_cloud_motion(mosaic)
    target = corners[[0, -1], :3]
    anchors = {"thermal": {"source": (target @ motion[:3, :3].T + motion[:3, 3]).tolist(), "target": target.tolist()}}
    started = time.perf_counter()
    alignment = align_cloud_tiles(folder, {"thermal": second_cloud_path(mosaic)}, _product(folder, "aligned"), 200_000,
                                  AlignedCloudsParams(anchors=anchors), executor=executor)["thermal"]
    seconds = time.perf_counter() - started
    truth = np.linalg.inv(motion)
    error = np.linalg.norm((corners @ alignment.transform.T - corners @ truth.T)[:, :3], axis=1).max()
    return {"seconds": seconds, "peak_rss_mb": _peak_mb(), "points_in_tiles": _tiled_points(folder),
            "verdict": alignment.registration["verdict"], "corner_error_m": float(error),
            "second_points": int(laspy.open(second_cloud_path(mosaic)).header.point_count)}


def epoch_half_path(mosaic: Path, epoch: str) -> Path:
    """The mosaic's derived ``previous`` or ``current`` epoch (``build_epoch_halves``), beside it."""
    return mosaic.with_name(f"{mosaic.stem}_{epoch}.laz")


def build_epoch_halves(mosaic: Path, seed: int = 1) -> tuple[int, int]:
    """Write the mosaic's two derived epochs (see the module's doc), chunk by chunk; their counts."""
    import laspy

    rng = np.random.default_rng(seed)
    with laspy.open(mosaic) as reader, \
            laspy.open(epoch_half_path(mosaic, "previous"), mode="w", header=reader.header, do_compress=True,
                       laz_backend=laspy.LazBackend.LazrsParallel) as previous, \
            laspy.open(epoch_half_path(mosaic, "current"), mode="w", header=reader.header, do_compress=True,
                       laz_backend=laspy.LazBackend.LazrsParallel) as current:
        counts = [0, 0]
        for chunk in reader.chunk_iterator(1_000_000):
            first = rng.random(len(chunk)) < 0.5
            previous.write_points(chunk[first])
            current.write_points(chunk[~first])
            counts[0], counts[1] = counts[0] + int(first.sum()), counts[1] + int((~first).sum())
    return counts[0], counts[1]


def _change(mosaic: Path, folder: Path, executor) -> dict:
    """The two derived epochs cut into tiles of the tiles' size (the previous with their halo),
    then M3C2 tile by tile at the defaults' scales; the products are removed after."""
    from gaussianfusion_core.compare import M3C2Params
    from gaussianfusion_core.io.las_tiles import load_tiled, tile_las
    from gaussianfusion_core.tiled_change import change_tiles

    grid = load_tiled(folder).grid
    previous, current, out = (_product(folder, name) for name in ("previous", "current", "change"))
    started = time.perf_counter()
    tile_las(epoch_half_path(mosaic, "previous"), previous, grid.size, grid.halo)
    tile_las(epoch_half_path(mosaic, "current"), current, grid.size, 0.0)
    tiling = time.perf_counter() - started
    started = time.perf_counter()
    change = change_tiles(previous, current, out, M3C2Params(), executor)
    seconds = time.perf_counter() - started
    for made in (previous, current, out):
        shutil.rmtree(made)
    return {"seconds": seconds, "peak_rss_mb": _peak_mb(), "points_in_tiles": _tiled_points(folder),
            "tiling_seconds": tiling, "core_points": change.points, "significant": change.significant,
            "undefined": change.undefined, "spacing_m": change.spacing, "reach_m": change.reach,
            "mean_distance_m": change.mean_distance}


def _tiled_points(folder: Path) -> int:
    from gaussianfusion_core.io.las_tiles import load_tiled

    return load_tiled(folder).points


def _transfer(mosaic: Path, folder: Path, executor) -> dict:
    """The fused cloud of every tile with the second cloud's "temperature" and τ and the two
    orthophotos; the product is removed after."""
    from gaussianfusion_core.tiled_stages import fuse_tiles
    from gaussianfusion_core.tiled_transfer import placed_clouds

    out = _product(folder, "transferred")
    started = time.perf_counter()
    fusion = fuse_tiles(folder, out, _orthophoto_sources(mosaic), executor=executor,
                        clouds=placed_clouds(_product(folder, "aligned"), folder, executor=executor))
    seconds = time.perf_counter() - started
    shutil.rmtree(out)
    return {"seconds": seconds, "peak_rss_mb": _peak_mb(), "points_in_tiles": fusion.points,
            "coloured_points": fusion.known[0], "transferred_points": fusion.transferred[0]}


def _rgb_t(mosaic: Path, folder: Path, executor) -> dict:
    """RGB-T tile by tile: the second cloud (the stand-in thermal one) is the reference, as it is
    for a flight whose RGB is an orthophoto, so it is fused on its own tiles, the two orthophotos
    sampled onto it once each tile is moved into the mosaic's frame by its registration, each point
    with its residual (``tiled_transfer.fusion_tiles`` + ``fuse_tiles``); the product is removed
    after."""
    from gaussianfusion_core.tiled_stages import fuse_tiles
    from gaussianfusion_core.tiled_transfer import fusion_tiles

    out = _product(folder, "rgb_t")
    started = time.perf_counter()
    inputs = fusion_tiles(folder, _product(folder, "aligned"), "thermal", executor=executor,
                          modalities=("rgb", "thermal"))
    fusion = fuse_tiles(inputs.folder, out, _orthophoto_sources(mosaic), executor=executor, clouds=inputs.clouds,
                        moved=inputs.moved)
    seconds = time.perf_counter() - started
    residual = _sampled_field(out, "residual")
    shutil.rmtree(out)
    return {"seconds": seconds, "peak_rss_mb": _peak_mb(), "points_in_tiles": fusion.points,
            "coloured_points": fusion.known[0], "residual_median_m": float(np.nanmedian(residual)),
            "residual_unknown": float(np.isnan(residual).mean())}


def _sampled_field(folder: Path, name: str, points: int = 200_000) -> np.ndarray:
    """A field of a seeded sample of a tiled product's points (``tiled_sample``)."""
    from gaussianfusion_core.tiled_stages import tiled_sample

    return np.asarray(tiled_sample(folder, points).attrs[name], dtype=np.float64)


def _orthophoto_sources(mosaic: Path) -> list:
    from gaussianfusion_core.flight import RasterInput
    from gaussianfusion_core.integrate import RasterSource

    return [RasterSource("rgb", RasterInput(orthophoto_path(mosaic, name), bands), None, None)
            for name, (_, bands) in ORTHOPHOTOS.items()]


def _clusters(mosaic: Path, folder: Path, executor) -> dict:
    """k-means (the clusterer's defaults) of the embedding the descriptors stage left beside the
    tiles; the clusters are removed after."""
    from gaussianfusion_core.cluster import cluster_params
    from gaussianfusion_core.tiled_stages import cluster_tiles

    started = time.perf_counter()
    clustering = cluster_tiles(folder, _product(folder, "embedding"), _product(folder, "clusters"),
                               cluster_params("kmeans"), executor)
    return {"seconds": time.perf_counter() - started, "peak_rss_mb": _peak_mb(), "points_in_tiles": clustering.points,
            "clusters": clustering.clusters}


def _seeds(mosaic: Path, folder: Path, executor) -> dict:
    """The clusters stage's k-means run with ``[clusters]``' default seeds (42, 123, 2025) in one
    tiled clustering (the first seed's labels, the ARI between every two seeds), as the
    ``tiled_clusters_*`` assets run it; its folder removed after."""
    from gaussianfusion_core.cluster import cluster_params
    from gaussianfusion_core.flight import ClustersParams
    from gaussianfusion_core.tiled_stages import cluster_tiles

    first, *others = ClustersParams().seeds
    out = _product(folder, "seeds")
    started = time.perf_counter()
    clustering = cluster_tiles(folder, _product(folder, "embedding"), out, cluster_params("kmeans", seed=first),
                               executor, other_seeds=others)
    seconds = time.perf_counter() - started
    shutil.rmtree(out)
    return {"seconds": seconds, "peak_rss_mb": _peak_mb(), "points_in_tiles": clustering.points,
            "scores": clustering.seed_agreement}


def _scores(mosaic: Path, folder: Path, executor) -> dict:
    """The clustering table's row of the clusters stage's k-means over the descriptors' embedding
    (``tiled_evaluation.tiled_clustering_row``: three passes over the tiles)."""
    from gaussianfusion_core.tiled_evaluation import tiled_clustering_row

    started = time.perf_counter()
    row = tiled_clustering_row(_product(folder, "embedding"), _product(folder, "clusters"), executor)
    return {"seconds": time.perf_counter() - started, "peak_rss_mb": _peak_mb(), "points_in_tiles": row["points"],
            "scores": {key: row[key] for key in ("clusters", "silhouette", "davies_bouldin", "calinski_harabasz",
                                                  "ari", "miou")}}


def _projections(mosaic: Path, folder: Path, executor) -> dict:
    """UMAP (2D and 3D) and t-SNE (2D) of the projections' default 1,000-point sample of the
    descriptors' embedding, with the sample's k-means labels and points (``tiled_projection``,
    ``sampled_clusters``, ``tiled_points``)."""
    from gaussianfusion_core.tiled_evaluation import sampled_clusters, tiled_projection
    from gaussianfusion_core.tiled_stages import tiled_points

    started = time.perf_counter()
    views = tiled_projection(_product(folder, "embedding"), executor=executor)
    labels = sampled_clusters(_product(folder, "clusters"), views.sample, executor)
    shown = tiled_points(folder, views.sample, executor=executor)
    seconds = time.perf_counter() - started
    return {"seconds": seconds, "peak_rss_mb": _peak_mb(), "points_in_tiles": _tiled_points(folder),
            "sample_points": len(views.sample), "sample_clusters": len(np.unique(labels)), "shown": len(shown)}


def _compare(mosaic: Path, folder: Path, executor) -> dict:
    """``tiled_integration_metrics``' rows (``tiled_compare.tiled_metrics_table``, the default F-score
    threshold): the second cloud against the mosaic's tiles as given and as the align stage
    registered it (one pass over the mosaic's tiles for both), and the mosaic against the registered
    second cloud (the pairwise row: a pass over that cloud's tiles), with the registered cloud's
    residual sample of ``tiled_integration_metrics`` (200,000 points) from the first pass."""
    from gaussianfusion_core.tiled_compare import RESIDUAL_POINTS, tiled_metrics_table

    started = time.perf_counter()
    table, residuals = tiled_metrics_table(folder, _product(folder, "aligned"), executor=executor,
                                           residual_points=RESIDUAL_POINTS)
    seconds = time.perf_counter() - started
    rows = {row["cloud 1"]: row for row in table.to_dict("records")}
    sampled = np.asarray(residuals["thermal"].attrs["residual"], dtype=np.float64)
    rows["residual sample"] = {"points": len(sampled), "median": float(np.nanmedian(sampled)),
                               "unknown": int(np.isnan(sampled).sum())}
    return {"seconds": seconds, "peak_rss_mb": _peak_mb(), "points_in_tiles": _tiled_points(folder),
            "compared": {name: {key: row[key] for key in ("RMSE", "Chamfer", "p50", "p95", "F-score", "beyond 1",
                                                           "beyond 2", "points", "median", "unknown") if key in row}
                         for name, row in rows.items()}}


def _train(mosaic: Path, folder: Path, executor) -> dict:
    """``ENCODER`` trained on a seeded sample of whole tiles of the fused cloud the fuse stage left
    (``tiled_encoders.train_on_tiles``: the inputs' moments over every tile first); its weights
    and record kept beside the tiles for the learned stage."""
    from gaussianfusion_core.encoders import encoder_params, training
    from gaussianfusion_core.tiled_encoders import TRAINING_RECORD, train_on_tiles

    started = time.perf_counter()
    trained, record = train_on_tiles(_product(folder, "fused"), ENCODER,
                                     encoder_params(ENCODER, patch_points=PATCH_POINTS), TRAINING_SAMPLE, executor)
    seconds = time.perf_counter() - started
    out = _product(folder, "model")
    out.mkdir(exist_ok=True)
    (out / "weights.safetensors").write_bytes(training.weights_bytes(trained))
    (out / TRAINING_RECORD).write_bytes(record.to_json())
    return {"seconds": seconds, "peak_rss_mb": _peak_mb(), "points_in_tiles": record.points,
            "sample_tiles": len(record.tiles), "reach_m": record.reach, "training_seconds": trained.card["seconds"]}


def _learned(mosaic: Path, folder: Path, executor) -> dict:
    """Every point of the fused cloud embedded by the train stage's model on its tile + halo
    (``tiled_encoders.embed_learned_tiles``); removed after."""
    from gaussianfusion_core.tiled_encoders import TRAINING_RECORD, TiledTraining, embed_learned_tiles

    model, out = _product(folder, "model"), _product(folder, "learned")
    started = time.perf_counter()
    embedding = embed_learned_tiles(folder, _product(folder, "fused"), out, (model / "weights.safetensors").read_bytes(),
                                    TiledTraining.from_json((model / TRAINING_RECORD).read_bytes()), executor=executor)
    seconds = time.perf_counter() - started
    shutil.rmtree(out)
    return {"seconds": seconds, "peak_rss_mb": _peak_mb(), "points_in_tiles": embedding.points,
            "columns": len(embedding.names)}


def _product(folder: Path, name: str) -> Path:
    """Where a stage over the tiles in ``folder`` writes its product ``name``: beside them."""
    return folder.parent / f"{folder.name}_{name}"


#: The stages over the tiles that run here or on a LocalCluster.
TILED_STAGES = {"prepare": _prepare, "fuse": _fuse, "copc": _copc, "splats": _splats, "ortho": _ortho, "train": _train,
                "learned": _learned, "align": _align, "transfer": _transfer, "rgb-t": _rgb_t,
                "descriptors": _descriptors,
                "clusters": _clusters, "seeds": _seeds, "scores": _scores, "projections": _projections, "change": _change,
                "compare": _compare}


def _in_fresh_process(name: str, mosaic: Path, folder: Path, tile: float, halo: float) -> dict:
    done = subprocess.run([sys.executable, __file__, "--stage", name, "--mosaic", str(mosaic), "--tiles", str(folder),
                           "--tile", str(tile), "--halo", str(halo)], capture_output=True, text=True, check=True)
    return json.loads(done.stdout.splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=float, nargs="+", default=[1, 5, 20, 50], help="million points")
    parser.add_argument("--tile", type=float, default=250.0, help="tile edge, m")
    parser.add_argument("--halo", type=float, default=32.0, help="halo width, m")
    parser.add_argument("--dask-at", type=float, nargs="*", default=[5], help="sizes (M) whose tiled stages also "
                        "run on a LocalCluster of 1 and of 2 workers")
    parser.add_argument("--whole-up-to", type=float, default=20, help="read the whole mosaic up to this size (M)")
    parser.add_argument("--folder", type=Path, default=None, help="where the mosaics go (default: a temporary one)")
    parser.add_argument("--stages", nargs="+", choices=STAGES, default=STAGES,
                        help="the stages to run, in their order (default: all; each needs those it reads)")
    parser.add_argument("--stage", help=argparse.SUPPRESS)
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
        if {"align", "transfer", "rgb-t"} & set(args.stages):
            print(f"the second cloud: {build_second_cloud(mosaic):,} points", flush=True)
        if "change" in args.stages:
            print("the two epochs: {:,} and {:,} points".format(*build_epoch_halves(mosaic)), flush=True)
        stages = [variant for name in args.stages if not (name == "whole" and size > args.whole_up_to)
                  for variant in (name, *((f"{name} dask 1", f"{name} dask 2")
                                          if name in TILED_STAGES and size in args.dask_at else ()))]
        for name in stages:
            result = _in_fresh_process(name, mosaic, folder / f"tiles_{size:g}M", args.tile, args.halo)
            first.setdefault(name, (points, result["seconds"]))
            n0, t0 = first[name]
            growth = math.log(result["seconds"] / t0) / math.log(points / n0) if points != n0 else float("nan")
            workers = f" / {result['children_peak_rss_mb']:.0f}" if "dask" in name else ""
            rows.append({"points": f"{points:,}", "stage": name, "seconds": f"{result['seconds']:.1f}",
                         "points/s": f"{points / result['seconds']:,.0f}",
                         "peak RSS MB (stage / a worker)": f"{result['peak_rss_mb']:.0f}{workers}",
                         "tiles": result.get("tiles", ""), "time exponent vs first": f"{growth:.2f}",
                         "coloured": f"{result['coloured_points']:,}" if "coloured_points" in result else "",
                         "transferred": f"{result['transferred_points']:,}" if "transferred_points" in result else "",
                         "registration": (f"{result['verdict']}, {100 * result['corner_error_m']:.1f} cm"
                                          if "verdict" in result else
                                          f"residual median {100 * result['residual_median_m']:.1f} cm, "
                                          f"{100 * result['residual_unknown']:.2f} % unknown"
                                          if "residual_median_m" in result else ""),
                         "training": (f"{result['points_in_tiles']:,} points in {result['sample_tiles']} tiles, "
                                      f"reach {result['reach_m']:.1f} m" if "sample_tiles" in result else ""),
                         "change": (f"{result['core_points']:,} core points ({result['significant']:,} significant, "
                                    f"{result['undefined']:,} undefined), spacing {result['spacing_m']:.2f} m, reach "
                                    f"{result['reach_m']:.1f} m, mean {100 * result['mean_distance_m']:.2f} cm; tiling "
                                    f"{result['tiling_seconds']:.1f} s" if "core_points" in result else ""),
                         "scores": (", ".join(f"{key} {value:.4g}" for key, value in result["scores"].items())
                                    if "scores" in result else ""),
                         "compared": ("; ".join(f"{name}: " + ", ".join(f"{key} {value:.4g}"
                                                                        for key, value in row.items())
                                                for name, row in result["compared"].items())
                                      if "compared" in result else ""),
                         "copc": (f"{result['nodes']:,} nodes, depth {result['depth']}, {result['product_mb']:.0f} MB"
                                  if "nodes" in result else ""),
                         "orthomosaic": (f"{result['pixels']:,} px of {100 * result['gsd_m']:.0f} cm in "
                                         f"{result['windows']} windows, {result['covered_pixels']:,} covered, "
                                         f"{result['product_mb']:.0f} MB" if "pixels" in result else "")})
            print(rows[-1], flush=True)
        for kept in ("embedding", "aligned", "fused", "model", "splats"):
            if _product(folder / f"tiles_{size:g}M", kept).exists():
                shutil.rmtree(_product(folder / f"tiles_{size:g}M", kept))
        if not args.folder:
            mosaic.unlink()
            second_cloud_path(mosaic).unlink(missing_ok=True)
            for epoch in ("previous", "current"):
                epoch_half_path(mosaic, epoch).unlink(missing_ok=True)
    header = list(rows[0])
    table(f"streamed tiling of a mosaic of real tiles (derived), {args.tile:g} m tiles, {args.halo:g} m halos",
          header, [[row[column] for column in header] for row in rows])


if __name__ == "__main__":
    main()
