"""Fuzzing every reader: 10,000 mutated real files each (``tests/fuzz_cases.py``: seeds from the
fixtures, bytes overwritten, integer header fields set to extremes, files cut short).

Each reader runs in its own process under a 4 GiB address-space limit, so an allocation sized by
a header field rather than the file shows up as a MemoryError — a finding, like any exception
other than the project's input error, or a case over 2 s. Hypothesis draws the cases,
derandomized (the same cases on every run), after one read of the seed (imports outside the
timed cases). Printed per reader: cases, findings (the first one
shrunk, with its exception), the slowest case, cases per second and wall time.
Usage: ``python benchmarks/fuzz.py [--cases 10000] [--only las,ply,...]``.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

ADDRESS_SPACE = 4 * 2 ** 30


def fuzz(name: str, cases: int) -> dict:
    from hypothesis import HealthCheck, given, settings

    from tests.fuzz_cases import TARGETS, mutated, mutations

    resource.setrlimit(resource.RLIMIT_AS, (ADDRESS_SPACE, ADDRESS_SPACE))
    target = TARGETS[name]
    seed = target.seed
    folder = Path(tempfile.mkdtemp())
    target.run(seed, folder / "warm-up")                 # the reader's imports, outside the timed cases
    timings: list[float] = []

    @settings(max_examples=cases, deadline=2000, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(mutations(len(seed)))
    def case(edits: tuple) -> None:
        started = time.perf_counter()
        try:
            target.run(mutated(seed, edits), folder / "case")
        finally:
            timings.append(time.perf_counter() - started)

    started = time.perf_counter()
    finding = None
    try:
        case()
    except BaseException as error:                          # a finding: report it, whatever it is
        finding = f"{type(error).__name__}: {str(error).splitlines()[0][:300] if str(error) else ''}"
        traceback.print_exc()
    return {"reader": name, "seed_bytes": len(seed), "cases": len(timings), "finding": finding,
            "slowest_s": max(timings, default=0.0), "wall_s": time.perf_counter() - started}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cases", type=int, default=10_000)
    parser.add_argument("--only", default="")
    parser.add_argument("--reader", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.reader:
        print(json.dumps(fuzz(args.reader, args.cases)))
        return
    from tests.fuzz_cases import TARGETS

    names = [name for name in TARGETS if not args.only or name in args.only.split(",")]
    print("reader | seed bytes | cases | findings | slowest case s | cases/s | wall s")
    for name in names:
        done = subprocess.run([sys.executable, __file__, "--reader", name, "--cases", str(args.cases)],
                              capture_output=True, text=True)
        if done.returncode:
            print(f"{name} | crashed (exit {done.returncode}): {done.stderr.strip().splitlines()[-1:]}", flush=True)
            continue
        row = json.loads(done.stdout.strip().splitlines()[-1])
        print(f"{name} | {row['seed_bytes']:,} | {row['cases']:,} | {row['finding'] or 'none'} | "
              f"{row['slowest_s']:.3f} | {row['cases'] / row['wall_s']:.0f} | {row['wall_s']:.1f}", flush=True)


if __name__ == "__main__":
    main()
