"""The flight manifest (``flight.toml``): what a flight brought back, by modality, and the
parameters of each processing stage. Fingerprints of its inputs and of each stage's parameters
are what decide, downstream, whether a product is still up to date.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import tomllib
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, ClassVar

from gaussianfusion_core.cluster import CLUSTERERS, IGNORED_CLASSES, SHARED_FIELDS, ClusterParams, SharedClusterSettings
from gaussianfusion_core.constraints import Between, Constrained, SubsetOf
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.features import DESCRIPTORS, DescriptorParams
from gaussianfusion_core.io.raster import raster_sidecars
from gaussianfusion_core.io.records import jsonable
from gaussianfusion_core.prep import PreparationParams
from gaussianfusion_core.project import ProjectionParams
from gaussianfusion_core.splat.initialise import SplatParams
from gaussianfusion_core.splat.schedule import OptimiseParams
from gaussianfusion_core.splat.renders import RenderParams
from gaussianfusion_core.io.exif import ALTITUDE_MODES
from gaussianfusion_core.sfm import EXHAUSTIVE_UP_TO, SPATIAL_NEIGHBOURS
from gaussianfusion_core.thermal import TauScale, ThermalParams
from gaussianfusion_core.transfer import SAMPLING_METHODS

MANIFEST_NAME = "flight.toml"
MODALITIES = ("lidar", "rgb", "thermal")


@dataclass(frozen=True)
class RasterInput:
    """A georeferenced raster and the attribute name of each band ("" skips a band); pixel values
    become ``value × scale + offset`` (a thermal orthomosaic in centi-kelvin: scale 0.01, offset
    −273.15)."""

    path: Path
    bands: tuple[str, ...]
    scale: float = 1.0
    offset: float = 0.0


@dataclass(frozen=True)
class ModalityInput:
    """One modality's source: a cloud file, rasters, or a folder of images. ``scale``/``offset``
    turn integer temperature TIFF frames of an image folder into °C (value × scale + offset)."""

    modality: str
    cloud: Path | None = None
    rasters: tuple[RasterInput, ...] = ()
    images: Path | None = None
    previous_epoch: Path | None = None
    scale: float | None = None
    offset: float = 0.0

    def files(self) -> list[Path]:
        """Every file this input reads, in a fixed order."""
        found = [self.cloud] if self.cloud else []
        found += [self.previous_epoch] if self.previous_epoch else []
        for raster in self.rasters:
            found += [raster.path, *raster_sidecars(raster.path)]
        if self.images is not None:
            found += sorted(p for p in self.images.rglob("*") if p.is_file()) if self.images.is_dir() \
                else [self.images]
        return found


@dataclass(frozen=True)
class SensorCloudsParams:
    """``lidar_classes``: ASPRS classes kept from the LiDAR (empty keeps every point).
    ``tau``: how °C becomes τ over the flight, ``percentile`` (robust, the ``tau_percentiles``
    map to 0–1) or ``minmax`` (as in the method). ``altitude``: which altitude georeferences an
    image folder, ``absolute`` (each frame's GNSS altitude) or ``relative`` (above take-off) +
    ``takeoff_altitude`` (m). ``max_image_size``: px, SfM features found on images scaled down to
    at most this size (0: full size). ``sift_first_octave``: COLMAP's first SIFT octave, −1 (its
    default: the image doubled first, for small features) or 0 (from the image as it is: about 3 ×
    faster extraction and matching, fewer points). ``exhaustive_up_to``: SfM matches every pair of
    up to this many images, more each with its ``spatial_neighbours`` nearest by GPS (``sfm.matching_plan``).
    ``thermal`` (the ``[sensor_clouds.thermal]`` table): how
    radiometric frames become °C — backend and measurement parameters (``ThermalParams``)."""

    lidar_classes: tuple[int, ...] = ()
    tau: str = "percentile"
    tau_percentiles: tuple[float, float] = (1.0, 99.0)
    altitude: str = "absolute"
    takeoff_altitude: float = 0.0
    max_image_size: int = 0
    sift_first_octave: int = -1
    exhaustive_up_to: int = EXHAUSTIVE_UP_TO
    spatial_neighbours: int = SPATIAL_NEIGHBOURS
    thermal: ThermalParams = field(default_factory=ThermalParams)

    def __post_init__(self):
        if self.altitude not in ALTITUDE_MODES:
            raise InputError(None, f"altitude must be one of {', '.join(ALTITUDE_MODES)}, got {self.altitude!r}")
        if not isinstance(self.max_image_size, int) or self.max_image_size < 0:
            raise InputError(None, f"max_image_size must be a whole number of pixels ≥ 0, got {self.max_image_size!r}")
        if self.sift_first_octave not in (-1, 0):
            raise InputError(None, f"sift_first_octave must be -1 or 0, got {self.sift_first_octave!r}")
        for name in ("exhaustive_up_to", "spatial_neighbours"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise InputError(None, f"{name} must be a whole number of images ≥ 1, got {getattr(self, name)!r}")

    @property
    def tau_scale(self) -> TauScale:
        return TauScale(self.tau, *self.tau_percentiles)


@dataclass(frozen=True)
class AlignedCloudsParams:
    """Registration of each modality onto the reference (LiDAR, else RGB).

    ``fine_method``: auto | point_to_point | point_to_plane | gicp | colored; ``kernel``: none |
    huber | tukey; ``seed`` for RANSAC. ``pinned``: modality → 4 × 4 transform used as is (and
    reported, not recomputed). ``anchors``: modality → {source = 2 × 3, target = 2 × 3} points.
    """

    fine_method: str = "auto"
    kernel: str = "none"
    seed: int = 0
    pinned: dict = field(default_factory=dict)
    anchors: dict = field(default_factory=dict)


@dataclass(frozen=True)
class ChangeDistancesParams(Constrained):
    """M3C2 of the LiDAR against its ``previous_epoch`` (lengths in CRS units; 0 = from spacing);
    ``tile_size`` > 0: worked in tiles of that edge (each with a halo as wide as M3C2 looks), on
    the flight's tile workers (Dask distributed); 0: the whole clouds at once, here."""

    normal_radius: float = 0.0
    cylinder_radius: float = 0.0
    cylinder_halflength: float = 0.0
    registration_error: float = 0.0
    tile_size: float = 0.0

    constraints: ClassVar[dict] = {name: Between(float, 0.0) for name in (
        "normal_radius", "cylinder_radius", "cylinder_halflength", "registration_error", "tile_size")}

    @property
    def scales(self):
        """The ``compare.M3C2Params`` of these settings, a 0 scale as None (from the spacing)."""
        from gaussianfusion_core.compare import M3C2Params

        return M3C2Params(self.normal_radius or None, self.cylinder_radius or None, self.cylinder_halflength or None,
                          self.registration_error)


