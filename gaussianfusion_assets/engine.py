"""Materialize what is missing or stale, flight by flight, through Dagster.

The same three steps serve the command line, the sensor and the schedule: register the flight
folders as partitions, record an observation of every source asset (the data versions from
``observed_versions``), then ask Dagster's stale-status resolver which assets are missing or
stale and run those and everything downstream of them.

Flights are independent partitions: with ``jobs`` > 1 each flight's run goes to one of that many
worker processes (``materialize_in_workers``), so that a machine's cores are busy with different
flights at once; within a flight the steps run in order, in one process (the in-process executor:
a step process per asset would pay the library's import, about 5 s, and numba's compilation
each time).
"""

from __future__ import annotations

import json
import logging
import os
import threading
import uuid
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Sequence

import dagster as dg
from dagster._core.definitions.assets.graph.asset_graph import AssetGraph
from dagster._core.asset_graph_view.asset_graph_view import AssetGraphView, TemporalContext
from dagster._core.definitions.data_version import (
    DATA_VERSION_TAG,
    CachingStaleStatusResolver,
    StaleStatus,
)
from dagster._serdes import serialize_value
from dagster._time import get_current_datetime

from gaussianfusion_assets.assets import ALL_ASSETS, FLIGHT_ASSETS, FLIGHTS, observed_versions
from gaussianfusion_assets.assets.common import NOT_MADE_VERSION, WARNINGS, flight_assets_not_made
from gaussianfusion_assets.io_manager import ProductsIOManager, product_folder, recover_products, withdraw_product
from gaussianfusion_assets.lifeline import start_worker
from gaussianfusion_assets.locks import products_lock
from gaussianfusion_assets.resources import FlightsResource, MlflowTracker, TileWorkers
from gaussianfusion_assets.settings import Settings
from gaussianfusion_core.errors import GaussianFusionError
from gaussianfusion_core.flight import discover_flights
from gaussianfusion_core.threads import side_by_side_environment

#: Dagster's console logger silenced: the command line prints its own summary and error line;
#: every event, failures included, is still in the instance's event log.
QUIET_RUN = {"loggers": {"console": {"config": {"log_level": "CRITICAL"}}}}
#: The run tag naming the products root a run writes into (to find its orphaned runs).
PRODUCTS_TAG = "gaussianfusion/products"
#: The asset graph, built once.
GRAPH = AssetGraph.from_assets(ALL_ASSETS)
#: The flight assets in topological order (the asset graph's, not the order of their modules).
FLIGHT_ASSET_KEYS = [key for key in GRAPH.toposorted_asset_keys
                     if any(key in asset.keys for asset in FLIGHT_ASSETS)]
ASSET_GROUPS = {key: asset.group_names_by_key[key] for asset in FLIGHT_ASSETS for key in asset.keys}


@dataclass(frozen=True)
class AssetOutcome:
    """What happened to one asset of one flight: ``materialized``, ``up to date``, ``failed``
    (``error``: its own error), ``not run`` (``error``: the upstream asset that failed) or ``not
    made`` (``error``: why the flight does not make it, e.g. an encoder it does not enable)."""

    flight_id: str
    asset: str
    status: str
    seconds: float
    error: str | None = None
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True)
class StepProgress:
    """What a running materialize is doing, as it happens: ``kind`` is ``planned`` (the flight's
    ``total`` assets to run are known), ``started`` / ``materialized`` / ``failed`` (one asset's
    step), or ``message`` (a line the step logged, e.g. a training step); ``done`` of ``total``
    assets of this flight are finished."""

    flight_id: str
    kind: str
    asset: str
    done: int
    total: int
    message: str = ""


ProgressCallback = Callable[[StepProgress], None]


def resources_for(settings: Settings) -> dict[str, object]:
    mlflow = MlflowTracker(tracking_uri=settings.mlflow_tracking_uri, artifact_root=str(settings.mlflow_artifacts))
    return {
        "flights": FlightsResource(flights_root=str(settings.flights_root)),
        "mlflow": mlflow,
        "io_manager": ProductsIOManager(products_root=str(settings.products_root), mlflow=mlflow),
        "tiles": TileWorkers(scheduler_address=settings.dask_scheduler, workers=settings.tile_workers),
    }


