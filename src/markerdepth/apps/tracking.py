"""From per-frame results to a cleaned path: ``markerdepth track``'s logic, callable from Python.

Pure NumPy (+ OpenCV's IPPE). ``FrameLog`` collects, frame by frame, what the runtime
measured (ideal-camera corners, their sigmas, the pose); ``track_path`` turns it into a
trajectory by one of two methods:

* ``fusion="window"`` (default): temporal pose fusion (``markerdepth.apps.pose_fusion``): each
  frame's pose from the corners of the frames about it, under a smooth-motion model; the
  planar ambiguity is resolved over time. The gate is chosen on each frame's corner residual
  against the fused motion (in sigma units), the GFV paper's way (the tightest of 3-6 sigma
  that rejects at most 7 %); the rejected frames are then left out of their neighbours' fits.
  Each frame gets a 1-sigma of its position.
* ``fusion="none"``: each frame's own pose (the IPPE branch consistent with the last frame, the
  rotation optionally averaged over +-``rotation_window`` frames), then the GFV paper's gate on
  the positions against a robust running fit (``trajectory.adaptive_gate``).

Either is then smoothed (``trajectory.moving_average`` / ``polynomial_smooth``) over the kept
frames. Positions follow ``markerdepth.apps.trajectory``'s output frames.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ..config import real, reals, whole
from ..errors import InputError, MarkerDepthError
from ..geometry.planar import check_intrinsics, side_lengths
from .pose_fusion import DEFAULT_DEGREE, DEFAULT_WINDOW, fuse_poses
from .trajectory import (DEFAULT_GATES, DEFAULT_MAX_REJECT, GateResult, TrajectoryResult, adaptive_gate,
                         camera_in_marker, choose_gate, moving_average, parse_smooth, polynomial_smooth,
                         smooth_rotations)

FUSIONS = ("window", "none")
DEFAULT_SMOOTH = "poly"  # measured best with fusion (docs/trajectories.md); `track --smooth`'s default too
REFIT_ROUNDS = 3  # gate -> refit without the rejected frames -> gate again, at most this often
# The fused path's default gate: z 8 on the fused corner residuals (a frame whose corners miss the
# fused motion by about 3.5 times the window's residual scale, RMS). Measured on 11 held-out
# sequences (docs/trajectories.md): decoys score z 440-1270, good frames' tails reach z 6-10
# (corner errors that change slowly with the view are not Gaussian); the GFV rule over 3-6 lost
# 0.7-3.5 % of the good frames, z 8 0-1.4 %, every decoy rejected by both.
FUSED_GATES = (8.0,)
# The next frame's tracking hint: the last corners moved on by the last frame-to-frame step (constant
# velocity), unless a corner moved more than this fraction of the quad's shortest side (a jump: a
# re-detection elsewhere, a decoy), when the last corners alone are the hint. Measured
# (benchmarks/bench_tracking.py, round 27): from the last corners alone, a marker moving 6-23 px a frame
# was refined into wrong corners on 3 frames of 80 (3.0-6.3 px off, corner sigmas 0.6-2.0 px) and the tracked
# corners were 0.17 px off (median) against 0.14 px detected frame by frame; with the step, none and 0.14 px.
HINT_MAX_STEP_FRAC = 0.5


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
    kinds: list = field(default_factory=list)  # "" found, else the kind of status (what summaries count)

    def add(self, frame: int, ideal_corners=None, corner_sigma=None, R=None, t=None, status: str = "",
            kind: str | None = None) -> None:
        """One frame: its ideal-camera ``corners (4, 2)``, ``corner_sigma (4,)`` (None: unknown),
        the runtime's pose ``R (3, 3)``, ``t (3,)``; or no corners and ``status`` saying why
        (``kind``: its kind, e.g. ``"unreadable"``; default the status itself)."""
        found = ideal_corners is not None and not status
        where = f"frame {frame}"
        if found:  # typed as they come (a bool, a string or a negative sigma is no measurement)
            corners = reals(ideal_corners, f"{where}: corners", shape=(4, 2))
            cs = np.full(4, np.nan) if corner_sigma is None else reals(corner_sigma, f"{where}: corner sigma").reshape(-1)
            if cs.shape != (4,) or np.any(cs < 0):
                raise InputError(f"{where}: corner sigma: expected 4 non-negative numbers, got {corner_sigma!r}")
        self.frames.append(whole(frame, "frame", 0) if found else int(frame))
        self.corners.append(corners if found else np.full((4, 2), np.nan))
        self.corner_sigma.append(cs if found else np.full(4, np.nan))
        self.R.append(reals(R, f"{where}: R", shape=(3, 3)) if found and R is not None else np.full((3, 3), np.nan))
        self.t.append(reals(t, f"{where}: t", shape=(3,)) if found and t is not None else np.full(3, np.nan))
        self.status.append("" if found else (status or "marker not found"))
        self.kinds.append("" if found else (kind or self.status[-1]))

    def __len__(self) -> int:
        return len(self.frames)

    def arrays(self):
        """``(frames (N,), corners (N, 4, 2), corner_sigma (N, 4), R (N, 3, 3), t (N, 3), found (N,))``."""
        n = len(self.frames)
        return (np.asarray(self.frames, float), np.asarray(self.corners, float).reshape(n, 4, 2),
                np.asarray(self.corner_sigma, float).reshape(n, 4), np.asarray(self.R, float).reshape(n, 3, 3),
                np.asarray(self.t, float).reshape(n, 3), np.asarray([s == "" for s in self.status], bool))


@dataclass
class RangedSequence:
    """:func:`range_sequence`'s result: the ``FrameLog`` (what :func:`track_path` takes), each
    frame's raw corners ``(N, 4, 2)`` and range ``(N,)`` (NaN where not found; the GFV paper's
    path is made from them, :func:`gfv_path`), the sequence's camera (None when no frame could
    be read) and the number of frames that could not be read or ranged."""

    log: FrameLog
    raw_corners: np.ndarray
    ranges: np.ndarray
    camera: object | None
    n_errors: int


def next_hint(prev, last, max_step_frac: float = HINT_MAX_STEP_FRAC) -> np.ndarray | None:
    """The next frame's tracking hint ``(4, 2)`` raw px (``Ranger.set_track_hint``), or None.

    ``last``: this frame's corners ``(4, 2)`` px, None when the marker was not found (no hint);
    ``prev``: the frame before's, None when it was not found. Constant velocity: ``last + (last -
    prev)``, so that a moving marker's refinement starts where it will be, not where it was (the
    refiner's corner prior and its few iterations otherwise leave the fit behind the marker, or on a
    wrong optimum near the frame's edge). ``last`` alone without ``prev``, or when a corner's step
    exceeds ``max_step_frac`` times ``last``'s shortest side (a jump, not a motion)."""
    if last is None:
        return None
    cur = reals(last, "next_hint: last")  # finite real numbers (a copy)
    if cur.shape != (4, 2):
        raise InputError(f"next_hint: last: expected corners of shape (4, 2), got {cur.shape}")
    if prev is None:
        return cur
    before = reals(prev, "next_hint: prev")
    if before.shape != (4, 2):
        raise InputError(f"next_hint: prev: expected corners of shape (4, 2), got {before.shape}")
    step = cur - before
    if float(np.linalg.norm(step, axis=1).max()) > max_step_frac * float(side_lengths(cur).min()):
        return cur
    return cur + step


