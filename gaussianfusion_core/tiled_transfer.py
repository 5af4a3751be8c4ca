"""A second cloud's attributes moved onto the LiDAR tile by tile, for flights larger than memory.

A second cloud (an RGB or a thermal cloud, as a LAS/LAZ or PLY file, or reconstructed from the
modality's images) is cut into tiles of its own, on its own grid of the LiDAR's tile size and halo
(``io.tile_cloud``). Images are reconstructed whole first (``reconstruct_cloud``: structure from
motion is a flight-level stage, its bundle adjustment tying every image; its cloud is as large as
the images' matches, not the LiDAR), and the reconstruction kept beside the tiles. Each is
registered onto the LiDAR once, on seeded flight-level samples of both tiled files (``register_tiles``:
``register.register`` of ``tiled_stages.tiled_sample`` of each; ``align_cloud_tiles`` keeps the
tiles and the registration in one folder). As each LiDAR tile is fused, the second cloud is
placed onto the LiDAR's grid (``PlacedCloud.around``): its tiles whose moved box reaches the
LiDAR tile's halo are read, their own points moved by the registration (``PointCloud.transform``,
as ``integrate.align_sensor_clouds`` moves the whole cloud) and those within the halo kept.

The transfer (``transfer_tile``) is ``integrate.fuse``'s: adaptive Gaussian kNN
(``transfer.interpolate``, k = 8), unassigned beyond 3 × the second cloud's point spacing. A
point's value is the whole aligned cloud's when its k nearest second-cloud points are in the halo
(checked per tile, as the other tiled stages' neighbourhoods are: a point with its k-th nearest
farther than the halo's edge fails the stage) and the halo is at least the 3 × spacing beyond
which a point is unassigned. The spacing is ``register.estimate_spacing``'s — the median nearest-
neighbour distance of a seeded sample of 20,000 points — each point's neighbour found on its tile
+ halo (exact while the median is below the halo, however far a stray point's neighbour is); a thermal cloud's τ scales its temperatures over the whole cloud, as ``read_sensor_clouds`` does
(each tile's stored beside the alignment, their percentiles taken exactly from those files,
``TauScale.stored_bounds``); both in one pass (``measure_cloud_tiles``).
A thermal cloud reconstructed from frames keeps the τ its frames gave it (scaled over every pixel of
the flight's frames, as ``sensor_clouds``' is).

A fusion without the LiDAR (RGB-T) keeps its reference cloud's geometry, as ``integrate.fuse``
does (``fusion_reference``: the RGB cloud, else the thermal one), so it is made on that cloud's
own tiles (``fusion_tiles``): the other cloud is placed on their grid by its registration and the
inverse of the reference's (``relative_motion``; a rigid motion keeps every distance, so the
transfer is the aligned clouds'), and each fused tile is then moved into the LiDAR's frame by the
reference's registration (``MovedReference``), with each point's registration residual: its
distance to the nearest LiDAR point, the LiDAR placed on the reference's grid likewise (unknown
where that point may lie past the halo).
"""

from __future__ import annotations

import functools
import json
import tempfile
from concurrent.futures import Executor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple, Sequence

import numpy as np

from gaussianfusion_core.cloud import PointCloud, concat, same_crs
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.atomic import atomic_folder
from gaussianfusion_core.io import tile_cloud
from gaussianfusion_core.io.las_tiles import TiledFile, load_tiled, read_tile, tile_stamp, tiled_crs
from gaussianfusion_core.progress import Progress
from gaussianfusion_core.thermal import TauScale, tau_between
from gaussianfusion_core.tiled_stages import (
    check_neighbourhoods,
    chosen_points,
    nearest_other_distances,
    spacing_median,
    spacing_probes,
    tiled_sample,
)
from gaussianfusion_core.tiles import map_tiles
from gaussianfusion_core.transfer import InterpolationParams

