"""JPEG header segments, as the radiometric formats use them (DJI APP3/APP4, FLIR APP1)."""

from __future__ import annotations

import struct
from pathlib import Path

from gaussianfusion_core.errors import InputError

SOF_MARKERS = {0xC0, 0xC1, 0xC2}


def jpeg_segments(data: bytes, path: Path) -> list[tuple[int, bytes]]:
    """(marker, payload) of each JPEG header segment up to the start of scan."""
    segments, position = [], 2
    while position + 4 <= len(data):
        if data[position] != 0xFF:
            raise InputError(path, f"corrupt JPEG: no segment marker at byte {position}")
        marker = data[position + 1]
        if marker == 0xDA:  # start of scan: the header is over
            return segments
        length = struct.unpack(">H", data[position + 2:position + 4])[0]
        if position + 2 + length > len(data):
            raise InputError(path, "corrupt JPEG: a segment runs past the end of the file")
        segments.append((marker, data[position + 4:position + 2 + length]))
        position += 2 + length
    raise InputError(path, "corrupt JPEG: truncated before the image data")



def frame_size(segments, path: Path) -> tuple[int, int]:
    for marker, payload in segments:
        if marker in SOF_MARKERS:
            height, width = struct.unpack(">HH", payload[1:5])
            return width, height
    raise InputError(path, "corrupt JPEG: no frame header")