def range_sequence(ranger, frames, on_frame=None) -> RangedSequence:
    """Range ``frames`` (``video.Frame``: index, name, image, or no image and the error) in order
    with ``ranger`` (a ``runtime.Ranger``), each frame's corners moved on by their last step the
    next frame's tracking hint (:func:`next_hint`).
    One camera per sequence: a frame of another size than the first is an error for that frame,
    reported and skipped. ``on_frame(result, error)``, when given, gets each frame's results
    line as it is made (the ``RangeResult`` dict with ``frame``) and the error text of a frame
    that could not be read or ranged (else None)."""
    from ..runtime.ranger import empty_result

    log, raw, ranges, n_err = FrameLog(), [], [], 0
    size = cam = None
    last = None  # the previous frame's corners (raw px), None when it was not found
    for fr in frames:
        error = fr.error if fr.image is None else None
        res = empty_result(fr.name, error=error) if error is not None else None
        if res is None:
            h, w = fr.image.shape[:2]
            if size is None:
                size, cam = (w, h), ranger.camera_for(w, h)
            try:
                if (w, h) != size:
                    raise InputError(f"{fr.name}: {w}x{h} px, the sequence's first frame is "
                                     f"{size[0]}x{size[1]}: one camera per sequence")
                res = ranger.range(fr.image, name=fr.name)
            except MarkerDepthError as e:
                error = str(e)
                res = empty_result(fr.name, error=error)
        found = res.found and res.rotation is not None
        corners = np.asarray(res.corners_px, np.float64) if found else None
        try:
            ranger.set_track_hint(next_hint(last, corners))
        except InputError:  # never expected (a found result's corners are finite): one frame's loss, not the run's
            ranger.set_track_hint(None)
            corners = None
        last = corners
        if found:  # the pose from the ideal camera's corners (a lens bends the raw ones)
            log.add(fr.index, cam.undistort_points(np.asarray(res.corners_px, float)), res.corner_sigma_px,
                    res.rotation, res.position_m)
        else:
            log.add(fr.index, status=f"unreadable: {error}" if error is not None else "marker not found",
                    kind="unreadable" if error is not None else None)
        raw.append(res.corners_px if found else np.full((4, 2), np.nan))
        ranges.append(res.range_m if found else np.nan)
        n_err += error is not None
        if on_frame is not None:
            on_frame({**res.to_dict(), "frame": fr.index}, error)
    return RangedSequence(log, np.asarray(raw, float).reshape(-1, 4, 2), np.asarray(ranges, float), cam, n_err)


