"""Shared test data: the project's fixtures and the workspace's real sample data (../shared/data)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "fixtures"
FLIGHTS = FIXTURES / "flights"
IGN_FLIGHT = FLIGHTS / "ign-77055-627760"
AUTZEN_FLIGHT = FLIGHTS / "autzen"
IGN_LAZ = IGN_FLIGHT / "test_data_77055_627760_LA93_IGN69.laz"
IGN_RGB = IGN_FLIGHT / "test_data_rgb.tif"
IGN_IRC = IGN_FLIGHT / "test_data_irc.tif"
AUTZEN_LAS = AUTZEN_FLIGHT / "autzen_trim.las"
AUTZEN_JPG = AUTZEN_FLIGHT / "autzen.jpg"
BMX_FLIGHT = FLIGHTS / "autzen-bmx"
BMX_2010 = BMX_FLIGHT / "autzen-bmx-2010.las"
BMX_2023 = BMX_FLIGHT / "autzen-bmx-2023.las"
IGN_TILES = sorted([IGN_LAZ, *(FIXTURES / "ign-lidarhd").glob("test_data_*_LA93_IGN69.laz")])


def pytest_configure(config):
    """Under pytest-xdist (``make test`` runs the suite on two worker processes), OpenMP's and
    OpenBLAS's threads that wait sleep instead of spinning (``threads.side_by_side_environment``):
    numba's teams in one worker, spinning at their barriers, would take the cores the other worker
    is computing on (``gaussianfusion_core.threads`` measured what that costs). It changes no
    thread count, hence no bytes; processes the tests start inherit it."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        from gaussianfusion_core.threads import side_by_side_environment

        side_by_side_environment()


#: Fixtures that cost a minute or more to make (a flight materialized, 33 frames reconstructed, a
#: PostgreSQL server): the tests that use one run on one xdist worker (``--dist loadgroup``), which
#: makes it once.
SHARED_FIXTURES = ("lund_flight", "all_frames", "postgres")


def pytest_collection_modifyitems(config, items):
    """Group the tests of each shared fixture, and run those groups first: the workers then end
    together rather than one running a group alone at the end."""
    for item in items:
        shared = [name for name in SHARED_FIXTURES if name in item.fixturenames]
        if shared:
            item.add_marker(pytest.mark.xdist_group(shared[0]))
    items.sort(key=lambda item: not any(name in item.fixturenames for name in SHARED_FIXTURES))


def shared_data() -> Path:
    """``../shared/data`` beside the checkout (CI lays a copy there)."""
    for candidate in (REPO.parent / "shared" / "data", REPO.parent.parent / "shared" / "data"):
        if candidate.is_dir():
            return candidate
    raise RuntimeError("../shared/data not found beside the checkout")


def shared_clouds() -> list[Path]:
    return sorted(p for p in shared_data().rglob("*") if p.suffix.lower() in (".las", ".laz"))


@pytest.fixture
def flights_root(tmp_path: Path) -> Path:
    """A private copy of the sample flights that a test may change."""
    root = tmp_path / "flights"
    shutil.copytree(FLIGHTS, root)
    return root


def draped_thermal_raster(path: Path, dtype: str = "float32") -> Path:
    """A GeoTIFF over the IGN tile carrying real °C — one M2EA thermal frame (its central
    512 × 512 pixels) stretched over the tile's 50 m × 50 m.

    Derived data for exercising the thermal paths: no public scene has thermal and LiDAR of the same
    place, so these are real temperature readings, but not of this place. ``uint16`` writes
    centi-kelvin (°C = value × 0.01 − 273.15), as thermal orthomosaics often do.
    """
    import numpy as np
    import rasterio

    from gaussianfusion_core.thermal import read_thermal

    frame = read_thermal(FLIGHTS / "thermal-m2ea" / "frames" / "DJI_20250117111343_0139_T.JPG")
    celsius = frame.celsius[:, 64:576]
    with rasterio.open(IGN_RGB) as rgb:
        left, top = rgb.bounds.left, rgb.bounds.top
        size = rgb.bounds.right - rgb.bounds.left
        crs = rgb.crs
    values = np.round((celsius + 273.15) * 100).astype(np.uint16) if dtype == "uint16" else celsius
    transform = rasterio.transform.from_origin(left, top, size / 512, size / 512)
    with rasterio.open(path, "w", driver="GTiff", width=512, height=512, count=1, dtype=values.dtype,
                       crs=crs, transform=transform) as dataset:
        dataset.write(values, 1)
    return path


def thermal_raster_flight(tmp_path: Path, scale_lines: str) -> Path:
    """A flight folder of the IGN tile's LiDAR and ``draped_thermal_raster`` in centi-kelvin as
    its thermal orthomosaic (derived data), the manifest's ``scale_lines`` under ``[inputs.thermal]``."""
    folder = tmp_path / "lidar-thermal-ortho"
    folder.mkdir()
    draped_thermal_raster(folder / "thermal_centikelvin.tif", "uint16")
    shutil.copy(IGN_LAZ, folder / "tile.laz")
    (folder / "flight.toml").write_text(
        '[inputs.lidar]\ncloud = "tile.laz"\n'
        f'[inputs.thermal]\nraster = "thermal_centikelvin.tif"\nbands = ["temperature"]\n{scale_lines}')
    return folder


