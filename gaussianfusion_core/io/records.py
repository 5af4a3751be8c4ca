"""JSON records beside products (a tiled product's index, a manifest's canonical form): values made
plain JSON (``jsonable``), and a record read back into its dataclass (``read_record``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from gaussianfusion_core.errors import InputError


def jsonable(value: Any) -> Any:
    """``value`` with what JSON cannot hold made plain: mapping keys as text, tuples and arrays as
    lists, NumPy scalars as Python numbers, paths as text."""
    if isinstance(value, dict):
        return {str(key): jsonable(item) for key, item in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [jsonable(item) for item in value]
    if isinstance(value, Path):
        return str(value)
    return value.item() if isinstance(value, np.generic) else value


def read_record(path: Path, record: type, missing: str):
    """The dataclass ``record`` from the JSON object at ``path``, its top-level lists as tuples;
    ``missing``: the one line when there is no such file."""
    if not path.is_file():
        raise InputError(path, missing)
    data = json.loads(path.read_text())
    return record(**{key: tuple(value) if isinstance(value, list) else value for key, value in data.items()})