def gfv_path(seq: RangedSequence, width_m: float, height_m: float, found=None) -> np.ndarray | None:
    """The GFV paper's own camera path ``(N, 3)`` from the raw corners and ranges (its object
    points and pan angle) of the ``found`` frames (default: those with corners and a range;
    NaN elsewhere), or None when nothing was found or no camera is known."""
    from .trajectory import gfv_camera_path, gfv_object_points, gfv_pan_angle

    if found is None:
        found = np.all(np.isfinite(seq.raw_corners.reshape(len(seq.ranges), -1)), axis=1) & np.isfinite(seq.ranges)
    found = np.asarray(found, bool)
    if seq.camera is None or not found.any():
        return None
    cx, cy = (float(v) for v in seq.camera.intrinsics[2:])
    c = seq.raw_corners[found]
    path = np.full((len(seq.ranges), 3), np.nan)
    path[found] = gfv_camera_path(gfv_object_points(c, seq.ranges[found], width_m, height_m, cx, cy), gfv_pan_angle(c))
    return path


@dataclass
class TrackResult:
    """A cleaned path: ``trajectory`` (raw = the per-frame positions the method gives, gate,
    smoothing), ``sigma_m: (N, 3)`` 1-sigma per axis (NaN where unknown: ``fusion="none"``),
    ``reasons`` per frame ("" = kept) and their ``kinds`` (what the summary counts), and the
    method's summary."""

    trajectory: TrajectoryResult
    sigma_m: np.ndarray
    reasons: list
    fusion: dict
    R: np.ndarray  # (N, 3, 3) the pose used per frame (fused or the frame's own), NaN where none
    t: np.ndarray
    kinds: list = field(default_factory=list)

    def summary(self) -> dict:
        out = self.trajectory.summary()
        out["fusion"] = self.fusion
        counts: dict = {}
        for kind in self.kinds:
            if kind:
                counts[kind] = counts.get(kind, 0) + 1
        out["why_not_kept"] = counts
        return out


