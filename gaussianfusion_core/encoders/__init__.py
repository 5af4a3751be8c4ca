"""Per-point embeddings: the registry of encoders, and one call that embeds a cloud with any of them.

``ENCODERS`` maps each name to its ``EncoderSpec``, gathered from the ``SPECS`` of this package's
modules: the hand-made ``raw`` and ``geometric`` (``descriptors``) and the self-supervised encoders
trained on the flight's own cloud — ``pointnet``, ``pointnet2``, ``dgcnn``, ``point_mae``,
``point_bert``, ``hybrid`` and ``hybrid_geometric`` (one module each; ``tokenise`` cuts the cloud into
patches and groups, ``base`` holds the shared layers and parameters, ``training`` trains, embeds
and saves). A new encoder is one new module with a ``SPECS`` list, nothing else.

``embed_cloud`` returns the standardised embedding (each learned column z-scored, the learned
group weighted to unit total, as ``features.standardised`` does) and the time of each stage.
"""

from __future__ import annotations

import importlib
import pkgutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.constraints import from_values
from gaussianfusion_core.encoders.registry import EncoderSpec
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.features import DescriptorParams, Embedding, embed, standardised

FIRST_MODULES = ("descriptors",)  # the hand-made embeddings lead every list


def _discover() -> dict[str, EncoderSpec]:
    names = sorted((m.name for m in pkgutil.iter_modules(__path__)),
                   key=lambda name: (name not in FIRST_MODULES, name))
    found: dict[str, EncoderSpec] = {}
    for name in names:
        for spec in getattr(importlib.import_module(f"{__name__}.{name}"), "SPECS", ()):
            if spec.name in found:
                raise RuntimeError(f"encoder {spec.name!r} is registered twice")
            found[spec.name] = spec
    return found


ENCODERS: dict[str, EncoderSpec] = _discover()
LEARNED = tuple(name for name, spec in ENCODERS.items() if spec.learned)


def get_encoder(name: str) -> EncoderSpec:
    """The registry entry of ``name``; an unknown name is one clear line listing the known ones."""
    if name not in ENCODERS:
        raise InputError(None, f"unknown encoder {name!r} (use {', '.join(ENCODERS)})")
    return ENCODERS[name]


def encoder_params(name: str, table: dict | None = None, **overrides):
    """``name``'s parameters from a manifest table / CLI options, validated; unknown keys refused."""
    spec = get_encoder(name)
    if spec.params is None:
        if table or overrides:
            raise InputError(None, f"encoder {name!r} is not trained and takes no parameters")
        return None
    values = {**(table or {}), **{k: v for k, v in overrides.items() if v is not None}}
    return from_values(spec.params, values, f"encoder {name!r}")


@dataclass
class EncoderRun:
    """``embedding`` of every point; ``trained`` (None for a descriptor); ``seconds`` per stage:
    tokenisation, training, embedding."""

    embedding: Embedding
    trained: object | None = None
    seconds: dict = field(default_factory=dict)


def embed_cloud(cloud: PointCloud, name: str, params=None, descriptors: DescriptorParams = DescriptorParams(),
                weights: Path | None = None, trained=None, progress=None) -> EncoderRun:
    """Embed every point of ``cloud`` with encoder ``name``: a descriptor is computed; a learned
    encoder is trained on the cloud (or loaded from ``weights``, or ``trained`` given) and run."""
    spec = get_encoder(name)
    if not spec.learned:
        started = time.perf_counter()
        embedding = spec.describe(cloud, descriptors)
        return EncoderRun(embedding, None, {"embedding": time.perf_counter() - started})
    from gaussianfusion_core.encoders import training

    if trained is None and weights is not None:
        trained = training.load(spec, Path(weights))
    params = trained.params if trained is not None else params if params is not None else encoder_params(name)
    seconds = {}
    started = time.perf_counter()
    tokens = training.tokens_for(cloud, params)
    seconds["tokenisation"] = time.perf_counter() - started
    if trained is None:
        started = time.perf_counter()
        trained = training.train(spec, params, cloud, tokens, progress)
        seconds["training"] = time.perf_counter() - started
    started = time.perf_counter()
    values = training.embed_points(trained, cloud, tokens, progress)
    embedding = learned_embedding(name, values)
    if spec.with_geometric:
        geometric = embed(cloud, "geometric", descriptors)
        learned = embedding.values * np.float32(params.learned_weight)
        embedding = Embedding(np.concatenate([learned, geometric.values], axis=1),
                              embedding.names + geometric.names, embedding.groups + geometric.groups)
    seconds["embedding"] = time.perf_counter() - started
    return EncoderRun(embedding, trained, seconds)


def learned_embedding(name: str, values: np.ndarray) -> Embedding:
    """(N, D) learned features as one standardised group ``name`` (columns ``<name>_<i>``)."""
    return standardised({(name, f"{name}_{i}"): values[:, i] for i in range(values.shape[1])})
