"""Project exceptions: every bad input names the file and what is wrong with it."""

from __future__ import annotations

from pathlib import Path


class GaussianFusionError(Exception):
    """Base class of the errors a user can act on."""


class InputError(GaussianFusionError):
    """A bad input file or parameter: ``InputError(path, problem)`` prints ``path: problem``."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(problem if path is None else f"{path}: {problem}")
