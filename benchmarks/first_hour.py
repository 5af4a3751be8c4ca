"""The first hour's costs: a clean demo's wall time and where it goes (``demo``: a clean
``gaussianfusion materialize --report`` of every sample flight into fresh stores, once per
``--jobs`` value, with each asset's seconds summed by kind and by flight, and the 30 longest steps), how long each flight's
report page takes to build and how much it weighs (from the products of a finished ``make demo``),
and where a projection's time goes (UMAP and t-SNE, 2D and 3D, on the same 1,000 real points, the
first call with numba's compilation and then once more).

Usage: ``python benchmarks/first_hour.py demo [--jobs 1 2]`` (about 10 minutes per value on 2
cores); ``make demo`` first, then ``python benchmarks/first_hour.py`` (pages and projections, from
the Makefile's stores).
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.run import table  # noqa: E402


def bench_pages() -> None:
    import dagster as dg

    from gaussianfusion_assets.assets import PRODUCT_ASSETS
    from gaussianfusion_assets.assets.report import flight_report_page
    from gaussianfusion_assets.resources import MlflowTracker
    from gaussianfusion_core.report import page_html

    products = Path(os.environ.get("GAUSSIANFUSION_PRODUCTS", REPO / "products"))
    home = Path(os.environ.get("DAGSTER_HOME", REPO / ".dagster"))
    uri = os.environ.get("MLFLOW_TRACKING_URI", f"sqlite:///{REPO / '.mlflow' / 'mlflow.db'}")
    mlflow = MlflowTracker(tracking_uri=uri, artifact_root=str(REPO / ".mlflow" / "artifacts"))
    keys = [key for asset in PRODUCT_ASSETS for key in asset.keys]
    rows = []
    with dg.DagsterInstance.from_config(str(home)) as instance:
        mlflow.experiment_url("warm-up")  # MLflow's store opens once per process: outside the timer
        for flight in sorted(path.name for path in products.iterdir() if (path / "fused_cloud").is_dir()):
            started = time.perf_counter()
            page = flight_report_page(flight, flight, products, instance, keys, mlflow)
            document = page_html(page, "benchmark")
            rows.append([flight, f"{time.perf_counter() - started:.2f}", f"{len(document.encode()) / 1e6:.1f}"])
    table(f"report page of each flight, built from {products}", ["flight", "seconds", "MB"], rows)


def bench_projection_parts() -> None:
    import numpy as np
    import pandas as pd
    import umap
    from openTSNE import TSNE

    embedding = REPO / "products" / "lund" / "embeddings_geometric" / "embedding.parquet"
    data = pd.read_parquet(embedding).to_numpy(np.float32)[:1000]
    rows = []
    for call in ("first", "second"):
        for dimensions in (2, 3):
            started = time.perf_counter()
            umap.UMAP(n_components=dimensions, n_neighbors=15, min_dist=0.1, random_state=42, n_jobs=1,
                      compatibility_layout=True).fit_transform(data)
            umap_seconds = time.perf_counter() - started
            started = time.perf_counter()
            TSNE(n_components=dimensions, perplexity=30, initialization="pca", random_state=42, n_jobs=1,
                 negative_gradient_method="bh").fit(data)
            rows.append([call, f"{dimensions}D", f"{umap_seconds:.2f}", f"{time.perf_counter() - started:.2f}"])
    table(f"one projection's parts: 1,000 points of lund's geometric embedding ({embedding.parent.parent.name}), "
          "one thread each", ["call", "dimensions", "UMAP s", "t-SNE s"], rows)


def bench_clean_demo(jobs: int) -> None:
    """A clean materialize of every sample flight, ``jobs`` at once, into fresh stores (the
    Makefile's install and kernels done), timed from outside; each asset's seconds read back from
    the instance (``engine``'s record of the latest materialization of each)."""
    import dagster as dg

    from gaussianfusion_assets.engine import asset_seconds
    from gaussianfusion_assets.settings import store_environment

    with tempfile.TemporaryDirectory() as folder:
        environment = store_environment(folder)
        environment["GAUSSIANFUSION_FLIGHTS"] = str(REPO / "fixtures" / "flights")
        (Path(folder) / "dagster" / "dagster.yaml").write_text((REPO / "dagster.yaml").read_text())
        command = [sys.executable, "-m", "gaussianfusion_assets.cli", "materialize", "--jobs", str(jobs),
                   "--report", str(Path(folder) / "report")]
        walls = []
        for _ in ("clean", "rerun"):
            started = time.perf_counter()
            done = subprocess.run(command, cwd=REPO, env=environment, capture_output=True, text=True)
            walls.append(time.perf_counter() - started)
            if done.returncode:
                sys.exit(f"materialize failed ({done.returncode}): {done.stderr.strip().splitlines()[-1]}")
            if not walls[1:]:
                total = re.search(r"^total ([\d.]+) s", done.stdout, re.MULTILINE)
        wall, rerun = walls
        by_kind, by_flight, by_step, steps = Counter(), Counter(), Counter(), 0
        with dg.DagsterInstance.from_config(str(Path(folder) / "dagster")) as instance:
            flights = instance.get_dynamic_partitions("flights")
            for flight in flights:
                for asset, value in asset_seconds(instance, flight).items():
                    by_kind[re.sub(r"^(clusters|embeddings|projections|encoder)_.*", r"\1_*", asset)] += value
                    by_flight[flight] += value
                    by_step[f"{flight} / {asset}"] = value
                    steps += 1
    rows = [[kind, f"{value:.1f}"] for kind, value in by_kind.most_common()]
    table(f"clean demo, --jobs {jobs}: {wall:.1f} s wall ({total.group(1) if total else '?'} s materialize), "
          f"{steps} steps, {sum(by_kind.values()):.1f} s in steps; the rerun {rerun:.1f} s; seconds by asset kind",
          ["asset kind", "s"], rows)
    table(f"clean demo, --jobs {jobs}: seconds in steps by flight", ["flight", "s"],
          [[flight, f"{value:.1f}"] for flight, value in by_flight.most_common()])
    table(f"clean demo, --jobs {jobs}: the 30 longest steps", ["flight / asset", "s"],
          [[step, f"{value:.1f}"] for step, value in by_step.most_common(30)])


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("part", nargs="?", choices=["demo", "pages"], default="pages")
    parser.add_argument("--jobs", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    if args.part == "demo":
        for jobs in args.jobs:
            bench_clean_demo(jobs)
    else:
        bench_pages()
        bench_projection_parts()
