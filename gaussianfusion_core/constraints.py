"""Parameters declared once with their constraints and checked where they enter (a manifest, the
command line, a call), as scikit-learn's ``_parameter_constraints`` are.

A parameters dataclass derives from ``Constrained`` and declares ``constraints: ClassVar[dict]``
(field name → ``Between``, ``OneOf``, ``SubsetOf`` or ``AscendingPair``); the constraints of every class in its
MRO are merged, so a subclass adds its own fields' checks to its parent's. A value that breaks one
is an ``InputError`` naming the field, the rule and the value; ``from_values`` builds one from a
table, refusing keys it does not have.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Callable, ClassVar

from gaussianfusion_core.errors import InputError


@dataclass(frozen=True)
class Between:
    """A number within [low, high] (either end None: open), of ``kind``."""

    kind: type
    low: float | None = None
    high: float | None = None

    def check(self, name: str, value) -> None:
        if not isinstance(value, self.kind) or isinstance(value, bool) or \
                (self.low is not None and value < self.low) or (self.high is not None and value > self.high):
            span = f"{'' if self.low is None else self.low} … {'' if self.high is None else self.high}"
            raise InputError(None, f"{name} must be a {self.kind.__name__} in [{span}], got {value!r}")


@dataclass(frozen=True)
class OneOf:
    """One of a fixed set of values."""

    options: tuple

    def check(self, name: str, value) -> None:
        if value not in self.options:
            raise InputError(None, f"{name} must be one of {', '.join(map(str, self.options))}, got {value!r}")


@dataclass(frozen=True)
class SubsetOf:
    """A non-empty tuple of distinct values, each one of ``options`` or of what ``more()`` gives
    (a registry whose import is costly, asked only for a value outside ``options``)."""

    options: tuple
    more: Callable[[], tuple] | None = None

    def check(self, name: str, value) -> None:
        if isinstance(value, tuple) and value and len(set(value)) == len(value):
            if set(value) <= set(self.options) or (self.more and set(value) <= {*self.options, *self.more()}):
                return
        options = (*self.options, *(self.more() if self.more else ()))
        raise InputError(None, f"{name} must be distinct values among {', '.join(map(str, options))}, got {value!r}")


@dataclass(frozen=True)
class AscendingPair:
    """Two numbers (low, high) of ``kind``, low ≤ high, both within ``bounds``."""

    bounds: Between

    def check(self, name: str, value) -> None:
        if not isinstance(value, (tuple, list)) or len(value) != 2:
            raise InputError(None, f"{name} must be two numbers (low, high), got {value!r}")
        for end in value:
            self.bounds.check(name, end)
        if value[0] > value[1]:
            raise InputError(None, f"{name} must be (low, high) with low ≤ high, got {tuple(value)!r}")


@dataclass(frozen=True)
class Constrained:
    """Checks every field that a ``constraints`` entry of the class or its parents names."""

    constraints: ClassVar[dict] = {}

    def __post_init__(self):
        merged = {}
        for cls in reversed(type(self).__mro__):
            merged.update(cls.__dict__.get("constraints", {}))
        for f in fields(self):
            if f.name in merged:
                merged[f.name].check(f.name, getattr(self, f.name))


def from_values(cls: type, values: dict, owner: str):
    """``cls(**values)`` from a manifest table or command-line options: a key ``cls`` does not have
    is refused naming ``owner`` and the keys it has; an int given for a float field is that float,
    a list given for a tuple field that tuple; the constraints then check every value."""
    known = {f.name: f for f in fields(cls)}
    values = dict(values)
    for key, value in values.items():
        if key not in known:
            raise InputError(None, f"unknown parameter {key!r} of {owner} (use {', '.join(known)})")
        if isinstance(known[key].default, float) and isinstance(value, int) and not isinstance(value, bool):
            values[key] = float(value)
        elif isinstance(known[key].default, tuple) and isinstance(value, list):
            values[key] = tuple(value)
    return cls(**values)
