"""PLY with any vertex properties: ASCII, binary little endian and binary big endian.

Vertices are read whole into a structured numpy array (no per-point Python). x/y/z stay float64
when the file stores doubles. ``red/green/blue`` become float 0–1 and ``nx/ny/nz`` become
``normal_x/y/z``; every other property keeps its name and type. The original property types are
remembered so that a read → write round trip gives the same properties back. Unknown (NaN)
integer colour is written as 0 with a ``colour_known`` flag beside it (``io.known``).

Per-point fields beyond position, colour and normal (cluster, classification, residual,
temperature, τ, confidence, …) are written as ``scalar_<name>`` properties: CloudCompare loads
those as scalar fields by itself and drops other names. Reading takes both spellings
(``scalar_cluster`` and ``cluster`` become ``cluster``).

Coordinates are written absolute, as doubles: a viewer that ignores a comment would otherwise
place a local-frame file silently at the wrong place. CloudCompare offers (and in ``-SILENT``
mode applies) a global shift for such files; the shift is lossless.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, BinaryIO, Iterator, Sequence

import numpy as np

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.atomic import atomic_path
from gaussianfusion_core.io.known import unknown_where_flagged, with_known_flags

PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
NUMPY_TO_PLY = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort",
                "i4": "int", "u4": "uint", "f4": "float", "f8": "double"}
FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
CANONICAL_NAMES = {"nx": "normal_x", "ny": "normal_y", "nz": "normal_z"}
COLOUR_NAMES = ("red", "green", "blue")
#: Property names every viewer knows; any other per-point field is written as ``scalar_<name>``.
STANDARD_NAMES = {"x", "y", "z", *COLOUR_NAMES, "alpha", *CANONICAL_NAMES}
SCALAR_PREFIX = "scalar_"


def field_name(ply_name: str, taken: set[str]) -> str:
    """The attribute a PLY property becomes: ``scalar_cluster`` → ``cluster`` (unless the file
    also holds ``cluster``), ``nx`` → ``normal_x``, any other name as it is."""
    bare = ply_name[len(SCALAR_PREFIX):] if ply_name.startswith(SCALAR_PREFIX) else ply_name
    if bare != ply_name and (bare in taken or bare in STANDARD_NAMES or not bare):
        bare = ply_name
    return CANONICAL_NAMES.get(bare, bare)


def property_name(field: str) -> str:
    """The PLY property a cloud attribute is written as (the inverse of ``field_name``)."""
    reverse = {canonical: name for name, canonical in CANONICAL_NAMES.items()}
    if field in reverse:
        return reverse[field]
    return field if field in STANDARD_NAMES else SCALAR_PREFIX + field


def read_ply(path: str | Path, origin: np.ndarray | None = None) -> PointCloud:
    """Read the vertex element of a PLY file into a cloud, in the frame of ``origin`` (3,) when
    given (a tile of a larger file, ``io.ply_tiles``), else of the floor of its lowest corner."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    with path.open("rb") as handle:
        file_format, elements = _read_header(handle, path)
        vertices = _read_vertices(handle, path, file_format, elements)
    names = vertices.dtype.names
    if not {"x", "y", "z"} <= set(names):
        raise InputError(path, "PLY vertices have no x/y/z properties")
    absolute = np.column_stack([vertices[axis].astype(np.float64) for axis in "xyz"])
    if len(absolute) and not np.isfinite(absolute).all():
        raise InputError(path, "coordinates contain NaN or infinity")
    if origin is None:
        origin = np.floor(absolute.min(axis=0)) if len(absolute) else np.zeros(3)
    fields = {name: field_name(name, set(names)) for name in names if name not in ("x", "y", "z")}
    attrs: dict[str, np.ndarray] = {}
    for name in names:
        if name in "xyz":
            continue
        values = np.ascontiguousarray(vertices[name]).astype(vertices.dtype[name].newbyteorder("="))
        if name in COLOUR_NAMES and values.dtype.kind == "u":
            values = (values / float(np.iinfo(values.dtype).max)).astype(np.float32)
        attrs[fields[name]] = values
    property_types = {fields.get(name, name): vertices.dtype[name].base.str[1:] for name in names}
    return PointCloud(absolute - origin, origin, None, unknown_where_flagged(attrs),
                      {"ply": {"property_types": property_types}})


