"""Tiled splats seen straight down onto one north-up pixel grid, window by window, for flights
larger than memory (``render_orthomosaic``): each tile's window of the grid rendered from the
splats that can reach it, a GeoTIFF per window and a GDAL virtual mosaic over them
(``orthomosaic.vrt``: one layer in QGIS), never the whole image or all the splats in memory.

The grid covers the tiles' grid (``TileGrid``) at ``gsd`` CRS units a pixel, its corner the
grid's upper-left; a tile's window is the pixels whose columns and rows fall in its bounds (edges
rounded to whole pixels the same way for the two tiles beside an edge, so the windows partition
the grid). A window is rendered by ``rasterise.render`` through ``camera.grid_view`` of its
pixels (alpha compositing, each splat's DC colour: what the tiles' PLY files show), with every
splat that can reach it, in the order of their point numbers: the splats whose centres lie within
``reach`` of the window, gathered from the tiles that hold them. A splat draws only inside a
box of half-width ≤ 3 σ + 1 px, σ being the standard deviation of its footprint along x or y
(at most its largest scale, widened by the low-pass filter's √0.3 px), so with ``reach`` = 3 ×
(a tile's largest scale + 1 px) + 1 px every pixel of a window gets the splats, in the same order,
that a render of all of them onto the whole grid gives it: the same colour and coverage, up to
float32 rounding of the projection (each window's camera has its own offset).

Each window is written as a 4-band uint8 GeoTIFF (straight colour and coverage as alpha, 0
where no splat draws: no colour, not black), in the splats' CRS; a window no splat reaches is
not written.
"""

from __future__ import annotations

import json
from concurrent.futures import Executor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.atomic import atomic_folder
from gaussianfusion_core.io.las_tiles import TiledFile, load_tiled, tile_stamp, tiles_within_reach
from gaussianfusion_core.io.records import read_record
from gaussianfusion_core.progress import Progress
from gaussianfusion_core.splat.tiled import joined_splats, splat_boxes, tile_splats
from gaussianfusion_core.tiles import TileGrid, map_tiles

#: The record of an orthomosaic, and its virtual mosaic, in its folder.
ORTHOMOSAIC_INDEX, ORTHOMOSAIC_VRT = "orthomosaic.json", "orthomosaic.vrt"
#: A splat's box half-width in standard deviations (``rasterise.TRUNCATION``).
BOX_SIGMAS = 3.0


@dataclass(frozen=True)
class Orthomosaic:
    """A nadir render of tiled splats: the pixel size (``gsd``, CRS units), the grid's
    ``width`` × ``height`` pixels and its affine ``transform`` (a, b, c, d, e, f: rasterio's,
    pixel → CRS), the tiles whose windows were written, the pixels at least half covered
    (``covered``) and the splats' CRS."""

    gsd: float
    width: int
    height: int
    transform: tuple[float, ...]
    tiles: tuple[int, ...]
    covered: int
    crs: str | None

    @staticmethod
    def file_name(tile: int) -> str:
        return f"ortho_{tile}.tif"


def default_gsd(splats: TiledFile) -> float:
    """One pixel per splat on average: √(area of the splats' plan extent / splats), CRS units."""
    area = max((splats.high[0] - splats.low[0]) * (splats.high[1] - splats.low[1]), 1e-12)
    return float(np.sqrt(area / max(splats.points, 1)))


