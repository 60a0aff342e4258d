"""The baselines the learned model is compared against (pure NumPy + OpenCV, torch-free).

Curves of the 2016 thesis, fitted to ``(area_px, distance)`` pairs by least squares on the
distance residuals (what its curve-fitting tool did), each with 95 % confidence intervals:

* ``power``      ``d = a x^b + c``                         (the thesis' choice: "the baseline")
* ``quadratic``  ``d = p1 x^2 + p2 x + p3``
* ``rational``   ``d = (p1 x^2 + p2 x + p3) / (x^2 + q1 x + q2)``

Classical estimates from one detected quadrilateral ``corners: (N, 4, 2)``:

* ``formula_range``    the thesis' pinhole "formula" from the angles of view;
* ``thin_lens_range``  the GFV paper's thin-lens magnification ``v = (1 + m) f / m``;
* ``pnp_range``        the calibrated reference: ``cv2.solvePnP`` (IPPE) with known intrinsics.

Areas (``marker_area``): ``"box"`` is the thesis' own area ``(x_TR - x_TL) * (y_BL - y_TL)``
(default), ``"quad"`` the true quadrilateral (shoelace) area.

A fit that cannot be made (fewer rows than parameters, non-positive values, all areas equal)
raises ``InputError``; a fit that does not converge is returned with ``converged=False`` and
a ``message``, and its ``predict`` raises ``FitError`` rather than returning NaN.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..formats.fit_record import read_fit_record
from ..errors import InputError
from ..geometry.lsq import confidence_intervals, covariance, levenberg_marquardt
from ..geometry.planar import check_corners, check_intrinsics, edge_lengths, pose_ippe, shoelace_area, thesis_box_area

CURVES = ("power", "quadratic", "rational")
PARAM_NAMES = {"power": ("a", "b", "c"), "quadratic": ("p1", "p2", "p3"),
               "rational": ("p1", "p2", "p3", "q1", "q2")}
AREA_KINDS = ("box", "quad")
# Exponent range searched by the power fit's profile scan (variable projection).
POWER_B_RANGE = (-4.0, 4.0)
# Extra seeded starting points of the rational fit (its SSR has many local minima).
RATIONAL_STARTS = 40


class FitError(InputError):
    """A curve cannot be fitted, or a failed fit was asked to predict."""


@dataclass
class CurveFit:
    """One fitted curve ``distance = f(area)``; distances in ``unit``, areas in px^2."""

    curve: str
    params: dict[str, float]
    ci95: dict[str, list[float] | None]
    n: int
    rmse: float
    converged: bool
    unit: str = ""
    message: str = ""
    extra: dict = field(default_factory=dict)

    def predict(self, area) -> np.ndarray:
        """Distances for ``area: (N,)`` px^2 (``(N,)``, in ``unit``)."""
        if not self.converged:
            raise FitError(f"{self.curve} fit did not converge ({self.message}); it cannot predict")
        x = _check_positive_array(area, "area")
        return _curve_value(self.curve, [self.params[k] for k in PARAM_NAMES[self.curve]], x)

    def to_json(self) -> dict:
        """``{"curve", <params>, "ci95": {name: [lo, hi] | null}, "n", "rmse", "unit"}``."""
        out: dict = {"curve": self.curve}
        out.update({k: float(v) for k, v in self.params.items()})
        out["ci95"] = {k: (None if v is None else [float(v[0]), float(v[1])]) for k, v in self.ci95.items()}
        out["n"] = int(self.n)
        out["rmse"] = float(self.rmse)
        out["unit"] = self.unit
        return out

    @classmethod
    def from_json(cls, obj: dict, name: str = "coefficients") -> "CurveFit":
        """Read ``to_json``'s format back (unknown keys are ignored)."""
        if not isinstance(obj, dict):
            raise InputError(f"{name}: expected a JSON object with 'curve' and its coefficients")
        curve = obj.get("curve", "power")
        if curve not in CURVES:
            raise InputError(f"{name}: unknown curve {curve!r} (one of {', '.join(CURVES)})")
        r = read_fit_record(obj, PARAM_NAMES[curve], name)
        converged = obj.get("converged", True)  # to_json's records omit it (only converged fits are written)
        if not isinstance(converged, bool):
            raise InputError(f"{name}: converged {converged!r} is not true or false")
        return cls(curve, r["params"], r["ci95"], r["n"], r["rmse"], converged, r["unit"],
                   "" if converged else "the record says it did not converge")