def _check(fusion: str, mode: str, window, degree):
    if fusion not in FUSIONS:
        raise InputError(f"fusion: {fusion!r} is not one of {', '.join(FUSIONS)}")
    if mode not in ("camera", "object"):
        raise InputError(f"mode: {mode!r} is not 'camera' or 'object'")
    whole(window, "fusion window (frames)", 3)
    whole(degree, "fusion degree", 0, 3)


def _check_path_args(intr, width_m, height_m, gates, max_reject, window, sigma_floor, rotation_window):
    """``track_path``'s numbers, checked before any work: the marker's size positive, the camera
    four finite numbers with positive focal lengths, the gates positive, the rejected share in
    [0, 1), the per-frame method's window and rotation window whole numbers, its sigma floor >= 0."""
    check_intrinsics(intr, 1, "intrinsics (fx, fy, cx, cy)")
    real(width_m, "width_m", positive=True)
    real(height_m, "height_m", positive=True)
    if gates is not None:
        g = reals(list(gates) if isinstance(gates, tuple) else gates, "gates (sigmas)")
        if g.ndim != 1 or g.size == 0 or np.any(g <= 0):
            raise InputError(f"gates: expected positive numbers of sigmas, got {gates!r}")
    mr = real(max_reject, "max_reject")
    if not 0 <= mr <= 1:  # as track --max-reject and adaptive_gate take it
        raise InputError(f"max_reject: {max_reject!r} is not a share in [0, 1]")
    whole(window, "window (frames)", 1)
    if real(sigma_floor, "sigma_floor") < 0:
        raise InputError(f"sigma_floor: {sigma_floor!r} must not be negative")
    whole(rotation_window, "rotation window (frames)", 0)


def _smooth(f, p, inlier, smooth: str, sigma):
    method, n = parse_smooth(smooth)
    if method == "ma":
        return moving_average(f, p, inlier, n)
    if method == "poly":
        return polynomial_smooth(f, p, inlier, sigma=sigma)
    return None


def _per_frame_poses(f, corners, R, t, found, intr, width_m, height_m):
    """Each frame's own pose, the IPPE branch kept consistent with the previous frame's."""
    from ..geometry.planar import choose_consistent_rotation, pose_ippe_candidates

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
               gates=None, max_reject: float = DEFAULT_MAX_REJECT, smooth: str = DEFAULT_SMOOTH,
               window: int = 15, sigma_floor: float = 0.003, rotation_window: int = 3) -> TrackResult:
    """The cleaned path of a sequence (see the module docstring).

    ``intr``: (fx, fy, cx, cy) of the ideal camera the log's corners are in. ``fusion_window``,
    ``fusion_degree``: the fusion's window (frames) and motion polynomial. ``gates``,
    ``max_reject``: the GFV paper's adaptive gate (the tightest of ``gates`` rejecting at most
    ``max_reject``; default: :data:`FUSED_GATES` with fusion, the paper's 3, 4, 5, 6 without).
    ``smooth``: ``ma:N``, ``poly`` or ``none``.
    ``window``, ``sigma_floor``, ``rotation_window``: the per-frame method's running fit, sigma
    floor (fraction of the distance) and rotation averaging (``fusion="none"`` only).
    """
    _check(fusion, mode, fusion_window, fusion_degree)
    _check_path_args(intr, width_m, height_m, gates, max_reject, window, sigma_floor, rotation_window)
    if len(log) == 0:
        raise InputError("track_path: no frames")
    if fusion == "window":
        return _fused_path(log, intr, width_m, height_m, mode, fusion_window, fusion_degree,
                           FUSED_GATES if gates is None else gates, max_reject, smooth)
    return _per_frame_path(log, intr, width_m, height_m, mode, DEFAULT_GATES if gates is None else gates, max_reject,
                           smooth, window, sigma_floor, rotation_window)


