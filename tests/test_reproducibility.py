"""Reproducibility: two materializes of one flight into fresh stores write the same bytes, on every
core (clustering, splats and renders included); only the ``timing`` parts differ; and two
``register`` processes on every core write the same registered cloud. ``benchmarks/reproducibility.py``
does the first for every sample flight and lists the hashes."""

import json
import subprocess
import sys

import pytest

from gaussianfusion_assets.io_manager import TIMING_PART, product_hashes
from gaussianfusion_assets.settings import store_environment
from tests.conftest import FLIGHTS, IGN_LAZ

FLIGHT = "autzen-bmx"   # two epochs: change, clusters, splats and renders


def _materialize(store):
    environment = store_environment(store)
    done = subprocess.run([sys.executable, "-m", "gaussianfusion_assets.cli", "materialize", "--flights-root",
                           str(FLIGHTS), "--flight", FLIGHT], env=environment, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    return store / "products"


@pytest.mark.slow
def test_two_materializes_from_clean_write_byte_identical_products(tmp_path):
    first, second = _materialize(tmp_path / "first"), _materialize(tmp_path / "second")
    hashes, again = product_hashes(first), product_hashes(second)
    assert len(hashes) > 40 and any(path.endswith("change_distances/change_distances.laz") for path in hashes)
    assert hashes.keys() == again.keys()
    assert [path for path in hashes if hashes[path] != again[path]] == []
    assert any(path.stem == TIMING_PART for path in first.rglob("*"))    # what was left out exists


@pytest.mark.slow
def test_two_register_processes_on_every_core_write_the_same_registered_cloud(tmp_path):
    """Global + fine registration (GICP on both cores) of half of the real IGN tile moved by a known
    motion (derived) onto its other half, in two processes: the same bytes, the same transform."""
    import numpy as np

    from gaussianfusion_core.io import read_cloud, write_cloud
    from tests.test_register import random_halves, random_motion

    rng = np.random.default_rng(31)
    target, half = random_halves(read_cloud(IGN_LAZ), rng)
    write_cloud(half.transform(random_motion(half, rng)), tmp_path / "moved.laz")
    write_cloud(target, tmp_path / "target.laz")
    outputs = []
    for run in ("first", "second"):
        done = subprocess.run([sys.executable, "-m", "gaussianfusion_assets.cli", "register", str(tmp_path / "moved.laz"),
                               str(tmp_path / "target.laz"), "-o", str(tmp_path / f"{run}.laz"), "--json",
                               "--fine-method", "gicp"], capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        outputs.append(json.loads(done.stdout)["transform"])
    assert outputs[0] == outputs[1]
    assert (tmp_path / "first.laz").read_bytes() == (tmp_path / "second.laz").read_bytes()
