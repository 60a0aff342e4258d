"""NumPy geometry of a planar rectangular marker (torch-free; the differentiable twin is
``markerdepth.models.torch_geometry``).

Frames
------
* Camera: x right, y down, z forward along the optical axis (OpenCV).
* Marker (right-handed): origin at the marker centre, x along its width to the right, y down
  along its height, z into its face (so a face-on marker has R = I). Issue-facing outputs that
  want "z out of the face towards the camera" flip the sign of z (see ``trajectory``).

Corners are ``(..., 4, 2)`` in template order TL, TR, BR, BL.
Angles: ``tilt`` = rotation about the camera x axis, ``pan`` = about the camera y axis,
``roll`` = in-plane, applied as ``R = Rx(tilt) @ Ry(pan) @ Rz(roll)``; the marker normal is
``n = R[:, 2]`` and ``tilt = atan2(-n_y, n_z)``, ``pan = atan2(n_x, hypot(n_y, n_z))``.
``view_angle`` = angle between the normal and the line of sight to the centre.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from ..config import reals
from ..errors import InputError


# each corner's successor (TL -> TR -> BR -> BL -> TL): ``np.roll(c, -1, axis=-2)`` without its overhead
NEXT_CORNER = np.array([1, 2, 3, 0])
NEXT_CORNER.flags.writeable = False


def check_corners(corners, name: str = "corners") -> np.ndarray:
    """Return ``corners`` as float64 ``(..., 4, 2)`` or raise naming the shape (real numbers only:
    a string or a bool is no coordinate, ``config.reals``)."""
    c = reals(corners, name, finite=False)
    if c.ndim < 2 or c.shape[-2:] != (4, 2):
        raise InputError(f"{name}: expected shape (..., 4, 2), got shape {tuple(c.shape)}")
    if not np.all(np.isfinite(c)):
        raise InputError(f"{name}: contains NaN or infinite values")
    return c


def check_intrinsics(intr, n: int | None = None, name: str = "intrinsics") -> np.ndarray:
    """``intr`` as float64 ``(n, 4)`` rows ``fx, fy, cx, cy`` (one ``(4,)`` row is repeated for the
    ``n`` quads; ``n`` None: ``(4,)`` or ``(N, 4)`` kept as given): finite real numbers, positive
    focal lengths; ``InputError`` naming ``name`` otherwise."""
    k = reals(intr, name)
    if k.ndim == 1 and n is not None:
        k = np.broadcast_to(k, (n, k.shape[0]))
    if k.shape[-1:] != (4,) or k.ndim not in (1, 2) or (n is not None and k.shape != (n, 4)):
        want = "(4,) or (N, 4)" if n is None else f"(4,) or ({n}, 4)"
        raise InputError(f"{name}: expected {want} rows of fx, fy, cx, cy, got shape {np.shape(intr)}")
    if np.any(k[..., :2] <= 0):
        raise InputError(f"{name}: the focal lengths fx, fy must be positive")
    return k


def marker_object_points(width_m: float, height_m: float) -> np.ndarray:
    """The marker's corners TL, TR, BR, BL in the marker frame, ``(4, 3)`` metres."""
    w, h = width_m / 2.0, height_m / 2.0
    return np.array([[-w, -h, 0.0], [w, -h, 0.0], [w, h, 0.0], [-w, h, 0.0]])


def picture_outline(w: float, h: float) -> np.ndarray:
    """Physical outline of a ``w x h`` px picture, TL TR BR BL, ``(4, 2)`` float64: its outer
    pixel boundary ``(-0.5, -0.5) .. (w - 0.5, h - 0.5)`` (pixel centres at integers)."""
    return np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]], np.float64)


