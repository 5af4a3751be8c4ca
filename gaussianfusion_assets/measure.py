"""Seconds and peak resident memory of a step, for the tables that report them."""

from __future__ import annotations

import resource
import time
from contextlib import contextmanager
from pathlib import Path

CLEAR_REFS, STATUS = Path("/proc/self/clear_refs"), Path("/proc/self/status")


@contextmanager
def measured():
    """Yields a dict that gets ``seconds`` and ``peak_ram_mb`` when the block ends. On Linux the
    process's peak RSS is reset first (``/proc/self/clear_refs``), so the peak is this block's;
    elsewhere it is the process's peak so far."""
    report: dict[str, float] = {}
    reset_peak()
    started = time.perf_counter()
    try:
        yield report
    finally:
        report["seconds"] = time.perf_counter() - started
        report["peak_ram_mb"] = peak_rss_mb()


def reset_peak() -> None:
    """Start the process's peak RSS afresh (Linux; elsewhere the peak stays the process's)."""
    try:
        CLEAR_REFS.write_text("5")
    except OSError:
        pass


def peak_rss_mb() -> float:
    """Peak resident memory (MB) since the last ``reset_peak`` (Linux), else of the process."""
    try:
        for line in STATUS.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