# --------------------------------------------------------------------------- checks
def _check_positive_array(values, name: str) -> np.ndarray:
    try:
        v = np.asarray(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{name}: not numbers") from None
    if v.size == 0:
        raise InputError(f"{name}: no values")
    bad = ~np.isfinite(v) | (v <= 0)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"{name}: values must be positive and finite; item {i} is {v[i]!r}")
    return v


def _check_pairs(area, distance, curve: str) -> tuple[np.ndarray, np.ndarray]:
    x = _check_positive_array(area, "area")
    y = _check_positive_array(distance, "distance")
    if x.shape != y.shape:
        raise InputError(f"area and distance differ in length ({x.size} vs {y.size})")
    k = len(PARAM_NAMES[curve])
    if x.size < k:
        raise FitError(f"{curve} fit needs at least {k} rows (one per parameter), got {x.size}")
    if np.ptp(x) <= 1e-12 * np.max(x):
        raise FitError(f"{curve} fit: all areas are equal, the curve is undetermined")
    if math.log10(float(x.max())) - math.log10(float(x.min())) > 30:
        raise FitError(f"{curve} fit: the areas span {x.min():.3g} to {x.max():.3g} px, more than 30 orders of "
                       "magnitude (are they areas in px?); no curve is fitted to that")
    return x, y


# --------------------------------------------------------------------------- curves
def _curve_value(curve: str, p, x: np.ndarray) -> np.ndarray:
    if curve == "power":
        a, b, c = p
        return a * np.power(x, b) + c
    if curve == "quadratic":
        p1, p2, p3 = p
        return (p1 * x + p2) * x + p3
    p1, p2, p3, q1, q2 = p
    return ((p1 * x + p2) * x + p3) / ((x + q1) * x + q2)


def _curve_jacobian(curve: str, p, x: np.ndarray) -> np.ndarray:
    """``d f / d p`` at ``x: (n,)``, ``(n, k)``."""
    if curve == "power":
        a, b, _ = p
        xb = np.power(x, b)
        return np.stack([xb, a * xb * np.log(x), np.ones_like(x)], axis=1)
    if curve == "quadratic":
        return np.stack([x * x, x, np.ones_like(x)], axis=1)
    p1, p2, p3, q1, q2 = p
    num = (p1 * x + p2) * x + p3
    den = (x + q1) * x + q2
    return np.stack([x * x / den, x / den, 1.0 / den, -num * x / den**2, -num / den**2], axis=1)


def _finish(curve: str, x, y, p, converged: bool, message: str, unit: str, extra=None) -> CurveFit:
    p = np.asarray(p, dtype=np.float64)
    with np.errstate(all="ignore"):
        resid = _curve_value(curve, p, x) - y
    ssr = float(resid @ resid)
    if not (np.all(np.isfinite(p)) and math.isfinite(ssr)):  # never a curve that cannot predict (or be JSON)
        raise FitError(f"{curve} fit: the coefficients overflow for areas of {x.min():.3g} to {x.max():.3g} px "
                       "(are they areas in px?)")
    names = PARAM_NAMES[curve]
    dof = x.size - len(names)
    ci = confidence_intervals(p, covariance(_curve_jacobian(curve, p, x), ssr, dof), dof) if converged else None
    if converged and ci is None:
        message = (message + "; " if message else "") + (
            "no degrees of freedom left for confidence intervals" if dof < 1 else "singular Jacobian: no intervals")
    return CurveFit(curve, {k: float(v) for k, v in zip(names, p)},
                    {k: (None if ci is None else list(ci[i])) for i, k in enumerate(names)},
                    int(x.size), math.sqrt(ssr / x.size), bool(converged), unit, message, extra or {})


def _power_profile(u: np.ndarray, y: np.ndarray, b: float) -> tuple[float, float, float]:
    """For a fixed exponent the power curve is linear in ``(a, c)``: solve it; ``(ssr, a, c)``."""
    with np.errstate(all="ignore"):
        X = np.stack([np.power(u, b), np.ones_like(u)], axis=1)
    if not np.all(np.isfinite(X)):  # areas over too many orders of magnitude for this exponent
        return math.inf, math.nan, math.nan
    try:
        coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    except np.linalg.LinAlgError:
        return math.inf, math.nan, math.nan
    r = X @ coef - y
    return float(r @ r), float(coef[0]), float(coef[1])


