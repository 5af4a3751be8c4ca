"""Point-local stages tile by tile over a tiled file (``io.las_tiles``): each tile read with its
halo, worked on in memory, and only its own points kept; what must be flight-wide comes from
the index (the descriptors' frame: the points' mean, the ground's grid) or from a pass
over every tile (the standardisation's moments, merged). Products are written per tile with an
index, in a folder made whole under a temporary name and then renamed.

Descriptors (``embed_tiles``): pass one computes each tile's descriptor columns on tile + halo
(``features.descriptor_columns`` in the flight's ``DescriptorFrame``: its points' mean from the
index, the ground's grid from their exact bounds) and keeps its own points'
columns and their moments; pass two standardises every tile with the merged moments. A tile's
points get the whole flight's descriptors when the halo holds every point their neighbourhoods
use: the ground's reach (``DescriptorParams.ground_reach``, checked before any work) and each
point's k nearest neighbours (checked per tile: a point whose k-th neighbour lies farther than
the halo's edge fails the stage, naming the tile and the halo it needs).

Clusters (``cluster_tiles``, over a tiled embedding): the clusterer is fitted once, on the same
seeded sample of point numbers as a whole cloud's (``cluster.fitting_sample``, gathered from the
tiles); every tile's points are then labelled on their own (``NearestReference``), the spatial
vote of each tile's points reads its halo's labels from the tiles they belong to (checked like the
descriptors: a point whose k-th spatial neighbour lies past the halo's edge fails the stage), and
the labels are renumbered by the flight's cluster sizes (``cluster.size_ranks``); the scores
against the tiles' classes add up each tile's (cluster, class) counts (``cluster.Contingency``),
so they are the whole flight's exactly. Without PCA
(embeddings no wider than ``reduce_dims``) every point gets the whole cloud's label but where its
k nearest spatial neighbours tie; with it, the fitted sample is projected on its own, which can
move float32 rounding. The other seeds of a table's row are fitted alike and label and vote every
tile in the same passes; only their pairs' counts (``Contingency.between``) are kept, whose ARI
(``cluster.tables_agreement``) is the whole flight's between the seeds' labelings.

Preparation (``prepare_tiles``): each point's statistical-outlier distance (the mean distance to
its k nearest neighbours) and its PCA normal (``prep.local_shape``) on tile + halo, with the
neighbourhoods checked against the halo as above; the outlier threshold (μ + multiplier·σ of
those distances over the flight, ``prep.statistical_outliers``' rule) from moments merged over
the tiles.

Fusion (``fuse_tiles``): ``integrate.fuse`` of the LiDAR with the flight's second clouds (placed
on the tile by ``tiled_transfer``: their registration made once on flight-level samples) and its
raster inputs, each tile's own points sampled from the window of each raster around them (the
values the whole raster gives) and their normals found on tile + halo; the product is itself a tiled file without halos,
a LAZ per tile, with a virtual point cloud over them (``io.vpc``) and the tiles as one COPC file
(``io.copc``) for QGIS and PDAL. A fusion
without the LiDAR (RGB-T) is made the same way on its reference cloud's own tiles, each moved into
the LiDAR's frame (``tiled_transfer.MovedReference``). The
clusterings' labels join it tile by tile (``label_tiles``): one LAZ per tile with every label.

Voxel downsampling (``downsample_tiles``): ``prep.voxel_downsample`` tile by tile, each voxel
made by the tile that owns its first point, from tile + halo (a halo of one voxel holds all of
its points).

A seeded sample of a tiled file's points, with their clusters (``tiled_sample``: point numbers
drawn over the whole file, so every tiling gives the same sample), is what a plan view of a flight
too large for memory shows.

Tiles run here or on any ``concurrent.futures.Executor`` (``tiles.map_tiles``: Dask distributed's
``Client.get_executor()`` from ``gaussianfusion_assets.resources.TileWorkers``); their files
must then be on a filesystem every worker reads.
"""

from __future__ import annotations

import functools
import json
from concurrent.futures import Executor
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from gaussianfusion_core.cloud import PointCloud, concat
from gaussianfusion_core.cluster import (
    CLUSTERERS,
    IGNORED_CLASSES,
    ClusterParams,
    Contingency,
    NearestReference,
    contingency_metrics,
    fitting_sample,
    reduction,
    size_ranks,
    spatial_vote,
    tables_agreement,
)
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.features import (
    DESCRIPTORS,
    ColumnMoments,
    DescriptorFrame,
    DescriptorParams,
    descriptor_columns,
    standardised,
)
from gaussianfusion_core.io.atomic import atomic_folder
from gaussianfusion_core.io.copc import write_copc
from gaussianfusion_core.io.las import write_las
from gaussianfusion_core.io.las_tiles import INDEX_NAME, TileFile, TiledFile, load_tiled, read_tile, tiled_crs
from gaussianfusion_core.io.records import jsonable, read_record
from gaussianfusion_core.io.vpc import write_vpc
from gaussianfusion_core.prep import PreparationParams, check_cloud, check_voxel, local_shape, voxel_centroids
from gaussianfusion_core.progress import Progress
from gaussianfusion_core.tiles import map_tiles
from gaussianfusion_core.transfer import raster_window

if TYPE_CHECKING:   # integrate's imports (registration, comparison, splats: torch) are for the fusion's tiles only
    from gaussianfusion_core.integrate import RasterSource
    from gaussianfusion_core.tiled_transfer import MovedReference, PlacedCloud

#: The index of a tiled embedding, in its folder.
EMBEDDING_INDEX = "embedding.json"
#: The column of each tile's Parquet that numbers its points in the source file.
POINT_COLUMN = "point"
#: The index of a tiled clustering, in its folder; each tile's labels' column.
CLUSTERING_INDEX, CLUSTER_COLUMN = "clustering.json", "cluster"
#: The index of a tiled preparation, in its folder.
PREPARATION_INDEX = "preparation.json"


@dataclass(frozen=True)
class TiledEmbedding:
    """A per-tile embedding: ``encoder``, its columns' ``names`` and ``groups`` (F,), the tiles
    (``embedding_<tile>.parquet``: one row per point of the tile's own, ``POINT_COLUMN`` its
    number in the source, then the F standardised float32 columns) and the points in all."""

    encoder: str
    names: tuple[str, ...]
    groups: tuple[str, ...]
    tiles: tuple[int, ...]
    points: int

    @staticmethod
    def file_name(tile: int) -> str:
        return f"embedding_{tile}.parquet"


