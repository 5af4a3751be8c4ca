"""The splats' optimisation tile by tile, for flights larger than memory (``optimise_tiles``), and
the held-out frames scored from the tiles (``tiled_held_out_scores``).

A pixel's gradient reaches every splat on its ray, whatever tile holds it, so the optimisation
is not a point-local stage. It is done block by block, as large scenes are trained in 3D
Gaussian splatting (VastGaussian, Lin et al. 2024: a cell trained on the cameras that see it,
with the points those cameras see beside its own, keeping its own): each tile is fitted on the
windows of the frames where its splats may draw, with every splat those windows see, and keeps
its own splats.

1. **The frames, once** (the flight's training frames, read one at a time): each frame's values
   are stored beside the product, and how they map to 0–1 (``optimise.FrameValues``), their mean
   (the background) and the cameras' extent are taken over all of them, so every tile is fitted
   with the whole flight's learning rates, sizes and background (``optimise.Scene``).
2. **Where each tile may draw** (a frame at a time, from the splats the camera sees,
   ``tiled_views.visible_splats``): a tile's window in a frame is the box of its splats'
   footprints there (``rasterise.project``: centre ± the 3σ half-widths), clipped to the image
   and grown by ``WINDOW_PAD`` px (the SSIM window, twice: every SSIM window that meets the
   footprints lies in it). A tile is fitted against the frames it has a window in.
3. **Each tile fitted** (``optimise.optimise``, the whole schedule: ``steps`` and ``seconds`` per
   tile, as VastGaussian trains each cell): its block is its own splats and every splat its
   windows see (``visible_splats`` through each window's camera), all of them fitted; each
   window's loss counts as its share of the frame's (``frames.WholeFrame``), and the
   densification reads the image-space gradient in the whole frame's units, so a tile alone in
   a flight is fitted as the whole optimisation fits it (up to float rounding). Of the fitted
   block, the splats whose centres lie in the tile (``TileGrid.nearest_tile_of``: beyond the
   grid's edge, in the edge tile nearest) are kept, descendants of other tiles' splats included;
   a tile that no training frame sees keeps its splats as they were.

Each tile's splats are one 3DGS PLY with an index, as ``tiled.splat_tiles`` writes them; the
``.points.npy`` beside a fitted tile holds order keys (tile × 2³² + rank), not LiDAR point
numbers: a densified splat has none. Memory: a tile's block (as large as what its windows see:
the tile and a frame's footprint about it for nadir frames, more for oblique ones) and its
windows, and a frame at a time for the passes over frames. For °C frames, every tile's colours
span the initial splats' thermal span where they are coloured so, else the training frames' °C.
"""

from __future__ import annotations

import json
import shutil
from concurrent.futures import Executor
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.atomic import atomic_folder
from gaussianfusion_core.io.las_tiles import INDEX_NAME, TileFile, TiledFile, load_tiled, tile_stamp
from gaussianfusion_core.io.records import read_record
from gaussianfusion_core.progress import Progress
from gaussianfusion_core.splat.camera import Camera
from gaussianfusion_core.splat.frames import PosedFrame, WholeFrame, each_posed_frame
from gaussianfusion_core.splat.schedule import OptimiseParams
from gaussianfusion_core.splat.tiled import TiledSplats, joined_splats, load_tiled_splats, splat_boxes, tile_splats
from gaussianfusion_core.splat.tiled_views import gather_view, visible_footprints, visible_splats
from gaussianfusion_core.tiles import map_tiles

#: The record of a folder of tiled fitted splats; the folder the passes over frames store each
#: frame's values in while it is made.
OPTIMISED_INDEX, FRAMES_WORK = "optimised.json", ".frames"
#: px a tile's window in a frame is grown by on each side (twice the SSIM window's half), and
#: the SSIM window's edge (``pytorch_msssim``'s default, as 3DGS).
WINDOW_PAD, SSIM_WINDOW = 10, 11