def register_flights(instance: dg.DagsterInstance, flights_root: str | Path) -> list[str]:
    """Add every flight folder as a partition; returns the ids that were new."""
    known = set(instance.get_dynamic_partitions(FLIGHTS.name))
    new = [flight for flight in discover_flights(flights_root) if flight not in known]
    if new:
        instance.add_dynamic_partitions(FLIGHTS.name, new)
    return new


def record_observations(instance: dg.DagsterInstance, flights_root: str | Path, flight_id: str,
                        versions: dict[str, str] | None = None) -> dict[str, str]:
    """Record the current data version of each source asset of a flight (when it changed);
    returns them. ``versions``: the flight's ``observed_versions`` when already read."""
    versions = observed_versions(flights_root, flight_id) if versions is None else versions
    for source, version in versions.items():
        key = dg.AssetKey(source)
        if latest_data_version(instance, key, flight_id, dg.DagsterEventType.ASSET_OBSERVATION) == version:
            continue
        instance.report_runless_asset_event(
            dg.AssetObservation(asset_key=key, partition=flight_id, tags={DATA_VERSION_TAG: version}))
    return versions


def latest_data_version(instance: dg.DagsterInstance, key: dg.AssetKey, flight_id: str,
                        event_type: dg.DagsterEventType) -> str | None:
    """The data version that the latest ``event_type`` event (materialization or observation) of
    ``key`` for the flight was recorded with, or None: one query (the stale-status resolver's
    current data version costs about twice as much)."""
    tags = instance.event_log_storage.get_latest_tags_by_partition(key, event_type, [DATA_VERSION_TAG], [flight_id])
    return tags.get(flight_id, {}).get(DATA_VERSION_TAG)


def stale_status_resolver(instance: dg.DagsterInstance) -> CachingStaleStatusResolver:
    view = AssetGraphView(
        temporal_context=TemporalContext(effective_dt=get_current_datetime(), last_event_id=None),
        instance=instance, asset_graph=GRAPH)
    return CachingStaleStatusResolver(instance, GRAPH, view)


def flight_asset_keys(groups: Sequence[str] | None = None) -> list[dg.AssetKey]:
    """The flight assets in graph order, or only those of the named groups (e.g. ``integration``)."""
    if groups is None:
        return FLIGHT_ASSET_KEYS
    unknown = set(groups) - set(ASSET_GROUPS.values())
    if unknown:
        raise GaussianFusionError(f"unknown asset group {', '.join(sorted(unknown))} "
                                  f"(groups: {', '.join(sorted(set(ASSET_GROUPS.values())))})")
    return [key for key in FLIGHT_ASSET_KEYS if ASSET_GROUPS[key] in groups]


def assets_to_run(instance: dg.DagsterInstance, flight_id: str, groups: Sequence[str] | None = None,
                  not_made: Iterable[dg.AssetKey] = ()) -> list[dg.AssetKey]:
    """Missing or stale assets of a flight and everything downstream of them, in graph order
    (within ``groups`` when given), less those the flight does not make (``not_made``)."""
    resolver = stale_status_resolver(instance)
    selected: list[dg.AssetKey] = []
    left_out = set(not_made)
    for key in flight_asset_keys(groups):  # in topological order
        if key in left_out:
            continue
        upstream_selected = any(parent in selected for parent in resolver.asset_graph.get(key).parent_keys)
        if upstream_selected or resolver.get_status(key, flight_id) in (StaleStatus.MISSING, StaleStatus.STALE):
            selected.append(key)
    return selected


