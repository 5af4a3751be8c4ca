"""Backend ``approximate``: °C = (raw >> 2) × 0.0625 − 273.15 from the APP3 raw frame.

Not DJI's radiometry: on the M2EA it is 1.4–2.9 °C off on average, on other cameras up to
hundreds of degrees (their raw is not in this form). It applies no measurement parameter. Used
only when a flight or a command asks for it (``approximate = true``); every product says so.
The raw frame's size comes from the raw itself: the JPEG header's size, or half of it (the
M30T's 1280 × 1024 JPEGs hold a 640 × 512 raw), or a DJI sensor size that fits.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.thermal.jpeg import frame_size, jpeg_segments

RAW_SHIFT, KELVIN_PER_COUNT, KELVIN = 2, 0.0625, 273.15
SENSOR_SIZES = ((640, 512), (1280, 1024), (320, 256), (160, 120))


class Approximation:
    name = "approximate"
    approximate = True
    description = "APPROXIMATION: °C = (raw >> 2) × 0.0625 − 273.15 (not DJI's radiometry; no measurement parameters)"

    def open(self, data: bytes, path: Path) -> "_Handle":
        segments = jpeg_segments(data, path)
        raw = b"".join(payload for marker, payload in segments if marker == 0xE3)
        width, height = frame_size(segments, path)
        candidates = [(width, height), (width // 2, height // 2), *SENSOR_SIZES]
        size = next(((w, h) for w, h in candidates if w * h * 2 == len(raw)), None)
        if size is None:
            raise InputError(path, f"corrupt thermal data: APP3 holds {len(raw)} bytes, no raw frame size fits "
                                   f"({width} × {height} × 2 = {width * height * 2} expected)")
        return _Handle(np.frombuffer(raw, dtype="<u2").reshape(size[1], size[0]))


class _Handle:
    def __init__(self, counts: np.ndarray):
        self._counts = counts

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def embedded(self) -> dict[str, float]:
        return {}

    def ranges(self) -> dict[str, tuple[float, float]]:
        return {}

    def set(self, parameters: dict[str, float]) -> None:
        return None

    def celsius(self) -> np.ndarray:
        return ((self._counts >> RAW_SHIFT) * KELVIN_PER_COUNT - KELVIN).astype(np.float32)

    def counts(self) -> np.ndarray | None:
        return self._counts