def embed_tiles(tiles_folder: str | Path, folder: str | Path, encoder: str,
                params: DescriptorParams = DescriptorParams(), executor: Executor | None = None,
                progress: Progress | None = None) -> TiledEmbedding:
    """The ``encoder`` (``raw`` or ``geometric``) embedding of every point of the tiled file in
    ``tiles_folder``, written per tile into ``folder`` with ``embedding.json`` (an earlier
    ``folder`` stays until the new one is whole). ``progress`` hears stage ``tiles`` per pass."""
    if encoder not in DESCRIPTORS:
        raise InputError(None, f"encoder {encoder!r} is not a descriptor (use {', '.join(DESCRIPTORS)}; a learned "
                               "encoder embeds a tiled fused cloud: tiled_encoders.embed_learned_tiles)")
    tiles_folder, folder = Path(tiles_folder), Path(folder)
    tiled = load_tiled(tiles_folder)
    if encoder == "geometric" and tiled.grid.halo < params.ground_reach:
        raise InputError(tiles_folder / INDEX_NAME, f"the tiles' halo ({tiled.grid.halo:g}) is narrower than the "
                                                    f"ground's reach ({params.ground_reach:g}: ground_window + one "
                                                    "ground_cell): cut the file again with a wider halo")
    frame = DescriptorFrame.of_flight(tiled.low, tiled.high, tiled.mean, params)
    with atomic_folder(folder) as staging:
        tiles = [entry.tile for entry in tiled.tiles if entry.interior]
        parts = map_tiles(tile_columns, [(tiles_folder, tiled, tile, encoder, params, frame, staging) for tile in tiles],
                          executor, progress)
        return standardise_tiles(staging, encoder, tiles, parts, tiled.points, executor=executor, progress=progress)


def standardise_tiles(staging: Path, encoder: str, tiles: Sequence[int], parts: Sequence[tuple], points: int,
                      weights: dict[str, float] | None = None, executor: Executor | None = None,
                      progress: Progress | None = None) -> TiledEmbedding:
    """Pass two of a tiled embedding under ``staging``: every tile's columns (pass one's
    ``columns_<tile>.npy`` and ``points_<tile>.npy``, and its part: the columns' (group, name) and
    their moments) standardised with the moments merged over the tiles, each group of ``weights``
    scaled by its weight, and the index written."""
    names = parts[0][0] if parts else ()
    moments = functools.reduce(ColumnMoments.merged, (part for _, part in parts)) if parts else None
    map_tiles(standardise_tile, [(staging, tile, names, moments, weights) for tile in tiles], executor, progress)
    embedding = TiledEmbedding(encoder, tuple(name for _, name in names), tuple(group for group, _ in names),
                               tuple(tiles), points)
    (staging / EMBEDDING_INDEX).write_text(json.dumps(asdict(embedding), indent=1))
    return embedding


def tile_columns(tiles_folder: Path, tiled: TiledFile, tile: int, encoder: str, params: DescriptorParams,
                 frame: DescriptorFrame, staging: Path) -> tuple[tuple[tuple[str, str], ...], ColumnMoments]:
    """Pass one for one tile: its own points' descriptor columns (computed on tile + halo) saved
    under ``staging`` with their numbers; returns the columns' (group, name) and moments."""
    cloud, interior, numbers = read_tile(tiles_folder, tiled, tile)
    columns, reach = descriptor_columns(cloud, encoder, params, frame)
    if reach is not None:
        check_neighbourhoods(cloud.xyz[interior], reach[interior], tiled, tile, max(params.scales))
    own = np.column_stack([np.asarray(values, dtype=np.float64)[interior] for values in columns.values()])
    return stage_columns(staging, tile, tuple(columns), own, numbers[interior])


def stage_columns(staging: Path, tile: int, names: tuple[tuple[str, str], ...], own: np.ndarray,
                  numbers: np.ndarray) -> tuple[tuple[tuple[str, str], ...], ColumnMoments]:
    """Pass one's product for one tile: its own points' columns (``names``: (group, name) of each
    column of ``own`` (n, F), float64, or float32 where they come so) and their numbers saved
    under ``staging``; returns the names and the columns' moments."""
    np.save(staging / f"columns_{tile}.npy", own)
    np.save(staging / f"points_{tile}.npy", numbers)
    return names, ColumnMoments.of({key: own[:, column] for column, key in enumerate(names)})


def standardise_tile(staging: Path, tile: int, names: tuple[tuple[str, str], ...], moments: ColumnMoments,
                     weights: dict[str, float] | None = None) -> None:
    """Pass two for one tile: its columns standardised with the flight's moments (each group of
    ``weights`` scaled by its weight), as Parquet."""
    import pandas as pd

    values = np.load(staging / f"columns_{tile}.npy")
    embedding = standardised({key: values[:, column] for column, key in enumerate(names)}, moments)
    scale = np.array([(weights or {}).get(group, 1.0) for group, _ in names], dtype=np.float32)
    table = pd.DataFrame(embedding.values * scale, columns=list(embedding.names))
    table.insert(0, POINT_COLUMN, np.load(staging / f"points_{tile}.npy"))
    table.to_parquet(staging / TiledEmbedding.file_name(tile), index=False)
    (staging / f"columns_{tile}.npy").unlink()
    (staging / f"points_{tile}.npy").unlink()


def load_tiled_embedding(folder: str | Path):
    """A tiled embedding read whole (for files that fit in memory, and tests): its index and
    (N, 1 + F) DataFrame of every tile's rows in source order."""
    folder = Path(folder)
    embedding = _tiled_embedding_index(folder)
    return embedding, _tiles_table(folder, embedding)


def beyond_halo(own: np.ndarray, reach: np.ndarray, tiled: TiledFile, tile: int,
                extent: tuple[Sequence[float], Sequence[float]] | None = None) -> np.ndarray:
    """Which points of the tile's own (``own`` (n, 3)) have their neighbourhood of the tile + halo
    (its farthest at ``reach`` (n,), in 3D) reach past the edge of the halo where the flight goes
    on past it: a point beyond that edge could be nearer (it is at least its plan distance away),
    so their neighbourhood may hold points the tile lacks. ``extent`` (low, high): where the
    searched points go (default: the tiled file's own, ``tiled.low`` and ``tiled.high``). (n,) bool."""
    xmin, ymin, xmax, ymax = tiled.grid.bounds(tile)
    halo = tiled.grid.halo
    low, high = extent or (tiled.low, tiled.high)
    # the room to the halo's edge on each side where the flight's points go on past it
    room = np.full(len(own), np.inf)
    for side, distance in ((low[0] < xmin - halo, own[:, 0] - (xmin - halo)),
                           (high[0] > xmax + halo, (xmax + halo) - own[:, 0]),
                           (low[1] < ymin - halo, own[:, 1] - (ymin - halo)),
                           (high[1] > ymax + halo, (ymax + halo) - own[:, 1])):
        if side:
            room = np.minimum(room, distance)
    return reach > room


def check_neighbourhoods(own: np.ndarray, reach: np.ndarray, tiled: TiledFile, tile: int, k: int,
                         extent: tuple[Sequence[float], Sequence[float]] | None = None,
                         what: str = "nearest neighbours") -> None:
    """Fail when a point of the tile's own has its k-th nearest neighbour of the tile + halo
    farther than the edge of the halo (``beyond_halo``)."""
    short = beyond_halo(own, reach, tiled, tile, extent)
    if short.any():
        raise InputError(None, f"tile {tile}: {int(short.sum())} points have their {k} {what} "
                               f"farther than the halo reaches (up to {float(reach[short].max()):.2f} away; "
                               f"halo {tiled.grid.halo:g}): cut the file again with a wider halo")


#: The seeded sample whose median nearest-neighbour distance is a tiled file's spacing
#: (``register.estimate_spacing``'s points and seed).
SPACING_SAMPLE, SPACING_SEED = 20_000, 0


