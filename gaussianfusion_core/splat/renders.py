"""A flight's renders: its splats through the views made for it, in every colouring it has, on one
contact sheet, and the nadir render scored against the flight's orthophoto.

Every colouring is rendered in the same pass (their RGB stacked as channels: the projection,
sorting and compositing are shared). Colourings: ``rgb`` when the cloud has red, green, blue;
``thermal`` when it has a temperature (or τ); ``cluster`` when labels are given. Views: the nadir
orthographic view and ``obliques`` oblique views (``camera``), or, for a flight with posed frames
(SfM cameras), the viewpoints of some of its frames.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, replace
from pathlib import Path
from typing import ClassVar

import numpy as np

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.constraints import Between, Constrained, OneOf
from gaussianfusion_core.io.raster import Raster
from gaussianfusion_core.splat.camera import Camera, grid_view, nadir_view, oblique_views
from gaussianfusion_core.splat.files import render_rgba, unpremultiplied
from gaussianfusion_core.splat.gaussians import RENDER_MODES, Splats
from gaussianfusion_core.splat.initialise import recoloured


@dataclass(frozen=True)
class RenderParams(Constrained):
    """``width`` of every render (px; the height follows the view); ``mode`` alpha or normalised;
    ``obliques`` views around the scene at ``elevation`` degrees; for a flight with posed frames,
    ``frames`` of their viewpoints instead (evenly spaced by name)."""

    width: int = 512
    mode: str = "alpha"
    obliques: int = 4
    elevation: float = 45.0
    frames: int = 4

    constraints: ClassVar[dict] = {"width": Between(int, 16, 8192), "mode": OneOf(RENDER_MODES),
                                   "obliques": Between(int, 0, 36), "elevation": Between(float, 1.0, 89.0),
                                   "frames": Between(int, 1, 1000)}


def colourings_of(cloud: PointCloud, labels: np.ndarray | None) -> list[str]:
    """The colourings a cloud (and, when given, cluster ``labels``) supports, in a fixed order."""
    names = []
    if all(name in cloud.attrs for name in ("red", "green", "blue")):
        names.append("rgb")
    if "temperature" in cloud.attrs or "tau" in cloud.attrs:
        names.append("thermal")
    if labels is not None:
        names.append("cluster")
    return names


def flight_views(splats: Splats, params: RenderParams, posed: list[Camera] | None = None) -> list[Camera]:
    """The views a flight is rendered through: ``params.frames`` of its ``posed`` cameras (evenly
    spaced by name, ``params.width`` wide, named by the frame's stem) when it has any, else the
    nadir view and the oblique views."""
    if posed:
        by_name = {camera.name: camera for camera in posed}
        return [replace(by_name[name].resized(params.width), name=Path(name).stem)
                for name in spaced_names(list(by_name), params.frames)]
    views = [nadir_view(splats.centres, params.width)]
    if params.obliques:
        views += oblique_views(splats.centres, params.obliques, params.elevation, params.width, params.width * 3 // 4)
    return views


def spaced_names(names: list[str], count: int) -> list[str]:
    """``count`` of ``names`` evenly spaced in name order (all of them when there are fewer), sorted."""
    chosen = sorted(names)
    if not chosen:
        return []
    return [chosen[index] for index in np.unique(np.linspace(0, len(chosen) - 1, min(count, len(chosen))).round().astype(int))]


def render_colourings(splats: Splats, cloud: PointCloud, labels: np.ndarray | None, cameras: list[Camera],
                      mode: str = "alpha") -> tuple[dict[tuple[str, str], np.ndarray], int]:
    """(colouring, view name) → (H, W, 4) uint8 RGBA for every colouring of ``colourings_of`` and
    every camera, and the (pixel, splat) pairs composited in all. ``splats`` were made from ``cloud``."""
    from gaussianfusion_core.splat.rasterise import gaussians_from_splats, render

    if labels is not None:
        cloud = cloud.with_attrs(cluster=np.asarray(labels))
    names = colourings_of(cloud, labels)
    if not names:
        return {}, 0
    stacked = np.concatenate([recoloured(splats, cloud, name).colours() for name in names], axis=1)
    gaussians = gaussians_from_splats(splats, stacked)
    images, pairs = {}, 0
    for camera in cameras:
        out = render(gaussians, camera, mode)
        pairs += out.pairs
        image, coverage = out.image.numpy(), out.coverage.numpy()
        for index, name in enumerate(names):
            images[name, camera.name] = render_rgba(image[..., 3 * index:3 * index + 3], coverage, mode)
    return images, pairs


def contact_sheet(images: dict[tuple[str, str], np.ndarray], title: str) -> bytes:
    """PNG bytes: one row per colouring, one column per view, each labelled, on a grey ground (so
    that transparent, unrendered pixels read as nothing, not as a colour)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colourings = list(dict.fromkeys(name for name, _ in images))
    views = list(dict.fromkeys(view for _, view in images))
    figure, axes = plt.subplots(len(colourings), len(views), figsize=(3.2 * len(views), 2.9 * len(colourings)),
                                squeeze=False, facecolor="#d9d9d9")
    for row, colouring in enumerate(colourings):
        for column, view in enumerate(views):
            axis = axes[row, column]
            axis.set_facecolor("#d9d9d9")
            axis.imshow(images[colouring, view])
            axis.set_title(f"{colouring} · {view}", fontsize=9)
            axis.set_xticks([])
            axis.set_yticks([])
    figure.suptitle(title)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=90, facecolor=figure.get_facecolor())
    plt.close(figure)
    return buffer.getvalue()


