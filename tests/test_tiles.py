"""Tiles with halos: the grid puts every point in one tile, and M3C2 worked tile by tile — here,
on a Dask LocalCluster, and in the change_distances asset — gives the whole clouds' result,
the points within one halo of a tile edge (the seams) included.

The two epochs of ``ign_epochs`` are derived from one real tile: the IGN LiDAR HD tile's points
split at random (seeded) into halves, every point a real measurement.
"""

from __future__ import annotations

import numpy as np
import pytest

from gaussianfusion_core.compare import M3C2_FIELDS, m3c2, m3c2_halo, tiled_m3c2
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io import read_cloud
from gaussianfusion_core.tiles import TileGrid, map_tiles
from tests.conftest import IGN_LAZ

TILE = 12.5   # m: 4 × 4 tiles over the 50 m IGN tile (and a row and column for its far edges)


def test_every_point_lies_in_exactly_one_tile_inside_its_bounds_and_its_halo_holds_the_rest():
    xy = read_cloud(IGN_LAZ).xyz[:, :2]
    grid = TileGrid.covering(xy, TILE, 1.5)
    seen = np.zeros(len(xy), dtype=int)
    tiles = []
    for tile, own in grid.partition(xy):
        xmin, ymin, xmax, ymax = grid.bounds(tile)
        assert ((xy[own, 0] >= xmin) & (xy[own, 0] < xmax) & (xy[own, 1] >= ymin) & (xy[own, 1] < ymax)).all()
        seen[own] += 1
        tiles.append(tile)
    assert (seen == 1).all()
    wide = TileGrid.covering(xy, TILE, 20.0)   # a halo wider than a tile reaches two cells out
    for halo_grid in (grid, wide):
        for tile, around in zip(tiles, halo_grid.around_each(tiles, xy)):
            xmin, ymin, xmax, ymax = halo_grid.bounds(tile)
            gap = np.maximum(np.maximum(xmin - xy[:, 0], xy[:, 0] - xmax), np.maximum(ymin - xy[:, 1], xy[:, 1] - ymax))
            np.testing.assert_array_equal(around, np.flatnonzero(gap <= halo_grid.halo))   # the halo's definition
    with pytest.raises(InputError, match="size > 0"):
        TileGrid.covering(xy, 0.0, 1.0)


def _assert_same_m3c2(whole, tiled):
    for name in M3C2_FIELDS:
        if whole.attrs[name].dtype.kind == "f":
            np.testing.assert_allclose(tiled.attrs[name], whole.attrs[name], rtol=1e-9, atol=1e-12, err_msg=name)
        else:
            np.testing.assert_array_equal(tiled.attrs[name], whole.attrs[name], err_msg=name)


def test_tiled_m3c2_is_the_whole_clouds_m3c2_at_every_core_point_and_along_the_seams(ign_epochs):
    reference, compared, core, params = ign_epochs
    whole = m3c2(reference, compared, core, params)
    tiled = tiled_m3c2(reference, compared, core, params, TILE)
    _assert_same_m3c2(whole, tiled)
    grid = TileGrid.covering(core.xyz_relative_to(reference.origin)[:, :2], TILE, m3c2_halo(params))
    seam = grid.distance_to_edge(core.xyz_relative_to(reference.origin)[:, :2]) < grid.halo
    assert grid.count >= 16 and seam.sum() > 1000
    _assert_same_m3c2(whole.select(seam), tiled.select(seam))
    assert np.isfinite(whole.attrs["distance"][seam]).mean() > 0.8   # the seams are measured, not undefined
    np.testing.assert_array_equal(tiled.xyz, core.xyz)


def test_tiles_on_a_dask_local_cluster_give_the_bytes_they_give_here(ign_epochs):
    from distributed import Client, LocalCluster

    reference, compared, core, params = ign_epochs
    here = tiled_m3c2(reference, compared, core, params, TILE)
    heard = []
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      host="127.0.0.1") as cluster, Client(cluster) as client:
        on_dask = tiled_m3c2(reference, compared, core, params, TILE, client.get_executor(retries=1),
                             lambda *event: heard.append(event))
        workers = {worker["id"] for worker in client.scheduler_info()["workers"].values()}
    for name in M3C2_FIELDS:
        assert here.attrs[name].tobytes() == on_dask.attrs[name].tobytes(), name
    assert len(workers) == 2 and heard[-1][1] == heard[-1][2] == len(heard)


def test_map_tiles_keeps_tile_order_whatever_order_the_tiles_finish_in():
    from concurrent.futures import ThreadPoolExecutor
    import time

    def slow_for_the_first(index, delay):
        time.sleep(delay)
        return index

    jobs = [(index, 0.2 if index == 0 else 0.0) for index in range(6)]
    with ThreadPoolExecutor(3) as pool:
        assert map_tiles(slow_for_the_first, jobs, pool) == list(range(6))
    assert map_tiles(slow_for_the_first, jobs) == list(range(6))


