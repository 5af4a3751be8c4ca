"""Training an encoder on the flight's own cloud, embedding every point with it, and its weights.

Inputs per point (``point_inputs``): the cloud's RGB, NIR, log intensity, τ and normals, each
column standardised (z-score; constant or missing values become 0) and each modality group
weighted 1/√(its columns), as the geometric embedding is; a cloud with xyz alone has none.

Training (``train``) is seeded and deterministic on CPU: the seed fixes the initial weights
(``torch.manual_seed``), the patches of each step (a NumPy generator) and the masks (a torch
generator); deterministic algorithms are requested. Same seed, same cloud, same parameters →
byte-identical weights and embeddings. It stops after ``steps`` optimiser steps (Adam), or
earlier at the ``seconds`` cap, which the model card records as ``stopped_by``.

Embedding (``embed_points``): every patch through the model without gradients, in chunks, and
each point's features averaged over the patches that hold it (memory: N × dims for the result,
a chunk of patches for the rest).

Weights are saved with ``safetensors`` (never pickled) beside ``model.json``, the model card:
architecture, every hyper-parameter, seed, loss per step, device. The training's seconds measure
the run, not the model, so they go to ``timing.json`` (``timing_bytes``), and the same seed
writes the same bytes.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.encoders.base import EncoderParams, PatchBatch, PatchEncoder
from gaussianfusion_core.encoders.registry import EncoderSpec
from gaussianfusion_core.encoders.tokenise import Tokens, tokenise
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.features import ColumnMoments, _attribute_columns, standardised
from gaussianfusion_core.progress import Progress
from gaussianfusion_core.threads import torch_threads

EMBED_CHUNK = 64  # patches per forward pass when embedding
METADATA_KEY = "gaussianfusion"  # the safetensors metadata entry describing the weights


@dataclass
class TrainedEncoder:
    """A model and its card (``model.json``): name, architecture, params, channels, input columns,
    seed, loss per step, steps done, seconds, device, stopped_by."""

    spec: EncoderSpec
    params: EncoderParams
    model: PatchEncoder
    card: dict = field(default_factory=dict)


def input_columns(cloud: PointCloud) -> dict[tuple[str, str], np.ndarray]:
    """The cloud's attribute columns an encoder reads, (group, name) → (N,), before standardising."""
    columns = _attribute_columns(cloud)
    for axis in "xyz":
        if f"normal_{axis}" in cloud.attrs:
            columns["normal", f"normal_{axis}"] = cloud.attrs[f"normal_{axis}"]
    return columns


def point_inputs(cloud: PointCloud, moments: ColumnMoments | None = None) -> tuple[np.ndarray, tuple[str, ...]]:
    """(N, C) float32 standardised attribute columns (see the module; with ``moments``, those of
    ``input_columns`` over a whole flight, rather than the cloud's own) and their names; C may be 0."""
    columns = input_columns(cloud)
    if not columns:
        return np.zeros((len(cloud), 0), dtype=np.float32), ()
    embedding = standardised(columns, moments)
    return embedding.values, embedding.names


def patch_batch(xyz: np.ndarray, inputs: np.ndarray, tokens: Tokens, which: np.ndarray,
                device: torch.device) -> PatchBatch:
    """The patches ``which`` as a ``PatchBatch``: xyz minus the patch centre over the patch radius,
    then the input columns."""
    index = tokens.patches[which]
    points = xyz[index]                                           # (B, S, 3) float64
    points = points - points[:, :1]
    radius = np.sqrt((points ** 2).sum(axis=2)).max(axis=1)
    points = points / np.where(radius > 0, radius, 1.0)[:, None, None]
    features = np.concatenate([points.astype(np.float32), inputs[index]], axis=2)
    return PatchBatch(torch.from_numpy(features).to(device), torch.from_numpy(tokens.groups[which]).to(device),
                      torch.from_numpy(tokens.group_centres[which]).to(device))


def tokens_for(cloud: PointCloud, params: EncoderParams) -> Tokens:
    return tokenise(cloud.xyz, params.patch_points, params.groups, params.group_points)