if TYPE_CHECKING:   # registration (open3d, small_gicp) is the driver's, not the tile workers'
    from gaussianfusion_core.flight import AlignedCloudsParams, FlightManifest, ModalityInput, SensorCloudsParams
    from gaussianfusion_core.register import RegistrationParams, RegistrationResult

#: The record of a folder of aligned cloud tiles (``align_cloud_tiles``).
ALIGNMENT_INDEX = "alignment.json"
#: The spacings beyond which a point is unassigned.
UNASSIGNED_SPACINGS = 3.0
#: Where a modality reconstructed from images is kept in the alignment's folder
#: (``reconstruct_cloud``), its cloud's file there and the reconstruction's record.
RECONSTRUCTION_FOLDER, RECONSTRUCTED_CLOUD, RECONSTRUCTION_RECORD = "{modality}_reconstruction", "cloud.laz", \
    "reconstruction.json"


@dataclass(frozen=True)
class CloudAlignment:
    """One second cloud tiled and registered: its ``modality``, its file or image folder
    (``source``), its tiles' folder (``tiles``, relative to the alignment's), the points of each
    sample the registration ran on (``sampled``: second cloud, LiDAR), the registration's record
    (``RegistrationResult.as_dict``: its ``transform``, absolute, maps the cloud onto the LiDAR) and,
    for images, the reconstruction's folder (``reconstruction``, relative to the alignment's; None
    for a cloud file)."""

    modality: str
    source: str
    tiles: str
    sampled: tuple[int, int]
    registration: dict
    reconstruction: str | None = None

    @property
    def transform(self) -> np.ndarray:
        return np.asarray(self.registration["transform"], dtype=np.float64)


def second_modalities(manifest: FlightManifest) -> dict[str, ModalityInput]:
    """The flight's modalities besides the LiDAR's that bring geometry, modality → input: a cloud
    file, or images (which are reconstructed, a cloud beside them unread, as ``read_sensor_clouds`` does)."""
    return {modality: spec for modality, spec in manifest.inputs.items()
            if modality != "lidar" and (spec.images is not None or spec.cloud is not None)}


def reconstruct_cloud(spec: ModalityInput, params: SensorCloudsParams, folder: str | Path, crs: str | None = None,
                      progress: Progress | None = None) -> Path:
    """Structure from motion of ``spec``'s images, whole (``integrate.reconstruct_images`` with the
    flight's ``[sensor_clouds]``, as ``sensor_clouds`` makes it), kept in ``folder``:
    ``cloud.laz`` (LAZ 1.4, as ``sensor_clouds`` writes it; reprojected into ``crs``, the LiDAR's,
    when georeferenced in another, since tiles are matched by coordinates), ``frames.parquet`` (one
    row per image), ``colmap/`` (the georeferenced COLMAP model, in the reconstruction's own CRS)
    and ``reconstruction.json`` (``integrate.reconstruction_report``, with both CRSs). Returns the
    cloud's path."""
    import pandas as pd

    from gaussianfusion_core.integrate import reconstruct_images, reconstruction_report
    from gaussianfusion_core.io import write_cloud

    result = reconstruct_images(spec, params, progress=progress)
    cloud = result.cloud
    if crs is not None and cloud.crs is not None and not same_crs(cloud.crs, crs):
        cloud = cloud.to_crs(crs)
    folder = Path(folder)
    for name, data in result.model_files.items():
        (folder / "colmap" / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / "colmap" / name).write_bytes(data)
    pd.DataFrame(result.frames).to_parquet(folder / "frames.parquet", index=False)
    record = {**reconstruction_report(result), "model_crs": result.cloud.crs, "cloud_crs": cloud.crs}
    (folder / RECONSTRUCTION_RECORD).write_text(json.dumps(record, indent=1, default=str))
    return write_cloud(cloud, folder / RECONSTRUCTED_CLOUD, las14=True)


def load_reconstruction(folder: str | Path, alignment: CloudAlignment) -> dict | None:
    """The record ``reconstruct_cloud`` kept for ``alignment`` in the alignment's ``folder``; None for a cloud file."""
    if alignment.reconstruction is None:
        return None
    return json.loads((Path(folder) / alignment.reconstruction / RECONSTRUCTION_RECORD).read_text())