def fit_power(area, distance, unit: str = "") -> CurveFit:
    """Least-squares fit of ``distance = a * area^b + c``.

    Robust on this flat problem: (1) start from the log-log line (``c = 0``); (2) scan the
    exponent over ``POWER_B_RANGE`` solving ``(a, c)`` exactly at each ``b`` (variable
    projection: the profile SSR(b) is one-dimensional, so the scan sees its global
    minimum within the range); (3) Levenberg-Marquardt on ``(a, b, c)`` from the better of
    the two starts. Converged only when LM converges and its SSR is not above the profile's
    minimum. Areas are scaled by their median inside the fit for conditioning.
    """
    x, y = _check_pairs(area, distance, "power")
    s = float(np.median(x))
    u = x / s
    # (1) log-log line: log y = log a' + b log u
    slope, icept = np.polyfit(np.log(u), np.log(y), 1)
    starts = [np.array([math.exp(icept), slope, 0.0])]
    # (2) profile scan over the exponent
    grid = np.linspace(*POWER_B_RANGE, 1601)
    grid = grid[np.abs(grid) > 1e-6]
    prof = np.array([_power_profile(u, y, b)[0] for b in grid])
    if not np.isfinite(prof).any():
        raise FitError(f"power fit: the areas span {x.min():.3g} to {x.max():.3g} px, too many orders of "
                       "magnitude for a power curve (are they areas in px?)")
    j = int(np.argmin(prof))
    ssr_p, a_p, c_p = _power_profile(u, y, grid[j])
    starts.append(np.array([a_p, grid[j], c_p]))
    edge = j in (0, grid.size - 1)

    def res(p):
        return p[0] * np.power(u, p[1]) + p[2] - y

    def jac(p):
        return _curve_jacobian("power", p, u)

    best = None
    for p0 in starts:
        r = levenberg_marquardt(res, jac, p0)
        if r.converged and np.all(np.isfinite(r.params)) and (best is None or r.ssr < best.ssr):
            best = r
    extra = {"profile_min_b": float(grid[j]), "profile_min_ssr": ssr_p}
    if best is None:
        return _finish("power", x, y, [a_p * s ** -grid[j], grid[j], c_p], False,
                       "Levenberg-Marquardt did not converge from either start", unit, extra)
    a_s, b, c = best.params
    with np.errstate(over="ignore"):  # an overflow is refused by _finish, not warned about
        p = [a_s * s ** (-b), b, c]
    if best.ssr > ssr_p * (1 + 1e-8) + 1e-300:
        return _finish("power", x, y, p, False,
                       f"local minimum (SSR {best.ssr:.6g}) above the profile minimum ({ssr_p:.6g})", unit, extra)
    if edge and not (POWER_B_RANGE[0] < b < POWER_B_RANGE[1]):
        return _finish("power", x, y, p, False, f"exponent b={b:.4g} runs out of the searched range "
                       f"{POWER_B_RANGE}: the data do not determine a power curve", unit, extra)
    return _finish("power", x, y, p, True, "", unit, extra)


def fit_quadratic(area, distance, unit: str = "") -> CurveFit:
    """Linear least squares for ``p1 x^2 + p2 x + p3`` (in scaled ``x`` for conditioning)."""
    x, y = _check_pairs(area, distance, "quadratic")
    s = float(np.median(x))
    u = x / s
    P = np.polyfit(u, y, 2)
    return _finish("quadratic", x, y, [P[0] / s**2, P[1] / s, P[2]], True, "", unit)