def render_orthomosaic(splats_folder: str | Path, folder: str | Path, gsd: float | None = None,
                       executor: Executor | None = None, progress: Progress | None = None) -> Orthomosaic:
    """The splats of ``splats_folder`` (``splat.tiled.splat_tiles``) rendered straight down onto
    a grid of ``gsd`` (default ``default_gsd``) window by window, here or on ``executor``:
    ``folder`` gets ``ortho_<tile>.tif`` per window a splat reaches, ``orthomosaic.vrt`` over them
    and ``orthomosaic.json``, written whole (an earlier one stays until then). ``progress`` hears
    stage ``tiles``."""
    splats_folder, folder = Path(splats_folder), Path(folder)
    index = load_tiled(splats_folder)
    if not index.tiles:
        raise InputError(splats_folder, "no tiles of splats to render")
    gsd = default_gsd(index) if gsd is None else float(gsd)
    if not gsd > 0:
        raise InputError(None, f"the pixel size must be positive, got {gsd}")
    largest = {tile: box.sigma for tile, box in splat_boxes(splats_folder, index, executor).items()}
    reaches = {tile: BOX_SIGMAS * (scale + gsd) + gsd for tile, scale in largest.items()}
    grid = index.grid
    reach_tiles = int(np.ceil(max(reaches.values()) / grid.size))
    windows = tiles_within_reach(_reaching(grid, reach_tiles), np.array(list(largest)))
    width, height = _edge(grid.shape[0] * grid.size, gsd), _edge(grid.shape[1] * grid.size, gsd)
    left, top = index.origin[0] + grid.corner[0], index.origin[1] + grid.corner[1] + grid.shape[1] * grid.size
    transform = (gsd, 0.0, left, 0.0, -gsd, top)
    with atomic_folder(folder) as staging:
        parts = map_tiles(render_window, [(str(splats_folder), index, tile, reaches, gsd, transform, height, staging)
                                          for tile in windows], executor, progress)
        written = tuple(tile for tile, part in zip(windows, parts) if part is not None)
        crs = next((part[1] for part in parts if part is not None), None)
        record = Orthomosaic(gsd, width, height, transform, written, int(sum(part[0] for part in parts if part)), crs)
        if written:
            _write_vrt(staging, record)
        (staging / ORTHOMOSAIC_INDEX).write_text(json.dumps(asdict(record), indent=1))
    return record


def _reaching(grid: TileGrid, tiles: int) -> TileGrid:
    """``grid`` with a halo of ``tiles`` tiles, for ``tiles_within_reach``."""
    return TileGrid(grid.size, tiles * grid.size, grid.corner, grid.shape)


def _edge(length: float, gsd: float) -> int:
    """The pixel edge at ``length`` (CRS units) from the grid's corner along a row or column."""
    return int(np.floor(length / gsd + 0.5))


def window_of(grid: TileGrid, tile: int, gsd: float, height: int) -> tuple[int, int, int, int]:
    """(column, row, width, height) of tile ``tile``'s pixels on the grid (rows from the top)."""
    column, row = tile % grid.shape[0], tile // grid.shape[0]
    x0, x1 = _edge(column * grid.size, gsd), _edge((column + 1) * grid.size, gsd)
    y0, y1 = _edge(row * grid.size, gsd), _edge((row + 1) * grid.size, gsd)
    return x0, height - y1, x1 - x0, y1 - y0


def render_window(splats_folder: str, index: TiledFile, tile: int, reaches: dict[int, float], gsd: float,
                  transform: tuple[float, ...], height: int, staging: Path):
    """One window rendered from the splats that can reach it and written as a GeoTIFF under
    ``staging``; its pixels at least half covered and the splats' CRS, or None when no splat
    reaches it."""
    from gaussianfusion_core.splat.camera import grid_view
    from gaussianfusion_core.splat.files import render_rgba
    from gaussianfusion_core.splat.rasterise import gaussians_from_splats, render

    column, row, columns, rows = window_of(index.grid, tile, gsd, height)
    if not columns or not rows:
        return None
    left, top = transform[2] + column * gsd, transform[5] - row * gsd
    low = np.array([left, top - rows * gsd])
    high = np.array([left + columns * gsd, top])
    origin = np.asarray(index.origin[:2])
    widest = max(reaches.values())
    parts = []
    for other in index.grid.tiles_meeting(low - widest - origin, high + widest - origin):
        reach = reaches.get(other)
        if reach is None:   # a tile without splats
            continue
        bounds = np.asarray(index.grid.bounds(other)) + np.tile(origin, 2)
        if bounds[0] - reach <= high[0] and bounds[2] + reach >= low[0] and bounds[1] - reach <= high[1] \
                and bounds[3] + reach >= low[1]:
            splats, numbers = tile_splats(splats_folder, index, other, tile_stamp(splats_folder, index, other))
            xy = splats.centres[:, :2] + splats.origin[:2]
            close = np.flatnonzero(((xy >= low - reach) & (xy <= high + reach)).all(axis=1))
            if len(close):
                parts.append((splats.select(close), numbers[close]))
    if not parts:
        return None
    splats = joined_splats([part[0] for part in parts], np.concatenate([part[1] for part in parts]))
    camera = grid_view((gsd, 0.0, left, 0.0, -gsd, top), columns, rows, splats.origin,
                       float(index.origin[2] + index.high[2]))
    out = render(gaussians_from_splats(splats, splats.colours()), camera)
    coverage = out.coverage.numpy()
    if not (coverage > 0).any():
        return None
    rgba = render_rgba(out.image.numpy(), coverage)
    _write_window(staging / Orthomosaic.file_name(tile), rgba, (gsd, 0.0, left, 0.0, -gsd, top), splats.crs)
    return int((coverage >= 0.5).sum()), splats.crs


