"""τ: temperature normalised to 0–1 over a flight (robust percentiles or min–max)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from gaussianfusion_core.errors import InputError

TAU_METHODS = ("percentile", "minmax")


@dataclass(frozen=True)
class TauScale:
    """How °C maps to τ in 0–1 over a flight: ``percentile`` (robust, default: the ``low``–``high``
    percentiles of the flight's temperatures map to 0–1, values beyond clip) or ``minmax`` (as in
    the method: coldest → 0, hottest → 1)."""

    method: str = "percentile"
    low: float = 1.0
    high: float = 99.0

    def __post_init__(self):
        if self.method not in TAU_METHODS:
            raise InputError(None, f"unknown τ normalisation {self.method!r} (use percentile or minmax)")
        if not 0 <= self.low < self.high <= 100:
            raise InputError(None, f"τ percentiles must satisfy 0 ≤ low < high ≤ 100, got {self.low}, {self.high}")

    def bounds(self, celsius: np.ndarray) -> tuple[float, float]:
        """(°C that maps to 0, °C that maps to 1) over the finite values of ``celsius``."""
        values = np.asarray(celsius, dtype=np.float64).ravel()
        finite = values[np.isfinite(values)]
        if not len(finite):
            raise InputError(None, "no finite temperature to normalise")
        if self.method == "minmax":
            return float(finite.min()), float(finite.max())
        bottom, top = np.percentile(finite, [self.low, self.high])
        return float(bottom), float(top)

    def stored_bounds(self, files: Sequence) -> tuple[float, float]:
        """``bounds`` of the temperatures stored in ``files`` (1-D ``.npy``, one per tile, taken
        together: ``tiles.stored_percentiles``, never all of them in memory); the same values."""
        from gaussianfusion_core.tiles import stored_percentiles

        try:
            bottom, top = stored_percentiles(files, (0.0, 100.0) if self.method == "minmax" else (self.low, self.high))
        except InputError:
            raise InputError(None, "no finite temperature to normalise") from None
        return bottom, top


def normalised_temperature(celsius: np.ndarray, scale: TauScale = TauScale(),
                           over: np.ndarray | None = None) -> np.ndarray:
    """τ (float32, shape of ``celsius``) in 0–1, the bounds taken over ``over`` (the flight's
    temperatures; default ``celsius`` itself). NaN stays NaN."""
    return tau_between(celsius, scale.bounds(celsius if over is None else over))


def tau_between(celsius: np.ndarray, bounds: tuple[float, float]) -> np.ndarray:
    """τ (float32, shape of ``celsius``) in 0–1 with ``bounds`` (°C that maps to 0, to 1:
    ``TauScale.bounds`` of the flight's temperatures), clipped beyond them. NaN stays NaN."""
    bottom, top = bounds
    span = top - bottom if top > bottom else 1.0
    return np.clip((np.asarray(celsius, dtype=np.float64) - bottom) / span, 0, 1).astype(np.float32)