def _learned_encoders() -> tuple[str, ...]:
    """The registry's learned encoders (its import loads torch: asked only when a manifest names one)."""
    from gaussianfusion_core.encoders import LEARNED

    return LEARNED


@dataclass(frozen=True)
class TilesParams(Constrained):
    """The LiDAR cut into tiles (``io.las_tiles``) for the tiled group's stages: ``size`` > 0, the
    tiles' edge (CRS units; 0: the flight is not tiled, and the tiled group's assets are not made);
    ``halo``, each tile's halo (CRS units; 0: the ``[embeddings]`` ground's reach, the widest
    neighbourhood known before the points are read; the stages check each point's own against it);
    ``encoders`` (registry names: descriptors, and learned encoders, trained with their
    ``[encoders.<name>]`` parameters on a seeded sample of ``training_sample`` points of the tiled
    fused cloud, ``tiled_encoders``) and ``clusterers`` (registry names): the tiled embeddings and
    clusters the flight makes; ``registration_sample``: the points of the seeded sample of each
    cloud a second cloud (RGB or thermal) is registered onto the LiDAR with (``tiled_transfer``;
    every point of a cloud with fewer)."""

    size: float = 0.0
    halo: float = 0.0
    encoders: tuple[str, ...] = DESCRIPTORS
    clusterers: tuple[str, ...] = tuple(CLUSTERERS)
    registration_sample: int = 200_000
    training_sample: int = 500_000

    constraints: ClassVar[dict] = {"size": Between(float, 0.0), "halo": Between(float, 0.0),
                                   "encoders": SubsetOf(DESCRIPTORS, more=_learned_encoders),
                                   "clusterers": SubsetOf(tuple(CLUSTERERS)),
                                   "registration_sample": Between(int, 1000), "training_sample": Between(int, 1000)}