def derived_thermal_cloud(path: Path, motion=None, seed: int = 4):
    """A thermal cloud derived from real data: a random half of the IGN tile's points carrying the
    draped real °C of ``draped_thermal_raster``, moved by ``motion`` (4 × 4) when given. Returns
    the unmoved cloud (the truth)."""
    import numpy as np

    from gaussianfusion_core.cloud import PointCloud
    from gaussianfusion_core.io import read_cloud, read_raster, write_las
    from gaussianfusion_core.transfer import sample_raster

    cloud = read_cloud(IGN_LAZ)
    order = np.random.default_rng(seed).permutation(len(cloud))
    half = cloud.select(np.sort(order[: len(cloud) // 2]))
    raster = read_raster(draped_thermal_raster(path.with_name("draped_celsius.tif")))
    temperature = sample_raster(half, raster, ["temperature"]).values["temperature"]
    half = PointCloud(half.xyz, half.origin, half.crs, {"temperature": temperature})
    write_las(half if motion is None else half.transform(motion), path)
    return half


def lund_lidar_stand_in(path: Path, dense_only: bool = False):
    """A LiDAR stand-in for the lund photos, written to ``path``: our SfM cloud of those photos
    (``fixtures/splats/lund_model``, 1,106 points, derived), every point a real reconstruction,
    moved by a known rigid motion (30° about z around the model's origin, then (40, −25, 2) m);
    with ``dense_only``, only the points whose 20th nearest neighbour lies within 10 m (977: the
    model's stray points reach theirs 265 m away). Returns the motion (4 × 4, absolute)."""
    import numpy as np
    from scipy.spatial import cKDTree

    from gaussianfusion_core.cloud import PointCloud
    from gaussianfusion_core.io import write_las
    from gaussianfusion_core.splat.frames import read_colmap_model

    model = read_colmap_model(FIXTURES / "splats" / "lund_model")
    xyz = np.array([point.xyz for point in model.reconstruction.points3D.values()])
    if dense_only:
        xyz = xyz[cKDTree(xyz).query(xyz, k=21)[0][:, 20] < 10.0]
    angle = np.radians(30.0)
    motion = np.eye(4)
    motion[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    motion[:3, 3] = (np.eye(3) - motion[:3, :3]) @ model.origin + [40.0, -25.0, 2.0]   # about the origin, then shifted
    write_las(PointCloud(xyz, model.origin, model.crs, {}).transform(motion), path)
    return motion


def pinned_motion_toml(modality: str, motion) -> str:
    """An ``[aligned_clouds.pinned]`` section that pins ``modality``'s registration to ``motion``."""
    rows = ", ".join(f"[{', '.join(repr(float(v)) for v in row)}]" for row in motion)
    return f"[aligned_clouds.pinned]\n{modality} = [{rows}]\n"


@pytest.fixture(scope="session")
def lund_flight(tmp_path_factory):
    """Every asset of the lund flight (29 real photos: SfM, splats fitted to posed frames, the
    report), materialized once per session into fresh stores with a persistent Dagster instance
    (the UIs read it), with quicker settings than the sample's (100 optimisation steps, one
    clustering seed, 300 projected points). Yields ``(settings, instance)``."""
    import dagster as dg

    from gaussianfusion_assets.engine import materialize_flights
    from gaussianfusion_assets.settings import Settings

    folder = tmp_path_factory.mktemp("lund-stores")
    shutil.copytree(FLIGHTS / "lund", folder / "flights" / "lund")
    manifest = folder / "flights" / "lund" / "flight.toml"
    text = manifest.read_text()
    assert "steps = 150" in text and "sample_size = 500 " in text
    manifest.write_text(text.replace("steps = 150", "steps = 100", 1).replace("sample_size = 500 ", "sample_size = 300 ")
                        + "\n[clusters]\nseeds = [42]\n")
    settings = Settings(folder / "flights", folder / "products", folder / "dagster", f"sqlite:///{folder / 'mlflow.db'}",
                        folder / "artifacts")
    settings.dagster_home.mkdir()
    shutil.copyfile(FIXTURES.parent / "dagster.yaml", settings.dagster_home / "dagster.yaml")
    with dg.DagsterInstance.from_config(str(settings.dagster_home)) as instance:
        outcomes = materialize_flights(instance, settings, ["lund"])
        failed = [outcome for outcome in outcomes if outcome.status not in ("materialized", "not made")]
        assert not failed, failed
        yield settings, instance


@pytest.fixture
def lund_copy(lund_flight, tmp_path):
    """A private copy of ``lund_flight``'s stores (flights, products, the Dagster instance, MLflow)
    that a test may change: ``(settings, instance)``."""
    import dagster as dg

    from gaussianfusion_assets.settings import Settings

    settings, _ = lund_flight
    folder = tmp_path / "lund-copy"
    shutil.copytree(settings.flights_root.parent, folder)
    copy = Settings(folder / "flights", folder / "products", folder / "dagster", f"sqlite:///{folder / 'mlflow.db'}",
                    folder / "artifacts")
    with dg.DagsterInstance.from_config(str(copy.dagster_home)) as instance:
        yield copy, instance


@pytest.fixture(scope="session")
def ign_epochs():
    """Two LiDAR epochs derived from one real tile, for M3C2: the IGN tile's points split at random
    (seeded) into halves, every point a real measurement; the halves differ as two scans of one
    surface do. (reference, compared, core points, resolved ``M3C2Params``: half-length 2 m)."""
    import numpy as np

    from gaussianfusion_core.compare import M3C2Params, default_core_points
    from gaussianfusion_core.io import read_cloud
    from gaussianfusion_core.register import estimate_spacing

    tile = read_cloud(IGN_LAZ)
    half = np.random.default_rng(0).random(len(tile)) < 0.5
    reference, compared = tile.select(half), tile.select(~half)
    params = M3C2Params(cylinder_halflength=2.0).resolved(estimate_spacing(reference))
    return reference, compared, default_core_points(reference, params), params