def write_ply(cloud: PointCloud, path: str | Path, *, binary: bool = True) -> Path:
    """Write the cloud's points and attributes as PLY vertices (binary little endian by default)."""
    path = Path(path)
    original_types = cloud.meta.get("ply", {}).get("property_types", {})
    absolute = cloud.absolute_xyz
    columns: list[tuple[str, np.ndarray]] = []
    for axis, name in enumerate("xyz"):
        columns.append((name, absolute[:, axis].astype(original_types.get(name, "f8"))))
    integer_colour = {name for name in COLOUR_NAMES if np.dtype(original_types.get(name, "u1")).kind in "iu"}
    for name, values in with_known_flags(dict(cloud.attrs), integer_colour).items():
        ply_name = property_name(name)
        values = np.asarray(values)
        if values.dtype == bool:
            values = values.astype(np.uint8)
        if ply_name in COLOUR_NAMES and values.dtype.kind == "f":
            colour_type = np.dtype(original_types.get(ply_name, "u1"))
            values = np.round(np.nan_to_num(np.clip(values, 0, 1)) * np.iinfo(colour_type).max)
            values = values.astype(colour_type)
        elif name in original_types:
            values = values.astype(original_types[name])
        if values.dtype.kind not in "iuf" or values.dtype.str[1:] not in NUMPY_TO_PLY:
            values = values.astype(np.float64 if values.dtype.kind == "f" else np.int32)
        if values.ndim == 1:
            columns.append((ply_name, values))
        else:
            columns.extend((f"{ply_name}_{i}", values[:, i]) for i in range(values.shape[1]))
    dtype = np.dtype([(name, "<" + values.dtype.str[1:]) for name, values in columns])
    vertices = np.empty(len(cloud), dtype=dtype)
    for name, values in columns:
        vertices[name] = values
    with atomic_path(path) as temporary, temporary.open("wb") as handle:
        handle.write(vertex_header(dtype, len(cloud), ["written by GaussianFusion"], binary))
        if binary:
            handle.write(vertices.tobytes())
        else:
            formats = ["%.17g" if dtype[name].kind == "f" else "%d" for name in dtype.names]
            np.savetxt(handle, vertices, fmt=formats)
    return path


def vertex_chunks(path: str | Path, chunk_points: int) -> Iterator[np.ndarray]:
    """A PLY file's vertex records, ``chunk_points`` at a time, never all in memory: binary ones
    memory-mapped, ASCII ones parsed a chunk of rows at a time (as ``read_ply`` types them)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    with path.open("rb") as handle:
        file_format, elements = _read_header(handle, path)
        byte_order = FORMATS[file_format]
        for element in elements:
            if any(prop[1] == "list" for prop in element["properties"]):
                raise InputError(path, "list properties on PLY vertices are not supported" if element["name"] == "vertex"
                                 else f"PLY element {element['name']!r} with lists precedes the vertices")
            dtype = np.dtype([(prop[0], (byte_order or "<") + prop[1]) for prop in element["properties"]])
            if element["name"] != "vertex":
                _skip_block(handle, path, dtype, element["count"], byte_order)
                continue
            if byte_order is None:
                for start in range(0, element["count"], chunk_points):
                    yield _read_block(handle, path, dtype, min(chunk_points, element["count"] - start), None)
                return
            offset = handle.tell()
            if offset + dtype.itemsize * element["count"] > path.stat().st_size:
                raise InputError(path, f"truncated: expected {element['count']} vertices of {dtype.itemsize} bytes")
            mapped = np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=(element["count"],)) \
                if element["count"] else np.zeros(0, dtype=dtype)
            for start in range(0, element["count"], chunk_points):
                yield np.array(mapped[start:start + chunk_points])
            return
    raise InputError(path, "PLY file has no vertex element")


def vertex_header(dtype: np.dtype, count: int, comments: Sequence[str] = (), binary: bool = True) -> bytes:
    """The header of a PLY of ``count`` vertex records of ``dtype`` (its property types and, when
    ``binary``, its byte order), with ``comments``."""
    order = "ascii" if not binary else "binary_big_endian" if dtype[0].byteorder == ">" else "binary_little_endian"
    lines = ["ply", f"format {order} 1.0", *(f"comment {comment}" for comment in comments), f"element vertex {count}",
             *(f"property {NUMPY_TO_PLY[dtype[name].str[1:]]} {name}" for name in dtype.names), "end_header"]
    return ("\n".join(lines) + "\n").encode("ascii")


def _skip_block(handle: BinaryIO, path: Path, dtype: np.dtype, count: int, byte_order) -> None:
    """Past an element's records, read in chunks."""
    for start in range(0, count, 1_000_000):
        _read_block(handle, path, dtype, min(1_000_000, count - start), byte_order)


