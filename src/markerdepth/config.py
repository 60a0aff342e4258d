"""Strict loading of the typed settings (dataclasses) from JSON-like dicts: model metadata,
``--refine`` / ``--proposer`` overrides. Every key must be a field (an unknown one is an error
that suggests the nearest name) and every value of the field's type."""
from __future__ import annotations

import dataclasses
import difflib
import json
import math
import numbers

import numpy as np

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
    check_keys(d, fields, source, what="setting")
    out = {}
    for k, v in d.items():
        out[k] = _typed(v, type(getattr(cls(), k)), f"{source}: {k}")
    return cls(**out)


def _typed(v, kind, name: str):
    if kind is bool:
        if not isinstance(v, bool):
            raise InputError(f"{name}: {v!r} is not true or false")
        return v
    if kind in (int, float):
        if kind is int:
            if not is_real(v):
                raise InputError(f"{name}: {_short(v)} is not an integer")
            return whole(v, name)
        return real(v, name)
    if kind is str:
        if not isinstance(v, str):
            raise InputError(f"{name}: {v!r} is not text")
        return v
    return v


def is_real(value) -> bool:
    """True for a real number (int, float, NumPy's): not a bool, a string or anything else that
    ``float()`` happens to take (``float(True)`` is 1.0, ``float("2")`` 2.0: never guess)."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def real(value, name: str, positive: bool = False) -> float:
    """``value`` as a finite float, refused (``InputError`` naming ``name``) unless it is a real
    number (:func:`is_real`); with ``positive``, above 0."""
    if not is_real(value):
        raise InputError(f"{name}: {_short(value)} is not a number")
    try:
        v = float(value)
    except OverflowError:  # an integer of hundreds of digits
        v = math.inf
    if not math.isfinite(v):
        raise InputError(f"{name}: {_short(value)} is not finite")
    if positive and v <= 0:
        raise InputError(f"{name}: {value!r} must be a positive number")
    return v


def whole(value, name: str, lo: int | None = None, hi: int | None = None) -> int:
    """``value`` as an int: an integer, or a float with no fraction (640.0), not a bool, a string
    or 3.7, nor an integer beyond 2^53; within ``lo .. hi`` when given. Exact (no float on the way)."""
    if isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_)):
        v = int(value)
        if abs(v) > 2**53:  # no count, size or index is this large; it would overflow the floats downstream
            raise InputError(f"{name}: {_short(value)} is too large")
    elif is_real(value) and math.isfinite(float(value)) and float(value).is_integer():
        v = int(float(value))
    else:
        raise InputError(f"{name}: {_short(value)} is not a whole number")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        span = f"from {lo} to {hi}" if lo is not None and hi is not None else (f"of at least {lo}" if lo is not None
                                                                                 else f"of at most {hi}")
        raise InputError(f"{name}: {_short(value)} is not a whole number {span}")
    return v


def reals(value, name: str, shape: tuple | None = None, finite: bool = True) -> np.ndarray:
    """Nested lists (JSON) or an array of finite real numbers as a float64 array, of ``shape``
    when given; a bool, a string or any other element is refused (``InputError`` naming ``name``).
    ``finite=False``: NaN and infinities are left to the caller (to refuse in its own words)."""
    if isinstance(value, np.ndarray):
        ok = value.dtype.kind in "iuf"
        arr = value.astype(np.float64) if ok else None
    else:
        def flat(v):
            if isinstance(v, (list, tuple)):
                for x in v:
                    yield from flat(x)
            elif isinstance(v, np.ndarray):  # a list of arrays ([quad], list(quad)): their numbers
                yield from (v.ravel().tolist() if v.dtype.kind in "iuf" else [None])
            else:
                yield v

        ok = isinstance(value, (list, tuple)) and all(is_real(x) for x in flat(value))
        try:
            arr = np.asarray(value, dtype=np.float64) if ok else None
        except (ValueError, OverflowError):  # ragged, or an integer of hundreds of digits
            arr = None
    if arr is None:
        raise InputError(f"{name}: expected numbers, got {_short(value)}")
    if shape is not None and arr.shape != tuple(shape):
        raise InputError(f"{name}: expected {' x '.join(map(str, shape))} numbers, got {_short(value)}")
    if finite and not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: the numbers must be finite, got {_short(value)}")
    return arr


def _short(value) -> str:
    try:
        text = repr(value.tolist() if isinstance(value, np.ndarray) else value)
    except ValueError:  # an int too long for repr (Python 3.11's digit limit)
        return f"a number of about {int(value.bit_length() * 0.30103) + 1} digits"
    return text if len(text) <= 80 else text[:77] + "..."


def check_keys(obj: dict, known, source: str, what: str = "key") -> None:
    """Refuse a key of ``obj`` that is not one of ``known`` (``InputError`` naming ``source``,
    with the nearest known name): a misspelt optional key would otherwise be silently ignored."""
    for k in obj:
        if k not in known:
            near = difflib.get_close_matches(str(k), list(known), n=1)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            raise InputError(f"{source}: unknown {what} {k!r}{hint}")


def loads_json(text: str, source: str):
    """``json.loads`` refusing what it would silently take: a key given twice in one object (the
    last would win), ``NaN`` / ``Infinity`` literals (not JSON). ``InputError`` naming ``source``."""
    def pairs(items):
        out = {}
        for k, v in items:
            if k in out:
                raise InputError(f"{source}: key {k!r} is given twice in one object")
            out[k] = v
        return out

    def constant(name):
        raise InputError(f"{source}: {name} is not a JSON number")

    try:
        return json.loads(text, object_pairs_hook=pairs, parse_constant=constant)
    except json.JSONDecodeError as e:
        raise InputError(f"{source}: not valid JSON ({e.msg}, line {e.lineno})") from None
    except InputError:  # a key twice, a NaN (InputError is a ValueError: not wrapped again)
        raise
    except (ValueError, RecursionError) as e:  # a number of more digits than Python converts; nesting too deep
        raise InputError(f"{source}: cannot be read as JSON ({str(e)[:100] or type(e).__name__})") from None


def check_positive(value, name: str) -> float:
    """A positive finite real number (:func:`real`); a bool or a string is refused."""
    return real(value, name, positive=True)
