"""Tiled splats seen through cameras — a flight's posed frames — for flights larger than memory
(``render_views``): each view rendered from the splats it can see, gathered from the tiles whose
box it may see, never all the splats in memory; and, given the frames' photos, each render scored
against its photo.

A splat enters a render only where ``rasterise.project`` gives it a box in the image: its centre
in front of the camera and the box of 3σ of its 2D footprint meeting the image. A tile is read
only when its box of centres (``splat.tiled.splat_boxes``) may hold such a splat
(``tile_may_be_seen``): when the box lies wholly in front of the camera, the box of its
corners' projections (which holds every centre's, a box in front projecting onto a convex set),
grown by the widest footprint box one of its splats could have there, must meet the image; a
box partly behind the camera is read. That widest box: 3 × √((‖J‖ σ)² + low-pass) + 1 px, σ the
tile's largest standard deviation and ‖J‖ the Frobenius norm of the projection's Jacobian at the
box's nearest depth, with the centre clamped as ``project`` clamps it (15 % beyond the image).
Of a read tile, the splats ``project`` keeps (exactly those the whole render composites) join
the view's, in the order of their point numbers; so a view is the render of all the splats
through its camera, bit for bit.
"""

from __future__ import annotations

import json
from concurrent.futures import Executor
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.atomic import atomic_folder
from gaussianfusion_core.io.las_tiles import TiledFile, load_tiled, tile_stamp
from gaussianfusion_core.io.records import read_record
from gaussianfusion_core.progress import Progress
from gaussianfusion_core.splat.camera import Camera
from gaussianfusion_core.splat.tiled import SplatBox, joined_splats, splat_boxes, splats_frame, tile_splats
from gaussianfusion_core.tiles import map_tiles

if TYPE_CHECKING:
    from gaussianfusion_core.splat.renders import RenderParams

#: The record of a folder of tiled views.
VIEWS_INDEX = "views.json"


@dataclass(frozen=True)
class TiledView:
    """One view: its ``name`` (the PNG is ``<name>.png``), size, the tiles read and the splats
    composited, the share of its pixels more than half covered and, against a photo, its PSNR (dB)
    and SSIM (None without one)."""

    name: str
    width: int
    height: int
    tiles_read: int
    splats: int
    coverage: float
    psnr_db: float | None = None
    ssim: float | None = None


@dataclass(frozen=True)
class TiledViews:
    """A folder of views of tiled splats: the compositing ``mode``, the splats' tiles in all and
    the views."""

    mode: str
    tiles: int
    views: tuple[TiledView, ...]


def render_views(splats_folder: str | Path, cameras: list[Camera], folder: str | Path, mode: str = "alpha",
                 photos: dict[str, np.ndarray] | None = None, executor: Executor | None = None,
                 progress: Progress | None = None) -> TiledViews:
    """The splats of ``splats_folder`` (``splat.tiled.splat_tiles``; their DC colours) through each
    of ``cameras`` (in the splats' frame, named uniquely), here or on ``executor``: ``folder`` gets
    ``<camera name>.png`` (RGBA, transparent where no splat is) and ``views.json``, written whole.
    ``photos``: camera name → (H, W, 3) 0–1 (NaN unknown) of its size; each such view is scored
    against its photo, its uncovered pixels taking the photos' mean colour. ``progress`` hears
    stage ``tiles`` (a view each)."""
    from gaussianfusion_core.splat.optimise import mean_colour

    splats_folder = Path(splats_folder)
    index = load_tiled(splats_folder)
    if not index.tiles:
        raise InputError(splats_folder, "no tiles of splats to render")
    if len({camera.name for camera in cameras}) != len(cameras) or not cameras:
        raise InputError(None, "the views need one camera each, with names of their own")
    photos = photos or {}
    background = mean_colour([torch_of(photo) for photo in photos.values()]).numpy() if photos else None
    boxes = splat_boxes(splats_folder, index, executor)
    with atomic_folder(folder) as staging:
        views = map_tiles(render_view, [(str(splats_folder), index, camera, boxes, mode, photos.get(camera.name),
                                         background, staging) for camera in cameras], executor, progress)
        record = TiledViews(mode, len(index.tiles), tuple(views))
        (staging / VIEWS_INDEX).write_text(json.dumps(asdict(record), indent=1))
    return record


