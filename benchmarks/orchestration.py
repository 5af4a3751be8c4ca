"""What orchestration costs: ``gaussianfusion materialize`` of a flight's integration and change
groups against a plain script that calls the same core functions in order and writes the same
products (LAZ 1.4 and Parquet), with no Dagster, no MLflow, no caching.

Both run in a fresh process on every core, into an empty folder; each is timed as a whole process
(what a user waits for, imports included) and the script also from after its imports (the work
alone). Flights: the real autzen-bmx (two LiDAR epochs) and ign-77055-627760 (LiDAR + RGB and IRC
orthophotos). Usage: ``python benchmarks/orchestration.py``.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.run import table  # noqa: E402
from gaussianfusion_assets.settings import store_environment  # noqa: E402

FLIGHTS = ("autzen-bmx", "ign-77055-627760")

PLAIN_SCRIPT = r"""
import json, sys, time
sys.path.insert(0, {repo!r})
from pathlib import Path
from gaussianfusion_core.compare import batch_table
from gaussianfusion_core.flight import load_manifest
from gaussianfusion_core.integrate import (COMBINATION_LABELS, COMBINATIONS, align_sensor_clouds,
    change_against_previous_epoch, fuse, integration_batches, read_sensor_clouds, unsupported_reason)
from gaussianfusion_core.io import write_las
started = time.perf_counter()
out = Path({out!r})
manifest = load_manifest(Path({flights!r}) / {flight!r})
sensors = read_sensor_clouds(manifest, manifest.params("sensor_clouds"))
for modality, cloud in sensors.clouds.items():
    write_las(cloud, out / f"sensor_{{modality}}.laz", las14=True)
aligned, results = align_sensor_clouds(sensors.clouds, manifest.params("aligned_clouds"))
for modality, cloud in aligned.items():
    write_las(cloud, out / f"aligned_{{modality}}.laz", las14=True)
(out / "registration.json").write_text(json.dumps({{m: r.as_dict() for m, r in results.items()}}))
fused = fuse(manifest, aligned, manifest.params("fused_cloud"))
write_las(fused, out / "fused_cloud.laz", las14=True)
made = {{}}
for combination, modalities in COMBINATIONS.items():
    if unsupported_reason(manifest, modalities) is None:
        made[COMBINATION_LABELS[combination]] = fuse(manifest, aligned, manifest.params("fused_cloud"), modalities)
        write_las(made[COMBINATION_LABELS[combination]], out / f"fused_{{combination}}.laz", las14=True)
clouds, rows = integration_batches(sensors.clouds, aligned, made or {{"fused": fused}})
metrics = batch_table(clouds, [(a, b) for _, a, b in rows], manifest.params("integration_metrics").fscore_threshold)
metrics.to_parquet(out / "integration_metrics.parquet", index=False)
change = change_against_previous_epoch(manifest, aligned, manifest.params("change_distances"))
if change is not None:
    write_las(change, out / "change_distances.laz", las14=True)
print(json.dumps({{"work_seconds": time.perf_counter() - started}}))
"""


def timed(command: list[str], env: dict | None = None) -> tuple[float, str]:
    started = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, env=env)
    if done.returncode:
        sys.exit(f"{' '.join(command[:3])} failed: {done.stderr.strip().splitlines()[-1]}")
    return time.perf_counter() - started, done.stdout


def main() -> None:
    flights_root = REPO / "fixtures" / "flights"
    rows = []
    for flight in FLIGHTS:
        with tempfile.TemporaryDirectory() as folder:
            store = Path(folder)
            env = store_environment(store)
            (store / "plain").mkdir()
            ours, _ = timed([sys.executable, "-m", "gaussianfusion_assets.cli", "materialize", "--flights-root",
                             str(flights_root), "--flight", flight, "--group", "integration", "--group", "change"], env)
            script = PLAIN_SCRIPT.format(repo=str(REPO), out=str(store / "plain"), flights=str(flights_root),
                                         flight=flight)
            plain, output = timed([sys.executable, "-c", script])
            work = json.loads(output.strip().splitlines()[-1])["work_seconds"]
        rows.append([flight, f"{ours:.1f}", f"{plain:.1f}", f"{work:.1f}", f"{ours - plain:.1f}",
                     f"{ours / plain:.2f}"])
    table("integration + change groups of one flight, first run into an empty store, every core",
          ["flight", "materialize s (process)", "plain script s (process)", "plain script s (work)",
           "orchestration s", "ratio"], rows)


if __name__ == "__main__":
    main()