def _read_header(handle: BinaryIO, path: Path) -> tuple[str, list[dict[str, Any]]]:
    if handle.readline().strip() != b"ply":
        raise InputError(path, "not a PLY file (no 'ply' magic line)")
    file_format, elements = None, []
    while True:
        line = handle.readline()
        if not line:
            raise InputError(path, "PLY header has no end_header line")
        words = line.decode("ascii", errors="replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            break
        if len(words) < 2 or (words[0] in ("element", "property") and len(words) < 3):
            raise InputError(path, f"PLY header line {line.strip()[:40]!r} is incomplete")
        if words[0] == "format":
            if words[1] not in FORMATS:
                raise InputError(path, f"unknown PLY format {words[1]!r}")
            file_format = words[1]
        elif words[0] == "element":
            if not words[2].isdigit():
                raise InputError(path, f"PLY element {words[1]!r} has no count ({words[2][:20]!r})")
            elements.append({"name": words[1], "count": int(words[2]), "properties": []})
        elif words[0] == "property" and elements:
            if words[1] == "list" and len(words) < 5:
                raise InputError(path, f"PLY list property line {line.strip()[:40]!r} is incomplete")
            if words[1] == "list":
                elements[-1]["properties"].append((words[4], "list", words[2], words[3]))
            elif words[1] in PLY_TYPES:
                elements[-1]["properties"].append((words[2], PLY_TYPES[words[1]]))
            else:
                raise InputError(path, f"unknown PLY property type {words[1]!r}")
    if file_format is None:
        raise InputError(path, "PLY header has no format line")
    return file_format, elements


def _read_vertices(handle: BinaryIO, path: Path, file_format: str, elements: list) -> np.ndarray:
    byte_order = FORMATS[file_format]
    for element in elements:
        has_list = any(prop[1] == "list" for prop in element["properties"])
        if element["name"] == "vertex":
            if has_list:
                raise InputError(path, "list properties on PLY vertices are not supported")
            dtype = np.dtype([(prop[0], (byte_order or "<") + prop[1]) for prop in element["properties"]])
            return _read_block(handle, path, dtype, element["count"], byte_order)
        if has_list:
            raise InputError(path, f"PLY element {element['name']!r} with lists precedes the vertices")
        dtype = np.dtype([(prop[0], (byte_order or "<") + prop[1]) for prop in element["properties"]])
        _read_block(handle, path, dtype, element["count"], byte_order)
    raise InputError(path, "PLY file has no vertex element")


def _read_block(handle: BinaryIO, path: Path, dtype: np.dtype, count: int, byte_order) -> np.ndarray:
    if byte_order is None:
        table = np.loadtxt(handle, dtype=np.float64, ndmin=2, max_rows=count) if count \
            else np.zeros((0, len(dtype)))
        if len(table) < count:
            raise InputError(path, f"truncated: expected {count} ASCII rows, found {len(table)}")
        if table.shape[1] < len(dtype.names):
            raise InputError(path, "ASCII PLY rows have fewer values than properties")
        block = np.empty(count, dtype=dtype)
        for column, name in enumerate(dtype.names):
            block[name] = table[:, column]
        return block
    position = handle.tell()
    remaining = handle.seek(0, 2) - position
    handle.seek(position)
    if dtype.itemsize * count > remaining:                  # refused before a read sized by the header
        raise InputError(path, f"truncated: expected {count} vertices of {dtype.itemsize} bytes")
    data = handle.read(dtype.itemsize * count)
    if len(data) < dtype.itemsize * count:
        raise InputError(path, f"truncated: expected {count} vertices of {dtype.itemsize} bytes")
    return np.frombuffer(data, dtype=dtype, count=count)
