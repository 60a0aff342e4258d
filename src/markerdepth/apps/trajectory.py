"""Trajectories from per-frame poses: positions, the GFV paper's adaptive sigma gate, smoothing.

Pure NumPy. Conventions
-----------------------
* ``mode="camera"`` (marker fixed, camera moving): the camera centre in the *issue-facing*
  marker frame: origin at the marker centre, x along its width to the right, y down along its
  height, z OUT of its face towards the camera. Our internal marker frame
  (``markerdepth.geometry.planar``) has z INTO the face, so ``C = -R^T t`` and then ``z -> -z``
  (the output frame is therefore left-handed; a camera in front of the marker has z > 0).
* ``mode="object"`` (camera fixed, marker moving): the marker centre in the camera frame, ``t``.

Missing frames (marker not found) are rows of NaN in ``(N, 3)`` position arrays.

The adaptive gate (GFV paper, digest section B): residuals against a robust running fit,
gates of 3, 4, 5 and 6 sigma, the tightest gate whose rejection rate stays at or under 7 %.
Smoothing: a moving average of N frames over the kept frames, or per-coordinate polynomials
whose order is chosen where the residual norm stops falling, with R^2.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..geometry.planar import project_so3, rotation_angle

DEFAULT_GATES = (3.0, 4.0, 5.0, 6.0)
DEFAULT_MAX_REJECT = 0.07
MAD_TO_SIGMA = 1.4826


# --------------------------------------------------------------------------- positions
def _check_rt(R, t) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.ndim == 2:
        R, t = R[None], t.reshape(1, -1)
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise InputError(f"R: expected shape (N, 3, 3), got {tuple(R.shape)}")
    if t.shape != (R.shape[0], 3):
        raise InputError(f"t: expected shape ({R.shape[0]}, 3), got {tuple(t.shape)}")
    return R, t


def camera_in_marker(R, t) -> np.ndarray:
    """Camera centre in the issue-facing marker frame (z out of the face), ``(N, 3)`` m.

    ``R: (N, 3, 3)`` or ``(3, 3)`` marker-to-camera rotations, ``t: (N, 3)`` or ``(3,)``
    marker centre in the camera frame. NaN rows stay NaN. Returns ``(N, 3)``.
    """
    R, t = _check_rt(R, t)
    c = -np.einsum("nji,nj->ni", R, t)  # -R^T t
    c[:, 2] = -c[:, 2]
    return c


def positions_from_poses(R, t, found=None, mode: str = "camera") -> np.ndarray:
    """Per-frame positions, ``(N, 3)`` with NaN rows where ``found`` is false.

    ``mode="camera"``: the camera in the marker frame (see module docstring);
    ``mode="object"``: the marker in the camera frame (``t``).
    """
    if mode not in ("camera", "object"):
        raise InputError(f"mode: {mode!r} is not 'camera' or 'object'")
    R, t = _check_rt(R, t)
    out = camera_in_marker(R, t) if mode == "camera" else t.copy()
    if found is not None:
        f = np.asarray(found, dtype=bool).reshape(-1)
        if f.shape[0] != out.shape[0]:
            raise InputError(f"found: expected {out.shape[0]} flags, got {f.shape[0]}")
        out[~f] = np.nan
    return out


# --------------------------------------------------------------- GFV pan-only baseline
def smooth_rotations(frames, R, found, window: int = 7, outlier_deg: float = 8.0) -> np.ndarray:
    """Robust windowed mean of per-frame rotations, ``(N, 3, 3)``.

    frames: (N,); R: (N, 3, 3) marker-to-camera rotations; found: (N,) bool. A camera moves
    smoothly, but a planar marker's rotation from four corners is ill-conditioned (near
    face-on, a 0.5 px corner error tilts it by degrees, and IPPE's two mirror solutions swap),
    and the camera's position ``-R^T t`` inherits that error times the range. Each found
    frame's rotation is replaced by the chordal mean (projected to SO(3)) of the found
    rotations within ``window`` frames, after dropping those more than ``outlier_deg`` from
    the window's median-nearest rotation. Frames not found are returned unchanged.
    """
    f = np.asarray(frames, float)
    Rs = np.asarray(R, float).copy()
    ok = np.asarray(found, bool) & np.all(np.isfinite(Rs.reshape(len(Rs), -1)), axis=1)
    if Rs.ndim != 3 or Rs.shape[1:] != (3, 3) or len(Rs) != len(f):
        raise InputError(f"smooth_rotations: R must be (N, 3, 3) with N = len(frames), got {Rs.shape}")
    out = Rs.copy()
    idx = np.flatnonzero(ok)
    lim = math.radians(outlier_deg)
    for i in idx:
        near = idx[np.abs(f[idx] - f[i]) <= window]
        W = Rs[near]
        # the rotation with the smallest median angle to the others anchors the window
        ang = np.array([np.median(rotation_angle(W[k], W)) for k in range(len(W))])
        anchor = W[int(np.argmin(ang))]
        keep = rotation_angle(anchor, W) <= lim
        out[i] = project_so3(W[keep].sum(axis=0)) if keep.any() else Rs[i]
    return out


def gfv_pan_angle(corners) -> np.ndarray:
    """The GFV paper's pan from the bottom edge: ``atan(|y2 - y1| / |x2 - x1|)``, radians.

    ``corners: (N, 4, 2)`` (TL, TR, BR, BL); the bottom edge runs BL -> BR. Positive when
    ``y_BL < y_BR`` (paper: positive when y_lb < y_rb). Rough: it mixes roll and perspective.
    Returns ``(N,)``.
    """
    c = np.asarray(corners, dtype=np.float64)
    if c.ndim != 3 or c.shape[1:] != (4, 2):
        raise InputError(f"corners: expected shape (N, 4, 2), got {tuple(c.shape)}")
    bl, br = c[:, 3], c[:, 2]
    ang = np.arctan2(np.abs(br[:, 1] - bl[:, 1]), np.abs(br[:, 0] - bl[:, 0]))
    return np.where(bl[:, 1] < br[:, 1], ang, -ang)


def gfv_object_points(corners, distance_m, width_m: float, height_m: float, cx: float, cy: float) -> np.ndarray:
    """The GFV paper's 3-D point of the object centroid, ``(N, 3)`` m.

    ``[X, Y, Z] = [x_n * W / SZ_x, y_n * H / SZ_y, d_n]`` with ``(x_n, y_n)`` the centroid of
    ``corners: (N, 4, 2)`` relative to the principal point ``(cx, cy)``, ``SZ_x`` the length
    of the bottom edge and ``SZ_y`` of the right edge in pixels (the paper's edge rule), and
    ``d_n = distance_m: (N,)`` from any ranging method.
    """
    c = np.asarray(corners, dtype=np.float64)
    d = np.asarray(distance_m, dtype=np.float64).reshape(-1)
    if c.ndim != 3 or c.shape[1:] != (4, 2) or d.shape[0] != c.shape[0]:
        raise InputError(f"corners (N, 4, 2) and distance_m (N,) disagree: {c.shape}, {d.shape}")
    sz_x = np.linalg.norm(c[:, 2] - c[:, 3], axis=1)  # bottom edge BL-BR
    sz_y = np.linalg.norm(c[:, 2] - c[:, 1], axis=1)  # right edge TR-BR
    cen = c.mean(axis=1) - np.array([cx, cy])
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.stack([cen[:, 0] * width_m / sz_x, cen[:, 1] * height_m / sz_y, d], axis=1)


def gfv_camera_path(points, theta) -> np.ndarray:
    """The GFV paper's pan-only camera path ``(x'_n, y'_n, z'_n)``, ``(N, 3)`` m.

    ``points: (N, 3)`` object points ``[X(n), Y(n), Z(n)]`` (from ``gfv_object_points``),
    ``theta: (N,)`` pan of frame n against frame 1 (radians). From
    ``[X(n) Y(n) Z(n)]^T = R_y(theta) [X(1) Y(1) Z(1)]^T - [x'_n y'_n z'_n]^T``:
    ``x'_n = X(1) cos(theta) - Z(1) sin(theta) - X(n)``, ``y'_n = Y(1) - Y(n)``,
    ``z'_n = X(1) sin(theta) + Z(1) cos(theta) - Z(n)`` (the paper misprints X(n) in the
    last line). The first frame is taken as aligned with the world. Exact only for a camera
    that pans about its own y axis and translates; a documented baseline, not our method.
    """
    p = np.asarray(points, dtype=np.float64)
    th = np.asarray(theta, dtype=np.float64).reshape(-1)
    if p.ndim != 2 or p.shape[1] != 3 or th.shape[0] != p.shape[0]:
        raise InputError(f"points (N, 3) and theta (N,) disagree: {p.shape}, {th.shape}")
    X1, Y1, Z1 = p[0]
    c, s = np.cos(th), np.sin(th)
    return np.stack([X1 * c - Z1 * s - p[:, 0], Y1 - p[:, 1], X1 * s + Z1 * c - p[:, 2]], axis=1)


# ------------------------------------------------------------------------- running fit
def _check_series(frames, positions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[0] == 0:
        raise InputError(f"positions: expected shape (N, D) with N >= 1, got {tuple(p.shape)}")
    f = np.arange(p.shape[0], dtype=np.float64) if frames is None else np.asarray(frames, dtype=np.float64).reshape(-1)
    if f.shape[0] != p.shape[0]:
        raise InputError(f"frames: expected {p.shape[0]} values, got {f.shape[0]}")
    if np.any(np.diff(f) <= 0):
        raise InputError("frames: must be strictly increasing")
    valid = np.all(np.isfinite(p), axis=1)
    return f, p, valid


def _theil_sen_at(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Value at ``x = 0`` of the Theil-Sen line through ``(x: (M,), y: (M, D))``, ``(D,)``."""
    if x.shape[0] == 1:
        return y[0].copy()
    i, j = np.triu_indices(x.shape[0], 1)
    dx = x[j] - x[i]
    slope = np.median((y[j] - y[i]) / dx[:, None], axis=0)
    return np.median(y - x[:, None] * slope, axis=0)


