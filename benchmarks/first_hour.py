"""The first hour's costs outside the asset steps' own tables: how long each flight's report page
takes to build and how much it weighs (from the products of a finished ``make demo``), and where a
projection's time goes (UMAP and t-SNE, 2D and 3D, on the same 1,000 real points, the first call
with numba's compilation and then once more).

Usage: ``make demo`` first, then ``python benchmarks/first_hour.py`` (the Makefile's stores).
"""

from __future__ import annotations

import os
import sys
import time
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


if __name__ == "__main__":
    bench_pages()
    bench_projection_parts()
