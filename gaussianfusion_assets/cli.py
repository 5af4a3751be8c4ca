"""The ``gaussianfusion`` command: the things a user does by hand, over the same core functions
the assets use. Exit codes: 0 success, 2 bad input (one line on stderr), 1 anything unexpected.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from gaussianfusion_core.errors import GaussianFusionError, InputError
from gaussianfusion_core.transfer import SAMPLING_METHODS

EXIT_BAD_INPUT = 2
EXIT_DEGENERATE = 3
EXIT_FAILED = 4


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    _WARNINGS.clear()
    try:
        code = args.run(args)
    except GaussianFusionError as error:
        print(f"gaussianfusion {args.command}: error: {error}", file=sys.stderr)  # the one line, no warnings
        return EXIT_BAD_INPUT
    except BrokenPipeError:  # output piped into head or less and closed early
        return 0
    for line in _WARNINGS:
        print(f"gaussianfusion {args.command}: warning: {line}", file=sys.stderr)
    return code


#: Warnings a command raised on its way (an input without a CRS), printed once it has run; a
#: command that fails on bad input prints its one error line only.
_WARNINGS: list[str] = []


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gaussianfusion", description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    info = commands.add_parser("info", help="points, attributes, CRS, bounds and origin of a cloud or raster")
    info.add_argument("file", type=Path)
    info.add_argument("--json", action="store_true", help="print one JSON object")
    info.set_defaults(run=_info)

    compare = commands.add_parser("compare", help="RMSE, Chamfer, Hausdorff, percentiles and F-score")
    compare.add_argument("cloud1", type=Path, help="a cloud file, or a folder of tiles (tile by tile, within its halo)")
    compare.add_argument("cloud2", type=Path, help="a cloud file, or a folder of tiles (its halo: the distances' reach)")
    compare.add_argument("--threshold", type=float, default=0.05,
                         help="F-score distance threshold in CRS units (default 0.05)")
    compare.add_argument("--json", action="store_true", help="print one JSON object")
    compare.set_defaults(run=_compare)

    colorize = commands.add_parser("colorize", help="sample every band of a raster onto a cloud")
    colorize.add_argument("cloud", type=Path)
    colorize.add_argument("raster", type=Path)
    colorize.add_argument("-o", "--output", type=Path, required=True, help="output .laz, .las or .ply")
    colorize.add_argument("--bands", default="red,green,blue",
                          help="attribute name of each band, comma-separated; empty skips a band")
    colorize.add_argument("--sampling", choices=SAMPLING_METHODS, default="bilinear")
    colorize.set_defaults(run=_colorize)

    register = commands.add_parser(
        "register", help="align SOURCE onto TARGET without an initial guess (coarse + fine)",
        description="Exit codes: 0 converged, 3 degenerate, 4 failed (nothing written), 2 bad input.")
    register.add_argument("source", type=Path)
    register.add_argument("target", type=Path)
    register.add_argument("-o", "--output", type=Path, help="aligned SOURCE (.laz/.las/.ply) with its residual field")
    register.add_argument("--json", action="store_true", help="print one JSON object")
    register.add_argument("--fine-method", default="auto",
                          choices=("auto", "point_to_point", "point_to_plane", "gicp", "colored"))
    register.add_argument("--kernel", default="none", choices=("none", "huber", "tukey"))
    register.add_argument("--seed", type=int, default=0)
    register.add_argument("--source-anchors", metavar="X1,Y1,Z1,X2,Y2,Z2",
                          help="two source points for the reference-pair coarse alignment")
    register.add_argument("--target-anchors", metavar="X1,Y1,Z1,X2,Y2,Z2", help="the two matching target points")
    register.set_defaults(run=_register)

    m3c2 = commands.add_parser("m3c2", help="M3C2 change distances of COMPARED against REFERENCE (clouds, or "
                                            "folders of tiles from `gaussianfusion tile`)")
    m3c2.add_argument("reference", type=Path, help="a cloud, or a folder of tiles whose halo M3C2's reach fits in")
    m3c2.add_argument("compared", type=Path, help="a cloud, or a folder of tiles (any grid, any halo)")
    m3c2.add_argument("--core", type=Path,
                      help="core points: a cloud, or a text file of comma-separated X,Y,Z rows under a header")
    m3c2.add_argument("-o", "--output", type=Path, help="core points with the M3C2 fields (.laz/.las/.ply; for "
                                                        "tiles, a folder of them)")
    m3c2.add_argument("--normal-radius", type=float, help="D/2 (default 3 × the reference spacing)")
    m3c2.add_argument("--cylinder-radius", type=float, help="d/2 (default 2 × the reference spacing)")
    m3c2.add_argument("--cylinder-halflength", type=float, help="maximum depth (default 5 × the normal radius)")
    m3c2.add_argument("--registration-error", type=float, default=0.0, help="added to the level of detection")
    m3c2.add_argument("--json", action="store_true", help="print one JSON object per core point")
    m3c2.set_defaults(run=_m3c2)

    tile = commands.add_parser("tile", help="cut a LAS/LAZ or PLY file of any size into tiles with halos as it "
                                            "streams: one LAZ (or PLY) per tile and tiles.json")
    tile.add_argument("cloud", type=Path)
    tile.add_argument("-o", "--output", type=Path, required=True, help="the folder of tiles (replaced whole)")
    tile.add_argument("--size", type=float, default=250.0, help="tile edge, CRS units (default 250)")
    tile.add_argument("--halo", type=float, default=5.0, help="halo width, CRS units (default 5)")
    tile.add_argument("--json", action="store_true", help="print the index as JSON")
    tile.set_defaults(run=_tile)

    prepare = commands.add_parser("prepare", help="statistical outliers and PCA normals of a folder of tiles "
                                                   "(`tile`), tile by tile: a Parquet per tile")
    prepare.add_argument("tiles", type=Path, help="a folder `gaussianfusion tile` wrote")
    prepare.add_argument("-o", "--output", type=Path, required=True,
                         help="a FOLDER of one Parquet per tile (point, outlier, normal_x/y/z) and preparation.json")
    prepare.add_argument("--normals-k", type=int, help="neighbours of a normal (default 20)")
    prepare.add_argument("--outlier-k", type=int, help="neighbours of the outlier distance (default 8)")
    prepare.add_argument("--multiplier", type=float,
                         help="outliers lie farther than mean + this × std of the distances (default 3)")
    prepare.add_argument("--towards", type=_triple, metavar="X,Y,Z",
                         help="orient normals towards this absolute position (default: +Z)")
    prepare.add_argument("--json", action="store_true", help="print the index as JSON")
    prepare.set_defaults(run=_prepare)

    downsample = commands.add_parser("downsample", help="one point per occupied voxel of a folder of tiles (`tile`), "
                                                         "tile by tile: a LAZ per tile, a .vpc and one COPC")
    downsample.add_argument("tiles", type=Path, help="a folder `gaussianfusion tile` wrote (halo ≥ the voxel)")
    downsample.add_argument("--voxel", type=float, required=True, help="voxel edge, CRS units")
    downsample.add_argument("-o", "--output", type=Path, required=True,
                            help="a FOLDER of voxels_<tile>.laz, tiles.json, downsample.json, voxels.vpc and "
                                 "voxels.copc.laz")
    downsample.add_argument("--json", action="store_true", help="print the record as JSON")
    downsample.set_defaults(run=_downsample)

    fuse = commands.add_parser("fuse", help="the fused cloud of a folder of tiles (`tile`), tile by tile: a flight's "
                                            "RGB / thermal clouds (given, or reconstructed whole from its images; "
                                            "registered on samples) and raster inputs moved onto "
                                            "each tile's points, a LAZ per tile, a .vpc and one COPC")
    fuse.add_argument("tiles", type=Path, help="a folder `gaussianfusion tile` wrote from the flight's LiDAR")
    fuse.add_argument("--flight", type=Path, required=True,
                      help="the flight folder (its flight.toml) whose clouds and raster inputs are fused")
    fuse.add_argument("-o", "--output", type=Path, required=True,
                      help="a FOLDER of fused_<tile>.laz, tiles.json, fusion.json, fused.vpc and fused.copc.laz "
                           "(QGIS, PDAL)")
    fuse.add_argument("--aligned", type=Path,
                      help="a FOLDER for the flight's second clouds (and reconstructions) cut into tiles and "
                           "registered onto the LiDAR (alignment.json; default: OUTPUT-aligned beside the output)")
    fuse.add_argument("--sampling", choices=SAMPLING_METHODS, help="default: the flight's [fused_cloud] sampling")
    fuse.add_argument("--json", action="store_true", help="print the fusion's record as JSON")
    fuse.set_defaults(run=_fuse)

    thermal = commands.add_parser(
        "thermal", help="decode radiometric thermal frames to °C TIFFs",
        description="DJI R-JPEGs go through DJI's Thermal SDK (DJI_THERMAL_SDK / --dji-sdk) or "
                    "dji-thermal-cli; measurement parameters default to each frame's embedded ones.")
    thermal.add_argument("frames", type=Path, nargs="+", metavar="FRAME")
    thermal.add_argument("-o", "--output-dir", type=Path, help="write <frame>_celsius.tif here")
    thermal.add_argument("--json", action="store_true",
                         help="print per frame: camera, backend, measurement parameters used and embedded, "
                              "position, width, height, min, max, mean °C")
    from gaussianfusion_core.thermal import DJI_BACKEND_CHOICES, MEASUREMENT_PARAMETERS

    for name, (unit, _, _) in MEASUREMENT_PARAMETERS.items():
        extra = " or 'rangefinder'" if name == "distance" else ""
        thermal.add_argument(f"--{name.replace('_', '-')}", type=float if name != "distance" else _distance,
                             help=f"override every frame's embedded {name.replace('_', ' ')} ({unit.replace('%', '%%')}{extra})")
    thermal.add_argument("--backend", choices=DJI_BACKEND_CHOICES, default="auto",
                         help="DJI radiometry: auto (DJI's SDK when its folder is set, else dji-thermal-cli)")
    thermal.add_argument("--dji-sdk", default="", metavar="FOLDER",
                         help="DJI Thermal SDK's libdirp folder (default: $DJI_THERMAL_SDK)")
    thermal.add_argument("--approximate", action="store_true",
                         help="DJI frames by the approximation (raw >> 2) × 0.0625 − 273.15 (not DJI's °C)")
    thermal.set_defaults(run=_thermal)

    transfer = commands.add_parser("transfer", help="move attributes from SOURCE points onto TARGET points")
    transfer.add_argument("source", type=Path)
    transfer.add_argument("target", type=Path)
    transfer.add_argument("--attrs", required=True, help="comma-separated attribute names, e.g. red,green,blue")
    transfer.add_argument("--method", choices=("nearest", "gaussian", "bilateral"), default="gaussian")
    transfer.add_argument("-k", type=int, default=8, help="neighbours (default 8)")
    transfer.add_argument("--sigma-factor", type=float,
                          help="σ = f × median kNN distance (0.4–1.0; default 0.5)")
    transfer.add_argument("--guide", help="bilateral guide: z or an attribute both clouds carry")
    transfer.add_argument("--max-distance", type=float, help="unassigned beyond this distance (CRS units)")
    transfer.add_argument("--metric", choices=("euclidean", "mahalanobis"), default="euclidean",
                          help="neighbour distances; mahalanobis follows anisotropic neighbourhoods")
    transfer.add_argument("-o", "--output", type=Path, required=True, help="TARGET with the attributes (.laz/.las/.ply)")
    transfer.set_defaults(run=_transfer)

    sfm = commands.add_parser("sfm", help="images (RGB or thermal) → georeferenced sparse cloud and poses")
    sfm.add_argument("images_dir", type=Path)
    sfm.add_argument("-o", "--output-dir", type=Path, required=True,
                     help="gets sparse/ (the used COLMAP model, georeferenced like the cloud), models/ (every "
                          "model pycolmap returned, in the SfM frame), cloud.laz and report.json")
    sfm.add_argument("--seed", type=int, default=0)
    sfm.set_defaults(run=_sfm)

    cluster = commands.add_parser("cluster", help="unsupervised clusters of a cloud's points, written as 'cluster'; "
                                                   "of a folder of tiles (`tile`), tile by tile over its embedding "
                                                   "(`embed TILES`)")
    cluster.add_argument("cloud", type=Path, help="a cloud, or a folder `gaussianfusion tile` wrote")
    cluster.add_argument("--embedding", type=Path, metavar="FOLDER",
                         help="of tiles: the folder `gaussianfusion embed TILES` wrote (required for tiles)")
    cluster.add_argument("--encoder", default="geometric", metavar="NAME",
                         help="any encoder of `gaussianfusion encoders` (a learned one is trained on CLOUD first)")
    cluster.add_argument("--weights", type=Path, help="a learned encoder's weights (.safetensors) instead of training")
    cluster.add_argument("--clusterer", default="kmeans", metavar="NAME", help="see `gaussianfusion encoders`")
    cluster.add_argument("--k", type=int, help="k-means K (default: elbow and silhouette)")
    cluster.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                         help="a parameter of the clusterer (repeatable), e.g. eps=0.5 for dbscan, "
                              "min_cluster_size=500 for hdbscan")
    cluster.add_argument("--reduce-dims", type=int, help="fit on this many principal components of a wider "
                                                         "embedding (default 32; 0 = never)")
    cluster.add_argument("--seed", type=int, default=42)
    cluster.add_argument("--sample-size", type=int, default=50_000, help="points the clusterer is fitted on")
    cluster.add_argument("--ignore-classes", default="1,7,18",
                         help="ASPRS classes left out of ARI/NMI/mIoU (comma-separated; 64+ always are)")
    cluster.add_argument("-o", "--output", type=Path, required=True,
                         help="CLOUD with every dimension and 'cluster' (−1 noise), .laz/.las/.ply; of tiles, "
                              "a FOLDER of one Parquet per tile (point, cluster) and clustering.json")
    cluster.add_argument("--json", action="store_true", help="print the metrics row as JSON")
    cluster.set_defaults(run=_cluster)

    embed = commands.add_parser("embed", help="per-point embedding of a cloud by any encoder → Parquet "
                                               "(a learned encoder is trained on the cloud, or loaded); of a "
                                               "folder of tiles (`tile`) → a Parquet per tile (a learned encoder "
                                               "trained on a seeded sample of whole tiles of --fused)")
    embed.add_argument("cloud", type=Path, help="a cloud, or a folder `gaussianfusion tile` wrote")
    embed.add_argument("--fused", type=Path, help="of tiles, by a learned encoder: the folder `gaussianfusion fuse` "
                                                  "wrote over them (the points' colour, intensity, τ, normals)")
    embed.add_argument("--sample", type=int, default=500_000,
                       help="of tiles, by a learned encoder: points (whole tiles) it trains on (default 500000)")
    embed.add_argument("--encoder", required=True, metavar="NAME", help="see `gaussianfusion encoders`")
    embed.add_argument("-o", "--output", type=Path, required=True,
                       help="OUT.parquet, one row per point; a trained encoder also writes OUT.safetensors "
                            "and OUT.model.json beside it; of tiles, a FOLDER of one Parquet per tile and "
                            "embedding.json (a trained encoder: FOLDER.safetensors, FOLDER.model.json and "
                            "FOLDER.tiled_training.json beside it)")
    embed.add_argument("--seed", type=int, help="training seed (default 0)")
    embed.add_argument("--steps", type=int, help="training steps (default: the encoder's)")
    embed.add_argument("--patch-points", type=int, help="points per patch (default: the encoder's, 512; fewer on "
                                                        "sparse ground, where a patch reaches far)")
    embed.add_argument("--device", help="cpu (default), cuda or auto")
    embed.add_argument("--weights", type=Path, help="weights (.safetensors) of an earlier training instead of training "
                                                    "(of tiles, with its .tiled_training.json beside)")
    embed.add_argument("--json", action="store_true",
                       help="print one object: encoder, points, dims, steps, loss_first, loss_last, seconds, device")
    embed.set_defaults(run=_embed)

    splats = commands.add_parser("splats", help="one Gaussian splat per point of a cloud → 3DGS PLY or SPZ")
    splats.add_argument("cloud", type=Path)
    splats.add_argument("-o", "--output", type=Path, required=True, help="OUT.ply (3DGS layout, extras kept) or OUT.spz")
    splats.add_argument("--colour", default="auto", help="auto (rgb, else thermal, else elevation), rgb, thermal "
                                                         "(°C kept per splat), cluster (labels kept) or elevation")
    splats.add_argument("-k", type=int, default=20, help="neighbours of each splat's covariance (default 20)")
    splats.add_argument("--json", action="store_true", help="print one object: splats, sh_degree, seconds, …")
    splats.set_defaults(run=_splats)

    render = commands.add_parser("render", help="splats (.ply/.spz) → PNG through a nadir or oblique view, or the "
                                                "cameras of a COLMAP model; a folder of tiled splats → an "
                                                "orthomosaic (a GeoTIFF per tile and a VRT), or with --colmap a "
                                                "PNG per camera, each from the tiles it may see")
    render.add_argument("splats", type=Path, help="a splat file, or a folder of tiled splats (the tiled_splats asset)")
    render.add_argument("--gsd", type=float, help="for a folder: the orthomosaic's pixel size, CRS units (default: "
                                                  "one pixel per splat on average)")
    render.add_argument("--view", help="nadir (orthographic, north up; the default), oblique (the four oblique views "
                                       "side by side) or one of oblique_000, oblique_090, oblique_180, oblique_270")
    render.add_argument("--colmap", type=Path, metavar="MODEL_DIR",
                        help="render into the registered cameras of this COLMAP model (undistorted to pinhole; "
                             "GaussianFusion's models say their georeference)")
    render.add_argument("--image", help="with --colmap: only this image (default: every registered image, tiled)")
    render.add_argument("-o", "--output", type=Path, required=True, help="OUT.png (transparent where no splat is); "
                                                                          "for a folder, a FOLDER")
    render.add_argument("--width", type=int, help="default 1024 for views, each frame's own for --colmap")
    render.add_argument("--height", type=int, help="default: the scene's aspect (nadir) or 3/4 of the width")
    render.add_argument("--mode", default="alpha", help="alpha (3DGS compositing) or normalised (the method's Eq. 4.11)")
    render.add_argument("--json", action="store_true", help="print one object: views, pixels, pairs, seconds")
    render.set_defaults(run=_render)

    optimise = commands.add_parser("optimise-splats", help="splats fitted to the posed frames of a COLMAP model "
                                                          "(3DGS: Adam, L1 + D-SSIM, densification), scored on "
                                                          "frames held out")
    optimise.add_argument("splats", type=Path, help="a splat file, or a folder of tiled splats (fitted tile by tile)")
    optimise.add_argument("--colmap", type=Path, required=True, metavar="MODEL_DIR")
    optimise.add_argument("--images", type=Path, required=True,
                          help="the model's images: photos (RGB) or radiometric thermal frames (fitted in °C)")
    optimise.add_argument("-o", "--output", type=Path, required=True, help="OUT.ply or OUT.spz; for a folder, a FOLDER")
    for name, field_ in _optimise_fields().items():
        optimise.add_argument(f"--{name.replace('_', '-')}", type=type(field_), default=field_,
                              help=f"default {field_}")
    optimise.add_argument("--json", action="store_true", help="print one object: PSNR and SSIM on the held-out "
                                                             "frames before and after, steps, seconds, …")
    optimise.set_defaults(run=_optimise_splats)

    encoders = commands.add_parser("encoders", help="the registry of encoders and clusterers")
    encoders.set_defaults(run=_encoders)

    materialize = commands.add_parser("materialize", help="materialize missing or stale flight products")
    materialize.add_argument("--flight", action="append", dest="flights", metavar="ID",
                             help="a flight id (repeatable); default every flight")
    materialize.add_argument("--flights-root", type=Path, help="default $GAUSSIANFUSION_FLIGHTS or fixtures/flights")
    materialize.add_argument("--group", action="append", dest="groups", metavar="GROUP",
                             help="only the assets of this group (repeatable): integration, change, encoders, "
                                  "clustering, splats, tiled, report")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    materialize.add_argument("--jobs", type=int, default=cores, metavar="N",
                             help="flights materialized at once, each in its own process (default: this "
                                  "machine's cores; 1: one after the other in this process)")
    materialize.add_argument("--report", type=Path, metavar="DIR",
                             help="then write DIR/index.html of the flights' pages: the report asset's own "
                                  "page where it is current, else one written into DIR (as `report -o DIR`)")
    materialize.set_defaults(run=_materialize)

    report = commands.add_parser(
        "report", help="one self-contained HTML page per flight and an index of flights, from the products",
        description="Pages open from file:// with no server and no network; product links point at the products root.")
    report.add_argument("flights", nargs="*", metavar="FLIGHT", help="flight ids (default every flight with products)")
    report.add_argument("-o", "--output-dir", type=Path, required=True, help="gets <flight>.html and index.html")
    report.add_argument("--force", action="store_true",
                        help="rebuild every page (default: a page newer than all its flight's products is kept)")
    report.set_defaults(run=_report, asset_pages=False)
    return parser


def _info(args) -> int:
    from gaussianfusion_core.cloud import ATTRIBUTE_UNITS
    from gaussianfusion_core.io import CLOUD_SUFFIXES, read_cloud, read_raster

    if args.file.suffix.lower() in CLOUD_SUFFIXES:
        cloud = read_cloud(args.file)
        low, high = cloud.bounds() if len(cloud) else (np.zeros(3), np.zeros(3))
        report = {
            "file": str(args.file), "points": len(cloud), "crs": _crs_name(cloud.crs),
            "origin": cloud.origin.tolist(), "bounds_min": low.tolist(), "bounds_max": high.tolist(),
            "attributes": {name: {"type": str(values.dtype), "unit": ATTRIBUTE_UNITS.get(name, "as in file")}
                           for name, values in cloud.attrs.items()},
        }
    else:
        raster = read_raster(args.file)
        report = {"file": str(args.file), "bands": raster.band_count, "type": str(raster.data.dtype),
                  "width": raster.data.shape[2], "height": raster.data.shape[1],
                  "crs": _crs_name(raster.crs), "nodata": raster.nodata, "bounds": list(map(float, raster.bounds()))}
    if args.json:
        print(json.dumps(report))
        return 0
    for key, value in report.items():
        if key == "attributes":
            print("attributes:")
            for name, spec in value.items():
                print(f"  {name:<22} {spec['type']:<9} {spec['unit']}")
        else:
            print(f"{key}: {value}")
    return 0


def _warn_unknown_crs(*inputs: tuple[Path, str | None]) -> None:
    """A warning per input without a CRS when another input has one: it is taken to be in that
    CRS, unchecked."""
    known = [path for path, crs in inputs if crs is not None]
    _WARNINGS.extend(f"{path}: no CRS; taken to be in the CRS of {known[0]} without a check"
                     for path, crs in inputs if crs is None and known)


def _crs_name(crs: str | None) -> str | None:
    if crs is None:
        return None
    from pyproj import CRS

    parsed = CRS.from_user_input(crs)
    epsg = parsed.to_epsg()
    return f"{parsed.name} (EPSG:{epsg})" if epsg else parsed.name


def _compare(args) -> int:
    from gaussianfusion_core.compare import compare_clouds
    from gaussianfusion_core.io import read_cloud

    if args.cloud1.is_dir() or args.cloud2.is_dir():
        row = _compare_tiles(args)
    else:
        first, second = read_cloud(args.cloud1), read_cloud(args.cloud2)
        _warn_unknown_crs((args.cloud1, first.crs), (args.cloud2, second.crs))
        row = compare_clouds(first, second, args.threshold).as_dict()
    if args.json:
        print(json.dumps({key: None if isinstance(value, float) and not np.isfinite(value) else value
                          for key, value in row.items()}))
    else:
        for key, value in row.items():
            shown = "unknown" if isinstance(value, float) and np.isnan(value) else \
                f"{value:.6g}" if isinstance(value, float) else value
            print(f"{key:<10} {shown}")
    return 0


def _compare_tiles(args) -> dict:
    """``compare`` of two folders of tiles (``tiled_compare.compare_tiles``): the row, the reach
    and the points beyond it."""
    from gaussianfusion_core.tiled_compare import compare_tiles

    if not (args.cloud1.is_dir() and args.cloud2.is_dir()):
        raise GaussianFusionError(f"{args.cloud1 if args.cloud2.is_dir() else args.cloud2}: compare two folders of "
                                  "tiles (tile_las) or two cloud files, not one of each")
    with _progress_bar("compare (tiles)", enabled=not args.json) as progress:   # cloud 2's halo is the reach
        result = compare_tiles(args.cloud2, args.cloud1, threshold=args.threshold, progress=progress)
    return {**result.comparison.as_dict(), "reach": result.reach, "beyond_1": result.beyond_1,
            "beyond_2": result.beyond_2}


def _colorize(args) -> int:
    from gaussianfusion_core.integrate import colorize
    from gaussianfusion_core.io import read_cloud, read_raster, write_cloud

    cloud, raster = read_cloud(args.cloud), read_raster(args.raster)
    _warn_unknown_crs((args.cloud, cloud.crs), (args.raster, raster.crs))
    bands = [name.strip() for name in args.bands.split(",")]
    coloured, sample = colorize(cloud, raster, bands, args.sampling)
    write_cloud(coloured.with_attrs(confidence=sample.confidence), args.output)
    unknown = int((sample.confidence == 0).sum())
    print(f"{args.output}: {len(cloud)} points, bands {', '.join(b for b in bands if b)}; "
          f"{unknown} points outside the raster or on no-data (confidence 0)")
    return 0


def _anchor_points(text: str | None, option: str):
    if text is None:
        return None
    try:
        values = [float(v) for v in text.replace(";", ",").split(",")]
    except ValueError:
        values = []
    if len(values) != 6:
        raise GaussianFusionError(f"{option}: expected 2 × 3 numbers X1,Y1,Z1,X2,Y2,Z2, got {text!r}")
    return np.asarray(values).reshape(2, 3)


def _register(args) -> int:
    from gaussianfusion_core.cloud import in_common_crs
    from gaussianfusion_core.io import read_cloud, write_cloud
    from gaussianfusion_core.register import RegistrationParams, register

    source_anchors = _anchor_points(args.source_anchors, "--source-anchors")
    target_anchors = _anchor_points(args.target_anchors, "--target-anchors")
    if (source_anchors is None) != (target_anchors is None):
        raise GaussianFusionError("--source-anchors and --target-anchors go together")
    source, target = read_cloud(args.source), read_cloud(args.target)
    _warn_unknown_crs((args.source, source.crs), (args.target, target.crs))
    params = RegistrationParams(fine_method=args.fine_method, kernel=args.kernel, seed=args.seed)
    anchors = None if source_anchors is None else (source_anchors, target_anchors)
    with _progress_bar("register", enabled=not args.json) as progress:
        result = register(source, target, params, anchors=anchors, progress=progress)
    if args.output is not None and result.verdict != "failed":
        moved = in_common_crs(target, source).transform(result.transform)
        write_cloud(moved.with_attrs(residual=result.residuals.astype(np.float32)), args.output)
    report = {"transform": result.transform.tolist(), "verdict": result.verdict, "reason": result.reason,
              "fitness": result.fitness, "inlier_rmse": _finite_or_none(result.inlier_rmse),
              **result.residual_percentiles, "rotation_degrees": result.rotation_degrees,
              "unconstrained": list(result.unconstrained), "conditioning": result.conditioning,
              "coarse": result.coarse, "fine": result.fine, "seconds": result.seconds}
    if args.json:
        print(json.dumps(report))
    else:
        print(f"{result.verdict}: {result.reason}")
        print("transform (row-major, SOURCE in TARGET's CRS → TARGET):")
        for row in result.transform:
            print("  " + "  ".join(f"{value:.9f}" for value in row))
    return {"converged": 0, "degenerate": EXIT_DEGENERATE, "failed": EXIT_FAILED}[result.verdict]


def _finite_or_none(value: float):
    return float(value) if np.isfinite(value) else None


def _read_core_points(path: Path, crs: str | None):
    from gaussianfusion_core.cloud import PointCloud
    from gaussianfusion_core.io import CLOUD_SUFFIXES, read_cloud

    if path.suffix.lower() in CLOUD_SUFFIXES:
        return read_cloud(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    try:
        rows = np.loadtxt(path, delimiter=",", skiprows=1, usecols=(0, 1, 2), ndmin=2)
    except ValueError as error:
        raise InputError(path, f"core points must be comma-separated X,Y,Z rows under a header ({error})") from None
    if not len(rows) or not np.isfinite(rows).all():
        raise InputError(path, "no finite X,Y,Z core points")
    return PointCloud.from_absolute(rows, crs=crs)


def _m3c2(args) -> int:
    from gaussianfusion_core.compare import M3C2_FIELDS, M3C2Params, default_core_points, m3c2
    from gaussianfusion_core.io import read_cloud, write_cloud
    from gaussianfusion_core.prep import check_cloud
    from gaussianfusion_core.register import estimate_spacing

    for name in ("normal_radius", "cylinder_radius", "cylinder_halflength"):
        value = getattr(args, name)
        if value is not None and not value > 0:
            raise GaussianFusionError(f"--{name.replace('_', '-')} must be positive, got {value}")
    if args.reference.is_dir() or args.compared.is_dir():
        return _m3c2_tiles(args)
    reference, compared = read_cloud(args.reference), read_cloud(args.compared)
    _warn_unknown_crs((args.reference, reference.crs), (args.compared, compared.crs))
    check_cloud(reference, 3, "reference cloud", args.reference)
    check_cloud(compared, 1, "compared cloud", args.compared)
    params = M3C2Params(args.normal_radius, args.cylinder_radius, args.cylinder_halflength,
                        args.registration_error).resolved(estimate_spacing(reference))
    core = default_core_points(reference, params) if args.core is None else _read_core_points(args.core, reference.crs)
    result = m3c2(reference, compared, core, params)
    if args.output is not None:
        write_cloud(result, args.output)
    if args.json:
        absolute = result.absolute_xyz
        for i in range(len(result)):  # one JSON line per core point: output formatting, not computation
            row = {"x": absolute[i, 0], "y": absolute[i, 1], "z": absolute[i, 2]}
            row.update({name: result.attrs[name][i].item() for name in M3C2_FIELDS})
            print(json.dumps({k: _finite_or_none(v) if isinstance(v, float) else v for k, v in row.items()}))
    else:
        distance = result.attrs["distance"]
        print(f"{len(result)} core points, {int((result.attrs['significant'] == 1).sum())} significant; "
              f"median distance {np.nanmedian(distance):.4g}, {int(np.isnan(distance).sum())} undefined; "
              f"normal radius {params.normal_radius:.4g}, cylinder radius {params.cylinder_radius:.4g}, "
              f"half-length {params.cylinder_halflength:.4g}")
    return 0


def _m3c2_tiles(args) -> int:
    """``m3c2`` of two folders of tiles, tile by tile in this process (``tiled_change``)."""
    from gaussianfusion_core.compare import M3C2Params
    from gaussianfusion_core.tiled_change import change_tiles

    for path in (args.reference, args.compared):
        if not path.is_dir():
            raise GaussianFusionError(f"{path}: not a folder of tiles; M3C2 in tiles takes both epochs as folders "
                                      "(`gaussianfusion tile CLOUD -o FOLDER`)")
    if args.core is not None:
        raise GaussianFusionError(f"{args.core}: --core does not apply to tiles (their core points are the "
                                  "reference's voxels of the cylinder radius)")
    if args.output is None:
        raise GaussianFusionError("M3C2 in tiles writes a folder of tiles: give -o FOLDER")
    params = M3C2Params(args.normal_radius, args.cylinder_radius, args.cylinder_halflength, args.registration_error)
    started = time.perf_counter()
    with _progress_bar("m3c2 (tiles)", enabled=not args.json) as progress:
        change = change_tiles(args.reference, args.compared, args.output, params, progress=progress)
    summary = {"core_points": change.points, "tiles": len(change.tiles), "significant": change.significant,
               "undefined": change.undefined, "mean_distance": _finite_or_none(change.mean_distance),
               "normal_radius": change.normal_radius, "cylinder_radius": change.cylinder_radius,
               "cylinder_halflength": change.cylinder_halflength, "reach": change.reach,
               "seconds": time.perf_counter() - started}
    return _summarised(args, summary, f"{args.output}: {change.points} core points in {len(change.tiles)} tiles, "
                                      f"{change.significant} significant, {change.undefined} undefined; mean distance "
                                      f"{change.mean_distance:.4g}; normal radius {change.normal_radius:.4g}, cylinder "
                                      f"radius {change.cylinder_radius:.4g}, half-length "
                                      f"{change.cylinder_halflength:.4g} in {summary['seconds']:.1f} s")


def _tile(args) -> int:
    from gaussianfusion_core.io import tile_cloud

    with _progress_bar("tile", enabled=not args.json) as progress:
        tiled = tile_cloud(args.cloud, args.output, args.size, args.halo, progress=progress)
    if args.json:
        print(tiled.to_json())
    else:
        biggest = max((entry.points for entry in tiled.tiles), default=0)
        print(f"{tiled.points} points in {len(tiled.tiles)} tiles of {args.size:g} with {args.halo:g} halos "
              f"(grid {tiled.grid.shape[0]} × {tiled.grid.shape[1]}; at most {biggest} points in a tile with its "
              f"halo) → {args.output}")
    return 0


def _prepare(args) -> int:
    import dataclasses

    from gaussianfusion_core.prep import PreparationParams
    from gaussianfusion_core.tiled_stages import prepare_tiles

    given = {"normals_k": args.normals_k, "outlier_k": args.outlier_k, "multiplier": args.multiplier}
    params = PreparationParams(**{name: value for name, value in given.items() if value is not None})
    started = time.perf_counter()
    with _progress_bar("prepare (tiles)", enabled=not args.json) as progress:
        prepared = prepare_tiles(args.tiles, args.output, params, args.towards, progress=progress)
    seconds = time.perf_counter() - started
    summary = {**dataclasses.asdict(prepared), "seconds": seconds}
    return _summarised(args, summary, f"{args.output}: {prepared.points} points in {len(prepared.tiles)} tiles, "
                                      f"{prepared.outliers} outliers (mean distance to {prepared.outlier_k} "
                                      f"neighbours > {prepared.threshold:.3g}), normals of {prepared.normals_k} "
                                      f"in {seconds:.1f} s")


def _downsample(args) -> int:
    import dataclasses

    from gaussianfusion_core.tiled_stages import downsample_tiles

    started = time.perf_counter()
    with _progress_bar("downsample (tiles)", enabled=not args.json) as progress:
        result = downsample_tiles(args.tiles, args.output, args.voxel, progress=progress)
    seconds = time.perf_counter() - started
    return _summarised(args, {**dataclasses.asdict(result), "seconds": seconds},
                       f"{args.output}: {result.points} voxels of {args.voxel:g} in {len(result.tiles)} tiles "
                       f"in {seconds:.1f} s")


def _fuse(args) -> int:
    import dataclasses

    from gaussianfusion_core.flight import load_manifest
    from gaussianfusion_core.integrate import raster_sources
    from gaussianfusion_core.tiled_stages import fuse_tiles
    from gaussianfusion_core.tiled_transfer import align_cloud_tiles, placed_clouds, second_modalities

    manifest = load_manifest(args.flight)
    sampling = args.sampling or manifest.params("fused_cloud").sampling
    aligned = args.aligned or args.output.with_name(f"{args.output.name}-aligned")
    started = time.perf_counter()
    alignments, clouds = {}, []
    with _progress_bar("fuse (tiles)", enabled=not args.json) as progress:
        if second_modalities(manifest):
            alignments = align_cloud_tiles(args.tiles, second_modalities(manifest), aligned,
                                           manifest.params("tiles").registration_sample,
                                           manifest.params("aligned_clouds"), manifest.crs, progress=progress,
                                           sfm=manifest.params("sensor_clouds"))
            clouds = placed_clouds(aligned, args.tiles, manifest.crs, manifest.params("sensor_clouds").tau_scale)
        fusion = fuse_tiles(args.tiles, args.output, raster_sources(manifest), sampling, manifest.crs,
                            progress=progress, clouds=clouds)
    seconds = time.perf_counter() - started
    given = "; ".join(f"{source}: {count} points" for source, count in zip(fusion.clouds + fusion.sources,
                                                                           fusion.transferred + fusion.known))
    registered = "".join(f"; {modality} registered on {a.sampled[0]:,} and {a.sampled[1]:,} sampled points, "
                         f"{a.registration['verdict']} (fitness {a.registration['fitness']:.3f}, inlier RMSE "
                         f"{a.registration['inlier_rmse']:.3g})" for modality, a in alignments.items())
    return _summarised(args, {**dataclasses.asdict(fusion), "seconds": seconds,
                              "registrations": {modality: a.registration for modality, a in alignments.items()}},
                       f"{args.output}: {fusion.points} points in {len(fusion.tiles)} tiles, "
                       f"{given or 'no cloud or raster input'} ({sampling}){registered} in {seconds:.1f} s; "
                       f"open {args.output / 'fused.copc.laz'} in QGIS")


def _triple(text: str) -> tuple[float, float, float]:
    """``X,Y,Z`` → three floats (an argparse type: a bad value is argparse's one-line error)."""
    values = text.split(",")
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z, got {text!r}")
    try:
        return tuple(float(value) for value in values)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected three numbers X,Y,Z, got {text!r}") from None


def _distance(text: str) -> float | str:
    from gaussianfusion_core.thermal import RANGEFINDER

    return text if text == RANGEFINDER else float(text)


def _thermal(args) -> int:
    from gaussianfusion_core.io.raster import write_single_band_tiff
    from gaussianfusion_core.thermal import MEASUREMENT_PARAMETERS, ThermalParams, read_thermal

    params = ThermalParams(backend=args.backend, dji_sdk=args.dji_sdk, approximate=args.approximate,
                           **{name: getattr(args, name) for name in MEASUREMENT_PARAMETERS})
    cameras = set()
    for path in args.frames:  # one frame at a time: memory stays that of one frame
        frame = read_thermal(path, params=params)
        cameras.add(frame.camera)
        if len(cameras) > 1:
            raise GaussianFusionError(f"{path}: a mix of thermal cameras ({', '.join(sorted(cameras))})")
        meta = frame.metadata
        if args.output_dir is not None:
            tags = {"unit": "degC", "camera": frame.camera, "backend": meta.get("backend"),
                    "conversion": meta.get("conversion"), "approximate": meta.get("approximate"),
                    "measurement": json.dumps(meta.get("measurement", {}))}
            write_single_band_tiff(frame.celsius, args.output_dir / f"{frame.path.stem}_celsius.tif", tags)
        finite = frame.celsius[np.isfinite(frame.celsius)]
        row = {"frame": str(frame.path), "camera": frame.camera, "model": meta.get("model"),
               "format": meta.get("format"), "backend": meta.get("backend"), "conversion": meta.get("conversion"),
               "approximate": meta.get("approximate"), "measurement": meta.get("measurement", {}),
               "embedded": meta.get("embedded", {}), "distance_source": meta.get("distance_source"),
               "pose": frame.pose.as_dict(), "notes": meta.get("notes", []),
               "width": frame.celsius.shape[1], "height": frame.celsius.shape[0],
               "pixels_without_temperature": int(frame.celsius.size - finite.size),
               "min": float(finite.min()), "max": float(finite.max()), "mean": float(finite.mean())}
        approximate = " APPROXIMATION" if row["approximate"] else ""
        print(json.dumps(row) if args.json else
              f"{frame.path.name}: {row['camera']} {row['width']}×{row['height']}, "
              f"{row['min']:.2f}–{row['max']:.2f} °C (mean {row['mean']:.2f}) by {row['backend']}{approximate}, "
              + ", ".join(f"{k} {v:g}" for k, v in row["measurement"].items()))
    return 0


def _cluster(args) -> int:
    from gaussianfusion_assets.measure import measured
    from gaussianfusion_core.cluster import cluster_params, clustering_row, cost_row
    from gaussianfusion_core.encoders import embed_cloud, get_encoder
    from gaussianfusion_core.io import read_cloud, write_cloud

    try:
        ignore = tuple(int(code) for code in args.ignore_classes.split(",") if code.strip())
    except ValueError:
        raise GaussianFusionError(f"--ignore-classes: not a list of class numbers: {args.ignore_classes!r}") from None
    get_encoder(args.encoder)
    options = dict(_name_value(text, "--param") for text in args.param)
    if args.k is not None:
        options["k"] = args.k
    params = cluster_params(args.clusterer, seed=args.seed, sample_size=args.sample_size,
                            reduce_dims=args.reduce_dims, **options)
    if args.cloud.is_dir():
        return _cluster_tiles(args, params, ignore)
    if args.embedding is not None:
        raise GaussianFusionError(f"{args.cloud}: --embedding is for a folder of tiles; a cloud is embedded "
                                  "with --encoder")
    cloud = read_cloud(args.cloud)
    with _progress_bar(args.encoder, enabled=not getattr(args, "json", False)) as progress:
        run = embed_cloud(cloud, args.encoder, weights=args.weights, progress=progress)
    with measured() as cost:
        clustering, row = clustering_row(run.embedding.values, cloud.xyz, cloud.attrs.get("classification"),
                                         [params], ignore)
    write_cloud(cloud.with_attrs(cluster=clustering.labels), args.output)
    row = {**row, **cost_row(args.encoder, args.clusterer, len(cloud), cost["seconds"], cost["peak_ram_mb"],
                             run.seconds)}
    scores = f", ARI {row['ari']:.3f}, mIoU {row['miou']:.3f}" if "ari" in row else ""
    return _summarised(args, row, f"{args.output}: {len(cloud)} points in {row['clusters']} clusters "
                                  f"({row['noise %']:.1f} % noise){scores}")


def _cluster_tiles(args, params, ignore: tuple[int, ...]) -> int:
    """``cluster`` of a folder of tiles over its tiled embedding, in this process."""
    from gaussianfusion_core.tiled_evaluation import INTERNAL_SCORES, tiled_clustering_row
    from gaussianfusion_core.tiled_stages import cluster_tiles

    if args.embedding is None:
        raise GaussianFusionError(f"{args.cloud}: a folder of tiles is clustered over its embedding: give "
                                  "--embedding FOLDER (from `gaussianfusion embed TILES`)")
    if args.weights is not None:
        raise GaussianFusionError(f"{args.cloud}: --weights does not apply to tiles (their embedding is given)")
    started = time.perf_counter()
    with _progress_bar(f"{args.clusterer} (tiles)", enabled=not args.json) as progress:
        clustering = cluster_tiles(args.cloud, args.embedding, args.output, params, progress=progress, ignore=ignore)
    seconds = time.perf_counter() - started
    with _progress_bar("scores (tiles)", enabled=not args.json) as progress:
        row = tiled_clustering_row(args.embedding, args.output, progress=progress)
    summary = {"clusterer": args.clusterer, "points": clustering.points, "tiles": len(clustering.tiles),
               "clusters": clustering.clusters, "noise %": clustering.noise_percent, "seconds": seconds,
               **{key: clustering.chosen[key] for key in ("k", "eps", "min_cluster_size") if key in clustering.chosen},
               **{key: row[key] for key in INTERNAL_SCORES},
               **{key: clustering.scores[key] for key in ("ari", "nmi", "miou") if clustering.scores}}
    scores = f", silhouette {row['silhouette']:.3f}" + (f", ARI {summary['ari']:.3f}, mIoU {summary['miou']:.3f}"
                                                        if clustering.scores else "")
    return _summarised(args, summary, f"{args.output}: {clustering.points} points in {clustering.clusters} clusters "
                                      f"({clustering.noise_percent:.1f} % noise){scores} by {args.clusterer} in "
                                      f"{len(clustering.tiles)} tiles in {seconds:.1f} s")


def _name_value(text: str, option: str) -> tuple[str, object]:
    """``NAME=VALUE`` → (name, value as JSON when it parses — numbers, lists, true/false — else the text)."""
    name, sep, value = text.partition("=")
    if not sep or not name.strip():
        raise GaussianFusionError(f"{option}: expected NAME=VALUE, got {text!r}")
    try:
        return name.strip(), json.loads(value)
    except ValueError:
        return name.strip(), value


def _embed(args) -> int:
    import pandas as pd

    from gaussianfusion_core.encoders import embed_cloud, encoder_params, get_encoder, training
    from gaussianfusion_core.io import read_cloud
    from gaussianfusion_core.io.atomic import atomic_path

    spec = get_encoder(args.encoder)
    options = {"seed": args.seed, "steps": args.steps, "device": args.device, "patch_points": args.patch_points}
    if not spec.learned and (any(v is not None for v in options.values()) or args.weights):
        raise GaussianFusionError(f"encoder {args.encoder!r} is not trained: --seed, --steps, --device, "
                                  "--patch-points and --weights do not apply")
    if args.cloud.is_dir():
        return _embed_tiles(args)
    if args.fused is not None:
        raise GaussianFusionError(f"{args.cloud}: --fused applies to a folder of tiles, not to a cloud")
    if args.output.suffix.lower() != ".parquet":
        raise GaussianFusionError(f"{args.output}: the embedding is written as Parquet; name it .parquet")
    params = encoder_params(args.encoder, **options) if spec.learned and args.weights is None else None
    cloud = read_cloud(args.cloud)
    started = time.perf_counter()
    with _progress_bar(args.encoder, enabled=not getattr(args, "json", False)) as progress:
        run = embed_cloud(cloud, args.encoder, params, weights=args.weights, progress=progress)
    seconds = time.perf_counter() - started
    with atomic_path(args.output) as temporary:
        pd.DataFrame(run.embedding.values, columns=list(run.embedding.names)).to_parquet(temporary, index=False)
    card = run.trained.card if run.trained is not None else {}
    if run.trained is not None and args.weights is None:
        for suffix, content in ((".safetensors", training.weights_bytes(run.trained)),
                                (".model.json", training.card_bytes(run.trained))):
            with atomic_path(args.output.with_suffix(suffix)) as temporary:
                temporary.write_bytes(content)
    losses = card.get("loss") or [None]
    summary = {"encoder": args.encoder, "points": len(cloud), "dims": int(run.embedding.values.shape[1]),
               "steps": card.get("steps", 0), "loss_first": losses[0], "loss_last": losses[-1],
               "seconds": seconds, "device": card.get("device", "cpu"),
               "stage_seconds": run.seconds}
    trained = f", {summary['steps']} steps, loss {losses[0]:.4f} → {losses[-1]:.4f}" if losses[0] is not None else ""
    return _summarised(args, summary, f"{args.output}: {len(cloud)} points × {summary['dims']} dims by "
                                      f"{args.encoder}{trained} in {seconds:.1f} s on {summary['device']}")


def _embed_tiles(args) -> int:
    """``embed`` of a folder of tiles, in this process: the descriptors tile by tile; a learned
    encoder trained on a seeded sample of whole tiles of ``--fused`` (or loaded with its record),
    then every tile embedded on tile + halo (``tiled_encoders``)."""
    from gaussianfusion_core.encoders import encoder_params, get_encoder, training
    from gaussianfusion_core.io.atomic import atomic_path
    from gaussianfusion_core.tiled_encoders import TRAINING_RECORD, TiledTraining, embed_learned_tiles, train_on_tiles
    from gaussianfusion_core.tiled_stages import embed_tiles

    started = time.perf_counter()
    summary = {}
    with _progress_bar(f"{args.encoder} (tiles)", enabled=not args.json) as progress:
        if not get_encoder(args.encoder).learned:
            if args.fused is not None:
                raise GaussianFusionError(f"encoder {args.encoder!r} describes the LiDAR tiles themselves: "
                                          "--fused applies to a learned encoder")
            embedding = embed_tiles(args.cloud, args.output, args.encoder, progress=progress)
        else:
            if args.fused is None:
                raise GaussianFusionError(f"{args.cloud}: a learned encoder embeds the tiled fused cloud over these "
                                          "tiles: give --fused FOLDER (`gaussianfusion fuse` wrote it)")
            if args.weights is None:
                options = {"seed": args.seed, "steps": args.steps, "device": args.device,
                           "patch_points": args.patch_points}
                trained, record = train_on_tiles(args.fused, args.encoder, encoder_params(args.encoder, **options),
                                                 args.sample, progress=progress)
                weights = training.weights_bytes(trained)
                card = trained.card
            else:
                record_path = args.weights.with_suffix(".tiled_training.json")
                if not record_path.is_file():
                    raise GaussianFusionError(f"{record_path}: no record of the training beside --weights "
                                              f"(the {TRAINING_RECORD} that `embed` of tiles writes)")
                weights, record, card = args.weights.read_bytes(), TiledTraining.from_json(record_path.read_bytes()), {}
            embedding = embed_learned_tiles(args.cloud, args.fused, args.output, weights, record, progress=progress)
            if args.weights is None:
                for suffix, content in ((".safetensors", weights), (".model.json", training.card_bytes(trained)),
                                        (".tiled_training.json", record.to_json())):
                    with atomic_path(args.output.with_suffix(suffix)) as temporary:
                        temporary.write_bytes(content)
            summary = {"steps": card.get("steps", 0), "sample_points": record.points, "reach": record.reach}
    seconds = time.perf_counter() - started
    summary = {"encoder": args.encoder, "points": embedding.points, "dims": len(embedding.names),
               "tiles": len(embedding.tiles), "seconds": seconds, **summary}
    return _summarised(args, summary, f"{args.output}: {embedding.points} points × {summary['dims']} dims by "
                                      f"{args.encoder} in {len(embedding.tiles)} tiles in {seconds:.1f} s")


def _splats(args) -> int:
    from gaussianfusion_core.io import read_cloud
    from gaussianfusion_core.splat.files import write_splats
    from gaussianfusion_core.splat.initialise import SplatParams, automatic_colouring, splats_from_cloud

    SplatParams(k=args.k, colour=args.colour)
    cloud = read_cloud(args.cloud)
    colour = automatic_colouring(cloud) if args.colour == "auto" else args.colour
    params = SplatParams(k=args.k, colour=colour)
    started = time.perf_counter()
    try:
        splats = splats_from_cloud(cloud, params)
    except GaussianFusionError as error:
        raise GaussianFusionError(f"{args.cloud}: {error}") from None
    write_splats(splats, args.output)
    unknown = int(len(splats) - splats.extras["colour_known"].sum())
    summary = {"splats": len(splats), "sh_degree": splats.sh_degree, "colour": colour,
               "unknown_colour": unknown, "extras": sorted(splats.extras), "seconds": time.perf_counter() - started,
               "output": str(args.output)}
    return _summarised(args, summary, f"{args.output}: {len(splats)} splats coloured by {colour} ({unknown} of "
                                      f"unknown colour, drawn magenta) in {summary['seconds']:.1f} s")


def _render_views(args) -> int:
    """``render`` of a folder of tiled splats through the cameras of a COLMAP model, each view from
    the tiles it may see, in this process."""
    import dataclasses

    from gaussianfusion_core.splat.frames import model_cameras, read_colmap_model
    from gaussianfusion_core.splat.tiled import splats_frame
    from gaussianfusion_core.splat.tiled_views import VIEWS_INDEX, render_views

    given = [option for option, value in (("--view", args.view), ("--gsd", args.gsd), ("--height", args.height))
             if value is not None]
    if given:
        raise GaussianFusionError(f"{args.splats}: a folder of tiled splats is seen through the --colmap model's "
                                  f"cameras (--image, --width, --mode); {', '.join(given)} does not apply")
    origin, crs = splats_frame(args.splats)
    cameras = model_cameras(read_colmap_model(args.colmap), origin, crs, [args.image] if args.image else None)
    cameras = [dataclasses.replace(camera.resized(args.width) if args.width else camera, name=Path(camera.name).stem)
               for camera in cameras]
    started = time.perf_counter()
    with _progress_bar("views (tiles)", enabled=not args.json) as progress:
        made = render_views(args.splats, cameras, args.output, args.mode, progress=progress)
    summary = {**dataclasses.asdict(made), "seconds": time.perf_counter() - started}
    read = sum(view.tiles_read for view in made.views) / len(made.views)
    return _summarised(args, summary, f"{args.output / VIEWS_INDEX}: {len(made.views)} views of {made.tiles} tiles of "
                                      f"splats ({read:.1f} tiles read a view), {args.mode} mode, in "
                                      f"{summary['seconds']:.1f} s")


def _render_orthomosaic(args) -> int:
    """``render`` of a folder of tiled splats: their orthomosaic, window by window in this process."""
    from gaussianfusion_core.splat.orthomosaic import ORTHOMOSAIC_VRT, render_orthomosaic

    if args.colmap is not None:
        return _render_views(args)
    given = [option for option, value in (("--view", args.view), ("--image", args.image),
                                          ("--width", args.width), ("--height", args.height)) if value is not None]
    if given or args.mode != "alpha":
        raise GaussianFusionError(f"{args.splats}: a folder of tiled splats is rendered straight down onto a grid "
                                  f"(alpha compositing, --gsd) or through --colmap cameras; "
                                  f"{', '.join(given) or '--mode'} does not apply")
    started = time.perf_counter()
    with _progress_bar("orthomosaic", enabled=not args.json) as progress:
        made = render_orthomosaic(args.splats, args.output, args.gsd, progress=progress)
    summary = {"gsd": made.gsd, "width": made.width, "height": made.height, "windows": len(made.tiles),
               "covered_pixels": made.covered, "seconds": time.perf_counter() - started}
    return _summarised(args, summary, f"{args.output / ORTHOMOSAIC_VRT}: {made.width} × {made.height} px of "
                                      f"{made.gsd:.4g} in {len(made.tiles)} windows, {made.covered:,} pixels covered, "
                                      f"in {summary['seconds']:.1f} s")


def _render(args) -> int:
    from gaussianfusion_core.splat.camera import nadir_view, oblique_views
    from gaussianfusion_core.splat.files import read_splats, render_rgba, write_png
    from gaussianfusion_core.splat.gaussians import RENDER_MODES
    from gaussianfusion_core.splat.rasterise import gaussians_from_splats, render

    if args.mode not in RENDER_MODES:
        raise GaussianFusionError(f"--mode {args.mode!r}: use {' or '.join(RENDER_MODES)}")
    if args.splats.is_dir():
        return _render_orthomosaic(args)
    if args.gsd is not None:
        raise GaussianFusionError(f"{args.splats}: --gsd is for a folder of tiled splats (an orthomosaic)")
    if args.output.suffix.lower() != ".png":
        raise GaussianFusionError(f"{args.output}: renders are written as PNG; name it .png")
    splats = read_splats(args.splats)
    if not len(splats):
        raise GaussianFusionError(f"{args.splats}: holds no splats")
    if args.colmap is not None:
        from gaussianfusion_core.splat.frames import model_cameras, read_colmap_model

        if args.view is not None:
            raise GaussianFusionError("--view and --colmap: give one of them")
        cameras = model_cameras(read_colmap_model(args.colmap), splats.origin, splats.crs,
                                [args.image] if args.image else None)
        cameras = [camera.resized(args.width) for camera in cameras] if args.width else cameras
    elif args.image:
        raise GaussianFusionError("--image needs --colmap MODEL_DIR")
    elif (args.view or "nadir") == "nadir":
        cameras = [nadir_view(splats.centres, args.width or 1024, args.height)]
    else:
        width = args.width or 1024
        obliques = {camera.name: camera for camera in oblique_views(splats.centres, width=width,
                                                                     height=args.height or width * 3 // 4)}
        if args.view != "oblique" and args.view not in obliques:
            raise GaussianFusionError(f"--view {args.view!r}: use nadir, oblique or one of {', '.join(obliques)}")
        cameras = list(obliques.values()) if args.view == "oblique" else [obliques[args.view]]
    started, pairs, images = time.perf_counter(), 0, []
    gaussians = gaussians_from_splats(splats)
    with _progress_bar("render", enabled=not getattr(args, "json", False)) as progress:
        renders = [render(gaussians, camera, args.mode,
                          progress=lambda done, total, name=camera.name: progress(name, done, total, None))
                   for camera in cameras]
    for out in renders:
        pairs += out.pairs
        images.append(render_rgba(out.image.numpy(), out.coverage.numpy(), args.mode))
    write_png(_tiled(images), args.output)
    summary = {"views": [camera.name for camera in cameras], "width": cameras[0].width, "height": cameras[0].height,
               "splats": len(splats), "pairs": pairs, "mode": args.mode, "seconds": time.perf_counter() - started,
               "output": str(args.output)}
    return _summarised(args, summary, f"{args.output}: {', '.join(summary['views'])} of {len(splats)} splats, "
                                      f"{summary['width']} × {summary['height']} px, {args.mode} mode, in "
                                      f"{summary['seconds']:.1f} s")


def _tiled(images: list[np.ndarray], columns: int = 6) -> np.ndarray:
    """RGBA images side by side (up to ``columns`` a row; transparent where a row is short)."""
    if len(images) <= columns and len({image.shape for image in images}) == 1:
        return np.concatenate(images, axis=1)
    height, width = max(image.shape[0] for image in images), max(image.shape[1] for image in images)
    rows = -(-len(images) // columns)
    sheet = np.zeros((rows * height, min(columns, len(images)) * width, 4), dtype=images[0].dtype)
    for index, image in enumerate(images):
        top, left = (index // columns) * height, (index % columns) * width
        sheet[top:top + image.shape[0], left:left + image.shape[1]] = image
    return sheet


def _optimise_fields() -> dict:
    """The command-line options of ``optimise-splats``: OptimiseParams' fields and defaults."""
    from dataclasses import fields

    from gaussianfusion_core.splat.optimise import OptimiseParams

    shown = ("steps", "seconds", "seed", "holdout_every", "max_width", "sh_degree")
    return {f.name: f.default for f in fields(OptimiseParams) if f.name in shown}


def _optimise_splats(args) -> int:
    from gaussianfusion_core.splat.files import read_splats, write_splats
    from gaussianfusion_core.splat.frames import read_colmap_model
    from gaussianfusion_core.splat.optimise import OptimiseParams, held_out_scores, optimise, posed_split

    params = OptimiseParams(**{name: getattr(args, name) for name in _optimise_fields()})
    if args.splats.is_dir():
        return _optimise_tiled_splats(args, params)
    if args.output.suffix.lower() not in (".ply", ".spz"):
        raise GaussianFusionError(f"{args.output}: optimised splats are written as .ply or .spz")
    splats = read_splats(args.splats)
    training, held_out, values = posed_split(read_colmap_model(args.colmap), args.images, splats, params)
    with _progress_bar("optimise", enabled=not getattr(args, "json", False)) as progress:
        result = optimise(splats, training, params, values,
                          progress=lambda step, steps, loss: progress("steps", step, steps, loss))
    write_splats(result.splats, args.output)
    rows = held_out_scores(splats, result.splats, held_out, values, training)
    summary = {"frames": values.kind, "training_frames": len(training), **_held_out_means(rows),
               "splats_before": len(splats), "splats_after": len(result.splats), "steps": result.steps,
               "ended_by": result.ended_by, "seconds": result.seconds, "steps_per_second": result.steps_per_second,
               "per_frame": rows, "output": str(args.output)}
    return _summarised(args, summary, f"{args.output}: {len(result.splats)} splats after {result.steps} steps "
                                      f"({result.seconds:.1f} s); {_held_out_line(summary)}")


def _optimise_tiled_splats(args, params) -> int:
    """``optimise-splats`` of a folder of tiled splats: fitted tile by tile into the folder ``-o``."""
    import dataclasses

    from gaussianfusion_core.splat.frames import image_reader, read_colmap_model
    from gaussianfusion_core.splat.tiled import splats_frame
    from gaussianfusion_core.splat.tiled_optimise import PosedImages, optimise_tiles, tiled_held_out_scores

    if args.output.suffix.lower() in (".ply", ".spz"):
        raise GaussianFusionError(f"{args.output}: a folder of tiled splats is optimised into a folder; name one")
    origin, crs = splats_frame(args.splats)
    posed = PosedImages(read_colmap_model(args.colmap), image_reader(args.images)[1], origin, crs, params.max_width)
    training, held_out = posed.split(params.holdout_every)
    with _progress_bar("optimise", enabled=not getattr(args, "json", False)) as progress:
        record = optimise_tiles(args.splats, posed.frames(training), args.output, params, progress=progress)
    rows = tiled_held_out_scores(args.splats, args.output, posed.frames(held_out))
    summary = {"frames": record.kind, "training_frames": len(training), **_held_out_means(rows),
               "tiles": len(record.tiles), "splats_after": record.splats,
               "seconds": sum(fit.seconds for fit in record.tiles),
               "per_tile": [dataclasses.asdict(fit) for fit in record.tiles], "per_frame": rows,
               "output": str(args.output)}
    return _summarised(args, summary, f"{args.output}: {record.splats} splats in {len(record.tiles)} tiles fitted "
                                      f"tile by tile; {_held_out_line(summary)}")


def _held_out_means(rows: list[dict]) -> dict:
    """The held-out frames' names and their mean PSNR and SSIM, init-only and optimised."""
    return {"held_out_frames": [row["frame"] for row in rows],
            **{key: float(np.mean([row[key] for row in rows]))
               for key in ("init_psnr_db", "optimised_psnr_db", "init_ssim", "optimised_ssim")}}


def _held_out_line(summary: dict) -> str:
    return (f"held-out PSNR {summary['init_psnr_db']:.2f} → {summary['optimised_psnr_db']:.2f} dB, SSIM "
            f"{summary['init_ssim']:.3f} → {summary['optimised_ssim']:.3f} over {len(summary['held_out_frames'])} frames")


def _encoders(args) -> int:
    from dataclasses import asdict

    from gaussianfusion_core.cluster import CLUSTERERS
    from gaussianfusion_core.encoders import ENCODERS

    for name, spec in ENCODERS.items():
        print(f"{name:18} {'learned' if spec.learned else 'descriptor':10} {spec.summary}")
    for name, spec in CLUSTERERS.items():
        defaults = ", ".join(f"{key} = {value}" for key, value in asdict(spec.params()).items())
        print(f"{name:18} {'clusterer':10} {spec.summary} ({defaults})")
    return 0


def _summarised(args, summary: dict, line: str) -> int:
    """Print ``summary`` as one JSON object with ``--json``, else the one ``line``; exit code 0."""
    print(json.dumps(summary, default=float) if args.json else line)
    return 0


class _progress_bar:
    """A rich progress bar on a terminal's stderr for a long command (training, embedding, SfM,
    registration, rendering, optimisation); yields the core's progress callback. Nothing is drawn
    when stderr is not a terminal (piped, CI) or when ``enabled`` is false (``--json``)."""

    def __init__(self, label: str, enabled: bool = True):
        self.label = label
        self.enabled = enabled and sys.stderr.isatty()

    def __enter__(self):
        if not self.enabled:
            from gaussianfusion_core.progress import silent

            return silent
        from rich.console import Console
        from rich.progress import Progress

        self.bar = Progress(transient=True, console=Console(stderr=True))
        self.bar.__enter__()
        self.tasks = {}

        def progress(stage: str, done: int, total: int, loss) -> None:
            if stage not in self.tasks:
                self.tasks[stage] = self.bar.add_task(f"{self.label} {stage}", total=total)
            suffix = f" (loss {loss:.4f})" if loss is not None else ""
            self.bar.update(self.tasks[stage], completed=done, description=f"{self.label} {stage}{suffix}")
        return progress

    def __exit__(self, *exc):
        if self.enabled:
            self.bar.__exit__(*exc)


def _transfer(args) -> int:
    from gaussianfusion_core.integrate import merged
    from gaussianfusion_core.io import read_cloud, write_cloud
    from gaussianfusion_core.transfer import InterpolationParams, interpolate

    source, target = read_cloud(args.source), read_cloud(args.target)
    _warn_unknown_crs((args.source, source.crs), (args.target, target.crs))
    names = [name.strip() for name in args.attrs.split(",") if name.strip()]
    chosen = {"sigma_factor": args.sigma_factor} if args.sigma_factor is not None else {}
    params = InterpolationParams(k=args.k, guide=args.guide, max_distance=args.max_distance, metric=args.metric,
                                 **chosen)
    moved = interpolate(source, target, names, args.method, params)
    result = merged(target, moved.values, moved.confidence > 0)
    write_cloud(result.with_attrs(confidence=moved.confidence), args.output)
    print(f"{args.output}: {len(target)} points, {', '.join(names)} by {args.method}; "
          f"{int((moved.confidence == 0).sum())} unassigned, {int((moved.confidence == 0.5).sum())} by nearest fallback")
    return 0


def _sfm(args) -> int:
    from gaussianfusion_core.io import write_las
    from gaussianfusion_core.io.atomic import atomic_folder
    from gaussianfusion_core.sfm import reconstruct

    with atomic_folder(args.output_dir) as staging:
        with _progress_bar("sfm", enabled=not getattr(args, "json", False)) as progress:
            result = reconstruct(args.images_dir, staging / "work", args.seed, progress=progress)
        shutil.move(str(staging / "work" / "sparse"), staging / "sparse")
        shutil.move(str(staging / "work" / "models"), staging / "models")
        shutil.rmtree(staging / "work")
        write_las(result.cloud, staging / "cloud.laz")
        report = {"images": result.images, "registered": result.registered,
                  "mean_reprojection_error_px": result.mean_reprojection_error,
                  "georeferenced": result.georeferenced, "scale_ratio_to_gps_baseline": result.scale_ratio,
                  "gps_residual_m": result.gps_residual_m, "points": len(result.cloud),
                  "temperature_spread_median_c": result.temperature_spread_median,
                  "seconds": result.seconds, "message": result.message, "matching": result.matching,
                  "models": result.models}
        report = {key: _finite_or_none(value) if isinstance(value, float) else value for key, value in report.items()}
        (staging / "report.json").write_text(json.dumps(report, indent=2))
    print(f"{args.output_dir}: {result.registered}/{result.images} images registered, {len(result.cloud)} points, "
          f"mean reprojection error {result.mean_reprojection_error:.2f} px; {result.message}")
    return 0


def _materialize(args) -> int:
    from rich.console import Console
    from rich.table import Table

    if args.flights_root is not None:
        os.environ["GAUSSIANFUSION_FLIGHTS"] = str(args.flights_root)
    from gaussianfusion_assets.engine import materialize_flights, quiet_library_logs
    from gaussianfusion_assets.locks import products_lock
    from gaussianfusion_assets.settings import settings_from_environment

    if args.jobs < 1:
        raise GaussianFusionError(f"--jobs {args.jobs}: must be at least 1")
    quiet_library_logs()
    settings = settings_from_environment()
    console = Console(stderr=False)
    started = time.perf_counter()
    # the lock first: a second materialize started at the same moment must not create the
    # Dagster instance's storage at the same time as this one
    with products_lock(settings.products_root, lambda: console.print(
            f"waiting: another materialize is writing into {settings.products_root}")):
        instance = _dagster_instance(settings.dagster_home)
        with _MaterializeProgress(started) as progress:
            outcomes = materialize_flights(instance, settings, args.flights, args.groups, progress=progress,
                                           jobs=args.jobs)
    elapsed = time.perf_counter() - started

    table = Table(title="GaussianFusion flights")
    for column in ("flight", "asset", "status", "seconds"):
        table.add_column(column, justify="right" if column == "seconds" else "left")
    for outcome in outcomes:
        if outcome.status != "not made":
            table.add_row(outcome.flight_id, outcome.asset, outcome.status,
                          f"{outcome.seconds:.2f}" if outcome.status == "materialized" else "—")
    console.print(table)
    for flight_id in dict.fromkeys(outcome.flight_id for outcome in outcomes):
        reasons = sorted({o.error for o in outcomes if o.flight_id == flight_id and o.status == "not made"})
        if reasons:
            count = sum(o.flight_id == flight_id and o.status == "not made" for o in outcomes)
            console.print(f"{flight_id}: {count} assets not made ({'; '.join(reasons)})", markup=False)
    console.print(f"total {elapsed:.1f} s")
    console.print(f"products:         {settings.products_root}", soft_wrap=True)
    console.print(f"Dagster instance: {settings.dagster_home}", soft_wrap=True)
    console.print(f"MLflow store:     {settings.mlflow_tracking_uri}", soft_wrap=True)
    console.print(f"MLflow artifacts: {settings.mlflow_artifacts}", soft_wrap=True)
    skipped = sum(outcome.status == "not run" for outcome in outcomes)
    if skipped:
        console.print(f"{skipped} assets not run: an asset upstream of them failed")
    for outcome in outcomes:
        for line in outcome.warnings:
            print(f"gaussianfusion materialize: warning: {outcome.flight_id}/{outcome.asset}: {line}", file=sys.stderr)
    failures = [outcome for outcome in outcomes if outcome.status == "failed"]
    failed_with: dict[str, list[str]] = {}   # one line per error (a broken manifest fails every root asset alike)
    for outcome in failures:
        failed_with.setdefault(outcome.error, []).append(f"{outcome.flight_id}/{outcome.asset}")
    for error, assets in failed_with.items():
        print(f"gaussianfusion materialize: error: {', '.join(assets)}: {error}", file=sys.stderr)
    if args.report is not None:  # the index links the report asset's pages; other flights get pages that
        # say which products are missing
        _report(argparse.Namespace(flights=args.flights or [], output_dir=args.report, force=False, asset_pages=True))
    return EXIT_BAD_INPUT if failures else 0


def _report(args) -> int:
    from gaussianfusion_assets.assets import PRODUCT_ASSETS
    from gaussianfusion_assets.assets.report import REPORT_FILE, flight_report_page
    from gaussianfusion_assets.resources import MlflowTracker
    from gaussianfusion_assets.settings import settings_from_environment
    from gaussianfusion_core.flight import load_manifest
    from gaussianfusion_core.io.atomic import atomic_path
    from gaussianfusion_core.report import index_html, page_html, page_summary

    settings = settings_from_environment()
    root = settings.products_root
    available = sorted(path.name for path in root.iterdir() if path.is_dir() and not path.name.startswith(".")) \
        if root.is_dir() else []
    wanted = args.flights or available
    missing = [flight for flight in wanted if flight not in available]
    if missing or not wanted:
        raise GaussianFusionError(f"{root / (missing[0] if missing else '')}: no products for "
                                  f"{'flight ' + missing[0] if missing else 'any flight'} (run `gaussianfusion "
                                  f"materialize` first); flights with products: {', '.join(available) or 'none'}")
    instance = _dagster_instance(settings.dagster_home)
    mlflow = MlflowTracker(tracking_uri=settings.mlflow_tracking_uri, artifact_root=str(settings.mlflow_artifacts))
    keys = [key for asset in PRODUCT_ASSETS for key in asset.keys]
    generated = f"made {time.strftime('%Y-%m-%d %H:%M')} from {root}"
    pages, rebuilt = [], 0
    with _status_line() as status:
        for number, flight_id in enumerate(wanted, 1):
            try:
                title = load_manifest(settings.flights_root / flight_id).name
            except GaussianFusionError:
                title = flight_id
            target = args.output_dir / f"{flight_id}.html"
            asset_page = root / flight_id / "report" / REPORT_FILE
            if args.asset_pages and _page_is_current(asset_page, root / flight_id):
                pages.append((page_summary(flight_id, title, root / flight_id),
                              Path(os.path.relpath(asset_page, args.output_dir)).as_posix()))
                print(f"{asset_page}: the report asset's page, current")
                continue
            if not args.force and _page_is_current(target, root / flight_id):
                pages.append((page_summary(flight_id, title, root / flight_id), target.name))
                print(f"{target}: up to date")
                continue
            page = flight_report_page(flight_id, title, root, instance, keys, mlflow,
                                      link_base=lambda path: path.resolve().as_uri(),
                                      progress=lambda section: status(f"report {number}/{len(wanted)} "
                                                                      f"{flight_id}: {section}"))
            with atomic_path(target) as temporary:
                temporary.write_text(page_html(page, generated), encoding="utf-8")
            pages.append((page, target.name))
            rebuilt += 1
            print(f"{target}: {len(page.sections)} sections, {target.stat().st_size / 1e6:.1f} MB")
    index = args.output_dir / "index.html"
    if rebuilt or not index.is_file() or args.force:
        with atomic_path(index) as temporary:
            temporary.write_text(index_html(pages, generated), encoding="utf-8")
    print(f"{args.output_dir / 'index.html'}: {len(pages)} flights")
    return 0


def _page_is_current(page: Path, products: Path) -> bool:
    """Whether ``page`` was written after every product file of its flight (as ``make`` decides)."""
    if not page.is_file():
        return False
    newest = max((path.stat().st_mtime for path in products.rglob("*") if path.is_file()), default=0.0)
    return page.stat().st_mtime >= newest


class _status_line:
    """A one-line rich status on a terminal's stderr (nothing when stderr is piped); yields a
    function that sets its text."""

    def __enter__(self):
        if not sys.stderr.isatty():
            return lambda text: None
        from rich.console import Console

        self.status = Console(stderr=True).status("")
        self.status.__enter__()
        return self.status.update

    def __exit__(self, *exc):
        if hasattr(self, "status"):
            self.status.__exit__(*exc)


class _MaterializeProgress:
    """Live progress of a materialize: on a terminal, a rich bar per flight (assets done of those
    to run, elapsed time) with the running asset and its last logged line; piped, one line per
    finished asset and per logged line, and a "still running" line after ``QUIET_SECONDS`` without
    one. Called with each ``engine.StepProgress``."""

    QUIET_SECONDS = 8.0

    def __init__(self, started: float):
        import threading

        self.started = started
        self.live = sys.stdout.isatty()
        self.last_line, self.running = time.perf_counter(), {}   # flight → (asset, its start)
        self.stop = threading.Event()
        self.watcher = threading.Thread(target=self._still_running, daemon=True)

    def _still_running(self) -> None:
        while not self.stop.wait(1.0):
            if time.perf_counter() - self.last_line >= self.QUIET_SECONDS:
                for flight, (asset, since) in list(self.running.items()):
                    self._line(f"{flight} {asset}: still running ({time.perf_counter() - since:.0f} s)")

    def _line(self, text: str) -> None:
        self.last_line = time.perf_counter()
        print(f"[{self.last_line - self.started:6.1f} s] {text}", flush=True)

    def __enter__(self):
        if not self.live:
            self.watcher.start()
        if self.live:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self.bar = Progress(TextColumn("{task.fields[flight]}"), BarColumn(), MofNCompleteColumn(),
                                TimeElapsedColumn(), TextColumn("{task.description}"), transient=False)
            self.bar.__enter__()
            self.tasks = {}
        return self

    def __call__(self, event) -> None:
        if event.kind == "started":
            self.running[event.flight_id] = (event.asset, time.perf_counter())
        elif event.kind in ("materialized", "failed"):
            self.running.pop(event.flight_id, None)
        if not self.live:
            if event.kind in ("materialized", "failed"):
                self._line(f"{event.flight_id} {event.done}/{event.total} {event.asset} {event.kind}")
            elif event.kind == "planned":
                self._line(f"{event.flight_id}: {event.total} assets to run")
            elif event.kind == "message":
                self._line(f"{event.flight_id} {event.asset}: {event.message.splitlines()[0]}")
            return
        if event.kind == "planned":
            self.tasks[event.flight_id] = self.bar.add_task(
                "up to date" if not event.total else "", total=max(event.total, 1), flight=event.flight_id,
                completed=0 if event.total else 1)
            return
        task = self.tasks[event.flight_id]
        if event.kind == "started":
            self.bar.update(task, description=event.asset)
        elif event.kind == "message":
            self.bar.update(task, description=f"{event.asset}: {event.message.splitlines()[0][:70]}")
        else:
            done = event.done == event.total
            self.bar.update(task, completed=event.done,
                            description="done" if done else f"{event.asset} {event.kind}")

    def __exit__(self, *exc):
        self.stop.set()
        if self.live:
            self.bar.__exit__(*exc)


def _dagster_instance(dagster_home: Path):
    """The persistent Dagster instance under ``dagster_home``, created with the project's dagster.yaml."""
    import dagster as dg

    dagster_home.mkdir(parents=True, exist_ok=True)
    template = Path.cwd() / "dagster.yaml"
    if not (dagster_home / "dagster.yaml").exists() and template.is_file():
        shutil.copyfile(template, dagster_home / "dagster.yaml")
    os.environ["DAGSTER_HOME"] = str(dagster_home)
    return dg.DagsterInstance.get()


if __name__ == "__main__":
    sys.exit(main())
