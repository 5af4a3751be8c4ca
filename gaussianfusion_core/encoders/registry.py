"""What one entry of the encoder registry says: its name, what it is, its parameters and model.

Each module of ``gaussianfusion_core.encoders`` that defines an encoder lists its entries in
``SPECS``; the package gathers them (``gaussianfusion_core.encoders.ENCODERS``), and the manifest,
the command line, the asset factories and the contract tests all read that one registry.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable


@dataclass(frozen=True)
class EncoderSpec:
    """``params``: the parameter dataclass (constraints declared on it); ``model``: the
    ``PatchEncoder`` class a learned encoder trains (None for a descriptor, whose ``describe``
    maps (cloud, DescriptorParams) → Embedding); ``with_geometric``: the geometric descriptors go
    beside the learned features."""

    name: str
    summary: str
    params: type | None = None
    model: type | None = None
    with_geometric: bool = False
    describe: Callable | None = None

    @property
    def learned(self) -> bool:
        return self.model is not None