def materialize_flight(
    instance: dg.DagsterInstance, settings: Settings, flight_id: str, groups: Sequence[str] | None = None,
    progress: ProgressCallback | None = None,
) -> list[AssetOutcome]:
    """Observe a flight's sources and materialize what is missing or stale (in ``groups``),
    telling ``progress`` each step's start and end and each line a step logs as it happens."""
    sources = observed_versions(settings.flights_root, flight_id)
    keys = flight_asset_keys(groups)
    not_made = keys_not_made(settings.flights_root, flight_id, keys)
    selection = []
    # found up to date: its sources are as they were recorded then, so there is nothing to record
    if not found_up_to_date(instance, flight_id, groups, sources):
        record_observations(instance, settings.flights_root, flight_id, sources)
        record_not_made(instance, settings.products_root, flight_id, not_made)
        selection = assets_to_run(instance, flight_id, groups, not_made)
    outcomes = {key: AssetOutcome(flight_id, key.to_user_string(), "not made", 0.0, why)
                for key, why in not_made.items()}
    outcomes.update({key: AssetOutcome(flight_id, key.to_user_string(), "up to date", 0.0)
                     for key in keys if key not in selection and key not in not_made})
    if progress:
        progress(StepProgress(flight_id, "planned", "", 0, len(selection)))
    if selection:
        result = _materialize_run(instance, settings, flight_id, selection, progress)
        step_seconds = {event.step_key: event.event_specific_data.duration_ms / 1000
                        for event in result.all_events if event.is_step_success}
        errors = {event.step_key: _error_line(event.step_failure_data.error)
                  for event in result.all_events if event.is_step_failure}
        for event in result.get_asset_materialization_events():
            key = event.materialization.asset_key
            warned = event.materialization.metadata.get(WARNINGS)
            outcomes[key] = AssetOutcome(flight_id, key.to_user_string(), "materialized",
                                         step_seconds.get(event.step_key, 0.0),
                                         warnings=tuple(warned.value.splitlines()) if warned else ())
        failed_upstream: dict[dg.AssetKey, list[str]] = {}   # not-run asset → the failed assets that stopped it
        for key in selection:                                  # graph order: parents are settled first
            if key in outcomes:
                continue
            name = key.to_user_string()
            if name in errors:
                outcomes[key] = AssetOutcome(flight_id, name, "failed", 0.0, errors[name])
                continue
            parents = GRAPH.get(key).parent_keys
            causes = sorted({cause for parent in parents for cause in failed_upstream.get(parent, [])}
                            | {parent.to_user_string() for parent in parents
                               if parent in outcomes and outcomes[parent].status == "failed"})
            failed_upstream[key] = causes
            reason = f"upstream {', '.join(causes)} failed" if causes else "the run ended before this step"
            outcomes[key] = AssetOutcome(flight_id, name, "not run", 0.0, reason)
    if all(outcome.status in DONE for outcome in outcomes.values()):
        _mark_up_to_date(instance, flight_id, groups, sources)
    _record_seconds(instance, flight_id, outcomes.values())
    return [outcomes[key] for key in keys]


#: The outcomes of a flight whose every asset is as its inputs make it.
DONE = ("up to date", "materialized", "not made")


def keys_not_made(flights_root: str | Path, flight_id: str,
                  keys: Iterable[dg.AssetKey] = FLIGHT_ASSET_KEYS) -> dict[dg.AssetKey, str]:
    """Those of ``keys`` the flight does not make, each with why (``assets.common.assets_not_made``)."""
    why = flight_assets_not_made(flights_root, flight_id)
    return {key: why[key.to_user_string()] for key in keys if key.to_user_string() in why}


def record_not_made(instance: dg.DagsterInstance, products_root: str | Path, flight_id: str,
                    not_made: dict[dg.AssetKey, str]) -> list[dg.AssetKey]:
    """Mark each asset of ``not_made`` as not made by the flight, once: its product (left by a run
    from when the flight made it) is withdrawn, then a materialization with the data version
    ``NOT_MADE_VERSION`` and the reason as its note is recorded, so the assets that read it are
    stale once, and rerun without it. Returns the assets marked now. Call with the products
    root's lock held."""
    marked = []
    for key, why in not_made.items():
        if latest_data_version(instance, key, flight_id, dg.DagsterEventType.ASSET_MATERIALIZATION) == NOT_MADE_VERSION:
            continue
        withdraw_product(product_folder(products_root, flight_id, key.path[-1]))
        instance.report_runless_asset_event(dg.AssetMaterialization(
            asset_key=key, partition=flight_id, tags={DATA_VERSION_TAG: NOT_MADE_VERSION},
            metadata={"note": f"not made: {why}"}))
        marked.append(key)
    return marked