def orthophoto_scores(splats: Splats, orthophoto: Raster) -> dict[str, float]:
    """PSNR (dB, colours 0–1 as the cloud's are: pixel / the type's full scale) against an
    ``orthophoto`` (its first three bands red, green, blue) of ``splats`` (their DC colour)
    rendered nadir onto its pixel grid, and of a flat image of the photo's mean colour (the floor a
    render must beat); over the pixels a splat covers (coverage ≥ 0.5)."""
    from gaussianfusion_core.splat.rasterise import gaussians_from_splats, render

    photo = np.moveaxis(orthophoto.data[:3], 0, 2).astype(np.float64) / orthophoto.full_scale
    camera = grid_view(orthophoto.transform, photo.shape[1], photo.shape[0], splats.origin,
                       float(splats.origin[2] + splats.centres[:, 2].max()))
    out = render(gaussians_from_splats(splats, splats.colours()), camera)
    coverage = out.coverage.numpy()
    covered = coverage >= 0.5
    rendered = np.clip(unpremultiplied(out.image.numpy(), coverage), 0, 1)

    def psnr(image: np.ndarray) -> float:
        return float(10 * np.log10(1.0 / np.mean((image[covered] - photo[covered]) ** 2)))

    return {"orthophoto_psnr_db": psnr(rendered),
            "flat_colour_psnr_db": psnr(np.broadcast_to(photo[covered].mean(axis=0), photo.shape)),
            "orthophoto_covered_fraction": float(covered.mean())}


def comparison_strip(target: np.ndarray, *renders: np.ndarray) -> np.ndarray:
    """A held-out frame and its renders side by side, each (H, W, C) 0–1 (C = 3 RGB, or 1 — °C
    scaled to the flight's span — drawn through ``inferno``) → (H, (1 + R) W, 4) uint8 RGBA,
    transparent where the frame is unknown (NaN)."""
    from matplotlib import colormaps

    from gaussianfusion_core.splat.initialise import THERMAL_COLOUR_MAP

    panels = []
    for image in (target, *renders):
        known = np.isfinite(image).all(axis=2)
        values = np.clip(np.nan_to_num(image), 0, 1)
        rgb = colormaps[THERMAL_COLOUR_MAP](values[..., 0])[..., :3] if image.shape[2] == 1 else values
        panels.append(np.concatenate([rgb, known[..., None].astype(float)], axis=2))
    return np.round(np.concatenate(panels, axis=1) * 255).astype(np.uint8)
