"""LAS / LAZ 1.2–1.4, point formats 0–10, read and written with laspy (lazrs for LAZ).

Reading keeps everything a writer needs to give the file back: version, point format, scales and
offsets (so integer coordinates come back identical), every standard dimension under laspy's name
and type, extra bytes with their types, scales and descriptions, and the VLRs verbatim (CRS
included). Colours and NIR become float 0–1; the file's colour depth (8 bits stored in 16-bit
fields, as PDAL and many scanners write them, or full 16 bits) is remembered for the way back.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

import laspy
import lazrs
import numpy as np

from gaussianfusion_core.cloud import PointCloud, same_crs
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.atomic import atomic_path
from gaussianfusion_core.io.known import unknown_where_flagged, with_known_flags

COLOUR_DIMENSIONS = ("red", "green", "blue", "nir")
COORDINATE_DIMENSIONS = ("X", "Y", "Z")
CRS_VLR_RECORD_IDS = {2111, 2112, 34735, 34736, 34737}
#: Point formats of LAS 1.4 that replace the legacy formats 0–5 when a product is written.
LAS14_POINT_FORMAT = {0: 6, 1: 6, 2: 7, 3: 7, 4: 9, 5: 10, 6: 6, 7: 7, 8: 8, 9: 9, 10: 10}
#: Point formats with RGB fields that hold what the format without them holds.
WITH_RGB = {0: 2, 1: 3, 4: 5, 6: 7, 9: 10}
#: LAS 1.4 scan angle unit (degrees per count) replacing the legacy whole-degree scan angle rank.
SCAN_ANGLE_DEGREES_PER_COUNT = 0.006
DEFAULT_SCALE = 0.001
#: A LAZ file's declared points × record size may be at most this many times its byte size (LAZ
#: compresses LiDAR 5–15×): a header claiming more is corrupt, and is refused before allocation.
MAX_LAZ_RATIO = 100
#: What laspy and lazrs raise on a file that is not LAS/LAZ, truncated or corrupt.
LAS_READ_ERRORS = (laspy.errors.LaspyException, lazrs.LazrsError, ValueError, OSError, EOFError)


def read_las(path: str | Path, origin: np.ndarray | None = None, colour_depth: int | None = None) -> PointCloud:
    """Read a LAS or LAZ file into a cloud (``origin`` (3,) default: the floor of the file's
    minimum corner; ``colour_depth``, 8 or 16 bits, default: found from its colours). A part of a
    larger file (a tile) reads into the whole's frame and colour scale with the whole's."""
    path = Path(path)
    header = checked_header(path)
    declared = header.point_count
    try:
        las = laspy.read(path, laz_backend=laspy.LazBackend.LazrsParallel)
    except LAS_READ_ERRORS as error:
        problem = "truncated or corrupt compressed points" if header.are_points_compressed else "unreadable points"
        raise InputError(path, f"{problem} ({error})") from None
    header = las.header
    if len(las.points) != declared:
        raise InputError(path, f"truncated: the header declares {declared} points, the file holds {len(las.points)}")
    if origin is None:
        origin = np.floor(header.mins) if declared else np.zeros(3)
    origin = np.asarray(origin, dtype=np.float64)
    xyz = np.empty((declared, 3), dtype=np.float64)
    if not (np.isfinite(header.scales).all() and np.isfinite(header.offsets).all() and np.isfinite(origin).all()):
        raise InputError(path, f"the header's scales {header.scales.tolist()} or offsets {header.offsets.tolist()} "
                               "are not finite numbers")
    with np.errstate(over="ignore", invalid="ignore"):
        for axis, name in enumerate(COORDINATE_DIMENSIONS):  # integers × scale, straight into the origin's frame
            np.multiply(las.points.array[name], header.scales[axis], out=xyz[:, axis])
            xyz[:, axis] += header.offsets[axis] - origin[axis]
    if not np.isfinite(xyz).all():
        raise InputError(path, "coordinates overflow: the header's scales and offsets give no finite position")

    extra_names = list(header.point_format.extra_dimension_names)
    if colour_depth is None:
        colour_depth = _colour_depth(las, header.point_format.dimension_names)
    attrs: dict[str, np.ndarray] = {}
    for name in header.point_format.dimension_names:
        if name in COORDINATE_DIMENSIONS:
            continue
        values = np.asarray(las[name])
        if name in COLOUR_DIMENSIONS and name not in extra_names:
            values = (values / float(2**colour_depth - 1)).astype(np.float32)
        attrs[name] = values

    attrs = unknown_where_flagged(attrs)
    crs = _parse_crs(header, path)
    meta = {
        "las": {
            "version": str(header.version),
            "point_format": header.point_format.id,
            "scales": header.scales.tolist(),
            "offsets": header.offsets.tolist(),
            "colour_depth": colour_depth,
            "extra_dims": [_extra_dim_params(header, name) for name in extra_names],
            "vlrs": [_vlr_record(vlr) for vlr in header.vlrs],
            "crs_at_read": crs,
            "wkt_bit": bool(header.global_encoding.wkt),
            "system_identifier": header.system_identifier,
            "file_source_id": header.file_source_id,
        }
    }
    return PointCloud(xyz, origin, crs, attrs, meta)


def write_las(
    cloud: PointCloud,
    path: str | Path,
    *,
    las14: bool = False,
    scale: float = DEFAULT_SCALE,
    every_known_flag: bool = False,
) -> Path:
    """Write a cloud as LAS or LAZ (by extension), atomically.

    A cloud read from LAS keeps its version, point format, scales and offsets, so a read → write
    round trip gives back identical integer coordinates; ``meta["vlrs"]`` (records with
    ``user_id``, ``record_id``, ``description``, ``data``) are added as VLRs. ``las14`` writes LAS 1.4 with the
    matching point format 6–10 (the products' format). Colour on a point format without RGB
    fields moves the file to the matching format with them (16-bit colour). Attributes that are
    not dimensions of the point format become extra bytes; unknown (NaN) colour is written as 0
    with a ``colour_known`` flag beside it (``io.known``; ``every_known_flag``: the flag also
    where all colour is known, as the tiles of one product write it). Clouds from elsewhere get
    a ``scale`` of 1 mm by default.
    """
    path = Path(path)
    layout: dict[str, Any] = dict(cloud.meta.get("las", {}))
    point_format = _target_point_format(cloud, layout, las14)
    version = "1.4" if las14 or not layout or point_format >= 6 else max(layout["version"], "1.2")  # RGB: ≥ 1.2
    header = laspy.LasHeader(version=version, point_format=point_format)
    scales = np.asarray(layout.get("scales", [scale] * 3), dtype=np.float64)
    offsets = np.asarray(layout.get("offsets", np.floor(cloud.origin)), dtype=np.float64)
    header.scales, header.offsets = scales, offsets
    header.system_identifier = layout.get("system_identifier", "GaussianFusion")
    header.file_source_id = layout.get("file_source_id", 0)
    header.generating_software = "GaussianFusion"

    standard = set(header.point_format.dimension_names)
    attrs = with_known_flags(_legacy_attrs_upgraded(dict(cloud.attrs), standard), standard, every_known_flag)
    extra_params, extra_values = _extra_dimensions(attrs, standard, layout)
    if extra_params:
        header.add_extra_dims(extra_params)
    _add_crs(header, cloud, layout, point_format)
    for record in cloud.meta.get("vlrs", []):  # records a stage adds (e.g. the thermal radiometry)
        header.vlrs.append(laspy.VLR(record["user_id"], record["record_id"], record["description"], record["data"]))

    points = laspy.ScaleAwarePointRecord.zeros(len(cloud), header=header)
    las = laspy.LasData(header=header, points=points)
    for axis, name in enumerate(COORDINATE_DIMENSIONS):
        integers = np.rint((cloud.xyz[:, axis] + (cloud.origin[axis] - offsets[axis])) / scales[axis])
        if len(cloud) and np.abs(integers).max() > np.iinfo(np.int32).max:
            raise InputError(path, f"coordinates do not fit LAS integers at scale {scales.tolist()}")
        las.points.array[name] = integers
    colour_max = float(2 ** layout.get("colour_depth", 16) - 1)
    for name, values in attrs.items():
        if name not in standard:
            continue
        if name in COLOUR_DIMENSIONS:
            values = np.round(np.nan_to_num(np.clip(values, 0, 1)) * colour_max)
        las[name] = values
    for name, values in extra_values.items():
        las[name] = values
    with atomic_path(path) as temporary:
        las.write(temporary, do_compress=path.suffix.lower() == ".laz",
                  laz_backend=laspy.LazBackend.LazrsParallel)
    return path


def checked_header(path: Path) -> laspy.LasHeader:
    """A LAS/LAZ file's header, once the file is known to exist, to be readable and to hold what
    its header declares (as far as its size can tell, before anything is allocated)."""
    if not path.is_file():
        raise InputError(path, "file not found")
    _check_declared_sizes(path)
    try:
        with laspy.open(path) as reader:
            header = reader.header
    except LAS_READ_ERRORS as error:
        raise InputError(path, f"not a readable LAS/LAZ file ({error})") from None
    declared = header.point_count
    expected_bytes = header.offset_to_point_data + declared * header.point_format.size
    size = path.stat().st_size
    if not header.are_points_compressed and size < expected_bytes:
        raise InputError(path, f"truncated: the header declares {declared} points ({expected_bytes} bytes), "
                               f"the file has {size} bytes")
    if header.are_points_compressed and declared * header.point_format.size > MAX_LAZ_RATIO * size:
        raise InputError(path, f"the header declares {declared} points, more than {MAX_LAZ_RATIO}× compression "
                               f"of its {size} bytes could hold (a corrupt header)")
    return header


def _check_declared_sizes(path: Path) -> None:
    """Refuse a header whose sizes cannot fit the file before anything is allocated by them: the
    offset of the points, the VLRs it declares (54 bytes at least each) between the header and
    the points, the extended VLRs (60 bytes at least each) in the file."""
    with path.open("rb") as handle:
        head = handle.read(375)
    if len(head) < 227 or head[:4] != b"LASF":
        return                                              # laspy says what is wrong with it
    size = path.stat().st_size
    header_size, point_offset, vlrs = struct.unpack_from("<HII", head, 94)
    if point_offset > size or header_size > point_offset:
        raise InputError(path, f"the header puts its points at byte {point_offset} (header of {header_size} bytes) "
                               f"in a file of {size} bytes (a corrupt header)")
    if header_size + 54 * vlrs > min(point_offset, size):
        raise InputError(path, f"the header declares {vlrs} VLRs, which do not fit the {size} bytes before "
                               "its points (a corrupt header)")
    if head[25] >= 4 and len(head) >= 244:                   # LAS 1.4: extended VLRs
        evlr_start, evlrs = struct.unpack_from("<QI", head, 235)
        if evlrs and (evlr_start > size or evlr_start + 60 * evlrs > size):
            raise InputError(path, f"the header declares {evlrs} extended VLRs at byte {evlr_start}, past the end "
                                   f"of the {size}-byte file")


def _colour_depth(las: laspy.LasData, dimension_names) -> int:
    return colour_depth_of(colour_maximum(las, dimension_names))


def colour_maximum(points, dimension_names) -> int:
    """The largest colour or NIR value of ``points`` (laspy points or a chunk of them); 0 without
    colour fields."""
    return max((int(np.asarray(points[name]).max(initial=0)) for name in COLOUR_DIMENSIONS
                if name in dimension_names), default=0)


def colour_depth_of(maximum: int) -> int:
    """8 when every colour value fits a byte (``maximum`` ≤ 255: 8-bit colour stored in 16-bit
    fields), else 16."""
    return 8 if 0 < maximum <= 255 else 16


def las_crs(path: str | Path) -> str | None:
    """The CRS (WKT) a LAS/LAZ file's header names, as ``read_las`` gives it, from its header alone."""
    path = Path(path)
    with laspy.open(path) as reader:
        return _parse_crs(reader.header, path)


def _parse_crs(header: laspy.LasHeader, path: Path) -> str | None:
    try:
        crs = header.parse_crs()
    except Exception as error:  # laspy/pyproj raise a variety of types on malformed CRS VLRs
        raise InputError(path, f"unreadable CRS in the VLRs ({error})") from None
    return None if crs is None else crs.to_wkt()


def _vlr_record(vlr) -> dict[str, Any]:
    data = vlr.record_data_bytes() if hasattr(vlr, "record_data_bytes") else bytes(vlr.record_data)
    return {"user_id": vlr.user_id, "record_id": vlr.record_id,
            "description": vlr.description, "data": data}


def _extra_dim_params(header: laspy.LasHeader, name: str) -> dict[str, Any]:
    info = header.point_format.dimension_by_name(name)
    return {
        "name": name,
        "type": info.dtype.base.str if info.num_elements == 1 else f"{info.num_elements}{info.dtype.base.str}",
        "description": info.description,
        "scales": None if info.scales is None else np.atleast_1d(info.scales).tolist(),
        "offsets": None if info.offsets is None else np.atleast_1d(info.offsets).tolist(),
    }


def _target_point_format(cloud: PointCloud, layout: dict, las14: bool) -> int:
    """The source's point format (its LAS 1.4 match with ``las14``), moved to the matching format
    with RGB fields when the cloud has colour the source format cannot hold (0, 1, 4, 6, 9 → 2, 3,
    5, 7, 10), and in LAS 1.4 to format 8 when it also has NIR; clouds from elsewhere: 6, 7 or 8."""
    has_rgb = all(name in cloud.attrs for name in ("red", "green", "blue"))
    if not layout:
        return (8 if "nir" in cloud.attrs else 7) if has_rgb else 6
    target = int(layout["point_format"])
    if has_rgb:
        target = WITH_RGB.get(target, target)
    if las14:
        target = LAS14_POINT_FORMAT[target]
    if has_rgb and "nir" in cloud.attrs and target == 7:
        target = 8
    return target


def _legacy_attrs_upgraded(attrs: dict[str, np.ndarray], standard: set[str]) -> dict[str, np.ndarray]:
    """Rename legacy dimensions that a LAS 1.4 point format spells differently."""
    if "scan_angle_rank" in attrs and "scan_angle_rank" not in standard and "scan_angle" in standard:
        degrees = attrs.pop("scan_angle_rank").astype(np.float64)
        attrs["scan_angle"] = np.round(degrees / SCAN_ANGLE_DEGREES_PER_COUNT).astype(np.int16)
    return attrs


def _extra_dimensions(
    attrs: dict[str, np.ndarray], standard: set[str], layout: dict
) -> tuple[list[laspy.ExtraBytesParams], dict[str, np.ndarray]]:
    """Extra-bytes definitions and values for every attribute the point format lacks."""
    known = {params["name"]: params for params in layout.get("extra_dims", [])}
    params_list, values_by_name = [], {}
    for name, values in attrs.items():
        if name in standard:
            continue
        if name in known:
            params = known[name]
            params_list.append(laspy.ExtraBytesParams(
                name=name, type=params["type"], description=params["description"],
                scales=None if params["scales"] is None else np.asarray(params["scales"]),
                offsets=None if params["offsets"] is None else np.asarray(params["offsets"]),
            ))
            values_by_name[name] = values
            continue
        values = np.asarray(values)
        if values.dtype == bool:
            values = values.astype(np.uint8)
        if values.dtype.kind not in "iuf":
            raise InputError(None, f"attribute {name!r} of type {values.dtype} cannot be stored in LAS")
        columns = [values] if values.ndim == 1 else [values[:, i] for i in range(values.shape[1])]
        suffixes = [""] if values.ndim == 1 else [f"_{i}" for i in range(values.shape[1])]
        for column, suffix in zip(columns, suffixes):
            column_name = f"{name}{suffix}"[:32]
            params_list.append(laspy.ExtraBytesParams(name=column_name, type=column.dtype.str))
            values_by_name[column_name] = column
    return params_list, values_by_name


def _add_crs(header: laspy.LasHeader, cloud: PointCloud, layout: dict, point_format: int) -> None:
    """Copy the file's VLRs verbatim while its CRS still holds, else write the cloud's CRS anew.

    Point formats 6–10 require the CRS as WKT, so GeoTIFF-key VLRs are dropped for them.
    """
    crs_unchanged = bool(layout) and layout.get("crs_at_read") is not None \
        and cloud.crs is not None and same_crs(cloud.crs, layout["crs_at_read"])
    keep_crs_vlrs = crs_unchanged and (point_format < 6 or _has_wkt(layout))
    for record in layout.get("vlrs", []):
        is_crs = record["record_id"] in CRS_VLR_RECORD_IDS and record["user_id"] == "LASF_Projection"
        if is_crs and not (keep_crs_vlrs and (point_format < 6 or record["record_id"] == 2112)):
            continue
        header.vlrs.append(laspy.VLR(record["user_id"], record["record_id"],
                                     record["description"], record["data"]))
    if keep_crs_vlrs:
        header.global_encoding.wkt = layout["wkt_bit"] or point_format >= 6
    elif cloud.crs is not None:
        import pyproj

        header.add_crs(pyproj.CRS.from_user_input(cloud.crs))


def _has_wkt(layout: dict) -> bool:
    return any(record["record_id"] == 2112 and record["user_id"] == "LASF_Projection"
               for record in layout.get("vlrs", []))
