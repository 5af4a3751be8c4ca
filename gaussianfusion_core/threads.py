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
"""

from __future__ import annotations

import functools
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
