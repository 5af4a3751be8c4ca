"""Splats from a point cloud, as the method's Appendix C makes them, and the colourings of splats.

Every point becomes one Gaussian centred on it. Its covariance is that of its k = 20 nearest
points (the point included) plus λ I (λ = 1e-4 CRS units², a 1 cm floor on every axis, so a
neighbourhood on a plane or a line still gives a proper 3D Gaussian); the principal axes give the
rotation (made right-handed) and the square roots of the eigenvalues the scales. Opacity is the
local density k / (4/3 π r_k³) over its 95th percentile over the scene, clipped to 1, times the
point's ``confidence`` where the cloud carries one (a transferred colour of low confidence is
drawn fainter), then kept inside [1/255, 254/255] so that its logit is finite.

Colourings (``COLOURINGS``, one function each; the CLI and the assets read this registry):

- ``rgb``: the cloud's red, green, blue;
- ``thermal``: the ``temperature`` in °C (or ``tau`` 0–1 when only that is there) through
  matplotlib's ``inferno`` over the 2nd–98th percentile of the flight (clipped), the value kept
  per splat as the ``temperature`` (or ``tau``) extra;
- ``cluster``: the ``cluster`` labels through matplotlib's ``tab20`` palette (label mod 20), noise
  (−1) mid-grey, the label kept as the ``cluster`` extra;
- ``elevation``: z through matplotlib's ``viridis`` over the 2nd–98th percentile (for a cloud with
  neither colour nor temperature).

``auto`` (the default) picks ``rgb``, else ``thermal``, else ``elevation``. A ``temperature`` the
cloud carries is kept as an extra whatever the colouring.

A colour that is unknown (NaN in the cloud) is drawn magenta (1, 0, 1), never black, and the
``colour_known`` extra (1 known, 0 unknown) says which splats these are.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, ClassVar, Sequence

import numpy as np

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.constraints import Between, Constrained, OneOf
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.features import LocalGaussians, local_gaussians
from gaussianfusion_core.splat.gaussians import Splats, logit, rgb_to_sh, rotation_to_quaternion

UNKNOWN_COLOUR = (1.0, 0.0, 1.0)
NOISE_COLOUR = (0.5, 0.5, 0.5)
THERMAL_COLOUR_MAP = "inferno"
ELEVATION_COLOUR_MAP = "viridis"
CLUSTER_PALETTE = "tab20"
OPACITY_RANGE = (1 / 255, 254 / 255)

#: A colouring: cloud (and, for a colour map, the values its span is taken over: see ``colour_span``)
#: → (N, 3) RGB 0–1 with NaN rows where unknown, and the extras it keeps.
Colouring = Callable[..., "tuple[np.ndarray, dict[str, np.ndarray]]"]
COLOURINGS: dict[str, Colouring] = {}
#: The percentiles of the flight's values a colour map spans (thermal, elevation).
SPAN_PERCENTILES = (2, 98)


def colouring(name: str):
    def register(function: Colouring) -> Colouring:
        COLOURINGS[name] = function
        return function
    return register


@colouring("rgb")
def rgb_colours(cloud: PointCloud, span: tuple[float, float] | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    missing = [name for name in ("red", "green", "blue") if name not in cloud.attrs]
    if missing:
        raise InputError(None, f"the cloud has no {', '.join(missing)}: nothing to colour by rgb "
                               f"(use --colour thermal or cluster)")
    return np.stack([np.asarray(cloud.attrs[name], float) for name in ("red", "green", "blue")], axis=1), {}


@colouring("thermal")
def thermal_colours(cloud: PointCloud, span: tuple[float, float] | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    from matplotlib import colormaps

    name = _thermal_name(cloud)
    values = np.asarray(cloud.attrs[name], dtype=float)
    low, high = span or spanned("thermal", colour_span(cloud, "thermal"))
    scaled = np.clip((values - low) / (high - low if high > low else 1.0), 0, 1)
    rgb = colormaps[THERMAL_COLOUR_MAP](np.nan_to_num(scaled))[:, :3]
    rgb[~np.isfinite(values)] = np.nan
    return rgb, {name: values.astype(np.float32)}


@colouring("elevation")
def elevation_colours(cloud: PointCloud, span: tuple[float, float] | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    from matplotlib import colormaps

    z = cloud.xyz[:, 2]
    low, high = span or spanned("elevation", z)
    return colormaps[ELEVATION_COLOUR_MAP](np.clip((z - low) / (high - low if high > low else 1.0), 0, 1))[:, :3], {}


@colouring("cluster")
def cluster_colours(cloud: PointCloud, span: tuple[float, float] | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    from matplotlib import colormaps

    if "cluster" not in cloud.attrs:
        raise InputError(None, "the cloud has no cluster labels (run `gaussianfusion cluster` first)")
    labels = np.asarray(cloud.attrs["cluster"]).astype(np.int64)
    palette = np.asarray(colormaps[CLUSTER_PALETTE].colors)[:, :3]
    rgb = np.where((labels < 0)[:, None], NOISE_COLOUR, palette[np.mod(labels, len(palette))])
    return rgb, {"cluster": labels.astype(np.int32)}


def _thermal_name(cloud: PointCloud) -> str:
    name = "temperature" if "temperature" in cloud.attrs else "tau" if "tau" in cloud.attrs else None
    if name is None:
        raise InputError(None, "the cloud has no temperature or tau: nothing to colour by thermal")
    return name


def colour_span(cloud: PointCloud, colour: str) -> np.ndarray | None:
    """The values whose ``SPAN_PERCENTILES`` a colouring's colour map spans: the finite °C (or τ)
    for ``thermal``, z for ``elevation``; None for the others (they need no span)."""
    if colour == "thermal":
        values = np.asarray(cloud.attrs[_thermal_name(cloud)], dtype=float)
        return values[np.isfinite(values)]
    return cloud.xyz[:, 2].copy() if colour == "elevation" else None


def spanned(colour: str, values: np.ndarray | Sequence[Path]) -> tuple[float, float]:
    """(low, high): the ``SPAN_PERCENTILES`` of ``values`` (``colour_span`` of the whole flight, or
    stored one ``.npy`` per tile: ``tiles.stored_percentiles``, the same values)."""
    from gaussianfusion_core.tiles import stored_percentiles

    unknown = InputError(None, f"every {colour} value is unknown (NaN): nothing to colour by {colour}")
    if isinstance(values, np.ndarray):
        if not len(values):
            raise unknown
        low, high = np.percentile(values, SPAN_PERCENTILES)
        return float(low), float(high)
    try:
        low, high = stored_percentiles(values, SPAN_PERCENTILES)
    except InputError:
        raise unknown from None
    return low, high


@dataclass(frozen=True)
class SplatParams(Constrained):
    """``k`` neighbours of each covariance; ``regularisation`` λ added to every covariance (CRS
    units²); ``colour``: ``auto`` or a name in ``COLOURINGS``."""

    k: int = 20
    regularisation: float = 1e-4
    colour: str = "auto"

    constraints: ClassVar[dict] = {"k": Between(int, 3, 256), "regularisation": Between(float, 0.0, 1e3),
                                   "colour": OneOf(("auto", *COLOURINGS))}


def splats_from_cloud(cloud: PointCloud, params: SplatParams = SplatParams(), local: LocalGaussians | None = None,
                      span: tuple[float, float] | None = None) -> Splats:
    """One splat per point of ``cloud`` (see the module); fewer than ``k`` points is refused.
    ``local`` and ``span``: the points' ``LocalGaussians`` and the colour map's span when they come
    from elsewhere (``splat.tiled``: a tile's, found on tile + halo, and the flight's)."""
    if local is None and len(cloud) < params.k:
        raise InputError(None, f"a cloud of {len(cloud)} points has fewer than k = {params.k} for each splat's covariance")
    if not np.isfinite(cloud.xyz).all():
        raise InputError(None, f"{int((~np.isfinite(cloud.xyz)).any(axis=1).sum())} points have non-finite coordinates")
    rgb, extras = COLOURINGS[automatic_colouring(cloud) if params.colour == "auto" else params.colour](cloud, span)
    local = local_gaussians(cloud.xyz, params.k) if local is None else local
    axes = local.eigenvectors.copy()
    axes[:, :, 0] *= np.sign(np.linalg.det(axes))[:, None]                 # right-handed: a rotation
    opacity = local.opacity
    if "confidence" in cloud.attrs:
        opacity = opacity * np.nan_to_num(np.clip(np.asarray(cloud.attrs["confidence"], float), 0, 1), nan=0.0)
    known = np.isfinite(rgb).all(axis=1)
    rgb = np.where(known[:, None], rgb, UNKNOWN_COLOUR)
    if "temperature" in cloud.attrs:                                       # °C kept whatever the colouring
        extras.setdefault("temperature", np.asarray(cloud.attrs["temperature"], dtype=np.float32))
    return Splats(centres=cloud.xyz, log_scales=0.5 * np.log(local.eigenvalues + params.regularisation),
                  quaternions=rotation_to_quaternion(axes), opacity_logits=logit(np.clip(opacity, *OPACITY_RANGE)),
                  sh_dc=rgb_to_sh(rgb), origin=cloud.origin, crs=cloud.crs,
                  extras={**extras, "colour_known": known.astype(np.uint8)})


def automatic_colouring(cloud: PointCloud) -> str:
    """``rgb`` when the cloud has red, green and blue, else ``thermal`` when it has a temperature
    (or τ), else ``elevation``."""
    if all(name in cloud.attrs for name in ("red", "green", "blue")):
        return "rgb"
    return "thermal" if "temperature" in cloud.attrs or "tau" in cloud.attrs else "elevation"


def recoloured(splats: Splats, cloud: PointCloud, colour: str, span: tuple[float, float] | None = None) -> Splats:
    """``splats`` made from ``cloud`` with another colouring (same Gaussians, SH degree 0), its
    colour map over ``span`` when given (default: the cloud's, ``spanned``)."""
    if colour not in COLOURINGS:
        raise InputError(None, f"unknown colouring {colour!r} (use {', '.join(COLOURINGS)})")
    if len(cloud) != len(splats):
        raise InputError(None, f"{len(cloud)} points for {len(splats)} splats: not the cloud they were made from")
    rgb, extras = COLOURINGS[colour](cloud, span)
    known = np.isfinite(rgb).all(axis=1)
    return splats.with_colours(np.where(known[:, None], rgb, UNKNOWN_COLOUR), **extras,
                               colour_known=known.astype(np.uint8))