def spacing_probes(tiled: TiledFile, sample: int = SPACING_SAMPLE, seed: int = SPACING_SEED) -> np.ndarray | None:
    """The numbers (sorted) of the points ``register.estimate_spacing`` probes in the whole file
    (``PointCloud.subsample``'s); None when it probes every point."""
    if sample >= tiled.points:
        return None
    return np.sort(np.random.default_rng(seed).choice(tiled.points, size=sample, replace=False))


def nearest_other_distances(cloud: PointCloud, probes: np.ndarray, tiled: TiledFile, tile: int) -> np.ndarray:
    """The distance (3D) from each of the tile's own points ``probes`` (indices into ``cloud``, the
    tile + halo) to its nearest other point there; inf where that point may lie beyond the halo
    (``beyond_halo``: its distance is then at least its room to the halo's edge, at least the halo). (n,)"""
    from scipy.spatial import cKDTree

    if len(cloud) < 2:
        return np.full(len(probes), np.inf)
    distances = cKDTree(cloud.xyz).query(cloud.xyz[probes], k=2, workers=-1)[0][:, 1]
    return np.where(beyond_halo(cloud.xyz[probes], distances, tiled, tile), np.inf, distances)


def spacing_median(distances: np.ndarray, tiled: TiledFile, folder: str | Path) -> float:
    """The median of the probes' ``nearest_other_distances``: the whole file's, exactly, when it is
    below the halo, since a distance known only to be at least the halo (inf) lies above it then
    either way; otherwise one line naming the tiles' index (stray points alone, as a
    reconstruction's, need no wider halo)."""
    if not len(distances):
        raise InputError(Path(folder) / INDEX_NAME, "too few points to measure the spacing")
    median = float(np.median(distances))
    if np.isinf(distances).any() and not median < tiled.grid.halo:
        raise InputError(Path(folder) / INDEX_NAME, f"half the points probed for the spacing may have their nearest "
                                                    f"neighbour beyond the halo ({tiled.grid.halo:g}): cut the file "
                                                    "again with a wider halo")
    return median


@dataclass(frozen=True)
class TiledClustering:
    """A per-tile clustering: ``method``, its ``params`` (the ``ClusterParams`` as a dict), what the
    clusterer ``chosen`` (K, eps, …), the tiles (``clusters_<tile>.parquet``: ``POINT_COLUMN`` and
    ``CLUSTER_COLUMN``, int32, −1 noise, one row per point of the tile's own), the points in all,
    the ``clusters``, the ``noise_percent`` and ``scores`` against the tiles' ASPRS classes
    (``cluster.external_metrics``' ARI, NMI, OA, mIoU; None without a classification) and the
    ``seed_agreement`` of the other seeds it was run with (``ari_seed_<a>_<b>`` → ARI; None when
    run with its own seed alone)."""

    method: str
    params: dict
    chosen: dict
    tiles: tuple[int, ...]
    points: int
    clusters: int
    noise_percent: float
    scores: dict | None = None
    seed_agreement: dict | None = None

    @staticmethod
    def file_name(tile: int) -> str:
        return f"clusters_{tile}.parquet"


def cluster_tiles(tiles_folder: str | Path, embedding_folder: str | Path, folder: str | Path,
                  params: ClusterParams = ClusterParams(), executor: Executor | None = None,
                  progress: Progress | None = None, ignore: tuple[int, ...] = IGNORED_CLASSES,
                  other_seeds: Sequence[int] = ()) -> TiledClustering:
    """Cluster every point of a tiled embedding (``embed_tiles``' ``embedding_folder`` of the tiled
    file in ``tiles_folder``) with ``params``, written per tile into ``folder`` with
    ``clustering.json`` (an earlier ``folder`` stays until the new one is whole), scored against
    the tiles' classes but those of ``ignore`` (each tile's (cluster, class) counts, added up).
    With ``other_seeds``, the same clusterer is also fitted with each of them and every tile
    labelled and voted by each in the same passes: their labels are not kept, only the ARI
    between every two seeds (``seed_agreement``, as ``cluster.clustering_row`` has it).
    ``progress`` hears stage ``tiles`` per pass."""
    tiles_folder, embedding_folder, folder = Path(tiles_folder), Path(embedding_folder), Path(folder)
    tiled = load_tiled(tiles_folder)
    embedding = _tiled_embedding_index(embedding_folder)
    if embedding.points != tiled.points:
        raise InputError(embedding_folder / EMBEDDING_INDEX, f"an embedding of {embedding.points} points for a "
                                                             f"tiled file of {tiled.points}")
    runs = [params, *(replace(params, seed=int(seed)) for seed in dict.fromkeys(other_seeds) if seed != params.seed)]
    generators = [np.random.default_rng(run.seed) for run in runs]
    samples = [fitting_sample(embedding.points, run, rng) for run, rng in zip(runs, generators)]
    wanted = functools.reduce(np.union1d, samples)
    parts = map_tiles(sample_rows, [(embedding_folder, tile, embedding.names, wanted) for tile in embedding.tiles],
                      executor, progress)
    numbers = np.concatenate([part[0] for part in parts])
    rows = np.concatenate([part[1] for part in parts])[np.argsort(numbers, kind="stable")]
    choices = [{"sample_points": int(len(sample))} for sample in samples]
    models = [fitted_clusterer(rows[np.searchsorted(wanted, sample)], run, rng, chosen)
              for run, rng, sample, chosen in zip(runs, generators, samples, choices)]
    chosen = choices[0]
    with atomic_folder(folder) as staging:
        map_tiles(assign_tile, [(embedding_folder, tile, embedding.names, models, staging)
                                for tile in embedding.tiles], executor, progress)
        vote = params.regularise_k if params.regularise_k > 1 and "note" not in chosen else 0
        votes = map_tiles(vote_tile, [(tiles_folder, tiled, tile, vote, staging, ignore, len(runs))
                                      for tile in embedding.tiles], executor, progress)
        counted = [np.unique(np.load(_labels_path(staging, tile)), return_counts=True) for tile in embedding.tiles]
        codes = np.unique(np.concatenate([codes for codes, _ in counted]))
        counts = np.zeros(len(codes), dtype=np.int64)
        for tile_codes, tile_counts in counted:
            np.add.at(counts, np.searchsorted(codes, tile_codes), tile_counts)
        clustered = codes >= 0
        ranks = size_ranks(codes[clustered], counts[clustered])
        map_tiles(write_tile_labels, [(staging, tile, codes[clustered], ranks, len(runs)) for tile in embedding.tiles],
                  executor, progress)
        scored = [table for table, _ in votes if table is not None and table.counts.sum()]
        scores = contingency_metrics(functools.reduce(Contingency.merged, scored)) if scored else None
        agreement = tables_agreement({(runs[a].seed, runs[b].seed): functools.reduce(
            Contingency.merged, [tables[(a, b)] for _, tables in votes]) for a, b in (votes[0][1] if votes else ())})
        result = TiledClustering(params.method, jsonable(asdict(params)), jsonable(chosen), embedding.tiles,
                                 embedding.points, int(clustered.sum()),
                                 float(100 * counts[~clustered].sum() / max(embedding.points, 1)), jsonable(scores),
                                 agreement or None)
        (staging / CLUSTERING_INDEX).write_text(json.dumps(asdict(result), indent=1))
    return result


