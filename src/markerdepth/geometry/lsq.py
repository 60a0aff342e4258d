"""The project's one nonlinear least-squares toolkit, pure NumPy (no scipy): Levenberg-Marquardt
(plain, and iteratively reweighted for robust losses), parameter covariance from the Jacobian,
and the Student-t quantile for confidence intervals.

Its users: the thesis' curves (``analysis.baselines``), the room position (``apps.locate``),
calibration from captures (``geometry.calibration``, intrinsics and every pose together) and
temporal pose fusion (``apps.pose_fusion``, Cauchy-weighted). The curves are fitted the way a
curve-fitting tool does: least squares on the residuals ``f(x; p) - y``, 95 % intervals
``p_i +- t_{0.975, n - k} * sqrt(C_ii)`` with ``C = s^2 (J^T J)^-1`` and
``s^2 = SSR / (n - k)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np


# --------------------------------------------------------------------------- Student t
def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the regularised incomplete beta function (modified Lentz)."""
    tiny = 1e-300
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 400):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-15:
            break
    return h


def betainc(a: float, b: float, x: float) -> float:
    """Regularised incomplete beta ``I_x(a, b)`` for ``a, b > 0``, ``0 <= x <= 1``."""
    if not (a > 0 and b > 0):
        raise ValueError(f"betainc: a and b must be positive, got {a}, {b}")
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    lbeta = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
    front = math.exp(lbeta + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _betacf(a, b, x) / a
    return 1.0 - front * _betacf(b, a, 1.0 - x) / b


def student_t_cdf(t: float, df: float) -> float:
    """CDF of Student's t with ``df`` degrees of freedom."""
    if df <= 0:
        raise ValueError(f"student_t_cdf: df must be positive, got {df}")
    tail = 0.5 * betainc(df / 2.0, 0.5, df / (df + t * t))
    return 1.0 - tail if t > 0 else tail


def student_t_ppf(p: float, df: float) -> float:
    """Quantile of Student's t (e.g. ``student_t_ppf(0.975, 6) = 2.4469``), by bisection."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"student_t_ppf: p must be in (0, 1), got {p}")
    if df <= 0:
        raise ValueError(f"student_t_ppf: df must be positive, got {df}")
    if p < 0.5:
        return -student_t_ppf(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while student_t_cdf(hi, df) < p:
        hi *= 2.0
        if hi > 1e12:
            return math.inf
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if student_t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-13 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


# --------------------------------------------------------------------------- LM
@dataclass
class LMResult:
    params: np.ndarray  # (k,)
    ssr: float
    converged: bool
    iterations: int
    message: str


def damped_step(A: np.ndarray, g: np.ndarray, lam: float) -> np.ndarray:
    """Marquardt's step ``(k,)``: solves ``(A + lam diag(A)) x = -g`` for the normal matrix
    ``A = J^T W J (k, k)`` and gradient ``g = J^T W r (k,)`` (diagonal floored at 1e-300, so a
    column of zeros stays solvable). Raises ``numpy.linalg.LinAlgError`` when singular."""
    return np.linalg.solve(A + lam * np.diag(np.maximum(np.diag(A), 1e-300)), -g)


def levenberg_marquardt(residual: Callable[[np.ndarray], np.ndarray],
                        jacobian: Callable[[np.ndarray], np.ndarray],
                        p0, max_iter: int = 2000, gtol: float = 1e-10,
                        ftol: float = 1e-15, xtol: float = 1e-13) -> LMResult:
    """Minimise ``sum(residual(p)**2)`` from ``p0`` (Marquardt's diagonal scaling).

    ``residual(p) -> (n,)``, ``jacobian(p) -> (n, k)``. Converged when the scaled gradient
    ``max |J^T r| / (|J_col| |r|)`` is below ``gtol``, or when a successful step changes
    neither the SSR (relative ``ftol``) nor the parameters (relative ``xtol``). A
    non-finite residual counts as a rejected step.
    """
    p = np.asarray(p0, dtype=np.float64).copy()
    r = residual(p)
    if not np.all(np.isfinite(r)):
        return LMResult(p, math.inf, False, 0, "residuals not finite at the starting point")
    ssr = float(r @ r)
    lam = 1e-3
    for it in range(1, max_iter + 1):
        J = jacobian(p)
        if not np.all(np.isfinite(J)):
            return LMResult(p, ssr, False, it, "Jacobian not finite")
        g = J.T @ r
        colnorm = np.linalg.norm(J, axis=0)
        if ssr == 0.0 or np.max(np.abs(g) / np.maximum(colnorm * math.sqrt(ssr), 1e-300)) < gtol:
            return LMResult(p, ssr, True, it, "gradient below tolerance")
        A = J.T @ J
        improved = False
        while lam < 1e16:
            try:
                step = damped_step(A, g, lam)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            p_new = p + step
            r_new = residual(p_new)
            ssr_new = float(r_new @ r_new) if np.all(np.isfinite(r_new)) else math.inf
            if ssr_new < ssr:
                small_f = (ssr - ssr_new) <= ftol * ssr
                small_x = np.all(np.abs(step) <= xtol * (np.abs(p) + xtol))
                p, r, ssr = p_new, r_new, ssr_new
                lam = max(lam / 3.0, 1e-12)
                improved = True
                if small_f and small_x:
                    return LMResult(p, ssr, True, it, "step and SSR change below tolerance")
                break
            lam *= 4.0
        if not improved:
            # No step reduces the SSR even with a huge damping: a (numerical) minimum.
            return LMResult(p, ssr, True, it, "no descent step left (local minimum)")
    return LMResult(p, ssr, False, max_iter, f"no convergence in {max_iter} iterations")


@dataclass
class IRLSResult:
    params: np.ndarray  # (k,)
    residuals: np.ndarray  # (n,) at params
    jacobian: np.ndarray  # (n, k) at params
    weights: np.ndarray  # (n,) the last weights (from the residuals at params)


def reweighted_levenberg_marquardt(evaluate: Callable[[np.ndarray], tuple],
                                   reweight: Callable[[np.ndarray, np.ndarray | None], np.ndarray],
                                   p0, iterations: int = 20, tries: int = 8, rtol: float = 1e-10) -> IRLSResult:
    """Minimise ``sum(w * r**2)`` where the row weights ``w`` follow the residuals (a robust loss
    whose scale is re-estimated from the data, e.g. Cauchy weights of each frame).

    ``evaluate(p) -> (r (n,), J (n, k))``; a non-finite ``r`` marks ``p`` outside the domain
    (the step is rejected). ``reweight(r, w_before) -> w (n,)``, called with ``None`` first.
    Each iteration takes one Marquardt step on the current weights (up to ``tries`` dampings,
    x10 each), then re-weights; it stops after ``iterations``, when no damping reduces the
    weighted cost, or when the relative decrease is below ``rtol``. Raises ``ValueError`` when
    the residuals at ``p0`` are not finite.
    """
    p = np.asarray(p0, dtype=np.float64).copy()
    r, J = evaluate(p)
    if not np.all(np.isfinite(r)):
        raise ValueError("reweighted_levenberg_marquardt: residuals not finite at the starting point")
    w = reweight(r, None)
    cost = float(np.sum(w * r ** 2))
    lam = 1e-3
    for _ in range(int(iterations)):
        A = J.T @ (J * w[:, None])
        g = J.T @ (w * r)
        improved = False
        for _ in range(int(tries)):
            try:
                step = damped_step(A, g, lam)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            r_new, J_new = evaluate(p + step)
            c_new = float(np.sum(w * r_new ** 2)) if np.all(np.isfinite(r_new)) else math.inf
            if c_new < cost:
                p, r, J = p + step, r_new, J_new
                lam = max(lam / 10.0, 1e-9)
                rel = (cost - c_new) / max(cost, 1e-300)
                improved = True
                break
            lam *= 10.0
        w = reweight(r, w)
        cost = float(np.sum(w * r ** 2))
        if not improved or rel < rtol:
            break
    return IRLSResult(p, r, J, w)


def normal_inverse(J: np.ndarray, rcond: float = 1e-13) -> np.ndarray | None:
    """``(J^T J)^-1 (k, k)`` of ``J (n, k)``, columns scaled first so that very different
    parameter magnitudes do not ruin the conditioning; ``None`` when a column is zero or not
    finite, or the smallest scaled singular value is at most ``rcond`` times the largest."""
    J = np.asarray(J, dtype=np.float64)
    scale = np.linalg.norm(J, axis=0)
    if np.any(scale == 0) or not np.all(np.isfinite(J)):
        return None
    _, sv, vt = np.linalg.svd(J / scale, full_matrices=False)
    if sv[-1] <= rcond * sv[0]:
        return None
    return ((vt.T / sv**2) @ vt) / np.outer(scale, scale)


def covariance(J: np.ndarray, ssr: float, dof: int, rcond: float = 1e-13) -> np.ndarray | None:
    """``s^2 (J^T J)^-1`` with ``s^2 = ssr / dof``, ``(k, k)``; ``None`` when ``dof < 1`` or
    ``J`` is rank-deficient. Columns are scaled first so that very different parameter
    magnitudes (e.g. ``x^2`` against ``1``) do not ruin the conditioning."""
    if dof < 1:
        return None
    inv = normal_inverse(J, rcond)
    return None if inv is None else (ssr / dof) * inv


def confidence_intervals(params: np.ndarray, cov: np.ndarray | None, dof: int,
                         level: float = 0.95) -> list[tuple[float, float]] | None:
    """``p_i +- t_{(1+level)/2, dof} sqrt(C_ii)``; ``None`` when ``cov`` is ``None``."""
    if cov is None:
        return None
    t = student_t_ppf(0.5 + level / 2.0, dof)
    half = t * np.sqrt(np.maximum(np.diag(cov), 0.0))
    return [(float(p - h), float(p + h)) for p, h in zip(params, half)]