def build(spec: EncoderSpec, params: EncoderParams, channels: int) -> PatchEncoder:
    """The spec's model with the seed's initial weights."""
    torch.manual_seed(params.seed)
    return spec.model(params, channels)


@torch_threads
def train(spec: EncoderSpec, params: EncoderParams, cloud: PointCloud, tokens: Tokens | None = None,
          progress: Progress | None = None, steps: int | None = None,
          moments: ColumnMoments | None = None) -> TrainedEncoder:
    """Train ``spec``'s model on ``cloud`` (see the module); ``steps=0`` keeps the initial weights
    (the random-initialisation baseline); ``moments``: the inputs' (``point_inputs``)."""
    device = params.torch_device()
    tokens = tokens_for(cloud, params) if tokens is None else tokens
    inputs, names = point_inputs(cloud, moments)
    xyz = cloud.xyz - cloud.xyz.mean(axis=0)
    steps = params.steps if steps is None else steps
    with _deterministic():
        model = build(spec, params, 3 + inputs.shape[1]).to(device)
        optimiser = torch.optim.Adam(model.parameters(), lr=params.learning_rate)
        rng = np.random.default_rng(params.seed)
        generator = torch.Generator().manual_seed(params.seed)
        losses, started, stopped_by = [], time.perf_counter(), "steps"
        model.train()
        for step in range(steps):
            if time.perf_counter() - started > params.seconds:
                stopped_by = "seconds"
                break
            if hasattr(model, "begin_step"):
                model.begin_step(step, steps)
            which = rng.choice(len(tokens.patches), min(params.batch_patches, len(tokens.patches)), replace=False)
            loss = model.loss(patch_batch(xyz, inputs, tokens, np.sort(which), device), generator)
            if not torch.isfinite(loss):
                raise InputError(None, f"{spec.name}: the training loss became {loss.item()} at step {step}")
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            losses.append(float(loss.item()))
            if progress:
                progress("training", step + 1, steps, losses[-1])
        model.eval()
    card = {"encoder": spec.name, "architecture": type(model).__name__, "summary": spec.summary,
            "params": asdict(params), "channels": 3 + inputs.shape[1], "input_columns": ["x", "y", "z", *names],
            "dims": model.dims, "parameters": int(sum(p.numel() for p in model.parameters())),
            "seed": params.seed, "steps": len(losses), "stopped_by": stopped_by, "loss": losses,
            "seconds": time.perf_counter() - started, "device": str(device),
            "patches": int(len(tokens.patches)), "torch": torch.__version__}
    return TrainedEncoder(spec, params, model, card)


@torch_threads
def embed_points(trained: TrainedEncoder, cloud: PointCloud, tokens: Tokens | None = None,
                 progress: Progress | None = None, moments: ColumnMoments | None = None,
                 at: np.ndarray | None = None) -> np.ndarray:
    """(N, dims) float32 per-point features, averaged over the patches holding each point
    (accumulated in place in float32: memory N × dims × 4 bytes for the result); ``moments``:
    the inputs' (``point_inputs``); ``at`` (M,): only those points' features (M, dims), from only
    the patches that hold one of them (the others' points are their context)."""
    params, model = trained.params, trained.model
    device = next(model.parameters()).device
    tokens = tokens_for(cloud, params) if tokens is None else tokens
    inputs, _ = point_inputs(cloud, moments)
    if 3 + inputs.shape[1] != trained.card["channels"]:
        raise InputError(None, f"{trained.spec.name}: the weights expect {trained.card['channels']} input "
                               f"columns ({', '.join(trained.card['input_columns'])}), the cloud gives "
                               f"{3 + inputs.shape[1]}")
    xyz = cloud.xyz - cloud.xyz.mean(axis=0)
    patches, slot = np.arange(len(tokens.patches)), None
    if at is not None:
        slot = np.full(len(cloud), -1, dtype=np.int64)
        slot[at] = np.arange(len(at))
        patches = np.flatnonzero((slot[tokens.patches] >= 0).any(axis=1))
    rows = len(cloud) if at is None else len(at)
    total = torch.zeros((rows, model.dims), dtype=torch.float32)
    counts = torch.zeros(rows, dtype=torch.float32)
    chunks = range(0, len(patches), EMBED_CHUNK)
    with torch.no_grad(), _deterministic():
        for done, start in enumerate(chunks):
            which = patches[start:start + EMBED_CHUNK]
            features = model(patch_batch(xyz, inputs, tokens, which, device)).to("cpu", torch.float32)
            features, index = features.reshape(-1, model.dims), tokens.patches[which].ravel()
            if slot is not None:
                index = slot[index]
                features, index = features[torch.from_numpy(index >= 0)], index[index >= 0]
            index = torch.from_numpy(index)
            total.index_add_(0, index, features)
            counts.index_add_(0, index, torch.ones(len(index), dtype=torch.float32))
            if progress:
                progress("embedding", done + 1, len(chunks), None)
    return total.div_(counts[:, None]).numpy()