def _write_window(path: Path, rgba: np.ndarray, transform: tuple[float, ...], crs: str | None) -> None:
    """A window's (H, W, 4) uint8 RGBA as a tiled, deflate-compressed GeoTIFF, alpha as its mask."""
    import rasterio
    from rasterio.enums import ColorInterp
    from rasterio.transform import Affine

    with rasterio.open(path, "w", driver="GTiff", width=rgba.shape[1], height=rgba.shape[0], count=4,
                       dtype="uint8", crs=crs, transform=Affine(*transform), compress="deflate",
                       photometric="RGB", alpha="YES") as raster:
        raster.write(np.moveaxis(rgba, 2, 0))
        raster.colorinterp = [ColorInterp.red, ColorInterp.green, ColorInterp.blue, ColorInterp.alpha]


def _write_vrt(staging: Path, record: Orthomosaic) -> None:
    """``orthomosaic.vrt`` over the windows' GeoTIFFs (gdalbuildvrt's layout, written by hand:
    each window a source of every band at its place on the grid)."""
    from xml.sax.saxutils import escape

    import rasterio

    srs = f"  <SRS>{escape(record.crs)}</SRS>\n" if record.crs else ""
    bands = []
    for band, colour in enumerate(("Red", "Green", "Blue", "Alpha"), 1):
        sources = []
        for tile in record.tiles:
            name = Orthomosaic.file_name(tile)
            with rasterio.open(staging / name) as raster:
                column = int(round((raster.transform.c - record.transform[2]) / record.gsd))
                row = int(round((record.transform[5] - raster.transform.f) / record.gsd))
                size = f'xSize="{raster.width}" ySize="{raster.height}"'
            sources.append(f'    <SimpleSource><SourceFilename relativeToVRT="1">{name}</SourceFilename>'
                           f'<SourceBand>{band}</SourceBand><SrcRect xOff="0" yOff="0" {size}/>'
                           f'<DstRect xOff="{column}" yOff="{row}" {size}/></SimpleSource>')
        bands.append(f'  <VRTRasterBand dataType="Byte" band="{band}">\n    <ColorInterp>{colour}</ColorInterp>\n'
                     + "\n".join(sources) + "\n  </VRTRasterBand>")
    transform = record.transform
    geo = ", ".join(repr(float(v)) for v in (transform[2], transform[0], transform[1], transform[5], transform[3],
                                             transform[4]))
    (staging / ORTHOMOSAIC_VRT).write_text(f'<VRTDataset rasterXSize="{record.width}" rasterYSize="{record.height}">\n'
                                           f"{srs}  <GeoTransform>{geo}</GeoTransform>\n" + "\n".join(bands)
                                           + "\n</VRTDataset>\n")


def orthomosaic_preview(folder: str | Path, record: Orthomosaic, longest: int = 1024) -> bytes:
    """The virtual mosaic read at most ``longest`` px on its longer side (GDAL's decimated read,
    window by window: never the whole grid at full size), as RGBA PNG bytes."""
    import rasterio

    from gaussianfusion_core.splat.files import png_bytes

    factor = max(record.width, record.height) / longest
    shape = (max(1, int(round(record.height / max(factor, 1)))), max(1, int(round(record.width / max(factor, 1)))))
    with rasterio.open(Path(folder) / ORTHOMOSAIC_VRT) as raster:
        rgba = raster.read(out_shape=(4, *shape))
    return png_bytes(np.moveaxis(rgba, 0, 2))


def load_orthomosaic(folder: str | Path) -> Orthomosaic:
    """The record ``render_orthomosaic`` wrote into ``folder``."""
    return read_record(Path(folder) / ORTHOMOSAIC_INDEX, Orthomosaic, "no orthomosaic record (run it first)")