@dataclass(frozen=True)
class OrthomosaicParams(Constrained):
    """``gsd``: the pixel size (CRS units) of the tiled splats' nadir render
    (``splat.orthomosaic``); 0: one pixel per splat on average."""

    gsd: float = 0.0

    constraints: ClassVar[dict] = {"gsd": Between(float, 0.0)}


@dataclass(frozen=True)
class FusedCloudParams:
    """``sampling``: how raster bands are sampled onto points, ``bilinear`` or ``nearest``."""

    sampling: str = "bilinear"


@dataclass(frozen=True)
class IntegrationMetricsParams:
    """``fscore_threshold``: distance (CRS units) under which a point counts as matched."""

    fscore_threshold: float = 0.05


@dataclass(frozen=True)
class ClustersParams(SharedClusterSettings):
    """Every clusterer of the flight: the settings they share (``SharedClusterSettings``; each
    run's ``method`` and ``seed`` are set per asset and run, not in the manifest), ``clusterers``:
    name → that clusterer's parameters (``[clusters.<name>]``, defaults filled in) for every
    registry clusterer; each run once per seed of ``seeds`` (the first seed's labels are the
    product); ``ignore_classes``: ASPRS classes left out of the scores against the classification
    (user classes 64+ always are)."""

    seeds: tuple[int, ...] = (42, 123, 2025)
    ignore_classes: tuple[int, ...] = IGNORED_CLASSES
    clusterers: dict = field(default_factory=dict)

    def __post_init__(self):
        from gaussianfusion_core.cluster import CLUSTERERS, clusterer_settings

        super().__post_init__()
        given = dict(self.clusterers)
        object.__setattr__(self, "clusterers", {name: given.get(name) or clusterer_settings(name) for name in CLUSTERERS})

    def for_run(self, method: str, seed: int) -> ClusterParams:
        shared = {name: getattr(self, name) for name in SHARED_FIELDS}
        return ClusterParams(method=method, seed=seed, settings=self.clusterers[method], **shared)


@dataclass(frozen=True)
class EncodersParams:
    """``enabled``: the learned encoders this flight trains (registry names; the others are empty
    products saying so); ``encoders``: name → that encoder's parameters (``[encoders.<name>]``,
    defaults filled in) for every learned encoder."""

    enabled: tuple[str, ...] = ()
    encoders: dict = field(default_factory=dict)

    def __post_init__(self):
        from gaussianfusion_core.encoders import LEARNED, encoder_params, get_encoder

        for name in self.enabled:
            if not get_encoder(name).learned:
                raise InputError(None, f"enabled: {name!r} is not a learned encoder (use {', '.join(LEARNED)})")
        given = dict(self.encoders)
        for name in given:
            get_encoder(name)
        object.__setattr__(self, "encoders", {name: given.get(name) or encoder_params(name) for name in LEARNED})

    def params(self, name: str):
        return self.encoders[name]


#: Fields of a stage's parameter class that are not keys of its table (``[clusters.<name>]`` sub-tables
#: fill ``clusterers``).
NOT_IN_MANIFEST = {"clusters": ("clusterers",)}