def _seconds_key(flight_id: str) -> str:
    return f"gaussianfusion/asset_seconds/{flight_id}"


def _record_seconds(instance: dg.DagsterInstance, flight_id: str, outcomes: Iterable[AssetOutcome]) -> None:
    """Keep each asset's seconds of its latest materialization (the order of the next parallel run)."""
    made = {outcome.asset: outcome.seconds for outcome in outcomes if outcome.status == "materialized"}
    if made:
        instance.run_storage.set_cursor_values(
            {_seconds_key(flight_id): json.dumps({**asset_seconds(instance, flight_id), **made})})


def asset_seconds(instance: dg.DagsterInstance, flight_id: str) -> dict[str, float]:
    """Each asset's seconds in its latest materialization for the flight (none when never run)."""
    known = instance.run_storage.get_cursor_values({_seconds_key(flight_id)}).get(_seconds_key(flight_id))
    return json.loads(known) if known else {}


def expected_seconds(instance: dg.DagsterInstance, flight_id: str) -> float | None:
    """The seconds a full run of a flight took, from each asset's latest materialization; None when
    the instance has never run it."""
    seconds = asset_seconds(instance, flight_id)
    return sum(seconds.values()) if seconds else None


def found_up_to_date(instance: dg.DagsterInstance, flight_id: str, groups: Sequence[str] | None,
                     sources: dict[str, str]) -> bool:
    """Whether nothing was materialized or observed since every asset of the flight (in ``groups``)
    was last found or made up to date (``sources``: its source versions just recorded)."""
    verified = _verified_key(flight_id, groups)
    return instance.run_storage.get_cursor_values({verified}).get(verified) == _instance_state(instance, sources)


def _mark_up_to_date(instance: dg.DagsterInstance, flight_id: str, groups: Sequence[str] | None,
                     sources: dict[str, str]) -> None:
    instance.run_storage.set_cursor_values({_verified_key(flight_id, groups): _instance_state(instance, sources)})


def _verified_key(flight_id: str, groups: Sequence[str] | None) -> str:
    return f"gaussianfusion/up_to_date/{flight_id}/{','.join(sorted(groups)) if groups else 'all'}"


def _graph_fingerprint() -> str:
    """Every asset of the graph with its code version and its parents, hashed."""
    import hashlib

    nodes = sorted((key.to_user_string(), str(GRAPH.get(key).code_version),
                    sorted(parent.to_user_string() for parent in GRAPH.get(key).parent_keys))
                   for key in GRAPH.get_all_asset_keys())
    return hashlib.sha256(repr(nodes).encode()).hexdigest()[:16]


GRAPH_FINGERPRINT = _graph_fingerprint()
ALL_ASSET_KEYS = sorted(GRAPH.get_all_asset_keys(), key=lambda key: key.to_user_string())


def _instance_state(instance: dg.DagsterInstance, sources: dict[str, str]) -> str:
    """What a flight's stale status depends on: its sources' data versions (``sources``: inputs
    and parameters), each asset's last event in the instance (a materialization from the UI, the
    sensor or another materialize moves it; a wipe removes it or stamps its wipe time) and the
    asset graph (assets, code versions, dependencies), hashed; one query. When it is as it was
    when every asset of the flight was last found or made up to date, Dagster's stale-status check
    (about 2.5 s per flight of 67 assets) would find nothing to run, and is skipped."""
    import hashlib

    records = {record.asset_entry.asset_key: record.asset_entry for record in instance.get_asset_records(ALL_ASSET_KEYS)}
    state = [(key.to_user_string(), entry.last_event_storage_id,
              entry.asset_details.last_wipe_timestamp if entry.asset_details else None)
             for key, entry in sorted(records.items(), key=lambda item: item[0].to_user_string())]
    return f"{hashlib.sha256(repr((state, sorted(sources.items()))).encode()).hexdigest()[:24]}:{GRAPH_FINGERPRINT}"


