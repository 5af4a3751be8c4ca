"""Fuzzing the readers: every reader of a file format, a small real seed file for it, and the
mutations hypothesis draws from the seed. Shared by ``tests/test_fuzz.py`` (a short seeded run in
the default suite) and ``benchmarks/fuzz.py`` (10,000 cases per reader).

A case is the seed with a few bytes overwritten, a few integer fields (anywhere in the first 512
bytes, either byte order) set to extreme values such as 10⁹ or 2³¹ − 1 (a LAS header claiming 10⁹
points in a small file), and optionally cut short. The reader must return, or raise the project's
``GaussianFusionError`` (one line naming the file): any other exception, a crash or a hang is a
finding. Seeds are built from the real fixtures, small so that a case takes milliseconds.
"""

from __future__ import annotations

import io
import shutil
import struct
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Callable

import numpy as np
from hypothesis import strategies as st

from gaussianfusion_core.errors import GaussianFusionError

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "fixtures"
FLIGHTS = FIXTURES / "flights"
EXTREMES = (0, 1, 255, 65535, 2 ** 31 - 1, 2 ** 32 - 1, 10 ** 9, 2 ** 63 - 1, -1)


@dataclass
class FuzzTarget:
    """``read(path)`` of a file named ``file_name`` made from ``make_seed()``; ``companions()``
    gives the other files the reader needs beside it (name → bytes, not mutated)."""

    name: str
    file_name: str
    make_seed: Callable[[], bytes]
    read: Callable[[Path], object]
    companions: Callable[[], dict[str, bytes]] = field(default=dict)

    @cached_property
    def seed(self) -> bytes:
        return self.make_seed()

    @cached_property
    def beside(self) -> dict[str, bytes]:
        return self.companions()

    def run(self, data: bytes, folder: Path) -> str:
        """Read ``data`` as this target's file in ``folder`` (emptied first): ``read``, or
        ``refused`` with the project's input error; anything else propagates."""
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        for name, content in self.beside.items():
            (folder / name).write_bytes(content)
        (folder / self.file_name).write_bytes(data)
        try:
            self.read(folder / self.file_name)
        except GaussianFusionError as error:
            assert "\n" not in str(error), error        # one line
            return "refused"
        return "read"


def mutations(size: int) -> st.SearchStrategy[tuple]:
    """Edits of a seed of ``size`` bytes: up to 8 bytes overwritten, up to 3 integer fields set to
    extremes, maybe a cut. Hypothesis draws (and shrinks) only these small tuples; ``mutated``
    applies them, so a large seed is not kept per case."""
    overwrite = st.lists(st.tuples(st.integers(0, size - 1), st.integers(0, 255)), max_size=8)
    fields = st.lists(st.tuples(st.integers(0, max(0, min(size, 512) - 8)), st.sampled_from(EXTREMES),
                                st.sampled_from(["<i", ">i", "<I", ">I", "<q", "<H", ">H"])), max_size=3)
    return st.tuples(overwrite, fields, st.one_of(st.none(), st.integers(0, size)))


def mutated(seed: bytes, edits: tuple) -> bytes:
    """``seed`` with ``edits`` (from ``mutations``) applied."""
    bytes_, integers, length = edits
    data = bytearray(seed)
    for position, value in bytes_:
        data[position] = value
    for position, value, code in integers:
        bits = struct.calcsize(code) * 8
        value = max(-(2 ** (bits - 1)), min(value, 2 ** (bits - 1) - 1)) if code[1] in "iq" else value % 2 ** bits
        packed = struct.pack(code, value)
        data[position:position + len(packed)] = packed
    return bytes(data[:length] if length is not None else data)


# --- seeds -----------------------------------------------------------------------------------------

def _las_seed(compress: bool) -> bytes:
    import laspy

    las = laspy.read(FLIGHTS / "autzen" / "autzen_trim.las")
    small = laspy.LasData(las.header)
    small.points = las.points[:300].copy()
    buffer = io.BytesIO()
    small.write(buffer, do_compress=compress)
    return buffer.getvalue()


def _ply_seed() -> bytes:
    from gaussianfusion_core.io import read_cloud, write_ply

    cloud = read_cloud(FLIGHTS / "autzen" / "autzen_trim.las").subsample(200, seed=0)
    return _written(lambda path: write_ply(cloud, path), "seed.ply")


def _geotiff_seed() -> bytes:
    import rasterio
    from rasterio.windows import Window

    with rasterio.open(FLIGHTS / "ign-77055-627760" / "test_data_rgb.tif") as source:
        window = Window(0, 0, 24, 24)
        profile = source.profile | {"width": 24, "height": 24, "transform": source.window_transform(window),
                                    "compress": None, "tiled": False}
        data = source.read(window=window)
    return _written(lambda path: _write_raster(path, profile, data), "seed.tif")


def _write_raster(path: Path, profile: dict, data: np.ndarray) -> None:
    import rasterio

    with rasterio.open(path, "w", **profile) as target:
        target.write(data)


def _temperature_tiff_seed() -> bytes:
    from gaussianfusion_core.io.raster import write_single_band_tiff
    from gaussianfusion_core.thermal import read_thermal

    celsius = read_thermal(FLIGHTS / "thermal-m2ea" / "frames" / "DJI_20250117111343_0139_T.JPG").celsius[:32, :32]
    return _written(lambda path: write_single_band_tiff(celsius.astype(np.float32), path), "seed.tif")


