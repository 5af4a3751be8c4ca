"""Learned encoders tile by tile, for flights larger than memory: an encoder trained once on a
flight-level seeded sample of the tiled fused cloud (``train_on_tiles``), then every tile's points
embedded with it on tile + halo (``embed_learned_tiles``), into the tiled embedding that
``tiled_stages.cluster_tiles`` clusters.

Training. The inputs' moments (``training.input_columns``: colour, intensity, τ, normals) are
merged over every tile, so that every part of the flight standardises its inputs as the whole
does. The sample is whole tiles, at the cloud's own density (as the model will see it): tiles in
a seeded order until they hold ``sample_points``, their points in the file's order. A cloud with
fewer points is its own sample, so a flight that fits in memory trains the model that
``training.train`` trains on the whole cloud with those moments. The local tokenisation's scale
comes from the training's patches (farthest point sampling, ``tokenise``): its patches reach as
far as the ``PATCH_PERCENTILE``-th percentile of their radii, and its largest cubes are as wide,
so that a patch on sparse ground holds about as many points as the model was trained with (dense
ground splits the cubes), and the few widest — at the sample's tiles' edges, on a flight's
thinnest ground — do not set the halo a flight needs.

Embedding. Each tile with its halo — the fused points of the LiDAR tile + halo, gathered from
the fused tiles that hold them — is cut into patches by ``tokenise.local_tokens``, whose every
choice is made from the points near it, and embedded (``training.embed_points``); the tile's own
points are kept. They get what the whole flight cut by ``local_tokens`` gets, up to float
rounding (equal distances are ranked by point number), when the halo is at least the
tokenisation's reach (``tokenise.local_reach``: checked before any tile is read). The
learned columns are then standardised with moments merged over the tiles, as ``embed_cloud``
standardises a whole cloud's; ``hybrid_geometric`` puts the geometric descriptors, found on the
same tile + halo, beside them, scaled by ``learned_weight`` as there.

The whole-cloud encoders (``embed_cloud``) tokenise by farthest point sampling over the whole
cloud, which no tile can repeat; the tiled embedding is the same model under the local
tokenisation, so the two differ as two tokenisations of one cloud do.
"""

from __future__ import annotations

import functools
import json
from concurrent.futures import Executor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from gaussianfusion_core.cloud import PointCloud, concat
from gaussianfusion_core.encoders import get_encoder
from gaussianfusion_core.encoders.base import EncoderParams
from gaussianfusion_core.encoders.tokenise import local_reach, local_tokens
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.features import ColumnMoments, DescriptorFrame, DescriptorParams, descriptor_columns
from gaussianfusion_core.io.atomic import atomic_folder
from gaussianfusion_core.io.las_tiles import (
    INDEX_NAME,
    TiledFile,
    load_tiled,
    read_tile,
    tile_stamp,
    tiles_within_reach,
)
from gaussianfusion_core.progress import Progress
from gaussianfusion_core.tiled_stages import (
    TiledEmbedding,
    check_neighbourhoods,
    stage_columns,
    standardise_tiles,
)
from gaussianfusion_core.tiles import map_tiles

#: The record of a training on tiles, beside the weights.
TRAINING_RECORD = "tiled_training.json"
#: The percentile of the training's patch radii that the local tokenisation's patches reach (and
#: its largest cubes' edge).
PATCH_PERCENTILE = 90.0


@dataclass(frozen=True)
class TiledTraining:
    """What a training on tiles used besides the weights: the ``encoder``, the sample's ``tiles``
    and ``points``, the local tokenisation's ``cell`` and patch ``radius`` (CRS units), and the
    inputs' (group, name) with their moments over the flight (``count``, ``mean``, ``squares``:
    ``ColumnMoments``)."""

    encoder: str
    tiles: tuple[int, ...]
    points: int
    cell: float
    radius: float
    inputs: tuple[tuple[str, str], ...]
    count: tuple[float, ...]
    mean: tuple[float, ...]
    squares: tuple[float, ...]

    @property
    def reach(self) -> float:
        """The local tokenisation's reach (``tokenise.local_reach``), CRS units."""
        return local_reach(self.cell, self.radius)

    @property
    def moments(self) -> ColumnMoments | None:
        if not self.inputs:
            return None
        return ColumnMoments(np.array(self.count), np.array(self.mean), np.array(self.squares))

    def to_json(self) -> bytes:
        return json.dumps(asdict(self), indent=1).encode()

    @classmethod
    def from_json(cls, text: str | bytes) -> "TiledTraining":
        """The record ``to_json`` wrote; anything else is one line saying so."""
        try:
            data = json.loads(text)
            return cls(str(data["encoder"]), tuple(data["tiles"]), int(data["points"]), float(data["cell"]),
                       float(data["radius"]), tuple(tuple(key) for key in data["inputs"]),
                       *(tuple(map(float, data[key])) for key in ("count", "mean", "squares")))
        except (ValueError, KeyError, TypeError) as error:
            raise InputError(TRAINING_RECORD, f"not a record of a training on tiles ({error})") from None


