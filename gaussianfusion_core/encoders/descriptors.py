"""The hand-made embeddings as registry entries: ``raw`` (coordinates and attributes as they are)
and ``geometric`` (eigen features at several scales, height above ground, NDVI, τ); see
``gaussianfusion_core.features``. Nothing is trained."""

from __future__ import annotations

from gaussianfusion_core.encoders.registry import EncoderSpec
from gaussianfusion_core.features import embed

SPECS = [
    EncoderSpec("raw", "x, y, z and the attributes as they are (the baseline)",
                describe=lambda cloud, params: embed(cloud, "raw", params)),
    EncoderSpec("geometric", "eigen features at 3 scales, height above ground, NDVI, τ",
                describe=lambda cloud, params: embed(cloud, "geometric", params)),
]
