"""Test helpers: tiny real data made on the fly (no renderer needed)."""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from markerdepth.geometry.camera import intrinsics_from_hfov
from markerdepth.geometry.planar import marker_object_points, project_points, rotation_from_angles

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
DEFAULT_MARKER = REPO / "src" / "markerdepth" / "assets" / "default_marker.png"
W_M, H_M = 0.40, 0.30


def default_template() -> np.ndarray:
    return cv2.imread(str(DEFAULT_MARKER), cv2.IMREAD_COLOR)


def warp_scene(template: np.ndarray, R, t, intr, size=(640, 480), seed=0, noise=2.0, jpeg=90, width_m=W_M,
               height_m=H_M) -> tuple[np.ndarray, np.ndarray]:
    """A simple scene: ``template`` warped by the pose onto a blurred-noise background.
    Returns (BGR image, true corners (4, 2))."""
    rng = np.random.default_rng(seed)
    th, tw = template.shape[:2]
    c = project_points(marker_object_points(width_m, height_m), R, t, intr)
    src = np.array([[-0.5, -0.5], [tw - 0.5, -0.5], [tw - 0.5, th - 0.5], [-0.5, th - 0.5]], np.float32)
    Hh = cv2.getPerspectiveTransform(src, c.astype(np.float32))
    bg = cv2.GaussianBlur((rng.random((size[1], size[0], 3)) * 255).astype(np.uint8), (0, 0), 3)
    img = cv2.warpPerspective(template, Hh, size, dst=bg, borderMode=cv2.BORDER_TRANSPARENT)
    img = np.clip(img + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)
    ok, enc = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, jpeg])
    return cv2.imdecode(enc, cv2.IMREAD_COLOR), c


def random_pose(rng, r_lo=0.6, r_hi=3.0, max_angle=35.0, max_roll=20.0):
    z = math.exp(rng.uniform(math.log(r_lo), math.log(r_hi)))
    R = rotation_from_angles(rng.uniform(-max_angle, max_angle), rng.uniform(-max_angle, max_angle),
                             rng.uniform(-max_roll, max_roll))
    t = np.array([rng.uniform(-0.15, 0.15) * z, rng.uniform(-0.1, 0.1) * z, z])
    return R, t


def camera(hfov=62.0, size=(640, 480)):
    return intrinsics_from_hfov(hfov, *size)
