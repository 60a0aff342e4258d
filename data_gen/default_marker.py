"""Regenerate the bundled default marker, a photo-like landscape picture (0.40 m x 0.30 m).

``python -m markerdepth.data_gen.default_marker OUT.png`` writes the same image that ships
as ``markerdepth/assets/default_marker.png`` (deterministic: fixed seed).
"""
from __future__ import annotations

import sys

import cv2
import numpy as np

WIDTH_M, HEIGHT_M = 0.40, 0.30


def make_default_marker(width: int = 480, height: int = 360, seed: int = 2016) -> np.ndarray:
    """A textured, asymmetric landscape "photograph", BGR uint8 ``(height, width, 3)``."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    img = np.zeros((height, width, 3), np.float32)
    # sky gradient
    t = yy / height
    img[..., 0] = 235 - 80 * t
    img[..., 1] = 190 - 60 * t
    img[..., 2] = 120 - 40 * t
    # clouds: multi-octave noise
    noise = np.zeros((height, width), np.float32)
    for octave in range(5):
        s = 2 ** (octave + 2)
        small = rng.random((s * height // width + 2, s + 2)).astype(np.float32)
        noise += cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC) / (octave + 1)
    noise = (noise - noise.min()) / (noise.max() - noise.min())
    img += (np.clip(noise - 0.45, 0, 1) * 200)[..., None] * (t < 0.6)[..., None]
    # sun
    cv2.circle(img, (int(0.78 * width), int(0.18 * height)), int(0.07 * width), (120, 230, 255), -1, cv2.LINE_AA)
    # mountain ridges, far to near
    for k, (base, amp, col) in enumerate([(0.45, 0.12, (150, 130, 110)), (0.58, 0.10, (90, 110, 80)), (0.72, 0.06, (40, 90, 50))]):
        xs = np.linspace(0, width, 40)
        ridge = base * height - amp * height * (0.6 * np.sin(xs / width * (3 + 2 * k) + k) + 0.4 * rng.random(40))
        pts = np.concatenate([np.stack([xs, ridge], 1), [[width, height], [0, height]]]).astype(np.int32)
        layer = np.zeros_like(img)
        cv2.fillPoly(layer, [pts], col, cv2.LINE_AA)
        mask = np.zeros((height, width), np.uint8)
        cv2.fillPoly(mask, [pts], 255, cv2.LINE_AA)
        tex = (noise * 140 - 70)[..., None] * (0.5 + 0.5 * k)
        m = (mask.astype(np.float32) / 255)[..., None]
        img = img * (1 - m) + (layer + tex) * m
    # trees and rocks in the foreground
    for _ in range(70):
        x = int(rng.uniform(0, width))
        y = int(rng.uniform(0.72, 0.98) * height)
        h = int(rng.uniform(0.05, 0.16) * height)
        col = tuple(float(v) for v in rng.uniform([10, 50, 10], [60, 120, 60]))
        pts = np.array([[x, y - h], [x - h // 3, y], [x + h // 3, y]], np.int32)
        cv2.fillPoly(img, [pts], col, cv2.LINE_AA)
        cv2.line(img, (x, y), (x, y + h // 5), (30, 50, 70), 2, cv2.LINE_AA)
    for _ in range(45):
        c = (int(rng.uniform(0, width)), int(rng.uniform(0.85, 1.0) * height))
        cv2.ellipse(img, c, (int(rng.uniform(6, 18)), int(rng.uniform(3, 8))), float(rng.uniform(0, 180)), 0, 360,
                    tuple(float(v) for v in rng.uniform(60, 140, 3)), -1, cv2.LINE_AA)
    # a house with windows: strong, asymmetric corners
    x0, y0 = int(0.12 * width), int(0.60 * height)
    cv2.rectangle(img, (x0, y0), (x0 + 70, y0 + 50), (60, 70, 170), -1)
    cv2.fillPoly(img, [np.array([[x0 - 8, y0], [x0 + 35, y0 - 30], [x0 + 78, y0]], np.int32)], (40, 40, 90), cv2.LINE_AA)
    for wx in (x0 + 8, x0 + 42):
        cv2.rectangle(img, (wx, y0 + 12), (wx + 18, y0 + 28), (180, 230, 240), -1)
        cv2.line(img, (wx + 9, y0 + 12), (wx + 9, y0 + 28), (40, 40, 40), 1)
    img += rng.normal(0, 4, img.shape).astype(np.float32)  # film grain
    img = np.clip(img, 0, 255).astype(np.uint8)
    cv2.putText(img, "markerdepth", (int(0.55 * width), int(0.93 * height)), cv2.FONT_HERSHEY_DUPLEX, 0.8, (240, 240, 240), 2, cv2.LINE_AA)
    cv2.rectangle(img, (0, 0), (width - 1, height - 1), (30, 30, 30), 3)  # thin dark border like a print
    return img


if __name__ == "__main__":  # pragma: no cover
    out = sys.argv[1] if len(sys.argv) > 1 else "default_marker.png"
    cv2.imwrite(out, make_default_marker())