STAGE_PARAMS: dict[str, type] = {
    "sensor_clouds": SensorCloudsParams,
    "aligned_clouds": AlignedCloudsParams,
    "change_distances": ChangeDistancesParams,
    "tiles": TilesParams,
    "prepared_tiles": PreparationParams,
    "fused_cloud": FusedCloudParams,
    "integration_metrics": IntegrationMetricsParams,
    "embeddings": DescriptorParams,
    "clusters": ClustersParams,
    "projections": ProjectionParams,
    "encoders": EncodersParams,
    "splats": SplatParams,
    "renders": RenderParams,
    "splats_optimised": OptimiseParams,
    "orthomosaic": OrthomosaicParams,
}
TOP_LEVEL_KEYS = ("flight", "inputs", *STAGE_PARAMS)
FLIGHT_KEYS = ("name", "crs")
INPUT_KEYS = ("cloud", "raster", "bands", "scale", "offset", "rasters", "images", "previous_epoch")
RASTER_KEYS = ("path", "bands", "scale", "offset")


@dataclass(frozen=True)
class FlightManifest:
    """A parsed ``flight.toml``: the flight's id (its folder name), inputs and stage parameters."""

    flight_id: str
    path: Path
    name: str
    crs: str | None
    inputs: dict[str, ModalityInput]
    stages: dict[str, Any] = field(default_factory=dict)

    @property
    def folder(self) -> Path:
        return self.path.parent

    def params(self, stage: str):
        return self.stages[stage]

    def settings(self, stage: str) -> dict:
        """A stage's parameters as the manifest sets them (defaults filled in, sub-tables as dicts)."""
        return asdict(self.stages[stage])


def load_manifest(folder_or_file: str | Path) -> FlightManifest:
    """Parse and validate a flight manifest; paths in it are relative to its folder."""
    path = Path(folder_or_file)
    if path.is_dir():
        path = path / MANIFEST_NAME
    if not path.is_file():
        raise InputError(path, "flight manifest not found")
    try:
        document = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise InputError(path, f"not valid TOML ({error})") from None
    _check_keys(path, document, TOP_LEVEL_KEYS, "top-level key")
    flight = _table(path, document, "flight")
    _check_keys(path, flight, FLIGHT_KEYS, "key in [flight]")
    inputs_table = _table(path, document, "inputs")
    if not inputs_table:
        raise InputError(path, "manifest has no [inputs.<modality>] table")
    _check_keys(path, inputs_table, MODALITIES, "modality in [inputs]")
    inputs = {modality: _modality_input(path, modality, spec) for modality, spec in inputs_table.items()}
    stages = {stage: _stage_params(path, stage, cls, _table(path, document, stage))
              for stage, cls in STAGE_PARAMS.items()}
    return FlightManifest(path.parent.name, path, flight.get("name", path.parent.name),
                          flight.get("crs"), inputs, stages)


def discover_flights(flights_root: str | Path) -> list[str]:
    """Ids (folder names) of the flights under a root, each a folder holding a ``flight.toml``."""
    root = Path(flights_root)
    if not root.is_dir():
        return []
    return sorted(p.parent.name for p in root.glob(f"*/{MANIFEST_NAME}"))


def inputs_fingerprint(manifest: FlightManifest) -> str:
    """SHA-256 over the manifest's [flight] and [inputs] tables and every input file's bytes.

    Stage parameters are left out: each stage has its own fingerprint, so changing one stage's
    parameter does not make the inputs look changed. A missing file hashes as "missing".
    """
    folder = manifest.folder

    def relative(path: Path) -> str:
        return str(path.relative_to(folder)) if path.is_relative_to(folder) else str(path)

    digest = hashlib.sha256()
    described = {modality: {"cloud": spec.cloud and relative(spec.cloud),
                            "previous_epoch": spec.previous_epoch and relative(spec.previous_epoch),
                            "images": spec.images and relative(spec.images),
                            "frame_scale": [spec.scale, spec.offset],
                            "rasters": [[relative(r.path), list(r.bands), r.scale, r.offset] for r in spec.rasters]}
                 for modality, spec in sorted(manifest.inputs.items())}
    digest.update(_canonical({"crs": manifest.crs, "inputs": described}))
    for spec in (manifest.inputs[m] for m in sorted(manifest.inputs)):
        for file in spec.files():
            digest.update(relative(file).encode())
            digest.update(file_sha256(file).encode() if file.is_file() else b"missing")
    return digest.hexdigest()