def homography_4pt(src, dst) -> np.ndarray:
    """Exact float64 homography ``(3, 3)`` mapping four points ``src (4, 2)`` onto ``dst (4, 2)``.

    Beside ``cv2.getPerspectiveTransform`` on purpose: OpenCV's accepts float32 points only
    (about 3e-5 px of rounding at 1000 px), enough for warping a patch but not for the sub-pixel
    refiner, whose fitted corners and covariances are composed through this homography. Use
    OpenCV's for warps, this one where the result feeds a fit."""
    src = np.asarray(src, np.float64).reshape(4, 2)
    dst = np.asarray(dst, np.float64).reshape(4, 2)
    (x, y), (u, v) = src.T, dst.T
    a = np.zeros((8, 8))  # rows 2i: [x, y, 1, 0, 0, 0, -u x, -u y]; rows 2i + 1: [0, 0, 0, x, y, 1, -v x, -v y]
    a[0::2, 0], a[0::2, 1], a[0::2, 2] = x, y, 1.0
    a[1::2, 3], a[1::2, 4], a[1::2, 5] = x, y, 1.0
    a[0::2, 6], a[0::2, 7] = -u * x, -u * y
    a[1::2, 6], a[1::2, 7] = -v * x, -v * y
    return np.append(np.linalg.solve(a, dst.reshape(8)), 1.0).reshape(3, 3)  # b: u0, v0, u1, v1, ...


def apply_homography(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Map points ``(N, 2)`` by homography ``H (3, 3)``; returns ``(N, 2)``."""
    p = np.asarray(pts) @ H[:, :2].T + H[:, 2]
    return p[:, :2] / p[:, 2:3]


def shoelace_area(corners) -> np.ndarray:
    """Signed-free polygon area of ``(..., 4, 2)`` quads, ``(...)`` px^2."""
    c = check_corners(corners)
    x, y = c[..., 0], c[..., 1]
    s = x * y[..., NEXT_CORNER] - x[..., NEXT_CORNER] * y
    return 0.5 * np.abs(s.sum(-1))


def thesis_box_area(corners) -> np.ndarray:
    """The thesis' area: ``(x_TR - x_TL) * (y_BL - y_TL)`` (an axis-aligned box)."""
    c = check_corners(corners)
    return np.abs((c[..., 1, 0] - c[..., 0, 0]) * (c[..., 3, 1] - c[..., 0, 1]))


def edge_lengths(corners) -> np.ndarray:
    """Lengths of edges TL-TR, TR-BR, BR-BL, BL-TL, ``(..., 4)`` px."""
    return side_lengths(check_corners(corners))


def side_lengths(c: np.ndarray) -> np.ndarray:
    """:func:`edge_lengths` of a float ``(..., 4, 2)`` array, unchecked (for hot paths whose corners
    are already valid; a NaN stays NaN)."""
    d = c[..., NEXT_CORNER, :] - c
    return np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])


def turn_crosses(corners: np.ndarray) -> np.ndarray:
    """``(4,)`` z-components of the cross products of consecutive edges of a ``(4, 2)`` quad:
    all positive for a convex quad in TL, TR, BR, BL order (clockwise on screen, y down), all
    negative for a mirrored one; mixed signs or zeros for a non-convex or degenerate one. The
    one convexity test of the package (``is_convex``, the detectors' quad checks)."""
    c = np.asarray(corners)
    if c.shape != (4, 2):
        raise InputError(f"corners: expected shape (4, 2), got {c.shape}")
    d = c[NEXT_CORNER] - c
    return d[:, 0] * d[NEXT_CORNER, 1] - d[:, 1] * d[NEXT_CORNER, 0]


def is_convex(corners) -> bool:
    """Convex in either orientation (mirrored included)."""
    cross = turn_crosses(check_corners(corners).reshape(4, 2))
    return bool(np.all(cross > 0) or np.all(cross < 0))


def rotation_from_angles(tilt_deg: float, pan_deg: float, roll_deg: float) -> np.ndarray:
    """``R = Rx(tilt) @ Ry(pan) @ Rz(roll)`` (marker to camera)."""
    t, p, r = (math.radians(v) for v in (tilt_deg, pan_deg, roll_deg))
    rx = np.array([[1, 0, 0], [0, math.cos(t), -math.sin(t)], [0, math.sin(t), math.cos(t)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(r), -math.sin(r), 0], [math.sin(r), math.cos(r), 0], [0, 0, 1]])
    return rx @ ry @ rz


