"""Tokenisation: the cloud cut into overlapping patches, and each patch into groups.

The method's tokens are farthest-point-sampled centres with their k nearest neighbours (1,024
centres × 32 neighbours). Here the same two steps run at two levels:

1. **Patches** of the cloud: centres by farthest point sampling (``fpsample``'s bucket/kd-line
   FPS, O(N log N)), each patch the ``patch_points`` nearest points of its centre (a
   multi-threaded KD-tree). Centres are added from the points no patch holds until every point is
   in at least one patch, so every point gets an embedding; each added centre is moved to the
   uncovered point nearest the mean of the uncovered points around it, so that an added patch
   holds as many of them as it can (fewer patches, less overlap).
2. **Groups** inside each patch: ``groups`` centres by FPS over the patch's points (vectorised over
   chunks of patches in torch, the first centre the patch's own centre), each group the ``group_points``
   nearest points of the patch. An FPS order's prefix is itself an FPS, so the first ``groups // 4``
   centres are the coarser level that PointNet++ needs.

For a flight embedded in parts (``tiled_encoders``), ``local_tokens`` chooses patch centres from
an octree of cubes rather than by farthest point sampling, which no part can repeat: each choice
is made from the points near it, so a part with a wide enough halo (``local_reach``) gives its
points the whole flight's patches.

Memory is proportional to patches × patch points (and, while groups are found, to a chunk of
patches × groups × patch points); nothing is quadratic in the number of points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaussianfusion_core.errors import InputError

FPS_BUCKET_HEIGHT = 7  # fpsample's kd-line height: its documented default for ~1M points
GROUP_CHUNK = 256      # patches whose group distances are held at once
FPS_CHUNK = 2048       # patches sampled at once
MIN_POINTS = 4
TIE_SLACK = 8          # neighbours asked for beyond a local patch's size, to break ties by number


@dataclass(frozen=True)
class Tokens:
    """``patches`` (P, S) int64 point indices of each patch (its centre first); ``groups`` (P, G, K)
    int64 and ``group_centres`` (P, G) int64 positions inside the patch (0 … S − 1)."""

    patches: np.ndarray
    groups: np.ndarray
    group_centres: np.ndarray

    @property
    def patch_points(self) -> int:
        return self.patches.shape[1]


def farthest_points(xyz: np.ndarray, count: int, start: int = 0) -> np.ndarray:
    """(count,) int64 indices of a farthest point sampling of ``xyz`` (N, 3), from point ``start``."""
    import fpsample

    count = min(count, len(xyz))
    if count >= len(xyz):
        return np.arange(len(xyz), dtype=np.int64)
    points = np.ascontiguousarray(xyz, dtype=np.float32)
    height = min(FPS_BUCKET_HEIGHT, int(np.log2(len(points))))  # fpsample needs 2**h ≤ points
    return np.asarray(fpsample.bucket_fps_kdline_sampling(points, count, h=height, start_idx=start),
                      dtype=np.int64)


def fps_knn(xyz: np.ndarray, centres: int, neighbours: int, tree=None) -> tuple[np.ndarray, np.ndarray]:
    """The method's tokenisation: ``centres`` FPS centres (C,) and each one's ``neighbours``
    nearest points (C, K), int64 indices into ``xyz`` (N, 3); ``tree``: a ``cKDTree`` of ``xyz``."""
    from scipy.spatial import cKDTree

    tree = cKDTree(xyz) if tree is None else tree
    chosen = farthest_points(xyz, centres)
    k = min(neighbours, len(xyz))
    return chosen, tree.query(xyz[chosen], k=k, workers=-1)[1].reshape(len(chosen), k).astype(np.int64)


def tokenise(xyz: np.ndarray, patch_points: int, groups: int, group_points: int, overlap: float = 1.0) -> Tokens:
    """Patches and groups of ``xyz`` (N, 3), CRS units (see the module). ``overlap``: about how many
    patches hold each point. A cloud smaller than a patch is one patch of all its points, and
    groups shrink to it; fewer than ``MIN_POINTS`` points is refused."""
    from scipy.spatial import cKDTree

    n = len(xyz)
    if n < MIN_POINTS:
        raise InputError(None, f"a cloud of {n} point(s) is too small to tokenise (at least {MIN_POINTS} are needed)")
    xyz = np.asarray(xyz, dtype=np.float64)
    xyz = xyz - xyz.mean(axis=0)
    size = min(patch_points, n)
    tree = cKDTree(xyz)
    centres = farthest_points(xyz, max(1, int(np.ceil(overlap * n / size))))
    patches = _patches(tree, xyz, centres, size)
    covered = np.zeros(n, dtype=bool)
    covered[patches.ravel()] = True
    while not covered.all():
        missing = np.flatnonzero(~covered)
        extra = missing[farthest_points(xyz[missing], max(1, int(np.ceil(len(missing) / size))))]
        more = _patches(tree, xyz, _recentred(xyz, covered, _patches(tree, xyz, extra, size)), size)
        covered[more.ravel()] = True
        patches = np.concatenate([patches, more])
    group_centres = _patch_fps(xyz, patches, min(groups, size))
    return Tokens(patches, _patch_knn(xyz, patches, group_centres, min(group_points, size)), group_centres)


def _patches(tree, xyz: np.ndarray, centres: np.ndarray, size: int) -> np.ndarray:
    return tree.query(xyz[centres], k=size, workers=-1)[1].reshape(len(centres), size).astype(np.int64)


def _recentred(xyz: np.ndarray, covered: np.ndarray, balls: np.ndarray) -> np.ndarray:
    """(P,) for each ball (P, S) of point indices, the uncovered member nearest to the mean of its
    uncovered members: an added patch centred on the points it is added for, not on their edge."""
    uncovered = ~covered[balls]                                                       # (P, S)
    points = xyz[balls]                                                               # (P, S, 3)
    mean = (points * uncovered[..., None]).sum(axis=1) / uncovered.sum(axis=1)[:, None]
    distance = np.where(uncovered, ((points - mean[:, None]) ** 2).sum(axis=2), np.inf)
    return balls[np.arange(len(balls)), distance.argmin(axis=1)]


def _patch_points(xyz: np.ndarray, patches: np.ndarray, centred: bool):
    """(p, S, 3) float32 tensor of the patches' points; ``centred``: relative to each patch's
    centre (taken in float64, so that the same patch gives the same values in any frame)."""
    import torch

    points = xyz[patches]
    if centred:
        points = points - points[:, :1]
    return torch.from_numpy(points.astype(np.float32))


def _patch_fps(xyz: np.ndarray, patches: np.ndarray, count: int, centred: bool = False) -> np.ndarray:
    """(P, count) FPS positions inside each patch, all patches at once (torch, float32, the
    machine's threads), starting from position 0 (the patch centre)."""
    import torch

    chosen = torch.zeros((len(patches), count), dtype=torch.int64)
    rows = torch.arange(len(patches))
    for start in range(0, len(patches), FPS_CHUNK):
        block = slice(start, start + FPS_CHUNK)
        points = _patch_points(xyz, patches[block], centred)                   # (p, S, 3)
        distance = torch.full(points.shape[:2], float("inf"))
        picked = chosen[block]
        for step in range(1, count):
            last = points[rows[:len(points)], picked[:, step - 1]]             # (p, 3)
            distance = torch.minimum(distance, ((points - last[:, None]) ** 2).sum(dim=2))
            picked[:, step] = distance.argmax(dim=1)
    return chosen.numpy()


def _patch_knn(xyz: np.ndarray, patches: np.ndarray, centres: np.ndarray, k: int, centred: bool = False) -> np.ndarray:
    """(P, G, k) positions of each group centre's k nearest points inside its patch, nearest first
    (torch ``cdist`` + ``topk`` per chunk of patches)."""
    import torch

    out = np.empty((*centres.shape, k), dtype=np.int64)
    for start in range(0, len(patches), GROUP_CHUNK):
        block = slice(start, start + GROUP_CHUNK)
        points = _patch_points(xyz, patches[block], centred)                                  # (p, S, 3)
        anchors = torch.gather(points, 1, torch.from_numpy(centres[block])[..., None].expand(-1, -1, 3))
        nearest = torch.cdist(anchors, points).topk(k, dim=2, largest=False, sorted=True).indices
        out[block] = nearest.numpy()
    return out


def local_reach(cell: float, radius: float) -> float:
    """How far (CRS units) from a point the points that its ``local_tokens`` embedding depends on
    can lie, for cubes of edge ``cell`` and patches of ``radius`` R at most (see there):
    3R + (½√3 + max(√3, R / cell)) × cell."""
    diagonal = cell * np.sqrt(3.0)
    return float(3 * radius + diagonal / 2 + max(diagonal, radius))


def local_tokens(xyz: np.ndarray, numbers: np.ndarray, patch_points: int, groups: int, group_points: int,
                 cell: float, radius: float, needed: np.ndarray | None = None) -> Tokens:
    """Patches and groups of ``xyz`` (N, 3, CRS units, in a frame every part of the flight
    shares) that give every point what the whole flight's would, when the part holds the points
    within ``local_reach(cell, radius)`` of it: each choice is made from the points near it.
    ``numbers`` (N,) int64, the points' numbers in the flight, break ties between equal distances
    (the lower number first; quantised coordinates tie exactly).

    Each patch is the ``patch_points`` nearest points of its centre within ``radius`` R (a patch
    with fewer repeats them in order; ordered by distance, then number, the centre first), its
    groups as ``tokenise`` makes them from its own points. The centres come in three rounds:

    0. in each leaf cube of an octree over cubes of edge ``cell`` (from the frame's origin; a cube
       split while it holds more than ``patch_points`` points, so that dense ground gets small
       cubes and sparse ground large ones), its point nearest the cube's centre;
    1. in each eighth of a leaf cube holding points no patch holds yet, the one of them nearest their mean;
    2. each point no patch holds yet (there are seldom any).

    Why that reach: a patch holding a point p has its centre within R of p and its points within
    2R. Whether a point q is held after round 0 depends on the leaf cubes with points within R of
    q (their points lie within R + cell·√3 of q: each split is decided by the cube's own points)
    and on the patches' points (2R). A round-1 centre within R of p depends on its cube's points
    (within cell·√3 / 2) and whether round 0 holds them; a round-2 centre within R of p on
    whether rounds 0 and 1 hold it. Adding up: 3R + cell·√3 / 2 + max(cell·√3, R).

    ``needed`` (M,): keep only the patches that hold one of those points (a tile's own, its halo
    the context), and find groups in those alone.
    """
    n = len(xyz)
    if n < MIN_POINTS:
        raise InputError(None, f"a cloud of {n} point(s) is too small to tokenise (at least {MIN_POINTS} are needed)")
    if not (cell > 0 and radius > 0):
        raise InputError(None, f"the local tokenisation needs a cell and a radius > 0, got {cell} and {radius}")
    from scipy.spatial import cKDTree

    xyz = np.asarray(xyz, dtype=np.float64)
    numbers = np.asarray(numbers, dtype=np.int64)
    size = min(patch_points, n)
    tree = cKDTree(xyz)
    cubes, edges = _leaf_cubes(xyz, cell, size)
    centre = (cubes[:, 1:] + 0.5) * edges[:, None]
    found = [_bounded_patches(tree, xyz, numbers, _nearest_in_cells(cubes, numbers, np.arange(n),
                                                                    ((xyz - centre) ** 2).sum(axis=1)), size, radius)]
    covered = np.zeros(n, dtype=bool)
    covered[found[0].ravel()] = True
    missing = np.flatnonzero(~covered)
    if len(missing):
        halves = np.column_stack([cubes[missing, :1] + 1, np.floor(xyz[missing] / (edges[missing, None] / 2))]).astype(np.int64)
        cell_of = _rows_numbered(halves)
        mean = np.stack([np.bincount(cell_of, xyz[missing, axis]) for axis in range(3)], axis=1) \
            / np.bincount(cell_of).astype(np.float64)[:, None]
        distance = ((xyz[missing] - mean[cell_of]) ** 2).sum(axis=1)
        found.append(_bounded_patches(tree, xyz, numbers, _nearest_in_cells(halves, numbers, missing, distance), size,
                                      radius))
        covered[found[-1].ravel()] = True
        missing = np.flatnonzero(~covered)
        if len(missing):
            found.append(_bounded_patches(tree, xyz, numbers, missing, size, radius))
    patches = np.concatenate(found)
    if needed is not None:
        wanted = np.zeros(n, dtype=bool)
        wanted[needed] = True
        patches = patches[wanted[patches].any(axis=1)]
    group_centres = _patch_fps(xyz, patches, min(groups, size), centred=True)
    return Tokens(patches, _patch_knn(xyz, patches, group_centres, min(group_points, size), centred=True), group_centres)


def _leaf_cubes(xyz: np.ndarray, cell: float, most: int, depth: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Each point's cube of an octree over cubes of edge ``cell`` from the frame's origin, a cube
    split in eight while it holds more than ``most`` points (``depth`` times at most): (N, 4)
    int64 (level, the cube's integer position at that level) and (N,) its edge. Each split is
    decided by the cube's own points."""
    level = np.zeros(len(xyz), dtype=np.int64)
    cubes = np.column_stack([level, np.floor(xyz / cell)]).astype(np.int64)
    splitting = np.arange(len(xyz))
    for _ in range(depth):
        cube_of = _rows_numbered(cubes[splitting])
        splitting = splitting[np.bincount(cube_of)[cube_of] > most]
        if not len(splitting):
            break
        level[splitting] += 1
        cubes[splitting] = np.column_stack([level[splitting],
                                            np.floor(xyz[splitting] / (cell / 2.0 ** level[splitting])[:, None])])
    return cubes, cell / 2.0 ** level


def _rows_numbered(keys: np.ndarray) -> np.ndarray:
    """(N,) int64: the same number for equal rows of ``keys`` (N, K) int64, 0 … distinct rows − 1
    in their order (``np.unique(keys, axis=0, return_inverse=True)``'s, by one lexsort, several
    times faster than its sort of rows as bytes)."""
    order = np.lexsort(keys.T[::-1])
    ordered = keys[order]
    new = np.ones(len(order), dtype=bool)
    new[1:] = (ordered[1:] != ordered[:-1]).any(axis=1)
    numbered = np.empty(len(order), dtype=np.int64)
    numbered[order] = np.cumsum(new) - 1
    return numbered


def _nearest_in_cells(cells: np.ndarray, numbers: np.ndarray, candidates: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """(C,) for each cell holding some of ``candidates`` (their cells ``cells`` (M, K) and
    ``distance`` (M,), one row each), the candidate at the smallest distance, the lower number
    (of every point's ``numbers``) on a tie."""
    order = np.lexsort((numbers[candidates], distance, *cells.T[::-1]))
    cells = cells[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = (cells[1:] != cells[:-1]).any(axis=1)
    return candidates[order[first]]


def _bounded_patches(tree, xyz: np.ndarray, numbers: np.ndarray, centres: np.ndarray, size: int,
                     radius: float) -> np.ndarray:
    """(C, size) each centre's ``size`` nearest points within ``radius``, ordered by distance then
    number with the centre first, those of a patch with fewer repeated in that order. The search
    asks for ``TIE_SLACK`` more, so that points at the same distance as the last one (quantised
    coordinates tie exactly) are chosen by number, not by the tree's order."""
    k = min(size + TIE_SLACK, len(xyz))
    distance, patches = tree.query(xyz[centres], k=k, distance_upper_bound=radius, workers=-1)
    distance, patches = distance.reshape(len(centres), k), patches.reshape(len(centres), k).astype(np.int64)
    ranked = np.append(numbers, np.iinfo(np.int64).max)[patches]          # a missing neighbour is index N
    order = np.lexsort((ranked, patches != centres[:, None], distance), axis=-1)[:, :size]
    patches = np.take_along_axis(patches, order, axis=1)
    held = np.isfinite(np.take_along_axis(distance, order, axis=1)).sum(axis=1)   # ≥ 1: the centre itself
    return np.take_along_axis(patches, np.arange(size)[None, :] % held[:, None], axis=1)