def rgb_orthophoto(manifest: FlightManifest) -> RasterInput | None:
    """The flight's first raster whose first three bands are red, green, blue (an orthophoto that
    renders can be scored against), or None."""
    for spec in manifest.inputs.values():
        for raster in spec.rasters:
            if tuple(raster.bands[:3]) == ("red", "green", "blue"):
                return raster
    return None


def stage_fingerprint(manifest: FlightManifest, stage: str) -> str:
    """SHA-256 of one stage's parameters with defaults filled in."""
    return hashlib.sha256(_canonical(manifest.settings(stage))).hexdigest()


def encoder_settings(manifest: FlightManifest, name: str) -> dict:
    """One learned encoder's settings: whether the flight enables it, and its parameters."""
    encoders = manifest.params("encoders")
    return {"enabled": name in encoders.enabled, **asdict(encoders.params(name))}


def encoder_fingerprint(manifest: FlightManifest, name: str) -> str:
    """SHA-256 of ``encoder_settings``: changing ``[encoders.<name>]`` (or enabling it) changes
    this encoder's fingerprint only."""
    return hashlib.sha256(_canonical(encoder_settings(manifest, name))).hexdigest()


def file_sha256(path: Path, chunk_bytes: int = 1 << 22) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        while chunk := handle.read(chunk_bytes):
            digest.update(chunk)
    return digest.hexdigest()


def _canonical(value: Any) -> bytes:
    return json.dumps(jsonable(value), sort_keys=True, separators=(",", ":")).encode()


def _check_keys(path: Path, table: dict, allowed: tuple[str, ...], what: str) -> None:
    for key in table:
        if key not in allowed:
            guess = difflib.get_close_matches(key, allowed, n=1)
            hint = f" (did you mean {guess[0]!r}?)" if guess else f" (expected one of {', '.join(allowed)})"
            raise InputError(path, f"unknown {what} {key!r}{hint}")


def _table(path: Path, document: dict, key: str) -> dict:
    value = document.get(key, {})
    if not isinstance(value, dict):
        raise InputError(path, f"{key!r} must be a table")
    return value


def _modality_input(path: Path, modality: str, spec: Any) -> ModalityInput:
    if not isinstance(spec, dict):
        raise InputError(path, f"[inputs.{modality}] must be a table")
    _check_keys(path, spec, INPUT_KEYS, f"key in [inputs.{modality}]")
    rasters = [{"path": spec["raster"], **{key: spec[key] for key in RASTER_KEYS[1:] if key in spec}}] \
        if "raster" in spec else []
    for key in RASTER_KEYS[1:]:
        if key in spec and "raster" not in spec and not (key != "bands" and "images" in spec):
            owners = "'raster'" if key == "bands" else "'raster' or 'images'"
            raise InputError(path, f"[inputs.{modality}] has {key!r} without {owners}")
    rasters += list(spec.get("rasters", []))
    kinds = [kind for kind, present in (("cloud", "cloud" in spec), ("raster", bool(rasters)),
                                        ("images", "images" in spec)) if present]
    if "previous_epoch" in spec and "cloud" not in spec:
        raise InputError(path, f"[inputs.{modality}] has 'previous_epoch' without 'cloud'")
    if len(kinds) != 1:
        raise InputError(path, f"[inputs.{modality}] needs exactly one of cloud, raster(s) or images, "
                               f"got {kinds or 'none'}")
    raster_inputs = []
    for raster in rasters:
        if not isinstance(raster, dict) or set(raster) - set(RASTER_KEYS) or "path" not in raster:
            raise InputError(path, f"each raster of [inputs.{modality}] needs 'path' and optional "
                                   "'bands', 'scale', 'offset'")
        bands = raster.get("bands") or ["red", "green", "blue"]
        if not all(isinstance(band, str) for band in bands):
            raise InputError(path, f"band names of {raster['path']!r} must be strings")
        scale, offset = _scale_offset(path, repr(raster["path"]), raster)
        raster_inputs.append(RasterInput(_inside(path, modality, "raster", raster["path"]), tuple(bands), scale, offset))
    frame_scale, frame_offset = None, 0.0
    if "images" in spec and ("scale" in spec or "offset" in spec):
        frame_scale, frame_offset = _scale_offset(path, f"the images of [inputs.{modality}]", spec)
    return ModalityInput(
        modality,
        cloud=_inside(path, modality, "cloud", spec["cloud"]) if "cloud" in spec else None,
        rasters=tuple(raster_inputs),
        images=_inside(path, modality, "images", spec["images"]) if "images" in spec else None,
        previous_epoch=_inside(path, modality, "previous_epoch", spec["previous_epoch"]) if "previous_epoch" in spec else None,
        scale=frame_scale,
        offset=frame_offset,
    )


