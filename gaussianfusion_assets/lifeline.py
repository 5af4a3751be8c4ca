"""Child processes that end with their parent: a materialize's worker processes write under its
lock and its progress queue's manager waits on its connections, so none may outlive it.

This module imports nothing of the library's, so a spawned child arms itself (``die_with``)
before it imports Dagster (seconds, longer on a busy machine, during which a parent killed would
otherwise leave it running): a pool's initializer is ``start_worker``, given only plain arguments
(a Dagster instance ref as its JSON text), which imports the real initializer's module after.
"""

from __future__ import annotations

import importlib
import os


def die_with(parent: int) -> None:
    """End this process when ``parent`` ends, however it ends: on Linux the kernel kills it
    (SIGKILL, ``prctl(PR_SET_PDEATHSIG)``); a parent that ended before this call is noticed by this
    process's new parent id."""
    import ctypes
    import signal
    import sys

    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1: PR_SET_PDEATHSIG
    if os.getppid() != parent:
        os._exit(1)


def start_worker(parent: int, initializer: str = "", *arguments) -> None:
    """A child process's initializer (a process pool's worker, a manager's server): ``die_with(parent)``,
    then ``initializer`` (``module:function``, when given) called with ``arguments``. The child
    ends without the interpreter's teardown (``end_without_teardown``)."""
    import atexit

    die_with(parent)
    atexit.register(end_without_teardown)  # registered first, so it runs after every other exit handler
    if initializer:
        module, _, name = initializer.partition(":")
        getattr(importlib.import_module(module), name)(*arguments)


def end_without_teardown() -> None:
    """The last exit handler of a child: its output flushed, the process ends at once (``os._exit``)
    rather than free its modules and objects one by one, which the system does anyway (1.2–2.4 s
    for a worker after a flight's run; a materialize waits for its children at its end)."""
    import sys

    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(0)
