"""Structure from motion: a folder of images (RGB photos or radiometric thermal frames) → a sparse
cloud and camera poses with pycolmap, georeferenced by a similarity transform onto the frames'
GPS positions (in the UTM zone of the flight), so the cloud is metric and in a CRS.

Thermal frames are a camera of their own: they are decoded to °C (``ThermalParams``: the
radiometry backend and measurement parameters), their raw counts stretched to 8 bits over the
flight's 1–99 % for feature extraction — so measurement parameters change temperatures, never
the geometry — and every reconstructed point takes the median temperature of the pixels it was
observed at (bilinear), with the spread across views.

Matching suits the set (``matching_plan``): every pair for up to ``EXHAUSTIVE_UP_TO`` images; for
more, the ``SPATIAL_NEIGHBOURS`` nearest by GPS (both settable per flight) when every photo has a position (pycolmap reads it
from the EXIF; thermal frames are re-encoded for features and lose it), else sequential neighbours
in file order (loop closure would need a vocabulary tree, which nothing may download).
Mapping starts from pycolmap's incremental defaults relaxed for the short baselines and weak
texture of drone strips and walk-arounds (``MAPPING_OPTIONS``: a smaller initial triangulation
angle and fewer inliers to start and to register an image). pycolmap may return several models:
every one is kept (``models/<index>/``, with a row each in the report) and the one with the most
registered images (then points) is used — the report says which and why. The used model is also
written georeferenced (``sparse/``, COLMAP binary: coordinates relative to the cloud's origin, in its CRS, told
by ``georeference.json``), so renders and optimisation can use its cameras with the cloud.

Georeferencing uses each frame's EXIF/XMP position (``FramePose``) and the altitude the flight
chooses: ``absolute`` (the GNSS altitude DJI records, often tens of metres off without RTK) or
``relative`` (barometric, above take-off) + ``takeoff_altitude``. The residual of every
registered frame's camera centre against its GPS position (east, north, up, metres) is reported.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.exif import ALTITUDE_MODES, FramePose, read_pose
from gaussianfusion_core.progress import Progress, silent
from gaussianfusion_core.thermal import (
    TauScale,
    ThermalFrame,
    ThermalParams,
    flight_radiometry,
    frame_row,
    is_radiometric,
    normalised_temperature,
    radiometry_vlr,
    read_thermal_frames,
)
from gaussianfusion_core.transfer import PosedImage, bilinear_pixels

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff"}
EXHAUSTIVE_UP_TO = 50
SPATIAL_NEIGHBOURS = 20
SEQUENTIAL_OVERLAP = 10
#: pycolmap ``IncrementalMapperOptions`` changed from its defaults (each default in the comment).
MAPPING_OPTIONS = {"init_min_tri_angle": 4.0,          # 16°
                   "init_min_num_inliers": 50,         # 100
                   "abs_pose_min_num_inliers": 15,     # 30
                   "abs_pose_min_inlier_ratio": 0.1}   # 0.25
#: One thread per COLMAP stage: with more, matching and mapping order vary and so would the cloud.
SFM_THREADS = 1


@dataclass(frozen=True)
class SfmResult:
    """The reconstructed ``cloud`` (absolute, in ``cloud.crs`` when georeferenced) and its report."""

    cloud: PointCloud
    images: int
    registered: int
    mean_reprojection_error: float
    georeferenced: bool
    scale_ratio: float
    gps_residual_m: float
    temperature_spread_median: float
    seconds: dict[str, float] = field(default_factory=dict)
    message: str = ""
    posed_frames: list[PosedImage] = field(default_factory=list)
    frames: list[dict] = field(default_factory=list)
    radiometry: dict = field(default_factory=dict)
    matching: dict = field(default_factory=dict)
    models: list[dict] = field(default_factory=list)
    model_files: dict[str, bytes] = field(default_factory=dict)


def reconstruct(images_dir: str | Path, work_dir: str | Path, seed: int = 0,
                tau_scale: TauScale = TauScale(), tiff_scale: float | None = None,
                tiff_offset: float = 0.0, thermal: ThermalParams = ThermalParams(),
                altitude: str = "absolute", takeoff_altitude: float = 0.0, max_image_size: int = 0,
                sift_first_octave: int = -1, progress: Progress | None = None,
                exhaustive_up_to: int = EXHAUSTIVE_UP_TO, spatial_neighbours: int = SPATIAL_NEIGHBOURS) -> SfmResult:
    """Reconstruct ``images_dir`` into ``work_dir`` (COLMAP database, every model under
    ``models/``, the used one georeferenced in ``sparse/``).

    Thermal points get °C from the frames that see them (decoded with ``thermal``), and τ scaled
    over every pixel of the flight's frames by ``tau_scale``. Integer temperature TIFF frames need
    ``tiff_scale``: °C = value × tiff_scale + tiff_offset. ``altitude``/``takeoff_altitude``: which
    altitude georeferencing uses (see the module). ``max_image_size`` (px, 0: full size): features
    are found on the images scaled down to at most this size (faster, fewer points);
    ``sift_first_octave`` 0 finds them from the image as it is rather than doubled (COLMAP's −1):
    faster, fewer points. ``exhaustive_up_to``, ``spatial_neighbours``: see ``matching_plan``. ``frames`` of
    the result: one row per image (camera, radiometry, measurement parameters, pose, GPS residual).
    ``progress`` hears each stage (decode, features, matching, mapping image by image, georeference)."""
    import pycolmap

    report = progress or silent

    images_dir, work_dir = Path(images_dir), Path(work_dir)
    paths = sorted(p for p in images_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES) \
        if images_dir.is_dir() else []
    if len(paths) < 2:
        raise InputError(images_dir, "need a folder with at least two images")
    timings: dict[str, float] = {}
    started = time.perf_counter()
    shutil.rmtree(work_dir, ignore_errors=True)
    prepared = work_dir / "images"
    prepared.mkdir(parents=True)
    if altitude not in ALTITUDE_MODES:
        raise InputError(images_dir, f"altitude must be one of {', '.join(ALTITUDE_MODES)}, got {altitude!r}")
    report("decode", 0, len(paths), None)
    frames = _thermal_frames(paths, tiff_scale, tiff_offset, thermal)
    names = _prepare_images(paths, frames, prepared)
    timings["decode"] = time.perf_counter() - started

    pycolmap.logging.minloglevel = 3  # COLMAP's own lines off: failures surface as InputError below
    pycolmap.set_random_seed(seed)
    database = work_dir / "database.db"
    step = time.perf_counter()
    report("features", 0, len(paths), None)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = SFM_THREADS
    if max_image_size:
        extraction.max_image_size = max_image_size
    extraction.sift.first_octave = sift_first_octave
    pycolmap.extract_features(database, prepared, camera_mode=pycolmap.CameraMode.SINGLE,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    timings["features"] = time.perf_counter() - step
    poses = {path: frame.pose for path, frame in zip(paths, frames)} if frames else \
        {path: read_pose(path.read_bytes()) for path in paths}
    step = time.perf_counter()
    plan = matching_plan([poses[path] for path in paths], not frames, exhaustive_up_to, spatial_neighbours)
    report(f"matching ({plan['method']})", 0, len(paths), None)
    _match(pycolmap, database, plan)
    timings["matching"] = time.perf_counter() - step
    step = time.perf_counter()
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = SFM_THREADS
    mapping.random_seed = seed
    for name, value in MAPPING_OPTIONS.items():
        setattr(mapping.mapper, name, value)
    placed = 0

    def next_image() -> None:
        nonlocal placed
        placed += 1
        report("mapping (images placed)", min(placed, len(paths)), len(paths), None)

    report("mapping (images placed)", 0, len(paths), None)
    reconstructions = pycolmap.incremental_mapping(database, prepared, work_dir / "colmap", mapping,
                                                   next_image_callback=next_image)
    timings["mapping"] = time.perf_counter() - step
    if not reconstructions:
        raise InputError(images_dir, f"structure from motion registered no image pair ({plan['method']} matching; "
                                     f"too little overlap or texture?)")
    models, used = _every_model(reconstructions, work_dir / "models")
    reconstruction = reconstructions[used]
    text_model = work_dir / "sfm_frame"
    text_model.mkdir()
    reconstruction.write_text(str(text_model))

    step = time.perf_counter()
    report("georeference", 0, 1, None)
    model = _read_text_model(text_model)
    by_name = dict(zip(names, paths))
    positions = _gps_positions([poses[by_name[name]] for name in model["names"]], altitude, takeoff_altitude)
    cloud, georeferenced, scale_ratio, gps_residual, message, similarity, residuals = _georeference(model, positions)
    if georeferenced:
        message += f" (altitude: {_ALTITUDE_WORDS[altitude].format(takeoff_altitude)})"
    spread = float("nan")
    posed: list[PosedImage] = []
    frame_of, radiometry = dict(zip(names, frames)), {}
    if frames:
        temperature, spread_per_point, views = _point_temperatures(model, [frame_of[n] for n in model["names"]])
        all_celsius = np.concatenate([frame.celsius.ravel() for frame in frames])
        tau = normalised_temperature(temperature, tau_scale, over=all_celsius)
        # COLMAP's point colours here are the frames' 8-bit stretch of raw counts, not a colour: dropped
        cloud = cloud.without_attrs("red", "green", "blue").with_attrs(
            temperature=temperature.astype(np.float32), tau=tau,
            temperature_spread=spread_per_point.astype(np.float32), views=views)
        radiometry = flight_radiometry(frames)
        cloud = replace(cloud, meta={**cloud.meta, "vlrs": [*cloud.meta.get("vlrs", []), radiometry_vlr(radiometry)]})
        spread = float(np.nanmedian(spread_per_point[views >= 2]))
        posed = _posed_frames(model, [frame_of[n] for n in model["names"]], similarity, cloud.origin,
                              _camera_parameters(text_model))
    model_files = _georeferenced_model(reconstruction, similarity, cloud, work_dir / "sparse", models, used)
    timings["georeference_and_attributes"] = time.perf_counter() - step
    timings["total"] = time.perf_counter() - started
    registered = dict(zip(model["names"], residuals)) if residuals is not None else {}
    rows = [_frame_row(name, poses[path], frame_of.get(name), name in model["names"], registered.get(name),
                       altitude, takeoff_altitude) for path, name in zip(paths, names)]
    return SfmResult(cloud, len(paths), int(reconstruction.num_reg_images()),
                     float(reconstruction.compute_mean_reprojection_error()), georeferenced, scale_ratio,
                     gps_residual, spread, timings, message, posed, rows, radiometry, plan, models, model_files)


def matching_plan(poses: list[FramePose], positions_reach_colmap: bool = True,
                  exhaustive_up_to: int = EXHAUSTIVE_UP_TO, spatial_neighbours: int = SPATIAL_NEIGHBOURS) -> dict:
    """Which pairs of images to match, and why: ``method`` exhaustive (up to ``exhaustive_up_to``
    images) | spatial (each with its ``spatial_neighbours`` nearest by GPS) | sequential, ``reason``
    in words, and the method's setting (see the module). ``positions_reach_colmap``: whether
    pycolmap reads the GPS from the images it is given (photos keep their EXIF; thermal frames are
    re-encoded for features without it, so they are matched sequentially)."""
    count = len(poses)
    if count <= exhaustive_up_to:
        return {"method": "exhaustive", "reason": f"{count} images ≤ {exhaustive_up_to}: every pair is matched"}
    if positions_reach_colmap and all(pose.has_position for pose in poses):
        return {"method": "spatial", "neighbours": spatial_neighbours,
                "reason": f"{count} images with GPS: each is matched with its {spatial_neighbours} nearest"}
    why = "not all with GPS" if positions_reach_colmap else "feature images without their GPS"
    return {"method": "sequential", "overlap": SEQUENTIAL_OVERLAP,
            "reason": f"{count} images, {why}: each is matched with the {SEQUENTIAL_OVERLAP} next "
                      f"in file order (no loop closure: it needs a vocabulary tree)"}


def _match(pycolmap, database: Path, plan: dict) -> None:
    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = SFM_THREADS
    if plan["method"] == "exhaustive":
        pycolmap.match_exhaustive(database, matching_options=options, device=pycolmap.Device.cpu)
    elif plan["method"] == "spatial":
        pairing = pycolmap.SpatialPairingOptions()
        pairing.max_num_neighbors = plan["neighbours"]
        pycolmap.match_spatial(database, matching_options=options, pairing_options=pairing, device=pycolmap.Device.cpu)
    else:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = plan["overlap"]
        pycolmap.match_sequential(database, matching_options=options, pairing_options=pairing,
                                  device=pycolmap.Device.cpu)


def _every_model(reconstructions: dict, folder: Path) -> tuple[list[dict], int]:
    """Write every model pycolmap returned under ``folder/<index>/``; a row each (``used`` and
    why on the chosen one) and the index used: the most registered images, then the most points."""
    rows = []
    for index, reconstruction in sorted(reconstructions.items()):
        (folder / str(index)).mkdir(parents=True)
        reconstruction.write_text(str(folder / str(index)))
        rows.append({"model": int(index), "registered": int(reconstruction.num_reg_images()),
                     "points": int(reconstruction.num_points3D()),
                     "mean_reprojection_error_px": float(reconstruction.compute_mean_reprojection_error())})
    best = max(rows, key=lambda row: (row["registered"], row["points"]))
    for row in rows:
        row["used"] = row is best
    best["why"] = ("the only model" if len(rows) == 1 else
                   f"most registered images of {len(rows)} models ({', '.join(str(r['registered']) for r in rows)})")
    return rows, best["model"]


def _georeferenced_model(reconstruction, similarity, cloud: PointCloud, folder: Path, models: list[dict],
                         used: int) -> dict[str, bytes]:
    """The used model moved by the georeferencing similarity (relative to the cloud's origin),
    written as a COLMAP binary model + ``georeference.json`` in ``folder``; its files as bytes."""
    import pycolmap

    from gaussianfusion_core.splat.frames import write_georeference

    scale, rotation, translation = similarity
    moved = pycolmap.Reconstruction(reconstruction)
    moved.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(np.asarray(rotation, float)), np.asarray(translation, float)))
    folder.mkdir()
    moved.write_binary(str(folder))
    write_georeference(folder, cloud.origin, cloud.crs, model=used, models=models)
    return {path.name: path.read_bytes() for path in sorted(folder.iterdir())}


def _thermal_frames(paths: list[Path], scale: float | None, offset: float, params: ThermalParams) -> list[ThermalFrame]:
    """Decoded frames when the folder holds radiometric thermal frames, else [] (photos)."""
    return read_thermal_frames(paths, scale, offset, params) if is_radiometric(paths[0]) else []


def _prepare_images(paths: list[Path], frames: list[ThermalFrame], folder: Path) -> list[str]:
    """Images pycolmap reads: thermal frames' feature images (raw counts, else °C) stretched to 8
    bits over the flight's 1–99 %, photos copied; returns names."""
    from PIL import Image

    names = []
    if frames:
        values = np.concatenate([frame.feature_image.ravel() for frame in frames]).astype(np.float64)
        low, high = np.nanpercentile(values, [1, 99])
        for frame in frames:
            stretched = np.nan_to_num(np.clip((frame.feature_image - low) / max(high - low, 1e-9), 0, 1)) * 255
            name = f"{frame.path.stem}.png"
            Image.fromarray(stretched.astype(np.uint8)).save(folder / name)
            names.append(name)
        return names
    for path in paths:
        shutil.copy(path, folder / path.name)
        names.append(path.name)
    return names


def _read_text_model(folder: Path) -> dict:
    """Poses, observations and points of a COLMAP text model, parsed a line per image."""
    lines = [line for line in (folder / "images.txt").read_text().splitlines() if not line.startswith("#")]
    names, rotations, centres, observations = [], [], [], []
    for image_index, (pose_line, points_line) in enumerate(zip(lines[0::2], lines[1::2])):
        fields = pose_line.split()
        quaternion, translation = np.array(fields[1:5], float), np.array(fields[5:8], float)
        rotation = _quaternion_matrix(quaternion)
        names.append(fields[9])
        rotations.append(rotation)
        centres.append(-rotation.T @ translation)
        points = np.array(points_line.split(), dtype=float).reshape(-1, 3)
        seen = points[points[:, 2] >= 0]
        observations.append(np.column_stack([np.full(len(seen), image_index), seen]))
    table = np.loadtxt(folder / "points3D.txt", comments="#", usecols=range(8), ndmin=2)
    return {"names": names, "rotations": np.array(rotations), "centres": np.array(centres),
            "observations": np.concatenate(observations) if observations else np.zeros((0, 4)),
            "point_ids": table[:, 0].astype(np.int64), "xyz": table[:, 1:4], "rgb": table[:, 4:7] / 255,
            "error": table[:, 7]}


def _quaternion_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


_ALTITUDE_WORDS = {"absolute": "absolute GNSS altitude of each frame",
                   "relative": "relative altitude + take-off altitude {:g} m"}


def _gps_positions(poses: list[FramePose], altitude: str, takeoff_altitude: float) -> np.ndarray | None:
    """(M, 3) latitude, longitude, altitude per registered image, or None when any lacks them."""
    positions = []
    for pose in poses:
        height = pose.altitude(altitude, takeoff_altitude)
        if not pose.has_position or height is None:
            return None
        positions.append((pose.latitude, pose.longitude, height))
    return np.array(positions, dtype=float)


def _frame_row(name: str, pose: FramePose, frame: ThermalFrame | None, registered: bool,
               residual: np.ndarray | None, altitude: str, takeoff_altitude: float) -> dict:
    """One row of ``SfmResult.frames``: the image, its pose, how it was decoded, its GPS residual."""
    row = {"frame": frame.path.name if frame is not None else name, "registered": registered, **{f"pose_{k}": v for k, v in pose.as_dict().items()},
           "altitude_used": pose.altitude(altitude, takeoff_altitude), "altitude_mode": altitude}
    east, north, up = (None, None, None) if residual is None else (float(v) for v in residual)
    row.update(gps_residual_east_m=east, gps_residual_north_m=north, gps_residual_up_m=up,
               gps_residual_m=None if residual is None else float(np.linalg.norm(residual)))
    if frame is not None:
        row.update(frame_row(frame))
    return row


def _georeference(model: dict, positions: np.ndarray | None):
    """The cloud in UTM metres via a similarity from camera centres onto GPS positions."""
    xyz = model["xyz"]
    attrs = {"red": model["rgb"][:, 0].astype(np.float32), "green": model["rgb"][:, 1].astype(np.float32),
             "blue": model["rgb"][:, 2].astype(np.float32),
             "reprojection_error": model["error"].astype(np.float32)}
    if positions is None or len(positions) < 3:
        message = "frames without GPS: the reconstruction is unreferenced (arbitrary scale, no CRS)"
        cloud = PointCloud.from_absolute(xyz, None, attrs)
        identity = (1.0, np.eye(3), -cloud.origin)
        return cloud, False, float("nan"), float("nan"), message, identity, None
    from pyproj import CRS, Transformer

    latitude, longitude = positions[:, 0].mean(), positions[:, 1].mean()
    zone = int((longitude + 180) // 6) + 1
    crs = CRS.from_epsg((32600 if latitude >= 0 else 32700) + zone)
    transformer = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    easting, northing = transformer.transform(positions[:, 1], positions[:, 0])
    gps_xyz = np.column_stack([easting, northing, positions[:, 2]])
    origin = np.floor(gps_xyz.min(axis=0))
    scale, rotation, translation = similarity_transform(model["centres"], gps_xyz - origin)
    georeferenced_xyz = scale * xyz @ rotation.T + translation
    fitted_centres = scale * model["centres"] @ rotation.T + translation
    residuals = fitted_centres - (gps_xyz - origin)  # (M, 3) east, north, up in metres
    residual = float(np.sqrt(np.mean(np.sum(residuals ** 2, axis=1))))
    gps_baseline = np.linalg.norm(np.diff(gps_xyz, axis=0), axis=1).sum()
    fitted_baseline = np.linalg.norm(np.diff(fitted_centres, axis=0), axis=1).sum()
    cloud = PointCloud(georeferenced_xyz, origin, crs.to_wkt(), attrs)
    return (cloud, True, float(fitted_baseline / gps_baseline), residual, f"georeferenced to {crs.name}",
            (scale, rotation, translation), residuals)


def _camera_parameters(folder: Path) -> tuple[float, float, float, float]:
    """(focal, cx, cy, k1) of the single SIMPLE_RADIAL (or SIMPLE_PINHOLE) camera."""
    line = next(row for row in (folder / "cameras.txt").read_text().splitlines() if not row.startswith("#"))
    fields = line.split()
    params = [float(v) for v in fields[4:]]
    return params[0], params[1], params[2], params[3] if len(params) > 3 else 0.0


def _posed_frames(model: dict, frames: list[ThermalFrame], similarity, origin: np.ndarray, camera) -> list[PosedImage]:
    """The frames as posed images in absolute CRS coordinates: with X_rel = s·R_g·X + t_g the
    georeferencing, a camera (R_c, t_c) becomes R = R_c R_gᵀ, t = s·t_c − R (origin + t_g), depth in metres."""
    scale, rotation_g, translation_g = similarity
    focal, cx, cy, k1 = camera
    posed = []
    for rotation_c, centre, frame in zip(model["rotations"], model["centres"], frames):
        translation_c = -rotation_c @ centre
        rotation = rotation_c @ rotation_g.T
        translation = scale * translation_c - rotation @ (origin + translation_g)
        posed.append(PosedImage(frame.celsius, rotation, translation, focal, (cx, cy), k1))
    return posed


def similarity_transform(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity (Umeyama): scale s, rotation R (3, 3), translation t (3,) with
    target ≈ s R source + t, for (M, 3) corresponding points."""
    source_mean, target_mean = source.mean(axis=0), target.mean(axis=0)
    source_centred, target_centred = source - source_mean, target - target_mean
    u, singular, vt = np.linalg.svd(target_centred.T @ source_centred / len(source))
    sign = np.eye(3)
    sign[2, 2] = np.sign(np.linalg.det(u @ vt)) or 1.0
    rotation = u @ sign @ vt
    variance = np.mean(np.sum(source_centred**2, axis=1))
    scale = float(np.trace(np.diag(singular) @ sign) / variance)
    return scale, rotation, target_mean - scale * rotation @ source_mean


def _point_temperatures(model: dict, frames: list[ThermalFrame]):
    """Median °C over the views of each point (bilinear at the observed pixel), the spread
    (max − min) across views, and the number of views, each (P,)."""
    observations = model["observations"]  # (O, 4): image index, x, y, point id
    celsius = np.full(len(observations), np.nan)
    for image_index, frame in enumerate(frames):  # a loop over images, vectorised over their pixels
        rows = observations[:, 0] == image_index
        celsius[rows] = bilinear_pixels(frame.celsius, observations[rows, 1] - 0.5, observations[rows, 2] - 0.5)
    position = np.searchsorted(model["point_ids"], observations[:, 3].astype(np.int64))
    order = np.lexsort((celsius, position))
    position, celsius = position[order], celsius[order]
    count = np.bincount(position, minlength=len(model["point_ids"]))
    starts = np.concatenate([[0], np.cumsum(count)[:-1]])
    seen = count > 0
    lower = celsius[np.minimum(starts + (count - 1) // 2, len(celsius) - 1)]
    upper = celsius[np.minimum(starts + count // 2, len(celsius) - 1)]
    median = np.where(seen, (lower + upper) / 2, np.nan)
    spread = np.where(seen, celsius[np.minimum(starts + count - 1, len(celsius) - 1)] - celsius[starts], np.nan)
    return median, spread, count.astype(np.uint16)
