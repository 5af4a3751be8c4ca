"""The tiled group's assets on a flight larger than the samples, materialized two ways: the embedded
default against PostgreSQL and a Dask scheduler with its workers, as a cluster would run them.

The flight is ``benchmarks/mosaic.py``'s mosaic at ``--points`` million points: **derived data**,
real IGN LiDAR HD tiles laid side by side at distinct offsets (every point a real measurement),
built outside the timed runs and not committed. Its manifest tiles it (``[tiles] size``,
``halo``) with the geometric encoder and k-means only (``encoders``, ``clusterers``), at every
other default (k-means fitted on a 50,000-point sample, K over 3–10).

Each way runs in a fresh process, into fresh stores, ``materialize_flights(…, ["tiled"])``:
- **embedded**: Dagster's instance and MLflow on SQLite, each tiled step's tiles on a LocalCluster of
  2 single-threaded workers started for that step;
- **servers**: Dagster's instance (``docs/dagster-postgres.yaml``) and MLflow on PostgreSQL, the tiles
  on a ``dask scheduler`` with 2 single-threaded ``dask worker`` processes, all started by this
  script on 127.0.0.1 as the tests start them (``tests/servers.py``) and stopped after.

Per asset: its body's seconds (the asset's ``seconds``), points/s (empty for a table, which records no
points) and its step's peak RSS; per way:
the materialize's wall time, what it adds to the bodies (wall − Σ bodies, and per asset), the peak
RSS of the materializing process and of the largest tile worker (embedded: the LocalClusters'
processes, ``RUSAGE_CHILDREN``; servers: each ``dask worker``, asked through the scheduler).

Usage: ``python benchmarks/tiled_assets.py [--points 5] [--tile 500] [--halo 64] [--folder DIR]`` (the mosaic's sparsest
tiles need a 64 m halo for the descriptors' 60 nearest neighbours at 5M points).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.run import table  # noqa: E402

FLIGHT = "mosaic"
WAYS = ("embedded", "servers")


def write_flight(flights_root: Path, mosaic: str, tile: float, halo: float) -> None:
    (flights_root / FLIGHT / "flight.toml").write_text(
        f'[flight]\nname = "mosaic of real IGN LiDAR HD tiles (derived)"\n\n[inputs.lidar]\ncloud = "{mosaic}"\n\n'
        f'[tiles]\nsize = {tile}\nhalo = {halo}\nencoders = ["geometric"]\nclusterers = ["kmeans"]\n')


def run_way(way: str, flights_root: Path, stores: Path) -> dict:
    """One way's materialize, in this (fresh) process: per asset seconds and peak RSS, the wall."""
    import os

    import dagster as dg

    from gaussianfusion_assets.engine import materialize_flights
    from gaussianfusion_assets.settings import Settings

    servers = []
    try:
        if way == "servers":
            from tests.servers import DaskServers, PostgresServer

            postgres = PostgresServer()
            servers.append(postgres)
            postgres.create_database("dagster")
            os.environ["DAGSTER_POSTGRES_URL"] = postgres.url("dagster", driver="postgresql+psycopg2")
            mlflow_uri = postgres.create_database("mlflow")
            dask = DaskServers(workers=2)
            servers.append(dask)
            (stores / "dagster").mkdir(parents=True)
            (stores / "dagster" / "dagster.yaml").write_text((REPO / "docs" / "dagster-postgres.yaml").read_text())
            settings = Settings(flights_root, stores / "products", stores / "dagster", mlflow_uri, stores / "artifacts",
                                dask_scheduler=dask.address)
        else:
            (stores / "dagster").mkdir(parents=True)
            (stores / "dagster" / "dagster.yaml").write_text((REPO / "dagster.yaml").read_text())
            settings = Settings(flights_root, stores / "products", stores / "dagster",
                                f"sqlite:///{stores / 'mlflow.db'}", stores / "artifacts")
        with dg.DagsterInstance.from_config(str(stores / "dagster")) as instance:
            started = time.perf_counter()
            outcomes = materialize_flights(instance, settings, [FLIGHT], ["tiled"])
            wall = time.perf_counter() - started
            assets = {}
            for outcome in outcomes:
                if outcome.status != "materialized":
                    if outcome.status != "not made":
                        raise SystemExit(f"{outcome.asset}: {outcome.status}: {outcome.error}")
                    continue
                record = instance.fetch_materializations(
                    dg.AssetRecordsFilter(dg.AssetKey(outcome.asset), asset_partitions=[FLIGHT]), limit=1).records[0]
                metadata = record.asset_materialization.metadata
                assets[outcome.asset] = {"seconds": metadata["seconds"].value, "peak_ram_mb": metadata["peak_ram_mb"].value,
                                         "points": metadata["points"].value if "points" in metadata else None}
        if way == "servers":
            from distributed import Client

            with Client(dask.address) as client:
                workers_mb = max(client.run(lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024).values())
        else:
            workers_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    finally:
        for server in reversed(servers):
            server.stop()
    return {"wall": wall, "assets": assets, "process_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "workers_mb": workers_mb}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=float, default=5, help="million points in the mosaic")
    parser.add_argument("--tile", type=float, default=500.0, help="tile edge, m")
    parser.add_argument("--halo", type=float, default=64.0, help="halo width, m")
    parser.add_argument("--folder", type=Path, default=None, help="where the mosaic goes (default: a temporary one)")
    parser.add_argument("--way", choices=WAYS, help=argparse.SUPPRESS)
    parser.add_argument("--flights-root", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--stores", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.way:
        print(json.dumps(run_way(args.way, args.flights_root, args.stores)))
        return
    from benchmarks.mosaic import build_mosaic

    folder = args.folder or Path(tempfile.mkdtemp(prefix="gaussianfusion-tiled-assets-"))
    folder.mkdir(parents=True, exist_ok=True)
    mosaic = folder / "flights" / FLIGHT / f"mosaic_{args.points:g}M.laz"   # a flight's inputs lie in its folder
    mosaic.parent.mkdir(parents=True, exist_ok=True)
    if not mosaic.is_file():
        build_mosaic(mosaic, int(args.points * 1e6))
    write_flight(folder / "flights", mosaic.name, args.tile, args.halo)
    results = {}
    for way in WAYS:
        stores = Path(tempfile.mkdtemp(prefix=f"{way}-", dir=folder))
        done = subprocess.run([sys.executable, __file__, "--way", way, "--flights-root", str(folder / "flights"),
                               "--stores", str(stores)], capture_output=True, text=True, cwd=REPO)
        if done.returncode:
            raise SystemExit(f"{way}: {done.stderr.strip().splitlines()[-1] if done.stderr.strip() else done.returncode}")
        results[way] = json.loads(done.stdout.strip().splitlines()[-1])
    names = list(results["embedded"]["assets"])
    rows = []
    for name in names:
        row = [name]
        for way in WAYS:
            asset = results[way]["assets"][name]
            rate = "" if asset["points"] is None else f"{asset['points'] / asset['seconds']:,.0f}"   # a table: no points
            row += [f"{asset['seconds']:.1f}", rate, f"{asset['peak_ram_mb']:.0f}"]
        rows.append(row)
    for way in WAYS:
        bodies = sum(asset["seconds"] for asset in results[way]["assets"].values())
        rows.append([f"{way}: materialize wall s", f"{results[way]['wall']:.1f}"])
        rows.append([f"{way}: wall − bodies s (per asset)",
                     f"{results[way]['wall'] - bodies:.1f} ({(results[way]['wall'] - bodies) / len(names):.1f})"])
        rows.append([f"{way}: peak RSS MB, materialize / largest tile worker",
                     f"{results[way]['process_mb']:.0f} / {results[way]['workers_mb']:.0f}"])
    table(f"the tiled group on a {args.points:g}M-point mosaic (derived: real IGN tiles side by side), "
          f"{args.tile:g} m tiles, {args.halo:g} m halos, geometric + k-means",
          ["asset", "embedded s", "points/s", "step peak MB", "servers s", "points/s", "step peak MB"],
          [row + [""] * (7 - len(row)) for row in rows])


if __name__ == "__main__":
    main()
