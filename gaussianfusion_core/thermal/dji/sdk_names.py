"""The DJI Thermal SDK's names of the measurement parameters (``dirp_measurement_params_t``, field
order) and ours; humidity is a percent and temperatures °C on both sides."""

from __future__ import annotations

#: Ours → the SDK's, in the order of ``dirp_measurement_params_t``.
SDK_FIELDS = {"distance": "distance", "humidity": "humidity", "emissivity": "emissivity",
              "reflected_temperature": "reflection", "ambient_temperature": "ambient_temp"}


def from_sdk(values: dict[str, float]) -> dict[str, float]:
    """SDK names → ours."""
    return {ours: float(values[theirs]) for ours, theirs in SDK_FIELDS.items() if theirs in values}


def present_ranges(ranges: dict[str, tuple[float, float]]) -> dict[str, tuple[float, float]]:
    """Our name → (min, max) for the parameters the camera has; the SDK gives (0, 0) for the
    others (the H20T and XT S have no ambient temperature)."""
    found = {}
    for ours, theirs in SDK_FIELDS.items():
        low, high = (float(v) for v in ranges[theirs])
        if (low, high) != (0.0, 0.0):
            found[ours] = (low, high)
    return found