def fitted_clusterer(fitted: np.ndarray, params: ClusterParams, rng: np.random.Generator,
                     chosen: dict) -> tuple[object | None, NearestReference]:
    """The PCA (None without one) and the labelling of ``params``' clusterer fitted on the sample's
    rows ``fitted`` (S, F) with ``rng`` (after its sample's draw), what it chose noted in ``chosen``;
    constant features: every point in one cluster."""
    if np.ptp(fitted, axis=0).max() == 0:
        chosen["note"] = "constant features: every point in one cluster"
        return None, NearestReference(fitted[:1], np.zeros(1, dtype=np.int32))
    pca = reduction(fitted, params.reduce_dims, params.seed, chosen)
    fitted = fitted if pca is None else pca.transform(fitted).astype(np.float32)
    return pca, CLUSTERERS[params.method].fit(fitted, params, rng, chosen)


def sample_rows(embedding_folder: Path, tile: int, names: tuple[str, ...],
                sample: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rows of one tile's embedding whose point numbers are in ``sample`` (sorted): their
    numbers (n,) and float32 values (n, F)."""
    import pandas as pd

    table = pd.read_parquet(embedding_folder / TiledEmbedding.file_name(tile))
    points = table[POINT_COLUMN].to_numpy()
    chosen = in_sorted(points, sample)
    return points[chosen], table[list(names)].to_numpy(np.float32)[chosen]


def assign_tile(embedding_folder: Path, tile: int, names: tuple[str, ...],
                models: Sequence[tuple[object | None, NearestReference]], staging: Path) -> None:
    """One tile's points labelled by each fitted clusterer of ``models`` (its PCA, None without
    one, and its labelling), saved under ``staging`` (``_assigned_path``) with their point
    numbers, in the embedding's row order."""
    import pandas as pd

    table = pd.read_parquet(embedding_folder / TiledEmbedding.file_name(tile))
    features = table[list(names)].to_numpy(np.float32)
    for run, (pca, assign) in enumerate(models):
        projected = features if pca is None else pca.transform(features).astype(np.float32)
        np.save(_assigned_path(staging, tile, run), assign(projected))
    np.save(staging / f"points_{tile}.npy", table[POINT_COLUMN].to_numpy())


def vote_tile(tiles_folder: Path, tiled: TiledFile, tile: int, k: int, staging: Path,
              ignore: tuple[int, ...] = IGNORED_CLASSES,
              runs: int = 1) -> tuple[Contingency | None, dict[tuple[int, int], Contingency]]:
    """One tile's spatial vote (``cluster.spatial_vote`` over its k nearest neighbours in tile +
    halo, the halo's labels read from the tiles that own them; k = 0: none) for each of the
    ``runs`` clusterers' labels, the first run's replaced by the voted; returns its own points'
    (cluster, class) counts of the first run (None without a classification) and, for every two
    runs (a, b), a < b, their labels' counts (``Contingency.between``). The counts are of the
    labels before the flight-wide renumbering, which no score depends on."""
    from itertools import combinations

    from scipy.spatial import cKDTree

    cloud, interior, numbers = read_tile(tiles_folder, tiled, tile)
    labels = np.full((runs, len(cloud)), -1, dtype=np.int32)
    labels[:, interior] = _labels_of(staging, tile, numbers[interior], runs)
    if k:
        owners = tiled.grid.tile_of(cloud.xyz[:, :2])
        for owner in np.unique(owners[~interior]):
            held = owners == owner
            labels[:, held] = _labels_of(staging, int(owner), numbers[held], runs)
        k = min(k, len(cloud))
        distance, neighbours = cKDTree(cloud.xyz).query(cloud.xyz, k=k, workers=-1)
        neighbours, distance = neighbours.reshape(len(cloud), k).astype(np.int32), distance.reshape(len(cloud), k)
        check_neighbourhoods(cloud.xyz[interior], distance[interior, -1], tiled, tile, k)
        voted = np.stack([spatial_vote(cloud.xyz, run_labels, k, neighbours)[interior] for run_labels in labels])
        np.save(staging / f"voted_{tile}.npy", voted[0])
    else:
        voted = labels[:, interior]
    classes = cloud.attrs.get("classification")
    table = None if classes is None else Contingency.of(voted[0], np.asarray(classes)[interior], ignore)
    return table, {(a, b): Contingency.between(voted[a], voted[b]) for a, b in combinations(range(runs), 2)}


def write_tile_labels(staging: Path, tile: int, codes: np.ndarray, ranks: np.ndarray, runs: int = 1) -> None:
    """One tile's final labels (renumbered: ``codes`` → ``ranks``, noise −1) as Parquet with its
    point numbers; its working files (those of all ``runs``) removed."""
    import pandas as pd

    labels = np.load(_labels_path(staging, tile))
    final = np.full(len(labels), -1, dtype=np.int32)
    kept = labels >= 0
    final[kept] = ranks[np.searchsorted(codes, labels[kept])]
    pd.DataFrame({POINT_COLUMN: np.load(staging / f"points_{tile}.npy"), CLUSTER_COLUMN: final}).to_parquet(
        staging / TiledClustering.file_name(tile), index=False)
    for path in (*(_assigned_path(staging, tile, run) for run in range(runs)),
                 staging / f"points_{tile}.npy", staging / f"voted_{tile}.npy"):
        path.unlink(missing_ok=True)


def load_tiled_clustering(folder: str | Path):
    """A tiled clustering read whole (for files that fit in memory, and tests): its index and the
    (N, 2) DataFrame of every point's number and cluster, in source order."""
    folder = Path(folder)
    clustering = read_record(folder / CLUSTERING_INDEX, TiledClustering,
                             "no tiled clustering index (run cluster_tiles first)")
    return clustering, _tiles_table(folder, clustering)


def _assigned_path(staging: Path, tile: int, run: int = 0) -> Path:
    """Where ``assign_tile`` saves a tile's labels by run ``run``'s clusterer (0: the product's)."""
    return staging / (f"labels_{tile}.npy" if run == 0 else f"labels_{tile}_run_{run}.npy")


def _labels_path(staging: Path, tile: int) -> Path:
    """A tile's labels as they stand: voted when the vote ran, else as assigned."""
    voted = staging / f"voted_{tile}.npy"
    return voted if voted.is_file() else _assigned_path(staging, tile)


def _labels_of(staging: Path, tile: int, numbers: np.ndarray, runs: int = 1) -> np.ndarray:
    """The labels ``assign_tile`` saved for tile ``tile`` by each of the first ``runs`` runs, of the
    points numbered ``numbers``: (runs, n)."""
    points = np.load(staging / f"points_{tile}.npy")
    order = np.argsort(points)
    rows = order[np.searchsorted(points, numbers, sorter=order)]
    return np.stack([np.load(_assigned_path(staging, tile, run))[rows] for run in range(runs)])


def _tiled_embedding_index(folder: Path) -> TiledEmbedding:
    return read_record(folder / EMBEDDING_INDEX, TiledEmbedding, "no tiled embedding index (run embed_tiles first)")


def _tiles_table(folder: Path, index):
    """Every tile's Parquet of a tiled product (``index``: its record, with ``tiles`` and
    ``file_name``) in one DataFrame, in source order."""
    import pandas as pd

    table = pd.concat([pd.read_parquet(folder / index.file_name(tile)) for tile in index.tiles])
    return table.sort_values(POINT_COLUMN, kind="stable").reset_index(drop=True)