def register_tiles(lidar_tiles: str | Path, cloud_tiles: str | Path, points: int, settings: RegistrationParams,
                   anchors: tuple[np.ndarray, np.ndarray] | None = None, pinned: np.ndarray | None = None,
                   crs: str | None = None, executor: Executor | None = None) -> tuple[RegistrationResult, tuple[int, int]]:
    """``register.register`` of a seeded sample of ``points`` of the second cloud's tiles onto one
    of the LiDAR's (``tiled_sample``, seed ``settings.seed``; every point of a file with fewer, in
    the file's order, so a flight that fits is registered as its whole clouds are), and how many
    points each sample held. ``crs``: the flight's, for a file that names none."""
    from gaussianfusion_core.integrate import with_crs
    from gaussianfusion_core.register import register

    target = with_crs(tiled_sample(lidar_tiles, points, settings.seed, executor=executor), crs)
    source = with_crs(tiled_sample(cloud_tiles, points, settings.seed, executor=executor), crs)
    if not same_crs(target.crs, source.crs):
        raise InputError(load_tiled(cloud_tiles).source, "the cloud's CRS differs from the LiDAR's: the tiled "
                                                          "transfer places it on the LiDAR's grid as it is (reproject it first)")
    result = register(source, target, settings, anchors=anchors, pinned=pinned)
    return result, (len(source), len(target))


def align_cloud_tiles(lidar_tiles: str | Path, clouds: dict[str, str | Path | ModalityInput], folder: str | Path,
                      points: int, params: AlignedCloudsParams, crs: str | None = None, executor: Executor | None = None,
                      progress: Progress | None = None, sfm: SensorCloudsParams | None = None) -> dict[str, CloudAlignment]:
    """Each of ``clouds`` (modality → a LAS/LAZ or PLY file, or a flight's input: its images
    reconstructed with ``sfm``, the ``[sensor_clouds]`` defaults if None, into
    ``folder/<modality>_reconstruction/`` by ``reconstruct_cloud``, else its cloud file) cut into tiles
    of the LiDAR's size and halo (``folder/<modality>/``) and registered onto the LiDAR's tiles
    (``register_tiles`` with the flight's ``[aligned_clouds]``: its settings, and a modality's
    anchors or pinned transform); the records in ``folder/alignment.json``, the folder written whole.
    A failed verdict raises ``integrate.RegistrationFailed`` and leaves no folder. ``progress``
    hears ``<modality> <SfM stage>``, ``<modality> tiling`` and ``<modality> registration``."""
    from gaussianfusion_core.flight import SensorCloudsParams
    from gaussianfusion_core.integrate import RegistrationFailed, registration_settings

    lidar = load_tiled(lidar_tiles)
    alignments = {}
    with atomic_folder(folder) as staging:
        for modality, given in clouds.items():
            heard = None if progress is None else (
                lambda stage, done, total, loss, modality=modality: progress(f"{modality} {stage}", done, total, loss))
            reconstruction, path = None, given if isinstance(given, (str, Path)) else given.cloud
            if not isinstance(given, (str, Path)) and given.images is not None:
                reconstruction = RECONSTRUCTION_FOLDER.format(modality=modality)
                path = reconstruct_cloud(given, sfm or SensorCloudsParams(), staging / reconstruction,
                                         tiled_crs(lidar_tiles, lidar) or crs, heard)
            source = path if reconstruction is None else given.images
            tile_cloud(path, staging / modality, lidar.grid.size, lidar.grid.halo, progress=heard)
            if progress:
                progress(f"{modality} registration", 0, 1, None)
            result, sampled = register_tiles(lidar_tiles, staging / modality, points,
                                             *registration_settings(params, modality), crs, executor)
            if result.verdict == "failed":
                raise RegistrationFailed(f"registering {modality} onto lidar (on samples of {sampled[0]:,} and "
                                         f"{sampled[1]:,} points) failed: {result.reason}")
            alignments[modality] = CloudAlignment(modality, str(source), modality, sampled, result.as_dict(),
                                                  reconstruction)
            if progress:
                progress(f"{modality} registration", 1, 1, None)
        (staging / ALIGNMENT_INDEX).write_text(json.dumps({m: asdict(a) for m, a in alignments.items()}, indent=1))
    return alignments


