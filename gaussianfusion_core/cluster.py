"""Unsupervised clustering of per-point embeddings, and how good the clusters are.

The clusterers are a registry (``CLUSTERERS``: name → ``ClustererSpec`` with its own parameters
dataclass — ``KMeansParams``, ``DBSCANParams``, ``HDBSCANParams``; ``ClusterParams`` holds what they
share). Each is fitted on a seeded sample of the points (``sample_size``, about 50k by default),
on the first ``reduce_dims`` principal components when the embedding is wider, and then labels
every point: k-means by nearest centroid, DBSCAN by the nearest core sample within eps, HDBSCAN by
the label of the nearest fitted point (``hdbscan.approximate_predict`` took about 40 × longer on
the IGN tiles); noise is −1. K for k-means, when not given, is the larger of the elbow of the
inertia curve and the K of best silhouette on a 2,000-point sample (silhouette alone favours the
coarsest split, ground against everything else; 8 K × 3 seeds of silhouettes on 5,000 points were
three quarters of a k-means step on autzen); eps for DBSCAN, when not given, is the knee of the sorted k-distance
curve below its ``knee_quantile`` (the top of the curve is the noise tail, whose steep rise would
otherwise pull the knee up to an eps that merges everything). An optional majority vote over each
point's spatial neighbours removes salt-and-pepper fragments.

Scores: silhouette on a seeded sample, Davies–Bouldin and Calinski–Harabasz (noise left out);
against ground-truth classes, ARI, NMI, and overall accuracy / mIoU after one-to-one (Hungarian)
matching of clusters to classes and after the many-to-one majority mapping. Points of the classes in
``ignore`` (ASPRS 1 unclassified, 7 low noise, 18 high noise, 64+ user and withheld by default) are
left out of every score against classes.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Callable, ClassVar

import numpy as np

from gaussianfusion_core.constraints import AscendingPair, Between, Constrained, from_values
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.threads import kmeans_threads

IGNORED_CLASSES = (1, 7, 18)
FIRST_USER_CLASS = 64


@dataclass(frozen=True)
class ClustererSpec:
    """A registry entry: ``name``, a one-line ``summary``, ``params`` (its parameters dataclass, with
    constraints) and ``fit(fitted, params, rng, chosen) → assign`` — ``fitted`` (S, F) the sample
    it is fitted on, ``params`` the ``ClusterParams`` of the run (``params.settings`` an instance
    of ``params``), ``chosen`` a dict it records its choices in; ``assign(features (N, F)) → (N,)
    int32 labels`` labels any points, each on its own (picklable, e.g. ``NearestReference``: a
    whole cloud at once, or tile by tile)."""

    name: str
    summary: str
    params: type
    fit: Callable


#: The registry of clusterers, name → ``ClustererSpec``. A new clusterer is one function decorated
#: with ``@clusterer(name, ParamsClass, summary)``; the manifest (``[clusters.<name>]``), the command
#: line, the asset factories and the contract tests read this registry.
CLUSTERERS: dict[str, ClustererSpec] = {}


def clusterer(name: str, params: type, summary: str):
    """Register a fit-and-assign function under ``name`` with its parameters dataclass."""
    def register(fit):
        CLUSTERERS[name] = ClustererSpec(name, summary, params, fit)
        return fit
    return register


@dataclass(frozen=True)
class KMeansParams(Constrained):
    """``k`` (0 = the larger of the inertia elbow and the best silhouette within ``k_range``, each
    K's silhouette on ``selection_sample`` seeded fitted points), ``n_init`` restarts per K."""

    k: int = 0
    k_range: tuple[int, int] = (3, 10)
    n_init: int = 3
    selection_sample: int = 2_000

    constraints: ClassVar[dict] = {"k": Between(int, 0), "k_range": AscendingPair(Between(int, 2)),
                                   "n_init": Between(int, 1, 100), "selection_sample": Between(int, 2)}


@dataclass(frozen=True)
class DBSCANParams(Constrained):
    """``eps`` (feature units; 0 = the knee of the sorted k-distance curve below its
    ``knee_quantile``), ``min_samples`` of a core point."""

    eps: float = 0.0
    knee_quantile: float = 0.9
    min_samples: int = 10

    constraints: ClassVar[dict] = {"eps": Between(float, 0.0), "knee_quantile": Between(float, 0.05, 1.0),
                                   "min_samples": Between(int, 1)}


@dataclass(frozen=True)
class HDBSCANParams(Constrained):
    """``min_cluster_size`` (points; at most half the fitted sample is used), ``min_samples``."""

    min_cluster_size: int = 200
    min_samples: int = 10

    constraints: ClassVar[dict] = {"min_cluster_size": Between(int, 2), "min_samples": Between(int, 1)}


@dataclass(frozen=True)
class SharedClusterSettings(Constrained):
    """What every clusterer shares: ``sample_size`` points fitted, ``silhouette_sample`` points
    scored, ``reduce_dims`` (features wider than this are fitted and assigned on their first
    ``reduce_dims`` principal components, PCA fitted on the sample; 0 = never), ``regularise_k``
    spatial neighbours voting (0 = off)."""

    sample_size: int = 50_000
    silhouette_sample: int = 5_000
    reduce_dims: int = 32
    regularise_k: int = 15

    constraints: ClassVar[dict] = {"sample_size": Between(int, 2), "silhouette_sample": Between(int, 2),
                                   "reduce_dims": Between(int, 0), "regularise_k": Between(int, 0)}


@dataclass(frozen=True)
class ClusterParams(SharedClusterSettings):
    """One clustering run: the shared settings, ``method`` (a registry name), its ``settings``
    (that clusterer's parameters dataclass; None → its defaults) and ``seed``."""

    method: str = "kmeans"
    seed: int = 42
    settings: object = None

    constraints: ClassVar[dict] = {"seed": Between(int, 0)}

    def __post_init__(self):
        spec = get_clusterer(self.method)
        super().__post_init__()
        if self.settings is None:
            object.__setattr__(self, "settings", spec.params())
        elif not isinstance(self.settings, spec.params):
            raise InputError(None, f"settings of {self.method} must be {spec.params.__name__}, "
                                   f"got {type(self.settings).__name__}")


#: The shared settings' field names (``SharedClusterSettings``).
SHARED_FIELDS = tuple(f.name for f in fields(SharedClusterSettings))


def get_clusterer(name: str) -> ClustererSpec:
    """The registry entry of ``name``; an unknown name is one clear line listing the known ones."""
    if name not in CLUSTERERS:
        raise InputError(None, f"unknown clusterer {name!r} (use {', '.join(CLUSTERERS)})")
    return CLUSTERERS[name]


def clusterer_settings(name: str, table: dict | None = None):
    """``name``'s parameters dataclass from a table (manifest ``[clusters.<name>]``, CLI options),
    validated; unknown keys refused naming the known ones."""
    return from_values(get_clusterer(name).params, table or {}, f"clusterer {name!r}")


def cluster_params(method: str = "kmeans", **values) -> ClusterParams:
    """A ``ClusterParams`` from flat keyword values: the shared ones (``SHARED_FIELDS``, ``seed``) and the
    method's own (``k`` for k-means, ``eps`` for DBSCAN, …); None values are left at their
    defaults."""
    values = {key: value for key, value in values.items() if value is not None}
    shared = {key: values.pop(key) for key in list(values) if key in (*SHARED_FIELDS, "seed")}
    return ClusterParams(method=method, settings=clusterer_settings(method, values), **shared)


@dataclass(frozen=True)
class Clustering:
    """``labels`` (N,) int32 (−1 noise) and what was chosen on the way (K, eps, curves)."""

    labels: np.ndarray
    chosen: dict = field(default_factory=dict)

    @property
    def clusters(self) -> int:
        return int(len(np.unique(self.labels[self.labels >= 0])))

    @property
    def noise_percent(self) -> float:
        return float(100 * np.mean(self.labels < 0)) if len(self.labels) else 0.0


def cluster(features: np.ndarray, xyz: np.ndarray, params: ClusterParams | None = None,
            neighbours: np.ndarray | None = None) -> Clustering:
    """Cluster the rows of ``features`` (N, F); ``xyz`` (N, 3) serves the spatial vote, over
    ``neighbours`` (``spatial_neighbours(xyz, params.regularise_k)``) when given."""
    params = ClusterParams() if params is None else params
    features = np.asarray(features, dtype=np.float32)
    if features.ndim != 2 or len(features) < 2:
        raise InputError(None, f"clustering needs at least 2 points, got {len(features)}")
    if not np.isfinite(features).all():
        raise InputError(None, "features hold NaN or infinite values (standardise them first)")
    rng = np.random.default_rng(params.seed)
    sample = fitting_sample(len(features), params, rng)
    chosen: dict = {"sample_points": int(len(sample))}
    if np.ptp(features[sample], axis=0).max() == 0:  # constant features: one cluster, said so
        chosen["note"] = "constant features: every point in one cluster"
        return Clustering(np.zeros(len(features), dtype=np.int32), chosen)
    features = reduced(features, sample, params.reduce_dims, params.seed, chosen)
    labels = CLUSTERERS[params.method].fit(features[sample], params, rng, chosen)(features)
    if params.regularise_k > 1:
        labels = spatial_vote(xyz, labels, params.regularise_k, neighbours)
    return Clustering(relabelled(labels), chosen)


def fitting_sample(points: int, params: ClusterParams, rng: np.random.Generator) -> np.ndarray:
    """The sorted numbers of the ``params.sample_size`` points (of ``points``) a clusterer is fitted
    on, drawn from ``rng`` (seeded by ``params.seed``): a point's number is its row in the cloud,
    or in the source file for a tiled one, so both draw the same sample."""
    return np.sort(rng.choice(points, min(params.sample_size, points), replace=False))


def reduced(features: np.ndarray, sample: np.ndarray, dims: int, seed: int, chosen: dict) -> np.ndarray:
    """``features`` (N, F) on their first ``dims`` principal components (PCA fitted on the rows
    ``sample``, seeded), float32, when F > ``dims`` > 0; unchanged otherwise. Density clusterers'
    neighbour searches stop working in hundreds of dimensions (HDBSCAN's documentation advises
    reducing first): on the IGN tile, HDBSCAN on a 256-column embedding took 220 s, on its first 32
    components 11 s with the same ARI."""
    pca = reduction(features[sample], dims, seed, chosen)
    return features if pca is None else pca.transform(features).astype(np.float32)


def reduction(fitted: np.ndarray, dims: int, seed: int, chosen: dict):
    """The PCA (scikit-learn's, seeded) of ``reduced`` fitted on ``fitted`` (S, F), or None when
    F ≤ ``dims`` or ``dims`` is 0; ``chosen`` records the dimensions and variance kept."""
    if not 0 < dims < fitted.shape[1]:
        return None
    from sklearn.decomposition import PCA

    pca = PCA(dims, random_state=seed).fit(fitted)
    chosen.update(reduced_dims=dims, reduced_variance=float(pca.explained_variance_ratio_.sum()))
    return pca


@clusterer("kmeans", KMeansParams, "k-means, K by inertia elbow and silhouette; every point to its nearest centroid")
@kmeans_threads()  # every fit of the K sweep
def _kmeans(fitted, params: ClusterParams, rng, chosen: dict) -> NearestReference:
    from sklearn.cluster import KMeans

    settings: KMeansParams = params.settings

    def fit(k: int):
        return KMeans(k, n_init=settings.n_init, random_state=params.seed).fit(fitted)

    if settings.k:
        model = fit(min(settings.k, len(fitted)))
    else:
        low, high = settings.k_range[0], min(settings.k_range[1], len(fitted) - 1)
        if high < low:
            model = fit(max(1, min(low, len(fitted))))
        else:
            scored = rng.choice(len(fitted), min(settings.selection_sample, len(fitted)), replace=False)
            models = {k: fit(k) for k in range(low, high + 1)}
            silhouettes = {k: silhouette(fitted[scored], m.labels_[scored]) for k, m in models.items()}
            inertias = {k: float(m.inertia_) for k, m in models.items()}
            elbow = knee(np.array(list(inertias.values())), decreasing=True)
            best = max(silhouettes, key=silhouettes.get)
            k = max(low + elbow, best)
            chosen.update(k_elbow=low + elbow, k_silhouette=best, silhouette_by_k=silhouettes, inertia_by_k=inertias)
            model = models[k]
    chosen["k"] = int(model.n_clusters)
    return NearestReference(model.cluster_centers_, np.arange(model.n_clusters, dtype=np.int32))


@clusterer("dbscan", DBSCANParams, "DBSCAN, eps at the knee of the k-distance curve; others to the nearest core point")
def _dbscan(fitted, params: ClusterParams, rng, chosen: dict) -> NearestReference:
    from scipy.spatial import cKDTree
    from sklearn.cluster import DBSCAN

    settings: DBSCANParams = params.settings
    tree = cKDTree(fitted)
    eps = settings.eps
    if not eps:
        distances = np.sort(tree.query(fitted, k=min(settings.min_samples + 1, len(fitted)), workers=-1)[0][:, -1])
        distances = distances[: max(3, int(len(distances) * settings.knee_quantile))]
        eps = float(distances[knee(distances, decreasing=False)])
        eps = eps if eps > 0 else float(distances[distances > 0].min()) if (distances > 0).any() else 1.0
    model = DBSCAN(eps=eps, min_samples=settings.min_samples, n_jobs=-1).fit(fitted)
    chosen.update(eps=eps, min_samples=settings.min_samples)
    core = model.core_sample_indices_
    return NearestReference(fitted[core], model.labels_[core].astype(np.int32), within=eps)


@clusterer("hdbscan", HDBSCANParams, "HDBSCAN; every point takes the label of its nearest fitted point")
def _hdbscan(fitted, params: ClusterParams, rng, chosen: dict) -> NearestReference:
    import hdbscan

    settings: HDBSCANParams = params.settings
    size = max(2, min(settings.min_cluster_size, len(fitted) // 2))
    # core distances in this process: with more jobs HDBSCAN starts joblib worker processes, which
    # a spawned process (materialize's workers) waits for at exit until their 300 s idle timeout
    model = hdbscan.HDBSCAN(min_cluster_size=size, min_samples=min(settings.min_samples, len(fitted) - 1),
                            core_dist_n_jobs=1).fit(fitted)
    chosen.update(min_cluster_size=size, min_samples=settings.min_samples)
    return NearestReference(fitted, model.labels_.astype(np.int32))


def knee(curve: np.ndarray, decreasing: bool) -> int:
    """Index of the knee of a monotone curve: the point farthest from the chord between its ends
    (both axes scaled to 0–1)."""
    if len(curve) < 3:
        return 0
    x = np.linspace(0, 1, len(curve))
    span = curve.max() - curve.min()
    y = (curve - curve.min()) / span if span > 0 else np.zeros(len(curve))
    chord = 1 - x if decreasing else x
    return int(np.argmax(np.abs(y - chord)))


def spatial_neighbours(xyz: np.ndarray, k: int) -> np.ndarray:
    """(N, min(k, N)) int32 indices of each point's nearest spatial neighbours, itself included."""
    from scipy.spatial import cKDTree

    k = min(k, len(xyz))
    return cKDTree(xyz).query(xyz, k=k, workers=-1)[1].reshape(-1, k).astype(np.int32)


#: The (point, label) counts the spatial vote holds at once (int64: 8 bytes each).
VOTE_COUNTS = 4_000_000


def spatial_vote(xyz: np.ndarray, labels: np.ndarray, k: int, neighbours: np.ndarray | None = None) -> np.ndarray:
    """Each point takes the most frequent label among its ``k`` nearest spatial neighbours
    (itself included; noise votes as a label of its own). ``neighbours``: those indices, when
    already known (the same for every clustering of one cloud)."""
    neighbours = spatial_neighbours(xyz, k) if neighbours is None else neighbours
    codes, inverse = np.unique(labels, return_inverse=True)
    voted = np.empty(len(labels), dtype=np.int32)
    step = int(np.clip(VOTE_COUNTS // max(len(codes), 1), 1, 200_000))   # rows per block: its counts ≤ VOTE_COUNTS
    for start in range(0, len(labels), step):
        block = neighbours[start:start + step]
        cells = np.arange(len(block))[:, None] * len(codes) + inverse[block]
        counts = np.bincount(cells.ravel(), minlength=len(block) * len(codes)).reshape(len(block), len(codes))
        voted[start:start + len(block)] = codes[counts.argmax(axis=1)]
    return voted


def relabelled(labels: np.ndarray) -> np.ndarray:
    """Labels renumbered 0, 1, … by decreasing cluster size (ties by old label); noise stays −1."""
    out = np.full(len(labels), -1, dtype=np.int32)
    kept = labels >= 0
    if kept.any():
        codes, inverse, counts = np.unique(labels[kept], return_inverse=True, return_counts=True)
        out[kept] = size_ranks(codes, counts)[inverse]
    return out


def size_ranks(codes: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(C,) int32: each label of ``codes`` (C,) renumbered by decreasing ``counts`` (C,), ties by
    code (``relabelled``'s numbering, from counts however they were gathered)."""
    rank = np.empty(len(codes), dtype=np.int32)
    rank[np.lexsort((codes, -counts))] = np.arange(len(codes))
    return rank


@dataclass(frozen=True)
class NearestReference:
    """A fitted clusterer's ``assign``: each point takes the label of its nearest ``reference`` row (R, F) —
    ``labels`` (R,) int32 — or noise (−1) when that row lies farther than ``within`` (feature
    units; None: no limit) or there is none. k-means' centroids, DBSCAN's core samples within eps,
    HDBSCAN's fitted points."""

    reference: np.ndarray
    labels: np.ndarray
    within: float | None = None

    def __call__(self, features: np.ndarray) -> np.ndarray:
        """(N,) int32 labels of ``features`` (N, F); a multi-threaded KD-tree query."""
        from scipy.spatial import cKDTree

        if not len(self.reference):
            return np.full(len(features), -1, dtype=np.int32)
        distance, index = cKDTree(self.reference).query(features, k=1, workers=-1)
        labels = self.labels[index]
        return labels if self.within is None else np.where(distance <= self.within, labels, -1).astype(np.int32)


def silhouette(features: np.ndarray, labels: np.ndarray) -> float:
    """The mean silhouette (scikit-learn's) of rows ``features`` (n, F) labelled ``labels`` (n,);
    NaN unless they hold 2 to n − 1 clusters."""
    from sklearn.metrics import silhouette_score

    return float(silhouette_score(features, labels)) if 1 < len(np.unique(labels)) < len(labels) else float("nan")


# --- Scores ---------------------------------------------------------------------------------------

def internal_metrics(features: np.ndarray, labels: np.ndarray, sample: int = 5_000, seed: int = 0) -> dict:
    """Silhouette (on ``sample`` seeded non-noise points), Davies–Bouldin and Calinski–Harabasz (all
    non-noise points); NaN when fewer than two clusters."""
    from sklearn.metrics import calinski_harabasz_score, davies_bouldin_score

    kept = np.flatnonzero(labels >= 0)
    if len(np.unique(labels[kept])) < 2:
        return {"silhouette": float("nan"), "davies_bouldin": float("nan"), "calinski_harabasz": float("nan")}
    scored = np.random.default_rng(seed).choice(kept, min(sample, len(kept)), replace=False)
    return {"silhouette": silhouette(features[scored], labels[scored]),
            "davies_bouldin": float(davies_bouldin_score(features[kept], labels[kept])),
            "calinski_harabasz": float(calinski_harabasz_score(features[kept], labels[kept]))}


def scored_classes(classes: np.ndarray, ignore: tuple[int, ...] = IGNORED_CLASSES) -> np.ndarray:
    """(N,) bool: the points whose class is scored (not in ``ignore``, below the user classes)."""
    classes = np.asarray(classes)
    return ~np.isin(classes, ignore) & (classes < FIRST_USER_CLASS)


@dataclass(frozen=True)
class Contingency:
    """Points counted by (cluster, class): ``clusters`` (C,) and ``classes`` (K,) their codes,
    ascending (noise −1 among the clusters), ``counts`` (C, K) int64. Tables of disjoint sets of
    points add up (``merged``), so scores against classes are exact tile by tile too."""

    clusters: np.ndarray
    classes: np.ndarray
    counts: np.ndarray

    @classmethod
    def of(cls, labels: np.ndarray, classes: np.ndarray, ignore: tuple[int, ...] = IGNORED_CLASSES) -> "Contingency":
        """The table of the points of scored classes (``scored_classes``): ``labels`` (N,), ``classes`` (N,)."""
        scored = scored_classes(classes, ignore)
        return cls.between(np.asarray(labels)[scored], np.asarray(classes)[scored])

    @classmethod
    def between(cls, first: np.ndarray, second: np.ndarray) -> "Contingency":
        """Every point counted by its codes in two labelings (N,) each: ``first`` the rows
        (``clusters``), ``second`` the columns (``classes``), as two seeds' clusterings are compared."""
        first_codes, first_index = np.unique(first, return_inverse=True)
        second_codes, second_index = np.unique(second, return_inverse=True)
        shape = (len(first_codes), len(second_codes))
        counts = np.bincount(np.ravel(first_index) * shape[1] + np.ravel(second_index), minlength=shape[0] * shape[1])
        return cls(first_codes, second_codes, counts.reshape(shape).astype(np.int64))

    def merged(self, other: "Contingency") -> "Contingency":
        clusters, classes = np.union1d(self.clusters, other.clusters), np.union1d(self.classes, other.classes)
        counts = np.zeros((len(clusters), len(classes)), dtype=np.int64)
        for table in (self, other):
            counts[np.ix_(np.searchsorted(clusters, table.clusters), np.searchsorted(classes, table.classes))] += table.counts
        return Contingency(clusters, classes, counts)


def external_metrics(labels: np.ndarray, classes: np.ndarray, ignore: tuple[int, ...] = IGNORED_CLASSES) -> dict:
    """ARI, NMI, and OA / mIoU after Hungarian (one-to-one) and majority (many-to-one) matching,
    over the points of scored classes; noise points are never matched (they count as wrong)."""
    return contingency_metrics(Contingency.of(labels, classes, ignore))


def contingency_metrics(table: Contingency) -> dict:
    """``external_metrics`` from the (cluster, class) counts alone: ARI (Hubert and Arabie's, from
    pair counts), NMI (scikit-learn's, arithmetic mean of the entropies), OA and mIoU (a class's
    IoU: its points matched to it over its points plus those matched to it)."""
    from scipy.optimize import linear_sum_assignment

    counts = table.counts
    total = int(counts.sum())
    if not total:
        raise InputError(None, "no point of a scored class: nothing to compare the clusters with")
    result = {"ari": _adjusted_rand(counts), "nmi": _normalised_mutual_information(counts),
              "scored_points": total, "scored_classes": [int(c) for c in table.classes]}
    matchable = counts.copy()
    matchable[table.clusters < 0] = 0  # noise matches no class
    rows, cols = linear_sum_assignment(-matchable)
    hungarian = np.full(len(table.clusters), -1)
    hungarian[rows] = cols
    majority = np.where(table.clusters >= 0, matchable.argmax(axis=1), -1)
    truth = counts.sum(axis=0)
    for name, mapping in (("hungarian", hungarian), ("majority", majority)):
        matched = np.zeros(len(table.classes), dtype=np.int64)       # points matched to each class …
        hits = np.zeros(len(table.classes), dtype=np.int64)          # … and of it
        mapped = mapping >= 0
        np.add.at(matched, mapping[mapped], counts[mapped].sum(axis=1))
        np.add.at(hits, mapping[mapped], counts[mapped, mapping[mapped]])
        union = matched + truth - hits
        result[f"oa_{name}"] = float(hits.sum() / total)
        result[f"miou_{name}"] = float(np.mean(np.where(union > 0, hits / np.maximum(union, 1), 0.0)))
    result["miou"] = result["miou_hungarian"]
    return result


def _adjusted_rand(counts: np.ndarray) -> float:
    """ARI of a contingency table (as scikit-learn's ``adjusted_rand_score``: 1.0 when both
    partitions are one cluster each, or every point its own)."""
    def pairs(values):
        values = values.astype(np.float64)
        return float(np.sum(values * (values - 1) / 2))

    n = counts.sum()
    if counts.shape[0] == counts.shape[1] == 1 or (counts.shape[0] == counts.shape[1] == n):
        return 1.0
    index, rows, columns = pairs(counts), pairs(counts.sum(axis=1)), pairs(counts.sum(axis=0))
    expected = rows * columns / (n * (n - 1) / 2)
    maximum = (rows + columns) / 2
    return float((index - expected) / (maximum - expected)) if maximum != expected else 1.0


def _normalised_mutual_information(counts: np.ndarray) -> float:
    """NMI of a contingency table (as scikit-learn's ``normalized_mutual_info_score``, arithmetic)."""
    from sklearn.metrics import mutual_info_score

    if counts.shape[0] == counts.shape[1] == 1:
        return 1.0

    def entropy(values):
        p = values[values > 0] / values.sum()
        return float(-np.sum(p * np.log(p)))

    classes, clusters = entropy(counts.sum(axis=0)), entropy(counts.sum(axis=1))
    mutual = float(mutual_info_score(None, None, contingency=counts))
    if classes == 0 or clusters == 0:
        return 1.0 if classes == clusters else 0.0
    return mutual / max((classes + clusters) / 2, np.finfo(np.float64).eps)


def seed_agreement_name(first: int, second: int) -> str:
    """The clustering table's column of the ARI between the labelings of seeds ``first`` < ``second``."""
    return f"ari_seed_{first}_{second}"


def seed_agreement(labelings: dict[int, np.ndarray]) -> dict[str, float]:
    """Pairwise ARI between the labelings of different seeds: ``ari_seed_42_123`` and so on."""
    from itertools import combinations

    from sklearn.metrics import adjusted_rand_score

    return {seed_agreement_name(a, b): float(adjusted_rand_score(labelings[a], labelings[b]))
            for a, b in combinations(sorted(labelings), 2)}


def tables_agreement(tables: dict[tuple[int, int], Contingency]) -> dict[str, float]:
    """``seed_agreement`` from each pair of seeds' (first, second) counts (``Contingency.between``,
    added up over disjoint sets of points: a tiled clustering's tiles)."""
    ordered = sorted(((tuple(sorted(pair)), table.counts) for pair, table in tables.items()), key=lambda item: item[0])
    return {seed_agreement_name(*pair): _adjusted_rand(counts) for pair, counts in ordered}


STAGES = ("tokenisation", "training", "embedding")


def stage_timings(embedding_seconds: dict, clustering_seconds: float) -> dict[str, float]:
    """The method's per-stage timing columns of a metrics row: tokenisation, training, embedding
    (from the embedding's ``seconds`` per stage; 0 where an encoder has no such stage, NaN where
    the stage ran but was timed within another: None), clustering and total seconds (the timed stages')."""
    row = {f"{stage} s": float("nan") if embedding_seconds.get(stage, 0.0) is None
           else float(embedding_seconds.get(stage, 0.0)) for stage in STAGES}
    row["clustering s"] = float(clustering_seconds)
    row["total s"] = float(np.nansum(list(row.values())))
    return row


def cost_row(encoder: str, clusterer: str, points: int, seconds: float, peak_ram_mb: float,
             embedding_seconds: dict) -> dict:
    """The cost row of the clustering table (what the run took, beside the scores): encoder,
    clusterer, the clustering step's seconds, peak RAM and points/s, and the per-stage timings
    (``stage_timings``)."""
    return {"encoder": encoder, "clusterer": clusterer, "seconds": seconds, "peak RAM MB": peak_ram_mb,
            "points/s": points / max(seconds, 1e-9), **stage_timings(embedding_seconds, seconds)}


def metric_names(row: dict) -> dict[str, float]:
    """The numeric entries of a table row under MLflow-safe names (``noise %`` → ``noise_percent``)."""
    return {key.replace(" ", "_").replace("%", "percent").replace("/", "_per_"): float(value)
            for key, value in row.items()
            if isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool)}


def clustering_row(features: np.ndarray, xyz: np.ndarray, classes: np.ndarray | None,
                   runs: list[ClusterParams], ignore: tuple[int, ...] = IGNORED_CLASSES) -> tuple[Clustering, dict]:
    """Cluster once per run (one per seed) and score: the first run's clustering, and its table row
    (clusters, noise %, internal scores, ARI/NMI/OA/mIoU when ``classes`` is given, the pairwise ARI
    between seeds)."""
    votes = {run.regularise_k for run in runs}
    neighbours = spatial_neighbours(xyz, votes.pop()) if len(votes) == 1 and runs[0].regularise_k > 1 else None
    clusterings = {run.seed: cluster(features, xyz, run, neighbours) for run in runs}
    first = clusterings[runs[0].seed]
    row = {"points": len(features), "clusters": first.clusters, "noise %": first.noise_percent,
           **internal_metrics(features, first.labels, runs[0].silhouette_sample, runs[0].seed)}
    if classes is not None:
        row.update({key: value for key, value in external_metrics(first.labels, classes, ignore).items()
                    if key != "scored_classes"})
    row.update(seed_agreement({seed: c.labels for seed, c in clusterings.items()}))
    return first, row