@dataclass(frozen=True)
class TiledPreparation:
    """A per-tile preparation: its settings (``PreparationParams``' ``normals_k``, ``outlier_k``,
    ``multiplier``, and ``towards``), the flight's outlier ``threshold`` (mean neighbour distance, CRS units), the
    tiles (``prepared_<tile>.parquet``: ``POINT_COLUMN``, ``outlier`` bool, ``normal_x/y/z``
    float32, one row per point of the tile's own), the points and the ``outliers`` in all."""

    normals_k: int
    outlier_k: int
    multiplier: float
    towards: tuple[float, float, float] | None
    threshold: float
    tiles: tuple[int, ...]
    points: int
    outliers: int

    @staticmethod
    def file_name(tile: int) -> str:
        return f"prepared_{tile}.parquet"


def prepare_tiles(tiles_folder: str | Path, folder: str | Path, params: PreparationParams = PreparationParams(),
                  towards: np.ndarray | None = None, executor: Executor | None = None,
                  progress: Progress | None = None) -> TiledPreparation:
    """The statistical outliers (``prep.statistical_outliers`` with ``params.outlier_k``,
    ``params.multiplier``) and PCA normals (``prep.estimate_normals`` with ``params.normals_k``,
    towards the absolute position ``towards`` (3,) or +Z) of every point of the tiled file in ``tiles_folder``, written per tile
    into ``folder`` with ``preparation.json`` (an earlier ``folder`` stays until the new one is
    whole). ``progress`` hears stage ``tiles`` per pass."""
    tiles_folder, folder = Path(tiles_folder), Path(folder)
    tiled = load_tiled(tiles_folder)
    tiles = [entry.tile for entry in tiled.tiles if entry.interior]
    towards = None if towards is None else tuple(float(value) for value in towards)
    with atomic_folder(folder) as staging:
        moments = map_tiles(tile_shape, [(tiles_folder, tiled, tile, params.normals_k, params.outlier_k, towards,
                                          staging) for tile in tiles], executor, progress)
        merged = functools.reduce(ColumnMoments.merged, moments)
        threshold = float(merged.mean[0] + params.multiplier * merged.std[0])
        outliers = map_tiles(write_prepared_tile, [(staging, tile, threshold) for tile in tiles], executor, progress)
        result = TiledPreparation(params.normals_k, params.outlier_k, float(params.multiplier), towards, threshold,
                                  tuple(tiles), tiled.points, int(sum(outliers)))
        (staging / PREPARATION_INDEX).write_text(json.dumps(asdict(result), indent=1))
    return result


def tile_shape(tiles_folder: Path, tiled: TiledFile, tile: int, normals_k: int, outlier_k: int,
               towards: tuple[float, float, float] | None, staging: Path) -> ColumnMoments:
    """Pass one for one tile: its own points' mean distance to their ``outlier_k`` neighbours and
    their normals, on tile + halo, saved under ``staging`` with their numbers; returns the
    distances' moments."""
    from scipy.spatial import cKDTree

    cloud, interior, numbers = read_tile(tiles_folder, tiled, tile)
    reach_k = max(normals_k, outlier_k + 1)
    check_cloud(cloud, reach_k, f"tile {tile} with its halo")
    own = np.flatnonzero(interior)
    distance, neighbours = cKDTree(cloud.xyz).query(cloud.xyz[own], k=reach_k, workers=-1)
    distance, neighbours = distance.reshape(len(own), reach_k), neighbours.reshape(len(own), reach_k)
    check_neighbourhoods(cloud.xyz[own], distance[:, -1], tiled, tile, reach_k)
    mean_distance = distance[:, 1:outlier_k + 1].mean(axis=1)
    normals = local_shape(cloud, normals_k, None if towards is None else np.asarray(towards), at=own,
                          neighbours=neighbours).normals
    np.save(staging / f"points_{tile}.npy", numbers[own])
    np.save(staging / f"distance_{tile}.npy", mean_distance)
    np.save(staging / f"normals_{tile}.npy", normals.astype(np.float32))
    return ColumnMoments.of({"mean_distance": mean_distance})


def write_prepared_tile(staging: Path, tile: int, threshold: float) -> int:
    """Pass two for one tile: its points flagged against the flight's threshold, as Parquet with
    their normals; returns its outliers."""
    import pandas as pd

    outlier = np.load(staging / f"distance_{tile}.npy") > threshold
    normals = np.load(staging / f"normals_{tile}.npy")
    pd.DataFrame({POINT_COLUMN: np.load(staging / f"points_{tile}.npy"), "outlier": outlier,
                  "normal_x": normals[:, 0], "normal_y": normals[:, 1], "normal_z": normals[:, 2]}).to_parquet(
        staging / TiledPreparation.file_name(tile), index=False)
    for name in (f"points_{tile}.npy", f"distance_{tile}.npy", f"normals_{tile}.npy"):
        (staging / name).unlink()
    return int(outlier.sum())


def load_tiled_preparation(folder: str | Path):
    """A tiled preparation read whole (for files that fit in memory, and tests): its index and the
    DataFrame of every point's number, outlier flag and normal, in source order."""
    folder = Path(folder)
    preparation = read_record(folder / PREPARATION_INDEX, TiledPreparation,
                              "no tiled preparation index (run prepare_tiles first)")
    return preparation, _tiles_table(folder, preparation)


def tiled_sample(tiles_folder: str | Path, points: int, seed: int = 0, labels_folder: str | Path | None = None,
                 executor: Executor | None = None) -> PointCloud:
    """A seeded sample of ``points`` of a tiled file's points (their numbers drawn over the whole
    file, so any tiling gives the same sample, in the file's order), in the whole file's frame with its attributes and,
    given a tiled clustering's folder (``cluster_tiles``), each one's ``cluster``: a plan view of a
    flight that does not fit in memory. Each tile gives its own points of the sample."""
    tiled = load_tiled(Path(tiles_folder))
    return tiled_points(tiles_folder, sample_numbers(tiled.points, points, seed), labels_folder, executor)


def sample_numbers(total: int, points: int, seed: int = 0) -> np.ndarray:
    """The sorted numbers of ``tiled_sample``'s seeded ``points`` of a file of ``total`` points
    (NumPy's seeded choice without replacement), the same for every product of one file."""
    return np.sort(np.random.default_rng(seed).choice(total, min(points, total), replace=False))


def tiled_points(tiles_folder: str | Path, chosen: np.ndarray, labels_folder: str | Path | None = None,
                 executor: Executor | None = None) -> PointCloud:
    """The points of a tiled file numbered ``chosen`` (sorted), in that order, in the whole file's
    frame with its attributes and, given a tiled clustering's folder, each one's ``cluster``."""
    tiles_folder = Path(tiles_folder)
    tiled = load_tiled(tiles_folder)
    parts = map_tiles(sample_tile, [(tiles_folder, tiled, entry.tile, chosen, labels_folder)
                                    for entry in tiled.tiles if entry.interior], executor)
    numbers = np.concatenate([part[1] for part in parts]) if parts else np.zeros(0, dtype=np.int64)
    return concat([part[0] for part in parts]).select(np.argsort(numbers, kind="stable"))


