"""Warping flat pictures into a scene and compositing them (kornia ``warp_perspective``).

Pixel convention (the project's): integer coordinates are pixel centres, origin at the centre
of the top-left pixel. A picture of ``w x h`` pixels has its physical outline at
``(-0.5, -0.5) .. (w - 0.5, h - 0.5)`` (see :func:`outline`), and
``kornia.geometry.transform.warp_perspective(..., align_corners=True)`` follows the same
convention (checked in ``tests/test_render.py``).

The canvas is BGR float32 ``(H, W, 3)`` in [0, 1]. Warps are done only over the bounding box
of the destination quad, and the alpha mask is a separately warped all-ones image whose
resolution matches the quad's size in the image, so every edge is an antialiased ramp about one
image pixel wide centred on the true outline (coverage integrates to the quad's exact area).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from kornia.geometry.transform import warp_perspective

from markerdepth.geometry.planar import (homography_4pt as homography_from_points, picture_outline as outline,
                                         side_lengths)


def to_tensor(img_u8: np.ndarray) -> torch.Tensor:
    """BGR uint8 ``(h, w, 3)`` to float32 ``(1, 3, h, w)`` in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(img_u8)).permute(2, 0, 1).unsqueeze(0).float().div_(255.0)


@dataclass
class Patch:
    """A warped picture in image coordinates: ``color (bh, bw, 3)``, ``alpha (bh, bw)`` at ``(x0, y0)``."""

    color: np.ndarray
    alpha: np.ndarray
    x0: int
    y0: int

    @property
    def box(self) -> tuple[slice, slice]:
        bh, bw = self.alpha.shape
        return slice(self.y0, self.y0 + bh), slice(self.x0, self.x0 + bw)


def quad_box(quad: np.ndarray, width: int, height: int) -> tuple[int, int, int, int] | None:
    """Integer bounding box ``(x0, y0, x1, y1)`` (exclusive end) of a quad, clipped to the image."""
    x0 = max(int(math.floor(quad[:, 0].min())) - 1, 0)
    y0 = max(int(math.floor(quad[:, 1].min())) - 1, 0)
    x1 = min(int(math.ceil(quad[:, 0].max())) + 2, width)
    y1 = min(int(math.ceil(quad[:, 1].max())) + 2, height)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def _edge_sizes(quad: np.ndarray) -> tuple[float, float]:
    """Longest horizontal-ish and vertical-ish edge of a TL TR BR BL quad, px."""
    e = side_lengths(np.asarray(quad))
    return max(e[0], e[2]), max(e[1], e[3])


def _local_frame(quad: np.ndarray, width: int, height: int):
    """``(box, shift)``: the quad's clipped bounding box and the translation to its top-left,
    or None when the quad misses the image."""
    box = quad_box(quad, width, height)
    if box is None:
        return None
    return box, np.array([[1.0, 0.0, -box[0]], [0.0, 1.0, -box[1]], [0.0, 0.0, 1.0]])


def _alpha_source(quad: np.ndarray, shift: np.ndarray) -> tuple[np.ndarray, int, int]:
    """Homography and size ``(m, w, h)`` of the all-ones mask warped onto ``quad`` for its alpha:
    sampled at about the quad's on-screen resolution (2..4096 px a side)."""
    pw, ph = _edge_sizes(quad)
    mw, mh = int(min(max(math.ceil(pw), 2), 4096)), int(min(max(math.ceil(ph), 2), 4096))
    return shift @ homography_from_points(outline(mw, mh), quad), mw, mh