def _splat_seed(suffix: str) -> bytes:
    from gaussianfusion_core.io import read_cloud
    from gaussianfusion_core.splat.files import write_splats
    from gaussianfusion_core.splat.initialise import splats_from_cloud

    splats = splats_from_cloud(read_cloud(FLIGHTS / "autzen" / "autzen_trim.las").subsample(60, seed=0))
    return _written(lambda path: write_splats(splats, path), f"seed{suffix}")


def _written(write: Callable[[Path], object], name: str) -> bytes:
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / name
        write(path)
        return path.read_bytes()


def _world_file_companions() -> dict[str, bytes]:
    """A 32 × 32 crop of autzen's orthophoto as PNG, for the world file being fuzzed."""
    from PIL import Image

    image = Image.open(FLIGHTS / "autzen" / "autzen.jpg").crop((0, 0, 32, 32))
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return {"ortho.png": buffer.getvalue()}


def _colmap_companions(fuzzed: str) -> Callable[[], dict[str, bytes]]:
    model = FIXTURES / "splats" / "lund_model"
    return lambda: {path.name: path.read_bytes() for path in model.iterdir() if path.name != fuzzed}


# --- readers -------------------------------------------------------------------------------------

def _read_cloud(path: Path):
    from gaussianfusion_core.io import read_cloud

    return read_cloud(path)


def _read_raster(path: Path):
    from gaussianfusion_core.io import read_raster

    return read_raster(path)


def _read_world_file_raster(path: Path):
    from gaussianfusion_core.io import read_raster

    return read_raster(path.with_name("ortho.png"))


def _read_thermal(path: Path):
    from gaussianfusion_core.thermal import read_thermal

    return read_thermal(path, scale=None)


def _read_manifest(path: Path):
    from gaussianfusion_core.flight import load_manifest

    return load_manifest(path)


def _read_splats(path: Path):
    from gaussianfusion_core.splat.files import read_splats

    return read_splats(path)


def _read_colmap(path: Path):
    from gaussianfusion_core.splat.frames import read_colmap_model

    return read_colmap_model(path.parent)


def _read_weights(path: Path):
    from gaussianfusion_core.encoders import get_encoder
    from gaussianfusion_core.encoders.training import load

    return load(get_encoder("point_mae"), path)


def _weights_seed() -> bytes:
    """Point-MAE weights trained 2 steps on 2,000 real points of the IGN tile (a small model)."""
    from gaussianfusion_core.encoders import encoder_params, get_encoder
    from gaussianfusion_core.encoders.training import train, weights_bytes
    from gaussianfusion_core.io import read_cloud

    tile = read_cloud(FLIGHTS / "ign-77055-627760" / "test_data_77055_627760_LA93_IGN69.laz")
    corner = tile.select(np.sort(np.argsort(tile.xyz[:, 0] + tile.xyz[:, 1])[:2000]))
    params = encoder_params("point_mae", steps=2, batch_patches=2, patch_points=128, groups=8, group_points=16,
                            width=16, heads=2)
    return weights_bytes(train(get_encoder("point_mae"), params, corner))


def _manifest_seed() -> bytes:
    return (FLIGHTS / "ign-77055-627760" / "flight.toml").read_bytes()


def _manifest_companions() -> dict[str, bytes]:
    folder = FLIGHTS / "ign-77055-627760"
    return {path.name: b"" for path in folder.iterdir() if path.suffix in (".laz", ".tif")}


TARGETS = {target.name: target for target in [
    FuzzTarget("las", "cloud.las", lambda: _las_seed(False), _read_cloud),
    FuzzTarget("laz", "cloud.laz", lambda: _las_seed(True), _read_cloud),
    FuzzTarget("ply", "cloud.ply", _ply_seed, _read_cloud),
    FuzzTarget("geotiff", "ortho.tif", _geotiff_seed, _read_raster),
    FuzzTarget("world_file", "ortho.pgw",
               lambda: (FLIGHTS / "autzen" / "autzen.wld").read_bytes(), _read_world_file_raster,
               _world_file_companions),
    FuzzTarget("dji_rjpeg", "frame.jpg",
               lambda: (FLIGHTS / "thermal-m2ea" / "frames" / "DJI_20250117111343_0139_T.JPG").read_bytes(),
               _read_thermal),
    FuzzTarget("flir_fff", "frame.fff", lambda: (FIXTURES / "thermal-flir" / "t420.fff").read_bytes(), _read_thermal),
    FuzzTarget("flir_jpeg", "frame.jpg",
               lambda: (FIXTURES / "thermal-flir" / "exiftool-flir-i7-trimmed.jpg").read_bytes(), _read_thermal),
    FuzzTarget("temperature_tiff", "frame.tif", _temperature_tiff_seed, _read_thermal),
    FuzzTarget("manifest", "flight.toml", _manifest_seed, _read_manifest, _manifest_companions),
    FuzzTarget("colmap_cameras", "cameras.bin",
               lambda: (FIXTURES / "splats" / "lund_model" / "cameras.bin").read_bytes(), _read_colmap,
               _colmap_companions("cameras.bin")),
    FuzzTarget("colmap_images", "images.bin",
               lambda: (FIXTURES / "splats" / "lund_model" / "images.bin").read_bytes(), _read_colmap,
               _colmap_companions("images.bin")),
    FuzzTarget("colmap_points", "points3D.bin",
               lambda: (FIXTURES / "splats" / "lund_model" / "points3D.bin").read_bytes(), _read_colmap,
               _colmap_companions("points3D.bin")),
    FuzzTarget("weights", "weights.safetensors", _weights_seed, _read_weights),
    FuzzTarget("splats_ply", "splats.ply", lambda: _splat_seed(".ply"), _read_splats),
    FuzzTarget("splats_spz", "splats.spz", lambda: _splat_seed(".spz"), _read_splats),
]}