def input_moments(fused_folder: str | Path, executor: Executor | None = None,
                  progress: Progress | None = None) -> tuple[tuple[tuple[str, str], ...], ColumnMoments | None]:
    """The encoders' input columns (``training.input_columns``) of a tiled fused cloud and their
    moments merged over its tiles (None when it has none)."""
    fused_folder = Path(fused_folder)
    fused = load_tiled(fused_folder)
    parts = map_tiles(_tile_input_moments, [(fused_folder, fused, entry.tile) for entry in fused.tiles if entry.interior],
                      executor, progress)
    names = parts[0][0] if parts else ()
    if not names:
        return (), None
    return names, functools.reduce(ColumnMoments.merged, (part for _, part in parts))


def _tile_input_moments(folder: Path, tiled: TiledFile, tile: int):
    from gaussianfusion_core.encoders.training import input_columns

    cloud, interior, _ = read_tile(folder, tiled, tile)
    columns = {key: np.asarray(values)[interior] for key, values in input_columns(cloud).items()}
    return tuple(columns), ColumnMoments.of(columns)


def training_tiles(tiled: TiledFile, points: int, seed: int) -> tuple[int, ...]:
    """The tiles of a flight-level seeded sample of about ``points`` points (in tile order): tiles
    in the seed's order until they hold that many, or every tile when the file holds no more."""
    entries = [entry for entry in tiled.tiles if entry.interior]
    if sum(entry.interior for entry in entries) <= points:
        return tuple(entry.tile for entry in entries)
    order = np.random.default_rng(seed).permutation(len(entries))
    held = np.cumsum([entries[i].interior for i in order])
    return tuple(sorted(entries[i].tile for i in order[: int(np.searchsorted(held, points)) + 1]))


def train_on_tiles(fused_folder: str | Path, encoder: str, params: EncoderParams, sample_points: int,
                   executor: Executor | None = None, progress: Progress | None = None):
    """``encoder`` trained on a flight-level seeded sample of the tiled fused cloud in
    ``fused_folder`` (see the module): the ``training.TrainedEncoder`` and its ``TiledTraining``."""
    from gaussianfusion_core.encoders import training

    spec = get_encoder(encoder)
    if not spec.learned:
        raise InputError(None, f"encoder {encoder!r} is not trained (tile it with tiled_stages.embed_tiles)")
    fused_folder = Path(fused_folder)
    fused = load_tiled(fused_folder)
    names, moments = input_moments(fused_folder, executor)
    tiles = training_tiles(fused, sample_points, params.seed)
    parts = [read_tile(fused_folder, fused, tile) for tile in tiles]
    numbers = np.concatenate([part.numbers[part.interior] for part in parts])
    cloud = concat([part.cloud.select(part.interior) for part in parts]).select(np.argsort(numbers, kind="stable"))
    tokens = training.tokens_for(cloud, params)
    trained = training.train(spec, params, cloud, tokens, progress, moments=moments)
    radius = float(np.percentile(np.linalg.norm(cloud.xyz[tokens.patches[:, -1]] - cloud.xyz[tokens.patches[:, 0]],
                                                axis=1), PATCH_PERCENTILE))
    record = TiledTraining(encoder, tiles, len(cloud), radius, radius, names,
                           *(tuple(np.asarray(values, dtype=float).tolist()) for values in
                             ((moments.count, moments.mean, moments.squares) if moments else ((), (), ()))))
    return trained, record


def embed_learned_tiles(lidar_tiles: str | Path, fused_folder: str | Path, folder: str | Path, weights: bytes,
                        training: TiledTraining, descriptors: DescriptorParams = DescriptorParams(),
                        executor: Executor | None = None, progress: Progress | None = None) -> TiledEmbedding:
    """The embedding of every point of the tiled fused cloud in ``fused_folder`` (made over the
    LiDAR tiles in ``lidar_tiles``) by the encoder whose safetensors ``weights`` a training on
    tiles gave with ``training`` (see the module), written per tile into ``folder`` with
    ``embedding.json`` as ``tiled_stages.embed_tiles`` writes it (an earlier ``folder`` stays until
    the new one is whole). ``progress`` hears stage ``tiles`` per pass."""
    spec = get_encoder(training.encoder)
    lidar_tiles, fused_folder, folder = Path(lidar_tiles), Path(fused_folder), Path(folder)
    lidar, fused = load_tiled(lidar_tiles), load_tiled(fused_folder)
    if lidar.grid.halo < training.reach:
        raise InputError(lidar_tiles / INDEX_NAME, f"the tiles' halo ({lidar.grid.halo:g}) is narrower than the "
                                                   f"reach of {spec.name}'s patches ({training.reach:.3g}: "
                                                   f"tokenise.local_reach): cut the file again with a wider halo")
    if spec.with_geometric and lidar.grid.halo < descriptors.ground_reach:
        raise InputError(lidar_tiles / INDEX_NAME, f"the tiles' halo ({lidar.grid.halo:g}) is narrower than the "
                                                   f"ground's reach ({descriptors.ground_reach:g}) that "
                                                   f"{spec.name}'s descriptors need: cut the file again with a wider halo")
    frame = DescriptorFrame.of_flight(lidar.low, lidar.high, lidar.mean, descriptors)
    with atomic_folder(folder) as staging:
        tiles = [entry.tile for entry in lidar.tiles if entry.interior]
        parts = map_tiles(learned_tile_columns, [(lidar_tiles, lidar, fused_folder, fused, tile, weights, training,
                                                  descriptors, frame, staging) for tile in tiles], executor, progress)
        learned_weight = {spec.name: float(_trained(spec.name, weights).params.learned_weight)} \
            if spec.with_geometric else None
        return standardise_tiles(staging, spec.name, tiles, parts, lidar.points, learned_weight, executor, progress)