def load_alignments(folder: str | Path) -> dict[str, CloudAlignment]:
    """The records ``align_cloud_tiles`` wrote into ``folder``, modality → alignment."""
    index = Path(folder) / ALIGNMENT_INDEX
    if not index.is_file():
        raise InputError(index, "no alignment record (run align_cloud_tiles first)")
    return {modality: CloudAlignment(**{**record, "sampled": tuple(record["sampled"])})
            for modality, record in json.loads(index.read_text()).items()}


@dataclass(frozen=True)
class PlacedCloud:
    """A tiled second cloud as a fusion tile places it on the LiDAR's grid: its ``modality``, its
    tiles' ``folder`` and index (``tiled``), the registration's ``transform`` (4 × 4, absolute),
    the attributes it gives (``names``, with their ``dtypes``), the distance beyond which a point
    is unassigned (``max_distance``, CRS units), τ's bounds for a thermal cloud's temperatures
    (°C, or None: a reconstruction's thermal cloud carries the τ its frames gave it), its CRS (or
    the flight's), each tile's moved plan box (``boxes``: tile →
    (xmin, ymin, xmax, ymax) in the LiDAR grid's frame) and the moved cloud's box there
    (``extent``: lowest and highest x, y, z)."""

    modality: str
    folder: str
    tiled: TiledFile
    transform: tuple[tuple[float, ...], ...]
    names: tuple[str, ...]
    dtypes: tuple[str, ...]
    max_distance: float
    tau_bounds: tuple[float, float] | None
    crs: str | None
    boxes: dict[int, tuple[float, float, float, float]]
    extent: tuple[tuple[float, float, float], tuple[float, float, float]]

    def around(self, lidar: TiledFile, tile: int) -> PointCloud:
        """The moved cloud's points within LiDAR tile ``tile``'s halo, in the cloud's file frame
        (moved), in the file's order, with τ for a thermal cloud; an empty cloud when none."""
        return self.around_numbered(lidar, tile)[0]

    def around_numbered(self, lidar: TiledFile, tile: int) -> tuple[PointCloud, np.ndarray]:
        """``around``'s points and their numbers in the cloud's file (ascending)."""
        xmin, ymin, xmax, ymax = lidar.grid.bounds(tile)
        halo, origin = lidar.grid.halo, np.asarray(lidar.origin)
        low, high = np.array([xmin - halo, ymin - halo]), np.array([xmax + halo, ymax + halo])
        parts, numbers = [], []
        for number, (bxmin, bymin, bxmax, bymax) in self.boxes.items():
            if bxmax < low[0] or bxmin > high[0] or bymax < low[1] or bymin > high[1]:
                continue
            own, points = _own_points(self.folder, self.tiled, number, tile_stamp(self.folder, self.tiled, number))
            moved = own.transform(np.asarray(self.transform))
            xy = moved.xyz_relative_to(origin)[:, :2]
            kept = np.flatnonzero(((xy >= low) & (xy <= high)).all(axis=1))
            parts.append(moved.select(kept))
            numbers.append(points[kept])
        if not parts:
            return PointCloud(np.zeros((0, 3)), np.asarray(self.tiled.origin), self.crs,
                              {name: np.zeros(0, dtype) for name, dtype in zip(self.names, self.dtypes)}), \
                np.zeros(0, dtype=np.int64)
        numbers = np.concatenate(numbers)
        order = np.argsort(numbers, kind="stable")
        placed = concat(parts).select(order)
        if self.tau_bounds is not None:
            placed = placed.with_attrs(tau=tau_between(placed.attrs["temperature"], self.tau_bounds))
        return placed, numbers[order]


