"""Differentiable geometry of a planar rectangular marker (torch twin of ``markerdepth.geometry.planar``).

Same frames and angle conventions as the NumPy module (read its docstring):

* Camera: x right, y down, z forward. Marker: origin at its centre, x along its width to the
  right, y down along its height, z into its face (face-on ``R = I``).
* ``R = Rx(tilt) @ Ry(pan) @ Rz(roll)`` (marker to camera); normal ``n = R[:, 2]``;
  ``tilt = atan2(-n_y, n_z)``, ``pan = atan2(n_x, hypot(n_y, n_z))``; view angle = angle
  between ``n`` and the line of sight ``t`` to the marker centre (0 = face on, at most 90).
* Corners are ``(B, 4, 2)`` pixels in template order TL, TR, BR, BL; intrinsics ``(B, 4)``
  (or ``(1, 4)``, broadcast) = ``(fx, fy, cx, cy)``. Marker corners in metres: TL=(-W/2,-H/2),
  TR=(W/2,-H/2), BR=(W/2,H/2), BL=(-W/2,H/2).

Everything here is built from elementwise ops, reductions, indexing and stack, with no SVD,
solve, inverse or data-dependent Python branches, so it traces into ONNX
(``torch.onnx.export(..., dynamo=False, opset_version=17)``) and runs in ONNX Runtime.

The pose (``pose_from_corners``) is IPPE in closed form by default (Collins & Bartoli 2014,
the same estimator as OpenCV's ``SOLVEPNP_IPPE``, which it matches to ~1e-9); a plain
homography decomposition is kept as ``method="homography"`` (smooth, but ~7x noisier range).

Degenerate quads (all corners equal, three collinear, zero area) give finite values and
finite gradients: every ``sqrt`` sees a clamped argument, denominators get a sign-preserving
floor, ``atan2`` is guarded at the origin, and the homography used for the pose is the
division-free (homogeneous) Heckbert form of Hartley-conditioned corners, so its scale does
not depend on the quad's size. The floors (``_EPS_*`` below) only bite on quads that are
degenerate to ~1e-9 of their own size.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = [
    "check_corners_intrinsics",
    "normalize_corners",
    "shoelace_area",
    "thesis_box_area",
    "edge_lengths",
    "diagonal_lengths",
    "square_to_quad_homography",
    "rect_to_quad_homography",
    "pose_from_corners",
    "area_range",
    "MarkerGeometry",
    "LAMBDA_MODES",
    "POSE_METHODS",
]

# Floors (the regimes they guard are ~1e-6 or more below any usable marker image).
_EPS_SQ = 1e-24        # squared lengths in px or metres before sqrt (value >= 1e-12)
_EPS_COND_SQ = 1e-16   # squared spreads in normalized image coords (RMS >= 1e-8, ~1e-5 px)
_EPS_UNIT_SQ = 1e-12   # squared norms of O(1) quantities (unit vectors, scaled homography)
_EPS_DEN = 1e-12       # |denominator| floor of Heckbert's division in conditioned coords
_EPS_TINY_SQ = 1e-36   # floor of a squared norm that must not bias O(1e-6) values (float32-safe)
_EPS_W = 1e-6          # |A[2, 2]| floor of the unit-Frobenius metric homography
_RAD2DEG = 180.0 / math.pi

#: Ways to get the homography scale lambda from the columns a1, a2 of ``A ~ lambda [r1 r2 t]``.
#: ``"procrustes"``: least-squares scale against the orthonormalised pair, (r1.a1 + r2.a2) / 2;
#: ``"geometric"``: sqrt(|a1| |a2|); ``"arithmetic"``: (|a1| + |a2|) / 2;
#: ``"area"``: sqrt(|a1 x a2|).
LAMBDA_MODES = ("procrustes", "geometric", "arithmetic", "area")
_DEFAULT_LAMBDA = "area"


# ----------------------------------------------------------------------------- validation


def check_corners_intrinsics(corners: Tensor, intrinsics: Tensor | None = None) -> None:
    """Raise ``ValueError`` naming the shapes unless ``corners`` is a floating ``(B, 4, 2)``
    tensor and ``intrinsics`` (if given) a floating ``(B, 4)`` or ``(1, 4)`` tensor.

    Skipped while tracing (ONNX export), where sizes are symbolic; the eager call on the
    example inputs has checked them.
    """
    if torch.jit.is_tracing():
        return
    if not isinstance(corners, Tensor):
        raise ValueError(f"corners must be a torch.Tensor of shape (B, 4, 2), got {type(corners).__name__}")
    if corners.dim() != 3 or tuple(corners.shape[1:]) != (4, 2):
        raise ValueError(f"corners must be (B, 4, 2), got {tuple(corners.shape)}")
    if not corners.is_floating_point():
        raise ValueError(f"corners must be a floating-point tensor, got {corners.dtype}")
    if intrinsics is None:
        return
    if not isinstance(intrinsics, Tensor):
        raise ValueError(
            f"intrinsics must be a torch.Tensor of shape (B, 4), got {type(intrinsics).__name__}"
        )
    if intrinsics.dim() != 2 or intrinsics.shape[1] != 4:
        raise ValueError(
            f"intrinsics must be (B, 4) = (fx, fy, cx, cy), got {tuple(intrinsics.shape)}"
        )
    if not intrinsics.is_floating_point():
        raise ValueError(f"intrinsics must be a floating-point tensor, got {intrinsics.dtype}")
    b, bi = corners.shape[0], intrinsics.shape[0]
    if bi != b and bi != 1:
        raise ValueError(
            f"intrinsics must be (B, 4) or (1, 4) with B = {b} as in corners "
            f"{tuple(corners.shape)}, got {tuple(intrinsics.shape)}"
        )


def _size_column(value: float | Tensor, name: str, like: Tensor) -> Tensor:
    """A marker side length as a ``(1, 1)`` or ``(B, 1)`` tensor of ``like``'s dtype/device."""
    if isinstance(value, Tensor):
        if torch.jit.is_tracing():
            return value.to(dtype=like.dtype, device=like.device).reshape(-1, 1)
        if value.dim() > 1 or (value.dim() == 1 and value.shape[0] not in (1, like.shape[0])):
            raise ValueError(
                f"{name} must be a float, a 0-d tensor or a (B,) tensor with B = {like.shape[0]}, "
                f"got shape {tuple(value.shape)}"
            )
        return value.to(dtype=like.dtype, device=like.device).reshape(-1, 1)
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number of metres, got {value!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a positive number of metres, got {value!r}")
    return torch.full((1, 1), v, dtype=like.dtype, device=like.device)


# ----------------------------------------------------------------------------- safe primitives


def _safe_sqrt(x: Tensor, eps: float = _EPS_SQ) -> Tensor:
    """``sqrt(max(x, eps))``: finite value and gradient at 0 (gradient 0 below ``eps``)."""
    return torch.sqrt(torch.clamp(x, min=eps))


def _norm(v: Tensor, eps: float = _EPS_SQ) -> Tensor:
    """Euclidean norm over the last axis, ``(..., D) -> (...)``, floored at ``sqrt(eps)``."""
    return _safe_sqrt((v * v).sum(-1), eps)


def _normalize(v: Tensor, eps: float = _EPS_UNIT_SQ) -> Tensor:
    """``v / |v|`` over the last axis; a (near) zero vector stays (near) zero."""
    return v / _norm(v, eps).unsqueeze(-1)


def _signed_floor(x: Tensor, eps: float) -> Tensor:
    """``x`` pushed away from 0 to at least ``eps`` in magnitude, keeping its sign (0 -> +eps)."""
    return torch.where(x >= 0, torch.clamp(x, min=eps), torch.clamp(x, max=-eps))


def _safe_atan2(y: Tensor, x: Tensor) -> Tensor:
    """``atan2(y, x)`` that is 0 with zero gradient where ``x^2 + y^2 < 1e-12`` (no NaN)."""
    small = (x * x + y * y) < _EPS_UNIT_SQ
    xs = torch.where(small, torch.ones_like(x), x)
    ys = torch.where(small, torch.zeros_like(y), y)
    return torch.where(small, torch.zeros_like(y), torch.atan2(ys, xs))


def _cross(a: Tensor, b: Tensor) -> Tensor:
    """Cross product of ``(..., 3)`` vectors (written out: exports to plain ONNX ops)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return torch.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], dim=-1)


# ----------------------------------------------------------------------------- 2-D measures


def normalize_corners(corners: Tensor, intrinsics: Tensor) -> Tensor:
    """Pixel corners ``(B, 4, 2)`` -> normalized image coords ``((x - cx) / fx, (y - cy) / fy)``."""
    check_corners_intrinsics(corners, intrinsics)
    f = intrinsics[:, 0:2].unsqueeze(1)  # (B, 1, 2)
    c = intrinsics[:, 2:4].unsqueeze(1)
    return (corners - c) / f


def shoelace_area(corners: Tensor) -> Tensor:
    """Absolute polygon area of ``(B, 4, 2)`` quads, ``(B,)`` in squared corner units."""
    check_corners_intrinsics(corners)
    x, y = corners[..., 0], corners[..., 1]
    xn, yn = torch.roll(x, -1, dims=-1), torch.roll(y, -1, dims=-1)
    return 0.5 * torch.abs((x * yn - xn * y).sum(-1))


def thesis_box_area(corners: Tensor) -> Tensor:
    """The thesis' area ``|(x_TR - x_TL) * (y_BL - y_TL)|``, ``(B, 4, 2) -> (B,)``."""
    check_corners_intrinsics(corners)
    return torch.abs((corners[:, 1, 0] - corners[:, 0, 0]) * (corners[:, 3, 1] - corners[:, 0, 1]))


def edge_lengths(corners: Tensor) -> Tensor:
    """Edge lengths TL-TR, TR-BR, BR-BL, BL-TL, ``(B, 4, 2) -> (B, 4)`` (>= 1e-12)."""
    check_corners_intrinsics(corners)
    return _norm(torch.roll(corners, -1, dims=1) - corners)


def diagonal_lengths(corners: Tensor) -> Tensor:
    """Diagonal lengths TL-BR, TR-BL, ``(B, 4, 2) -> (B, 2)`` (>= 1e-12)."""
    check_corners_intrinsics(corners)
    return _norm(corners[:, 2:4] - corners[:, 0:2])


# ----------------------------------------------------------------------------- homographies


def _homogeneous_square_to_quad(quad: Tensor) -> Tensor:
    """Division-free Heckbert homography (unit square -> quad), up to scale, ``(B, 3, 3)``.

    The quad is first conditioned (centred on its centroid, scaled to unit RMS radius), so the
    entries are O(1) for any non-degenerate quad whatever its size; the conditioning is undone
    in closed form. Heckbert's ``H = [[a, b, c], [d, e, f], [g, h, 1]]`` is multiplied by his
    denominator ``den``, which makes every entry a polynomial in the corners.
    """
    m = quad.mean(dim=1, keepdim=True)  # (B, 1, 2)
    # RMS radius, floored relative to the quad's own position so any units work
    scale2 = ((quad - m) ** 2).sum(-1).mean(-1, keepdim=True)  # (B, 1)
    s = _safe_sqrt(scale2 + _EPS_COND_SQ * (1.0 + (m * m).sum(-1)), _EPS_SQ)
    p = (quad - m) / s.unsqueeze(-1)
    x0, x1, x2, x3 = p[:, 0, 0], p[:, 1, 0], p[:, 2, 0], p[:, 3, 0]
    y0, y1, y2, y3 = p[:, 0, 1], p[:, 1, 1], p[:, 2, 1], p[:, 3, 1]
    dx1, dx2, dx3 = x1 - x2, x3 - x2, x0 - x1 + x2 - x3
    dy1, dy2, dy3 = y1 - y2, y3 - y2, y0 - y1 + y2 - y3
    den = dx1 * dy2 - dx2 * dy1
    gn = dx3 * dy2 - dx2 * dy3  # g * den
    hn = dx1 * dy3 - dx3 * dy1  # h * den
    row0 = torch.stack([(x1 - x0) * den + gn * x1, (x3 - x0) * den + hn * x3, x0 * den], -1)
    row1 = torch.stack([(y1 - y0) * den + gn * y1, (y3 - y0) * den + hn * y3, y0 * den], -1)
    row2 = torch.stack([gn, hn, den], -1)
    # undo the conditioning: q = s * p + m  ->  rows 0, 1 become s * row + m * row2
    mx, my = m[:, :, 0], m[:, :, 1]  # (B, 1)
    return torch.stack([s * row0 + mx * row2, s * row1 + my * row2, row2], dim=1)


def square_to_quad_homography(quad: Tensor) -> Tensor:
    """Closed-form (Heckbert) homography mapping the unit square to a quad, ``(B, 3, 3)``.

    ``(0,0), (1,0), (1,1), (0,1)`` map to ``quad[:, 0..3]`` (TL, TR, BR, BL):
    ``H @ (u, v, 1) ~ (x, y, 1)``, normalised so ``H[2, 2] = 1``. ``quad``: ``(B, 4, 2)``
    in any units. When TR, BR, BL are collinear the normalising denominator is floored
    (sign kept), so the result stays finite but is not meaningful.
    """
    check_corners_intrinsics(quad)
    hom = _homogeneous_square_to_quad(quad)
    return hom / _signed_floor(hom[:, 2:3, 2:3], _EPS_DEN)


def _square_to_rect_columns(h: Tensor, width: Tensor, height: Tensor) -> Tensor:
    """``h @ S`` with ``S`` mapping centred marker metres to the unit square, ``(B, 3, 3)``."""
    c0, c1, c2 = h[:, :, 0], h[:, :, 1], h[:, :, 2]  # (B, 3)
    return torch.stack([c0 / width, c1 / height, 0.5 * (c0 + c1) + c2], dim=-1)


def rect_to_quad_homography(quad: Tensor, width_m: float | Tensor, height_m: float | Tensor) -> Tensor:
    """Homography mapping marker metres ``(X, Y, 1)`` (centred) to quad coords, ``(B, 3, 3)``.

    ``(-W/2, -H/2) -> quad[:, 0]`` (TL), ``(W/2, -H/2)`` -> TR, ``(W/2, H/2)`` -> BR,
    ``(-W/2, H/2)`` -> BL. ``width_m`` / ``height_m``: floats, 0-d or ``(B,)`` tensors.
    """
    check_corners_intrinsics(quad)
    w = _size_column(width_m, "width_m", quad)
    h = _size_column(height_m, "height_m", quad)
    return _square_to_rect_columns(square_to_quad_homography(quad), w, h)


# ----------------------------------------------------------------------------- pose


def _orthonormal_pair(a1: Tensor, a2: Tensor) -> tuple[Tensor, Tensor]:
    """Symmetric Gram-Schmidt of two ``(B, 3)`` columns -> orthonormal ``r1, r2``.

    With ``u_i = a_i / |a_i|``, ``c = u1 + u2`` and ``d = u1 - u2`` are exactly orthogonal;
    ``r1, r2 = (c_hat +- d_hat) / sqrt(2)`` is the polar (nearest orthonormal) factor of
    ``[u1 u2]`` and treats both columns alike (plain Gram-Schmidt favours ``a1``).
    """
    u1, u2 = _normalize(a1), _normalize(a2)
    c, d = _normalize(u1 + u2), _normalize(u1 - u2)
    k = 1.0 / math.sqrt(2.0)
    return (c + d) * k, (c - d) * k


def _lambda(a1: Tensor, a2: Tensor, r1: Tensor, r2: Tensor, mode: str) -> Tensor:
    """Homography scale from its first two columns, ``(B,)`` (see ``LAMBDA_MODES``)."""
    if mode == "procrustes":
        lam = 0.5 * ((r1 * a1).sum(-1) + (r2 * a2).sum(-1))
        return torch.clamp(lam, min=math.sqrt(_EPS_SQ))
    if mode == "geometric":
        return _safe_sqrt(_norm(a1) * _norm(a2))
    if mode == "arithmetic":
        return 0.5 * (_norm(a1) + _norm(a2))
    if mode == "area":
        return _safe_sqrt(_norm(_cross(a1, a2)))
    raise ValueError(f"lambda_mode must be one of {LAMBDA_MODES}, got {mode!r}")


def _jacobian_at_centre(a: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Jacobian ``J`` (2x2) of the homography ``a`` (B, 3, 3) at the marker centre and the
    centre's image ``(p, q)``; each ``(B,)``. Scale-free (``a`` need not have ``a[2, 2] = 1``)."""
    w = _signed_floor(a[:, 2, 2], _EPS_W)
    p, q = a[:, 0, 2] / w, a[:, 1, 2] / w
    g0, g1 = a[:, 2, 0] / w, a[:, 2, 1] / w
    j00 = a[:, 0, 0] / w - p * g0
    j01 = a[:, 0, 1] / w - p * g1
    j10 = a[:, 1, 0] / w - q * g0
    j11 = a[:, 1, 1] / w - q * g1
    return j00, j01, j10, j11, p, q


def _ippe_rotations(j00: Tensor, j01: Tensor, j10: Tensor, j11: Tensor, p: Tensor, q: Tensor) -> tuple[Tensor, Tensor]:
    """The two IPPE rotations (Collins & Bartoli 2014, as in OpenCV's ``IPPE::computeRotations``)
    of a plane whose centre images at ``(p, q)`` with homography Jacobian ``J``; ``(B, 3, 3)`` each."""
    nrm = _safe_sqrt(p * p + q * q + 1.0)
    ax, ay, az = p / nrm, q / nrm, 1.0 / nrm
    d = 1.0 / (1.0 + az)  # az > 0: no branch
    # Rv: rotation taking the optical axis onto the ray (p, q, 1)
    rv00, rv01, rv02 = 1.0 - ax * ax * d, -ax * ay * d, ax
    rv10, rv11, rv12 = -ax * ay * d, 1.0 - ay * ay * d, ay
    rv20, rv21, rv22 = -ax, -ay, 1.0 - (ax * ax + ay * ay) * d
    b00, b01 = rv00 - p * rv20, rv01 - p * rv21
    b10, b11 = rv10 - q * rv20, rv11 - q * rv21
    dt = _signed_floor(b00 * b11 - b01 * b10, _EPS_DEN)
    i00, i01, i10, i11 = b11 / dt, -b01 / dt, -b10 / dt, b00 / dt
    m00, m01 = i00 * j00 + i01 * j10, i00 * j01 + i01 * j11
    m10, m11 = i10 * j00 + i11 * j10, i10 * j01 + i11 * j11
    s00, s01, s11 = m00 * m00 + m01 * m01, m00 * m10 + m01 * m11, m10 * m10 + m11 * m11
    # the discriminant is ~0 face on: a tiny floor, or it biases gamma (and so the view angle)
    gamma2 = 0.5 * (s00 + s11 + _safe_sqrt((s00 - s11) ** 2 + 4.0 * s01 * s01, _EPS_TINY_SQ))
    gamma = _safe_sqrt(gamma2, _EPS_UNIT_SQ)  # largest singular value of M
    t00, t01, t10, t11 = m00 / gamma, m01 / gamma, m10 / gamma, m11 / gamma
    c0 = _safe_sqrt(1.0 - t00 * t00 - t10 * t10)
    c1 = _safe_sqrt(1.0 - t01 * t01 - t11 * t11)
    c1 = torch.where(-(t00 * t01 + t10 * t11) < 0, -c1, c1)
    rv = torch.stack(
        [torch.stack([rv00, rv01, rv02], -1), torch.stack([rv10, rv11, rv12], -1),
         torch.stack([rv20, rv21, rv22], -1)], dim=1)
    out = []
    for sgn in (1.0, -1.0):
        col0 = torch.stack([t00, t10, sgn * c0], -1)
        col1 = torch.stack([t01, t11, sgn * c1], -1)
        out.append(torch.matmul(rv, torch.stack([col0, col1, _cross(col0, col1)], dim=-1)))
    return out[0], out[1]


def _translation_ls(rot: Tensor, obj: Tensor, uv: Tensor) -> Tensor:
    """Least-squares translation ``(B, 3)`` given the rotation ``(B, 3, 3)``, the marker points
    ``obj`` ``(1|B, 4, 2)`` metres (z = 0) and their normalized images ``uv`` ``(B, 4, 2)``.

    Minimises the algebraic error ``sum_i |(P_i + t)_xy - uv_i (P_i + t)_z|^2`` with
    ``P_i = R (X_i, Y_i, 0)`` (closed-form 3x3 normal equations, eliminated by hand)."""
    pts = obj[..., 0:1] * rot[:, None, :, 0] + obj[..., 1:2] * rot[:, None, :, 1]  # (B, 4, 3)
    u, v = uv[..., 0], uv[..., 1]
    cu = u * pts[..., 2] - pts[..., 0]  # t_x - u t_z = cu
    cv = v * pts[..., 2] - pts[..., 1]  # t_y - v t_z = cv
    mu, mv, mcu, mcv = u.mean(-1), v.mean(-1), cu.mean(-1), cv.mean(-1)
    spread = ((u - mu[:, None]) ** 2 + (v - mv[:, None]) ** 2).mean(-1)
    rhs = -(u * cu + v * cv).mean(-1) + mu * mcu + mv * mcv
    tz = rhs / torch.clamp(spread, min=_EPS_COND_SQ)
    return torch.stack([mcu + mu * tz, mcv + mv * tz, tz], dim=-1)


def _reprojection_sq_error(rot: Tensor, t: Tensor, obj: Tensor, uv: Tensor) -> Tensor:
    """Sum of squared reprojection errors (normalized coords) of the 4 corners, ``(B,)``."""
    pts = obj[..., 0:1] * rot[:, None, :, 0] + obj[..., 1:2] * rot[:, None, :, 1] + t[:, None, :]
    z = _signed_floor(pts[..., 2:3], _EPS_DEN)
    return ((pts[..., 0:2] / z - uv) ** 2).sum(dim=(1, 2))


def _marker_points(width: Tensor, height: Tensor) -> Tensor:
    """Marker corners TL, TR, BR, BL in metres, ``(1|B, 4, 2)`` from ``(1|B, 1)`` sizes."""
    x, y = 0.5 * width, 0.5 * height
    return torch.stack([torch.cat([-x, x, x, -x], -1), torch.cat([-y, -y, y, y], -1)], dim=-1)


POSE_METHODS = ("ippe", "homography")


def _ippe_pose(a: Tensor, w: Tensor, h: Tensor, q: Tensor) -> tuple[Tensor, Tensor]:
    """IPPE from the metric homography ``a`` (B, 3, 3): the two rotations fitting its Jacobian at
    the marker centre, each with its least-squares translation; the one that reprojects the
    normalized corners ``q`` (B, 4, 2) better: ``(R (B, 3, 3), t (B, 3))``."""
    obj = _marker_points(w, h)
    rot1, rot2 = _ippe_rotations(*_jacobian_at_centre(a))
    t1, t2 = _translation_ls(rot1, obj, q), _translation_ls(rot2, obj, q)
    first = _reprojection_sq_error(rot1, t1, obj, q) <= _reprojection_sq_error(rot2, t2, obj, q)
    return torch.where(first[:, None, None], rot1, rot2), torch.where(first[:, None], t1, t2)


def pose_from_corners(
    corners: Tensor,
    intrinsics: Tensor,
    width_m: float | Tensor,
    height_m: float | Tensor,
    *,
    method: str = "ippe",
    lambda_mode: str = _DEFAULT_LAMBDA,
) -> dict[str, Tensor]:
    """Closed-form marker pose from its four corners, via the plane's homography.

    ``corners``: ``(B, 4, 2)`` px (TL, TR, BR, BL); ``intrinsics``: ``(B, 4)`` or ``(1, 4)``;
    ``width_m`` / ``height_m``: marker size (floats, 0-d or ``(B,)`` tensors).

    ``A = [a1 a2 a3]`` is the homography from centred marker metres to normalized image
    coordinates (division-free Heckbert form, scaled to unit Frobenius norm), ``A ~ lambda
    [r1 r2 t]``.

    * ``method="ippe"`` (default): Collins & Bartoli's IPPE in closed form, as OpenCV's
      ``SOLVEPNP_IPPE``: the two rotations that fit the homography's Jacobian at the marker
      centre, each with its least-squares translation; the one with the lower reprojection
      error of the four corners is kept (a ``torch.where``, so the output is piecewise
      smooth). About 7x lower range error than ``"homography"`` under corner noise.
    * ``method="homography"``: plain decomposition; the sign makes ``t_z > 0``,
      ``r1, r2`` are re-orthonormalised by a symmetric Gram-Schmidt, ``r3 = r1 x r2`` and
      ``t = a3 / lambda`` with ``lambda`` from ``lambda_mode`` (see ``LAMBDA_MODES``; default
      ``"area"`` = ``sqrt(|a1 x a2|)``, which gave the lowest RMS range error under corner
      noise, ahead of the geometric and arithmetic means). Smooth everywhere.

    Returns a dict of tensors: ``R`` (B, 3, 3) marker to camera, ``t`` (B, 3) metres,
    ``range`` (B,) = |t|, ``depth`` (B,) = t_z, ``view_angle_deg``, ``tilt_deg``, ``pan_deg``
    (B,), ``normal`` (B, 3) = R[:, :, 2], and ``scale_ratio`` (B,) = |a1| / |a2| of the metric
    homography (= |h1| / |h2| * H / W of the unit-square one; 1 for a consistent rectangle).
    """
    check_corners_intrinsics(corners, intrinsics)
    if method not in POSE_METHODS:
        raise ValueError(f"method must be one of {POSE_METHODS}, got {method!r}")
    q = normalize_corners(corners, intrinsics)
    w = _size_column(width_m, "width_m", q)
    h = _size_column(height_m, "height_m", q)
    a = _square_to_rect_columns(_homogeneous_square_to_quad(q), w, h)
    a = a / _safe_sqrt((a * a).sum(dim=(1, 2)), _EPS_UNIT_SQ).reshape(-1, 1, 1)
    w22 = a[:, 2:3, 2:3]
    a = a * torch.where(w22 >= 0, torch.ones_like(w22), -torch.ones_like(w22))
    a1, a2, a3 = a[:, :, 0], a[:, :, 1], a[:, :, 2]
    if method == "ippe":
        rot, t = _ippe_pose(a, w, h, q)
        r3 = rot[:, :, 2]
    else:
        r1, r2 = _orthonormal_pair(a1, a2)
        r3 = _normalize(_cross(r1, r2))
        t = a3 / _lambda(a1, a2, r1, r2, lambda_mode).unsqueeze(-1)
        rot = torch.stack([r1, r2, r3], dim=-1)
    return {"R": rot, "t": t, "range": _norm(t), "depth": t[:, 2], **_view_angles(r3, t), "normal": r3,
            "scale_ratio": _norm(a1) / _norm(a2)}


def _view_angles(r3: Tensor, t: Tensor) -> dict[str, Tensor]:
    """``view_angle_deg`` (between the marker's normal ``r3`` (B, 3) and the line of sight
    ``t`` (B, 3)), ``tilt_deg`` and ``pan_deg`` of the normal, each (B,)."""
    nx, ny, nz = r3[:, 0], r3[:, 1], r3[:, 2]
    view = _safe_atan2(_norm(_cross(r3, t)), torch.abs((r3 * t).sum(-1)))
    tilt = _safe_atan2(-ny, nz)
    pan = _safe_atan2(nx, _safe_sqrt(ny * ny + nz * nz, _EPS_UNIT_SQ))
    return {"view_angle_deg": view * _RAD2DEG, "tilt_deg": tilt * _RAD2DEG, "pan_deg": pan * _RAD2DEG}


def area_range(
    corners: Tensor, intrinsics: Tensor, width_m: float | Tensor, height_m: float | Tensor
) -> Tensor:
    """Face-on range from area, ``sqrt(W * H / shoelace_area(normalized corners))``, ``(B,)``.

    Exact for a face-on marker on the optical axis; otherwise a feature, not a range. A
    zero-area quad gives a huge but finite value (area floored at 1e-24).
    """
    q = normalize_corners(corners, intrinsics)
    w = _size_column(width_m, "width_m", q)[:, 0]
    h = _size_column(height_m, "height_m", q)[:, 0]
    return torch.sqrt(w * h / torch.clamp(shoelace_area(q), min=_EPS_SQ))


class MarkerGeometry(nn.Module):
    """Thin module around :func:`pose_from_corners` for a marker of fixed size.

    ``forward(corners (B, 4, 2) px, intrinsics (B, 4)) -> dict`` (see ``pose_from_corners``;
    ``method`` is passed on).
    The size is kept in 0-d float64 buffers ``width_m`` / ``height_m`` (so ``.to()`` and ONNX
    export carry it); they are cast to the corners' dtype in ``forward``.
    """

    width_m: Tensor
    height_m: Tensor

    def __init__(self, width_m: float, height_m: float, *, method: str = "ippe") -> None:
        super().__init__()
        if method not in POSE_METHODS:
            raise ValueError(f"method must be one of {POSE_METHODS}, got {method!r}")
        self.method = method
        like = torch.zeros(1, 1, dtype=torch.float64)  # float64 keeps the size exact
        w = _size_column(width_m, "width_m", like)
        h = _size_column(height_m, "height_m", like)
        self.register_buffer("width_m", w.reshape(()))
        self.register_buffer("height_m", h.reshape(()))

    def forward(self, corners: Tensor, intrinsics: Tensor) -> dict[str, Tensor]:
        return pose_from_corners(corners, intrinsics, self.width_m, self.height_m, method=self.method)

    def extra_repr(self) -> str:
        return f"width_m={float(self.width_m):g}, height_m={float(self.height_m):g}, method={self.method!r}"