def local_robust_sigma(frames, residuals, window: int | None = 31,
                       return_center: bool = False):
    """Per-frame, per-coordinate robust sigma (1.4826 * MAD) of ``residuals: (N, D)`` over a
    centred window of ``window`` frames (NaN rows ignored); ``window=None``: one global
    sigma for all frames. Returns ``(N, D)``, floored at a tiny positive value; with
    ``return_center`` also the local median of the residuals, ``(N, D)``."""
    f = np.asarray(frames, dtype=np.float64)
    r = np.asarray(residuals, dtype=np.float64)
    ok = np.all(np.isfinite(r), axis=1)
    out = np.full(r.shape, np.nan)
    cen = np.full(r.shape, np.nan)
    if np.any(ok):
        ro = r[ok]
        if window is None:
            out[:] = robust_sigma(ro)
            cen[:] = np.median(ro, axis=0)
        else:
            half = int(window) // 2
            fo = f[ok]
            lo = np.searchsorted(fo, f - half, side="left")
            hi = np.searchsorted(fo, f + half, side="right")
            for i in range(f.shape[0]):
                seg = ro[lo[i]:hi[i]] if hi[i] - lo[i] >= 5 else ro
                out[i] = robust_sigma(seg)
                cen[i] = np.median(seg, axis=0)
    return (out, cen) if return_center else out