def fit_rational(area, distance, unit: str = "") -> CurveFit:
    """``(p1 x^2 + p2 x + p3) / (x^2 + q1 x + q2)``: linearised start, then LM.

    Start: ``y x^2 = p1 x^2 + p2 x + p3 - q1 x y - q2 y`` solved by linear least squares.
    The SSR has several local minima, some with a pole among the data, so LM also runs from
    ``RATIONAL_STARTS`` fixed seeded starts and the best pole-free minimum is kept; when
    every minimum found has its denominator vanish inside the data's area range the fit
    is marked failed.
    """
    x, y = _check_pairs(area, distance, "rational")
    s = float(np.median(x))
    u = x / s
    A = np.stack([u * u, u, np.ones_like(u), -u * y, -y], axis=1)
    p0, *_ = np.linalg.lstsq(A, y * u * u, rcond=None)

    def res(p):
        return _curve_value("rational", p, u) - y

    def jac(p):
        return _curve_jacobian("rational", p, u)

    # The rational SSR has many local minima, several with a pole among the data: try the
    # linearised start and a fixed, seeded set of others; keep the best pole-free minimum.
    rng = np.random.default_rng(20160101)
    starts = [p0] + [rng.normal(size=5) * np.array([5, 5, 5, 2, 2]) for _ in range(RATIONAL_STARTS)]
    best, best_pole = None, None
    for i, q in enumerate(starts):
        q = np.asarray(q, dtype=np.float64).copy()
        if i > 0:  # random starts: a denominator without poles at negative areas
            q[3:] = np.abs(q[3:])
        r = levenberg_marquardt(res, jac, q, max_iter=500)
        if not r.converged or not np.all(np.isfinite(r.params)):
            continue
        if _has_pole(r.params, u):
            if best_pole is None or r.ssr < best_pole.ssr:
                best_pole = r
        elif best is None or r.ssr < best.ssr:
            best = r

    def orig(P):
        return [P[0], P[1] * s, P[2] * s * s, P[3] * s, P[4] * s * s]

    if best is None:
        if best_pole is None:
            return _finish("rational", x, y, orig(p0), False, "Levenberg-Marquardt did not converge", unit)
        return _finish("rational", x, y, orig(best_pole.params), False,
                       "every minimum found has a pole of the denominator inside the data's area range", unit)
    extra = {}
    if best_pole is not None and best_pole.ssr < best.ssr:
        extra["lower_ssr_with_pole"] = float(best_pole.ssr)
    p = orig(best.params)
    return _finish("rational", x, y, p, True, "", unit, extra)


def _has_pole(P, u: np.ndarray) -> bool:
    """Does ``u^2 + q1 u + q2`` vanish within ``[min u, max u]``?"""
    roots = np.roots([1.0, P[3], P[4]])
    real = roots[np.abs(roots.imag) < 1e-12].real
    return bool(np.any((real >= u.min()) & (real <= u.max())))


def fit_curve(curve: str, area, distance, unit: str = "") -> CurveFit:
    """Dispatch to ``fit_power`` / ``fit_quadratic`` / ``fit_rational``."""
    fits = {"power": fit_power, "quadratic": fit_quadratic, "rational": fit_rational}
    if curve not in fits:
        raise InputError(f"--curve: {curve!r} is not one of {', '.join(CURVES)}")
    return fits[curve](area, distance, unit)


# --------------------------------------------------------------------------- areas
def marker_area(corners, kind: str = "box") -> np.ndarray:
    """Area of ``corners: (..., 4, 2)`` px: the thesis' ``"box"`` or the true ``"quad"``."""
    if kind == "box":
        return thesis_box_area(corners)
    if kind == "quad":
        return shoelace_area(corners)
    raise InputError(f"--area: {kind!r} is not one of {', '.join(AREA_KINDS)}")