def reconstruction_views(alignment_folder: str | Path, splats_folder: str | Path,
                         params: RenderParams) -> tuple[list[Camera], dict[str, np.ndarray], list[str]]:
    """The cameras of every modality reconstructed from images in ``alignment_folder``
    (``reconstruction_models``), in the splats' frame: ``params.frames`` of its
    registered images evenly spaced by name (``renders.spaced_names``), each named
    ``<modality>_<stem>``; for photos, each read at most ``params.width`` wide
    (``frames.posed_frames``) with its camera to match, camera name → (H, W, 3) 0–1; radiometric
    frames give their cameras ``params.width`` wide, unread (°C are not scored against the splats'
    colours). And one line for each model that cannot follow its registration, left out."""
    from gaussianfusion_core.splat.frames import image_reader, model_cameras, posed_frames
    from gaussianfusion_core.splat.renders import spaced_names

    origin, crs = splats_frame(splats_folder)
    cameras, photos = [], {}
    models, warnings = reconstruction_models(alignment_folder, crs)
    for modality, (model, source) in models.items():
        names = spaced_names(model.image_names(), params.frames)
        if _photos(source):
            _, images = image_reader(source)
            for frame in posed_frames(model, images, origin, crs, params.width, names):
                name = f"{modality}_{Path(frame.name).stem}"
                cameras.append(replace(frame.camera, name=name))
                photos[name] = frame.image
        else:
            cameras += [replace(camera.resized(params.width), name=f"{modality}_{Path(camera.name).stem}")
                        for camera in model_cameras(model, origin, crs, names)]
    return cameras, photos, warnings


def reconstruction_models(alignment_folder: str | Path, crs: str | None) -> tuple[dict, list[str]]:
    """modality → (its COLMAP model moved by its registration onto the LiDAR, ``frames.registered``;
    its image folder) for every modality reconstructed from images in ``alignment_folder``
    (``tiled_transfer.align_cloud_tiles``), and one line for each model that cannot follow its
    registration (another CRS than ``crs``, the splats'), left out."""
    from gaussianfusion_core.splat.frames import read_colmap_model, registered
    from gaussianfusion_core.tiled_transfer import load_alignments

    alignment_folder = Path(alignment_folder)
    models, warnings = {}, []
    for modality, alignment in load_alignments(alignment_folder).items():
        if alignment.reconstruction is None:
            continue
        model = read_colmap_model(alignment_folder / alignment.reconstruction / "colmap")
        try:
            models[modality] = registered(model, alignment.transform, crs), alignment.source
        except InputError as error:
            warnings.append(f"{modality}: its SfM cameras cannot follow its registration ({error}); not used")
    return models, warnings


def _photos(folder: str | Path) -> bool:
    """Whether an image folder holds photos rather than radiometric frames (by its first image)."""
    from gaussianfusion_core.sfm import IMAGE_SUFFIXES
    from gaussianfusion_core.thermal import is_radiometric

    first = next(iter(sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)), None)
    return first is not None and not is_radiometric(first)


def views_sheet(folder: str | Path, record: TiledViews, title: str) -> bytes:
    """``renders.contact_sheet`` of the views' PNGs in ``folder``, each titled with its scores."""
    from PIL import Image

    from gaussianfusion_core.splat.renders import contact_sheet

    images = {}
    for view in record.views:
        with Image.open(Path(folder) / f"{view.name}.png") as image:
            label = view.name if view.psnr_db is None else f"{view.name}, {view.psnr_db:.1f} dB"
            images["splats", label] = np.asarray(image.convert("RGBA"))
    return contact_sheet(images, title)


def load_views(folder: str | Path) -> TiledViews:
    """The record ``render_views`` wrote into ``folder``."""
    record = read_record(Path(folder) / VIEWS_INDEX, TiledViews, "no views record (run render_views first)")
    return TiledViews(record.mode, record.tiles, tuple(TiledView(**view) for view in record.views))


def gather_view(splats_folder: str, index: TiledFile, camera: Camera, boxes: dict[int, SplatBox], mode: str = "alpha"):
    """The splats ``camera`` sees (``visible_splats``), in their points' order, and the tiles
    read; (None, tiles read) when it sees none."""
    parts, numbers, read = [], [], 0
    for _, splats, points, kept, _ in _visible(splats_folder, index, camera, boxes, mode):
        read += 1
        if len(kept):
            parts.append(splats.select(kept))
            numbers.append(points[kept])
    return (joined_splats(parts, np.concatenate(numbers)) if parts else None), read


def visible_splats(splats_folder: str, index: TiledFile, camera: Camera, boxes: dict[int, SplatBox],
                   mode: str = "alpha") -> dict[int, np.ndarray]:
    """tile → the indices (ascending) of its splats ``project`` keeps for ``camera`` (exactly
    those the whole render composites in ``mode``), from the tiles of ``boxes`` that
    ``tile_may_be_seen`` (tiles with none left out)."""
    return {tile: kept for tile, _, _, kept, _ in _visible(splats_folder, index, camera, boxes, mode) if len(kept)}


def visible_footprints(splats_folder: str, index: TiledFile, camera: Camera, boxes: dict[int, SplatBox],
                       mode: str = "alpha") -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """tile → the image-space centres (K, 2) and 3σ half-widths (K, 2) px of the splats of that
    tile ``camera`` sees (``visible_splats``' splats, as ``project`` places them)."""
    return {tile: (projected.means2d.numpy()[kept], projected.radii.numpy()[kept])
            for tile, _, _, kept, projected in _visible(splats_folder, index, camera, boxes, mode) if len(kept)}