def running_fit(frames, positions, window: int = 15, degree: int = 2,
                sigma_window: int | None = 31) -> tuple[np.ndarray, np.ndarray]:
    """Robust local fit of a path: what each frame 'should' be from its neighbours.

    ``positions: (N, D)`` (NaN rows = missing). Two passes over a centred window of
    ``window`` frames (frame index): a local Theil-Sen line per coordinate (robust to up to
    ~29 % outliers in the window and unbiased on straight stretches and at the ends), then a
    local polynomial of ``degree`` fitted by least squares to the window's frames within 4
    robust sigma of the first pass (removes the line's bias on curved paths). Frames with too
    few such neighbours keep the first pass. Returns ``(fit: (N, D), sigma: (N, D))``, sigma
    being ``local_robust_sigma`` of the final residuals; NaN where no valid neighbour exists.
    """
    f, p, valid = _check_series(frames, positions)
    if int(window) < 3:
        raise InputError(f"window: must be at least 3 frames, got {window}")
    half = int(window) // 2
    n, d = p.shape
    first = np.full((n, d), np.nan)
    idx = np.flatnonzero(valid)
    fv, pv = f[idx], p[idx]
    lo = np.searchsorted(fv, f - half, side="left")
    hi = np.searchsorted(fv, f + half, side="right")
    for i in range(n):
        if hi[i] > lo[i]:
            first[i] = _theil_sen_at(fv[lo[i]:hi[i]] - f[i], pv[lo[i]:hi[i]])
    res = np.where(valid[:, None], p - first, np.nan)
    sig, cen = local_robust_sigma(f, res, sigma_window, return_center=True)
    # Precision floor: deviations below 1e-6 of the path's extent are never outliers.
    floor = 1e-6 * np.maximum(np.ptp(pv, axis=0), 1e-9) if pv.shape[0] else 1e-12
    sig = np.maximum(sig, floor)
    # Deviations from the local median residual: the line's own bias on a curve is no outlier.
    keep = valid & np.all(np.abs(res - cen) <= 4.0 * sig, axis=1)
    out = first.copy()
    kidx = np.flatnonzero(keep)
    fk, pk = f[kidx], p[kidx]
    lo = np.searchsorted(fk, f - half, side="left")
    hi = np.searchsorted(fk, f + half, side="right")
    for i in range(n):
        if hi[i] - lo[i] >= degree + 3:
            x = (fk[lo[i]:hi[i]] - f[i]) / max(half, 1)
            V = np.vander(x, degree + 1, increasing=True)
            coef, *_ = np.linalg.lstsq(V, pk[lo[i]:hi[i]], rcond=None)
            out[i] = coef[0]
    res = np.where(valid[:, None], p - out, np.nan)
    return out, np.maximum(local_robust_sigma(f, res, sigma_window), floor)


