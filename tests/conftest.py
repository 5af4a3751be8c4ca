"""Shared test data: the project's fixtures and the workspace's real sample data (../shared/data)."""

from __future__ import annotations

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