# --------------------------------------------------------------------------- classical
def _safe_div(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    out = np.full(np.broadcast(num, den).shape, np.nan)
    np.divide(num, den, out=out, where=np.abs(den) > 1e-9)
    return out


def formula_range_fov(n_cols, n_rows, width_m: float, height_m: float, image_cols: int, image_rows: int,
                      hfov_deg: float, vfov_deg: float) -> np.ndarray:
    """The thesis' formula as printed: ``d1 = W N_cols / (n_cols 2 tan(HFOV/2))``,
    ``d2 = H N_rows / (n_rows 2 tan(VFOV/2))``, distance = mean(d1, d2). ``(N,)`` metres."""
    n_cols = np.abs(np.asarray(n_cols, dtype=np.float64))
    n_rows = np.abs(np.asarray(n_rows, dtype=np.float64))
    d1 = _safe_div(width_m * image_cols, n_cols * 2.0 * math.tan(math.radians(hfov_deg) / 2.0))
    d2 = _safe_div(height_m * image_rows, n_rows * 2.0 * math.tan(math.radians(vfov_deg) / 2.0))
    return 0.5 * (d1 + d2)


def formula_range(corners, intr, width_m: float, height_m: float) -> np.ndarray:
    """The thesis' formula in terms of intrinsics, ``(N,)`` metres.

    ``2 tan(HFOV/2) = N_cols / fx`` (and likewise with ``fy``), so ``d1 = W fx / n_cols``,
    ``d2 = H fy / n_rows``; ``n_cols = x_TR - x_TL`` and ``n_rows = y_BL - y_TL`` are the sides
    of the thesis' area box. NaN where a side is (near) zero.
    """
    c = check_corners(corners).reshape(-1, 4, 2)
    k = check_intrinsics(intr, c.shape[0])
    n_cols = np.abs(c[:, 1, 0] - c[:, 0, 0])
    n_rows = np.abs(c[:, 3, 1] - c[:, 0, 1])
    return 0.5 * (_safe_div(width_m * k[:, 0], n_cols) + _safe_div(height_m * k[:, 1], n_rows))


THIN_LENS_EDGES = ("bottom", "right", "mean")


def thin_lens_range(corners, intr, width_m: float, height_m: float, pixel_pitch_m: float = 1.4e-6,
                    edge: str = "bottom") -> np.ndarray:
    """GFV paper's thin-lens depth ``v = (1 + m) f / m``, ``(N,)`` metres.

    ``m = I / O``: image size over object size, both in metres. ``I = SZ * pitch`` where
    ``SZ`` is the Euclidean length in px of the chosen edge (the paper: one edge used
    consistently, e.g. the bottom edge BL-BR against the marker width; ``"right"``: TR-BR
    against its height; ``"mean"``: the mean of both estimates). The focal length in
    metres is ``f = fx * pitch`` (fx, fy in px from the intrinsics). Assumptions: square
    pixels of pitch ``pixel_pitch_m`` (default 1.4 um, a typical phone sensor); the
    object distance is measured from the lens' front principal plane. In pixels this is
    ``v = W fx / SZ + fx * pitch``: the pinhole estimate plus the focal length, so the pitch
    matters only through that small ``f`` term.
    """
    if edge not in THIN_LENS_EDGES:
        raise InputError(f"edge: {edge!r} is not one of {', '.join(THIN_LENS_EDGES)}")
    if not (pixel_pitch_m > 0 and math.isfinite(pixel_pitch_m)):
        raise InputError(f"pixel pitch: {pixel_pitch_m!r} must be a positive number of metres")
    c = check_corners(corners).reshape(-1, 4, 2)
    k = check_intrinsics(intr, c.shape[0])
    e = edge_lengths(c)  # TL-TR, TR-BR, BR-BL, BL-TL

    def v(sz_px, obj_m, f_px):
        f_m = f_px * pixel_pitch_m
        m = sz_px * pixel_pitch_m / obj_m
        return _safe_div((1.0 + m) * f_m, m)

    vb = v(e[:, 2], width_m, k[:, 0])
    vr = v(e[:, 1], height_m, k[:, 1])
    return {"bottom": vb, "right": vr, "mean": 0.5 * (vb + vr)}[edge]


def pnp_range(corners, intr, width_m: float, height_m: float) -> dict:
    """Calibrated reference: pose of each quad by ``cv2.solvePnP`` (IPPE) with known intrinsics.

    ``corners: (N, 4, 2)``, ``intr: (4,)`` or ``(N, 4)``; returns ``{"range_m", "depth_m",
    "view_angle_deg"}`` of ``(N,)`` arrays, NaN where no pose exists.
    """
    from ..geometry.planar import angles_from_pose

    c = check_corners(corners).reshape(-1, 4, 2)
    k = check_intrinsics(intr, c.shape[0])
    out = {key: np.full(c.shape[0], np.nan) for key in ("range_m", "depth_m", "view_angle_deg")}
    for i in range(c.shape[0]):
        try:
            R, t = pose_ippe(c[i], k[i], width_m, height_m)
        except InputError:
            continue
        a = angles_from_pose(R, t)
        for key in out:
            out[key][i] = a[key]
    return out