def _inside(path: Path, modality: str, key: str, value: Any) -> Path:
    """The input ``value`` names, relative to the flight folder (the manifest's), refused when it
    is not text or leads outside the folder, by ``..``, an absolute path or a symlink: a flight
    folder holds its own inputs, so that its fingerprint, its copies and its products stay its own."""
    if not isinstance(value, str) or not value:
        raise InputError(path, f"[inputs.{modality}] {key} must be a file name (text)")
    folder = path.parent
    target = folder / value
    if not target.resolve().is_relative_to(folder.resolve()):
        how = ("through a symlink" if target.absolute().is_relative_to(folder.absolute()) and ".." not in Path(value).parts
               else "")
        raise InputError(path, f"[inputs.{modality}] {key} {value!r} leads outside the flight folder"
                               f"{' ' + how if how else ''}: inputs must lie inside it")
    return target


def _scale_offset(path: Path, owner: str, table: dict) -> tuple[float, float]:
    """``scale`` (default 1) and ``offset`` (default 0) of a table, checked to be numbers."""
    scale, offset = table.get("scale", 1.0), table.get("offset", 0.0)
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (scale, offset)) or scale == 0:
        raise InputError(path, f"scale and offset of {owner} must be numbers (scale ≠ 0)")
    return float(scale), float(offset)


def _stage_params(path: Path, stage: str, cls: type, table: dict):
    if stage == "encoders":
        return _encoders_params(path, table)
    values = {}
    if stage == "clusters":
        table, values["clusterers"] = _clusterer_tables(path, table)
    names = tuple(f.name for f in fields(cls) if f.name not in NOT_IN_MANIFEST.get(stage, ()))
    _check_keys(path, table, names, f"parameter in [{stage}]")
    for f in fields(cls):
        if f.name not in table:
            continue
        value = table[f.name]
        default = f.default if f.default_factory is MISSING else f.default_factory()
        if is_dataclass(default):
            values[f.name] = _nested_params(path, f"{stage}.{f.name}", type(default), value)
            continue
        if isinstance(default, tuple):
            if not isinstance(value, list):
                raise InputError(path, f"[{stage}] {f.name} must be a list")
            value = tuple(value)
        elif isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        elif not isinstance(value, type(default)):
            raise InputError(path, f"[{stage}] {f.name} must be {type(default).__name__}, got {value!r}")
        values[f.name] = value
    try:
        params = cls(**values)
    except InputError as error:
        raise InputError(path, f"[{stage}] {error.problem}") from None
    if stage == "clusters" and not params.seeds:
        raise InputError(path, "[clusters] seeds must name at least one seed")
    if stage == "fused_cloud" and params.sampling not in SAMPLING_METHODS:
        raise InputError(path, f"[fused_cloud] sampling must be one of {SAMPLING_METHODS}")
    if stage == "aligned_clouds":
        _check_registration_tables(path, params)
    if stage == "sensor_clouds":
        if len(params.tau_percentiles) != 2 or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in params.tau_percentiles):
            raise InputError(path, "[sensor_clouds] tau_percentiles must be two numbers, low and high")
        try:
            params.tau_scale
        except InputError as error:
            raise InputError(path, f"[sensor_clouds] {error.problem}") from None
    if stage == "integration_metrics" and not params.fscore_threshold > 0:
        raise InputError(path, "[integration_metrics] fscore_threshold must be positive")
    return params