@dataclass(frozen=True)
class TileFit:
    """One tile's fit: the training frames it has a window in, the steps taken and what ended
    them (``steps``, ``time``; ``unseen`` for a tile no frame sees), seconds, the splats of its
    block (its own and those its windows see) and those it keeps."""

    tile: int
    frames: int
    steps: int
    ended_by: str
    seconds: float
    block_splats: int
    splats: int


@dataclass(frozen=True)
class TiledOptimised:
    """Tiled splats fitted to a flight's frames: how the frames' values map to 0–1 (``kind``,
    ``low``, ``span``: ``optimise.FrameValues``), the scene every tile is fitted in (``extent``,
    ``background``, ``colour_span``: ``optimise.Scene``), the training frames by name, each
    tile's fit and the splats kept in all."""

    kind: str
    low: float
    span: float
    extent: float
    background: tuple[float, ...]
    colour_span: tuple[float, float] | None
    training_frames: tuple[str, ...]
    tiles: tuple[TileFit, ...]
    splats: int

    def values(self):
        from gaussianfusion_core.splat.optimise import FrameValues

        return FrameValues(self.kind, self.low, self.span)


@dataclass(frozen=True, eq=False)
class PosedImages:
    """A modality's posed images, read for tiled splats: its COLMAP ``model``
    (``frames.ColmapModel``, in the splats' CRS), ``images(name)`` (``frames.image_reader``), the
    splats' ``origin`` (3,) and ``crs``, and the width frames are read at (px)."""

    model: object
    images: Callable[[str], np.ndarray]
    origin: np.ndarray
    crs: str | None
    max_width: int

    def split(self, holdout_every: int) -> tuple[list[str], list[str]]:
        """(training, held out) image names (``optimise.split_names`` of the registered images)."""
        from gaussianfusion_core.splat.optimise import split_names

        return split_names(self.model.image_names(), holdout_every)

    def frames(self, names: list[str]) -> Iterator[PosedFrame]:
        """The frames of ``names``, one at a time (``frames.each_posed_frame``)."""
        return each_posed_frame(self.model, self.images, self.origin, self.crs, self.max_width, names)


def optimise_tiles(splats_folder: str | Path, frames: Iterable[PosedFrame], folder: str | Path,
                   params: OptimiseParams = OptimiseParams(), executor: Executor | None = None,
                   progress: Progress | None = None) -> TiledOptimised:
    """The splats of ``splats_folder`` (``tiled.splat_tiles``) fitted to the training ``frames``
    (in the splats' frame, read one at a time) tile by tile (see the module), here or on
    ``executor``: ``folder`` gets ``splats_<tile>.ply`` with its order keys, ``tiles.json`` and
    ``optimised.json``, written whole. ``progress`` hears stage ``frames`` (the windows, a frame
    each) and ``tiles`` (a fit each)."""
    from gaussianfusion_core.splat.optimise import Scene, camera_extent

    splats_folder = Path(splats_folder)
    index = load_tiled(splats_folder)
    if not index.tiles:
        raise InputError(splats_folder / INDEX_NAME, "no tiles of splats to optimise")
    initial = load_tiled_splats(splats_folder)
    with atomic_folder(folder) as staging:
        work = staging / FRAMES_WORK
        work.mkdir()
        cameras, names, values, background = _stored_frames(frames, work)
        colour_span = None if values.kind != "thermal" else (
            initial.colour_span if initial.colour == "thermal" else (values.low, values.low + values.span))
        scene = Scene(camera_extent(cameras), background, colour_span)
        boxes = splat_boxes(splats_folder, index, executor)
        windows = map_tiles(_frame_windows, [(str(splats_folder), index, camera, boxes) for camera in cameras],
                            executor, _staged(progress, "frames"))
        seen_by: dict[int, list] = {}
        for number, owned in enumerate(windows):
            for tile, window in owned.items():
                seen_by.setdefault(tile, []).append((number, cameras[number], window))
        fits = map_tiles(_fit_tile, [(str(splats_folder), index, boxes, entry.tile, seen_by.get(entry.tile, []),
                                      params, values, scene, work, staging) for entry in index.tiles], executor,
                         _staged(progress, "tiles"))
        shutil.rmtree(work)
        kept = [fit for fit in fits if fit.splats]
        tiled = replace(index, tiles=tuple(TileFile(fit.tile, TiledSplats.file_name(fit.tile), fit.splats, fit.splats)
                                           for fit in kept))
        (staging / INDEX_NAME).write_text(tiled.to_json())
        record = TiledOptimised(values.kind, values.low, values.span, scene.extent, tuple(scene.background),
                                colour_span, tuple(names), tuple(fits), int(sum(fit.splats for fit in fits)))
        (staging / OPTIMISED_INDEX).write_text(json.dumps(asdict(record), indent=1))
    return record


