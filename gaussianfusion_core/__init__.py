"""GaussianFusion core: a pure numpy library for multimodal drone survey clouds.

Chapters of the method, one module each: ``cloud`` (the data model), ``io`` (readers and writers),
``flight`` (the flight manifest), ``compare`` (cloud-to-cloud metrics), ``transfer`` (attribute
transfer onto points) and ``integrate`` (the fused cloud). Nothing here imports dagster or mlflow.
"""

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.errors import GaussianFusionError, InputError

__all__ = ["PointCloud", "GaussianFusionError", "InputError"]
__version__ = "0.1.0"