def project_so3(M) -> np.ndarray:
    """The rotation nearest to ``M: (3, 3)`` (the chordal mean of a sum of rotations)."""
    U, _, Vt = np.linalg.svd(M)
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt


def rotation_angle(Ra, Rb) -> np.ndarray:
    """Angles (rad) between rotations ``Ra`` and ``Rb``, ``(..., 3, 3)`` each (broadcast)."""
    tr = np.einsum("...ij,...ij->...", Ra, Rb)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def angles_from_pose(R: np.ndarray, t: np.ndarray) -> dict:
    """Range, depth and angles (degrees) of a marker at pose ``(R, t)`` (marker to camera)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    n = R[:, 2]
    rng = float(np.linalg.norm(t))
    cosv = abs(float(n @ t)) / max(rng, 1e-12)
    tilt = math.degrees(math.atan2(-n[1], n[2]))
    pan = math.degrees(math.atan2(n[0], math.hypot(n[1], n[2])))
    # roll: in-plane angle of the marker x axis after undoing tilt and pan.
    rtp = rotation_from_angles(tilt, pan, 0.0)
    rz = rtp.T @ R
    roll = math.degrees(math.atan2(rz[1, 0], rz[0, 0]))
    return {
        "range_m": rng,
        "depth_m": float(t[2]),
        "view_angle_deg": math.degrees(math.acos(min(1.0, cosv))),
        "tilt_deg": tilt,
        "pan_deg": pan,
        "roll_deg": roll,
    }


def project_points(points_3d: np.ndarray, R: np.ndarray, t: np.ndarray, intr) -> np.ndarray:
    """Pinhole projection of ``(N, 3)`` marker-frame points, ``(N, 2)`` px."""
    fx, fy, cx, cy = (float(v) for v in intr)
    pc = np.asarray(points_3d) @ np.asarray(R).T + np.asarray(t).reshape(1, 3)
    if np.any(pc[:, 2] <= 0):
        raise InputError("project_points: a point is behind the camera")
    return np.stack([fx * pc[:, 0] / pc[:, 2] + cx, fy * pc[:, 1] / pc[:, 2] + cy], axis=1)


def pose_ippe(corners, intr, width_m: float, height_m: float):
    """Calibrated reference pose: ``cv2.solvePnP`` with IPPE on the four corners.

    Returns ``(R, t)`` (marker to camera) or raises ``InputError`` when no pose exists.
    """
    c = check_corners(corners).reshape(4, 1, 2)
    from .camera import K_matrix

    obj = marker_object_points(width_m, height_m).reshape(4, 1, 3)
    ok, rvec, tvec = cv2.solvePnP(obj, c, K_matrix(intr), None, flags=cv2.SOLVEPNP_IPPE)
    if not ok or tvec[2, 0] <= 0:
        raise InputError("pose_ippe: no valid pose for these corners")
    R, _ = cv2.Rodrigues(rvec)
    return R, tvec.reshape(3)


def pose_ippe_candidates(corners, intr, width_m: float, height_m: float) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Both IPPE solutions of the planar pose ambiguity, best first: ``[(R, t, rms_px), ...]``.

    A small or nearly face-on marker has two poses that explain its corners almost equally
    well (mirror tilts); a sequence can pick the one consistent with its neighbours.
    """
    from .camera import K_matrix

    c = check_corners(corners).reshape(4, 1, 2)
    obj = marker_object_points(width_m, height_m).reshape(4, 1, 3)
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, c, K_matrix(intr), None, flags=cv2.SOLVEPNP_IPPE)
    out = []
    for i in range(int(n)):
        t = np.asarray(tvecs[i], np.float64).reshape(3)
        if t[2] <= 0 or not np.all(np.isfinite(t)):
            continue
        R, _ = cv2.Rodrigues(np.asarray(rvecs[i], np.float64))
        out.append((R, t, float(np.asarray(errs).ravel()[i]) if errs is not None else math.nan))
    return sorted(out, key=lambda x: x[2])