def load_optimised(folder: str | Path) -> TiledOptimised:
    """The record ``optimise_tiles`` wrote into ``folder``."""
    record = read_record(Path(folder) / OPTIMISED_INDEX, TiledOptimised, "no tiled optimisation record "
                                                                          "(run optimise_tiles first)")
    return replace(record, background=tuple(record.background), training_frames=tuple(record.training_frames),
                   colour_span=None if record.colour_span is None else tuple(record.colour_span),
                   tiles=tuple(TileFit(**fit) for fit in record.tiles))


def tiled_held_out_scores(initial_folder: str | Path, optimised_folder: str | Path, frames: Iterable[PosedFrame],
                          images: dict | None = None) -> list[dict]:
    """``optimise.held_out_scores`` of the held-out ``frames`` (read one at a time) from tiled
    splats: each frame's init-only render from the splats of ``initial_folder`` it sees and its
    optimised render from those of ``optimised_folder`` (``tiled_views.gather_view``), the
    values' mapping and background those the optimisation took (``optimised.json``)."""
    import torch

    from gaussianfusion_core.splat.optimise import frame_scores

    record = load_optimised(optimised_folder)
    values, background = record.values(), torch.tensor(record.background, dtype=torch.float32)
    folders = {}
    for name in ("initial", "optimised"):
        path = Path(initial_folder if name == "initial" else optimised_folder)
        index = load_tiled(path)
        folders[name] = (str(path), index, splat_boxes(path, index))
    rows = []
    for frame in frames:
        seen = {name: gather_view(*folders[name][:2], frame.camera, folders[name][2],
                                  "normalised" if name == "initial" else "alpha")[0] for name in folders}
        rows.append(frame_scores(seen["initial"], seen["optimised"], frame, values, background, images))
    if not rows:
        raise InputError(Path(optimised_folder), "no held-out frames to score")
    return rows


def _staged(progress: Progress | None, stage: str) -> Progress | None:
    return None if progress is None else (lambda _, done, total, value: progress(stage, done, total, value))


def _stored_frames(frames: Iterable[PosedFrame], work: Path):
    """Each frame's values stored as ``frame_<n>.npy`` in ``work``; (cameras, names, their
    ``FrameValues``, the mean of their normalised values (C,))."""
    from gaussianfusion_core.splat.optimise import FrameValues

    cameras, names, channels = [], [], set()
    total = count = None
    low, high = np.inf, -np.inf
    for number, frame in enumerate(frames):
        image = np.asarray(frame.image, dtype=np.float32)
        channels.add(image.shape[2])
        if len(channels) > 1 or not channels <= {1, 3}:
            raise InputError(None, f"frames must all be RGB (3 channels) or all °C (1), got {sorted(channels)}")
        np.save(work / f"frame_{number}.npy", image)
        known = np.isfinite(image)
        total = np.where(known, image, 0).sum(axis=(0, 1), dtype=np.float64) + (0 if total is None else total)
        count = known.sum(axis=(0, 1)) + (0 if count is None else count)
        if known.any():
            low, high = min(low, float(image[known].min())), max(high, float(image[known].max()))
        cameras.append(frame.camera)
        names.append(frame.name)
    if not cameras:
        raise InputError(None, "no training frames to optimise against")
    if channels == {3}:
        values = FrameValues("rgb")
    elif np.isfinite(low):
        values = FrameValues("thermal", low, max(high - low, 1e-6))
    else:
        raise InputError(None, "no frame holds a known temperature")
    mean = total / np.maximum(count, 1)
    return cameras, names, values, tuple(float(v) for v in values.normalised(mean))


