"""Reproducibility: two materializes of one flight into fresh stores write the same bytes, on every
core (registration, clustering, splats and renders included); only the ``timing`` parts differ.
``benchmarks/reproducibility.py`` does the same for every sample flight and lists the hashes."""

import os
import subprocess
import sys

import pytest

from gaussianfusion_assets.io_manager import TIMING_PART, product_hashes
from tests.conftest import FLIGHTS

FLIGHT = "autzen-bmx"   # two epochs: registration and change, clusters, splats and renders


def _materialize(store):
    environment = {**os.environ, "GAUSSIANFUSION_PRODUCTS": str(store / "products"),
                   "DAGSTER_HOME": str(store / "dagster"), "MLFLOW_TRACKING_URI": f"sqlite:///{store / 'mlflow.db'}",
                   "GAUSSIANFUSION_MLFLOW_ARTIFACTS": str(store / "artifacts")}
    (store / "dagster").mkdir(parents=True)
    done = subprocess.run([sys.executable, "-m", "gaussianfusion_assets.cli", "materialize", "--flights-root",
                           str(FLIGHTS), "--flight", FLIGHT], env=environment, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    return store / "products"


@pytest.mark.slow
def test_two_materializes_from_clean_write_byte_identical_products(tmp_path):
    first, second = _materialize(tmp_path / "first"), _materialize(tmp_path / "second")
    hashes, again = product_hashes(first), product_hashes(second)
    assert len(hashes) > 50 and any(path.endswith("aligned_clouds/registration.json") for path in hashes)
    assert hashes.keys() == again.keys()
    assert [path for path in hashes if hashes[path] != again[path]] == []
    assert any(path.stem == TIMING_PART for path in first.rglob("*"))    # what was left out exists
