"""Blur kernels shared by the renderer (``markerdepth.data_gen``) and the sub-pixel refiner
(``markerdepth.detect.refine``). NumPy only."""
from __future__ import annotations

import math

import numpy as np


def motion_kernel(length: float, angle_deg: float, margin: int = 0) -> np.ndarray:
    """Normalised linear motion-blur kernel ``(k, k)`` float32: a centred streak ``length`` px
    long at ``angle_deg`` (0 = horizontal), splatted bilinearly from dense samples so sub-pixel
    lengths and any angle are honoured. ``k`` is the odd size covering the streak plus
    ``margin`` px each side; weight that would fall outside is dropped before normalising."""
    k = (math.ceil(length) | 1) + 2 * margin
    c = (k - 1) / 2.0
    a = math.radians(angle_deg)
    s = np.linspace(-length / 2.0, length / 2.0, max(16, int(8 * length)))
    x, y = c + s * math.cos(a), c + s * math.sin(a)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    ker = np.zeros((k + 2, k + 2), np.float64)  # one spare pixel each side, trimmed below
    for dx, dy, wgt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(ker, (np.clip(y0 + dy + 1, 0, k + 1), np.clip(x0 + dx + 1, 0, k + 1)), wgt)
    ker = ker[1:k + 1, 1:k + 1]
    return (ker / ker.sum()).astype(np.float32)