def _encoders_params(path: Path, table: dict) -> EncodersParams:
    """``[encoders]``: ``enabled`` (a list of names) and one ``[encoders.<name>]`` table per encoder."""
    from gaussianfusion_core.encoders import ENCODERS, encoder_params

    enabled = table.get("enabled", [])
    if not isinstance(enabled, list) or not all(isinstance(name, str) for name in enabled):
        raise InputError(path, "[encoders] enabled must be a list of encoder names")
    given = {}
    for name, settings in table.items():
        if name == "enabled":
            continue
        _check_keys(path, {name: None}, ("enabled", *ENCODERS), "key in [encoders]")
        given[name] = _registry_table(path, f"encoders.{name}", settings, lambda values: encoder_params(name, values))
    try:
        return EncodersParams(tuple(enabled), given)
    except InputError as error:
        raise InputError(path, f"[encoders] {error.problem}") from None


def _registry_table(path: Path, table_name: str, table: Any, parse):
    """A registry entry's sub-table (``[encoders.<name>]``, ``[clusters.<name>]``) through ``parse``;
    not a table, or refused by ``parse``: one line naming the file and the table."""
    if not isinstance(table, dict):
        raise InputError(path, f"[{table_name}] must be a table")
    try:
        return parse(table)
    except InputError as error:
        raise InputError(path, f"[{table_name}] {error.problem}") from None


def _clusterer_tables(path: Path, table: dict) -> tuple[dict, dict]:
    """``[clusters]`` split into its shared keys and one ``[clusters.<name>]`` table per registry
    clusterer (validated by its parameters dataclass); a clusterer's own key given in ``[clusters]``
    is refused naming the table it belongs in."""
    from gaussianfusion_core.cluster import CLUSTERERS, clusterer_settings

    shared, clusterers = {}, {}
    for key, value in table.items():
        if key in CLUSTERERS:
            clusterers[key] = _registry_table(path, f"clusters.{key}", value, lambda values: clusterer_settings(key, values))
            continue
        owners = [name for name, spec in CLUSTERERS.items() if key in {f.name for f in fields(spec.params)}]
        if owners:
            raise InputError(path, f"[clusters] {key!r} is a parameter of {' and '.join(owners)}: set it in "
                                   + " and ".join(f"[clusters.{name}]" for name in owners))
        shared[key] = value
    return shared, clusterers


def _nested_params(path: Path, table_name: str, cls: type, table: Any):
    """A sub-table such as ``[sensor_clouds.thermal]``: known keys only, values checked by ``cls``."""
    if not isinstance(table, dict):
        raise InputError(path, f"[{table_name}] must be a table")
    _check_keys(path, table, tuple(f.name for f in fields(cls)), f"parameter in [{table_name}]")
    try:
        return cls(**table)
    except InputError as error:
        raise InputError(path, f"[{table_name}] {error.problem}") from None


def _check_registration_tables(path: Path, params: AlignedCloudsParams) -> None:
    for modality, matrix in params.pinned.items():
        _check_keys(path, {modality: None}, MODALITIES, "modality in [aligned_clouds.pinned]")
        if not _has_shape(matrix, (4, 4)):
            raise InputError(path, f"[aligned_clouds.pinned] {modality} must be a 4 × 4 matrix of numbers")
    for modality, pair in params.anchors.items():
        _check_keys(path, {modality: None}, MODALITIES, "modality in [aligned_clouds.anchors]")
        if not isinstance(pair, dict) or set(pair) != {"source", "target"}:
            raise InputError(path, f"[aligned_clouds.anchors.{modality}] needs 'source' and 'target'")
        for side in ("source", "target"):
            if not _has_shape(pair[side], (2, 3)):
                raise InputError(path, f"[aligned_clouds.anchors.{modality}] {side} must be 2 × 3 numbers "
                                       "(two points, x y z)")


def _has_shape(value: Any, shape: tuple[int, ...]) -> bool:
    """True when ``value`` is an array of numbers of that shape."""
    import numpy as np

    try:
        return np.asarray(value, dtype=float).shape == shape
    except (TypeError, ValueError):
        return False
