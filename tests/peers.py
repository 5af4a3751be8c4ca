"""Peer implementations the tests and the benchmarks compare against, written once."""

from __future__ import annotations

import numpy as np


def small_gicp_stages(source_xyz: np.ndarray, target_xyz: np.ndarray, start: np.ndarray, spacing: float,
                      params, registration_type: str, threads: int = 1) -> np.ndarray:
    """small-gicp (``registration_type`` GICP or PLANE_ICP) over ``register.refine``'s schedule:
    the same voxels (``params.fine_scales`` × ``spacing``, downsampled at a quarter), neighbours,
    pairing distance and stopping rule, from ``start``; returns the 4 × 4 transform."""
    import small_gicp

    current = start
    for scale in params.fine_scales:
        voxel = scale * spacing
        target_points, target_index = small_gicp.preprocess_points(target_xyz, voxel / 4, params.covariance_k, threads)
        source_points, _ = small_gicp.preprocess_points(source_xyz, voxel / 4, params.covariance_k, threads)
        current = small_gicp.align(target_points, source_points, target_index, current,
                                   registration_type=registration_type, num_threads=threads,
                                   max_correspondence_distance=params.correspondence_factor * voxel,
                                   max_iterations=50, rotation_epsilon=2e-5,
                                   translation_epsilon=1e-4 * spacing).T_target_source
    return np.asarray(current)
