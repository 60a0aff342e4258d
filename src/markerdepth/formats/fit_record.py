"""A fitted curve's JSON record (``baseline fit --json``, a model file's ``power_fit``): the one
reader that types it, used by ``analysis.baselines.CurveFit.from_json`` and the model file's
metadata check (which may not import the analysis layer)."""
from __future__ import annotations

import math

from ..config import real, reals, whole
from ..errors import InputError


def read_fit_record(obj, params, name: str) -> dict:
    """``obj``'s coefficients ``params`` (numbers), ``ci95`` (an object of [low, high] pairs or
    nulls), ``n`` (a count), ``rmse`` (a number or null) and ``unit`` (text), typed: ``{"params",
    "ci95", "n", "rmse", "unit"}``. A bool or a string is no number; ``InputError`` naming ``name``
    and the field. Unknown keys are ignored."""
    if not isinstance(obj, dict):
        raise InputError(f"{name}: expected a JSON object with the curve's coefficients")
    values = {}
    for k in params:
        if k not in obj:
            raise InputError(f"{name}: the curve needs a numeric {k!r}")
        values[k] = real(obj[k], f"{name}: {k}")  # "1.5" and true are no coefficient
    ci = obj.get("ci95")
    if ci is None:
        ci = {}
    if not isinstance(ci, dict):
        raise InputError(f"{name}: ci95 is {type(ci).__name__}, not an object of [low, high] pairs")
    ci = {k: None if ci.get(k) is None else reals(ci[k], f"{name}: ci95.{k}", shape=(2,)).tolist() for k in params}
    n = whole(obj.get("n", 0), f"{name}: n (a count)", lo=0)
    rmse = obj.get("rmse")
    rmse = math.nan if rmse is None else real(rmse, f"{name}: rmse")
    unit = obj.get("unit", "")
    if not isinstance(unit, str):
        raise InputError(f"{name}: unit {unit!r} is not text")
    return {"params": values, "ci95": ci, "n": n, "rmse": rmse, "unit": unit}