def chosen_points(own: np.ndarray, numbers: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """Those of a tile's points ``own`` (indices) whose numbers in the file (``numbers``, per
    point of the tile) are in ``chosen`` (sorted, non-empty)."""
    return own[in_sorted(numbers[own], chosen)]


def in_sorted(values: np.ndarray, sorted_values: np.ndarray) -> np.ndarray:
    """(n,) bool: which of ``values`` are in ``sorted_values`` (sorted, non-empty)."""
    position = np.minimum(np.searchsorted(sorted_values, values), len(sorted_values) - 1)
    return sorted_values[position] == values


def sample_tile(tiles_folder: Path, tiled: TiledFile, tile: int, chosen: np.ndarray,
                labels_folder: Path | None) -> tuple[PointCloud, np.ndarray]:
    """The points of tile ``tile``'s own whose numbers are in ``chosen`` (sorted), with their
    cluster, and their numbers."""
    cloud, interior, numbers = read_tile(tiles_folder, tiled, tile)
    taken = chosen_points(np.flatnonzero(interior), numbers, chosen)
    shown = cloud.select(taken)
    if labels_folder is None:
        return shown, numbers[taken]
    import pandas as pd

    table = pd.read_parquet(Path(labels_folder) / TiledClustering.file_name(tile))
    points, labels = table[POINT_COLUMN].to_numpy(), table[CLUSTER_COLUMN].to_numpy()
    return shown.with_attrs(cluster=labels[np.searchsorted(points, numbers[taken])]), numbers[taken]


@dataclass(frozen=True)
class TiledFusion:
    """A per-tile fused cloud: the raster ``sources`` sampled (each ``path [band, …]``), how many
    points each gave a value (``known``), the ``sampling`` method, the tiles and the points in
    all, and the second ``clouds`` transferred (each ``modality [attribute, …]``, from
    ``tiled_transfer``) with how many points each gave values (``transferred``). Its folder is itself a tiled file (``tiles.json``: the LiDAR's grid without a halo,
    ``fused_<tile>.laz`` with the tile's own points only and ``fused_<tile>.points.npy``), with
    ``fused.vpc`` over the tiles' files (``io.vpc``: one layer in QGIS, one dataset in PDAL) and
    ``fused.copc.laz``, every tile in one COPC file (``io.copc``).

    A fusion whose reference is a second cloud (RGB-T: ``reference``, the LiDAR's otherwise) is
    made on that cloud's tiles and grid, and its points moved into the LiDAR's frame by the
    cloud's registration (``moved_by``, 4 × 4 absolute; None for the LiDAR): each tile holds the
    moved points of that cloud's cell, so its index's grid names cells of the cloud's file frame,
    not where the moved points lie (its ``low``, ``high`` and ``mean`` are the moved points')."""

    sources: tuple[str, ...]
    known: tuple[int, ...]
    sampling: str
    tiles: tuple[int, ...]
    points: int
    clouds: tuple[str, ...] = ()
    transferred: tuple[int, ...] = ()
    reference: str = "lidar"
    moved_by: tuple[tuple[float, ...], ...] | None = None

    @staticmethod
    def file_name(tile: int) -> str:
        return f"fused_{tile}.laz"


#: The record of a tiled fusion its virtual point cloud and its COPC file, in its folder.
FUSION_INDEX, FUSION_VPC, FUSION_COPC = "fusion.json", "fused.vpc", "fused.copc.laz"


def fuse_tiles(tiles_folder: str | Path, folder: str | Path, sources: Sequence[RasterSource],
               sampling: str = "bilinear", crs: str | None = None, executor: Executor | None = None,
               progress: Progress | None = None, clouds: Sequence[PlacedCloud] = (),
               moved: MovedReference | None = None) -> TiledFusion:
    """``integrate.fuse`` of the LiDAR with second ``clouds`` (``tiled_transfer.placed_clouds``)
    and raster ``sources`` (``integrate.raster_sources``) tile by tile over the tiled file in
    ``tiles_folder``: each tile's own points get the clouds' attributes (``tiled_transfer.transfer_tile``:
    the whole aligned cloud's values), then every source's bands (from the window of the raster around them: the values the whole raster gives), τ from
    a temperature band, ``confidence``, ``source_modality`` and, when the file has none, PCA
    normals (k = ``integrate.NORMAL_K``, +Z) on tile + halo, the neighbourhoods checked against
    the halo. ``crs``: the flight's, for a file that names none. Written into ``folder`` (an
    earlier one stays until the new one is whole); a source that gives no point a value fails
    the stage, as the whole cloud's fusion does. ``progress`` hears stage ``tiles``.

    With ``moved`` (``tiled_transfer.moved_reference``), ``tiles_folder`` is a second cloud's
    tiles, the reference of a fusion without the LiDAR (RGB-T): ``clouds`` are placed on its grid
    (``placed_clouds(..., onto=)``) and their attributes moved in its file's frame; each tile's
    points, with their halo, are then moved into the LiDAR's frame by its registration, as
    ``align_sensor_clouds`` moves the whole cloud, before the rasters are sampled and the
    normals found, and gain the registration's ``residual``."""
    tiles_folder, folder = Path(tiles_folder), Path(folder)
    tiled = load_tiled(tiles_folder)
    tiles = [entry.tile for entry in tiled.tiles if entry.interior]
    reference = "lidar" if moved is None else moved.modality
    with atomic_folder(folder) as staging:
        parts = map_tiles(fuse_tile, [(tiles_folder, tiled, tile, tuple(sources), sampling, crs, staging, tuple(clouds),
                                       moved) for tile in tiles], executor, progress)
        transferred = tuple(int(sum(part[0][cloud] for part in parts)) for cloud in range(len(clouds)))
        for cloud, count in zip(clouds, transferred):
            if not count:
                raise InputError(load_tiled(cloud.folder).source, f"the {cloud.modality} cloud gives no {reference} "
                                                                  f"point a value (no {reference} point near its "
                                                                  "registered points)")
        known = tuple(int(sum(part[1][source] for part in parts)) for source in range(len(sources)))
        for source, count in zip(sources, known):
            if not count:
                raise InputError(source.entry.path, "raster does not overlap the cloud (no point of any tile "
                                                    "falls on its valid pixels)")
        own = {entry.tile: entry.interior for entry in tiled.tiles}
        index = replace(tiled, grid=replace(tiled.grid, halo=0.0), tiles=tuple(
            TileFile(tile, TiledFusion.file_name(tile), own[tile], own[tile]) for tile in tiles))
        if moved is not None:
            index = replace(index, **moved_extent([part[2] for part in parts], index.points))
        fusion = TiledFusion(tuple(f"{source.entry.path} [{', '.join(source.entry.bands)}]" for source in sources),
                             known, sampling, tuple(tiles), int(sum(own[tile] for tile in tiles)),
                             tuple(f"{cloud.modality} [{', '.join(cloud.names)}]" for cloud in clouds), transferred,
                             reference, None if moved is None else moved.transform)
        index_laz_tiles(staging, index, (FUSION_INDEX, fusion), FUSION_VPC, FUSION_COPC, executor, progress)
    return fusion


def written_extent(path: Path, cloud: PointCloud) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (lowest x, y, z; highest; sum) of ``cloud``'s points as LAS file ``path`` holds them
    (its header's bounds, the file's coordinate steps; the sum before them), in the cloud's frame."""
    import laspy

    with laspy.open(path) as reader:
        low, high = reader.header.mins - cloud.origin, reader.header.maxs - cloud.origin
    return low, high, cloud.xyz.sum(axis=0)


def moved_extent(extents: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], points: int) -> dict:
    """A tiled file's ``low``, ``high`` and ``mean`` from each tile's (lowest x, y, z; highest;
    sum) of its points, in the index's frame."""
    low, high, total = (np.stack([extent[part] for extent in extents]) for part in range(3))
    return {"low": tuple(map(float, low.min(axis=0))), "high": tuple(map(float, high.max(axis=0))),
            "mean": tuple(map(float, total.sum(axis=0) / points))}