@functools.lru_cache(maxsize=27)
def _own_points(folder: str, tiled: TiledFile, tile: int, stamp: tuple[int, int, int]) -> tuple[PointCloud, np.ndarray]:
    """A tile's own points as its file holds them, and their numbers. The last 27 are kept in each
    process (keyed by the tile file's ``stamp`` too, so a file written again is read again): a
    LiDAR tile's halo reaches nine of a cloud's, six of which its neighbour in the same row reads
    again, and a fusion places up to three clouds (a comparison, one cloud moved several ways:
    each tile decoded once for all of them)."""
    cloud, interior, numbers = read_tile(folder, tiled, tile)
    return cloud.select(interior), numbers[interior]


def placed_clouds(alignment_folder: str | Path, lidar_tiles: str | Path, crs: str | None = None,
                  tau_scale: TauScale = TauScale(), executor: Executor | None = None,
                  modalities: Sequence[str] | None = None, onto: str | None = None) -> list[PlacedCloud]:
    """Every aligned cloud of ``alignment_folder`` (of ``modalities``; None: all) ready to be
    placed on the LiDAR's grid by the fusion's tiles (``fuse_tiles``' ``clouds``): its spacing
    and, for a thermal cloud file with temperatures, τ's bounds, found in one pass over its tiles
    (``measure_cloud_tiles``). With ``onto`` (an aligned modality), on that cloud's own grid
    instead, in its file's frame: each other cloud moved by its registration and the inverse of
    ``onto``'s (``relative_motion``), distances being the same under a rigid motion."""
    from gaussianfusion_core.integrate import TRANSFERRED_ATTRIBUTES

    alignment_folder = Path(alignment_folder)
    alignments = load_alignments(alignment_folder)
    reference = load_tiled(lidar_tiles if onto is None else alignment_folder / alignments[onto].tiles)
    placed = []
    for modality, alignment in alignments.items():
        if (modalities is not None and modality not in modalities) or modality == onto:
            continue
        folder = alignment_folder / alignment.tiles
        tiled = load_tiled(folder)
        if not any(entry.interior for entry in tiled.tiles):
            raise InputError(alignment.source, "cloud has no points")
        first = read_tile(folder, tiled, tiled.tiles[0].tile).cloud
        spacing, tau = measured_cloud(alignment_folder, alignment, tiled, first.attrs, tau_scale, executor)
        attributes = first.attrs if tau is None else {**first.attrs, "tau": np.zeros(0, np.float32)}
        names = tuple(name for name in TRANSFERRED_ATTRIBUTES[modality] if name in attributes)
        if not names:
            continue
        transform = alignment.transform if onto is None else relative_motion(
            alignments[onto].transform, alignment.transform, (modality, onto), alignment.source)
        boxes, extent = moved_boxes(tiled, transform, np.asarray(reference.origin))
        placed.append(PlacedCloud(
            modality, str(folder), tiled, tuple(map(tuple, transform.tolist())), names,
            tuple(str(np.asarray(attributes[name]).dtype) for name in names),
            UNASSIGNED_SPACINGS * spacing, tau, first.crs or crs, boxes, extent))
    return placed


def measured_cloud(alignment_folder: Path, alignment: CloudAlignment, tiled: TiledFile, attributes: dict,
                   tau_scale: TauScale = TauScale(), executor: Executor | None = None
                   ) -> tuple[float, tuple[float, float] | None]:
    """An aligned cloud's spacing and, for a thermal cloud file with temperatures (``attributes``:
    its tiles' fields), τ's bounds over the whole cloud (None otherwise: a reconstruction's thermal
    cloud carries the τ its frames gave it), found in one pass over its tiles (``tiled``,
    ``measure_cloud_tiles``)."""
    folder = alignment_folder / alignment.tiles
    if not (alignment.modality == "thermal" and "temperature" in attributes and alignment.reconstruction is None):
        return measure_cloud_tiles(folder, tiled, executor=executor), None
    with tempfile.TemporaryDirectory(prefix=".temperatures-", dir=alignment_folder.parent) as stored:
        spacing = measure_cloud_tiles(folder, tiled, Path(stored), executor=executor)
        return spacing, tau_scale.stored_bounds(sorted(Path(stored).glob("*.npy")))


