"""Strict loading of the typed settings (dataclasses) from JSON-like dicts: model metadata,
``--refine`` / ``--proposer`` overrides. Every key must be a field (an unknown one is an error
that suggests the nearest name) and every value of the field's type."""
from __future__ import annotations

import dataclasses
import difflib
import math

from .errors import InputError


def from_dict(cls, d, source: str):
    """``cls(**d)`` for a dataclass ``cls``, checked: ``d`` None or a dict, keys known, values
    typed like the defaults (bool, int, float -- ints accepted -- or str). Raises
    ``InputError`` naming ``source`` and the field."""
    if d is None:
        return cls()
    if not isinstance(d, dict):
        raise InputError(f"{source}: expected an object of settings, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    out = {}
    for k, v in d.items():
        if k not in fields:
            near = difflib.get_close_matches(str(k), list(fields), n=1)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            raise InputError(f"{source}: unknown setting {k!r}{hint}")
        out[k] = _typed(v, type(getattr(cls(), k)), f"{source}: {k}")
    return cls(**out)


def _typed(v, kind, name: str):
    if kind is bool:
        if not isinstance(v, bool):
            raise InputError(f"{name}: {v!r} is not true or false")
        return v
    if kind in (int, float):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (kind is int and not float(v).is_integer()):
            raise InputError(f"{name}: {v!r} is not {'an integer' if kind is int else 'a number'}")
        if not math.isfinite(float(v)):
            raise InputError(f"{name}: {v!r} is not finite")
        return kind(v)
    if kind is str:
        if not isinstance(v, str):
            raise InputError(f"{name}: {v!r} is not text")
        return v
    return v


def check_positive(value, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name}: {value!r} is not a number") from None
    if not math.isfinite(v) or v <= 0:
        raise InputError(f"{name}: {value!r} must be a positive number")
    return v