def _materialize_run(instance: dg.DagsterInstance, settings: Settings, flight_id: str,
                     selection: Sequence[dg.AssetKey], progress: ProgressCallback | None):
    """``dg.materialize`` of ``selection`` for one flight, in process, with a run id known
    beforehand so that ``progress`` hears the run's events as the instance stores them."""
    defs = dg.Definitions(assets=ALL_ASSETS, resources=resources_for(settings),
                          jobs=[dg.define_asset_job(MATERIALIZE_JOB, selection=selection)])
    run_id = str(uuid.uuid4())
    if progress:
        instance.add_event_listener(run_id, _progress_listener(flight_id, len(selection), progress))
    with partitions_known_for_run(instance):
        return defs.resolve_job_def(MATERIALIZE_JOB).execute_in_process(
            run_config=QUIET_RUN, instance=instance, partition_key=flight_id, raise_on_error=False, run_id=run_id,
            tags={"gaussianfusion/flight": flight_id, PRODUCTS_TAG: str(Path(settings.products_root).resolve())})


@contextmanager
def partitions_known_for_run(instance: dg.DagsterInstance):
    """For the block, ``instance.has_dynamic_partition`` answers each (partitions, key) it has
    answered once from memory. Dagster asks it about a dozen times a step (each input's and output's
    partition range, each time a new SQLite connection: about 0.1 s a step of the 0.4 s a step spent
    outside the asset bodies); a flight's partition does not come or go during its own run. The
    instance's own method is back after the block."""
    known: dict[tuple[str, str], bool] = {}
    asked = instance.has_dynamic_partition

    def has_dynamic_partition(partitions_def_name: str, partition_key: str) -> bool:
        if (partitions_def_name, partition_key) not in known:
            known[partitions_def_name, partition_key] = asked(partitions_def_name, partition_key)
        return known[partitions_def_name, partition_key]

    instance.has_dynamic_partition = has_dynamic_partition
    try:
        yield
    finally:
        del instance.has_dynamic_partition


#: The in-process job a materialize runs (the runs' job name in the Dagster UI).
MATERIALIZE_JOB = "materialize_flight"


def _progress_listener(flight_id: str, total: int, progress: ProgressCallback):
    done = 0

    def listen(entry) -> None:
        nonlocal done
        event = entry.dagster_event
        step = entry.step_key or ""
        if event is None:
            if entry.user_message and step:
                progress(StepProgress(flight_id, "message", step, done, total, entry.user_message))
        elif event.is_step_start:
            progress(StepProgress(flight_id, "started", step, done, total))
        elif event.is_step_success or event.is_step_failure:
            done += 1
            progress(StepProgress(flight_id, "materialized" if event.is_step_success else "failed", step, done, total))

    return listen


def _error_line(info) -> str:
    """One line for a failed step: the project's own error as it was raised (Dagster wraps it in a
    step execution error; its message leads with the exception's qualified class name), any
    other exception with its class name."""
    cause = info.cause or info
    text = cause.message.strip()
    qualified, separator, message = text.partition(": ")
    if separator and qualified.endswith(cause.cls_name):
        text = message if cause.cls_name in _subclass_names(GaussianFusionError) else f"{cause.cls_name}: {message}"
    return text.splitlines()[0] if text else cause.cls_name


def _subclass_names(cls: type) -> set[str]:
    return {cls.__name__}.union(*(_subclass_names(sub) for sub in cls.__subclasses__()))


