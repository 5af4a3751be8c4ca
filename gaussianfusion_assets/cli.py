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

from gaussianfusion_core.errors import GaussianFusionError

EXIT_BAD_INPUT = 2


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except GaussianFusionError as error:
        print(f"gaussianfusion {args.command}: error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gaussianfusion", description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    info = commands.add_parser("info", help="points, attributes, CRS, bounds and origin of a cloud or raster")
    info.add_argument("file", type=Path)
    info.add_argument("--json", action="store_true", help="print one JSON object")
    info.set_defaults(run=_info)

    compare = commands.add_parser("compare", help="RMSE, Chamfer, Hausdorff, percentiles and F-score")
    compare.add_argument("cloud1", type=Path)
    compare.add_argument("cloud2", type=Path)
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
    colorize.add_argument("--sampling", choices=("bilinear", "nearest"), default="bilinear")
    colorize.set_defaults(run=_colorize)

    materialize = commands.add_parser("materialize", help="materialize missing or stale flight products")
    materialize.add_argument("--flight", action="append", dest="flights", metavar="ID",
                             help="a flight id (repeatable); default every flight")
    materialize.add_argument("--flights-root", type=Path, help="default $GAUSSIANFUSION_FLIGHTS or fixtures/flights")
    materialize.set_defaults(run=_materialize)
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

    row = compare_clouds(read_cloud(args.cloud1), read_cloud(args.cloud2), args.threshold).as_dict()
    if args.json:
        print(json.dumps(row))
    else:
        for key, value in row.items():
            print(f"{key:<10} {value:.6g}" if isinstance(value, float) else f"{key:<10} {value}")
    return 0


def _colorize(args) -> int:
    from gaussianfusion_core.integrate import colorize
    from gaussianfusion_core.io import read_cloud, read_raster, write_cloud

    cloud, raster = read_cloud(args.cloud), read_raster(args.raster)
    bands = [name.strip() for name in args.bands.split(",")]
    coloured, sample = colorize(cloud, raster, bands, args.sampling)
    write_cloud(coloured.with_attrs(confidence=sample.confidence), args.output)
    unknown = int((sample.confidence == 0).sum())
    print(f"{args.output}: {len(cloud)} points, bands {', '.join(b for b in bands if b)}; "
          f"{unknown} points outside the raster or on no-data (confidence 0)")
    return 0


def _materialize(args) -> int:
    from rich.console import Console
    from rich.table import Table

    if args.flights_root is not None:
        os.environ["GAUSSIANFUSION_FLIGHTS"] = str(args.flights_root)
    from gaussianfusion_assets.engine import materialize_flights
    from gaussianfusion_assets.settings import settings_from_environment

    settings = settings_from_environment()
    instance = _dagster_instance(settings.dagster_home)
    console = Console(stderr=False)
    started = time.perf_counter()
    with console.status("materializing flights…"):
        outcomes = materialize_flights(instance, settings, args.flights)
    elapsed = time.perf_counter() - started

    table = Table(title="GaussianFusion flights")
    for column in ("flight", "asset", "status", "seconds"):
        table.add_column(column, justify="right" if column == "seconds" else "left")
    for outcome in outcomes:
        table.add_row(outcome.flight_id, outcome.asset, outcome.status,
                      f"{outcome.seconds:.2f}" if outcome.status == "materialized" else "—")
    console.print(table)
    console.print(f"total {elapsed:.1f} s")
    console.print(f"products:         {settings.products_root}", soft_wrap=True)
    console.print(f"Dagster instance: {settings.dagster_home}", soft_wrap=True)
    console.print(f"MLflow store:     {settings.mlflow_tracking_uri}", soft_wrap=True)
    console.print(f"MLflow artifacts: {settings.mlflow_artifacts}", soft_wrap=True)
    failures = [outcome for outcome in outcomes if outcome.status == "failed"]
    for message in dict.fromkeys(outcome.error for outcome in failures):
        print(f"gaussianfusion materialize: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT if failures else 0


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
