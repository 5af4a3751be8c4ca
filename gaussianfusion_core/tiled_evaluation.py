"""A tiled clustering's evaluation, tile by tile, for a flight that does not fit in memory: its
row of the clustering table (``tiled_clustering_row``, as ``cluster.clustering_row`` scores a
whole cloud) and the UMAP / t-SNE views of a seeded sample of a tiled embedding
(``tiled_projection``, as ``project.project`` draws them).

The internal scores are a whole cloud's (``cluster.internal_metrics``), from what adds up over the
tiles. Calinski–Harabasz and Davies–Bouldin need each cluster's count and centroid (pass one: the
counts and sums of the features) and each point's distance to its centroid (pass two: their sums,
and their squares'). The silhouette is scored on the same seeded sample of clustered points as a
whole cloud's: ranks drawn over the clustered points in point order (``Generator.choice`` over
them), found through the clustered points' counts per block of ``RANK_BLOCK`` point numbers, then
their rows read (pass three). The scores against the classes are the clustering's own, from its
tiles' (cluster, class) counts (``tiled_stages.cluster_tiles``), and so is the pairwise ARI
between seeds, when the clustering was run with other seeds.
"""

from __future__ import annotations

from concurrent.futures import Executor
from pathlib import Path
from typing import Sequence

import numpy as np

from gaussianfusion_core.cluster import silhouette
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.records import read_record
from gaussianfusion_core.progress import Progress
from gaussianfusion_core.project import ProjectionParams, Projections, projected_views, projection_sample
from gaussianfusion_core.tiled_stages import (
    CLUSTER_COLUMN,
    CLUSTERING_INDEX,
    POINT_COLUMN,
    TiledClustering,
    TiledEmbedding,
    _tiled_embedding_index,
    in_sorted,
    sample_rows,
)
from gaussianfusion_core.tiles import map_tiles

#: The point numbers per block whose clustered points are counted to find the silhouette's ranks.
RANK_BLOCK = 64
#: The clustering table's columns that score the clusters: internal, then against the classes.
INTERNAL_SCORES = ("silhouette", "davies_bouldin", "calinski_harabasz")


def tiled_clustering_row(embedding_folder: str | Path, clustering_folder: str | Path,
                         executor: Executor | None = None, progress: Progress | None = None) -> dict:
    """The clustering table's row of a tiled clustering (``cluster_tiles``' folder) of a tiled
    embedding (``embed_tiles``' or ``embed_learned_tiles``' folder): points, clusters, noise %,
    the internal scores of ``INTERNAL_SCORES`` (NaN with fewer than two clusters; the silhouette
    on the clustering's ``silhouette_sample`` clustered points, seeded by its seed) and, when the
    tiles have classes, ARI, NMI, OA and mIoU, then the ARI between every two seeds it was run
    with (``cluster.clustering_row``'s ``ari_seed_<a>_<b>``). ``progress`` hears stage ``tiles`` per pass."""
    embedding_folder, clustering_folder = Path(embedding_folder), Path(clustering_folder)
    embedding = _tiled_embedding_index(embedding_folder)
    clustering = read_record(clustering_folder / CLUSTERING_INDEX, TiledClustering,
                             "no tiled clustering index (run cluster_tiles first)")
    if clustering.points != embedding.points or clustering.tiles != embedding.tiles:
        raise InputError(clustering_folder / CLUSTERING_INDEX,
                         f"a clustering of {clustering.points} points in {len(clustering.tiles)} tiles, for an "
                         f"embedding of {embedding.points} in {len(embedding.tiles)} ({embedding_folder})")
    row = {"points": clustering.points, "clusters": clustering.clusters, "noise %": clustering.noise_percent,
           **internal_scores(embedding_folder, clustering_folder, embedding, clustering, executor, progress)}
    row.update({key: value for key, value in (clustering.scores or {}).items() if key != "scored_classes"})
    row.update(clustering.seed_agreement or {})
    return row


