"""The encoders group: one ``encoder_<name>`` per learned encoder of the registry, trained on the
flight's fused cloud when ``[encoders] enabled`` names it — ``weights.safetensors`` and
``model.json`` (architecture, every hyper-parameter, seed, loss per step, seconds, device) — and
an MLflow run per training with the loss as a step metric and both files as artifacts. An encoder
not enabled is not made (``common.assets_not_made``); a run that asks for it anyway writes a
``model.json`` that says so.
"""

import json

import dagster as dg

from gaussianfusion_assets.assets.common import (
    CODE_VERSIONS,
    FLIGHTS,
    encoder_source_name,
    log_progress,
    report,
    step_started,
)
from gaussianfusion_assets.resources import FlightsResource, MlflowTracker
from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.encoders import ENCODERS, LEARNED, training
from gaussianfusion_core.flight import encoder_settings


def not_enabled_card(name: str) -> dict:
    return {"encoder": name, "enabled": False,
            "note": f"{name} not trained: [encoders] enabled does not name it"}


def encoder_asset(name: str) -> dg.AssetsDefinition:
    spec = ENCODERS[name]

    @dg.asset(
        name=f"encoder_{name}", partitions_def=FLIGHTS, code_version=CODE_VERSIONS[f"encoder_{name}"],
        deps=[encoder_source_name(name)],
        description=f"{spec.summary}, trained on fused_cloud: weights.safetensors + model.json (architecture, "
                    "hyper-parameters, seed, loss per step, device) + timing.json (training seconds); only "
                    "model.json, saying so, when "
                    "[encoders] enabled does not name it.",
    )
    def encoder(context: dg.AssetExecutionContext, flights: FlightsResource, mlflow: MlflowTracker,
                fused_cloud: PointCloud) -> dict:
        started = step_started()
        manifest = flights.manifest(context.partition_key)
        if name not in manifest.params("encoders").enabled:
            card = not_enabled_card(name)
            context.add_output_metadata({"note": card["note"]})
            return {"model.json": json.dumps(card).encode()}
        trained = training.train(spec, manifest.params("encoders").params(name), fused_cloud,
                                 progress=log_progress(context, name))
        return report_training(context, mlflow, manifest, name, started, trained)

    return encoder


def report_training(context: dg.AssetExecutionContext, mlflow: MlflowTracker, manifest, name: str, started: float,
                    trained: training.TrainedEncoder, metrics: dict | None = None,
                    files: dict[str, bytes] | None = None) -> dict[str, bytes]:
    """A training's files (weights.safetensors, model.json with ``enabled``, timing.json, and
    ``files``) reported to Dagster and MLflow (loss per step as a curve, ``metrics`` beside the
    card's); returns the files."""
    card = dict(trained.card, enabled=True)
    trained.card = card
    files = {"weights.safetensors": training.weights_bytes(trained), "model.json": training.card_bytes(trained),
             "timing.json": training.timing_bytes(trained), **(files or {})}
    report(context, mlflow, manifest, f"encoders.{name}", started,
           {"steps": card["steps"], "loss_first": card["loss"][0], "loss_last": card["loss"][-1],
            "parameters": card["parameters"], "patches": card["patches"], "training_seconds": card["seconds"],
            **(metrics or {})},
           artifacts=files, settings=encoder_settings(manifest, name), curves={"loss": card["loss"]},
           extra_metadata={"device": card["device"], "stopped_by": card["stopped_by"]})
    return files


ENCODER_ASSETS = [encoder_asset(name) for name in LEARNED]