def warp_to_quad(src: torch.Tensor | None, quad: np.ndarray, width: int, height: int,
                 color: tuple[float, float, float] | None = None, supersample: int = 1) -> Patch | None:
    """Warp picture ``src`` ``(1, 3, h, w)`` so its outline lands on ``quad`` ``(4, 2)`` px (kornia).

    Used for the marker (and its frame): exact to the project's pixel convention.
    ``src=None`` with ``color`` paints a flat colour instead. Returns ``None`` when the quad
    misses the ``width x height`` image. ``supersample`` ``s > 1``: drawn on an ``s`` times finer
    grid and area-averaged (each image pixel the mean of its ``s x s`` samples, as a camera's
    pixel integrates the light over its area) instead of one bilinear sample per pixel, whose
    error depends on the quad's sub-pixel phase (:func:`supersampled`).
    """
    quad = np.asarray(quad, np.float64).reshape(4, 2)
    if supersample > 1:
        return supersampled(lambda q, w, h: warp_to_quad(src, q, w, h, color), quad, width, height, supersample)
    local = _local_frame(quad, width, height)
    if local is None:
        return None
    (x0, y0, x1, y1), shift = local
    dsize = (y1 - y0, x1 - x0)
    if src is not None:
        hs, ws = src.shape[-2:]
        m = shift @ homography_from_points(outline(ws, hs), quad)
        col = warp_perspective(src, torch.from_numpy(m).float().unsqueeze(0), dsize, mode="bilinear",
                               padding_mode="border", align_corners=True)[0].permute(1, 2, 0).numpy()
    else:
        col = np.broadcast_to(np.asarray(color, np.float32), dsize + (3,))
    mm, mw, mh = _alpha_source(quad, shift)
    ones = torch.ones((1, 1, mh, mw))
    alpha = warp_perspective(ones, torch.from_numpy(mm).float().unsqueeze(0), dsize, mode="bilinear",
                             padding_mode="zeros", align_corners=True)[0, 0].numpy()
    return Patch(col, alpha, x0, y0)


