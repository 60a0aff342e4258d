"""Temporal pose fusion: each frame's pose from the corners of its neighbours.

Pure NumPy (+ OpenCV's IPPE for the starting points). Why: near face-on, the rotation of a
planar marker from its four corners is ill-conditioned (at 2 m a 0.4 m marker's 1 degree tilt
changes the difference of opposite sides by about 0.25 px), IPPE's two mirror solutions swap,
and the camera's position ``-R^T t`` carries the rotation's error times the range. A camera
(or a marker) moves smoothly, so the poses of a window of frames are not independent.

Model (``fit_window``, ``fuse_poses``): over a window of frames around frame ``k``, with ``tau = (f - f_k) / h``
(``h`` = half the window), the pose is a polynomial of degree ``d`` in ``tau``:

* rotation ``R(tau) = Exp(sum_j a_j tau^j) R0`` (``a_j`` in so(3), ``R0`` a reference),
* position ``v(tau) = sum_j b_j tau^j``: in camera mode the camera centre ``C`` in the
  internal marker frame (so ``X_cam = R (P - C)``); in object mode the marker centre ``t`` in
  the camera frame (``X_cam = R P + t``).

The ``6 (d + 1)`` coefficients are fitted to the measured (ideal-camera) corners of every frame
of the window by Levenberg-Marquardt on the corner residuals divided by each corner's sigma,
with a Cauchy weight per frame (a frame whose four corners disagree with the motion, a decoy
or a wrong detection, loses its say as a whole). The fused pose of frame ``k`` is the model at
``tau = 0``; its covariance is ``s^2 (J^T W J)^-1`` (``s`` the window's robust residual scale)
propagated to the position. The planar ambiguity is resolved over time: the fit starts from
both IPPE branches of the window's medoid frame (nearest the others in position; not the
middle frame, which may be a decoy) and keeps the better one, so a frame whose own best
branch is the mirror one gets the window's pose. A window whose motion model does not explain
its frames is halved (down to 5 frames, the polynomial's degree at most ``(frames - 1) // 3``)
and the window that explains its frames best is kept.

Each frame's ``score`` is the chi-square of its eight corner residuals against its window's
fit (in units of ``s`` times each corner's sigma) expressed as the Gaussian z of the same tail
probability: a sigma-like number (for Gaussian corners 0.13 % of good frames exceed 3, as for
one Gaussian value) on which the GFV paper's gate can be chosen
(``markerdepth.apps.trajectory.choose_gate``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputError
from ..geometry.lsq import reweighted_levenberg_marquardt
from ..geometry.planar import marker_object_points, project_so3, rotation_angle

FLIP_Z = np.array([1.0, 1.0, -1.0])
DEFAULT_WINDOW = 31
DEFAULT_DEGREE = 3
MIN_CORNER_SIGMA_PX = 0.05  # no corner is trusted beyond this (sub-pixel fits can claim less)
RESTART_EVERY = 8  # frames between fresh starts from both IPPE branches (else the last window's fit)
ADEQUACY = 1.5  # a window's residual scale above this times the short windows' one: the motion is too fast for it
CAUCHY_C = 3.0  # per-frame Cauchy scale, in units of the window's residual scale
MAD_TO_SIGMA = 1.4826


# ------------------------------------------------------------------------ rotations
def _skew(x) -> np.ndarray:
    """Cross-product matrices ``(..., 3, 3)`` of ``x: (..., 3)``."""
    K = np.zeros(x.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -x[..., 2], x[..., 1], -x[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = x[..., 2], -x[..., 1], x[..., 0]
    return K


def _skew_series(w, small_below: float, a, b, a_small, b_small) -> np.ndarray:
    """``I + a(th) K + b(th) K^2`` ``(..., 3, 3)`` for axis-angle vectors ``w: (..., 3)``, ``K``
    their cross-product matrices, ``th`` their angles; below ``small_below`` the coefficients
    are the Taylor forms ``a_small``, ``b_small`` (the closed forms divide by ``th``)."""
    w = np.asarray(w, np.float64)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = _skew(w)
    small = th < small_below
    ths = np.where(small, 1.0, th)
    A = np.where(small, a_small(th), a(ths))
    B = np.where(small, b_small(th), b(ths))
    return np.eye(3) + A * K + B * (K @ K)


def exp_so3(w) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of axis-angle vectors ``w: (..., 3)`` (Rodrigues)."""
    return _skew_series(w, 1e-8, lambda t: np.sin(t) / t, lambda t: (1.0 - np.cos(t)) / t ** 2,
                        lambda t: 1.0 - t ** 2 / 6.0, lambda t: 0.5 - t ** 2 / 24.0)