def internal_scores(embedding_folder: Path, clustering_folder: Path, embedding: TiledEmbedding,
                    clustering: TiledClustering, executor: Executor | None, progress: Progress | None) -> dict:
    """``cluster.internal_metrics`` of the tiled clustering over its tiled embedding, in three
    passes over the tiles (the module's docstring)."""
    if clustering.clusters < 2:
        return dict.fromkeys(INTERNAL_SCORES, float("nan"))
    names, clusters, tiles = embedding.names, clustering.clusters, embedding.tiles
    folders = (embedding_folder, clustering_folder)
    sums = map_tiles(cluster_sums, [(*folders, tile, names, clusters) for tile in tiles], executor, progress)
    counts = np.sum([part[0] for part in sums], axis=0)
    centroids = np.sum([part[1] for part in sums], axis=0) / counts[:, None]
    clustered = int(counts.sum())
    blocks = np.zeros(max(int(part[2].max(initial=-1)) for part in sums) + 1, dtype=np.int64)
    for part in sums:
        np.add.at(blocks, part[2], part[3])
    sample = clustering.params.get("silhouette_sample", 5_000)
    ranks = np.random.default_rng(clustering.params["seed"]).choice(clustered, min(sample, clustered), replace=False)
    ends = np.cumsum(blocks)
    block_of = np.searchsorted(ends, ranks, side="right")
    needed = np.unique(block_of)
    distances = map_tiles(centroid_distances, [(*folders, tile, names, centroids, needed) for tile in tiles],
                          executor, progress)
    spread = np.sum([part[0] for part in distances], axis=0)     # Σ ‖x − c‖ per cluster
    squared = np.sum([part[1] for part in distances], axis=0)    # Σ ‖x − c‖² per cluster
    in_needed = np.sort(np.concatenate([part[2] for part in distances]))
    chosen = in_needed[np.searchsorted(in_needed // RANK_BLOCK, block_of) + ranks - (ends[block_of] - blocks[block_of])]
    ordered = np.sort(chosen)
    rows = map_tiles(sample_rows_and_labels, [(*folders, tile, names, ordered) for tile in tiles], executor, progress)
    numbers = np.concatenate([part[0] for part in rows])
    order = np.argsort(numbers, kind="stable")
    position = order[np.searchsorted(numbers[order], chosen)]   # the draw's order, as a whole cloud's
    features, labels = np.concatenate([part[1] for part in rows]), np.concatenate([part[2] for part in rows])
    return {"silhouette": silhouette(features[position], labels[position]),
            "davies_bouldin": davies_bouldin(centroids, spread / counts),
            "calinski_harabasz": calinski_harabasz(centroids, counts, float(squared.sum()))}


def davies_bouldin(centroids: np.ndarray, spread: np.ndarray) -> float:
    """Davies–Bouldin from the clusters' centroids (C, F) and mean distances to them (C,), as
    scikit-learn's ``davies_bouldin_score`` defines it (0 when every spread or every centroid
    distance is 0)."""
    from scipy.spatial.distance import cdist

    apart = cdist(centroids, centroids)
    if np.allclose(spread, 0) or np.allclose(apart, 0):
        return 0.0
    apart[apart == 0] = np.inf
    return float(np.mean(np.max((spread[:, None] + spread[None, :]) / apart, axis=1)))


def calinski_harabasz(centroids: np.ndarray, counts: np.ndarray, within: float) -> float:
    """Calinski–Harabasz from the clusters' centroids (C, F), counts (C,) and the sum of squared
    distances to them (``within``), as scikit-learn's ``calinski_harabasz_score`` (1 when
    ``within`` is 0)."""
    points, clusters = int(counts.sum()), len(counts)
    mean = (counts[:, None] * centroids).sum(axis=0) / points
    between = float(np.sum(counts * np.sum((centroids - mean) ** 2, axis=1)))
    return 1.0 if within == 0 else between * (points - clusters) / (within * (clusters - 1.0))


def _tile_rows(embedding_folder: Path, clustering_folder: Path, tile: int,
               names: Sequence[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One tile's point numbers (n,), features (n, F) float32 and labels (n,), refused in one
    line where its clustering does not label the embedding's points."""
    import pandas as pd

    table = pd.read_parquet(embedding_folder / TiledEmbedding.file_name(tile))
    labels_path = clustering_folder / TiledClustering.file_name(tile)
    labelled = pd.read_parquet(labels_path)
    points = table[POINT_COLUMN].to_numpy()
    if not np.array_equal(points, labelled[POINT_COLUMN].to_numpy()):
        raise InputError(labels_path,
                         f"its points are not those of {embedding_folder / TiledEmbedding.file_name(tile)}")
    return points, table[list(names)].to_numpy(np.float32), labelled[CLUSTER_COLUMN].to_numpy()


def cluster_sums(embedding_folder: Path, clustering_folder: Path, tile: int, names: Sequence[str],
                 clusters: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pass one over a tile: its clustered points per cluster (C,), their features' sums (C, F)
    float64, and the blocks of ``RANK_BLOCK`` point numbers they fall in with their counts."""
    points, features, labels = _tile_rows(embedding_folder, clustering_folder, tile, names)
    kept = labels >= 0
    labels, features = labels[kept], features[kept].astype(np.float64)
    sums = np.column_stack([np.bincount(labels, weights=column, minlength=clusters) for column in features.T])
    blocks, counts = np.unique(points[kept] // RANK_BLOCK, return_counts=True)
    return np.bincount(labels, minlength=clusters), sums.reshape(clusters, -1), blocks, counts


def centroid_distances(embedding_folder: Path, clustering_folder: Path, tile: int, names: Sequence[str],
                       centroids: np.ndarray, needed: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pass two over a tile: the sums per cluster (C,) of its clustered points' distances to their
    centroid and of their squares, and the numbers of its clustered points in the ``needed``
    blocks (sorted)."""
    points, features, labels = _tile_rows(embedding_folder, clustering_folder, tile, names)
    kept = labels >= 0
    points, labels = points[kept], labels[kept]
    distance = np.linalg.norm(features[kept].astype(np.float64) - centroids[labels], axis=1)
    return (np.bincount(labels, weights=distance, minlength=len(centroids)),
            np.bincount(labels, weights=distance ** 2, minlength=len(centroids)),
            points[in_sorted(points // RANK_BLOCK, needed)])


def sample_rows_and_labels(embedding_folder: Path, clustering_folder: Path, tile: int, names: Sequence[str],
                           chosen: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pass three over a tile: the numbers, features (float32) and labels of its points in
    ``chosen`` (sorted)."""
    points, features, labels = _tile_rows(embedding_folder, clustering_folder, tile, names)
    taken = in_sorted(points, chosen)
    return points[taken], features[taken], labels[taken]


def tiled_projection(embedding_folder: str | Path, params: ProjectionParams = ProjectionParams(),
                     executor: Executor | None = None, progress: Progress | None = None) -> Projections:
    """``project.project`` of a tiled embedding: the same seeded sample of point numbers as a
    whole cloud's rows (``project.projection_sample``), read from the tiles, and its views;
    ``Projections.sample`` holds the point numbers (sorted)."""
    embedding_folder = Path(embedding_folder)
    embedding = _tiled_embedding_index(embedding_folder)
    if embedding.points < 5:
        raise InputError(embedding_folder, f"projections need at least 5 points, got {embedding.points}")
    sample = projection_sample(embedding.points, params)
    parts = map_tiles(sample_rows, [(embedding_folder, tile, embedding.names, sample) for tile in embedding.tiles],
                      executor, progress)
    numbers = np.concatenate([part[0] for part in parts])
    if len(numbers) != len(sample):
        raise InputError(embedding_folder, f"rows for {len(numbers)} of the {len(sample)} sampled point numbers")
    rows = np.concatenate([part[1] for part in parts])[np.argsort(numbers, kind="stable")]
    return Projections(sample, projected_views(rows, params))


def sampled_clusters(clustering_folder: str | Path, numbers: np.ndarray,
                     executor: Executor | None = None) -> np.ndarray:
    """The labels (S,) int32 a tiled clustering gave the points numbered ``numbers`` (sorted)."""
    clustering_folder = Path(clustering_folder)
    clustering = read_record(clustering_folder / CLUSTERING_INDEX, TiledClustering,
                             "no tiled clustering index (run cluster_tiles first)")
    parts = map_tiles(_tile_clusters, [(clustering_folder, tile, numbers) for tile in clustering.tiles], executor)
    points = np.concatenate([part[0] for part in parts])
    labels = np.concatenate([part[1] for part in parts])[np.argsort(points, kind="stable")]
    if len(labels) != len(numbers):
        raise InputError(clustering_folder, f"labels {len(labels)} of the {len(numbers)} points asked for")
    return labels.astype(np.int32)


def _tile_clusters(clustering_folder: Path, tile: int, numbers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import pandas as pd

    table = pd.read_parquet(clustering_folder / TiledClustering.file_name(tile))
    points = table[POINT_COLUMN].to_numpy()
    taken = in_sorted(points, numbers)
    return points[taken], table[CLUSTER_COLUMN].to_numpy()[taken]