def index_laz_tiles(staging: Path, index: TiledFile, record: tuple[str, object], vpc: str, copc: str,
                    executor: Executor | None = None, progress: Progress | None = None) -> None:
    """The index of a product of LAZ tiles without halos under ``staging``: ``tiles.json``
    (``index``), its record (file name, dataclass) as JSON, the virtual point cloud ``vpc`` over
    the tiles' files, in the tiles' CRS, and the tiles as one COPC file ``copc`` (``io.copc``, each
    tile's nodes made on ``executor``; ``progress`` hears stage ``copc``), where a tile holds points."""
    (staging / INDEX_NAME).write_text(index.to_json())
    (staging / record[0]).write_text(json.dumps(asdict(record[1]), indent=1))
    write_vpc([staging / entry.path for entry in index.tiles], staging / vpc, tiled_crs(staging, index))
    if index.points:
        write_copc(staging, staging / copc, executor,
                   progress and (lambda stage, done, total, loss: progress("copc", done, total, loss)))


def write_laz_tile(cloud: PointCloud, numbers: np.ndarray, staging: Path, tile: int, name: str) -> None:
    """One tile's points (their own only) as LAZ 1.4 ``name`` under ``staging``, with their numbers
    in the source beside it (``TileFile.numbers_path``). Every tile of a product has the same
    fields: a colour's known flag (``io.known``) is written even where all of a tile's colour is
    known."""
    write_las(cloud, staging / name, las14=True, every_known_flag=True)
    np.save(staging / TileFile(tile, name, 0, 0).numbers_path, numbers)


def fuse_tile(tiles_folder: Path, tiled: TiledFile, tile: int, sources: tuple[RasterSource, ...], sampling: str,
              crs: str | None, staging: Path, clouds: tuple[PlacedCloud, ...] = (), moved: MovedReference | None = None):
    """One tile's own points fused (``fuse_tiles``), written as LAZ under ``staging`` with their
    numbers; returns how many of them each cloud, and each source, gave a value, and their
    (lowest x, y, z; highest; sum) in the tiled file's frame."""
    from scipy.spatial import cKDTree

    from gaussianfusion_core.integrate import MODALITY_BITS, NORMAL_K, flight_raster, merged, sampled_onto, with_crs
    from gaussianfusion_core.thermal import tau_between
    from gaussianfusion_core.tiled_transfer import transfer_tile

    cloud, interior, numbers = read_tile(tiles_folder, tiled, tile)
    cloud = with_crs(cloud, crs)
    own = np.flatnonzero(interior)
    fused = cloud.select(own)
    confidence = np.ones(len(own), dtype=np.float32)
    modality_mask = np.full(len(own), MODALITY_BITS["lidar" if moved is None else moved.modality], dtype=np.uint8)
    transferred, known = [], []
    for placed in clouds:
        given = transfer_tile(placed, fused, tiled, tile)
        fused = merged(fused, given.values, given.confidence > 0)
        confidence = np.minimum(confidence, given.confidence)
        modality_mask[given.confidence > 0] |= MODALITY_BITS[placed.modality]
        transferred.append(int((given.confidence > 0).sum()))
    if moved is not None:
        residual = moved.residuals(fused, tiled, tile)
        fused = fused.transform(np.asarray(moved.transform)).with_attrs(residual=residual)
        if moved.tau_bounds is not None:
            fused = fused.with_attrs(tau=tau_between(fused.attrs["temperature"], moved.tau_bounds))
    for source in sources:
        frame = flight_raster(source.entry, source.crs, ((0, 0), (0, 0)))
        raster = flight_raster(source.entry, source.crs, raster_window(fused, frame))
        fused, sample = sampled_onto(fused, raster, source, sampling, must_overlap=False)
        confidence = np.minimum(confidence, sample.confidence)
        modality_mask[sample.confidence > 0] |= MODALITY_BITS[source.modality]
        known.append(int((sample.confidence > 0).sum()))
    if not all(f"normal_{axis}" in fused.attrs for axis in "xyz"):
        check_cloud(cloud, NORMAL_K, f"tile {tile} with its halo")
        distance, neighbours = cKDTree(cloud.xyz).query(cloud.xyz[own], k=NORMAL_K, workers=-1)
        distance, neighbours = distance.reshape(len(own), NORMAL_K), neighbours.reshape(len(own), NORMAL_K)
        check_neighbourhoods(cloud.xyz[own], distance[:, -1], tiled, tile, NORMAL_K)
        shaped = cloud if moved is None else cloud.transform(np.asarray(moved.transform))   # in the fused frame
        normals = local_shape(shaped, NORMAL_K, at=own, neighbours=neighbours).normals.astype(np.float32)
        fused = fused.with_attrs(normal_x=normals[:, 0], normal_y=normals[:, 1], normal_z=normals[:, 2])
    write_laz_tile(fused.with_attrs(confidence=confidence, source_modality=modality_mask), numbers[own], staging,
                    tile, TiledFusion.file_name(tile))
    return transferred, known, written_extent(staging / TiledFusion.file_name(tile), fused)


def load_tiled_fusion(folder: str | Path) -> tuple[TiledFusion, PointCloud, np.ndarray]:
    """A tiled fusion read whole (for files that fit in memory, and tests): its record, every
    tile's points in one cloud (the LiDAR file's frame) and their numbers in the file, in the
    file's order."""
    folder = Path(folder)
    fusion = read_record(folder / FUSION_INDEX, TiledFusion, "no tiled fusion record (run fuse_tiles first)")
    index = load_tiled(folder)
    parts = [read_tile(folder, index, tile) for tile in fusion.tiles]
    numbers = np.concatenate([part.numbers for part in parts]) if parts else np.zeros(0, dtype=np.int64)
    order = np.argsort(numbers, kind="stable")
    return fusion, concat([part.cloud for part in parts]).select(order), numbers[order]


@dataclass(frozen=True)
class TiledLabels:
    """A fused cloud per tile with the labels of tiled clusterings: ``names`` (N,) the extra
    fields (``cluster_<encoder>_<clusterer>``, int32, −1 noise), the tiles and the points. Its
    folder is a tiled file without halos like the fusion's (``labelled_<tile>.laz``, their
    numbers, ``tiles.json``) with ``labels.json``, ``labelled.vpc`` and ``labelled.copc.laz``."""

    names: tuple[str, ...]
    tiles: tuple[int, ...]
    points: int

    @staticmethod
    def file_name(tile: int) -> str:
        return f"labelled_{tile}.laz"