def log_so3(R) -> np.ndarray:
    """Axis-angle vectors ``(..., 3)`` of rotations ``R: (..., 3, 3)`` (angles below pi)."""
    R = np.asarray(R, np.float64)
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(cos)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    s = np.sin(th)
    f = np.where(th < 1e-8, 0.5, th / (2.0 * np.where(np.abs(s) < 1e-12, 1.0, s)))
    return v * f[..., None]


def left_jacobian_so3(w) -> np.ndarray:
    """SO(3)'s left Jacobian ``(..., 3, 3)``: ``Exp(w + d) = Exp(J_l(w) d) Exp(w)`` to first order."""
    return _skew_series(w, 1e-6, lambda t: (1.0 - np.cos(t)) / t ** 2, lambda t: (t - np.sin(t)) / t ** 3,
                        lambda t: 0.5 - t ** 2 / 24.0, lambda t: 1.0 / 6.0 - t ** 2 / 120.0)


def chi2_to_z(x: float, dof: int) -> float:
    """The one-sided Gaussian z with the same upper-tail probability as ``x`` for a chi-square
    of ``dof`` degrees of freedom (Wilson-Hilferty; within 0.05 of exact for dof 8 and z 0-6)."""
    k = float(dof)
    return ((max(x, 0.0) / k) ** (1.0 / 3.0) - (1.0 - 2.0 / (9.0 * k))) / math.sqrt(2.0 / (9.0 * k))


# ------------------------------------------------------------------------- the model
def _camera_points(R, v, obj, mode: str) -> np.ndarray:
    """``obj: (4, 3)`` in the camera frame, ``(..., 4, 3)``, for rotations ``R: (..., 3, 3)`` and
    positions ``v: (..., 3)``: ``R (P - C)`` in camera mode, ``R P + t`` in object mode."""
    if mode == "camera":
        return np.einsum("...ij,...kj->...ki", R, obj - v[..., None, :])
    return np.einsum("...ij,kj->...ki", R, obj) + v[..., None, :]


