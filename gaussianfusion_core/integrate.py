"""Early integration: one attributed cloud per flight from what each sensor brought back.

The reference geometry is the LiDAR when the flight has it, else the RGB cloud, else the thermal
cloud. Raster products (orthophotos, including multispectral bands such as near-infrared, and
thermal orthomosaics) are sampled onto the reference points; a flight with a single cloud and no
raster passes through. Every point records which modalities contributed (``source_modality``, a
bit mask) and how much of its transferred attributes rests on valid data (``confidence``, 0–1).

Besides the fusion of everything a flight has, each combination of the method — RGB–T, RGB–L,
T–L and RGB–T–L — is a fusion of its own, made from just those modalities (``COMBINATIONS``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from itertools import combinations
from pathlib import Path
from typing import Sequence

import numpy as np

from gaussianfusion_core.cloud import PointCloud, in_common_crs
from gaussianfusion_core.compare import default_core_points, m3c2, tiled_m3c2
from gaussianfusion_core.errors import GaussianFusionError, InputError
from gaussianfusion_core.flight import (
    AlignedCloudsParams,
    ChangeDistancesParams,
    FlightManifest,
    FusedCloudParams,
    ModalityInput,
    RasterInput,
    SensorCloudsParams,
)
from gaussianfusion_core.register import RegistrationParams, RegistrationResult, estimate_spacing, register
from gaussianfusion_core.io import Raster, raster_crs, read_cloud, read_raster
from gaussianfusion_core.prep import local_shape
from gaussianfusion_core.progress import Progress
from gaussianfusion_core.thermal import TauScale, normalised_temperature, tau_between
from gaussianfusion_core.transfer import InterpolationParams, RasterSample, interpolate, sample_raster

#: Bit of each modality in the per-point ``source_modality`` mask.
MODALITY_BITS = {"lidar": 1, "rgb": 2, "thermal": 4}
REFERENCE_ORDER = ("lidar", "rgb", "thermal")
NORMAL_K = 20


@dataclass(frozen=True)
class SensorClouds:
    """``clouds``: modality → cloud; for modalities reconstructed from images, ``frames``:
    modality → one row per image (camera, radiometry and measurement parameters, pose, GPS
    residual), ``reports``: modality → what the reconstruction says (registered images,
    matching, every model, georeferencing, the flight's radiometry) and ``models``: modality →
    the files of its georeferenced COLMAP model (name → bytes; ``splat.frames`` reads them)."""

    clouds: dict[str, PointCloud]
    frames: dict[str, list[dict]] = field(default_factory=dict)
    reports: dict[str, dict] = field(default_factory=dict)
    models: dict[str, dict[str, bytes]] = field(default_factory=dict)


def read_sensor_clouds(manifest: FlightManifest, params: SensorCloudsParams,
                       progress: Progress | None = None) -> SensorClouds:
    """Read each modality that comes as a cloud, or reconstruct it from its images (thermal frames
    decoded with ``params.thermal``, georeferenced with ``params.altitude``; ``progress`` hears
    each SfM stage as ``<modality> <stage>``); the manifest's CRS fills in a missing one. A thermal cloud's ``tau`` is its ``temperature`` scaled over the
    flight by ``params.tau_scale``."""
    clouds: dict[str, PointCloud] = {}
    frames, reports, models = {}, {}, {}
    for modality, spec in manifest.inputs.items():
        if spec.images is not None:
            result = reconstruct_images(spec, params, progress=None if progress is None else (
                lambda stage, done, total, loss, modality=modality: progress(f"{modality} {stage}", done, total, loss)))
            clouds[modality], frames[modality], models[modality] = result.cloud, result.frames, result.model_files
            reports[modality] = reconstruction_report(result)
            continue
        if spec.cloud is None:
            continue
        cloud = read_cloud(spec.cloud)
        if not len(cloud):
            raise InputError(spec.cloud, "cloud has no points")
        cloud = with_manifest_crs(cloud, manifest)
        if modality == "lidar" and params.lidar_classes:
            if "classification" not in cloud.attrs:
                raise InputError(spec.cloud, "lidar_classes is set but the cloud has no classification")
            cloud = cloud.select(np.isin(cloud.attrs["classification"], params.lidar_classes))
        if modality == "thermal" and "temperature" in cloud.attrs:
            cloud = cloud.with_attrs(tau=normalised_temperature(cloud.attrs["temperature"], params.tau_scale))
        clouds[modality] = cloud
    if not clouds:
        raise InputError(manifest.path, "the flight has no cloud input (lidar, rgb or thermal cloud)")
    return SensorClouds(clouds, frames, reports, models)


class RegistrationFailed(GaussianFusionError):
    """A registration whose verdict is ``failed``: no aligned product is made."""


def align_sensor_clouds(
    clouds: dict[str, PointCloud], params: AlignedCloudsParams
) -> tuple[dict[str, PointCloud], dict[str, RegistrationResult]]:
    """Register every modality onto the reference; each aligned cloud gains ``residual``, its
    distance to the reference (CRS units), and PCA normals when it has none (``with_normals``: found
    once here, not again by every fused product). Raises ``RegistrationFailed`` on a failed verdict."""
    reference = reference_modality(clouds)
    target = clouds[reference]
    aligned, results = {reference: target}, {}
    for modality, cloud in clouds.items():
        if modality == reference:
            continue
        result = register(cloud, target, *registration_settings(params, modality))
        if result.verdict == "failed":
            raise RegistrationFailed(f"registering {modality} onto {reference} failed: {result.reason}")
        moved = in_common_crs(target, cloud).transform(result.transform)
        aligned[modality] = moved.with_attrs(residual=result.residuals.astype(np.float32))
        results[modality] = result
    return {modality: with_normals(cloud) for modality, cloud in aligned.items()}, results


def registration_settings(params: AlignedCloudsParams, modality: str) -> tuple:
    """``register.register``'s settings, anchors (or None) and pinned transform (or None) for one
    modality, from the flight's ``[aligned_clouds]``."""
    anchors = params.anchors.get(modality)
    return (RegistrationParams(fine_method=params.fine_method, kernel=params.kernel, seed=params.seed),
            None if anchors is None else (anchors["source"], anchors["target"]), params.pinned.get(modality))


def change_against_previous_epoch(
    manifest: FlightManifest, clouds: dict[str, PointCloud], params: ChangeDistancesParams,
    tile_executor=None, progress: Progress | None = None,
) -> PointCloud | None:
    """M3C2 of the LiDAR against its previous epoch, at a voxel subsample of the previous epoch
    (voxel = the cylinder radius) as core points; None when the flight has no previous epoch.
    With ``params.tile_size`` > 0, tile by tile (``tiled_m3c2``) on ``tile_executor`` (a
    ``concurrent.futures.Executor``; None: here)."""
    spec = manifest.inputs.get("lidar")
    if spec is None or spec.previous_epoch is None:
        return None
    previous = read_cloud(spec.previous_epoch)
    current = clouds["lidar"]
    resolved = params.scales.resolved(estimate_spacing(previous))
    core = default_core_points(previous, resolved)
    if params.tile_size > 0:
        return tiled_m3c2(previous, current, core, resolved, params.tile_size, tile_executor, progress)
    return m3c2(previous, current, core, resolved)


def reconstruct_images(spec: ModalityInput, params: SensorCloudsParams, seed: int = 0,
                       progress: Progress | None = None):
    """Structure from motion of an input's image folder, worked in a temporary folder; the SfmResult."""
    import tempfile

    from gaussianfusion_core.sfm import reconstruct

    if not spec.images.is_dir():
        raise InputError(spec.images, "image folder not found")
    with tempfile.TemporaryDirectory(prefix="gaussianfusion-sfm-") as work:
        return reconstruct(spec.images, Path(work), seed, params.tau_scale, spec.scale, spec.offset,
                           params.thermal, params.altitude, params.takeoff_altitude, params.max_image_size,
                           params.sift_first_octave, progress, params.exhaustive_up_to,
                           params.spatial_neighbours)


def reconstruction_report(result) -> dict:
    """What a reconstruction says (``sfm.SfmResult``): images and registered images, whether and how
    well it is georeferenced, its message, matching, every model and the flight's radiometry."""
    return {"images": result.images, "registered": result.registered, "georeferenced": result.georeferenced,
            "message": result.message, "gps_residual_m": result.gps_residual_m, "scale_ratio": result.scale_ratio,
            "mean_reprojection_error": result.mean_reprojection_error, "matching": result.matching,
            "models": result.models, "radiometry": result.radiometry}


def reference_modality(clouds: dict[str, PointCloud]) -> str:
    """The modality whose geometry the fused cloud keeps."""
    return next(modality for modality in REFERENCE_ORDER if modality in clouds)


#: Attributes each non-reference modality's cloud lends to the fused cloud.
TRANSFERRED_ATTRIBUTES = {"lidar": ("intensity",), "rgb": ("red", "green", "blue"),
                          "thermal": ("temperature", "tau")}


#: The method's modality combinations, each a fused product of its own: RGB–T, RGB–L, T–L, RGB–T–L.
COMBINATIONS = {
    "rgb_thermal": ("rgb", "thermal"),
    "rgb_lidar": ("rgb", "lidar"),
    "thermal_lidar": ("thermal", "lidar"),
    "rgb_thermal_lidar": ("rgb", "thermal", "lidar"),
}
COMBINATION_LABELS = {"rgb_thermal": "RGB-T", "rgb_lidar": "RGB-L", "thermal_lidar": "T-L",
                      "rgb_thermal_lidar": "RGB-T-L"}


def unsupported_reason(manifest: FlightManifest, modalities: Sequence[str]) -> str | None:
    """Why the flight cannot make the fusion of ``modalities``, or None when it can: every
    modality must be an input, and one of them must bring geometry (a cloud or images)."""
    missing = [modality for modality in modalities if modality not in manifest.inputs]
    if missing:
        return f"the flight has no {' and no '.join(missing)} input"
    if all(manifest.inputs[m].cloud is None and manifest.inputs[m].images is None for m in modalities):
        return f"none of {', '.join(modalities)} brings a cloud or images (rasters alone have no geometry)"
    return None


def fuse(manifest: FlightManifest, clouds: dict[str, PointCloud], params: FusedCloudParams,
         modalities: Sequence[str] | None = None) -> PointCloud:
    """The fused cloud ``[x, y, z, r, g, b, τ, nx, ny, nz, I]`` and more, from ``modalities``
    (default: every modality of the flight): the reference cloud among them (aligned clouds
    expected) with the other clouds' attributes moved onto it by adaptive Gaussian kNN
    interpolation (unassigned beyond 3 × their point spacing), every raster band of those
    modalities sampled onto it, and PCA normals (k = 20, +Z) when it has none. A thermal raster's
    ``temperature`` also gives ``tau``, scaled over the raster's valid pixels.

    Where a source says nothing for a point, the point keeps its own value of that attribute if it
    had one, else NaN; its ``confidence`` (the minimum over sources) says so.
    """
    modalities = tuple(manifest.inputs) if modalities is None else tuple(modalities)
    clouds = {modality: cloud for modality, cloud in clouds.items() if modality in modalities}
    if not clouds:
        raise InputError(manifest.path, f"no cloud among {', '.join(modalities)} to fuse onto")
    reference = reference_modality(clouds)
    fused = clouds[reference]
    modality_mask = np.full(len(fused), MODALITY_BITS[reference], dtype=np.uint8)
    confidence = np.ones(len(fused), dtype=np.float32)
    for modality, cloud in clouds.items():
        names = [name for name in TRANSFERRED_ATTRIBUTES[modality] if name in cloud.attrs]
        if modality == reference or not names:
            continue
        moved = interpolate(cloud, fused, names, "gaussian",
                            InterpolationParams(max_distance=3 * estimate_spacing(cloud)))
        fused = merged(fused, moved.values, moved.confidence > 0)
        confidence = np.minimum(confidence, moved.confidence)
        modality_mask[moved.confidence > 0] |= MODALITY_BITS[modality]
    tau_scale = manifest.params("sensor_clouds").tau_scale
    for modality, entry in raster_inputs(manifest, modalities):
        raster = flight_raster(entry, manifest.crs)
        source = RasterSource(modality, entry, manifest.crs, tau_bounds(raster, entry, tau_scale, modality))
        fused, sample = sampled_onto(fused, raster, source, params.sampling)
        confidence = np.minimum(confidence, sample.confidence)
        modality_mask[sample.confidence > 0] |= MODALITY_BITS[modality]
    return with_normals(fused).with_attrs(confidence=confidence, source_modality=modality_mask)


@dataclass(frozen=True)
class RasterSource:
    """A raster input as the fusion samples it: its ``modality``, its manifest ``entry``, the
    flight's CRS (``crs``, WKT or a name; for a raster that names none) and, for a thermal
    raster's temperature, the °C that τ maps to 0 and 1 over its valid pixels (``tau_bounds``)."""

    modality: str
    entry: RasterInput
    crs: str | None
    tau_bounds: tuple[float, float] | None


def raster_sources(manifest: FlightManifest, modalities: Sequence[str] | None = None) -> list[RasterSource]:
    """The flight's raster inputs of ``modalities`` (default: all) as ``fuse`` samples them, for
    sampling one part of the cloud at a time (``tiled_stages.fuse_tiles``): each thermal raster
    with a temperature band is read whole once here, for τ's bounds over it."""
    tau_scale = manifest.params("sensor_clouds").tau_scale
    return [RasterSource(modality, entry, manifest.crs,
                         tau_bounds(flight_raster(entry, manifest.crs), entry, tau_scale, modality)
                         if gives_tau(modality, entry) else None)
            for modality, entry in raster_inputs(manifest, tuple(manifest.inputs) if modalities is None else modalities)]


def raster_inputs(manifest: FlightManifest, modalities: Sequence[str]) -> list[tuple[str, RasterInput]]:
    """The flight's raster inputs of ``modalities``, each with its modality, in the manifest's order."""
    return [(modality, entry) for modality in modalities if modality in manifest.inputs
            for entry in manifest.inputs[modality].rasters]


def flight_raster(entry: RasterInput, crs: str | None,
                  window: tuple[tuple[int, int], tuple[int, int]] | None = None) -> Raster:
    """A raster input read (whole, or its ``window``) in its units (``scaled_raster``), with the
    flight's ``crs`` when the file names none."""
    return with_crs(scaled_raster(read_raster(entry.path, window), entry), crs)


def tau_bounds(raster: Raster, entry: RasterInput, scale: TauScale, modality: str) -> tuple[float, float] | None:
    """°C that τ maps to 0 and 1 over a thermal raster's valid temperature pixels (the whole
    raster), or None for a raster with no temperature band."""
    if not gives_tau(modality, entry):
        return None
    return scale.bounds(raster.data[entry.bands.index("temperature")][raster.valid])


def gives_tau(modality: str, entry: RasterInput) -> bool:
    """Whether a raster input gives τ: a thermal raster with a temperature band."""
    return modality == "thermal" and "temperature" in entry.bands


def sampled_onto(cloud: PointCloud, raster: Raster, source: RasterSource, sampling: str,
                 must_overlap: bool = True) -> tuple[PointCloud, RasterSample]:
    """The cloud with the raster's bands sampled onto it (``colorize``), and τ from its
    temperature with the source's bounds; and the sample."""
    fused, sample = colorize(cloud, raster, source.entry.bands, sampling, must_overlap)
    if source.tau_bounds is not None and "temperature" in sample.values:
        fused = merged(fused, {"tau": tau_between(sample.values["temperature"], source.tau_bounds)},
                       sample.confidence > 0)
    return fused, sample


def with_normals(cloud: PointCloud) -> PointCloud:
    """The cloud with PCA normals (k = 20, towards +Z) when it has none and enough points."""
    if all(f"normal_{axis}" in cloud.attrs for axis in "xyz") or len(cloud) < NORMAL_K:
        return cloud
    normals = local_shape(cloud, NORMAL_K).normals.astype(np.float32)
    return cloud.with_attrs(normal_x=normals[:, 0], normal_y=normals[:, 1], normal_z=normals[:, 2])


def with_manifest_crs(data: PointCloud | Raster, manifest: FlightManifest) -> PointCloud | Raster:
    """A cloud or raster without a CRS given the manifest's ``[flight] crs`` (when it has one)."""
    return with_crs(data, manifest.crs)


def with_crs(data: PointCloud | Raster, crs: str | None) -> PointCloud | Raster:
    """A cloud or raster without a CRS given ``crs`` (WKT or a name such as ``EPSG:2154``), if any."""
    if data.crs is not None or crs is None:
        return data
    from pyproj import CRS

    return replace(data, crs=CRS.from_user_input(crs).to_wkt())


def unknown_crs_warnings(manifest: FlightManifest, clouds: dict[str, PointCloud]) -> list[str]:
    """One line per input with no CRS while another input has one and the manifest names none:
    such an input is taken to lie in the others' CRS, unchecked ("[flight] crs" settles it)."""
    if manifest.crs is not None:
        return []
    crs_of = {f"{modality} cloud {manifest.inputs[modality].cloud or manifest.inputs[modality].images}": cloud.crs
              for modality, cloud in clouds.items()}
    for modality, spec in manifest.inputs.items():
        for raster_input in spec.rasters:
            crs_of[f"{modality} raster {raster_input.path}"] = raster_crs(raster_input.path)
    known = sorted(name for name, crs in crs_of.items() if crs is not None)
    if not known:
        return []
    return [f"{name}: no CRS; taken to be in the CRS of {known[0]} without a check (name it with [flight] crs)"
            for name, crs in sorted(crs_of.items()) if crs is None]


def scaled_raster(raster: Raster, raster_input: RasterInput) -> Raster:
    """The raster with pixel values ``value × scale + offset`` as the manifest says (no-data too).
    An integer temperature raster without a scale is refused: its counts are not °C."""
    scale, offset = raster_input.scale, raster_input.offset
    if scale == 1 and offset == 0:
        if "temperature" in raster_input.bands and raster.data.dtype.kind in "ui":
            raise InputError(raster.path, "integer temperature raster needs 'scale' (and 'offset') in the "
                                          "manifest: °C = value × scale + offset")
        return raster
    nodata = None if raster.nodata is None else raster.nodata * scale + offset
    return replace(raster, data=raster.data.astype(np.float64) * scale + offset, nodata=nodata)


def integration_batches(
    sensor_clouds: dict[str, PointCloud], aligned_clouds: dict[str, PointCloud],
    integrations: dict[str, PointCloud],
) -> tuple[dict[str, PointCloud], list[tuple[str, str, str]]]:
    """The method's comparison tables as named clouds and ``(batch, cloud 1, cloud 2)`` rows.

    ``registration``: each modality before and after registration against the reference;
    ``pairwise``: each aligned sensor cloud against each other and against each integration
    (``integrations``: label → fused cloud, e.g. ``RGB-L``); ``compound``: the triple integration
    ``RGB-T-L`` against each pair integration.
    """
    reference = reference_modality(sensor_clouds)
    others = [modality for modality in sensor_clouds if modality != reference]
    clouds = {**aligned_clouds, **{f"{m} before registration": sensor_clouds[m] for m in others},
              **integrations}
    rows = [row for modality in others for row in (
        ("registration", f"{modality} before registration", reference), ("registration", modality, reference))]
    rows += [("pairwise", first, second) for first, second in combinations(aligned_clouds, 2)]
    rows += [("pairwise", modality, label) for modality in aligned_clouds for label in integrations]
    triple = COMBINATION_LABELS["rgb_thermal_lidar"]
    if triple in integrations:
        rows += [("compound", triple, label) for label in integrations if label != triple]
    return clouds, rows


def merged(cloud: PointCloud, values: dict[str, np.ndarray], known: np.ndarray) -> PointCloud:
    """New attribute values where ``known``; elsewhere the cloud's own value, or NaN."""
    updates = {}
    for name, new in values.items():
        own = cloud.attrs.get(name)
        updates[name] = new if own is None else np.where(known, new, own).astype(np.float32)
    return cloud.with_attrs(**updates)


def colorize(
    cloud: PointCloud, raster: Raster, band_names: Sequence[str], method: str = "bilinear",
    must_overlap: bool = True,
) -> tuple[PointCloud, RasterSample]:
    """The cloud with the raster's bands sampled onto it, and the sample (with its confidence).

    Where the raster has no valid pixel, a point keeps its own value of the attribute if it had
    one, else NaN (``must_overlap``: ``transfer.sample_raster``'s).
    """
    sample = sample_raster(cloud, raster, band_names, method, must_overlap)
    return merged(cloud, sample.values, sample.confidence > 0), sample
