"""Pinhole camera conventions (see docs/conventions: square pixels, origin at pixel centre).

Intrinsics are always the 4-vector ``(fx, fy, cx, cy)`` in pixels.
"""
from __future__ import annotations

import math

import numpy as np

from .errors import InputError


def check_hfov(hfov_deg: float, name: str = "--hfov") -> float:
    """Validate a horizontal angle of view in degrees (1-179)."""
    try:
        value = float(hfov_deg)
    except (TypeError, ValueError):
        raise InputError(f"{name}: {hfov_deg!r} is not a number of degrees") from None
    if not math.isfinite(value) or not 1.0 <= value <= 179.0:
        raise InputError(f"{name}: {hfov_deg!r} is outside 1-179 degrees")
    return value


def focal_from_hfov(hfov_deg: float, width: int) -> float:
    """fx = fy = (width / 2) / tan(hfov / 2)."""
    hfov = check_hfov(hfov_deg)
    return (width / 2.0) / math.tan(math.radians(hfov) / 2.0)


def hfov_from_focal(fx: float, width: int) -> float:
    return math.degrees(2.0 * math.atan((width / 2.0) / fx))


def intrinsics_from_hfov(hfov_deg: float, width: int, height: int) -> np.ndarray:
    """``(fx, fy, cx, cy)`` for a camera of horizontal angle of view ``hfov_deg``.

    The principal point is the image centre, ``((width - 1) / 2, (height - 1) / 2)``, in
    pixel coordinates whose origin is the centre of the top-left pixel.
    """
    check_image_size(width, height)
    f = focal_from_hfov(hfov_deg, width)
    return np.array([f, f, (width - 1) / 2.0, (height - 1) / 2.0], dtype=np.float64)


def scale_intrinsics(intr: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]) -> np.ndarray:
    """Intrinsics of the same camera after resizing its images from ``from_size`` to ``to_size`` (W, H)."""
    sx = to_size[0] / from_size[0]
    sy = to_size[1] / from_size[1]
    fx, fy, cx, cy = (float(v) for v in intr)
    return np.array([fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5])


def K_matrix(intr) -> np.ndarray:
    fx, fy, cx, cy = (float(v) for v in intr)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def check_image_size(width, height) -> tuple[int, int]:
    if int(width) < 8 or int(height) < 8:
        raise InputError(f"image size {width}x{height} is too small (at least 8x8)")
    return int(width), int(height)


def parse_image_size(text: str) -> tuple[int, int]:
    """Parse ``"640x480"``."""
    parts = str(text).lower().split("x")
    if len(parts) != 2:
        raise InputError(f"--image-size: {text!r} is not WIDTHxHEIGHT, e.g. 640x480")
    try:
        w, h = int(parts[0]), int(parts[1])
    except ValueError:
        raise InputError(f"--image-size: {text!r} is not WIDTHxHEIGHT, e.g. 640x480") from None
    if not (8 <= w <= 16384 and 8 <= h <= 16384):
        raise InputError(f"--image-size: {text!r} must be between 8x8 and 16384x16384")
    return w, h


def check_positive(value, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name}: {value!r} is not a number") from None
    if not math.isfinite(v) or v <= 0:
        raise InputError(f"{name}: {value!r} must be a positive number")
    return v
