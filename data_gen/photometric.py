"""Camera damage for rendered scenes: lighting, colour cast, vignetting, blur, gamma, sensor
noise and a real JPEG round trip.

Images are BGR float32 ``(H, W, 3)`` in [0, 1] until :func:`apply_photometric` quantises them.
Filtering uses OpenCV: on one CPU core ``cv2.GaussianBlur`` / ``cv2.filter2D`` take about 1 ms
on a 640x480 image where ``kornia.filters`` takes 10-45 ms, and rendering runs per scene on
CPU workers. Sensor noise is a random window (offset, mirror, sign) of a :class:`NoiseBank`
of gaussian samples made once per renderer (drawing 0.9 M fresh normals per scene would cost
3-12 ms); without a bank it is drawn fresh with ``torch.randn``. Either way it is seeded, so
scenes stay reproducible.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import cv2
import numpy as np
import torch

from markerdepth.detect.kernels import motion_kernel


@dataclass
class PhotometricParams:
    """One scene's camera damage (all drawn by :func:`sample_photometric`)."""

    gain: float = 1.0
    gamma: float = 1.0
    cast: tuple[float, float, float] = (1.0, 1.0, 1.0)  # per-channel multipliers (B, G, R)
    vignette: float = 0.0          # brightness loss at the image corners, 0-1
    illumination: float = 0.0      # strength of a smooth light gradient across the scene
    blur_sigma: float = 0.0        # gaussian blur, px (0 = none)
    motion_len: float = 0.0        # motion blur streak length, px (0 = none)
    motion_angle_deg: float = 0.0
    noise_sigma: float = 0.0       # gaussian noise, 8-bit units
    jpeg_quality: int | None = None  # None = no JPEG round trip

    def to_label(self) -> dict:
        d = asdict(self)
        d["cast"] = [round(float(c), 4) for c in self.cast]
        return d


def sample_photometric(rng: np.random.Generator, cfg) -> PhotometricParams:
    """Draw damage parameters from a ``SceneConfig``-like object (gain, gamma, blur_prob, ...)."""
    blur = rng.uniform(0.3, cfg.max_blur_sigma) if (cfg.max_blur_sigma > 0 and rng.random() < cfg.blur_prob) else 0.0
    motion = rng.uniform(2.0, cfg.max_motion_px) if (cfg.max_motion_px > 2 and rng.random() < cfg.motion_blur_prob) else 0.0
    cast = np.clip(1.0 + rng.normal(0.0, cfg.color_cast, 3), 0.7, 1.3)
    return PhotometricParams(
        gain=float(rng.uniform(*cfg.gain)),
        gamma=float(rng.uniform(*cfg.gamma)),
        cast=tuple(float(c) for c in cast),
        vignette=float(rng.uniform(0.0, cfg.max_vignette)),
        illumination=float(rng.uniform(0.0, cfg.max_illumination)),
        blur_sigma=float(blur),
        motion_len=float(motion),
        motion_angle_deg=float(rng.uniform(0.0, 180.0)),
        noise_sigma=float(rng.uniform(*cfg.noise_sigma)),
        jpeg_quality=int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1)),
    )


