"""Splats as Niantic's SPZ: versions 2 and 3 (one gzip stream) and 4 (zstd streams), read and written.

The payload, per attribute for all splats in turn (little-endian), as the reference library
(nianticlabs/spz, ``load-spz.cc``) packs it:

- positions: 3 × 24-bit signed fixed point, ``fractional_bits`` after the point (12, 1/4096 unit,
  unless the extent needs fewer);
- alphas: round(sigmoid(opacity logit) × 255);
- colours: round(DC × 0.15 × 255 + 127.5) per channel (a "wide" RGB);
- scales: round((log-scale + 10) × 16) per axis;
- rotations: version 2, the quaternion's x, y, z as round((q + 1) × 127.5) with w ≥ 0; versions
  3–4, "smallest three": 2 bits for the index of the largest component (in x, y, z, w order) and
  a sign bit + 9-bit magnitude (over 1/√2) for each other one, 32 bits in all;
- SH rest: round(c × 128) + 128 per coefficient, coefficient-major, snapped to buckets of 8
  (degree 1) or 16 (degrees 2–3).

Version 2–3 files are a 16-byte header (magic ``NGSP``, version, count, SH degree, fractional
bits, flags, reserved) and that payload, gzipped. Version 4 is an uncompressed 32-byte header
(the same fields, then the number of streams and the table's offset), a table of (compressed,
uncompressed) u64 sizes, and one zstd stream per attribute (``zstandard``).

An alpha byte of 0 or 255 reads as 0.5/255 or 254.5/255 (the reference's inverse sigmoid would be
infinite). Coordinates are kept as stored (no axis convention is converted, the reference library's default
and gsply's); SPZ keeps the antialiased flag but has no origin, CRS or extras, so those are lost on writing (centres are
written relative to the origin).
"""

from __future__ import annotations

import gzip
import struct
import zlib
from pathlib import Path

import numpy as np

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.atomic import atomic_path
from gaussianfusion_core.splat.gaussians import SH_REST, Splats, logit, sigmoid

MAGIC = 0x5053474E
COLOUR_SCALE = 0.15
FLAG_ANTIALIASED = 0x1
VERSIONS = (2, 3, 4)
MAX_POINTS = 100_000_000
_SQRT1_2 = np.float32(0.7071067811865476)
_HEADER_V3 = struct.Struct("<IIIBBBB")       # 16 bytes
_HEADER_V4 = struct.Struct("<IIIBBBBI12x")   # 32 bytes


def write_splats_spz(splats: Splats, path: str | Path, version: int = 3) -> Path:
    """Write ``splats`` as SPZ ``version`` (2, 3 or 4) to ``path``, atomically."""
    if version not in VERSIONS:
        raise InputError(path, f"SPZ version {version} cannot be written (use {', '.join(map(str, VERSIONS))})")
    bits = _fractional_bits(splats.centres)
    sections = _pack(splats, bits, version)
    header = (MAGIC, version, len(splats), splats.sh_degree, bits, FLAG_ANTIALIASED if splats.antialiased else 0)
    if version < 4:
        data = gzip.compress(_HEADER_V3.pack(*header, 0) + b"".join(sections), compresslevel=6, mtime=0)
    else:
        import zstandard

        sections = [section for section in sections if section]
        streams = [zstandard.ZstdCompressor(level=12).compress(section) for section in sections]
        table = b"".join(struct.pack("<QQ", len(stream), len(section)) for stream, section in zip(streams, sections))
        data = _HEADER_V4.pack(*header, len(streams), _HEADER_V4.size) + table + b"".join(streams)
    path = Path(path)
    with atomic_path(path) as temporary:
        temporary.write_bytes(data)
    return path