#: The record of a labelled tiled cloud its virtual point cloud and its COPC file, in its folder.
LABELS_INDEX, LABELS_VPC, LABELS_COPC = "labels.json", "labelled.vpc", "labelled.copc.laz"


def label_tiles(fused_folder: str | Path, clusterings: dict[str, str | Path], folder: str | Path,
                executor: Executor | None = None, progress: Progress | None = None) -> TiledLabels:
    """The tiled fused cloud in ``fused_folder`` (``fuse_tiles``) with each tiled clustering of
    ``clusterings`` (field name → a ``cluster_tiles`` folder over the same LiDAR tiles) as an
    int32 field of every point, tile by tile: one LAZ per tile (what QGIS and CloudCompare show)
    and a virtual point cloud, in ``folder`` (an earlier one stays until the new one is whole)."""
    fused_folder, folder = Path(fused_folder), Path(folder)
    index = load_tiled(fused_folder)
    fusion = read_record(fused_folder / FUSION_INDEX, TiledFusion, "no tiled fusion record (run fuse_tiles first)")
    folders = {name: Path(path) for name, path in clusterings.items()}
    for name, path in folders.items():
        clustering = read_record(path / CLUSTERING_INDEX, TiledClustering,
                                 "no tiled clustering index (run cluster_tiles first)")
        if clustering.points != fusion.points or set(clustering.tiles) != set(fusion.tiles):
            raise InputError(path / CLUSTERING_INDEX, f"{name}: {clustering.points} points in {len(clustering.tiles)} "
                                                      f"tiles, the fused cloud {fusion.points} in {len(fusion.tiles)}: "
                                                      "not the same tiles")
    with atomic_folder(folder) as staging:
        map_tiles(label_tile, [(fused_folder, index, tile, folders, staging) for tile in fusion.tiles], executor, progress)
        labelled = replace(index, tiles=tuple(replace(entry, path=TiledLabels.file_name(entry.tile))
                                              for entry in index.tiles))
        labels = TiledLabels(tuple(folders), fusion.tiles, fusion.points)
        index_laz_tiles(staging, labelled, (LABELS_INDEX, labels), LABELS_VPC, LABELS_COPC, executor, progress)
    return labels


def label_tile(fused_folder: Path, index: TiledFile, tile: int, folders: dict[str, Path], staging: Path) -> None:
    """One fused tile with each clustering's labels of its points, written under ``staging``."""
    import pandas as pd

    cloud, _, numbers = read_tile(fused_folder, index, tile)
    labels = {}
    for name, path in folders.items():
        table = pd.read_parquet(path / TiledClustering.file_name(tile))
        points = table[POINT_COLUMN].to_numpy()
        if not np.array_equal(points, numbers):
            raise InputError(path / TiledClustering.file_name(tile), f"{name}: its points are not the fused tile's")
        labels[name] = table[CLUSTER_COLUMN].to_numpy().astype(np.int32)
    write_laz_tile(cloud.with_attrs(**labels), numbers, staging, tile, TiledLabels.file_name(tile))


@dataclass(frozen=True)
class TiledDownsample:
    """A per-tile voxel downsampling: the ``voxel`` edge (CRS units), the tiles and the points
    kept (one per occupied voxel). Its folder is a tiled file without halos (``voxels_<tile>.laz``,
    each point numbered by its voxel's first point in the source, ``tiles.json``) with
    ``downsample.json``, ``voxels.vpc`` and ``voxels.copc.laz``."""

    voxel: float
    tiles: tuple[int, ...]
    points: int

    @staticmethod
    def file_name(tile: int) -> str:
        return f"voxels_{tile}.laz"


#: The record of a tiled voxel downsampling its virtual point cloud and its COPC file, in its folder.
DOWNSAMPLE_INDEX, DOWNSAMPLE_VPC, DOWNSAMPLE_COPC = "downsample.json", "voxels.vpc", "voxels.copc.laz"


def downsample_tiles(tiles_folder: str | Path, folder: str | Path, voxel: float, executor: Executor | None = None,
                     progress: Progress | None = None) -> TiledDownsample:
    """``prep.voxel_downsample`` of the tiled file in ``tiles_folder``, tile by tile: one point per
    occupied voxel of edge ``voxel`` (aligned on the file's frame), the centroid of its points with
    the attributes of its first point in the source. A voxel belongs to the tile that owns its
    first point, which sees all of the voxel's points when the halo is at least one voxel wide
    (checked first). Written into ``folder`` (an earlier one stays until the new one is whole)."""
    check_voxel(voxel)
    tiles_folder, folder = Path(tiles_folder), Path(folder)
    tiled = load_tiled(tiles_folder)
    if tiled.grid.halo < voxel:
        raise InputError(tiles_folder / INDEX_NAME, f"the tiles' halo ({tiled.grid.halo:g}) is narrower than the voxel "
                                                    f"({voxel:g}): cut the file again with a wider halo")
    tiles = [entry.tile for entry in tiled.tiles if entry.interior]
    with atomic_folder(folder) as staging:
        parts = map_tiles(downsample_tile, [(tiles_folder, tiled, tile, voxel, staging) for tile in tiles], executor,
                          progress)
        kept = [(tile, part) for tile, part in zip(tiles, parts) if part[0]]
        points = int(sum(part[0] for _, part in kept))
        index = replace(tiled, points=points, grid=replace(tiled.grid, halo=0.0),
                        low=tuple(np.min([part[1] for _, part in kept], axis=0).tolist()) if kept else tiled.low,
                        high=tuple(np.max([part[2] for _, part in kept], axis=0).tolist()) if kept else tiled.high,
                        mean=tuple((np.sum([part[3] for _, part in kept], axis=0) / max(points, 1)).tolist()),
                        tiles=tuple(TileFile(tile, TiledDownsample.file_name(tile), part[0], part[0])
                                    for tile, part in kept))
        downsample = TiledDownsample(float(voxel), tuple(tile for tile, _ in kept), points)
        index_laz_tiles(staging, index, (DOWNSAMPLE_INDEX, downsample), DOWNSAMPLE_VPC, DOWNSAMPLE_COPC, executor,
                        progress)
    return downsample


def downsample_tile(tiles_folder: Path, tiled: TiledFile, tile: int, voxel: float, staging: Path):
    """The voxels whose first point is one of tile ``tile``'s own, from tile + halo, written as
    LAZ under ``staging`` with their first points' numbers; returns their count and their lowest,
    highest and summed x, y, z."""
    cloud, interior, numbers = read_tile(tiles_folder, tiled, tile)
    first, centroids = voxel_centroids(cloud.xyz, voxel)
    mine = np.flatnonzero(interior[first])   # the tile's points come in source order: first is the lowest number
    order = mine[np.argsort(numbers[first[mine]], kind="stable")]
    kept = PointCloud(centroids[order], cloud.origin, cloud.crs,
                      {name: values[first[order]] for name, values in cloud.attrs.items()}, cloud.meta)
    if not len(kept):
        return 0, np.zeros(3), np.zeros(3), np.zeros(3)
    write_laz_tile(kept, numbers[first[order]], staging, tile, TiledDownsample.file_name(tile))
    return len(kept), kept.xyz.min(axis=0), kept.xyz.max(axis=0), kept.xyz.sum(axis=0)