def test_change_distances_in_tiles_on_the_tile_workers_is_the_untiled_product(flights_root, tmp_path):
    """autzen-bmx (two real LiDAR epochs) with ``[change_distances] tile_size = 10`` (20 tiles of
    10 m, each with its 16 m halo) on the default tile workers (a LocalCluster of two processes):
    the same core points and fields as the untiled product."""
    import dagster as dg

    from gaussianfusion_assets.engine import materialize_flights
    from gaussianfusion_assets.settings import Settings

    def change_product(name):
        settings = Settings(flights_root, tmp_path / name, tmp_path / f"dagster-{name}",
                            f"sqlite:///{tmp_path / 'mlflow.db'}", tmp_path / "artifacts")
        with dg.DagsterInstance.ephemeral() as instance:
            outcomes = materialize_flights(instance, settings, ["autzen-bmx"], ("integration", "change"))
        assert {o.status for o in outcomes} == {"materialized"}
        return read_cloud(settings.products_root / "autzen-bmx" / "change_distances" / "change_distances.laz")

    whole = change_product("whole")
    manifest = flights_root / "autzen-bmx" / "flight.toml"
    manifest.write_text(manifest.read_text().replace("registration_error = 0.0", "registration_error = 0.0\ntile_size = 10.0"))
    tiled = change_product("tiled")
    np.testing.assert_array_equal(tiled.xyz + tiled.origin, whole.xyz + whole.origin)
    assert len(whole) > 300 and np.isfinite(whole.attrs["distance"]).sum() > 100
    for name in ("distance", "uncertainty", "significant", "count1", "count2"):
        np.testing.assert_allclose(tiled.attrs[name], whole.attrs[name], rtol=1e-6, err_msg=name)


def test_a_runs_tiled_steps_share_one_local_cluster_closed_when_the_run_ends():
    """``TileWorkers`` in a Dagster run (``setup_for_execution`` … ``teardown_after_execution``): the
    second step's tiles run in the worker processes the first step started, and the run's end
    closes them; outside a run each call has a cluster of its own."""
    import os

    import dagster as dg

    from gaussianfusion_assets.resources import TileWorkers

    workers = TileWorkers(workers=2)
    workers.setup_for_execution(dg.build_init_resource_context())
    pids, clients = set(), []
    for _ in range(2):
        with workers.executor() as executor:
            pids |= {future.result() for future in [executor.submit(os.getpid) for _ in range(8)]}
        clients.append(workers._client)
    started = set(clients[0].run(os.getpid).values())
    workers.teardown_after_execution(dg.build_init_resource_context())
    assert clients[0] is clients[1] and pids <= started and len(started) == 2 and os.getpid() not in started
    assert clients[0].status == "closed" and workers._client is None
    with workers.executor() as executor:
        alone = executor.submit(os.getpid).result()
    assert alone not in started and workers._client is None


def test_the_tiles_meeting_a_box_are_those_whose_bounds_meet_it():
    """``TileGrid.tiles_meeting`` against a look at every tile's bounds, on boxes inside, across
    and past the grid's edges."""
    grid = TileGrid(10.0, 2.0, (100.0, 200.0), (7, 5))
    rng = np.random.default_rng(3)
    for low in rng.uniform([80.0, 180.0], [190.0, 260.0], size=(200, 2)):
        high = low + rng.uniform(0.0, 40.0, size=2)
        expected = [tile for tile in range(grid.count)
                    if (lambda b: b[0] <= high[0] and b[2] > low[0] and b[1] <= high[1] and b[3] > low[1])(grid.bounds(tile))]
        assert grid.tiles_meeting(low, high) == expected


@pytest.mark.parametrize("sample, sigmas", [(1_000_000, 6.0), (40, 0.01)], ids=["defaults", "narrow-windows"])
def test_percentiles_of_values_stored_per_tile_are_numpys_of_them_together_exactly(tmp_path, monkeypatch, sample, sigmas):
    """Values stored in files of 0–3,000 each (NaN among them, many ties: quantised to 0.01 and one
    value repeated 500 times, a heavy tail): ``stored_percentiles`` equals ``np.percentile`` of
    their finite values concatenated, bit for bit, at every percentile asked, the extremes included;
    also with a 40-value sample and windows so narrow that most miss their rank and are widened."""
    from gaussianfusion_core import tiles

    monkeypatch.setattr(tiles, "PERCENTILE_SAMPLE", sample)
    monkeypatch.setattr(tiles, "WINDOW_SIGMAS", sigmas)
    rng = np.random.default_rng(11)
    parts = [np.round(rng.lognormal(1.0, 2.0, size), 2) for size in (3000, 0, 17, 1200, 1)]
    parts[2][:5] = np.nan
    parts.append(np.full(500, 7.25))
    files = []
    for number, part in enumerate(parts):
        np.save(tmp_path / f"part_{number}.npy", part)
        files.append(tmp_path / f"part_{number}.npy")
    everything = np.concatenate(parts)
    everything = everything[np.isfinite(everything)]
    asked = [0.0, 1.0, 2.0, 12.5, 50.0, 95.0, 98.0, 99.0, 100.0, 33.3333]
    assert tiles.stored_percentiles(files, asked) == [float(v) for v in np.percentile(everything, asked)]
    with pytest.raises(InputError, match="no finite value"):
        tiles.stored_percentiles([tmp_path / "part_1.npy"], [50.0])
