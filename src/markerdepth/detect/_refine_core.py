"""Building blocks of :mod:`markerdepth.detect.refine` (NumPy + OpenCV): least squares,
the blur-kernel bank, and the template pyramid levels with their cached appearance
bases and steepest-descent images."""
from __future__ import annotations

import math

import cv2
import numpy as np

from ..geometry.planar import picture_outline
from .kernels import motion_kernel

_CACHE_PER_LEVEL = 40  # prepared (smoothing, kernel) versions kept per pyramid level


def scale_px(sx: float, sy: float) -> np.ndarray:
    """Pixel-centre scaling ``x' = (x + 0.5) * sx - 0.5`` as a ``(3, 3)`` matrix."""
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def edge_distance(quad: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Distance ``(N,)`` of points ``(x, y)`` (each ``(N,)``) inside the convex, clockwise-on-screen
    (y down) ``quad (4, 2)`` to its nearest edge line (negative outside)."""
    d = None
    for k in range(4):
        (ax, ay), (bx, by) = quad[k], quad[(k + 1) % 4]
        ex, ey = float(bx - ax), float(by - ay)
        s = 1.0 / max(math.hypot(ex, ey), 1e-12)
        nx, ny = -ey * s, ex * s  # the inward normal
        dk = x * nx + y * ny - (ax * nx + ay * ny)
        d = dk if d is None else np.minimum(d, dk, out=d)
    return d


def lsq_normal(M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solution (float32) of the normal equations ``M (..., k, k) x = b (..., k)``, slightly
    ridged; a stack of systems is solved at once."""
    M = M.astype(np.float64, order="C")  # a C-ordered copy: its diagonal view below is of M itself
    k = M.shape[-1]
    diag = M.reshape(-1, k * k)[:, ::k + 1]  # a view of each system's diagonal
    diag += 1e-9 * (diag.sum(axis=1, keepdims=True) + 1.0)
    if M.ndim == 2:  # one system (the common case)
        return np.linalg.solve(M, b.astype(np.float64)).astype(np.float32)
    return np.linalg.solve(M, b.astype(np.float64)[..., None])[..., 0].astype(np.float32)


def lsq(A: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Least-squares ``x`` (float32) of ``A (n, k) x = y (n,)`` by the normal equations."""
    return lsq_normal(A.T @ A, A.T @ y)


def two_level(img: np.ndarray, min_mid: float = 0.25) -> bool:
    """Whether a uint8 picture ``(h, w)`` or ``(h, w, C)`` is two-level (a printed tag, a
    chessboard, also resampled: its edges' grey pixels are 3 % of a 150 px tag): fewer than
    ``min_mid`` of its pixels lie more than a tenth of its range away from both of its two most
    common levels (a photograph: most of them). On such a picture a tone curve is not identifiable
    (its square is an affine function of itself, up to the edge pixels), and fitting one makes the
    appearance model, and with it the warp's steps, ill-conditioned."""
    g = img.astype(np.float32)
    g = g.mean(axis=2) if g.ndim == 3 else g
    lo, hi = float(np.percentile(g, 1)), float(np.percentile(g, 99))
    if hi - lo < 1.0:
        return True
    tol = 0.1 * (hi - lo)
    hist, edges = np.histogram(g, bins=16, range=(lo, hi + 1e-3))
    top = np.argsort(-hist)[:2]
    centres = [0.5 * (edges[k] + edges[k + 1]) for k in top]
    mid = np.all([np.abs(g - c) > tol for c in centres], axis=0)
    return float(mid.mean()) < min_mid


def blur_bank() -> list[tuple[str, np.ndarray, float]]:
    """Candidate linear motion-blur kernels ``(name, kernel (k, k) float32, reach px)``,
    template pixels: 4 directions x 3 lengths."""
    out = []
    for length in (3.0, 5.5, 8.5):
        for ang in (0, 45, 90, 135):
            out.append((f"motion{length:g}@{ang}", motion_kernel(length, ang, margin=1), 0.5 * length + 0.5))
    return out


N_AFFINE = 3  # the appearance basis ends with an offset and a linear gradient (x, y)

# Two-level templates (tags, chessboards): the share of the sampled pixels taken where the
# level's picture has an edge. A uniform sample of such a picture is mostly flat cells, which
# say nothing about the geometry and correlate near 1 however the quad is placed; the fit then
# rests on the few edge pixels the sample happens to hold. Measured on the pasted test tag
# refined from its true corners (``test_a_wrong_turn_of_a_tag_is_refused_however_well_it_refines``):
# 0.05-3.3 px off depending on unrelated settings with a uniform sample (chaotic), 0.10-0.12 px
# under all of them with this share (round 19, ``docs/detector.md``).
EDGE_SHARE = 0.75
EDGE_LEVEL = 0.1  # an edge pixel: gradient magnitude (picture smoothed by 1 px) above this share of its maximum


def candidate_order(img: np.ndarray, n: int, edge_share: float = 0.0, seed: int = 12345) -> np.ndarray:
    """Up to ``n`` pixel indices of ``img (h, w[, C])`` (raveled) in a fixed pseudo-random order,
    so that the first ``k`` of any masked subset spread evenly over the picture; with
    ``edge_share`` > 0 that share of every prefix is taken from its edge pixels (while they last;
    the rest from the others, each group in its own random order)."""
    h, w = img.shape[:2]
    perm = np.random.default_rng(seed).permutation(w * h)
    if edge_share <= 0:
        return perm[:n]
    g = img.astype(np.float32)
    g = g.mean(axis=2) if g.ndim == 3 else g
    g = cv2.GaussianBlur(g, (0, 0), 1.0)
    mag = np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1)).ravel()
    is_edge = mag[perm] > EDGE_LEVEL * max(float(mag.max()), 1e-12)
    edge, flat = perm[is_edge], perm[~is_edge]
    m = min(n, w * h)
    # position k of the order holds edge pixel number floor((k + 1) * share) - 1 when that advances
    k = np.arange(m)
    want_edge = np.floor((k + 1) * edge_share) > np.floor(k * edge_share)
    n_edge = np.cumsum(want_edge)
    want_edge &= n_edge <= len(edge)  # edges used up: the rest flat
    n_flat_needed = m - int(want_edge.sum())
    if n_flat_needed > len(flat):  # flat pixels used up: more edges
        extra = np.flatnonzero(~want_edge)[len(flat):]
        want_edge[extra] = True
    out = np.empty(m, perm.dtype)
    out[want_edge] = edge[:int(want_edge.sum())]
    out[~want_edge] = flat[:m - int(want_edge.sum())]
    return out


# Anti-aliasing of the template pyramid (``RefineConfig.level_antialias``; 0 = plain area
# averages, the default): each level below the full template is the template smoothed by a
# Gaussian of that many *level* px (net of the area box's own reach), then area-averaged. A plain
# area average folds the template's fine texture into false low-frequency detail that a camera's
# image of the marker at another scale does not share; on ideally rendered frames 54-62 px wide
# that mismatch biased the fitted keystone by 0.06-0.15 px, its sign set by the picture's content
# (the picture flipped: the sign flipped). ``docs/detector.md``, round 19. The level's template
# smoothing (``Level.prepared``) is reduced by the same amount, so the total blur of a level's
# template stays the one the stages ask for.
def antialiased_level(img: np.ndarray, w: int, h: int, sigma_level: float) -> np.ndarray:
    """``img (H, W[, C])`` (uint8 or float) reduced to ``(h, w[, C])``: smoothed by a Gaussian of
    ``sigma_level`` level px net of the area box (``sigma_level * sqrt(f^2 - 1)`` source px per
    axis, ``f`` the axis' reduction), then area-averaged; float32 on the input's scale."""
    fx, fy = img.shape[1] / float(w), img.shape[0] / float(h)
    sx, sy = (sigma_level * float(np.sqrt(max(f * f - 1.0, 0.0))) for f in (fx, fy))
    img = img.astype(np.float32)
    if sx > 0 or sy > 0:
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=max(sx, 1e-3), sigmaY=max(sy, 1e-3),
                               borderType=cv2.BORDER_REPLICATE)
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


