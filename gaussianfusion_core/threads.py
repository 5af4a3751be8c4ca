"""Threads where their count changes the bytes: torch's, and scikit-learn k-means' OpenMP threads.

torch splits its CPU reductions and matrix products by thread count, so the same seed gives other
numbers with 2 threads than with 1 (pointnet trained 20 steps on the IGN tile: other weights and
another embedding; on this project's 2-core machine, 1 thread trained it in 1.65 s and 2 in
1.45 s). The library's torch work (encoder training and inference, splat optimisation and
rendering) therefore runs on ``TORCH_THREADS`` threads on any machine: the products do not depend
on its cores, nor on how many flights ``materialize --jobs`` runs beside each other (which, with
torch on every core in each, were 5× slower than one after the other).

scikit-learn's k-means sums its centres per OpenMP thread: 1 and 2 threads gave centres that differ
in the last bits on the same sample (autzen's geometric embedding, 20,000 points, K = 7), so
k-means runs on ``KMEANS_THREADS`` (``kmeans_threads``); two flights in parallel, each with k-means
on both cores, made those steps 3× slower.

numba's compiled loops (the rasteriser's tiles, UMAP's layout) give the same bytes on any thread
count, but OpenMP threads that wait at a barrier spin: a process beside another busy one, each
with a team of every core, lost most of its time to them (100 steps of lund's splat optimisation:
9.7 s alone, 116 s beside a UMAP and t-SNE loop; 13.2 s with numba on one thread). A process
that shares the machine with ``workers − 1`` others takes its share of the cores (``share_cores``).
"""

from __future__ import annotations

import functools
import os
from contextlib import contextmanager

#: torch's intra-op threads in the library's torch work.
TORCH_THREADS = 1
#: scikit-learn k-means' OpenMP threads.
KMEANS_THREADS = 1


def torch_threads(function):
    """Decorator: ``function`` runs with torch on ``TORCH_THREADS`` threads; the caller's count is
    restored after (torch's setting is process-wide)."""

    @functools.wraps(function)
    def pinned(*args, **kwargs):
        import torch

        before = torch.get_num_threads()
        if before == TORCH_THREADS:  # already (a render inside an optimisation step)
            return function(*args, **kwargs)
        torch.set_num_threads(TORCH_THREADS)
        try:
            return function(*args, **kwargs)
        finally:
            torch.set_num_threads(before)

    return pinned


@contextmanager
def kmeans_threads():
    """The ``with`` block's (or the decorated function's) OpenMP work (scikit-learn's k-means) on
    ``KMEANS_THREADS`` threads."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=KMEANS_THREADS, user_api="openmp"):
        yield


def share_cores(workers: int) -> int:
    """Run this process's numba loops on its share of the cores when ``workers`` processes (this
    one among them) run beside each other: ``cores // workers`` threads, at least one. Returns
    that count."""
    import numba

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    threads = max(1, min(cores // max(workers, 1), numba.config.NUMBA_NUM_THREADS))
    numba.set_num_threads(threads)
    return threads
