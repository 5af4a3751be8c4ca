"""The "training learns" probe for one encoder under chosen parameters, for trying objectives quickly.

Trains ``--encoder`` on each of the first ``--tiles`` real IGN tiles (the same tiles, seed and
probe as ``benchmarks/encoders.py``: logistic regression on spatially blocked folds, ASPRS 2–6),
embeds every point with the trained weights and with the same architecture at its initial
weights, and prints the probe mIoU of both, their difference (target ≥ +0.05), the participation
ratio of each embedding, and the same for the first and second half of the columns (for the
token models: each group's token and the transformer's output).
Usage: ``python benchmarks/probe.py --encoder point_mae [--steps 120] [--tiles 4] [--set learning_rate=5e-4]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))


def participation(values: np.ndarray) -> float:
    """(Σλ)² / Σλ² of the standardised columns' covariance: how many directions they spread over."""
    spread = values.std(axis=0)
    standard = (values - values.mean(axis=0)) / np.where(spread > 0, spread, 1)
    eigen = np.clip(np.linalg.eigvalsh(np.cov(standard[::7].T)), 0, None)
    return float(eigen.sum() ** 2 / max((eigen ** 2).sum(), 1e-12))


def parsed(text: str):
    """An int, else a float, else the text."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def main() -> None:
    from conftest import IGN_TILES

    from gaussianfusion_core.constraints import from_values
    from gaussianfusion_core.encoders import ENCODERS, embed_cloud, training
    from gaussianfusion_core.encoders.probe import probe_miou
    from gaussianfusion_core.io import read_cloud

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--encoder", required=True, choices=[name for name, spec in ENCODERS.items() if spec.learned])
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument("--tiles", type=int, default=4)
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="an encoder parameter (repeatable), e.g. learning_rate=5e-4")
    args = parser.parse_args()
    spec = ENCODERS[args.encoder]
    values = {"steps": args.steps}
    for item in args.set:
        name, _, text = item.partition("=")
        values[name] = parsed(text)
    params = from_values(spec.params, values, f"--set of {args.encoder}")
    print("tile | columns | probe trained | untrained | Δ (target ≥ +0.05) | participation trained / untrained | train s")
    for tile in IGN_TILES[:args.tiles]:
        cloud = read_cloud(tile)
        classes = cloud.attrs["classification"]
        started = time.perf_counter()
        trained = embed_cloud(cloud, args.encoder, params).embedding.values
        seconds = time.perf_counter() - started
        untrained = embed_cloud(cloud, args.encoder, params,
                                trained=training.train(spec, params, cloud, steps=0)).embedding.values
        half = trained.shape[1] // 2
        for label, columns in (("all", slice(None)), ("first half", slice(0, half)), ("second half", slice(half, None))):
            a, b = (probe_miou(values[:, columns], cloud.xyz, classes) for values in (trained, untrained))
            print(f"{tile.name[10:22]} | {label} | {a:.3f} | {b:.3f} | {a - b:+.3f} | "
                  f"{participation(trained[:, columns]):.1f} / {participation(untrained[:, columns]):.1f} | {seconds:.1f}",
                  flush=True)


if __name__ == "__main__":
    main()
