"""The Dagster code location: ``dagster dev -m gaussianfusion_assets.definitions`` (see workspace.yaml)."""

from __future__ import annotations

import dagster as dg

from gaussianfusion_assets.assets import ALL_ASSETS
from gaussianfusion_assets.automation import flight_job, new_flights_sensor, nightly_refresh
from gaussianfusion_assets.engine import resources_for
from gaussianfusion_assets.settings import settings_from_environment

defs = dg.Definitions(
    assets=ALL_ASSETS,
    jobs=[flight_job],
    sensors=[new_flights_sensor],
    schedules=[nightly_refresh],
    resources=resources_for(settings_from_environment()),
)
