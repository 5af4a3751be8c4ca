"""The products root's lock: who may write into a products root at the same time.

- ``gaussianfusion materialize`` holds it **exclusively** (``flock`` LOCK_EX on
  ``<root>/.materialize.lock``) for its whole run: it first repairs what a killed run left (staging
  folders, set-aside products), which must not happen under another writer.
- A run that Dagster launches itself (the UI's "Materialize", the sensor, the schedule: each step
  in its own process) holds it **shared** (LOCK_SH) while the step's IO manager is up, so such runs
  may overlap one another (each product is written to a staging folder and swapped in whole) but
  never a ``materialize``: whichever comes second waits.
- ``flock`` locks end with their process, kill -9 included; a process that already holds the
  exclusive lock (the command line's in-process run) does not lock again (``held_here``): the
  lock is re-entrant, so the command line takes it before it creates the Dagster instance's
  storage, which two processes starting at once must not create together.
- The worker processes of a ``materialize`` that runs flights in parallel write under their
  parent's exclusive lock (``held_by_parent``).
"""

from __future__ import annotations

import fcntl
from contextlib import contextmanager
from pathlib import Path

#: The lock file in the products root.
LOCK_NAME = ".materialize.lock"
_HELD: set[Path] = set()   # products roots this process holds exclusively


def held_by_parent(products_root: str | Path) -> None:
    """In a worker process of a ``materialize`` (``engine.materialize_in_workers``): its parent
    holds ``products_root``'s exclusive lock for it, so this process writes without taking it."""
    _HELD.add(Path(products_root).resolve())


def held_here(products_root: str | Path) -> bool:
    """Whether this process holds ``products_root``'s exclusive lock."""
    return Path(products_root).resolve() in _HELD


@contextmanager
def products_lock(products_root: str | Path, on_wait=None, shared: bool = False):
    """Hold ``products_root``'s lock (exclusive, or ``shared``) for the ``with`` block; when another
    process holds it in a conflicting mode, call ``on_wait()`` once, then wait for it."""
    root = Path(products_root).resolve()
    if root in _HELD:  # this process holds it exclusively already
        yield
        return
    root.mkdir(parents=True, exist_ok=True)
    mode = fcntl.LOCK_SH if shared else fcntl.LOCK_EX
    with (root / LOCK_NAME).open("a") as handle:
        try:
            fcntl.flock(handle, mode | fcntl.LOCK_NB)
        except BlockingIOError:
            if on_wait:
                on_wait()
            fcntl.flock(handle, mode)
        if not shared:
            _HELD.add(root)
        try:
            yield
        finally:
            if not shared:
                _HELD.discard(root)
            fcntl.flock(handle, fcntl.LOCK_UN)