def weights_bytes(trained: TrainedEncoder) -> bytes:
    """The model's state as safetensors bytes; encoder name, params and input channels in its
    metadata as one JSON entry (safetensors writes several entries in no fixed order, so one entry
    keeps the bytes the same for the same weights)."""
    from safetensors.torch import save

    state = {key: value.detach().to("cpu").contiguous() for key, value in trained.model.state_dict().items()}
    described = {"encoder": trained.spec.name, "params": asdict(trained.params), "channels": trained.card["channels"]}
    return save(state, metadata={METADATA_KEY: json.dumps(described, sort_keys=True)})


#: Card entries that measure the run rather than describe the model: kept out of ``model.json``.
RUN_MEASURES = ("seconds",)


def card_bytes(trained: TrainedEncoder) -> bytes:
    """``model.json``: the card without its run measures (``RUN_MEASURES``)."""
    return json.dumps({k: v for k, v in trained.card.items() if k not in RUN_MEASURES}, indent=2).encode()


def timing_bytes(trained: TrainedEncoder) -> bytes:
    """``timing.json``: the training's run measures, ``{"training": seconds}``."""
    return json.dumps({"training": trained.card.get("seconds", 0.0)}).encode()


def load(spec: EncoderSpec, weights: Path | bytes, card: dict | None = None) -> TrainedEncoder:
    """A trained encoder from its safetensors file or bytes (its parameters from the file's
    metadata, ``card`` kept beside them); anything that does not load is an error naming the file."""
    from safetensors import SafetensorError
    from safetensors.torch import load as load_bytes

    where = "weights" if isinstance(weights, bytes) else weights
    try:
        data = weights if isinstance(weights, bytes) else Path(weights).read_bytes()
        header = json.loads(data[8:8 + int.from_bytes(data[:8], "little")])
        metadata = json.loads((header.get("__metadata__") or {}).get(METADATA_KEY, "{}"))
        state = load_bytes(data)
    except (SafetensorError, OSError, ValueError, RuntimeError, UnicodeDecodeError) as error:
        raise InputError(where, f"not a readable safetensors weights file ({error})") from None
    if metadata.get("encoder") != spec.name:
        raise InputError(where, f"holds weights of encoder {metadata.get('encoder')!r}, not {spec.name!r}")
    try:
        params = spec.params(**metadata["params"])
        channels = int(metadata["channels"])
    except (KeyError, TypeError, ValueError, InputError) as error:
        raise InputError(where, f"its metadata does not give {spec.name} parameters ({error})") from None
    model = build(spec, params, channels)
    try:
        model.load_state_dict(state)
    except RuntimeError as error:
        raise InputError(where, f"weights do not fit the {spec.name} model ({str(error).splitlines()[0]})") from None
    model.eval()
    return TrainedEncoder(spec, params, model, dict(card or {}, channels=channels))


class _deterministic:
    """Deterministic torch algorithms inside the block (without filling new tensors with NaN,
    which cost half the embedding time and changes no result here), the previous settings
    restored after."""

    def __enter__(self):
        self.previous = (torch.are_deterministic_algorithms_enabled(),
                         torch.utils.deterministic.fill_uninitialized_memory)
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.utils.deterministic.fill_uninitialized_memory = False

    def __exit__(self, *exc):
        torch.use_deterministic_algorithms(self.previous[0])
        torch.utils.deterministic.fill_uninitialized_memory = self.previous[1]
