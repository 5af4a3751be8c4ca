"""Unknown colour in files whose colour fields are integers: a flag per point beside them.

LAS and PLY store colour as integers, which have no spelling for NaN (a point outside the
raster, or on its no-data pixels), and 0 would read as black — a measurement. So wherever a
cloud's colour is unknown at some points, the file also carries ``colour_known`` (uint8: 1
measured, 0 unknown; ``nir_known`` for near infrared), a scalar field CloudCompare and QGIS show
and filter on, and the integer colour of those points is 0. Our readers turn flagged points'
colour back into NaN and drop the flag (it is derived), so a round trip keeps "unknown".
"""

from __future__ import annotations

import numpy as np

#: flag → the colour fields it speaks for.
KNOWN_FLAGS = {"colour_known": ("red", "green", "blue"), "nir_known": ("nir",)}


def with_known_flags(attrs: dict[str, np.ndarray], integer_fields: set[str], every: bool = False
                     ) -> dict[str, np.ndarray]:
    """``attrs`` plus, for each group of colour fields written as integers (``integer_fields``)
    with a NaN somewhere (``every``: with or without), its flag (N,) uint8: 1 where every field
    of the group is known. ``every`` gives the files of one product, each holding a part of its
    points, one layout."""
    flags = {}
    for flag, fields in KNOWN_FLAGS.items():
        written = [name for name in fields if name in integer_fields and name in attrs]
        if not written or flag in attrs:
            continue
        known = np.logical_and.reduce([np.isfinite(np.asarray(attrs[name], dtype=np.float64)) for name in written])
        if every or not known.all():
            flags[flag] = known.astype(np.uint8)
    return {**attrs, **flags}


def unknown_where_flagged(attrs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``attrs`` read from a file: the colour of points flagged unknown set to NaN, the flags dropped."""
    attrs = dict(attrs)
    for flag, fields in KNOWN_FLAGS.items():
        if flag not in attrs:
            continue
        unknown = np.asarray(attrs.pop(flag)) == 0
        for name in fields:
            if name in attrs:
                attrs[name] = np.where(unknown, np.nan, attrs[name]).astype(np.float32)
    return attrs