def light_field(rng: np.random.Generator, w: int, h: int, illumination: float, vignette: float,
                scale=(1.0, 1.0, 1.0)) -> np.ndarray:
    """Multiplicative lighting ``(h, w, 3)`` float32: per-channel ``scale`` (gain x colour cast)
    times a linear gradient with soft blobs (``illumination``) and vignetting.

    The field is smooth, so it is computed on a grid 8x coarser and resized.
    """
    gw, gh = max(w // 8, 2), max(h // 8, 2)
    xs = (np.arange(gw, dtype=np.float32) + 0.5) / gw * 2 - 1
    ys = (np.arange(gh, dtype=np.float32) + 0.5) / gh * 2 - 1
    xn, yn = xs[None, :], ys[:, None]
    field = np.ones((gh, gw), np.float32)
    if illumination > 0:
        a = rng.uniform(0, 2 * math.pi)
        small = rng.random((3, 4), dtype=np.float32) - 0.5
        blobs = cv2.resize(small, (gw, gh), interpolation=cv2.INTER_CUBIC)
        field = field + illumination * ((math.cos(a) * xn + math.sin(a) * yn) * 0.5 + blobs)
    if vignette > 0:
        field = field * (1.0 - vignette * (xn * xn + yn * yn) / 2.0)  # 1 - vignette at the corners
    field = np.clip(field, 0.05, 3.0)
    field3 = field[..., None] * np.asarray(scale, np.float32)[None, None, :]
    return cv2.resize(field3, (w, h), interpolation=cv2.INTER_LINEAR)


def gaussian_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of ``(H, W, C)`` float32 with standard deviation ``sigma`` px."""
    if sigma <= 0:
        return img
    k = 2 * int(math.ceil(3 * sigma)) + 1
    return cv2.GaussianBlur(img, (k, k), sigma, borderType=cv2.BORDER_REFLECT)


def motion_blur(img: np.ndarray, length: float, angle_deg: float) -> np.ndarray:
    """Linear motion blur of ``(H, W, C)`` float32 (see :func:`motion_kernel`)."""
    if length <= 0:
        return img
    return cv2.filter2D(img, -1, motion_kernel(length, angle_deg), borderType=cv2.BORDER_REFLECT)


class NoiseBank:
    """Standard-normal samples ``(2H, 2W, 3)`` float32 from which scenes take random windows."""

    def __init__(self, width: int, height: int, seed: int = 0):
        g = torch.Generator().manual_seed(int(seed) & 0x7FFFFFFFFFFFFFFF)
        self.field = torch.randn((2 * height, 2 * width, 3), generator=g, dtype=torch.float32).numpy()

    def sample(self, rng: np.random.Generator, w: int, h: int) -> np.ndarray:
        """A ``(h, w, 3)`` window (a view, possibly mirrored); do not modify it in place."""
        fh, fw = self.field.shape[:2]
        if h > fh or w > fw:
            raise ValueError(f"NoiseBank of {fw}x{fh} cannot give a {w}x{h} window")
        y0, x0 = int(rng.integers(0, fh - h + 1)), int(rng.integers(0, fw - w + 1))
        win = self.field[y0:y0 + h, x0:x0 + w]
        if rng.random() < 0.5:
            win = win[::-1]
        if rng.random() < 0.5:
            win = win[:, ::-1]
        return win


def jpeg_round_trip(img_u8: np.ndarray, quality: int) -> tuple[np.ndarray, bytes]:
    """Encode BGR uint8 as JPEG at ``quality`` and decode it: ``(decoded (H, W, 3), jpeg bytes)``."""
    if not 1 <= int(quality) <= 100:
        raise ValueError(f"jpeg quality {quality} is outside 1-100")
    ok, buf = cv2.imencode(".jpg", img_u8, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("cv2.imencode failed to write a JPEG")
    data = buf.tobytes()
    return cv2.imdecode(buf, cv2.IMREAD_COLOR), data


def to_u8(img: np.ndarray) -> np.ndarray:
    """float32 [0, 1] to uint8 with rounding."""
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


def apply_photometric(img: np.ndarray, p: PhotometricParams, rng: np.random.Generator,
                      noise_bank: NoiseBank | None = None) -> tuple[np.ndarray, bytes | None]:
    """Damage a BGR float32 ``(H, W, 3)`` scene in [0, 1] like a camera would.

    Order: lighting (gain, colour cast, gradient, vignetting) -> optical/motion blur -> sensor
    noise (linear domain, as on a sensor) -> 8-bit quantisation -> tone curve ``x ** gamma``
    (a lookup table) -> JPEG (when ``p.jpeg_quality`` is set).
    Returns ``(uint8 BGR image, JPEG bytes or None)``; ``img`` is not modified.
    """
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.float32:
        raise ValueError(f"apply_photometric: expected float32 (H, W, 3), got {img.dtype} {img.shape}")
    h, w = img.shape[:2]
    scale = np.asarray(p.cast, np.float32) * np.float32(p.gain)
    out = img * light_field(rng, w, h, p.illumination, p.vignette, scale)
    out = gaussian_blur(out, p.blur_sigma)
    out = motion_blur(out, p.motion_len, p.motion_angle_deg)
    if p.noise_sigma > 0:
        sigma = np.float32(p.noise_sigma / 255.0) * np.float32(1.0 if rng.random() < 0.5 else -1.0)
        if noise_bank is not None:
            out += noise_bank.sample(rng, w, h) * sigma
        else:
            g = torch.Generator().manual_seed(int(rng.integers(0, 2**62)))
            out += torch.randn((h, w, 3), generator=g, dtype=torch.float32).numpy() * sigma
    u8 = to_u8(out)
    if abs(p.gamma - 1.0) > 1e-6:
        lut = np.clip(255.0 * (np.arange(256) / 255.0) ** p.gamma + 0.5, 0, 255).astype(np.uint8)
        u8 = cv2.LUT(u8, lut)
    if p.jpeg_quality is None:
        return u8, None
    return jpeg_round_trip(u8, p.jpeg_quality)
