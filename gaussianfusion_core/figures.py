"""Figures people would rather look at than read: plan views of a cloud, coloured by its
attributes, as PNG bytes (matplotlib, off-screen)."""

from __future__ import annotations

import io
from typing import Sequence

import numpy as np

from gaussianfusion_core.cloud import PointCloud, asprs_class_name

MAX_PLOTTED_POINTS = 200_000


CATEGORICAL = ("cluster", "classification")


def plan_view_png(cloud: PointCloud, title: str, seed: int = 0, attributes: Sequence[str] | None = None) -> bytes:
    """Panels seen from above: by default the cloud's RGB (NaN shown grey) and its ``confidence``;
    or one panel per name of ``attributes`` (``cluster`` and ``classification`` in categorical
    colours, noise −1 grey).

    At most ``MAX_PLOTTED_POINTS`` points, a seeded sample, drawn lowest first so roofs cover ground.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = cloud.subsample(MAX_PLOTTED_POINTS, seed)
    order = np.argsort(shown.xyz[:, 2])
    x, y = shown.xyz[order, 0], shown.xyz[order, 1]
    has_rgb = all(name in shown.attrs for name in ("red", "green", "blue"))
    panels = [("colour", None)] if has_rgb else []
    if "confidence" in shown.attrs:
        panels.append(("confidence", shown.attrs["confidence"][order]))
    if not panels:
        panels.append(("height", shown.xyz[order, 2] + shown.origin[2]))
    if attributes is not None:
        panels = [("colour", None) if name == "colour" else (name, shown.attrs[name][order]) for name in attributes
                  if name == "colour" and has_rgb or name in shown.attrs]

    dpi, inches = 110, 6
    marker = float(np.clip((inches * dpi) ** 2 / max(len(shown), 1) / (dpi / 72) ** 2, 0.3, 20))
    legend_inches = 1.8 if any(name == "classification" for name, _ in panels) else 0.0
    figure, axes = plt.subplots(1, len(panels), figsize=(inches * len(panels) + legend_inches, inches), squeeze=False)
    for axis, (name, values) in zip(axes[0], panels):
        if name == "colour":
            rgb = np.column_stack([shown.attrs[c][order] for c in ("red", "green", "blue")]).astype(float)
            rgb[np.isnan(rgb).any(axis=1)] = 0.5
            axis.scatter(x, y, c=np.clip(rgb, 0, 1), s=marker, linewidths=0)
        elif name in CATEGORICAL:
            codes = np.asarray(values).astype(np.int64)
            colours = plt.get_cmap("tab20")(np.mod(codes, 20))
            colours[codes < 0] = (0.6, 0.6, 0.6, 1.0)
            axis.scatter(x, y, c=colours, s=marker, linewidths=0)
            if name == "classification":
                _asprs_legend(axis, np.unique(codes), plt.get_cmap("tab20"))
        else:
            image = axis.scatter(x, y, c=values, s=marker, linewidths=0, cmap="viridis",
                                 vmin=0 if name == "confidence" else None, vmax=1 if name == "confidence" else None)
            figure.colorbar(image, ax=axis, shrink=0.8, label=name)
        axis.set_title(name)
        axis.set_aspect("equal")
        axis.set_xlabel(f"x − {shown.origin[0]:.0f}")
        axis.set_ylabel(f"y − {shown.origin[1]:.0f}")
    figure.suptitle(title)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=dpi)
    plt.close(figure)
    return buffer.getvalue()


def _asprs_legend(axis, codes: np.ndarray, colour_map) -> None:
    """A legend naming each ASPRS class of the panel (``6 building``), in the panel's colours."""
    from matplotlib.patches import Patch

    handles = [Patch(color=colour_map(int(code) % 20), label=f"{int(code)} {asprs_class_name(code)}") for code in codes]
    axis.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, frameon=False,
                title="ASPRS class", title_fontsize=8)