def materialize_flights(
    instance: dg.DagsterInstance, settings: Settings, flight_ids: Sequence[str] | None = None,
    groups: Sequence[str] | None = None, on_wait=None, progress: ProgressCallback | None = None,
    jobs: int = 1,
) -> list[AssetOutcome]:
    """Register the flights under the flights root and materialize each requested one (only the
    assets of ``groups`` when given: ``integration``, ``change``, ``clustering``), holding the
    products root's lock (``on_wait()`` when another materialize holds it); first repair what a
    killed run left there (``recover_products``) and mark its runs failed. ``progress`` hears
    every step as it runs (``StepProgress``). ``jobs`` > 1: up to that many flights at once, each
    in a worker process (``materialize_in_workers``; a persistent instance only); 1: one after the
    other in this process."""
    available = discover_flights(settings.flights_root)
    wanted: Iterable[str] = available if flight_ids is None else flight_ids
    unknown = [flight_id for flight_id in wanted if flight_id not in available]
    if unknown:
        raise GaussianFusionError(f"{Path(settings.flights_root) / unknown[0]}: no such flight "
                                  f"(a folder with a flight.toml); known: {', '.join(available) or 'none'}")
    outcomes: list[AssetOutcome] = []
    with products_lock(settings.products_root, on_wait):
        recover_products(settings.products_root)
        fail_orphaned_runs(instance, settings.products_root)
        register_flights(instance, settings.flights_root)
        # flights found up to date need no worker process (and its 5 s of imports); an ephemeral
        # instance lives in this process only, so its flights run here
        parallel = jobs > 1 and not instance.is_ephemeral
        pending = [flight_id for flight_id in wanted if parallel and not found_up_to_date(
            instance, flight_id, groups, observed_versions(settings.flights_root, flight_id))]
        made = materialize_in_workers(instance, settings, pending, groups, progress, jobs) if len(pending) > 1 else {}
        for flight_id in wanted:
            outcomes += made[flight_id] if flight_id in made else \
                materialize_flight(instance, settings, flight_id, groups, progress)
        # a later flight's run moved the asset records each earlier flight was marked with; flights
        # are independent partitions, so every flight found or made up to date still is
        for flight_id in wanted:
            if all(o.status in DONE for o in outcomes if o.flight_id == flight_id):
                _mark_up_to_date(instance, flight_id, groups, observed_versions(settings.flights_root, flight_id))
    return outcomes


def fail_orphaned_runs(instance: dg.DagsterInstance, products_root: str | Path) -> list[str]:
    """Runs of this products root still marked started or starting although no materialize holds
    its lock (a process killed mid-run) are marked failed, so none stays "started" forever.
    Call with the lock held; returns their ids."""
    orphaned = instance.get_runs(filters=dg.RunsFilter(
        statuses=[dg.DagsterRunStatus.STARTED, dg.DagsterRunStatus.STARTING, dg.DagsterRunStatus.NOT_STARTED],
        tags={PRODUCTS_TAG: str(Path(products_root).resolve())}))
    for run in orphaned:
        instance.report_run_failed(run, "the materialize process ended without finishing this run (killed?)")
    return [run.run_id for run in orphaned]


