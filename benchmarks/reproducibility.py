"""Reproducibility of the whole demo: ``gaussianfusion materialize`` over every sample flight twice,
each into fresh stores (products, Dagster instance, MLflow), on every core; then the SHA-256 of
every product file of both runs, side by side, and the files that differ. The ``timing`` parts
(seconds, peak RAM) measure the run and are listed apart. Exit status 1 when any other file differs.

Usage: ``python benchmarks/reproducibility.py [--flight ID ...] [--keep DIR]``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.run import table  # noqa: E402
from gaussianfusion_assets.io_manager import TIMING_PART, product_hashes  # noqa: E402
from gaussianfusion_assets.settings import store_environment  # noqa: E402


def materialize(store: Path, flights: list[str]) -> float:
    """One clean materialize into ``store``; its wall seconds."""
    environment = store_environment(store)
    selection = [argument for flight in flights for argument in ("--flight", flight)]
    started = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "gaussianfusion_assets.cli", "materialize",
                           "--flights-root", str(REPO / "fixtures" / "flights"), *selection],
                          env=environment, capture_output=True, text=True)
    if done.returncode:
        sys.exit(f"materialize into {store} failed: {done.stderr.strip().splitlines()[-1]}")
    return time.perf_counter() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flight", action="append", default=[], help="a flight id (repeatable); default every flight")
    parser.add_argument("--keep", type=Path, help="run in this folder and keep both stores")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        base = args.keep or Path(scratch)
        seconds = [materialize(base / name, args.flight) for name in ("first", "second")]
        first, second = (product_hashes(base / name / "products") for name in ("first", "second"))
        timing = sorted(path.relative_to(base / "first" / "products").as_posix()
                        for path in (base / "first" / "products").rglob("*") if path.stem == TIMING_PART)
    paths = sorted(first.keys() | second.keys())
    rows = [[path, first.get(path, "missing")[:16], second.get(path, "missing")[:16],
             "same" if first.get(path) == second.get(path) else "DIFFERENT"] for path in paths]
    table("SHA-256 (first 16 hex digits) of every product file, two clean materializes",
          ["product file", "first run", "second run", ""], rows)
    different = [row[0] for row in rows if row[3] != "same"]
    kinds = Counter(path.split("/")[1].split("_")[0] for path in timing)
    print(f"\nrun measures left out: {len(timing)} '{TIMING_PART}' parts, of the "
          + ", ".join(f"{kind}_* ({count})" for kind, count in sorted(kinds.items())) + " products")
    print(f"materialize wall time: {seconds[0]:.1f} s and {seconds[1]:.1f} s")
    print(f"{len(paths) - len(different)} of {len(paths)} product files byte-identical; "
          f"different: {', '.join(different) or 'none'}")
    return 1 if different else 0


if __name__ == "__main__":
    sys.exit(main())