def read_splats_spz(path: str | Path) -> Splats:
    """Splats from an SPZ file of version 2, 3 or 4; anything else is an error naming the file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    raw = path.read_bytes()
    if raw[:2] == b"\x1f\x8b":
        try:
            payload = gzip.decompress(raw)
        except (OSError, EOFError, ValueError, zlib.error) as error:
            raise InputError(path, f"not a readable gzip stream ({error})") from None
        if len(payload) < _HEADER_V3.size:
            raise InputError(path, "SPZ header truncated")
        magic, version, count, degree, bits, flags, _ = _HEADER_V3.unpack_from(payload)
        _check_header(path, magic, version, count, degree, (1, 2, 3))
        if version == 1:
            raise InputError(path, "SPZ version 1 (float16 positions, never released) is not supported")
        body = memoryview(payload)[_HEADER_V3.size:]
    elif len(raw) >= _HEADER_V4.size and struct.unpack_from("<I", raw)[0] == MAGIC:
        magic, version, count, degree, bits, flags, streams, table = _HEADER_V4.unpack_from(raw)
        _check_header(path, magic, version, count, degree, (4,))
        body = _zstd_body(path, raw, streams, table)
    else:
        raise InputError(path, "not an SPZ file (neither gzip nor an NGSP header)")
    if not 0 <= bits <= 23:
        raise InputError(path, f"SPZ fractional bits {bits} outside 0–23")
    sizes = _section_sizes(count, SH_REST[degree], version)
    if len(body) != sum(sizes):
        raise InputError(path, f"SPZ payload holds {len(body)} bytes, {sum(sizes)} expected for {count} splats")
    sections, start = [], 0
    for size in sizes:
        sections.append(np.frombuffer(body[start:start + size], dtype=np.uint8))
        start += size
    return _unpack(sections, count, SH_REST[degree], bits, version, bool(flags & FLAG_ANTIALIASED))


def _check_header(path, magic, version, count, degree, versions) -> None:
    if magic != MAGIC:
        raise InputError(path, f"not an SPZ file (magic 0x{magic:08x}, expected 0x{MAGIC:08x})")
    if version not in versions:
        raise InputError(path, f"SPZ version {version} is not supported (2, 3 and 4 are)")
    if count > MAX_POINTS:
        raise InputError(path, f"SPZ header claims {count} splats (more than {MAX_POINTS:,})")
    if degree not in SH_REST:
        raise InputError(path, f"SPZ spherical-harmonic degree {degree} is not 0–3")


def _zstd_body(path, raw: bytes, streams: int, table: int) -> bytes:
    import zstandard

    end = table + 16 * streams
    if table < _HEADER_V4.size or end > len(raw):
        raise InputError(path, "SPZ v4 stream table lies outside the file")
    parts, offset = [], end
    for index in range(streams):
        compressed, size = struct.unpack_from("<QQ", raw, table + 16 * index)
        if offset + compressed > len(raw):
            raise InputError(path, f"SPZ v4 stream {index} runs past the end of the file")
        try:
            part = zstandard.ZstdDecompressor().decompress(raw[offset:offset + compressed], max_output_size=size)
        except zstandard.ZstdError as error:
            raise InputError(path, f"SPZ v4 stream {index} does not decompress ({error})") from None
        if len(part) != size:
            raise InputError(path, f"SPZ v4 stream {index} gives {len(part)} bytes, its table says {size}")
        parts.append(part)
        offset += compressed
    return b"".join(parts)


def _section_sizes(count: int, rest: int, version: int) -> list[int]:
    """Bytes of positions, alphas, colours, scales, rotations, SH."""
    return [9 * count, count, 3 * count, 3 * count, (3 if version == 2 else 4) * count, 3 * rest * count]


def _fractional_bits(centres: np.ndarray) -> int:
    """12 (the reference's 1/4096 unit) unless the largest |coordinate| needs fewer to fit 24 bits."""
    extent = float(np.abs(centres).max()) if len(centres) else 0.0
    bits = 12 if extent == 0 else min(12, 22 - int(np.floor(np.log2(extent))))
    if bits < 0:
        raise InputError(None, f"a splat centre {extent:.0f} units from the origin cannot be held by SPZ's 24-bit positions")
    return bits


def _pack(splats: Splats, bits: int, version: int) -> list[bytes]:
    fixed = np.round(splats.centres * (1 << bits)).astype("<i4")
    positions = fixed.view(np.uint8).reshape(-1, 4)[:, :3]
    alphas = _bytes(sigmoid(splats.opacity_logits.astype(np.float64)) * 255.0)
    colours = _bytes(splats.sh_dc * (COLOUR_SCALE * 255.0) + 127.5)
    scales = _bytes((splats.log_scales + 10.0) * 16.0)
    xyzw = splats.quaternions[:, [1, 2, 3, 0]].astype(np.float64)
    rotations = _first_three(xyzw) if version == 2 else _smallest_three(xyzw)
    rest = splats.sh_rest.astype(np.float64)
    quantised = np.round(rest * 128.0) + 128.0
    bucket = np.where(np.arange(rest.shape[1]) < 3, 8, 16)[None, :, None]
    sh = np.clip((quantised + bucket // 2) // bucket * bucket, 0, 255).astype(np.uint8)
    return [positions.tobytes(), alphas.tobytes(), colours.tobytes(), scales.tobytes(), rotations.tobytes(), sh.tobytes()]


def _unpack(sections: list[np.ndarray], count: int, rest: int, bits: int, version: int, antialiased: bool) -> Splats:
    positions, alphas, colours, scales, rotations, sh = sections
    wide = np.zeros((count * 3, 4), dtype=np.uint8)
    wide[:, :3] = positions.reshape(-1, 3)
    wide[:, 3] = np.where(wide[:, 2] & 0x80, 0xFF, 0)                     # sign extension of 24 bits
    centres = wide.view("<i4").reshape(count, 3).astype(np.float64) / (1 << bits)
    alpha = np.clip(alphas.astype(np.float64) / 255.0, 0.5 / 255, 1 - 0.5 / 255)
    xyzw = (_from_first_three(rotations.reshape(count, 3)) if version == 2
            else _from_smallest_three(rotations.view("<u4")))
    return Splats(centres=centres, log_scales=scales.reshape(count, 3) / 16.0 - 10.0,
                  quaternions=xyzw[:, [3, 0, 1, 2]], opacity_logits=logit(alpha),
                  sh_dc=(colours.reshape(count, 3) / 255.0 - 0.5) / COLOUR_SCALE,
                  sh_rest=(sh.reshape(count, rest, 3).astype(np.float32) - 128.0) / 128.0 if rest else None,
                  antialiased=antialiased)


def _bytes(values: np.ndarray) -> np.ndarray:
    return np.clip(np.round(values), 0, 255).astype(np.uint8)


def _first_three(xyzw: np.ndarray) -> np.ndarray:
    unit = xyzw / np.linalg.norm(xyzw, axis=1, keepdims=True)
    unit *= np.where(unit[:, 3:] < 0, -1.0, 1.0)
    return _bytes((unit[:, :3] + 1.0) * 127.5)


def _from_first_three(packed: np.ndarray) -> np.ndarray:
    xyz = packed.astype(np.float64) / 127.5 - 1.0
    w = np.sqrt(np.maximum(0.0, 1.0 - (xyz ** 2).sum(axis=1)))
    return np.concatenate([xyz, w[:, None]], axis=1)


def _smallest_three(xyzw: np.ndarray) -> np.ndarray:
    """(N, 4) x, y, z, w → (N,) uint32 little-endian words (index in the top 2 bits, then the other
    components in order, each a sign bit and 9 bits of |q| / (1/√2))."""
    unit = xyzw / np.linalg.norm(xyzw, axis=1, keepdims=True)
    largest = np.abs(unit).argmax(axis=1)
    unit *= np.where(unit[np.arange(len(unit)), largest] < 0, -1.0, 1.0)[:, None]
    word = largest.astype(np.uint32)
    for component in range(4):
        others = largest != component
        magnitude = np.floor(511.0 * np.abs(unit[:, component]) / _SQRT1_2 + 0.5).astype(np.uint32)
        code = ((unit[:, component] < 0).astype(np.uint32) << 9) | np.minimum(magnitude, 511)
        word = np.where(others, (word << 10) | code, word)
    return word.astype("<u4")


def _from_smallest_three(words: np.ndarray) -> np.ndarray:
    word = words.astype(np.uint32)
    largest = (word >> 30).astype(np.int64)
    out = np.zeros((len(word), 4))
    for component in (3, 2, 1, 0):
        others = largest != component
        value = _SQRT1_2 * (word & 511).astype(np.float64) / 511.0
        value = np.where((word >> 9) & 1, -value, value)
        out[:, component] = np.where(others, value, 0.0)
        word = np.where(others, word >> 10, word)
    out[np.arange(len(out)), largest] = np.sqrt(np.maximum(0.0, 1.0 - (out ** 2).sum(axis=1)))
    return out