def relative_motion(onto: np.ndarray, moved: np.ndarray, names: tuple[str, str], path: str | Path | None = None
                    ) -> np.ndarray:
    """The motion (4 × 4, absolute) that takes a cloud registered by ``moved`` into the file frame
    of one registered by ``onto`` (both 4 × 4, absolute, onto the LiDAR): ``moved``, then the
    inverse of ``onto``. Refused (naming ``path``) when the two are not rigid together (a
    reconstruction's scale): distances in ``onto``'s frame would then not be the flight's.
    ``names``: the moved cloud's and ``onto``'s, for the message."""
    relative = np.linalg.inv(np.asarray(onto, dtype=np.float64)) @ np.asarray(moved, dtype=np.float64)
    if not np.allclose(relative[:3, :3] @ relative[:3, :3].T, np.eye(3), atol=1e-6):
        raise InputError(path, f"the registrations of {names[0]} and {names[1]} are not rigid together: distances "
                               f"in the {names[1]} cloud's frame are not the flight's")
    return relative


@dataclass(frozen=True)
class MovedReference:
    """A second cloud as a fusion's reference geometry (RGB-T's, where the flight's LiDAR is not
    among the fused modalities): its ``modality``, its registration (``transform``, 4 × 4,
    absolute) that moves each fused tile into the LiDAR's frame, and the LiDAR placed on the
    cloud's grid by its inverse (``lidar``), for each point's ``residual`` (``residuals``); for a
    thermal cloud file, the °C that τ maps to 0 and 1 over the whole cloud (``tau_bounds``, as
    ``read_sensor_clouds`` scales it; None otherwise)."""

    modality: str
    transform: tuple[tuple[float, ...], ...]
    lidar: PlacedCloud
    tau_bounds: tuple[float, float] | None = None

    def residuals(self, own: PointCloud, tiled: TiledFile, tile: int) -> np.ndarray:
        """(N,) float32: each of tile ``tile``'s own points' (``own``, in the cloud's file frame)
        distance to its nearest LiDAR point, the registration's residual (``integrate.align_sensor_clouds``
        keeps it per point); NaN (unknown) where that point may lie beyond the tile's halo."""
        from scipy.spatial import cKDTree

        from gaussianfusion_core.tiled_stages import beyond_halo

        lidar = self.lidar.around(tiled, tile)
        if not len(lidar):
            return np.full(len(own), np.nan, dtype=np.float32)
        distance, _ = cKDTree(lidar.xyz_relative_to(own.origin)).query(own.xyz, k=1, workers=-1)
        distance[beyond_halo(own.xyz, distance, tiled, tile, self.lidar.extent)] = np.nan
        return distance.astype(np.float32)


def moved_reference(alignment_folder: str | Path, lidar_tiles: str | Path, modality: str, crs: str | None = None,
                    tau_scale: TauScale = TauScale(), executor: Executor | None = None) -> MovedReference:
    """``modality``'s aligned cloud of ``alignment_folder`` as a fusion's reference (``fuse_tiles``'
    ``moved``), the LiDAR of ``lidar_tiles`` placed on its grid."""
    alignment_folder = Path(alignment_folder)
    alignment = load_alignments(alignment_folder)[modality]
    tiled, lidar = load_tiled(alignment_folder / alignment.tiles), load_tiled(lidar_tiles)
    inverse = np.linalg.inv(alignment.transform)
    boxes, extent = moved_boxes(lidar, inverse, np.asarray(tiled.origin))
    placed = PlacedCloud("lidar", str(lidar_tiles), lidar, tuple(map(tuple, inverse.tolist())), (), (),
                         tiled.grid.halo, None, tiled_crs(lidar_tiles, lidar) or crs, boxes, extent)
    folder = alignment_folder / alignment.tiles
    tau = None if modality != "thermal" else measured_cloud(
        alignment_folder, alignment, tiled, read_tile(folder, tiled, tiled.tiles[0].tile).cloud.attrs, tau_scale,
        executor)[1]
    return MovedReference(modality, tuple(map(tuple, alignment.transform.tolist())), placed, tau)


