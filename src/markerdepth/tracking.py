"""From per-frame results to a cleaned path: ``markerdepth track``'s logic, callable from Python.

Pure NumPy (+ OpenCV's IPPE). ``FrameLog`` collects, frame by frame, what the runtime
measured (ideal-camera corners, their sigmas, the pose); ``track_path`` turns it into a
trajectory by one of two methods:

* ``fusion="window"`` (default): temporal pose fusion (``markerdepth.pose_fusion``): each
  frame's pose from the corners of the frames about it, under a smooth-motion model; the
  planar ambiguity is resolved over time. The gate is chosen on each frame's corner residual
  against the fused motion (in sigma units), the GFV paper's way (the tightest of 3-6 sigma
  that rejects at most 7 %); the rejected frames are then left out of their neighbours' fits.
  Each frame gets a 1-sigma of its position.
* ``fusion="none"``: each frame's own pose (the IPPE branch consistent with the last frame, the
  rotation optionally averaged over +-``rotation_window`` frames), then the GFV paper's gate on
  the positions against a robust running fit (``trajectory.adaptive_gate``).

Either is then smoothed (``trajectory.moving_average`` / ``polynomial_smooth``) over the kept
frames. Positions follow ``markerdepth.trajectory``'s output frames.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError
from .pose_fusion import DEFAULT_DEGREE, DEFAULT_WINDOW, fuse_poses
from .trajectory import (DEFAULT_GATES, DEFAULT_MAX_REJECT, GateResult, TrajectoryResult, adaptive_gate,
                         camera_in_marker, choose_gate, moving_average, parse_smooth, polynomial_smooth,
                         smooth_rotations)

FUSIONS = ("window", "none")


@dataclass
class FrameLog:
    """Per-frame measurements of a sequence, appended one frame at a time (constant size per
    frame: no images are kept)."""

    frames: list = field(default_factory=list)
    corners: list = field(default_factory=list)  # ideal-camera px (4, 2) or NaN
    corner_sigma: list = field(default_factory=list)  # (4,) px or NaN
    R: list = field(default_factory=list)
    t: list = field(default_factory=list)
    status: list = field(default_factory=list)  # "" found, else why not

    def add(self, frame: int, ideal_corners=None, corner_sigma=None, R=None, t=None, status: str = "") -> None:
        """One frame: its ideal-camera ``corners (4, 2)``, ``corner_sigma (4,)`` (None: unknown),
        the runtime's pose ``R (3, 3)``, ``t (3,)``; or no corners and ``status`` saying why."""
        found = ideal_corners is not None and not status
        self.frames.append(int(frame))
        self.corners.append(np.asarray(ideal_corners, float).reshape(4, 2) if found else np.full((4, 2), np.nan))
        cs = np.full(4, np.nan) if corner_sigma is None or not found else np.asarray(corner_sigma, float).reshape(4)
        self.corner_sigma.append(cs)
        self.R.append(np.asarray(R, float).reshape(3, 3) if found and R is not None else np.full((3, 3), np.nan))
        self.t.append(np.asarray(t, float).reshape(3) if found and t is not None else np.full(3, np.nan))
        self.status.append("" if found else (status or "marker not found"))

    def __len__(self) -> int:
        return len(self.frames)

    def arrays(self):
        """``(frames (N,), corners (N, 4, 2), corner_sigma (N, 4), R (N, 3, 3), t (N, 3), found (N,))``."""
        n = len(self.frames)
        return (np.asarray(self.frames, float), np.asarray(self.corners, float).reshape(n, 4, 2),
                np.asarray(self.corner_sigma, float).reshape(n, 4), np.asarray(self.R, float).reshape(n, 3, 3),
                np.asarray(self.t, float).reshape(n, 3), np.asarray([s == "" for s in self.status], bool))


@dataclass
class TrackResult:
    """A cleaned path: ``trajectory`` (raw = the per-frame positions the method gives, gate,
    smoothing), ``sigma_m: (N, 3)`` 1-sigma per axis (NaN where unknown: ``fusion="none"``),
    ``reasons`` per frame ("" = kept), and the method's summary."""

    trajectory: TrajectoryResult
    sigma_m: np.ndarray
    reasons: list
    fusion: dict
    R: np.ndarray  # (N, 3, 3) the pose used per frame (fused or the frame's own), NaN where none
    t: np.ndarray

    def summary(self) -> dict:
        out = self.trajectory.summary()
        out["fusion"] = self.fusion
        counts: dict = {}
        for r in self.reasons:
            if r:
                key = r.split(":")[0] if r.startswith("unreadable") else r.split(" (")[0].split(" by ")[0]
                counts[key] = counts.get(key, 0) + 1
        out["why_not_kept"] = counts
        return out


def _check(fusion: str, mode: str, window: int, degree: int):
    if fusion not in FUSIONS:
        raise InputError(f"fusion: {fusion!r} is not one of {', '.join(FUSIONS)}")
    if mode not in ("camera", "object"):
        raise InputError(f"mode: {mode!r} is not 'camera' or 'object'")
    if int(window) < 3:
        raise InputError(f"fusion window: {window} must be at least 3 frames")
    if not 0 <= int(degree) <= 3:
        raise InputError(f"fusion degree: {degree} must be 0-3")


def _smooth(f, p, inlier, smooth: str, sigma):
    method, n = parse_smooth(smooth)
    if method == "ma":
        return moving_average(f, p, inlier, n)
    if method == "poly":
        return polynomial_smooth(f, p, inlier, sigma=sigma)
    return None


