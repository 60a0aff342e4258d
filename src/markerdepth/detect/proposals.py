"""Turn the proposer network's output into candidate quadrilaterals (torch-free).

The network (``markerdepth.models.proposer``) sees the frame resized to a working size; its
output ``(12, h, w)`` is a centre heatmap (channel 0, probabilities here), the centre's offset
from each cell, the marker's log size and its shape (see ``decode_proposals``).
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from ..contract import N_OUT, PATCH, PATCH_INNER, STRIDE, WORK_PIXELS
from ..errors import InputError

MIN_FRAME_SIDE = 32  # the smallest frame side the learned detector takes (its working frame)


def working_size(width: int, height: int, stride: int = STRIDE, pixels: int = WORK_PIXELS) -> tuple[int, int, float, float]:
    """``(w, h, sx, sy)``: the working frame for a ``width`` x ``height`` frame, about ``pixels``
    pixels, the aspect kept, each side a multiple of ``stride``; ``sx, sy`` = working / original."""
    if width < MIN_FRAME_SIDE or height < MIN_FRAME_SIDE:
        raise InputError(f"frame {width}x{height} is too small for the detector "
                         f"(at least {MIN_FRAME_SIDE} x {MIN_FRAME_SIDE} px)")
    s = math.sqrt(pixels / float(width * height))
    w = max(stride * 2, int(round(width * s / stride)) * stride)
    h = max(stride * 2, int(round(height * s / stride)) * stride)
    return w, h, w / width, h / height


def decode_proposals(out: np.ndarray, stride: int, size_norm: float, min_score: float = 0.05,
                     max_candidates: int = 3) -> list[tuple[float, np.ndarray]]:
    """Peaks of the proposer's heatmap as ``[(score, corners (4, 2) working px), ...]``, best first.

    out: ``(12, h, w)``: heat probabilities (channel 0), centre offset in cells (1-2),
    ``log(size / size_norm)`` (3), shape ``(corner - centre) / size`` (4-11). A peak is a cell not
    below any of its 8 neighbours with ``score >= min_score``; its corners are the heat-weighted
    mean of those its 3 x 3 neighbourhood predicts.
    """
    out = np.asarray(out, np.float32)
    if out.ndim != 3 or out.shape[0] != N_OUT:
        raise InputError(f"proposer output: expected ({N_OUT}, h, w), got {out.shape}")
    heat = out[0]
    h, w = heat.shape
    peaks = (heat >= cv2.dilate(heat, np.ones((3, 3), np.uint8))) & (heat >= min_score)
    ys, xs = np.nonzero(peaks)
    if len(ys) == 0:
        return []
    order = np.argsort(-heat[ys, xs])[:max_candidates]
    res = []
    for k in order:
        i, j = int(ys[k]), int(xs[k])
        i0, i1, j0, j1 = max(0, i - 1), min(h, i + 2), max(0, j - 1), min(w, j + 2)
        wgt = heat[i0:i1, j0:j1].reshape(-1)
        gy, gx = np.mgrid[i0:i1, j0:j1]
        reg = out[1:, i0:i1, j0:j1].reshape(N_OUT - 1, -1)
        cx = (gx.reshape(-1) + reg[0]) * stride + (stride - 1) / 2.0
        cy = (gy.reshape(-1) + reg[1]) * stride + (stride - 1) / 2.0
        size = size_norm * np.exp(np.clip(reg[2], -8.0, 8.0))
        corners = np.empty((4, 2, len(wgt)), np.float64)
        corners[:, 0] = cx + size * reg[3::2]
        corners[:, 1] = cy + size * reg[4::2]
        corners = (align_labelling(corners, int(np.argmax(wgt))) * wgt).sum(-1) / float(wgt.sum())
        res.append((float(heat[i, j]), corners))
    return res


_TURNS = (np.arange(4)[None] + np.arange(4)[:, None]) % 4  # row k: the corners relabelled from corner k
_TURNS.flags.writeable = False


def align_labelling(corners: np.ndarray, ref: int) -> np.ndarray:
    """``corners (4, 2, n)``: n predictions of one quad, each relabelled by the cyclic shift of its
    corners nearest to prediction ``ref`` (networks trained at any roll may label the same
    outline from another corner in neighbouring cells). A new array."""
    r = corners[:, :, ref]
    shifts = corners[_TURNS]  # (4, 4, 2, n): shift k is np.roll(corners, -k, axis=0)
    d = ((shifts - r[None, :, :, None]) ** 2).sum((1, 2))  # (4, n)
    best = np.argmin(d, axis=0)
    return shifts[best, :, :, np.arange(corners.shape[2])].transpose(1, 2, 0)


def to_frame_px(corners: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Pixel coordinates in a copy resized by ``(sx, sy)`` (copy / original) -> the original's
    (pixel centres at integers in both); a new float64 array."""
    c = np.asarray(corners, np.float64).copy()
    c[..., 0] = (c[..., 0] + 0.5) / sx - 0.5
    c[..., 1] = (c[..., 1] + 0.5) / sy - 0.5
    return c


def patch_square(patch: int = PATCH, inner: int = PATCH_INNER) -> np.ndarray:
    """``(4, 2)`` the square the current corner estimate maps to in a canonical ``patch`` px
    patch: ``[inner, patch - inner]`` in pixel-edge coordinates."""
    a, b = inner - 0.5, patch - inner - 0.5
    return np.array([[a, a], [b, a], [b, b], [a, b]], np.float64)


def extract_patches(bgr: np.ndarray, corners: np.ndarray, patch: int = PATCH,
                    inner: int = PATCH_INNER) -> tuple[np.ndarray, np.ndarray]:
    """Canonical patches for the patch network: ``bgr`` (H, W, 3) uint8, ``corners`` (N, 4, 2)
    px in that image. Returns ``(patches (N, patch, patch, 3) float32, H (N, 3, 3) patch px ->
    image px)``."""
    c = np.asarray(corners, np.float64).reshape(-1, 4, 2)
    sq = patch_square(patch, inner).astype(np.float32)
    patches = np.empty((len(c), patch, patch, 3), np.float32)
    Hs = np.empty((len(c), 3, 3), np.float64)
    for i, q in enumerate(c):
        H = cv2.getPerspectiveTransform(sq, q.astype(np.float32))
        Hs[i] = H
        patches[i] = cv2.warpPerspective(bgr, H, (patch, patch), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                         borderMode=cv2.BORDER_REPLICATE)
    return patches, Hs


def apply_patch_correction(Hs: np.ndarray, delta: np.ndarray, patch: int = PATCH,
                           inner: int = PATCH_INNER) -> np.ndarray:
    """New corners ``(N, 4, 2)`` image px from the patch network's ``delta`` ``(N, 8)``."""
    pts = patch_square(patch, inner)[None] + np.asarray(delta, np.float64).reshape(-1, 4, 2)
    p = np.concatenate([pts, np.ones((*pts.shape[:2], 1))], axis=2) @ np.transpose(Hs, (0, 2, 1))
    return p[..., :2] / p[..., 2:3]