def fusion_reference(manifest: FlightManifest, modalities: Sequence[str] | None = None) -> str:
    """The modality whose geometry a tiled fusion of ``modalities`` (None: every modality) keeps,
    as ``integrate.reference_modality`` picks it among the clouds: the LiDAR when it is one of them,
    else the first of ``integrate.REFERENCE_ORDER`` that brings a cloud or images (RGB-T: the RGB
    cloud, or the thermal one where RGB is an orthophoto)."""
    from gaussianfusion_core.integrate import REFERENCE_ORDER

    chosen = tuple(manifest.inputs) if modalities is None else tuple(modalities)
    if "lidar" in chosen:
        return "lidar"
    geometry = second_modalities(manifest)
    reference = next((modality for modality in REFERENCE_ORDER if modality in chosen and modality in geometry), None)
    if reference is None:
        raise InputError(manifest.path, f"none of {', '.join(chosen)} brings a cloud or images to fuse onto")
    return reference


class FusionTiles(NamedTuple):
    """What ``tiled_stages.fuse_tiles`` takes for one fusion: the reference's tiles (``folder``),
    the second clouds placed on them (``clouds``) and, for a reference other than the LiDAR, its
    motion into the LiDAR's frame (``moved``; None for the LiDAR's own tiles)."""

    folder: Path
    clouds: list[PlacedCloud]
    moved: MovedReference | None


def fusion_tiles(lidar_tiles: str | Path, alignment_folder: str | Path | None, reference: str = "lidar",
                 crs: str | None = None, tau_scale: TauScale = TauScale(), executor: Executor | None = None,
                 modalities: Sequence[str] | None = None) -> FusionTiles:
    """The inputs of a tiled fusion of ``modalities`` (None: all) on ``reference``'s tiles
    (``fusion_reference``): the LiDAR's, with every aligned cloud of ``alignment_folder`` (None:
    no second cloud) placed on its grid; or a second cloud's, with the others placed on its grid
    by their relative motion and its own motion into the LiDAR's frame."""
    if reference == "lidar":
        clouds = [] if alignment_folder is None else placed_clouds(alignment_folder, lidar_tiles, crs, tau_scale,
                                                                   executor, modalities)
        return FusionTiles(Path(lidar_tiles), clouds, None)
    if alignment_folder is None:
        raise InputError(lidar_tiles, f"a fusion on the {reference} cloud needs its aligned tiles (align_cloud_tiles)")
    alignment_folder = Path(alignment_folder)
    alignments = load_alignments(alignment_folder)
    if reference not in alignments:
        raise InputError(alignment_folder / ALIGNMENT_INDEX, f"no aligned {reference} cloud to fuse onto")
    return FusionTiles(alignment_folder / alignments[reference].tiles,
                       placed_clouds(alignment_folder, lidar_tiles, crs, tau_scale, executor, modalities, reference),
                       moved_reference(alignment_folder, lidar_tiles, reference, crs, tau_scale, executor))