def supersampled(draw, quad: np.ndarray, width: int, height: int, s: int) -> Patch | None:
    """``draw(quad, width, height) -> Patch`` run on an ``s`` times finer grid (pixel ``i`` of the
    image covers fine pixels ``s i .. s i + s - 1``: fine coordinate ``(x + 0.5) s - 0.5``), its
    colour and alpha area-averaged back to image pixels (the colour weighted by the alpha, so
    that each image pixel holds the mean light of its covered part). None when it misses."""
    local = _local_frame(quad, width, height)
    if local is None:
        return None
    (x0, y0, x1, y1), _ = local
    fine = (quad - [x0, y0] + 0.5) * s - 0.5
    p = draw(fine, (x1 - x0) * s, (y1 - y0) * s)
    if p is None:
        return None
    bh, bw = (y1 - y0) * s, (x1 - x0) * s
    col = np.zeros((bh, bw, 3), np.float32)
    alpha = np.zeros((bh, bw), np.float32)
    ys, xs = p.box
    alpha[ys, xs] = p.alpha
    col[ys, xs] = p.color * p.alpha[..., None]
    a = cv2.resize(alpha, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    c = cv2.resize(col, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    c = np.where(a[..., None] > 1e-6, c / np.maximum(a, 1e-6)[..., None], 0.0).astype(np.float32)
    return Patch(c, a, x0, y0)


def warp_to_quad_fast(src_u8: np.ndarray, quad: np.ndarray, width: int, height: int) -> Patch | None:
    """Like :func:`warp_to_quad` for a BGR uint8 picture ``(h, w, 3)``, with ``cv2.warpPerspective``.

    About 5x faster than kornia on one core; used for distractors and occluders, whose exact
    sub-pixel placement does not matter (OpenCV uses the same pixel-centre convention).
    """
    quad = np.asarray(quad, np.float64).reshape(4, 2)
    local = _local_frame(quad, width, height)
    if local is None:
        return None
    (x0, y0, x1, y1), shift = local
    dsize = (x1 - x0, y1 - y0)
    hs, ws = src_u8.shape[:2]
    m = shift @ homography_from_points(outline(ws, hs), quad)
    col = cv2.warpPerspective(src_u8, m, dsize, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    mm, mw, mh = _alpha_source(quad, shift)
    alpha = cv2.warpPerspective(np.ones((mh, mw), np.float32), mm, dsize, flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return Patch(col.astype(np.float32) * np.float32(1 / 255), alpha, x0, y0)


def blend(canvas: np.ndarray, patch: Patch, opacity: float = 1.0) -> None:
    """Alpha-composite ``patch`` over ``canvas`` ``(H, W, 3)`` in place."""
    ys, xs = patch.box
    a = patch.alpha if opacity == 1.0 else patch.alpha * np.float32(opacity)
    region = canvas[ys, xs]
    color = np.ascontiguousarray(patch.color, np.float32)
    region[...] = cv2.blendLinear(color, np.ascontiguousarray(region), a, 1.0 - a)


def drop_shadow(canvas: np.ndarray, patch: Patch, rng: np.random.Generator) -> None:
    """Darken the canvas under a blurred, offset copy of ``patch``'s alpha (a soft shadow)."""
    h, w = canvas.shape[:2]
    size = math.sqrt(float(patch.alpha.sum()) + 1.0)
    blur = rng.uniform(0.02, 0.08) * size + 0.5
    dx, dy = rng.normal(0, 0.04 * size, 2)
    pad = int(math.ceil(3 * blur + abs(dx) + abs(dy))) + 1
    bh, bw = patch.alpha.shape
    big = np.zeros((bh + 2 * pad, bw + 2 * pad), np.float32)
    big[pad:pad + bh, pad:pad + bw] = patch.alpha
    m = np.array([[1, 0, dx], [0, 1, dy]], np.float32)
    big = cv2.warpAffine(big, m, big.shape[::-1], flags=cv2.INTER_LINEAR)
    big = cv2.GaussianBlur(big, (0, 0), blur)
    X0, Y0 = patch.x0 - pad, patch.y0 - pad
    cx0, cy0 = max(X0, 0), max(Y0, 0)
    cx1, cy1 = min(X0 + big.shape[1], w), min(Y0 + big.shape[0], h)
    if cx1 <= cx0 or cy1 <= cy0:
        return
    s = big[cy0 - Y0:cy1 - Y0, cx0 - X0:cx1 - X0] * np.float32(rng.uniform(0.15, 0.5))
    canvas[cy0:cy1, cx0:cx1] *= (1.0 - s)[..., None]


def jitter_quad(rng: np.random.Generator, cx: float, cy: float, w: float, h: float,
                rot_deg: float, persp: float) -> np.ndarray:
    """A ``w x h`` rectangle centred at ``(cx, cy)``, rotated and with corners jittered by up to
    ``persp`` of its size (a random perspective), TL TR BR BL ``(4, 2)``."""
    base = np.array([[-w, -h], [w, -h], [w, h], [-w, h]], np.float64) / 2.0
    base += rng.uniform(-persp, persp, (4, 2)) * np.array([w, h])
    a = math.radians(rot_deg)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    return base @ rot.T + np.array([cx, cy])


def scale_quad(quad: np.ndarray, factor: float) -> np.ndarray:
    """Grow a quad about its centroid by ``factor`` (a frame around a picture)."""
    c = quad.mean(axis=0)
    return c + (quad - c) * factor


def polygon_patch(rng: np.random.Generator, cx: float, cy: float, size: float, width: int, height: int,
                  texture: np.ndarray) -> Patch | None:
    """A random blob (plant, mug, hand...) of about ``size`` px centred at ``(cx, cy)``.

    ``texture`` is a BGR uint8 picture stretched over the blob's box. Antialiased mask.
    """
    n = int(rng.integers(5, 14))
    ang = np.sort(rng.uniform(0, 2 * math.pi, n))
    rad = size / 2 * rng.uniform(0.4, 1.0, n)
    pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1)
    box = quad_box(pts, width, height)
    if box is None:
        return None
    x0, y0, x1, y1 = box
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.fillPoly(mask, [np.round((pts - [x0, y0]) * 16).astype(np.int32)], 255, cv2.LINE_AA, 4)
    col = cv2.resize(texture, (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR).astype(np.float32) / 255.0
    return Patch(col, mask.astype(np.float32) / 255.0, x0, y0)