def rigid_shape_residual(corners, intr, width_m: float, height_m: float) -> float:
    """RMS px by which the best rigid pose of a ``width_m`` x ``height_m`` rectangle seen by
    the camera ``intr`` misses the four ``corners`` (ideal px): how far the quad is from being a
    view of the marker at all. A true view misses by its corner noise; a fit squashed or sheared
    across something else (a piece of the marker, a shuffled copy) by pixels. ``inf`` when no
    pose has the marker in front of the camera."""
    try:
        cands = pose_ippe_candidates(corners, intr, width_m, height_m)
    except (InputError, cv2.error):
        return math.inf
    return float(cands[0][2]) if cands and math.isfinite(cands[0][2]) else math.inf


def focal_from_rectangle_view(corners, width_m: float, height_m: float, cx: float, cy: float,
                              aspect: float = 1.0) -> float | None:
    """The focal length ``fx`` (px) under which the quad ``corners`` ``(4, 2)`` (ideal px) is a
    perspective view of a ``width_m`` x ``height_m`` rectangle, for a camera with its principal
    point at ``(cx, cy)`` and ``fy = aspect * fx``; None where no finite one is told by the quad
    (a face-on or nearly affine view fits every focal length; a quad of no rectangle fits none).

    The homography ``H`` from the rectangle to the quad is ``K [r1 r2 t]`` up to scale: with
    ``u = 1 / fx^2`` the columns' orthogonality and equal norms are two equations linear in
    ``u`` (Zhang's calibration constraints for one view), solved in least squares."""
    c = check_corners(corners)
    if c.shape != (4, 2):
        raise InputError(f"corners: expected shape (4, 2), got shape {c.shape}")
    scale = float(np.abs(c - [cx, cy]).max()) or 1.0  # px in units of the quad's spread: conditioning
    q = np.stack([(c[:, 0] - cx) / scale, (c[:, 1] - cy) / (scale * aspect)], axis=1)
    src = marker_object_points(width_m, height_m)[:, :2] / max(width_m, height_m)
    try:
        H = homography_4pt(src, q)
    except np.linalg.LinAlgError:  # three corners in a line
        return None
    h1, h2 = H[:, 0], H[:, 1]
    a = np.array([h1[0] * h2[0] + h1[1] * h2[1], h1[0] ** 2 + h1[1] ** 2 - h2[0] ** 2 - h2[1] ** 2])
    b = np.array([h1[2] * h2[2], h1[2] ** 2 - h2[2] ** 2])
    den = float(a @ a)
    u = -float(a @ b) / den if den > 0 else 0.0
    if not (u > 1e-12) or not math.isfinite(u):
        return None
    return scale / math.sqrt(u)


def choose_consistent_rotation(candidates, previous_R: np.ndarray | None, max_err_ratio: float = 2.0,
                               slack_px: float = 0.2):
    """Of ``pose_ippe_candidates``, the rotation closest to ``previous_R`` among those whose
    reprojection error is within ``max_err_ratio`` of the best plus ``slack_px``; the best one
    when there is no previous rotation. Returns ``(R, t)`` or None.

    The tolerance is what the corners' precision allows: with sub-pixel corners (about 0.3 px)
    a branch that reprojects 0.5 px worse is wrong, and keeping it because the last frame had
    it would carry a wrong pose on for many frames (measured: 35 frames, up to 0.4 m off, with
    the former 4x + 0.5 px)."""
    if not candidates:
        return None
    if previous_R is None or len(candidates) == 1:
        return candidates[0][:2]
    best = candidates[0][2]
    ok = [c for c in candidates if c[2] <= max_err_ratio * best + slack_px]
    return min(ok, key=lambda c: float(rotation_angle(previous_R, c[0])))[:2]