def _fused_path(log: FrameLog, intr, width_m, height_m, mode, fusion_window, fusion_degree, gates, max_reject,
                smooth) -> TrackResult:
    """``track_path`` with temporal pose fusion: fuse, gate on the fused corner residuals, fuse
    again without the rejected frames near them, smooth."""
    f, corners, csig, R, t, found = log.arrays()
    n = len(f)
    reasons, kinds = list(log.status), list(log.kinds)
    # a frame without corner sigmas (the keypoint detector's) gets the sequence's median; none at all: 1 px
    known = np.isfinite(csig)
    sig = np.where(known, csig, np.median(csig[known])) if known.any() else None
    fz = fuse_poses(f, corners, sig, intr, width_m, height_m, mode, fusion_window, fusion_degree)
    chosen, ok, rates = choose_gate(fz.score, int(found.sum()), gates, max_reject)
    rejected = np.zeros(n, bool)
    half = max(int(fusion_window) // 2, 1)
    for refits in range(REFIT_ROUNDS + 1):
        # the rejected frames leave their neighbours' fits (only the windows that held one change);
        # a frame is kept only when its score after that is within the gate too (a decoy that a
        # window had followed while its neighbours were in it stands out once they are fitted without it)
        new = np.isfinite(fz.score) & (fz.score > chosen) & ~rejected
        rejected |= new
        if not new.any() or refits == REFIT_ROUNDS:
            break  # the last round's rejections get no refit
        near = found & (np.min(np.abs(f[:, None] - f[new][None]), axis=1) <= 2 * half)
        fz2 = fuse_poses(f, corners, sig, intr, width_m, height_m, mode, fusion_window, fusion_degree,
                         exclude=rejected, only=near)
        for fld in dataclasses.fields(fz):  # every per-frame array
            arr = getattr(fz, fld.name)
            if isinstance(arr, np.ndarray) and arr.shape[:1] == (n,):
                arr[near] = getattr(fz2, fld.name)[near]
    p = fz.position_m.copy()
    inlier = found & np.isfinite(fz.score) & ~rejected
    for i in np.flatnonzero(found):
        if not np.isfinite(fz.score[i]):
            reasons[i] = kinds[i] = "no pose from the window"
        elif rejected[i]:
            reasons[i] = f"corners off the fused motion by {fz.score[i]:.1f} sigma (gate {chosen:g})"
            kinds[i] = "corners off the fused motion"
    med = np.nanmedian(fz.sigma_m[inlier], axis=0) if inlier.any() else np.full(3, np.nan)
    gate = GateResult(chosen, ok, rates, med, inlier, fz.score, p, int(found.sum()), float(max_reject), fz.sigma_m)
    s = _smooth(f, p, inlier, smooth, np.where(np.isfinite(fz.sigma_m) & (fz.sigma_m > 0), fz.sigma_m, 1.0))
    info = fz.summary()
    info["scored_on"] = "each frame's corner residuals against the fused motion (chi-square as a Gaussian z)"
    return TrackResult(TrajectoryResult(f, p, gate, s), fz.sigma_m, reasons, info, fz.R, fz.t, kinds)


def _per_frame_path(log: FrameLog, intr, width_m, height_m, mode, gates, max_reject, smooth, window, sigma_floor,
                    rotation_window) -> TrackResult:
    """``track_path`` without fusion: each frame's own pose, the GFV paper's gate on positions."""
    f, corners, csig, R, t, found = log.arrays()
    n = len(f)
    reasons, kinds = list(log.status), list(log.kinds)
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
        kinds[i] = "position off the running fit"
    s = _smooth(f, p, g.inlier, smooth, g.local_sigma)
    info = {"method": "none", "rotation_window": int(rotation_window) if mode == "camera" else 0,
            "pose_flips_resolved": int(flips), "sigma_floor": float(sigma_floor),
            "scored_on": "each frame's position against a robust running fit, sigma units"}
    return TrackResult(TrajectoryResult(f, p, g, s), np.full((n, 3), np.nan), reasons, info, R, t, kinds)
