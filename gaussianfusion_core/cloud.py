"""The data model: a point cloud with float64 coordinates relative to a float64 origin.

Projected survey coordinates (UTM, Lambert-93, state plane) are large numbers; keeping the origin
apart means every computation works on small offsets and never loses millimetres. Attributes are
named per-point arrays with canonical names and units (``ATTRIBUTE_UNITS``); format details that a
writer needs to reproduce a file exactly (LAS scales, point format, colour depth) live in ``meta``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Mapping, Sequence

import numpy as np

from gaussianfusion_core.errors import InputError

#: Canonical attribute names and their units inside GaussianFusion. Other attributes keep the name
#: their file gave them (LAS dimensions keep laspy's names and integer types).
ATTRIBUTE_UNITS: dict[str, str] = {
    "red": "colour, float 0–1",
    "green": "colour, float 0–1",
    "blue": "colour, float 0–1",
    "nir": "near-infrared, float 0–1",
    "temperature": "°C",
    "tau": "normalised temperature, float 0–1 over the flight",
    "normal_x": "unit normal, x component",
    "normal_y": "unit normal, y component",
    "normal_z": "unit normal, z component",
    "intensity": "sensor return strength, raw counts",
    "classification": "ASPRS class code",
    "confidence": "per-point confidence of transferred attributes, 0 (none) – 1",
    "source_modality": "bit mask of contributing modalities: 1 lidar, 2 rgb, 4 thermal",
}

#: ASPRS standard point classes (LAS 1.4 R15, table 17); 19–63 reserved, 64–255 user definable.
ASPRS_CLASSES: dict[int, str] = {
    0: "never classified", 1: "unclassified", 2: "ground", 3: "low vegetation", 4: "medium vegetation",
    5: "high vegetation", 6: "building", 7: "low point (noise)", 8: "reserved (model key point)", 9: "water",
    10: "rail", 11: "road surface", 12: "reserved (overlap)", 13: "wire – guard", 14: "wire – conductor",
    15: "transmission tower", 16: "wire-structure connector", 17: "bridge deck", 18: "high noise",
}


def asprs_class_name(code: int) -> str:
    """The ASPRS name of a class code (``6`` → ``building``; 64+ → ``user class 64``)."""
    code = int(code)
    if code in ASPRS_CLASSES:
        return ASPRS_CLASSES[code]
    return f"user class {code}" if code >= 64 else f"reserved class {code}"


@dataclass(frozen=True, eq=False)
class PointCloud:
    """Points ``xyz`` (N, 3) float64 relative to ``origin`` (3,) float64, in ``crs`` (WKT or None).

    ``attrs`` maps names to (N,) or (N, k) arrays; ``meta`` carries format layout for writers.
    """

    xyz: np.ndarray
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    crs: str | None = None
    attrs: Mapping[str, np.ndarray] = field(default_factory=dict)
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        xyz = np.asarray(self.xyz, dtype=np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise InputError(None, f"point coordinates must have shape (N, 3), got {xyz.shape}")
        origin = np.asarray(self.origin, dtype=np.float64).reshape(3)
        attrs = {name: np.asarray(values) for name, values in self.attrs.items()}
        for name, values in attrs.items():
            if values.shape[:1] != (len(xyz),):
                raise InputError(
                    None, f"attribute {name!r} has {values.shape[:1]} values for {len(xyz)} points"
                )
        object.__setattr__(self, "xyz", xyz)
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "attrs", attrs)
        object.__setattr__(self, "meta", dict(self.meta))

    @classmethod
    def from_absolute(
        cls,
        xyz_absolute: np.ndarray,
        crs: str | None = None,
        attrs: Mapping[str, np.ndarray] | None = None,
        origin: np.ndarray | None = None,
    ) -> "PointCloud":
        """Build a cloud from absolute coordinates (N, 3); the origin defaults to the rounded minimum."""
        xyz_absolute = np.asarray(xyz_absolute, dtype=np.float64)
        if origin is None:
            origin = np.floor(xyz_absolute.min(axis=0)) if len(xyz_absolute) else np.zeros(3)
        return cls(xyz_absolute - origin, np.asarray(origin, float), crs, attrs or {})

    def __len__(self) -> int:
        return len(self.xyz)

    @property
    def absolute_xyz(self) -> np.ndarray:
        """Absolute coordinates (N, 3) float64 in the cloud's CRS."""
        return self.xyz + self.origin

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Absolute (min, max) corners, each (3,) float64."""
        if not len(self):
            raise InputError(None, "an empty cloud has no bounds")
        return self.xyz.min(axis=0) + self.origin, self.xyz.max(axis=0) + self.origin

    def xyz_relative_to(self, origin: np.ndarray) -> np.ndarray:
        """Coordinates (N, 3) relative to another origin, without passing through absolute values."""
        return self.xyz + (self.origin - np.asarray(origin, dtype=np.float64))

    def with_origin(self, origin: np.ndarray) -> "PointCloud":
        """The same points expressed relative to ``origin``."""
        return replace(self, xyz=self.xyz_relative_to(origin), origin=np.asarray(origin, float))

    def with_attrs(self, **attrs: np.ndarray) -> "PointCloud":
        """A copy with attributes added or replaced."""
        return replace(self, attrs={**self.attrs, **attrs})

    def without_attrs(self, *names: str) -> "PointCloud":
        """A copy without the named attributes."""
        return replace(self, attrs={k: v for k, v in self.attrs.items() if k not in names})

    def select(self, index: np.ndarray) -> "PointCloud":
        """The points picked by a boolean mask (N,) or an integer index array."""
        index = np.asarray(index)
        return replace(
            self,
            xyz=self.xyz[index],
            attrs={name: values[index] for name, values in self.attrs.items()},
        )

    def subsample(self, count: int, seed: int) -> "PointCloud":
        """A seeded random subset of ``count`` points (all points when the cloud is smaller)."""
        if count >= len(self):
            return self
        index = np.sort(np.random.default_rng(seed).choice(len(self), size=count, replace=False))
        return self.select(index)

    def transform(self, matrix: np.ndarray) -> "PointCloud":
        """Apply a 4 × 4 rigid/affine transform given in absolute coordinates of the CRS.

        x' = R x + t becomes, relative to the origin o, x_rel' = R x_rel + (R o + t − o), so the
        large origin never multiplies into the per-point offsets. Normals (``normal_x``, ``_y``,
        ``_z``) turn with the surface: by the inverse transpose of R, made unit again (R itself
        for a rotation), in their own dtype.
        """
        matrix = np.asarray(matrix, dtype=np.float64)
        if matrix.shape != (4, 4):
            raise InputError(None, f"a transform must be 4 × 4, got {matrix.shape}")
        rotation, translation = matrix[:3, :3], matrix[:3, 3]
        shift = rotation @ self.origin + translation - self.origin
        moved = replace(self, xyz=self.xyz @ rotation.T + shift)
        names = tuple(f"normal_{axis}" for axis in "xyz")
        if not all(name in self.attrs for name in names):
            return moved
        normals = np.column_stack([np.asarray(self.attrs[name], dtype=np.float64) for name in names])
        turned = normals @ np.linalg.inv(rotation)
        length = np.linalg.norm(turned, axis=1, keepdims=True)
        turned = np.divide(turned, length, out=np.full_like(turned, np.nan), where=length > 0)
        return moved.with_attrs(**{name: turned[:, axis].astype(np.asarray(self.attrs[name]).dtype)
                                   for axis, name in enumerate(names)})

    def to_crs(self, crs: str) -> "PointCloud":
        """Reproject into ``crs`` (any pyproj-readable definition) with pyproj; Z is kept as is."""
        from pyproj import CRS, Transformer

        if self.crs is None:
            raise InputError(None, "cannot reproject a cloud whose CRS is unknown")
        source, target = CRS.from_user_input(self.crs), CRS.from_user_input(crs)
        if source.equals(target):
            return self
        transformer = Transformer.from_crs(source, target, always_xy=True)
        absolute = self.absolute_xyz
        x, y = transformer.transform(absolute[:, 0], absolute[:, 1])
        reprojected = np.column_stack([x, y, absolute[:, 2]])
        origin = np.floor(reprojected.min(axis=0)) if len(self) else np.zeros(3)
        return replace(self, xyz=reprojected - origin, origin=origin, crs=target.to_wkt())


def same_crs(crs_a: str | None, crs_b: str | None) -> bool:
    """True when both CRSs are known and equal, or either is unknown (nothing to reconcile)."""
    if crs_a is None or crs_b is None:
        return True
    from pyproj import CRS

    return CRS.from_user_input(crs_a).equals(CRS.from_user_input(crs_b))


def in_common_crs(reference: PointCloud, other: PointCloud) -> PointCloud:
    """``other`` reprojected into ``reference``'s CRS when both are known and differ."""
    if same_crs(reference.crs, other.crs):
        return other
    return other.to_crs(reference.crs)


def concat(clouds: Sequence[PointCloud]) -> PointCloud:
    """Concatenate clouds in the first one's origin and CRS; attributes common to all are kept."""
    if not clouds:
        raise InputError(None, "nothing to concatenate")
    first = clouds[0]
    aligned = [in_common_crs(first, cloud) for cloud in clouds]
    common = set(first.attrs).intersection(*(cloud.attrs for cloud in aligned))
    return PointCloud(
        np.concatenate([cloud.xyz_relative_to(first.origin) for cloud in aligned]),
        first.origin,
        first.crs,
        {name: np.concatenate([cloud.attrs[name] for cloud in aligned]) for name in sorted(common)},
        first.meta,
    )
