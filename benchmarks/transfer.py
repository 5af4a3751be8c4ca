"""Attribute transfer benchmark: 1M target points from 1M source points (k = 8).

Both clouds are the four real IGN tiles replicated with 1 cm jitter (different seeds, see
``benchmarks/run.py``); the transferred attribute is the real LiDAR intensity. Each method runs in
a fresh child process so that its peak resident memory is its own (it includes the interpreter,
the imports and both clouds). Usage: ``python benchmarks/transfer.py``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, resource, sys, time
sys.path.insert(0, {repo!r})
import numpy as np
from benchmarks.run import million_point_cloud
from gaussianfusion_core.transfer import interpolate
source = million_point_cloud(1)
target = million_point_cloud(2).without_attrs("intensity")
source = source.with_attrs(intensity=source.attrs["intensity"].astype(np.float32))
started = time.perf_counter()
result = interpolate(source, target, ["intensity"], {method!r})
seconds = time.perf_counter() - started
print(json.dumps({{"seconds": seconds, "points": len(target),
                   "assigned": float((result.confidence > 0).mean()),
                   "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}}))
"""


def main() -> None:
    sys.path.insert(0, str(REPO))
    from benchmarks.run import table

    rows = []
    for method in ("nearest", "gaussian", "bilateral"):
        output = subprocess.run([sys.executable, "-c", CHILD.format(repo=str(REPO), method=method)],
                                capture_output=True, text=True, check=True).stdout
        report = json.loads(output.strip().splitlines()[-1])
        rows.append([method, f"{report['points']:,}", f"{report['seconds']:.2f}", f"{report['peak_mb']:.0f}",
                     f"{report['assigned']:.3f}"])
    table("transfer: 1,000,000 target points from 1,000,000 source points, k = 8 (2 cores)",
          ["method", "targets", "seconds", "peak RSS MB (child)", "assigned share"], rows)


if __name__ == "__main__":
    main()
