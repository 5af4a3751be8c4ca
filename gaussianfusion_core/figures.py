"""Figures people would rather look at than read: plan views of a cloud, coloured by its
attributes, as PNG bytes (matplotlib, off-screen)."""

from __future__ import annotations

import io
from typing import Sequence

import numpy as np

from gaussianfusion_core.cloud import PointCloud, asprs_class_name

MAX_PLOTTED_POINTS = 200_000
#: The longer side of a plan-view panel's point raster (px): about the panel's size on the page.
PANEL_PIXELS = 560
#: The colour of a point whose value is unknown (no RGB, noise, NaN).
UNKNOWN = (0.6, 0.6, 0.6, 1.0)


CATEGORICAL = ("cluster", "classification")


def plan_view_png(cloud: PointCloud, title: str, seed: int = 0, attributes: Sequence[str] | None = None) -> bytes:
    """Panels seen from above: by default the cloud's RGB (NaN shown grey) and its ``confidence``;
    or one panel per name of ``attributes`` (``cluster`` and ``classification`` in categorical
    colours, noise −1 grey).

    At most ``MAX_PLOTTED_POINTS`` points, a seeded sample; each pixel of a panel shows its highest
    point (``top_points``: roofs cover ground), drawn as an image (matplotlib's scatter of 110,000
    points took 1.4 s a figure, this 0.3 s).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = cloud.subsample(MAX_PLOTTED_POINTS, seed)
    x, y, z = shown.xyz.T
    has_rgb = all(name in shown.attrs for name in ("red", "green", "blue"))
    panels = [("colour", None)] if has_rgb else []
    if "confidence" in shown.attrs:
        panels.append(("confidence", shown.attrs["confidence"]))
    if not panels:
        panels.append(("height", z + shown.origin[2]))
    if attributes is not None:
        panels = [("colour", None) if name == "colour" else (name, shown.attrs[name]) for name in attributes
                  if name == "colour" and has_rgb or name in shown.attrs]

    dpi, inches = 110, 6
    legend_inches = 1.8 if any(name == "classification" for name, _ in panels) else 0.0
    figure, axes = plt.subplots(1, len(panels), figsize=(inches * len(panels) + legend_inches, inches), squeeze=False)
    low, high = (shown.xyz[:, :2].min(axis=0), shown.xyz[:, :2].max(axis=0)) if len(shown) else (np.zeros(2),) * 2
    top = top_points(x, y, z, low, high, PANEL_PIXELS)
    extent = (low[0], max(high[0], low[0] + 1e-9), low[1], max(high[1], low[1] + 1e-9))
    for axis, (name, values) in zip(axes[0], panels):
        if name == "colour":
            rgb = np.column_stack([shown.attrs[c] for c in ("red", "green", "blue")]).astype(float)
            rgb[np.isnan(rgb).any(axis=1)] = 0.5
            colours = np.column_stack([np.clip(rgb, 0, 1), np.ones(len(rgb))])
        elif name in CATEGORICAL:
            codes = np.asarray(values).astype(np.int64)
            colours = plt.get_cmap("tab20")(np.mod(codes, 20))
            colours[codes < 0] = UNKNOWN
            if name == "classification":
                _asprs_legend(axis, np.unique(codes), plt.get_cmap("tab20"))
        else:
            values = np.asarray(values, dtype=float)
            known = np.isfinite(values)
            low_value, high_value = (0.0, 1.0) if name == "confidence" else \
                (float(values[known].min()), float(values[known].max())) if known.any() else (0.0, 1.0)
            norm = matplotlib.colors.Normalize(low_value, high_value)
            colours = plt.get_cmap("viridis")(norm(np.where(known, values, low_value)))
            colours[~known] = UNKNOWN
            figure.colorbar(matplotlib.cm.ScalarMappable(norm, "viridis"), ax=axis, shrink=0.8, label=name)
        image = np.ones((*top.shape, 4))  # white: no point there
        image[top >= 0] = colours[top[top >= 0]]
        axis.imshow(image, extent=extent, origin="lower", interpolation="nearest", aspect="equal")
        axis.set_title(name)
        axis.set_xlabel(f"x − {shown.origin[0]:.0f}")
        axis.set_ylabel(f"y − {shown.origin[1]:.0f}")
    figure.suptitle(title)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=dpi)
    plt.close(figure)
    return buffer.getvalue()


def top_points(x: np.ndarray, y: np.ndarray, z: np.ndarray, low: np.ndarray, high: np.ndarray,
               pixels: int) -> np.ndarray:
    """(rows, cols) index into ``x``, ``y``, ``z`` (N,) of the highest point in each pixel of a raster
    over [low, high] (plan-view units) whose longer side has ``pixels`` pixels, −1 where none; each
    point fills a square as wide as the mean spacing of N points over the raster (1–9 px), as a
    scatter marker would, so a sparse cloud does not show as scattered dots."""
    from scipy import ndimage

    span = np.maximum(high - low, 1e-9)
    cols, rows = (np.maximum(1, np.round(pixels * span / span.max())).astype(int))
    col = np.clip(((x - low[0]) / span[0] * cols).astype(np.int64), 0, cols - 1)
    row = np.clip(((y - low[1]) / span[1] * rows).astype(np.int64), 0, rows - 1)
    by_height = np.argsort(z, kind="stable")
    rank = np.empty(len(z), dtype=np.int64)
    rank[by_height] = np.arange(len(z))
    raster = np.full(rows * cols, -1, dtype=np.int64)
    np.maximum.at(raster, row * cols + col, rank)
    raster = raster.reshape(rows, cols)
    reach = int(np.clip(np.ceil(np.sqrt(rows * cols / max(len(z), 1))), 1, 9))
    if reach > 1:
        raster = ndimage.maximum_filter(raster, size=reach, mode="constant", cval=-1)
    top = np.full(raster.shape, -1, dtype=np.int64)
    top[raster >= 0] = by_height[raster[raster >= 0]]
    return top


def _asprs_legend(axis, codes: np.ndarray, colour_map) -> None:
    """A legend naming each ASPRS class of the panel (``6 building``), in the panel's colours."""
    from matplotlib.patches import Patch

    handles = [Patch(color=colour_map(int(code) % 20), label=f"{int(code)} {asprs_class_name(code)}") for code in codes]
    axis.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, frameon=False,
                title="ASPRS class", title_fontsize=8)
