"""Early integration: one attributed cloud per flight from what each sensor brought back.

The reference geometry is the LiDAR when the flight has it, else the RGB cloud, else the thermal
cloud. Raster products (orthophotos, including multispectral bands such as near-infrared) are
sampled onto the reference points; a flight with a single cloud and no raster passes through.
Every point records which modalities contributed (``source_modality``, a bit mask) and how much
of its transferred attributes rests on valid data (``confidence``, 0–1).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.flight import (
    FlightManifest,
    FusedCloudParams,
    SensorCloudsParams,
)
from gaussianfusion_core.io import Raster, read_cloud, read_raster
from gaussianfusion_core.transfer import RasterSample, sample_raster

#: Bit of each modality in the per-point ``source_modality`` mask.
MODALITY_BITS = {"lidar": 1, "rgb": 2, "thermal": 4}
REFERENCE_ORDER = ("lidar", "rgb", "thermal")


def read_sensor_clouds(manifest: FlightManifest, params: SensorCloudsParams) -> dict[str, PointCloud]:
    """Read each modality that comes as a cloud; the manifest's CRS fills in a missing one."""
    clouds: dict[str, PointCloud] = {}
    for modality, spec in manifest.inputs.items():
        if spec.images is not None:
            raise InputError(spec.images, "clouds from image folders need structure from motion, "
                                          "which this version does not provide yet")
        if spec.cloud is None:
            continue
        cloud = read_cloud(spec.cloud)
        if not len(cloud):
            raise InputError(spec.cloud, "cloud has no points")
        if cloud.crs is None and manifest.crs is not None:
            from pyproj import CRS

            cloud = PointCloud(cloud.xyz, cloud.origin, CRS.from_user_input(manifest.crs).to_wkt(),
                               cloud.attrs, cloud.meta)
        if modality == "lidar" and params.lidar_classes:
            if "classification" not in cloud.attrs:
                raise InputError(spec.cloud, "lidar_classes is set but the cloud has no classification")
            cloud = cloud.select(np.isin(cloud.attrs["classification"], params.lidar_classes))
        clouds[modality] = cloud
    if not clouds:
        raise InputError(manifest.path, "the flight has no cloud input (lidar, rgb or thermal cloud)")
    return clouds


def reference_modality(clouds: dict[str, PointCloud]) -> str:
    """The modality whose geometry the fused cloud keeps."""
    return next(modality for modality in REFERENCE_ORDER if modality in clouds)


def fuse(manifest: FlightManifest, clouds: dict[str, PointCloud], params: FusedCloudParams) -> PointCloud:
    """The fused cloud: the reference cloud with every raster band of the flight sampled onto it.

    Where a raster has no valid pixel for a point, the point keeps its own value of that
    attribute if it had one, else NaN; its ``confidence`` (the minimum over rasters) says so.
    """
    reference = reference_modality(clouds)
    if len(clouds) > 1:
        raise InputError(manifest.path, f"the flight has clouds for {sorted(clouds)}; fusing several "
                                        "clouds needs cloud-to-cloud transfer, not available yet")
    fused = clouds[reference]
    modality_mask = np.full(len(fused), MODALITY_BITS[reference], dtype=np.uint8)
    confidence = np.ones(len(fused), dtype=np.float32)
    for modality, spec in manifest.inputs.items():
        for raster_input in spec.rasters:
            fused, sample = colorize(fused, read_raster(raster_input.path), raster_input.bands, params.sampling)
            confidence = np.minimum(confidence, sample.confidence)
            modality_mask[sample.confidence > 0] |= MODALITY_BITS[modality]
    return fused.with_attrs(confidence=confidence, source_modality=modality_mask)


def colorize(
    cloud: PointCloud, raster: Raster, band_names: Sequence[str], method: str = "bilinear"
) -> tuple[PointCloud, RasterSample]:
    """The cloud with the raster's bands sampled onto it, and the sample (with its confidence).

    Where the raster has no valid pixel, a point keeps its own value of the attribute if it had
    one, else NaN.
    """
    sample = sample_raster(cloud, raster, band_names, method)
    known = sample.confidence > 0
    updates = {}
    for name, values in sample.values.items():
        own = cloud.attrs.get(name)
        updates[name] = values if own is None else np.where(known, values, own).astype(np.float32)
    return cloud.with_attrs(**updates), sample
