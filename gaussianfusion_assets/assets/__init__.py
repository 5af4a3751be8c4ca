"""The flight's asset graph, partitioned by flight, as one package per group.

``flight_inputs`` (observed: hash of the manifest's inputs and the input files' bytes), one
``<stage>_params`` source per stage and one ``encoder_<name>_params`` per learned encoder (observed:
hash of those parameters) feed the groups: ``integration`` (sensor_clouds → aligned_clouds →
fused_cloud, the fused combinations, integration_metrics), ``change`` (change_distances),
``encoders`` (encoder_<name>), ``clustering`` (embeddings, clusters, clustering_metrics,
projections), ``splats`` (splats, renders), ``tiled`` (the LiDAR in tiles and the point-local stages
tile by tile, for flights larger than memory, and their clusterings' scores and projections:
modules ``tiled`` and ``tiled_evaluation``) and ``report`` (one HTML page per flight, after all the
others). Because each asset depends only on its own parameter sources, changing one stage's
parameters (or one encoder's) makes that asset and what is downstream of it stale, and nothing
upstream.
"""

import dagster as dg

from gaussianfusion_assets.assets import change, clustering, encoders, integration, splats, tiled, tiled_evaluation
from gaussianfusion_assets.assets.report import report_asset
from gaussianfusion_assets.assets.common import (
    CODE_VERSIONS,
    FLIGHTS,
    SOURCE_ASSETS,
    observed_versions,
    params_source_name,
)

GROUPS = {"integration": (integration,), "change": (change,), "encoders": (encoders,), "clustering": (clustering,),
          "splats": (splats,), "tiled": (tiled, tiled_evaluation)}
PRODUCT_ASSETS = [asset for group, modules in GROUPS.items()
                  for asset in dg.load_assets_from_modules(list(modules), group_name=group)]
FLIGHT_ASSETS = [*PRODUCT_ASSETS, report_asset([key for asset in PRODUCT_ASSETS for key in asset.keys])]
ALL_ASSETS = [*SOURCE_ASSETS, *FLIGHT_ASSETS]

__all__ = ["ALL_ASSETS", "CODE_VERSIONS", "FLIGHTS", "FLIGHT_ASSETS", "GROUPS", "SOURCE_ASSETS",
           "observed_versions", "params_source_name"]
