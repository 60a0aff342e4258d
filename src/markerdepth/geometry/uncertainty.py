"""Range uncertainty from the corners' own uncertainty (torch-free).

The range model's sigma says how well range follows from corners of this shape and size; the
refiner's corner covariance (``RefineResult.corner_cov``) says how well this frame fixes the
corners (plain template, blur, an occluder over a corner). The range's variance from the
corners is ``J C J^T``, with ``J = d range / d corners`` taken by central differences through the
range estimator itself: the runtime's ONNX model, or the torch model while training, so both
give the same figure. The two parts add in quadrature.
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError

STEP_PX = 0.5  # central-difference step of the corners, px
N_PERTURBED = 17  # rows per quad: the quad, then each of its 8 coordinates moved by +step, then by -step
# (central differences: the range of a steeply seen or near marker curves within a pixel; forward
# differences of 0.25 px were up to 20 % off on a held-out scene, of 1 px as much on another)


def perturbed_corners(corners, step: float = STEP_PX) -> np.ndarray:
    """``corners (N, 4, 2)`` px -> ``(N, 17, 4, 2)``: each quad, then it with one of its 8
    coordinates (x0, y0, x1, ..., y3) moved by ``+step`` px (rows 1-8), then by ``-step`` (9-16)."""
    c = np.asarray(corners, np.float64)
    if c.ndim != 3 or c.shape[1:] != (4, 2):
        raise InputError(f"corners: expected shape (N, 4, 2), got {tuple(c.shape)}")
    out = np.repeat(c[:, None], N_PERTURBED, axis=1)
    flat = out.reshape(len(c), N_PERTURBED, 8)
    flat[:, np.arange(1, 9), np.arange(8)] += step
    flat[:, np.arange(9, 17), np.arange(8)] -= step
    return out


def propagated_variance(values, corner_cov, step: float = STEP_PX) -> np.ndarray:
    """Variance ``(N,)`` of a quantity from its ``values (N, 17)`` at :func:`perturbed_corners`
    and the corners' covariance ``corner_cov (N, 8, 8)`` (px^2; zeros where unknown)."""
    v = np.asarray(values, np.float64)
    cov = np.asarray(corner_cov, np.float64)
    if v.ndim != 2 or v.shape[1] != N_PERTURBED:
        raise InputError(f"values: expected shape (N, {N_PERTURBED}), got {tuple(v.shape)}")
    if cov.shape != (len(v), 8, 8):
        raise InputError(f"corner_cov: expected shape ({len(v)}, 8, 8), got {tuple(cov.shape)}")
    J = (v[:, 1:9] - v[:, 9:17]) / (2.0 * step)
    return np.maximum(np.einsum("ni,nij,nj->n", J, cov, J), 0.0)


def sigma_coverage(est, true, sigma) -> dict:
    """How well 1-sigma figures ``sigma (N,)`` describe the errors of estimates ``est (N,)``
    against ``true (N,)``: the shares within 1, 2 and 3 sigma (ideal 0.683, 0.954, 0.997), how
    many lie beyond 5 sigma, and the median sigma relative to the estimate."""
    est, true, sigma = (np.asarray(a, np.float64) for a in (est, true, sigma))
    if not len(est):
        return {"n": 0}
    z = np.abs(est - true) / np.maximum(sigma, 1e-12)
    return {"n": int(len(z)), "within_1_sigma": float(np.mean(z <= 1)), "within_2_sigma": float(np.mean(z <= 2)),
            "within_3_sigma": float(np.mean(z <= 3)), "beyond_5_sigma": int(np.sum(z > 5)),
            "median_sigma_rel": float(np.median(sigma / est))}


def corner_sigmas(corner_cov) -> np.ndarray:
    """Per-corner 1-sigma position error ``(..., 4)`` px (root of the trace of each corner's
    2 x 2 block) from ``corner_cov (..., 8, 8)``."""
    cov = np.asarray(corner_cov, np.float64)
    d = np.diagonal(cov, axis1=-2, axis2=-1).reshape(*cov.shape[:-2], 4, 2)
    return np.sqrt(np.maximum(d.sum(-1), 0.0))
