"""Where a photo or a radiometric frame was taken and by which camera: EXIF and DJI XMP.

Every DJI frame — RGB photos, DJI R-JPEGs and the FLIR-format frames of the Zenmuse XT/XT2 —
carries the camera in EXIF (Make, Model) and the position in the EXIF GPS block; DJI adds
``drone-dji:`` XMP tags: latitude, longitude, absolute and relative altitude, gimbal and
aircraft yaw/pitch/roll and, on cameras with a laser rangefinder (M30T, M4T, H20T/H30T), the
rangefinder's status and target distance. ``read_pose`` (or ``camera_and_pose``, with the
camera) gathers them into a ``FramePose``; a
field the file does not record is None, never 0.

Altitudes: the EXIF ``GPSAltitude`` and DJI's ``AbsoluteAltitude`` come from the aircraft's GNSS
(often tens of metres off for drones without RTK); ``RelativeAltitude`` is barometric, above the
take-off point. ``FramePose.altitude(mode, takeoff)`` picks one of them (see ``ALTITUDE_MODES``).
"""

from __future__ import annotations

import io
import re
from dataclasses import asdict, dataclass

ALTITUDE_MODES = ("absolute", "relative")
_XMP_VALUE = re.compile(rb'drone-dji:(\w+)="([^"]*)"')
_XMP_ELEMENT = re.compile(rb"<drone-dji:(\w+)>([^<]*)</drone-dji:\1>")
_XMP_MODEL = re.compile(rb'tiff:Model="([^"]*)"')
_XMP_MAKE = re.compile(rb'tiff:Make="([^"]*)"')
EXIF_MAKE, EXIF_MODEL, EXIF_GPS_IFD = 0x010F, 0x0110, 0x8825


@dataclass(frozen=True)
class FramePose:
    """Position (WGS 84 degrees; altitudes in metres) and attitude (degrees) of one frame.

    ``absolute_altitude``: DJI XMP ``AbsoluteAltitude``, else EXIF ``GPSAltitude``;
    ``relative_altitude``: above the take-off point; ``rangefinder_distance``: the laser
    rangefinder's target distance (m) when its status is Normal."""

    latitude: float | None = None
    longitude: float | None = None
    absolute_altitude: float | None = None
    relative_altitude: float | None = None
    gimbal_yaw: float | None = None
    gimbal_pitch: float | None = None
    gimbal_roll: float | None = None
    flight_yaw: float | None = None
    flight_pitch: float | None = None
    flight_roll: float | None = None
    rangefinder_status: str | None = None
    rangefinder_distance: float | None = None
    position_source: str | None = None

    @property
    def has_position(self) -> bool:
        return self.latitude is not None and self.longitude is not None

    def altitude(self, mode: str = "absolute", takeoff_altitude: float = 0.0) -> float | None:
        """The altitude georeferencing uses: ``absolute`` (GNSS) or ``relative`` + the take-off
        altitude (m, in the same vertical datum the user wants the cloud in)."""
        if mode == "relative":
            return None if self.relative_altitude is None else self.relative_altitude + takeoff_altitude
        return self.absolute_altitude

    def as_dict(self) -> dict:
        return asdict(self)


def xmp_fields(data: bytes) -> dict[str, str]:
    """Every ``drone-dji:`` XMP property of a JPEG's bytes (attribute and element forms)."""
    found = {key.decode(): value.decode("utf-8", "replace") for key, value in _XMP_ELEMENT.findall(data)}
    found.update({key.decode(): value.decode("utf-8", "replace") for key, value in _XMP_VALUE.findall(data)})
    return found


def camera_and_pose(data: bytes) -> tuple[str | None, str | None, FramePose]:
    """(Make, Model, FramePose) of an image's bytes, its EXIF parsed once."""
    exif, gps = _exif(data)
    return (*_make_model(data, exif), _pose(data, gps))


def _make_model(data: bytes, exif: dict) -> tuple[str | None, str | None]:
    """(Make, Model) from EXIF, else from the XMP ``tiff:`` tags; None where neither says."""
    make, model = exif.get(EXIF_MAKE), exif.get(EXIF_MODEL)
    if make is None and (found := _XMP_MAKE.search(data)):
        make = found.group(1).decode("utf-8", "replace")
    if model is None and (found := _XMP_MODEL.search(data)):
        model = found.group(1).decode("utf-8", "replace")
    return _clean(make), _clean(model)


def read_pose(data: bytes) -> FramePose:
    """The frame's ``FramePose`` from DJI XMP, filled in from the EXIF GPS block."""
    return _pose(data, _exif(data)[1])


def _pose(data: bytes, gps: dict) -> FramePose:
    xmp = xmp_fields(data)
    latitude, longitude = _number(xmp, "GpsLatitude", "Latitude"), _number(xmp, "GpsLongitude", "Longitude")
    source = "DJI XMP" if latitude is not None and longitude is not None else None
    exif_altitude = None
    if gps:
        if source is None and 2 in gps and 4 in gps:
            latitude, longitude = _degrees(gps[2], gps.get(1, "N")), _degrees(gps[4], gps.get(3, "E"))
            source = "EXIF GPS"
        if 6 in gps:
            below_sea_level = gps.get(5) in (b"\x01", 1)
            exif_altitude = -float(gps[6]) if below_sea_level else float(gps[6])
    absolute = _number(xmp, "AbsoluteAltitude")
    status = xmp.get("LRFStatus")
    distance = _number(xmp, "LRFTargetDistance")
    if status is None or status.lower() != "normal" or distance is None or distance <= 0:
        distance = None
    return FramePose(
        latitude=latitude, longitude=longitude,
        absolute_altitude=absolute if absolute is not None else exif_altitude,
        relative_altitude=_number(xmp, "RelativeAltitude"),
        gimbal_yaw=_number(xmp, "GimbalYawDegree"), gimbal_pitch=_number(xmp, "GimbalPitchDegree"),
        gimbal_roll=_number(xmp, "GimbalRollDegree"), flight_yaw=_number(xmp, "FlightYawDegree"),
        flight_pitch=_number(xmp, "FlightPitchDegree"), flight_roll=_number(xmp, "FlightRollDegree"),
        rangefinder_status=status, rangefinder_distance=distance, position_source=source)


def _exif(data: bytes) -> tuple[dict, dict]:
    """The EXIF IFD0 and GPS IFD of an image's bytes; {} where it has none or is unreadable."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as image:
            exif = image.getexif()
            return dict(exif), dict(exif.get_ifd(EXIF_GPS_IFD))
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError):
        return {}, {}


def _clean(value) -> str | None:
    if value is None:
        return None
    text = (value.decode("utf-8", "replace") if isinstance(value, bytes) else str(value)).strip("\x00 ").strip()
    return text or None


def _number(fields: dict[str, str], *names: str) -> float | None:
    for name in names:
        try:
            return float(fields[name])
        except (KeyError, ValueError):
            continue
    return None


def _degrees(value, ref) -> float | None:
    try:
        d, m, s = (float(v) for v in value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    ref = ref.decode() if isinstance(ref, bytes) else ref
    return (-1 if str(ref).upper().startswith(("S", "W")) else 1) * (d + m / 60 + s / 3600)