def _project(R, v, obj, intr, mode: str) -> np.ndarray:
    """Corners ``(..., 4, 2)`` of ``obj: (4, 3)`` for rotations ``R: (..., 3, 3)`` and positions
    ``v: (..., 3)`` (see the module docstring for ``mode``); ``inf`` behind the camera."""
    X = _camera_points(R, v, obj, mode)
    z = X[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([intr[0] * X[..., 0] / z + intr[2], intr[1] * X[..., 1] / z + intr[3]], axis=-1)
    return np.where((z > 1e-6)[..., None], uv, np.inf)


def _window_degree(n_frames: int, degree: int) -> int:
    """The motion polynomial's degree over ``n_frames``: at most ``degree``, and at least three
    frames per coefficient of the polynomial in time beyond the first, ``(n - 1) // 3`` (5 frames:
    linear, 7: quadratic, 10: cubic), so that one wrong frame (a decoy at the window's middle)
    cannot be followed by the curve through the others."""
    return int(max(0, min(degree, (int(n_frames) - 1) // 3)))


def _residuals_and_jacobian(theta, V, R0, obj, intr, meas, sig, mode):
    """Normalised corner residuals ``(W, 8)`` of coefficients ``theta: (d + 1, 6)`` and their
    analytic Jacobian ``(W, 8, d + 1, 6)`` (rows: corner-major u, v; columns: rotation, position)."""
    p = V @ theta  # (W, 6)
    w, v = p[:, :3], p[:, 3:]
    R = exp_so3(w) @ R0
    X = _camera_points(R, v, obj, mode)  # (W, 4, 3)
    if mode == "camera":
        dX_dv = -np.broadcast_to(R[:, None], (len(V), 4, 3, 3))
    else:
        dX_dv = np.broadcast_to(np.eye(3), (len(V), 4, 3, 3))
    # d(Exp(w + d) Y) / dd = -[X]x J_l(w), with X = Exp(w) Y (for camera mode X is R (P - C))
    Xr = X - v[:, None, :] if mode == "object" else X
    dX_dw = -_skew(Xr) @ left_jacobian_so3(w)[:, None]  # (W, 4, 3, 3)
    z = X[..., 2]
    if np.any(z <= 1e-6):
        return np.full((len(V), 8), np.inf), None
    fx, fy, cx, cy = intr
    uv = np.stack([fx * X[..., 0] / z + cx, fy * X[..., 1] / z + cy], axis=-1)
    P = np.zeros(X.shape[:2] + (2, 3))
    P[..., 0, 0] = fx / z
    P[..., 0, 2] = -fx * X[..., 0] / z ** 2
    P[..., 1, 1] = fy / z
    P[..., 1, 2] = -fy * X[..., 1] / z ** 2
    Jf = np.concatenate([P @ dX_dw, P @ dX_dv], axis=-1) / sig[..., None]  # (W, 4, 2, 6)
    r = ((uv - meas) / sig).reshape(len(V), 8)
    J = np.einsum("wec,wj->wejc", Jf.reshape(len(V), 8, 6), V)
    return r, J


def _frame_weights(r, scale):
    """Cauchy weight per frame from its RMS normalised residual ``r: (W, 8)``."""
    rms = np.sqrt(np.mean(r ** 2, axis=1))
    return 1.0 / (1.0 + (rms / (CAUCHY_C * scale)) ** 2)


def _robust_scale(r, w, n_par) -> float:
    """Robust scale of the normalised residuals of the frames that keep their weight."""
    keep = w > 0.5
    x = r[keep].ravel() if keep.sum() >= 2 else r.ravel()
    n = x.size
    s = MAD_TO_SIGMA * float(np.median(np.abs(x)))
    return max(s * math.sqrt(n / max(n - n_par, 1)), 1e-3)


@dataclass
class WindowFit:
    """The fit of one window: coefficients, reference rotation, residuals, weights, scale."""

    theta: np.ndarray  # (d + 1, 6)
    R0: np.ndarray
    residuals: np.ndarray  # (W, 8) normalised (by each corner's sigma)
    weights: np.ndarray  # (W,)
    scale: float
    cost: float
    cov: np.ndarray  # (6 (d + 1), 6 (d + 1)) covariance of the coefficients (s^2 (J^T W J)^-1)
    robust_cost: float  # sum over frames of log(1 + (rms / CAUCHY_C)^2), in corner-sigma units: comparable between fits
    restarted: bool = False  # the fit came from fresh IPPE starts (not only the last window's)


def fit_window(tau, corners, sigma, intr, width_m: float, height_m: float, R0, theta0, mode: str = "camera",
               iterations: int = 20) -> WindowFit:
    """Levenberg-Marquardt fit of the polynomial pose model to one window.

    ``tau: (W,)`` times, ``corners: (W, 4, 2)`` ideal-camera px, ``sigma: (W, 4)`` each corner's
    1-sigma px, ``R0: (3, 3)`` reference rotation, ``theta0: (d + 1, 6)`` start. Frames get a
    Cauchy weight from their residual (re-estimated each iteration).
    """
    obj = marker_object_points(width_m, height_m)
    V = np.vander(np.asarray(tau, np.float64), theta0.shape[0], increasing=True)
    meas = np.asarray(corners, np.float64)
    sig = np.repeat(np.maximum(np.asarray(sigma, np.float64), MIN_CORNER_SIGMA_PX)[..., None], 2, axis=-1)
    shape = np.shape(theta0)
    n_par, n_rows = int(np.prod(shape)), len(V) * 8

    def evaluate(p):
        r, J = _residuals_and_jacobian(p.reshape(shape), V, R0, obj, intr, meas, sig, mode)
        return r.ravel(), (None if J is None else J.reshape(n_rows, n_par))

    def reweight(r, w):
        frames = r.reshape(len(V), 8)
        scale = _robust_scale(frames, np.ones(len(V)) if w is None else w[::8], n_par)
        return np.repeat(_frame_weights(frames, scale), 8)

    try:
        fit = reweighted_levenberg_marquardt(evaluate, reweight, np.ravel(theta0), iterations=iterations)
    except ValueError:
        raise InputError("fit_window: the starting pose puts the marker behind the camera") from None
    theta, r, w = fit.params.reshape(shape), fit.residuals.reshape(len(V), 8), fit.weights[::8]
    scale = _robust_scale(r, w, n_par)
    A = fit.jacobian.T @ (fit.jacobian * fit.weights[:, None])
    try:
        cov = scale ** 2 * np.linalg.inv(A)
    except np.linalg.LinAlgError:
        cov = np.full((n_par, n_par), np.inf)
    rms = np.sqrt(np.mean(r ** 2, axis=1))
    robust = float(np.sum(np.log1p((rms / CAUCHY_C) ** 2)))
    return WindowFit(theta, R0, r, w, scale, float(np.sum(w[:, None] * r ** 2)), cov, robust)


# ------------------------------------------------------------------ starting points
def ippe_candidates(corners, intr, width_m: float, height_m: float) -> list[list[tuple[np.ndarray, np.ndarray]]]:
    """Both IPPE poses ``(R, t)`` (marker to camera) of every frame's ``corners: (N, 4, 2)``,
    best first; an empty list where no pose has the marker in front of the camera."""
    from ..geometry.camera import K_matrix

    obj = marker_object_points(width_m, height_m).reshape(4, 1, 3)
    K = K_matrix(intr)
    out = []
    for c in np.asarray(corners, np.float64):
        cands = []
        if np.all(np.isfinite(c)):
            try:
                n, rv, tv, err = cv2.solvePnPGeneric(obj, c.reshape(4, 1, 2), K, None, flags=cv2.SOLVEPNP_IPPE)
            except cv2.error:
                n = 0
            order = np.argsort(np.asarray(err).ravel()) if n else []
            for i in order:
                t = np.asarray(tv[i], np.float64).reshape(3)
                if t[2] > 0 and np.all(np.isfinite(t)):
                    cands.append((cv2.Rodrigues(np.asarray(rv[i], np.float64))[0], t))
            if not cands:  # IPPE's closed form can fail (NaN) on exactly symmetric corners
                ok, rv1, tv1 = cv2.solvePnP(obj, c.reshape(4, 1, 2), K, None, flags=cv2.SOLVEPNP_ITERATIVE)
                t = np.asarray(tv1, np.float64).reshape(3)
                if ok and t[2] > 0 and np.all(np.isfinite(t)):
                    cands.append((cv2.Rodrigues(np.asarray(rv1, np.float64))[0], t))
        out.append(cands)
    return out


def _candidate_arrays(cands) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``ippe_candidates`` as arrays: rotations ``(N, 2, 3, 3)``, positions ``(N, 2, 3)`` (a
    frame with one pose repeats it) and ``(N,)`` bool: the frame has a pose at all."""
    n = len(cands)
    CR = np.tile(np.eye(3), (n, 2, 1, 1))
    Ct = np.zeros((n, 2, 3))
    have = np.zeros(n, bool)
    for i, cs in enumerate(cands):
        if cs:
            have[i] = True
            for j in range(2):
                CR[i, j], Ct[i, j] = cs[min(j, len(cs) - 1)]
    return CR, Ct, have


def _start(tau, CR, Ct, anchor_R, degree: int, mode: str):
    """Reference rotation and starting coefficients ``(d + 1, 6)`` from the per-frame IPPE
    poses of a window (``CR: (W, 2, 3, 3)``, ``Ct: (W, 2, 3)``, frames with a pose only), each
    frame's branch taken nearest to ``anchor_R``; least squares over the frames near the anchor."""
    ang2 = rotation_angle(anchor_R[None, None], CR)  # (W, 2)
    j = np.argmin(ang2, axis=1)
    Rs, ts, ang = CR[np.arange(len(j)), j], Ct[np.arange(len(j)), j], ang2[np.arange(len(j)), j]
    near = ang <= max(float(np.median(ang)) * 3.0, math.radians(3.0))
    R0 = project_so3(Rs[near].sum(axis=0))
    d = int(min(degree, max(int(near.sum()) - 1, 0)))
    V = np.vander(np.asarray(tau, np.float64), degree + 1, increasing=True)
    theta = np.zeros((degree + 1, 6))
    theta[:d + 1, :3] = np.linalg.lstsq(V[near, :d + 1], log_so3(Rs[near] @ R0.T), rcond=None)[0]
    if mode == "camera":
        # camera centres through the fitted rotations: far less noisy than from each frame's own
        v = -np.einsum("nji,nj->ni", exp_so3(V @ theta[:, :3]) @ R0, ts)
    else:
        v = ts
    theta[:d + 1, 3:] = np.linalg.lstsq(V[near, :d + 1], v[near], rcond=None)[0]
    return R0, theta


def shift_polynomial(theta, delta: float, degree: int) -> np.ndarray:
    """Coefficients ``(degree + 1, D)`` of ``p(tau + delta)`` for ``p`` with coefficients
    ``theta: (d + 1, D)`` (a window's fit re-centred ``delta`` window-halves later), truncated
    or zero-padded to ``degree``."""
    th = np.asarray(theta, np.float64)
    out = np.zeros((degree + 1, th.shape[1]))
    for j in range(th.shape[0]):
        for m in range(min(j, degree) + 1):
            out[m] += math.comb(j, m) * delta ** (j - m) * th[j]
    return out


# ----------------------------------------------------------------------- sequences
@dataclass
class FusionResult:
    """Fused per-frame poses of a sequence (NaN where a frame could not be fused).

    ``position_m: (N, 3)`` in ``trajectory``'s output frames (camera mode: the camera in the
    issue-facing marker frame, z out of the face; object mode: the marker in the camera frame);
    ``sigma_m: (N, 3)`` its 1-sigma per axis; ``cov_m2: (N, 3, 3)``; ``R: (N, 3, 3)`` and
    ``t: (N, 3)`` the fused marker-to-camera pose; ``score: (N,)`` the frame's corner residuals
    against its window's fit as a Gaussian-equivalent z (see the module docstring); ``scale: (N,)`` the window's residual
    scale (1 = the corners are as precise as their sigmas claim); ``branch_changed: (N,)``
    the frame's own best IPPE rotation was not the fused one (a pose flip resolved).
    """

    mode: str
    window: int
    degree: int
    position_m: np.ndarray
    sigma_m: np.ndarray
    cov_m2: np.ndarray
    R: np.ndarray
    t: np.ndarray
    score: np.ndarray
    scale: np.ndarray
    n_used: np.ndarray
    branch_changed: np.ndarray
    window_used: np.ndarray = None  # (N,) frames in the window each frame was fused over (0: not fused)
    noise_scale: float = float("nan")  # the short windows' residual scale (the adequacy reference)

    def summary(self) -> dict:
        ok = np.isfinite(self.score)
        return {"method": "window", "window_frames": self.window, "degree": self.degree,
                "n_fused": int(ok.sum()),
                "median_residual_scale": float(np.median(self.scale[ok])) if ok.any() else None,
                "pose_flips_resolved": int(self.branch_changed.sum()),
                "short_window_residual_scale": self.noise_scale,
                "frames_on_a_shorter_window": int(np.sum((self.window_used > 0) & (self.window_used < self.window)))}


def _window_span(first: float, last: float, centre: float, half: int) -> tuple[float, float]:
    """Frame span of a window of ``2 half + 1`` frames about ``centre``, shifted inwards at
    the ends of the sequence ``first .. last`` so that end frames keep as many neighbours."""
    lo, hi = centre - half, centre + half
    if lo < first:
        lo, hi = first, first + 2 * half
    if hi > last:
        lo, hi = max(first, last - 2 * half), last
    return min(lo, centre), max(hi, centre)


def _fit_about(k, h, f, fk, idx, c, sig, intr, width_m, height_m, mode, degree, CR, Ct, has_pose, cands,
               prev, prev_f, since_restart):
    """The best fit of the window of half-width ``h`` about frame ``k`` (None when none fits):
    from ``prev`` re-centred, and (every ``RESTART_EVERY`` frames, or without ``prev``) from
    both IPPE branches of the middle frame. ``best.restarted`` tells whether fresh starts ran."""
    lo, hi = _window_span(fk[0], fk[-1], f[k], h)
    members = idx[(fk >= lo) & (fk <= hi)]  # an excluded frame is scored against the others' fit
    with_pose = members[has_pose[members]]
    if with_pose.size == 0:
        return None
    d = _window_degree(members.size, degree)
    tau = (f[members] - f[k]) / h
    starts = []
    if prev is not None and prev.theta.shape[0] == d + 1 and f[k] - prev_f <= h:
        # the last window's motion, re-centred: converges in a few steps
        starts.append((prev.R0, shift_polynomial(prev.theta, (f[k] - prev_f) / h, d)))
    restarted = not starts or since_restart >= RESTART_EVERY
    if restarted:
        # both branches of the planar ambiguity, from the IPPE poses of the window's medoid (the
        # frame nearest the others in position): a decoy at the window's middle must not anchor it
        mid = _medoid(with_pose, Ct)
        tau_p = (f[with_pose] - f[k]) / h
        for j in range(2 if len(cands[mid]) > 1 else 1):
            starts.append(_start(tau_p, CR[with_pose], Ct[with_pose], CR[mid, j], d, mode))
    best = None
    for R0, th0 in starts:
        try:
            fit = fit_window(tau, c[members], sig[members], intr, width_m, height_m, R0, th0, mode)
        except InputError:
            continue
        if best is None or fit.robust_cost < best.robust_cost - 1e-9:
            best = fit
    if best is not None:
        best.restarted = restarted
    return best


def _medoid(frames: np.ndarray, Ct: np.ndarray) -> int:
    """Of ``frames`` (indices), the one whose IPPE position (first branch of ``Ct: (N, 2, 3)``)
    has the smallest median distance to the others' (the first such; a lone frame itself)."""
    t = Ct[frames, 0]
    d = np.linalg.norm(t[:, None] - t[None], axis=-1)
    return int(frames[int(np.argmin(np.median(d, axis=1)))])


def _noise_scale(f, c, sig, intr, width_m, height_m, mode, idx, CR, Ct, has_pose, cands) -> float:
    """The corners' residual scale in short windows (7 frames, where any smooth motion is
    well modelled), median over a sample of frames: the reference a long window's fit must
    match for its motion model to hold."""
    fk = f[idx]
    scales = []
    for k in idx[:: max(1, idx.size // 40)]:
        fit = _fit_about(k, 3, f, fk, idx, c, sig, intr, width_m, height_m, mode, 2, CR, Ct, has_pose, cands,
                         None, None, RESTART_EVERY)
        if fit is not None:
            scales.append(fit.scale)
    return float(np.median(scales)) if scales else 1.0


def fuse_poses(frames, corners, corner_sigma, intr, width_m: float, height_m: float, mode: str = "camera",
               window: int = DEFAULT_WINDOW, degree: int = DEFAULT_DEGREE, exclude=None, only=None) -> FusionResult:
    """Fused pose of every frame from the corners of its window (see the module docstring).

    ``frames: (N,)`` strictly increasing frame numbers; ``corners: (N, 4, 2)`` ideal-camera px
    (NaN rows: marker not found); ``corner_sigma: (N, 4)`` px or None (1 px: the scale is then
    estimated from the residuals alone); ``intr`` (fx, fy, cx, cy) of the ideal camera.
    ``window``: frames per window (>= 3); ``degree``: of the motion polynomial (0-3; 2 = a
    constant acceleration, 3 the default: a constant jerk). ``exclude: (N,)`` frames given no weight (a gate's rejections);
    ``only: (N,)`` fuse just these frames (the others stay NaN).
    """
    f, c, sig, intr, usable, targets = _checked_inputs(frames, corners, corner_sigma, intr, mode, window, degree,
                                                       exclude, only)
    n = f.shape[0]
    cands = ippe_candidates(c, intr, width_m, height_m)
    CR, Ct, has_pose = _candidate_arrays(cands)
    res = FusionResult(mode, int(window), int(degree), np.full((n, 3), np.nan), np.full((n, 3), np.nan),
                       np.full((n, 3, 3), np.nan), np.full((n, 3, 3), np.nan), np.full((n, 3), np.nan),
                       np.full(n, np.nan), np.full(n, np.nan), np.zeros(n, int), np.zeros(n, bool), np.zeros(n, int))
    idx = np.flatnonzero(usable)
    if idx.size == 0:
        return res
    half = max(int(window) // 2, 1)
    fk = f[idx]
    obj = marker_object_points(width_m, height_m)
    ref = res.noise_scale = _noise_scale(f, c, sig, intr, width_m, height_m, mode, idx, CR, Ct, has_pose, cands)
    prev, prev_f, since_restart = None, None, RESTART_EVERY
    for k in np.flatnonzero(targets):  # every found frame gets a fused pose and a score
        h, best, best_h = half, None, half
        while True:
            fit = _fit_about(k, h, f, fk, idx, c, sig, intr, width_m, height_m, mode, degree, CR, Ct, has_pose,
                             cands, prev if h == half else None, prev_f, since_restart)
            if fit is not None and (best is None or fit.scale < best.scale):
                best, best_h = fit, h
            # the motion model must explain the window as well as short windows explain the noise;
            # else the motion is too fast for this window: halve it (down to 5 frames), and keep
            # the window that explains its frames best (a shorter one can be worse: a decoy among
            # fewer frames)
            if fit is None or fit.scale <= ADEQUACY * ref or h <= 2:
                break
            h = max(h // 2, 2)
        h = best_h
        since_restart = 0 if best is not None and best.restarted else since_restart + 1
        if best is None:
            prev = None
            continue
        if h == half:
            prev, prev_f = best, f[k]
        else:
            prev = None
        res.window_used[k] = 2 * h + 1
        _store(res, k, best, mode, obj, intr, c[k], sig[k], cands[k])
    return res


def _checked_inputs(frames, corners, corner_sigma, intr, mode, window, degree, exclude, only):
    """:func:`fuse_poses`' inputs checked and as arrays: ``(frames, corners, corner sigmas (1 px
    where unknown), intrinsics, usable (found, not excluded), targets (found, in only))``."""
    if mode not in ("camera", "object"):
        raise InputError(f"mode: {mode!r} is not 'camera' or 'object'")
    f = np.asarray(frames, np.float64).reshape(-1)
    c = np.asarray(corners, np.float64)
    n = f.shape[0]
    if c.shape != (n, 4, 2):
        raise InputError(f"corners: expected shape ({n}, 4, 2), got {tuple(c.shape)}")
    if n > 1 and np.any(np.diff(f) <= 0):
        raise InputError("frames: must be strictly increasing")
    if int(window) < 3:
        raise InputError(f"window: must be at least 3 frames, got {window}")
    if not 0 <= int(degree) <= 3:
        raise InputError(f"degree: must be 0-3, got {degree}")
    sig = np.ones((n, 4)) if corner_sigma is None else np.asarray(corner_sigma, np.float64)
    if sig.shape != (n, 4):
        raise InputError(f"corner_sigma: expected shape ({n}, 4), got {tuple(sig.shape)}")
    sig = np.where(np.isfinite(sig) & (sig > 0), sig, 1.0)
    found = np.all(np.isfinite(c.reshape(n, -1)), axis=1)
    flags = {}
    for name, v in (("exclude", exclude), ("only", only)):
        if v is not None:
            flags[name] = np.asarray(v, bool).reshape(-1)
            if flags[name].shape != (n,):
                raise InputError(f"{name}: expected {n} flags, got {flags[name].shape[0]}")
    usable = found & ~flags["exclude"] if "exclude" in flags else found.copy()
    targets = found & flags["only"] if "only" in flags else found.copy()
    return f, c, sig, np.asarray(intr, np.float64).reshape(4), usable, targets


def _store(res: FusionResult, k: int, best, mode: str, obj, intr, corners, sig, cands) -> None:
    """Frame ``k``'s fused pose from its window's fit ``best`` into ``res``: position, pose,
    covariance and sigma, the chi-square score of its own corners, the branch flag."""
    th = best.theta
    R = exp_so3(th[0, :3]) @ best.R0
    v = th[0, 3:]
    cov_v = best.cov[3:6, 3:6]
    if mode == "camera":
        res.position_m[k], res.t[k] = v * FLIP_Z, -R @ v
        res.cov_m2[k] = cov_v * np.outer(FLIP_Z, FLIP_Z)
    else:
        res.position_m[k], res.t[k] = v, v
        res.cov_m2[k] = cov_v
    res.R[k] = R
    res.sigma_m[k] = np.sqrt(np.clip(np.diag(cov_v), 0.0, None))
    rk = (_project(R, v, obj, intr, mode) - corners) / np.maximum(sig, MIN_CORNER_SIGMA_PX)[:, None]
    res.score[k] = chi2_to_z(float(np.sum((rk / best.scale) ** 2)), 8) if np.all(np.isfinite(rk)) else math.inf
    res.scale[k] = best.scale
    res.n_used[k] = int(np.sum(best.weights > 0.5))
    # the fused rotation is nearer the frame's second IPPE branch than its best one
    res.branch_changed[k] = len(cands) > 1 and bool(rotation_angle(cands[1][0], R) < rotation_angle(cands[0][0], R))


# ------------------------------------------------------------------ physical bound
def position_bound(R, t, intr, width_m: float, height_m: float, sigma_px: float, window: int = 1,
                   degree: int = DEFAULT_DEGREE, mode: str = "camera") -> np.ndarray:
    """Cramer-Rao bound on each frame's position, ``(N, 3, 3)`` m^2 (output frames as
    ``FusionResult.position_m``), for corners with independent Gaussian noise of ``sigma_px``.

    ``R: (N, 3, 3)``, ``t: (N, 3)`` the true marker-to-camera poses of consecutive frames.
    ``window=1``: from the frame's own four corners (what any single-frame method can reach);
    ``window > 1``: from the corners of the window about it, for a motion that is a polynomial
    of ``degree`` in time over the window (``fuse_poses``' model, taken as exact): what the
    corner noise allows over the window.
    """
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64)
    n = len(R)
    if R.shape != (n, 3, 3) or t.shape != (n, 3):
        raise InputError(f"R (N, 3, 3) and t (N, 3) disagree: {R.shape}, {t.shape}")
    obj = marker_object_points(width_m, height_m)
    intr = np.asarray(intr, np.float64).reshape(4)
    # per-frame Jacobians of the corners w.r.t. a local rotation and the position
    v = -np.einsum("nji,nj->ni", R, t) if mode == "camera" else t
    Jf = np.empty((n, 8, 6))
    for i in range(n):
        th = np.concatenate([np.zeros(3), v[i]])[None]
        meas = _project(R[i], v[i], obj, intr, mode)
        _, J = _residuals_and_jacobian(th, np.ones((1, 1)), R[i], obj, intr, meas, np.full((4, 2), float(sigma_px)),
                                       mode)
        Jf[i] = J[0, :, 0, :]
    half = max(int(window) // 2, 0)
    out = np.full((n, 3, 3), np.nan)
    flip = np.outer(FLIP_Z, FLIP_Z) if mode == "camera" else np.ones((3, 3))
    for k in range(n):
        if half == 0:
            A = Jf[k].T @ Jf[k]
        else:
            lo, hi = _window_span(0, n - 1, k, half)
            m = np.arange(int(lo), int(hi) + 1)
            d = _window_degree(m.size, degree)
            V = np.vander((m - k) / half, d + 1, increasing=True)
            Jw = np.einsum("wec,wj->wejc", Jf[m], V).reshape(m.size * 8, (d + 1) * 6)
            A = Jw.T @ Jw
        try:
            out[k] = np.linalg.inv(A)[3:6, 3:6] * flip
        except np.linalg.LinAlgError:
            pass
    return out


def error_quantiles(cov, q=(50, 90), draws: int = 400, seed: int = 0) -> list[float]:
    """Quantiles of the norm of Gaussian errors with per-frame covariances ``cov: (N, 3, 3)``,
    pooled over frames (Monte Carlo, seeded): the bound's counterpart of a measured median / p90."""
    cov = np.asarray(cov, np.float64)
    ok = np.all(np.isfinite(cov.reshape(len(cov), -1)), axis=1)
    rng = np.random.default_rng(seed)
    L = np.linalg.cholesky(cov[ok] + 1e-18 * np.eye(3))
    e = np.einsum("nij,ndj->ndi", L, rng.standard_normal((int(ok.sum()), int(draws), 3)))
    return [float(v) for v in np.percentile(np.linalg.norm(e, axis=-1), q)]