def robust_sigma(residuals) -> np.ndarray:
    """Per-column robust sigma ``1.4826 * MAD`` of ``(M, D)`` residuals, ``(D,)``; floored
    at a tiny positive value so noise-free data do not divide by zero."""
    r = np.asarray(residuals, dtype=np.float64)
    if r.ndim == 1:
        r = r[:, None]
    if r.shape[0] == 0:
        return np.full(r.shape[1], np.nan)
    mad = np.median(np.abs(r - np.median(r, axis=0)), axis=0)
    return np.maximum(MAD_TO_SIGMA * mad, 1e-12)


# ------------------------------------------------------------------------------- gate
@dataclass
class GateResult:
    """Outcome of the adaptive sigma gate.

    ``inlier: (N,)`` kept frames (False for rejected and for missing frames);
    ``score: (N,)`` max over coordinates of |residual| / sigma (NaN for missing frames);
    ``rates``: gate -> fraction of the valid frames it rejects.
    """

    chosen_gate: float
    gate_ok: bool  # False when no gate met max_reject (the loosest one is used)
    rates: dict
    sigma: np.ndarray  # (D,) median over frames of the (local) robust sigma per coordinate
    inlier: np.ndarray
    score: np.ndarray
    fit: np.ndarray  # (N, D) the running fit
    n_valid: int
    max_reject: float
    local_sigma: np.ndarray | None = None  # (N, D) per-frame robust sigma used for the scores

    @property
    def rejected(self) -> np.ndarray:
        """``(N,)`` frames that were found but rejected by the chosen gate."""
        return np.isfinite(self.score) & ~self.inlier

    def to_json(self) -> dict:
        return {
            "chosen_gate_sigma": self.chosen_gate,
            "gate_ok": self.gate_ok,
            "rejection_rate_by_gate": {f"{g:g}": r for g, r in self.rates.items()},
            "max_reject": self.max_reject,
            "residual_sigma_m": [float(s) for s in self.sigma],
            "n_valid": self.n_valid,
            "n_rejected": int(self.rejected.sum()),
        }


def parse_gates(text) -> tuple[float, ...]:
    """``"3,4,5,6"`` -> ``(3.0, 4.0, 5.0, 6.0)`` (sorted, positive)."""
    try:
        gates = tuple(sorted(float(g) for g in str(text).split(",") if g.strip()))
    except ValueError:
        raise InputError(f"--gates: {text!r} is not a comma-separated list of numbers") from None
    if not gates or any(not math.isfinite(g) or g <= 0 for g in gates):
        raise InputError(f"--gates: {text!r} must list positive numbers, e.g. 3,4,5,6")
    return gates