def learned_tile_columns(lidar_tiles: Path, lidar: TiledFile, fused_folder: Path, fused: TiledFile, tile: int,
                         weights: bytes, training: TiledTraining, descriptors: DescriptorParams,
                         frame: DescriptorFrame, staging: Path):
    """Pass one for one tile: its own points' learned features (and, for an encoder with the
    geometric descriptors beside, those columns), computed on tile + halo and saved under
    ``staging`` (``tiled_stages.stage_columns``)."""
    from gaussianfusion_core.encoders import training as encoder_training

    trained = _trained(training.encoder, weights)
    cloud, interior, numbers = fused_around(lidar_tiles, lidar, fused_folder, fused, tile)
    own = np.flatnonzero(interior)
    params = trained.params
    tokens = local_tokens(cloud.xyz, numbers, params.patch_points, params.groups, params.group_points, training.cell,
                          training.radius, needed=own)
    own_values = encoder_training.embed_points(trained, cloud, tokens, moments=training.moments, at=own)   # float32
    name = training.encoder
    names = tuple((name, f"{name}_{i}") for i in range(own_values.shape[1]))
    if trained.spec.with_geometric:
        geometric, reach = descriptor_columns(cloud, "geometric", descriptors, frame)
        check_neighbourhoods(cloud.xyz[own], reach[own], lidar, tile, max(descriptors.scales))
        names += tuple(geometric)
        own_values = np.column_stack([own_values, *(np.asarray(column, dtype=np.float64)[own]
                                                    for column in geometric.values())])
    return stage_columns(staging, tile, names, own_values, numbers[own])


def fused_around(lidar_tiles: Path, lidar: TiledFile, fused_folder: Path, fused: TiledFile, tile: int):
    """The fused points of LiDAR tile ``tile`` and its halo, gathered from the fused tiles that
    hold them (a tiled fused cloud has no halos), in the order of their numbers: the cloud,
    which of them are the tile's own, and their numbers in the LiDAR file."""
    entry = next((entry for entry in lidar.tiles if entry.tile == tile), None)
    if entry is None:
        raise InputError(lidar_tiles / INDEX_NAME, f"tile {tile} holds no points")
    wanted = np.sort(np.load(lidar_tiles / entry.numbers_path))
    held = {entry.tile for entry in fused.tiles if entry.interior}
    parts = [_own_points(str(fused_folder), fused, near, tile_stamp(fused_folder, fused, near))
             for near in tiles_within_reach(lidar.grid, np.array([tile])) if near in held]
    numbers = np.concatenate([numbers for _, numbers in parts])
    keep = np.flatnonzero(np.isin(numbers, wanted))
    if len(keep) != len(wanted):
        raise InputError(fused_folder / INDEX_NAME, f"holds {len(keep)} of the {len(wanted)} points of LiDAR tile "
                                                    f"{tile} and its halo (a fused cloud of other tiles)")
    order = keep[np.argsort(numbers[keep], kind="stable")]
    cloud = concat([cloud for cloud, _ in parts]).select(order)
    return cloud, lidar.grid.tile_of(cloud.xyz[:, :2]) == tile, numbers[order]


@functools.lru_cache(maxsize=9)
def _own_points(folder: str, tiled: TiledFile, tile: int, stamp: tuple[int, int, int]) -> tuple[PointCloud, np.ndarray]:
    """A halo-less tile's points and their numbers. The last nine are kept in each process (keyed
    by the file's ``stamp`` too): a LiDAR tile's halo reaches nine, six of which the next tile in
    its row reads again."""
    cloud, _, numbers = read_tile(folder, tiled, tile)
    return cloud, numbers


@functools.lru_cache(maxsize=2)
def _trained(encoder: str, weights: bytes):
    """The model of ``weights``, loaded once per process."""
    from gaussianfusion_core.encoders import training

    return training.load(get_encoder(encoder), weights)
