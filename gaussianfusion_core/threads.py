"""Threads where their count changes the bytes: torch's, scikit-learn k-means' OpenMP threads and
the linear probe's OpenBLAS threads.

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
on both cores, made those steps 3× slower. scikit-learn's logistic regression, which the linear
probe fits (``encoders.probe``), runs its products on OpenBLAS's threads: pointnet's trained
embedding of the 77055_627760 tile read 0.63686 mIoU with 2 threads and 0.63639 with 1, in 32.6 s
against 14.8 s, so the probe runs on ``BLAS_THREADS`` (``blas_threads``). Beside another test
worker, the slow suite's probe cases went from 465 s for four to 158 s for six.

numba's compiled loops (the rasteriser's tiles, UMAP's layout) give the same bytes on any thread
count, but OpenMP threads that wait at a barrier spin: a process beside another busy one, each
with a team of every core, lost most of its time to them (100 steps of lund's splat optimisation:
9.7 s alone, 116 s beside a UMAP and t-SNE loop; 13.2 s with numba on one thread). A process
that shares the machine with ``workers − 1`` others takes its share of the cores (``share_cores``).

Threads that wait spin too: OpenMP's (scikit-learn, pgeof, COLMAP, torch's runtime) and
OpenBLAS's, each for a while after its work, on cores another process needs. Processes that run
beside each other get ``SIDE_BY_SIDE_ENVIRONMENT`` before they load those libraries: waiting
threads sleep at once. It changes no thread count, so no bytes. A clean ``make demo`` on 2 cores
(two flights at once), one run each: 210.7 s without it, 194.0 s with ``OMP_WAIT_POLICY`` alone,
182.5 s with both (runs vary by about 10 % on that machine).
"""

from __future__ import annotations

import functools
import os
from contextlib import contextmanager

#: torch's intra-op threads in the library's torch work.
TORCH_THREADS = 1
#: scikit-learn k-means' OpenMP threads.
KMEANS_THREADS = 1
#: OpenBLAS's threads in the linear probe.
BLAS_THREADS = 1
#: The environment of processes that run beside each other (``materialize --jobs`` workers, the
#: test workers): OpenMP's waiting threads sleep rather than spin (``OMP_WAIT_POLICY``), and
#: OpenBLAS's spin 2⁴ cycles rather than 2²⁸ before they sleep (``OPENBLAS_THREAD_TIMEOUT``).
SIDE_BY_SIDE_ENVIRONMENT = {"OMP_WAIT_POLICY": "PASSIVE", "OPENBLAS_THREAD_TIMEOUT": "4"}


def side_by_side_environment() -> None:
    """Set ``SIDE_BY_SIDE_ENVIRONMENT`` in this process's environment, where not set already, so
    that child processes started after (and libraries this process loads after) take it."""
    for name, value in SIDE_BY_SIDE_ENVIRONMENT.items():
        os.environ.setdefault(name, value)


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


@contextmanager
def blas_threads():
    """The ``with`` block's (or the decorated function's) BLAS work on ``BLAS_THREADS`` threads."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=BLAS_THREADS, user_api="blas"):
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