def choose_gate(score, n_valid: int, gates=DEFAULT_GATES, max_reject: float = DEFAULT_MAX_REJECT):
    """The GFV paper's choice: the tightest of ``gates`` whose rejection rate (frames with
    ``score`` above it over ``n_valid`` found frames; NaN scores never count) is at most
    ``max_reject``; the loosest one when none is. Returns ``(gate, gate_ok, {gate: rate})``."""
    s = np.asarray(score, dtype=np.float64)
    gates = tuple(sorted(float(g) for g in gates))
    if not gates or any(not math.isfinite(g) or g <= 0 for g in gates):
        raise InputError(f"gates: must be positive numbers, got {gates}")
    with np.errstate(invalid="ignore"):
        rates = {g: float(np.sum(s > g)) / max(int(n_valid), 1) for g in gates}
    chosen = next((g for g in gates if rates[g] <= max_reject), None)
    return (gates[-1] if chosen is None else chosen), chosen is not None, rates


def adaptive_gate(frames, positions, gates=DEFAULT_GATES, max_reject: float = DEFAULT_MAX_REJECT,
                  window: int = 15, sigma_window: int | None = 31, sigma_floor: float = 0.0) -> GateResult:
    """The GFV paper's adaptive sigma gate on a path ``positions: (N, D)`` (NaN = missing).

    Residuals against ``running_fit``; each coordinate's residual is divided by its robust
    sigma (local over ``sigma_window`` frames, so that noise that grows with range along the
    path does not count as outliers; ``None`` = one global sigma as in the paper) and a
    frame's score is the largest of them; gate ``k`` rejects frames with score
    > k. The tightest gate whose rejection rate (rejected / valid frames) is <= ``max_reject``
    is chosen; when none is, the loosest gate is used and ``gate_ok`` is False.

    ``sigma_floor``: each frame's sigma is at least this fraction of its distance ``|p|``
    (the ranging precision): a deviation the measurement cannot resolve is no outlier, however
    quiet its neighbours are (0 = the paper's plain robust sigma).
    """
    f, p, valid = _check_series(frames, positions)
    if not 0.0 <= float(sigma_floor) < 1.0:
        raise InputError(f"sigma_floor: must be within 0-1 (a fraction of the distance), got {sigma_floor}")
    gates = tuple(sorted(float(g) for g in gates))
    if not gates or any(g <= 0 for g in gates):
        raise InputError(f"gates: must be positive numbers, got {gates}")
    if not 0.0 <= float(max_reject) <= 1.0:
        raise InputError(f"max_reject: must be within 0-1, got {max_reject}")
    n_valid = int(valid.sum())
    score = np.full(p.shape[0], np.nan)
    if n_valid == 0:
        return GateResult(gates[-1], False, {g: 0.0 for g in gates}, np.full(p.shape[1], np.nan),
                          np.zeros(p.shape[0], bool), score, np.full_like(p, np.nan), 0, float(max_reject),
                          np.full_like(p, np.nan))
    fit, sig = running_fit(f, p, window=window, sigma_window=sigma_window)
    if sigma_floor > 0:
        sig = np.maximum(sig, float(sigma_floor) * np.linalg.norm(p, axis=1)[:, None])
    res = p - fit
    ok = valid & np.all(np.isfinite(res), axis=1) & np.all(np.isfinite(sig), axis=1)
    score[ok] = np.max(np.abs(res[ok]) / sig[ok], axis=1)
    chosen, gate_ok, rates = choose_gate(score, n_valid, gates, max_reject)
    inlier = ok & (score <= chosen)
    return GateResult(chosen, gate_ok, rates, np.nanmedian(sig[ok], axis=0), inlier, score, fit,
                      n_valid, float(max_reject), sig)


# -------------------------------------------------------------------------- smoothing
@dataclass
class SmoothResult:
    """A smoothed path ``smoothed: (N, D)`` (NaN where it is undefined).

    ``orders``/``r2`` per coordinate for ``method="poly"``; ``residual_norms[d][k]`` is the
    residual norm of order k for coordinate d.
    """

    method: str
    smoothed: np.ndarray
    window: int | None = None
    orders: list = field(default_factory=list)
    r2: list = field(default_factory=list)
    r2_total: float | None = None
    residual_norms: list = field(default_factory=list)

    def to_json(self) -> dict:
        out = {"method": self.method}
        if self.window is not None:
            out["window_frames"] = self.window
        if self.method == "poly":
            out.update(orders=self.orders, r2=self.r2, r2_total=self.r2_total,
                       residual_norms=self.residual_norms)
        return out