def _visible(splats_folder: str, index: TiledFile, camera: Camera, boxes: dict[int, SplatBox], mode: str):
    """For each tile of ``boxes`` that ``tile_may_be_seen``, in order: the tile, its splats, their
    point numbers, the indices of those ``project`` keeps and the projection of them all."""
    import torch

    from gaussianfusion_core.splat.rasterise import gaussians_from_splats, low_pass_of, project

    low_pass = low_pass_of(mode)
    for tile, box in boxes.items():
        if not tile_may_be_seen(camera, box, low_pass):
            continue
        splats, points = tile_splats(splats_folder, index, tile, tile_stamp(splats_folder, index, tile))
        with torch.no_grad():
            projected = project(gaussians_from_splats(splats, splats.colours()), camera, low_pass)
        kept = np.flatnonzero(projected.radii[:, 0].numpy() > 0)
        yield tile, splats, points, kept, projected


def tile_may_be_seen(camera: Camera, box: SplatBox, low_pass: float) -> bool:
    """Whether a splat of ``box`` (its centres' lowest and highest x, y, z, in the splats' frame,
    the camera's, and its largest standard deviation) could be given a box in ``camera``'s image
    by ``rasterise.project`` with ``low_pass`` (px²; see the module): False only where none can."""
    low, high, sigma = box
    corners = np.array([[x, y, z] for x in (low[0], high[0]) for y in (low[1], high[1]) for z in (low[2], high[2])])
    view = camera.world_to_camera
    local = corners @ view[:3, :3].T + view[:3, 3]
    k = camera.intrinsics
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    if camera.model == "pinhole":
        depth = local[:, 2]
        if depth.max() <= camera.near:
            return False
        if depth.min() <= camera.near:
            return True
        u, v = fx * local[:, 0] / depth + cx, fy * local[:, 1] / depth + cy
        tx = max(cx / fx, (camera.width - cx) / fx) + 0.15 * camera.width / fx
        ty = max(cy / fy, (camera.height - cy) / fy) + 0.15 * camera.height / fy
        jacobian = np.sqrt(fx ** 2 * (1 + tx ** 2) + fy ** 2 * (1 + ty ** 2)) / depth.min()
    else:
        if local[:, 2].max() <= 0:
            return False
        u, v = fx * local[:, 0] + cx, fy * local[:, 1] + cy
        jacobian = np.hypot(fx, fy)
    reach = 3.0 * np.sqrt((jacobian * sigma) ** 2 + low_pass) + 1.0
    return bool(u.min() - reach < camera.width and u.max() + reach > 0
                and v.min() - reach < camera.height and v.max() + reach > 0)


def render_view(splats_folder: str, index: TiledFile, camera: Camera, boxes: dict[int, SplatBox], mode: str,
                photo: np.ndarray | None, background: np.ndarray | None, staging: Path) -> TiledView:
    """One view rendered from the splats it sees, written as ``<name>.png`` under ``staging``, and
    scored against ``photo`` when given."""
    from gaussianfusion_core.splat.files import png_bytes, render_rgba
    from gaussianfusion_core.splat.optimise import psnr, ssim_score
    from gaussianfusion_core.splat.rasterise import gaussians_from_splats, render

    splats, read = gather_view(splats_folder, index, camera, boxes, mode)
    shape = (camera.height, camera.width)
    if splats is None:
        image, coverage = np.full((*shape, 3), 0.0 if mode == "alpha" else np.nan), np.zeros(shape)
    else:
        out = render(gaussians_from_splats(splats, splats.colours()), camera, mode)
        image, coverage = out.image.numpy(), out.coverage.numpy()
    (staging / f"{camera.name}.png").write_bytes(png_bytes(render_rgba(image, coverage, mode)))
    scores = {}
    if photo is not None:
        if photo.shape[:2] != shape:
            raise InputError(None, f"view {camera.name}: its photo is {photo.shape[1]} × {photo.shape[0]} px, "
                                   f"its camera {camera.width} × {camera.height}")
        shown = np.nan_to_num(image) + (1.0 - coverage)[..., None] * background if mode == "alpha" else \
            np.where(np.isfinite(image), image, background)
        shown, target = torch_of(shown), torch_of(photo)
        scores = {"psnr_db": psnr(shown, target), "ssim": ssim_score(shown, target)}
    return TiledView(camera.name, camera.width, camera.height, read, 0 if splats is None else len(splats),
                     float((coverage > 0.5).mean()), **scores)


def torch_of(values: np.ndarray):
    """(H, W, C) values as a float32 tensor."""
    import torch

    return torch.as_tensor(np.asarray(values), dtype=torch.float32)
