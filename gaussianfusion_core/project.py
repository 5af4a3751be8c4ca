"""Low-dimensional views of embeddings: UMAP and t-SNE of a seeded sample, and their figures.

UMAP with n_neighbors 15 and min_dist 0.1; t-SNE (openTSNE, Barnes–Hut: faster than FFT at these
sample sizes) with perplexity 30 and PCA initialisation; by default UMAP in 2D and 3D and t-SNE in
2D (``tsne_3d`` on request: on 1,000 points it takes about 3.9 s, UMAP 3D 1.1 s and t-SNE 2D 2.5 s),
all seeded, one thread each so that a seed gives the same views on any machine (openTSNE's
Barnes–Hut gives other coordinates with two threads than with one). Both UMAP views start from one
exact k-nearest-neighbour graph of the sample (a KD-tree's), computed once and handed to UMAP as
its ``precomputed_knn``: UMAP would otherwise build it twice, and compile its own numba search
for it in every process (about 6 s of a first projection's 20). UMAP compiles some of its numba
kernels without numba's cache (UMAP 0.5's fuzzy simplicial set and layout epoch: about 6.5 s in
every new process; which ones changes between releases): the cache of every kernel of
``UMAP_KERNEL_MODULES`` without one is switched on (``cached_umap``), so they compile once, beside
UMAP's module, and later processes load them (``make kernels`` compiles them at install). Figures colour each view
by cluster, height, RGB and temperature when the cloud has them.
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from gaussianfusion_core.constraints import Between, Constrained, SubsetOf
from gaussianfusion_core.errors import InputError


#: The UMAP modules whose numba kernels a projection runs: the fuzzy simplicial set's and the
#: single-threaded layout epoch's (``n_jobs=1``).
UMAP_KERNEL_MODULES = ("umap.umap_", "umap.layouts")

#: Every view a projection can make: method and dimensions.
VIEWS = ("umap_2d", "umap_3d", "tsne_2d", "tsne_3d")


@dataclass(frozen=True)
class ProjectionParams(Constrained):
    """``sample_size`` points projected (seeded by ``seed``) into each of ``views`` (of ``VIEWS``);
    UMAP ``n_neighbors``, ``min_dist``; t-SNE ``perplexity``."""

    sample_size: int = 1_000
    n_neighbors: int = 15
    min_dist: float = 0.1
    perplexity: float = 30.0
    seed: int = 42
    views: tuple[str, ...] = ("umap_2d", "umap_3d", "tsne_2d")

    constraints: ClassVar[dict] = {"sample_size": Between(int, 5), "n_neighbors": Between(int, 2),
                                   "min_dist": Between(float, 0.0), "perplexity": Between(float, 1.0),
                                   "seed": Between(int, 0), "views": SubsetOf(VIEWS)}


@dataclass(frozen=True)
class Projections:
    """``sample`` (S,) point indices; ``views`` name → (S, 2 or 3) coordinates, e.g. ``umap_2d``."""

    sample: np.ndarray
    views: dict


def project(features: np.ndarray, params: ProjectionParams = ProjectionParams()) -> Projections:
    """The ``params.views`` (UMAP and t-SNE, 2D or 3D) of a seeded sample of the rows of
    ``features`` (N, F)."""
    if len(features) < 5:
        raise InputError(None, f"projections need at least 5 points, got {len(features)}")
    sample = projection_sample(len(features), params)
    return Projections(sample, projected_views(features[sample], params))


def projection_sample(points: int, params: ProjectionParams = ProjectionParams()) -> np.ndarray:
    """The rows ``project`` draws of ``points``: ``params.sample_size`` (all when fewer), seeded by
    ``params.seed``, in increasing order."""
    return np.sort(np.random.default_rng(params.seed).choice(points, min(params.sample_size, points), replace=False))


def projected_views(rows: np.ndarray, params: ProjectionParams = ProjectionParams()) -> dict:
    """view name → (S, 2 or 3) coordinates of the sampled ``rows`` (S, F), for each of
    ``params.views`` in ``VIEWS``' order: UMAP over one exact neighbour graph, t-SNE (openTSNE,
    PCA initialisation, Barnes–Hut), both seeded by ``params.seed``."""
    from openTSNE import TSNE

    umap = cached_umap()
    data = np.asarray(rows, dtype=np.float32)
    neighbours = min(params.n_neighbors, len(data) - 1)
    perplexity = min(params.perplexity, (len(data) - 1) / 3)
    views = {}
    graph = None
    for view in (view for view in VIEWS if view in params.views):   # always in VIEWS' order
        method, dimensions = view.split("_")[0], int(view[-2])
        if method == "umap":
            graph = graph or nearest_neighbour_graph(data, neighbours)
            with warnings.catch_warnings():   # no search index with the graph: UMAP's transform() is not used
                warnings.filterwarnings("ignore", message=r"precomputed_knn\[2\]")
                views[view] = umap.UMAP(n_components=dimensions, n_neighbors=neighbours, min_dist=params.min_dist,
                                        random_state=params.seed, n_jobs=1, compatibility_layout=True,
                                        precomputed_knn=(*graph, None)).fit_transform(data)
        else:
            views[view] = np.asarray(TSNE(n_components=dimensions, perplexity=perplexity, initialization="pca",
                                          random_state=params.seed, n_jobs=1,
                                          negative_gradient_method="bh").fit(data))
    return views


def cached_umap():
    """The ``umap`` module, every numba kernel of ``UMAP_KERNEL_MODULES`` that it compiles without
    numba's cache cached like its others (numba's ``Dispatcher.enable_caching``, what
    ``@njit(cache=True)`` does; the same compiled code, kept on disk)."""
    import importlib

    import umap
    from numba.core.caching import NullCache
    from numba.core.dispatcher import Dispatcher

    for module in UMAP_KERNEL_MODULES:
        for kernel in vars(importlib.import_module(module)).values():
            if isinstance(kernel, Dispatcher) and isinstance(kernel._cache, NullCache):
                kernel.enable_caching()
    return umap


def compile_kernels() -> None:
    """Compile UMAP's kernels that ``cached_umap`` caches into numba's cache (a projection of 50 points;
    ``make kernels`` calls this once)."""
    project(np.random.default_rng(0).normal(size=(50, 4)), ProjectionParams(views=("umap_2d",)))


def nearest_neighbour_graph(data: np.ndarray, neighbours: int) -> tuple[np.ndarray, np.ndarray]:
    """Each row's ``neighbours`` nearest rows of ``data`` (S, F), itself first: indices (S, k) int32
    and Euclidean distances (S, k) float32, exact (a KD-tree), as UMAP takes them."""
    from scipy.spatial import cKDTree

    distances, indices = cKDTree(data).query(data, k=neighbours, workers=-1)
    return indices.astype(np.int32), distances.astype(np.float32)


def cloud_colourings(cloud) -> dict[str, np.ndarray]:
    """What a projection is coloured by besides its clusterings, from the sampled points of a cloud
    (``cloud.PointCloud``): their height (m), their RGB (0–1) and temperature (°C) when it has
    them."""
    colourings = {"height": cloud.xyz[:, 2] + cloud.origin[2]}
    if all(band in cloud.attrs for band in ("red", "green", "blue")):
        colourings["RGB"] = np.column_stack([cloud.attrs[band] for band in ("red", "green", "blue")])
    if "temperature" in cloud.attrs:
        colourings["temperature"] = cloud.attrs["temperature"]
    return colourings


def views_table(projections: Projections):
    """The projections as a table: ``point`` (each sampled point's index or number), then
    ``<view>_<axis>`` for every view's axes."""
    import pandas as pd

    table = pd.DataFrame({"point": projections.sample})
    for view, coordinates in projections.views.items():
        for axis in range(coordinates.shape[1]):
            table[f"{view}_{axis}"] = coordinates[:, axis]
    return table


def projection_figure(projections: Projections, colourings: dict[str, np.ndarray], title: str) -> bytes:
    """PNG: one row per view (UMAP and t-SNE, 2D then 3D), one column per colouring. ``colourings``
    maps a name to per-point values (N,) — integer labels get a categorical palette (noise −1
    grey), floats a colour ramp — or (N, 3) RGB in 0–1."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    views = sorted(projections.views, key=lambda name: (name.endswith("_3d"), name))
    figure = plt.figure(figsize=(3.2 * len(colourings), 3.2 * len(views)))
    for row, view in enumerate(views):
        coordinates = projections.views[view]
        for column, (name, values) in enumerate(colourings.items()):
            three = coordinates.shape[1] == 3
            axis = figure.add_subplot(len(views), len(colourings), row * len(colourings) + column + 1,
                                      projection="3d" if three else None)
            axis.scatter(*coordinates.T, c=_colours(np.asarray(values)[projections.sample]), s=2, linewidths=0)
            axis.set_title(f"{view.replace('_', ' ').upper()} — {name}", fontsize=8)
            axis.set_xticks([]), axis.set_yticks([])
            if three:
                axis.set_zticks([])
    figure.suptitle(title, fontsize=9)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=90)
    plt.close(figure)
    return buffer.getvalue()


def _colours(values: np.ndarray) -> np.ndarray:
    """(S, 4) RGBA for labels, a scalar or RGB."""
    import matplotlib.pyplot as plt

    if values.ndim == 2:
        return np.column_stack([np.clip(np.nan_to_num(values, nan=0.5), 0, 1), np.ones(len(values))])
    if values.dtype.kind in "iu":
        colours = plt.get_cmap("tab20")(np.mod(values, 20))
        colours[values < 0] = (0.6, 0.6, 0.6, 1.0)
        return colours
    finite = np.isfinite(values)
    low, high = (np.percentile(values[finite], [2, 98]) if finite.any() else (0.0, 1.0))
    scaled = np.clip((values - low) / (high - low if high > low else 1.0), 0, 1)
    colours = plt.get_cmap("viridis")(np.nan_to_num(scaled, nan=0.0))
    colours[~finite] = (0.6, 0.6, 0.6, 1.0)
    return colours
