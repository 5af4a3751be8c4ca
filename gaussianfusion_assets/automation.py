"""Automation: a job per flight, a sensor for new flight folders, a nightly refresh of stale assets."""


import dagster as dg

from gaussianfusion_assets.assets import FLIGHT_ASSETS, FLIGHTS
from gaussianfusion_assets.engine import (
    FLIGHT_ASSET_KEYS,
    assets_to_run,
    keys_not_made,
    record_observations,
    register_flights,
)
from gaussianfusion_assets.resources import FlightsResource

flight_job = dg.define_asset_job(
    "flight_job", selection=dg.AssetSelection.assets(*FLIGHT_ASSETS), partitions_def=FLIGHTS,
    description="Every product of one flight.",
)


@dg.sensor(job=flight_job, minimum_interval_seconds=60, default_status=dg.DefaultSensorStatus.RUNNING)
def new_flights_sensor(context: dg.SensorEvaluationContext, flights: FlightsResource):
    """Register each new flight folder as a partition, observe it, and request the run of the
    assets it makes."""
    new = register_flights(context.instance, flights.flights_root)
    for flight_id in new:
        record_observations(context.instance, flights.flights_root, flight_id)
    if not new:
        return dg.SkipReason("no new flight folders")
    return [dg.RunRequest(partition_key=flight_id, run_key=f"new-flight-{flight_id}",
                          asset_selection=[key for key in FLIGHT_ASSET_KEYS
                                           if key not in keys_not_made(flights.flights_root, flight_id)])
            for flight_id in new]


@dg.schedule(job=flight_job, cron_schedule="0 2 * * *", execution_timezone="UTC",
             default_status=dg.DefaultScheduleStatus.RUNNING)
def nightly_refresh(context: dg.ScheduleEvaluationContext, flights: FlightsResource):
    """Every night at 02:00 UTC: observe every flight and re-materialize its stale assets (those
    it makes)."""
    requests = []
    for flight_id in context.instance.get_dynamic_partitions(FLIGHTS.name):
        record_observations(context.instance, flights.flights_root, flight_id)
        stale = assets_to_run(context.instance, flight_id,
                              not_made=keys_not_made(flights.flights_root, flight_id))
        if stale:
            requests.append(dg.RunRequest(partition_key=flight_id, asset_selection=stale,
                                          run_key=f"nightly-{flight_id}-{context.scheduled_execution_time:%Y%m%d}"))
    return requests or dg.SkipReason("every flight is up to date")