def moved_boxes(tiled: TiledFile, transform: np.ndarray, origin: np.ndarray):
    """Each tile's plan box moved by ``transform``, in the frame of ``origin``: the box of its
    eight corners (the tile's bounds, the file's lowest and highest z) moved, which holds every
    moved point of the tile; and the union of the moved corners' boxes (3D)."""
    corners = []
    for entry in tiled.tiles:
        xmin, ymin, xmax, ymax = tiled.grid.bounds(entry.tile)
        corners.append([[x, y, z] for x in (xmin, xmax) for y in (ymin, ymax) for z in (tiled.low[2], tiled.high[2])])
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 3)
    moved = PointCloud(corners, np.asarray(tiled.origin)).transform(transform).xyz_relative_to(origin)
    moved = moved.reshape(len(tiled.tiles), 8, 3)
    margin = 1e-6 * max(1.0, float(np.abs(moved).max()))
    low, high = moved.min(axis=1) - margin, moved.max(axis=1) + margin
    boxes = {entry.tile: (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
             for entry, lo, hi in zip(tiled.tiles, low, high)}
    return boxes, (tuple(map(float, low.min(axis=0))), tuple(map(float, high.max(axis=0))))


def measure_cloud_tiles(folder: str | Path, tiled: TiledFile, temperatures: Path | None = None,
                        executor: Executor | None = None) -> float:
    """In one pass over a tiled file: its spacing, ``register.estimate_spacing``'s (the median
    distance from each point of the same seeded sample, ``spacing_probes``, to its nearest other
    point, found on its tile + halo: ``spacing_median``); with ``temperatures``, a folder (shared
    with the tile workers), every tile's own points' temperatures stored there as
    ``temperature_<tile>.npy`` (°C, float32: what τ's bounds are taken over)."""
    chosen = spacing_probes(tiled)
    parts = map_tiles(_measure_cloud_tile, [(Path(folder), tiled, entry.tile, chosen, temperatures)
                                            for entry in tiled.tiles if entry.interior], executor)
    return spacing_median(np.concatenate(parts), tiled, folder)


def _measure_cloud_tile(folder: Path, tiled: TiledFile, tile: int, chosen: np.ndarray | None,
                        temperatures: Path | None) -> np.ndarray:
    cloud, interior, numbers = read_tile(folder, tiled, tile)
    own = np.flatnonzero(interior)
    if temperatures is not None:
        np.save(temperatures / f"temperature_{tile}.npy", np.asarray(cloud.attrs["temperature"])[own].astype(np.float32))
    mine = own if chosen is None else chosen_points(own, numbers, chosen)
    return nearest_other_distances(cloud, mine, tiled, tile)


def transfer_tile(placed: PlacedCloud, fused: PointCloud, lidar: TiledFile, tile: int):
    """``integrate.fuse``'s transfer of ``placed``'s attributes onto LiDAR tile ``tile``'s own
    points (``fused``, in the LiDAR file's frame): the moved values (NaN where unassigned) and
    each point's confidence (0 where unassigned). Fails when the halo is narrower than the
    distance beyond which points are unassigned, or a point's k nearest cloud points may reach
    past the halo."""
    from gaussianfusion_core.integrate import with_crs
    from gaussianfusion_core.transfer import PointTransfer, interpolate

    params = InterpolationParams(max_distance=placed.max_distance)
    if lidar.grid.halo < placed.max_distance:
        raise InputError(None, f"tile {tile}: the halo ({lidar.grid.halo:g}) is narrower than the {placed.modality} "
                               f"cloud's transfer reach ({placed.max_distance:.3g}, {UNASSIGNED_SPACINGS:g} × its "
                               "spacing): cut the file again with a wider halo")
    source = with_crs(placed.around(lidar, tile), placed.crs)
    finite = np.all([np.isfinite(np.asarray(source.attrs[name], dtype=np.float64)) for name in placed.names], axis=0) \
        if len(source) else np.zeros(0, bool)
    if not finite.any():
        return PointTransfer({name: np.full(len(fused), np.nan, dtype=np.result_type(dtype, np.float32))
                              for name, dtype in zip(placed.names, placed.dtypes)},
                             np.zeros(len(fused), dtype=np.float32))
    moved = interpolate(source, fused, placed.names, "gaussian", params)
    check_neighbourhoods(fused.xyz, np.where(moved.confidence > 0, moved.reach, 0.0), lidar, tile, params.k,
                         placed.extent, f"nearest {placed.modality} points")
    return moved
