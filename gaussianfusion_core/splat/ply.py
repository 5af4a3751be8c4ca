"""Splats as the standard 3DGS PLY (read and written with ``plyfile``).

The layout the reference implementation writes and SuperSplat and PlayCanvas read: one binary
little-endian ``vertex`` element with float32 ``x, y, z, nx, ny, nz`` (normals 0), ``f_dc_0..2``,
``f_rest_0..`` (channel-major: all red coefficients, then green, then blue), ``opacity`` (logit),
``scale_0..2`` (log), ``rot_0..3`` (w, x, y, z). Our extras (``temperature``, ``cluster``,
``colour_known``, …) follow as further float32 properties (readers such as gsply expect every
property to be a float), which those readers ignore; the integer ones (``INTEGER_EXTRAS``) come
back as integers.

Centres are written relative to the splats' origin (float32 keeps sub-millimetre offsets within
a few kilometres); the origin and the CRS travel in ``comment`` lines (``gaussianfusion origin X Y Z``,
``gaussianfusion crs "WKT"`` — the WKT as a JSON string, so any character fits PLY's ASCII
comments —, ``gaussianfusion antialiased``), so that reading gives the float64 georeferenced splats back. A file
without them reads with origin 0.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.atomic import atomic_path
from gaussianfusion_core.splat.gaussians import SH_REST, Splats

ORIGIN_COMMENT, CRS_COMMENT, ANTIALIASED_COMMENT = "gaussianfusion origin", "gaussianfusion crs", "gaussianfusion antialiased"
INTEGER_EXTRAS = {"cluster": np.int32, "colour_known": np.uint8}
STANDARD = ("x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
            "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")


def write_splats_ply(splats: Splats, path: str | Path) -> Path:
    """Write ``splats`` to ``path`` (see the module), atomically."""
    from plyfile import PlyData, PlyElement

    n, rest = len(splats), splats.sh_rest.shape[1]
    columns: dict[str, np.ndarray] = {}
    for axis, name in enumerate("xyz"):
        columns[name] = splats.centres[:, axis].astype(np.float32)
    for name in ("nx", "ny", "nz"):
        columns[name] = np.zeros(n, np.float32)
    for channel in range(3):
        columns[f"f_dc_{channel}"] = splats.sh_dc[:, channel]
    channel_major = splats.sh_rest.transpose(0, 2, 1).reshape(n, 3 * rest)
    for index in range(3 * rest):
        columns[f"f_rest_{index}"] = channel_major[:, index]
    columns["opacity"] = splats.opacity_logits
    for axis in range(3):
        columns[f"scale_{axis}"] = splats.log_scales[:, axis]
    for axis in range(4):
        columns[f"rot_{axis}"] = splats.quaternions[:, axis]
    for name, values in splats.extras.items():
        if name in columns:
            raise InputError(None, f"splat extra {name!r} would overwrite a standard 3DGS property")
        columns[name] = values.astype(np.float32)
    vertices = np.empty(n, dtype=[(name, values.dtype) for name, values in columns.items()])
    for name, values in columns.items():
        vertices[name] = values
    comments = [f"{ORIGIN_COMMENT} {' '.join(repr(float(v)) for v in splats.origin)}"]
    if splats.antialiased:
        comments.append(ANTIALIASED_COMMENT)
    if splats.crs:
        comments.append(f"{CRS_COMMENT} {json.dumps(splats.crs)}")     # a JSON string: ASCII, one line
    path = Path(path)
    with atomic_path(path) as temporary:
        PlyData([PlyElement.describe(vertices, "vertex")], text=False, byte_order="<",
                comments=comments).write(str(temporary))
    return path


def read_splats_ply(path: str | Path) -> Splats:
    """Splats from a 3DGS PLY (ours or any writer's); a file that is not one is an error naming it."""
    from plyfile import PlyData, PlyParseError

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    try:
        data = PlyData.read(str(path))
        vertices = data["vertex"].data
    except (PlyParseError, KeyError, ValueError, IndexError, EOFError, OSError, TypeError) as error:
        raise InputError(path, f"not a readable PLY with a vertex element ({error})") from None
    names = vertices.dtype.names or ()
    missing = [name for name in STANDARD if name not in names and name not in ("nx", "ny", "nz")]
    if missing:
        raise InputError(path, f"not a 3DGS splat PLY: no {', '.join(missing)} properties")
    rest_names = sorted((name for name in names if name.startswith("f_rest_")), key=lambda name: int(name[7:]))
    if len(rest_names) % 3 or len(rest_names) // 3 not in SH_REST.values():
        raise InputError(path, f"{len(rest_names)} f_rest properties: not 3 × 0, 3, 8 or 15")
    n, rest = len(vertices), len(rest_names) // 3

    def stacked(*columns: str) -> np.ndarray:
        return np.stack([np.asarray(vertices[name], dtype=np.float64) for name in columns], axis=1)

    origin, crs, antialiased = np.zeros(3), None, False
    for comment in data.comments:
        if comment.startswith(ORIGIN_COMMENT):
            try:
                origin = np.array([float(v) for v in comment[len(ORIGIN_COMMENT):].split()], dtype=np.float64).reshape(3)
            except ValueError:
                raise InputError(path, f"unreadable origin comment {comment!r}") from None
        elif comment.strip() == ANTIALIASED_COMMENT:
            antialiased = True
        elif comment.startswith(CRS_COMMENT):
            try:
                crs = json.loads(comment[len(CRS_COMMENT):].strip()) or None
            except json.JSONDecodeError:
                raise InputError(path, f"unreadable CRS comment {comment[:60]!r}") from None
    sh_rest = stacked(*rest_names).reshape(n, 3, rest).transpose(0, 2, 1) if rest else None
    extras = {name: np.asarray(vertices[name]).astype(INTEGER_EXTRAS.get(name, np.float32)) for name in names
              if name not in STANDARD and not name.startswith("f_rest_")}
    try:
        return Splats(centres=stacked("x", "y", "z"), log_scales=stacked("scale_0", "scale_1", "scale_2"),
                      quaternions=stacked("rot_0", "rot_1", "rot_2", "rot_3"),
                      opacity_logits=np.asarray(vertices["opacity"], np.float64), sh_dc=stacked("f_dc_0", "f_dc_1", "f_dc_2"),
                      sh_rest=sh_rest, origin=origin, extras=extras, crs=crs, antialiased=antialiased)
    except InputError as error:
        raise InputError(path, error.problem) from None