class Level:
    """One template pyramid level: image ``(h, w, C)`` in [0, 1], grids, and cached per-smoothing
    appearance bases and steepest-descent images.

    ``candidates``: up to ``n_candidates`` pixel indices (into the raveled grid) in a fixed
    pseudo-random order, so that the first ``k`` of any masked subset are spread evenly over
    the template (``edge_share`` of them at its edges: :func:`candidate_order`). ``pts``, ``xn``,
    ``yn``, ``border`` and the prepared arrays are per candidate.
    """

    def __init__(self, img: np.ndarray, full_w: int, full_h: int, n_candidates: int, tone: bool = True,
                 blur: float = 0.0, edge_share: float = 0.0):
        self.tone = bool(tone)  # the tone-curve columns (T^2) of the basis; False: zeros (not identifiable)
        self.blur = float(blur)  # Gaussian (level px) already in ``img`` (the pyramid's anti-aliasing)
        img = img.astype(np.float32) * np.float32(1 / 255)
        self.img = img[:, :, None] if img.ndim == 2 else img
        self.h, self.w, self.C = self.img.shape
        self.to_level = scale_px(self.w / full_w, self.h / full_h)  # full-template px -> level px
        ys, xs = np.mgrid[0:self.h, 0:self.w]
        x, y = xs.ravel().astype(np.float64), ys.ravel().astype(np.float64)
        self.pts = np.stack([x, y], 1)
        # normalised coordinates (conditioning of the update): xn = (x - cx) / s
        cx, cy = (self.w - 1) / 2.0, (self.h - 1) / 2.0
        s = max(self.w, self.h) / 2.0
        self.s = s
        self.N = np.array([[1 / s, 0, -cx / s], [0, 1 / s, -cy / s], [0, 0, 1.0]])
        self.N_inv = np.linalg.inv(self.N)
        self.outline = picture_outline(self.w, self.h)  # (4, 2) level px
        self.outline_h = self.N @ np.vstack([self.outline.T, np.ones(4)])  # (3, 4): normalised, homogeneous
        self.outline.flags.writeable = self.outline_h.flags.writeable = False  # shared by every fit
        self.xn = ((x - cx) / s).astype(np.float32)
        self.yn = ((y - cy) / s).astype(np.float32)
        self.border = np.minimum(np.minimum(x + 0.5, self.w - 0.5 - x), np.minimum(y + 0.5, self.h - 0.5 - y))
        cand = candidate_order(self.img, n_candidates, edge_share)  # edge_share: two-level templates
        self.candidates = cand
        # per candidate (in candidate order): coordinates, normalised coordinates, border distance
        self.pts = self.pts[cand]
        self.xn, self.yn, self.border = self.xn[cand], self.yn[cand], self.border[cand]
        self.pts32 = self.pts.astype(np.float32)
        # d(warped point)/d(8 homography parameters) at identity, normalised coords:
        # steepest descent = gx * X1 + gy * X2
        x, y, z, o = self.xn, self.yn, np.zeros_like(self.xn), np.ones_like(self.xn)
        self.X1 = np.stack([x, y, o, z, z, z, -x * x, -x * y], 1).astype(np.float32)
        self.X2 = np.stack([z, z, z, x, y, o, -x * y, -y * y], 1).astype(np.float32)
        self._cache: dict = {}

    def basis(self, T: np.ndarray, idx: np.ndarray, gain_gradient: bool = False) -> np.ndarray:
        """Appearance basis at candidates ``idx``: each channel ``T (n, C)`` and its square (gain,
        tone curve), with ``gain_gradient`` each channel times ``xn`` and times ``yn`` (a gain
        that varies linearly over the marker: light falls off across a surface and multiplies
        its reflectance), then an offset and a linear additive gradient (always the last
        :data:`N_AFFINE` columns). ``(n, 4C + 3)``, or ``(n, 2C + 3)`` without the gain gradient."""
        x, y = self.xn[idx, None], self.yn[idx, None]
        parts = [T, T * T if self.tone else np.zeros_like(T)] + ([T * x, T * y] if gain_gradient else [])
        return np.concatenate(parts + [np.ones((len(idx), 1), np.float32), x, y], 1)

    def prepared(self, sigma: float, kernel_name: str = "", kernel: np.ndarray | None = None):
        """``(T, Gx, Gy)``, each ``(n, C)`` float32 at the candidates: the template blurred by
        ``kernel`` then smoothed to a total of ``sigma`` (quantised to 0.1 px; the level's own
        ``blur`` counts towards it), centred on 0.5, and its gradients w.r.t. the normalised
        coordinates (central differences)."""
        sigma = round(sigma * 10.0) / 10.0
        key = (sigma, kernel_name)
        if key in self._cache:
            self._cache[key] = self._cache.pop(key)  # most recently used last
            return self._cache[key]
        if len(self._cache) >= _CACHE_PER_LEVEL:
            self._cache.pop(next(iter(self._cache)))
        t = self.img
        if kernel is not None:
            t = cv2.filter2D(t, -1, kernel, borderType=cv2.BORDER_REPLICATE)
        extra = float(np.sqrt(max(sigma * sigma - self.blur * self.blur, 0.0)))
        if extra > 0:
            t = cv2.GaussianBlur(t, (0, 0), extra, borderType=cv2.BORDER_REPLICATE)
        t = t.reshape(self.h, self.w, self.C)
        cand = self.candidates
        gx = cv2.Sobel(t, cv2.CV_32F, 1, 0, ksize=1, scale=0.5 * self.s, borderType=cv2.BORDER_REPLICATE)
        gy = cv2.Sobel(t, cv2.CV_32F, 0, 1, ksize=1, scale=0.5 * self.s, borderType=cv2.BORDER_REPLICATE)
        out = tuple(np.ascontiguousarray(a.reshape(-1, self.C)[cand], dtype=np.float32)
                    for a in (t - np.float32(0.5), gx, gy))
        self._cache[key] = out
        return out