def parse_smooth(text: str) -> tuple[str, int | None]:
    """``"ma:3"`` -> ("ma", 3), ``"poly"`` -> ("poly", None), ``"none"`` -> ("none", None)."""
    s = str(text).strip().lower()
    if s in ("none", "poly"):
        return s, None
    if s.startswith("ma:"):
        try:
            n = int(s[3:])
        except ValueError:
            n = 0
        if n >= 1:
            return "ma", n
    raise InputError(f"--smooth: {text!r} is not 'ma:N' (N >= 1 frames), 'poly' or 'none'")


def moving_average(frames, positions, keep, n: int) -> SmoothResult:
    """Centred moving average over ``n`` frames (frame index), using only ``keep`` frames.

    ``positions: (N, D)``, ``keep: (N,)`` bool. Every frame (also rejected or missing ones)
    gets the mean of the kept frames within ``n // 2`` frames of it (an even ``n`` uses the
    frames ``i - n/2 .. i + n/2 - 1``); NaN where none is kept.
    """
    f, p, _ = _check_series(frames, positions)
    k = np.asarray(keep, dtype=bool).reshape(-1)
    if k.shape[0] != p.shape[0]:
        raise InputError(f"keep: expected {p.shape[0]} flags, got {k.shape[0]}")
    if int(n) < 1:
        raise InputError(f"moving average: window must be >= 1 frame, got {n}")
    k = k & np.all(np.isfinite(p), axis=1)
    lo_off, hi_off = (n - 1) // 2, n // 2
    if n % 2 == 0:
        lo_off, hi_off = n // 2, n // 2 - 1
    fk = f[k]
    csum = np.vstack([np.zeros((1, p.shape[1])), np.cumsum(p[k], axis=0)])
    lo = np.searchsorted(fk, f - lo_off, side="left")
    hi = np.searchsorted(fk, f + hi_off, side="right")
    cnt = (hi - lo)[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        out = (csum[hi] - csum[lo]) / cnt
    out[cnt[:, 0] == 0] = np.nan
    return SmoothResult("ma", out, window=int(n))


def _select_order(norms: list[float], dof: list[int], min_gain: float, lookahead: int) -> int:
    """Smallest order after which the residual RMS per degree of freedom stops falling."""
    rms = [math.sqrt(nr * nr / max(df, 1)) for nr, df in zip(norms, dof)]
    for k in range(len(rms)):
        ahead = rms[k + 1:k + 1 + lookahead]
        if not ahead or min(ahead) >= rms[k] * (1.0 - min_gain):
            return k
    return len(rms) - 1


def _legendre_fits(u: np.ndarray, y: np.ndarray, w, top: int):
    """Legendre fits of ``y (n,)`` on ``u (n,)`` in [-1, 1] of orders 0 .. ``top`` (weights ``w``
    or None): ``(coefficients per order, weighted residual norms, degrees of freedom)``."""
    leg = np.polynomial.legendre
    fits, norms, dofs = [], [], []
    for order in range(top + 1):
        c = leg.legfit(u, y, order, w=w)
        r = y - leg.legval(u, c)
        fits.append(c)
        norms.append(float(np.linalg.norm(r if w is None else r * w)))
        dofs.append(len(y) - order - 1)
    return fits, norms, dofs


def polynomial_smooth(frames, positions, keep, t=None, sigma=None, max_order: int = 15,
                      min_gain: float = 0.02, lookahead: int = 2) -> SmoothResult:
    """Per-coordinate polynomial smoothing with the order chosen where the residual norm
    stops falling (GFV paper), R^2 reported.

    ``positions: (N, D)``, ``keep: (N,)``; ``t: (N,)`` the abscissa (default: frame index;
    a path parameter may be given); ``sigma: (N, D)`` optional per-frame noise (e.g. the
    gate's ``local_sigma``) for a weighted fit (weights 1 / sigma; the residual norms are then
    weighted too). Legendre series on ``t`` mapped to [-1, 1]. For each
    order ``k = 0 .. max_order`` the residual norm over the kept frames is computed; the chosen
    order is the smallest one after which the residual RMS per degree of freedom drops by less
    than ``min_gain`` (relative) within the next ``lookahead`` orders (2 so that even or odd
    paths, whose every other order adds nothing, are not stopped early). Frames outside the
    kept frames' span of ``t`` get NaN (no extrapolation).
    """
    f, p, _ = _check_series(frames, positions)
    k = np.asarray(keep, dtype=bool).reshape(-1) & np.all(np.isfinite(p), axis=1)
    tt = f if t is None else np.asarray(t, dtype=np.float64).reshape(-1)
    if tt.shape[0] != p.shape[0] or not np.all(np.isfinite(tt)):
        raise InputError(f"t: expected {p.shape[0]} finite values")
    n_keep = int(k.sum())
    out = np.full_like(p, np.nan)
    if n_keep < 2:
        return SmoothResult("poly", out, orders=[0] * p.shape[1], r2=[float("nan")] * p.shape[1],
                            r2_total=float("nan"), residual_norms=[[] for _ in range(p.shape[1])])
    a, b = float(tt[k].min()), float(tt[k].max())
    span = max(b - a, 1e-12)
    u = 2.0 * (tt - a) / span - 1.0
    inside = (tt >= a) & (tt <= b)
    top = int(min(max_order, n_keep - 2))
    orders, r2s, norms_all = [], [], []
    rss_tot, tss_tot = 0.0, 0.0
    if sigma is not None:
        sg = np.asarray(sigma, dtype=np.float64)
        if sg.shape != p.shape:
            raise InputError(f"sigma: expected shape {p.shape}, got {sg.shape}")
        sg = sg[k]
        if not np.all(np.isfinite(sg) & (sg > 0)):
            raise InputError("sigma: must be positive and finite on the kept frames")
    leg = np.polynomial.legendre
    for d in range(p.shape[1]):
        y = p[k, d]
        w = None if sigma is None else 1.0 / sg[:, d]
        fits, norms, dofs = _legendre_fits(u[k], y, w, top)
        kbest = _select_order(norms, dofs, min_gain, lookahead)
        out[inside, d] = leg.legval(u[inside], fits[kbest])
        tss = float(np.sum((y - y.mean()) ** 2))
        rss = float(np.sum((y - leg.legval(u[k], fits[kbest])) ** 2))
        rss_tot += rss
        tss_tot += tss
        orders.append(kbest)
        r2s.append(1.0 - rss / tss if tss > 0 else float("nan"))
        norms_all.append(norms)
    r2_total = 1.0 - rss_tot / tss_tot if tss_tot > 0 else float("nan")
    return SmoothResult("poly", out, orders=orders, r2=r2s, r2_total=r2_total, residual_norms=norms_all)


# ---------------------------------------------------------------------------- pipeline
@dataclass
class TrajectoryResult:
    frames: np.ndarray  # (N,)
    raw: np.ndarray  # (N, D) NaN where not found
    gate: GateResult
    smooth: SmoothResult | None

    @property
    def smoothed(self) -> np.ndarray:
        return self.smooth.smoothed if self.smooth is not None else np.full_like(self.raw, np.nan)

    def summary(self) -> dict:
        found = np.all(np.isfinite(self.raw), axis=1)
        out = {"n_frames": int(self.raw.shape[0]), "n_found": int(found.sum()),
               "n_inliers": int(self.gate.inlier.sum()), "gate": self.gate.to_json()}
        out["smoothing"] = self.smooth.to_json() if self.smooth is not None else {"method": "none"}
        return out


def clean_trajectory(frames, positions, gates=DEFAULT_GATES, max_reject: float = DEFAULT_MAX_REJECT,
                     smooth: str = "ma:3", window: int = 15, sigma_window: int | None = 31,
                     t=None, weighted: bool = True, sigma_floor: float = 0.0) -> TrajectoryResult:
    """Gate then smooth a path ``positions: (N, D)`` (NaN rows = marker not found).

    ``smooth``: ``"ma:N"``, ``"poly"`` or ``"none"`` (see ``parse_smooth``); with
    ``weighted`` the polynomial is weighted by the gate's local sigma.
    """
    f, p, _ = _check_series(frames, positions)
    g = adaptive_gate(f, p, gates=gates, max_reject=max_reject, window=window, sigma_window=sigma_window,
                      sigma_floor=sigma_floor)
    method, n = parse_smooth(smooth)
    if method == "ma":
        s = moving_average(f, p, g.inlier, n)
    elif method == "poly":
        s = polynomial_smooth(f, p, g.inlier, t=t, sigma=g.local_sigma if weighted else None)
    else:
        s = None
    return TrajectoryResult(f, p, g, s)