def materialize_in_workers(instance: dg.DagsterInstance, settings: Settings, flight_ids: Sequence[str],
                           groups: Sequence[str] | None, progress: ProgressCallback | None,
                           jobs: int) -> dict[str, list[AssetOutcome]]:
    """``materialize_flight`` of each flight in a pool of ``jobs`` spawned worker processes (each
    imports the library and compiles numba's kernels once, then takes the next flight; each
    runs numba on its share of the cores, ``threads.share_cores``), the
    longest first (``run_order``); returns each flight's outcomes. The caller holds
    the products root's lock: the workers write under it (``locks.held_by_parent``). Each step's
    progress comes back through a queue to ``progress``, called from one thread of this process.
    A worker that dies (killed, out of memory) fails its flight with one line saying so."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from multiprocessing.managers import SyncManager

    side_by_side_environment()   # the workers' waiting threads sleep: they share the cores
    spawn = multiprocessing.get_context("spawn")
    # a manager's queue: each process talks to it on a connection of its own, so a worker killed
    # while it writes cannot hold a lock that the others' writes (and this process) would wait on
    manager = SyncManager(ctx=spawn) if progress else None
    if manager is not None:
        manager.start(start_worker, (os.getpid(),))
    events = manager.Queue() if manager else None
    finished = threading.Event()
    forwarder = threading.Thread(target=_forward_progress, args=(events, progress, finished), daemon=True)
    if events is not None:
        forwarder.start()
    results: dict[str, list[AssetOutcome]] = {}
    workers = min(jobs, len(flight_ids))
    try:
        with ProcessPoolExecutor(max_workers=workers, mp_context=spawn, initializer=start_worker,
                                 initargs=(os.getpid(), f"{__name__}:_worker_started",
                                           serialize_value(instance.get_ref()), str(settings.products_root),
                                           workers, events)) as pool:
            futures = {pool.submit(_worker_flight, settings, flight_id, groups): flight_id
                       for flight_id in run_order(instance, settings, flight_ids)}
            for future in as_completed(futures):
                flight_id = futures[future]
                try:
                    results[flight_id] = future.result()
                except Exception as error:  # the worker process died; a step's own error is an outcome
                    cause = f"the worker process running flight {flight_id} ended ({type(error).__name__}: {error})"
                    results[flight_id] = [AssetOutcome(flight_id, key.to_user_string(), "failed", 0.0, cause)
                                          for key in flight_asset_keys(groups)]
    finally:
        if manager is not None:
            finished.set()
            forwarder.join()
            manager.shutdown()
    return results


def run_order(instance: dg.DagsterInstance, settings: Settings, flight_ids: Sequence[str]) -> list[str]:
    """The flights longest first, so that the last to start is short and the workers end together:
    flights never run, those that make the most assets first (a step takes seconds whatever its
    input: an enabled encoder's six steps weigh more than a larger cloud), then those with the
    largest input files (photos for SfM); then the others by their last run's seconds."""
    expected = {flight_id: expected_seconds(instance, flight_id) for flight_id in flight_ids}

    def first_run_size(flight_id: str) -> tuple[int, int]:
        made = len(FLIGHT_ASSET_KEYS) - len(keys_not_made(settings.flights_root, flight_id))
        return made, sum(path.stat().st_size for path in (Path(settings.flights_root) / flight_id).rglob("*")
                         if path.is_file())

    never = sorted((f for f in flight_ids if expected[f] is None), key=first_run_size, reverse=True)
    return never + sorted((f for f in flight_ids if expected[f] is not None), key=expected.get, reverse=True)


def quiet_library_logs() -> None:
    """Keep MLflow's and its database migrations' INFO lines (and Dagster's own) out of the terminal:
    MLflow sets its loggers' level when imported, from ``MLFLOW_LOGGING_LEVEL``."""
    os.environ.setdefault("MLFLOW_LOGGING_LEVEL", "WARNING")
    for name in ("mlflow", "alembic", "dagster"):
        logging.getLogger(name).setLevel(logging.WARNING)


_WORKER: dict = {}   # a worker process's Dagster instance and progress queue


def _worker_started(instance_ref: str, products_root: str, workers: int, events) -> None:
    """A worker's start (after ``lifeline.start_worker`` tied it to its parent); ``instance_ref``:
    the Dagster instance's ref as JSON (Dagster's serdes)."""
    from dagster._core.instance.ref import InstanceRef
    from dagster._serdes import deserialize_value

    from gaussianfusion_assets.locks import held_by_parent
    from gaussianfusion_core.threads import share_cores

    quiet_library_logs()
    share_cores(workers)
    held_by_parent(products_root)
    _WORKER.update(instance=dg.DagsterInstance.from_ref(deserialize_value(instance_ref, InstanceRef)), events=events)


def _worker_flight(settings: Settings, flight_id: str, groups: Sequence[str] | None) -> list[AssetOutcome]:
    events = _WORKER["events"]
    return materialize_flight(_WORKER["instance"], settings, flight_id, groups,
                              _sender(events) if events is not None else None)


def _sender(events) -> ProgressCallback:
    """``events.put``, which goes quiet if the queue's manager process is gone (progress is lost,
    the run goes on)."""
    def send(event: StepProgress) -> None:
        try:
            events.put(event)
        except (EOFError, OSError):
            pass

    return send


def _forward_progress(events, progress: ProgressCallback, finished: threading.Event) -> None:
    """Hand each event of the workers' queue to ``progress`` until ``finished`` is set (the workers
    have ended) and the queue is empty."""
    import queue

    while True:
        try:
            event = events.get(timeout=0.2)
        except queue.Empty:
            if finished.is_set():
                return
            continue
        except (EOFError, OSError):   # the manager process is gone: no more progress
            return
        progress(event)
