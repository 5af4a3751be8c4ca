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


def _patch_fps(xyz: np.ndarray, patches: np.ndarray, count: int) -> np.ndarray:
    """(P, count) FPS positions inside each patch, all patches at once (torch, float32, the
    machine's threads), starting from position 0 (the patch centre)."""
    import torch

    chosen = torch.zeros((len(patches), count), dtype=torch.int64)
    rows = torch.arange(len(patches))
    for start in range(0, len(patches), FPS_CHUNK):
        block = slice(start, start + FPS_CHUNK)
        points = torch.from_numpy(xyz[patches[block]].astype(np.float32))      # (p, S, 3)
        distance = torch.full(points.shape[:2], float("inf"))
        picked = chosen[block]
        for step in range(1, count):
            last = points[rows[:len(points)], picked[:, step - 1]]             # (p, 3)
            distance = torch.minimum(distance, ((points - last[:, None]) ** 2).sum(dim=2))
            picked[:, step] = distance.argmax(dim=1)
    return chosen.numpy()


def _patch_knn(xyz: np.ndarray, patches: np.ndarray, centres: np.ndarray, k: int) -> np.ndarray:
    """(P, G, k) positions of each group centre's k nearest points inside its patch, nearest first
    (torch ``cdist`` + ``topk`` per chunk of patches)."""
    import torch

    out = np.empty((*centres.shape, k), dtype=np.int64)
    for start in range(0, len(patches), GROUP_CHUNK):
        block = slice(start, start + GROUP_CHUNK)
        points = torch.from_numpy(xyz[patches[block]].astype(np.float32))                    # (p, S, 3)
        anchors = torch.gather(points, 1, torch.from_numpy(centres[block])[..., None].expand(-1, -1, 3))
        nearest = torch.cdist(anchors, points).topk(k, dim=2, largest=False, sorted=True).indices
        out[block] = nearest.numpy()
    return out