def _per_frame_poses(f, corners, R, t, found, intr, width_m, height_m):
    """Each frame's own pose, the IPPE branch kept consistent with the previous frame's."""
    from .geometry import choose_consistent_rotation, pose_ippe_candidates

    R = R.copy()
    flips = 0
    prev = None
    for i in np.flatnonzero(found):
        try:
            cands = pose_ippe_candidates(corners[i], intr, width_m, height_m)
        except InputError:
            cands = []
        pick = choose_consistent_rotation(cands, prev)
        if pick is not None and not np.allclose(pick[0], R[i], atol=1e-3):
            R[i] = pick[0]
            flips += 1
        prev = R[i]
    return R, flips


def track_path(log: FrameLog, intr, width_m: float, height_m: float, *, mode: str = "camera",
               fusion: str = "window", fusion_window: int = DEFAULT_WINDOW, fusion_degree: int = DEFAULT_DEGREE,
               gates=DEFAULT_GATES, max_reject: float = DEFAULT_MAX_REJECT, smooth: str = "none",
               window: int = 15, sigma_floor: float = 0.003, rotation_window: int = 3) -> TrackResult:
    """The cleaned path of a sequence (see the module docstring).

    ``intr``: (fx, fy, cx, cy) of the ideal camera the log's corners are in. ``fusion_window``,
    ``fusion_degree``: the fusion's window (frames) and motion polynomial. ``gates``,
    ``max_reject``: the GFV paper's adaptive gate. ``smooth``: ``ma:N``, ``poly`` or ``none``.
    ``window``, ``sigma_floor``, ``rotation_window``: the per-frame method's running fit, sigma
    floor (fraction of the distance) and rotation averaging (``fusion="none"`` only).
    """
    _check(fusion, mode, fusion_window, fusion_degree)
    if len(log) == 0:
        raise InputError("track_path: no frames")
    f, corners, csig, R, t, found = log.arrays()
    n = len(f)
    reasons = list(log.status)
    if fusion == "window":
        # a frame without corner sigmas (the keypoint detector's) gets the sequence's median; none at all: 1 px
        known = np.isfinite(csig)
        sig = np.where(known, csig, np.median(csig[known])) if known.any() else None
        fz = fuse_poses(f, corners, sig, intr, width_m, height_m, mode, fusion_window, fusion_degree)
        scored = np.isfinite(fz.score)
        chosen, ok, rates = choose_gate(fz.score, int(found.sum()), gates, max_reject)
        rejected = scored & (fz.score > chosen)
        if rejected.any():
            # the rejected frames leave their neighbours' fits (only the windows that held one change)
            half = max(int(fusion_window) // 2, 1)
            near = found & (np.min(np.abs(f[:, None] - f[rejected][None]), axis=1) <= 2 * half)
            fz2 = fuse_poses(f, corners, sig, intr, width_m, height_m, mode, fusion_window, fusion_degree,
                             exclude=rejected, only=near)
            for fld in dataclasses.fields(fz):  # every per-frame array
                arr = getattr(fz, fld.name)
                if isinstance(arr, np.ndarray) and arr.shape[:1] == (n,):
                    arr[near] = getattr(fz2, fld.name)[near]
        p = fz.position_m.copy()
        inlier = found & np.isfinite(fz.score) & ~rejected
        for i in range(n):
            if not found[i]:
                continue
            if not np.isfinite(fz.score[i]):
                reasons[i] = "no pose from the window"
            elif rejected[i]:
                reasons[i] = f"corners off the fused motion by {fz.score[i]:.1f} sigma (gate {chosen:g})"
        med = np.nanmedian(fz.sigma_m[inlier], axis=0) if inlier.any() else np.full(3, np.nan)
        gate = GateResult(chosen, ok, rates, med, inlier, fz.score, p, int(found.sum()), float(max_reject),
                          fz.sigma_m)
        s = _smooth(f, p, inlier, smooth, np.where(np.isfinite(fz.sigma_m) & (fz.sigma_m > 0), fz.sigma_m, 1.0))
        info = fz.summary()
        info["scored_on"] = "each frame's corner residuals against the fused motion (chi-square as a Gaussian z)"
        return TrackResult(TrajectoryResult(f, p, gate, s), fz.sigma_m, reasons, info, fz.R, fz.t)
    # fusion "none": the frame's own pose, the GFV paper's gate on positions
    flips = 0
    if mode == "camera":
        R, flips = _per_frame_poses(f, corners, R, t, found, intr, width_m, height_m)
        Ru = smooth_rotations(f, R, found, window=rotation_window) if rotation_window > 0 and found.any() else R
        p = np.full((n, 3), np.nan)
        if found.any():
            p[found] = camera_in_marker(Ru[found], t[found])
        R = Ru
    else:
        p = np.where(found[:, None], t, np.nan)
    g = adaptive_gate(f, p, gates=gates, max_reject=max_reject, window=window, sigma_floor=sigma_floor)
    for i in np.flatnonzero(g.rejected):
        reasons[i] = f"position off the running fit by {g.score[i]:.1f} sigma (gate {g.chosen_gate:g})"
    s = _smooth(f, p, g.inlier, smooth, g.local_sigma)
    info = {"method": "none", "rotation_window": int(rotation_window) if mode == "camera" else 0,
            "pose_flips_resolved": int(flips), "sigma_floor": float(sigma_floor),
            "scored_on": "each frame's position against a robust running fit, sigma units"}
    return TrackResult(TrajectoryResult(f, p, g, s), np.full((n, 3), np.nan), reasons, info, R, t)
