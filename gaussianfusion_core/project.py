"""Low-dimensional views of embeddings: UMAP and t-SNE of a seeded sample, and their figures.

UMAP with n_neighbors 15 and min_dist 0.1; t-SNE (openTSNE, Barnes–Hut: faster than FFT at these
sample sizes) with perplexity 30 and PCA initialisation; both in 2D and 3D, both seeded, one thread
each so that a seed gives the same views. Figures colour the 2D views by cluster, height,
RGB and temperature when the cloud has them.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

from gaussianfusion_core.errors import InputError


@dataclass(frozen=True)
class ProjectionParams:
    """``sample_size`` points projected (seeded by ``seed``); UMAP ``n_neighbors``, ``min_dist``;
    t-SNE ``perplexity``."""

    sample_size: int = 1_000
    n_neighbors: int = 15
    min_dist: float = 0.1
    perplexity: float = 30.0
    seed: int = 42


@dataclass(frozen=True)
class Projections:
    """``sample`` (S,) point indices; ``views`` name → (S, 2 or 3) coordinates, e.g. ``umap_2d``."""

    sample: np.ndarray
    views: dict


def project(features: np.ndarray, params: ProjectionParams = ProjectionParams()) -> Projections:
    """UMAP and t-SNE, 2D and 3D, of a seeded sample of the rows of ``features`` (N, F)."""
    import umap
    from openTSNE import TSNE

    if len(features) < 5:
        raise InputError(None, f"projections need at least 5 points, got {len(features)}")
    rng = np.random.default_rng(params.seed)
    sample = np.sort(rng.choice(len(features), min(params.sample_size, len(features)), replace=False))
    data = np.asarray(features[sample], dtype=np.float32)
    neighbours = min(params.n_neighbors, len(sample) - 1)
    perplexity = min(params.perplexity, (len(sample) - 1) / 3)
    views = {}
    for dimensions in (2, 3):
        views[f"umap_{dimensions}d"] = umap.UMAP(n_components=dimensions, n_neighbors=neighbours,
                                                 min_dist=params.min_dist, random_state=params.seed,
                                                 n_jobs=1, compatibility_layout=True).fit_transform(data)
        views[f"tsne_{dimensions}d"] = np.asarray(TSNE(n_components=dimensions, perplexity=perplexity,
                                                       initialization="pca", random_state=params.seed,
                                                       n_jobs=1, negative_gradient_method="bh").fit(data))
    return Projections(sample, views)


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
