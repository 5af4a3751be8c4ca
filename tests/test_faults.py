"""Faults: ``materialize`` killed at random moments, two at once on one products root, a full disk.

Each runs the real command line in its own processes on the autzen-bmx sample flight (two real
LiDAR epochs), with the integration and change groups (a few seconds a run)."""

import signal
import subprocess
import sys
import time

import dagster as dg
import numpy as np
import pytest

from gaussianfusion_assets.engine import PRODUCTS_TAG
from gaussianfusion_assets.io_manager import read_product
from gaussianfusion_assets.settings import store_environment

FLIGHT = "autzen-bmx"
GROUPS = ["--group", "integration", "--group", "change"]


def _materialize(flights_root, environment, **kwargs):
    return subprocess.Popen([sys.executable, "-m", "gaussianfusion_assets.cli", "materialize", "--flights-root",
                             str(flights_root), "--flight", FLIGHT, *GROUPS], env=environment,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs)


def _products_are_whole(products):
    """Every product folder reads back whole, and no staging or set-aside folder is left."""
    folders = [path for path in (products / FLIGHT).iterdir() if path.is_dir()]
    for folder in folders:
        assert not folder.name.startswith("."), folder
        read_product(folder, folder.name)
    return {folder.name for folder in folders}


def _set_parameters(flights_root, value):
    """A change of [change_distances] and [integration_metrics] parameters: those assets rerun."""
    path = flights_root / FLIGHT / "flight.toml"
    text = path.read_text()
    for key in ("registration_error", "fscore_threshold"):
        start = text.index(f"{key} = ")
        end = text.index("\n", start)
        text = text[:start] + f"{key} = {value}" + text[end:]
    path.write_text(text)


def _runs(tmp_path, products):
    with dg.DagsterInstance.from_config(str(tmp_path / "dagster")) as instance:   # the processes' instance
        return instance.get_runs(filters=dg.RunsFilter(tags={PRODUCTS_TAG: str(products.resolve())}))


@pytest.mark.slow
def test_materialize_killed_at_random_moments_leaves_whole_products_and_no_started_run(tmp_path, flights_root):
    """10 seeded trials: a parameter change makes a run rewrite two products, and it is killed
    (SIGKILL) at a random moment of it. After each kill the next materialize repairs what the
    kill left (a staging folder, a product set aside) and marks the killed run failed; at the
    end a run completes, every product reads back whole and no run stays started."""
    products = tmp_path / "products"
    environment = store_environment(tmp_path, products)
    first = _materialize(flights_root, environment)
    assert first.wait(timeout=600) == 0, first.stderr.read()
    rng = np.random.default_rng(0)
    for trial in range(10):
        _set_parameters(flights_root, [0.5, 0.25][trial % 2])
        run = _materialize(flights_root, environment)
        time.sleep(float(rng.uniform(2.0, 8.0)))               # start-up, then somewhere inside the run
        run.send_signal(signal.SIGKILL)
        run.wait(timeout=60)
    final = _materialize(flights_root, environment)
    assert final.wait(timeout=600) == 0, final.stderr.read()
    assert {"sensor_clouds", "aligned_clouds", "change_distances", "integration_metrics"} <= _products_are_whole(products)
    statuses = [run.status for run in _runs(tmp_path, products)]
    assert dg.DagsterRunStatus.STARTED not in statuses and dg.DagsterRunStatus.STARTING not in statuses
    assert statuses.count(dg.DagsterRunStatus.SUCCESS) >= 2


def _children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (from /proc)."""
    from pathlib import Path

    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            found.append(int(stat.parent.name))
    return found


def _alive(pid: int) -> bool:
    from pathlib import Path

    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.slow
def test_a_killed_parallel_materialize_takes_its_workers_with_it_and_the_next_run_completes(tmp_path, flights_root):
    """``--jobs 2`` over two flights, killed (SIGKILL) at three seeded moments while its worker
    processes run: none of its spawned processes (the two workers, which write under its lock, and
    the progress queue's manager) outlives it, and the next materialize repairs, marks the killed
    runs failed and completes both flights."""
    products = tmp_path / "products"
    environment = store_environment(tmp_path, products)
    command = [sys.executable, "-m", "gaussianfusion_assets.cli", "materialize", "--flights-root", str(flights_root),
               "--flight", FLIGHT, "--flight", "ign-77055-627760", "--jobs", "2", *GROUPS]
    rng = np.random.default_rng(1)
    for trial in range(3):
        _set_parameters(flights_root, [0.5, 0.25][trial % 2])
        run = subprocess.Popen(command, env=environment, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline, workers = time.monotonic() + 60, []
        while len(workers) < 3 and time.monotonic() < deadline and run.poll() is None:
            workers = [pid for pid in _children(run.pid) if "spawn_main" in open(f"/proc/{pid}/cmdline").read()]
            time.sleep(0.2)
        assert len(workers) == 3, "the two workers and the manager did not start"
        time.sleep(float(rng.uniform(1.0, 6.0)))
        run.send_signal(signal.SIGKILL)
        run.wait(timeout=60)
        deadline = time.monotonic() + 10
        while any(map(_alive, workers)) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(map(_alive, workers)), "a spawned process outlived its killed materialize"
    final = subprocess.run(command, env=environment, capture_output=True, text=True, timeout=900)
    assert final.returncode == 0, final.stderr
    assert {"aligned_clouds", "change_distances", "integration_metrics"} <= _products_are_whole(products)
    statuses = [run.status for run in _runs(tmp_path, products)]
    assert dg.DagsterRunStatus.STARTED not in statuses and dg.DagsterRunStatus.SUCCESS in statuses


@pytest.mark.slow
def test_two_materialize_at_once_take_turns_on_the_products_root(tmp_path, flights_root):
    """The second waits for the first's lock: both succeed, the second finds everything up to
    date, the products read back whole and both runs are recorded."""
    products = tmp_path / "products"
    environment = store_environment(tmp_path, products)
    runs = [_materialize(flights_root, environment) for _ in range(2)]
    outputs = [run.communicate(timeout=900) for run in runs]
    assert [run.returncode for run in runs] == [0, 0], outputs
    assert sorted(output.count("materialized") > 0 for output, _ in outputs) == [False, True]
    _products_are_whole(products)
    assert [run.status for run in _runs(tmp_path, products)] == [dg.DagsterRunStatus.SUCCESS]


@pytest.mark.slow
def test_a_full_disk_fails_the_asset_with_one_clear_line_and_keeps_earlier_products(tmp_path, flights_root):
    """The products root on a 64 KiB tmpfs: the first products fit, a later one does not; the
    asset fails saying the disk is full, and the products written before stay whole."""
    products = tmp_path / "products"
    products.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(products)], capture_output=True)
    if mounted.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.decode().strip()}")
    try:
        run = _materialize(flights_root, store_environment(tmp_path, products))
        _, error = run.communicate(timeout=600)
        assert run.returncode == 2
        full = [line for line in error.splitlines() if "the disk is full" in line]
        assert full and "the previous product is intact" in full[0], error
        assert _products_are_whole(products)
    finally:
        subprocess.run(["umount", str(products)], check=False)
