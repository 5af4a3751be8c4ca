"""The progress callback long core functions take: ``progress(stage, done, total, loss)``.

``stage`` names the part running (``features``, ``mapping``, ``training``), ``done`` of ``total``
units are finished, ``loss`` is the last training loss or None. The command line draws it as a
progress bar, the assets log it as Dagster events; None (the default) reports nothing.
"""

from typing import Callable

Progress = Callable[[str, int, int, "float | None"], None]


def silent(stage: str, done: int, total: int, loss: "float | None") -> None:
    """The progress callback that reports nothing (what ``progress=None`` means)."""


def throttled(progress: Progress | None, seconds: float = 2.0) -> Progress | None:
    """``progress`` called at most every ``seconds`` (and always for a stage's last unit), for
    sinks that keep every call, such as a run's event log."""
    import time

    if progress is None:
        return None
    last: dict[str, float] = {}

    def call(stage: str, done: int, total: int, loss: "float | None") -> None:
        now = time.monotonic()
        if done >= total or now - last.get(stage, -seconds) >= seconds:
            last[stage] = now
            progress(stage, done, total, loss)

    return call