def _frame_windows(splats_folder: str, index: TiledFile, camera: Camera,
                   boxes: dict) -> dict[int, tuple[int, int, int, int]]:
    """tile → its window in the frame of ``camera`` (left, top, right, bottom px; see the module),
    for each tile with a splat the camera sees."""
    windows = {}
    for tile, (centres, radii) in visible_footprints(splats_folder, index, camera, boxes, "alpha").items():
        radii = radii.astype(np.float64)
        low = np.floor((centres - radii).min(axis=0)).astype(np.int64) - WINDOW_PAD
        high = np.ceil((centres + radii).max(axis=0)).astype(np.int64) + WINDOW_PAD
        left, top = max(int(low[0]), 0), max(int(low[1]), 0)
        right, bottom = min(int(high[0]), camera.width), min(int(high[1]), camera.height)
        if right > left and bottom > top:
            windows[tile] = (left, top, right, bottom)
    return windows


def _fit_tile(splats_folder: str, index: TiledFile, boxes: dict, tile: int, seen_by: list, params: OptimiseParams,
              values, scene, work: Path, staging: Path) -> TileFit:
    """One tile fitted on its block against its windows of the frames in ``seen_by`` ((frame
    number, camera, window) each), its kept splats written under ``staging``."""
    from gaussianfusion_core.splat.files import write_splats
    from gaussianfusion_core.splat.optimise import optimise

    name = TiledSplats.file_name(tile)
    frames = [_window_frame(work, number, camera, window) for number, camera, window in seen_by]
    block = _block(splats_folder, index, boxes, tile, [frame.camera for frame in frames])
    if not frames:
        kept, fitted = block, None
    else:
        fitted = optimise(block, frames, params, values, scene=scene)
        kept = fitted.splats.select(np.flatnonzero(index.grid.nearest_tile_of(fitted.splats.centres[:, :2]) == tile))
    if len(kept):
        write_splats(kept, staging / name)
        np.save(staging / TileFile(tile, name, 0, 0).numbers_path, (tile << 32) + np.arange(len(kept), dtype=np.int64))
    if fitted is None:
        return TileFit(tile, 0, 0, "unseen", 0.0, len(block), len(kept))
    return TileFit(tile, len(frames), fitted.steps, fitted.ended_by, fitted.seconds, len(block), len(kept))


def _block(splats_folder: str, index: TiledFile, boxes: dict, tile: int, cameras: list[Camera]):
    """A tile's splats and every splat ``cameras`` see, each once, in their point numbers' order."""
    own, _ = tile_splats(splats_folder, index, tile, tile_stamp(splats_folder, index, tile))
    chosen = {tile: np.arange(len(own))}
    for camera in cameras:
        for near, kept in visible_splats(splats_folder, index, camera, boxes, "alpha").items():
            chosen[near] = np.union1d(chosen[near], kept) if near in chosen else kept
    parts, numbers = [], []
    for near in sorted(chosen):
        splats, points = tile_splats(splats_folder, index, near, tile_stamp(splats_folder, index, near))
        parts.append(splats.select(chosen[near]))
        numbers.append(points[chosen[near]])
    return joined_splats(parts, np.concatenate(numbers))


def _window_frame(work: Path, number: int, camera: Camera, window: tuple[int, int, int, int]) -> PosedFrame:
    """A stored frame cut to a window, with its share of the frame's loss (``frames.WholeFrame``)."""
    left, top, right, bottom = window
    frame = np.load(work / f"frame_{number}.npy", mmap_mode="r")
    image = np.array(frame[top:bottom, left:right])
    positions = lambda width, height: max(width - SSIM_WINDOW + 1, 1) * max(height - SSIM_WINDOW + 1, 1)  # noqa: E731
    whole = WholeFrame(camera.width, camera.height,
                       float(np.isfinite(image).sum() / max(np.isfinite(frame).sum(), 1)),
                       positions(right - left, bottom - top) / positions(camera.width, camera.height))
    return PosedFrame(camera.cropped(left, top, right - left, bottom - top), image, camera.name, whole)
