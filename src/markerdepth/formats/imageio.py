"""Robust image reading: every failure names the file and the problem."""
from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as np

from ..errors import ImageReadError

MAX_PIXELS = 100_000_000  # refuse images above 100 megapixels
MIN_SIDE = 16


def _as_u8(img: np.ndarray, name: str) -> np.ndarray:
    """Validate a decoded image (grey, BGR, BGRA; uint8, uint16 or float) and make it uint8."""
    if not isinstance(img, np.ndarray) or img.size == 0:
        raise ImageReadError(f"{name}: empty image")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)):
        raise ImageReadError(f"{name}: unsupported image shape {img.shape}")
    h, w = img.shape[:2]
    if min(h, w) < MIN_SIDE:
        raise ImageReadError(f"{name}: image is {w}x{h} px, too small (at least {MIN_SIDE} px a side)")
    colour = img[:, :, :3] if img.ndim == 3 and img.shape[2] == 4 else img  # the scale is the colour's, not alpha's
    if img.dtype == np.uint16:
        img = np.minimum(img >> (sensor_bits(colour) - 8), 255).astype(np.uint8)  # an alpha above the colour's bits: 255
    elif img.dtype in (np.float32, np.float64):
        finite = np.isfinite(img)
        if not finite.any():
            raise ImageReadError(f"{name}: no finite pixel value (all NaN or infinite)")
        cf = np.isfinite(colour)
        top = float(colour[cf].max()) if cf.any() else float(img[finite].max())
        img = np.where(finite, img, 0.0)  # a NaN or infinite pixel is dark, not the scale of the rest
        img = np.clip(img * float_scale(top, name) + 0.5, 0, 255).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ImageReadError(f"{name}: unsupported pixel type {img.dtype}")
    return img


def sensor_bits(img: np.ndarray) -> int:
    """The bit depth a uint16 image's values fill: 8, 10, 12, 14 or 16 (a 10- or 12-bit sensor's
    frames are stored in 16-bit containers, and an 8-bit frame copied into one (``astype``) keeps
    its values: scaling either as 16-bit would make it near-black). Taken from the brightest
    pixel: an image darker than its container looks like fewer bits and is brightened, which the
    detector's gain model absorbs."""
    return _bits(int(img.max()) if img.size else 0)


def _bits(top: float) -> int:
    return next(b for b in (8, 10, 12, 14, 16) if top < (1 << b))


# A float image in [0, 1] may overshoot 1 where it was resampled (a cubic resize of a 0-1 frame
# reaches about 1.1): up to this brightest value it is taken as 0-1, its overshoot clipped. A
# 0-255 float frame this dark would be black in either reading.
FLOAT_UNIT_TOP = 1.5


def float_scale(top: float, name: str = "image") -> float:
    """The factor that brings a float image whose brightest finite value is ``top`` to 0-255:
    255 for a 0-1 image (``top`` up to :data:`FLOAT_UNIT_TOP`), 1 for a 0-255 one (up to 1.5 x
    255, its resampling overshoot clipped), else the 8-bit share of the sensor range its values
    fill (as :func:`sensor_bits`: 10 to 16 bits). Above 16 bits' range ``ImageReadError``: no
    image scale is known for it."""
    if top <= FLOAT_UNIT_TOP:
        return 255.0
    if top <= 1.5 * 255:
        return 1.0
    if top >= 1.5 * 65535:
        raise ImageReadError(f"{name}: float pixel values up to {top:.6g}: expected 0-1, 0-255 or a sensor's "
                             "10- to 16-bit range")
    return 255.0 / ((1 << _bits(min(top, 65535.0))) - 1)


def to_gray_u8(img: np.ndarray, name: str = "image") -> np.ndarray:
    """Any decoded image (grey, BGR, BGRA; uint8, uint16 or float) to grey uint8."""
    img = _as_u8(img, name)
    if img.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        img = cv2.cvtColor(img, code)
    return np.ascontiguousarray(img)


def to_bgr_u8(img: np.ndarray, name: str = "image") -> np.ndarray:
    """Any decoded image (grey, BGR, BGRA; uint8, uint16 or float) to BGR uint8."""
    img = _as_u8(img, name)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    return np.ascontiguousarray(img)


def _tiff_size(data: np.ndarray) -> tuple[int, int] | None:
    """(width, height) of a TIFF's first image from its first IFD (tags 256, 257)."""
    b = data[:8].tobytes()
    order = "little" if b[:2] == b"II" else "big"
    off = int.from_bytes(b[4:8], order)
    if off <= 0 or off + 2 > data.size or off > 1 << 26:
        return None
    n = int.from_bytes(data[off:off + 2].tobytes(), order)
    ifd = data[off + 2:off + 2 + 12 * min(n, 512)].tobytes()
    size = {}
    for k in range(len(ifd) // 12):
        e = ifd[12 * k:12 * k + 12]
        tag, typ = int.from_bytes(e[:2], order), int.from_bytes(e[2:4], order)
        if tag in (256, 257):
            size[tag] = int.from_bytes(e[8:10], order) if typ == 3 else int.from_bytes(e[8:12], order)
    return (size[256], size[257]) if len(size) == 2 else None


def header_size(data: np.ndarray) -> tuple[int, int] | None:
    """(width, height) from the header of any format OpenCV reads (PNG, JPEG, TIFF, BMP, WebP,
    PNM / PFM, JPEG 2000, GIF, Sun raster, Radiance HDR, OpenEXR) without decoding, or None if
    unknown."""
    b = data[:65536].tobytes()
    if b[:8] == b"\x89PNG\r\n\x1a\n" and len(b) >= 24:
        return int.from_bytes(b[16:20], "big"), int.from_bytes(b[20:24], "big")
    if b[:4] in (b"II*\x00", b"MM\x00*") and len(b) >= 8:
        return _tiff_size(data)
    if b[:2] == b"BM" and len(b) >= 26:
        return abs(int.from_bytes(b[18:22], "little", signed=True)), abs(int.from_bytes(b[22:26], "little", signed=True))
    if b[:4] == b"RIFF" and b[8:12] == b"WEBP" and len(b) >= 30:
        kind = b[12:16]
        if kind == b"VP8X":
            return int.from_bytes(b[24:27], "little") + 1, int.from_bytes(b[27:30], "little") + 1
        if kind == b"VP8L":
            v = int.from_bytes(b[21:25], "little")
            return (v & 0x3FFF) + 1, ((v >> 14) & 0x3FFF) + 1
        if kind == b"VP8 ":
            return int.from_bytes(b[26:28], "little") & 0x3FFF, int.from_bytes(b[28:30], "little") & 0x3FFF
    if b[:1] == b"P" and b[1:2] in (b"1", b"2", b"3", b"4", b"5", b"6"):
        m = re.match(rb"P[1-6](?:\s+|#[^\n]*\n)+(\d+)(?:\s+|#[^\n]*\n)+(\d+)", b[:1024])
        if m:
            return int(m.group(1)), int(m.group(2))
    if b[:2] == b"\xff\xd8":
        return _jpeg_size(data)
    if b[:12] == b"\x00\x00\x00\x0cjP  \r\n\x87\n" or b[:4] == b"\xffO\xffQ":  # JPEG 2000: JP2 box file, raw codestream
        i = b.find(b"ihdr")
        if i >= 0 and len(b) >= i + 12:
            return int.from_bytes(b[i + 8:i + 12], "big"), int.from_bytes(b[i + 4:i + 8], "big")
        if b[:4] == b"\xffO\xffQ" and len(b) >= 16:  # SIZ: Xsiz, Ysiz
            return int.from_bytes(b[8:12], "big"), int.from_bytes(b[12:16], "big")
        return None
    if b[:6] in (b"GIF87a", b"GIF89a") and len(b) >= 10:
        return int.from_bytes(b[6:8], "little"), int.from_bytes(b[8:10], "little")
    if b[:4] == b"\x59\xa6\x6a\x95" and len(b) >= 12:  # Sun raster
        return int.from_bytes(b[4:8], "big"), int.from_bytes(b[8:12], "big")
    if b[:2] in (b"PF", b"Pf"):
        m = re.match(rb"P[Ff]\s+(\d+)\s+(\d+)", b[:256])
        return (int(m.group(1)), int(m.group(2))) if m else None
    if b[:2] == b"#?":  # Radiance HDR: header lines, a blank line, then "-Y h +X w"
        m = re.search(rb"\n\n([-+][XY])\s+(\d+)\s+([-+][XY])\s+(\d+)", b[:65536])
        if m:
            dims = {m.group(1)[1:2]: int(m.group(2)), m.group(3)[1:2]: int(m.group(4))}
            return dims.get(b"X", 0), dims.get(b"Y", 0)
        return None
    if b[:4] == b"\x76\x2f\x31\x01":  # OpenEXR: the dataWindow attribute (box2i)
        i = b.find(b"dataWindow\x00box2i\x00")
        if i >= 0 and len(b) >= i + 21 + 16:
            x0, y0, x1, y1 = (int.from_bytes(b[i + 21 + 4 * k:i + 25 + 4 * k], "little", signed=True) for k in range(4))
            return x1 - x0 + 1, y1 - y0 + 1
        return None
    return None


def _jpeg_size(data: np.ndarray) -> tuple[int, int] | None:
    """(width, height) from a JPEG's frame header, walking the segments over the whole file
    (an APP segment, e.g. EXIF with a thumbnail, may push it past any fixed window)."""
    n = int(data.size)
    i = 2
    while i + 9 < n:
        if data[i] != 0xFF:
            i += 1
            continue
        marker = int(data[i + 1])
        if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            seg = data[i + 5:i + 9].tobytes()
            return int.from_bytes(seg[2:4], "big"), int.from_bytes(seg[0:2], "big")
        if marker in (0xD8, 0x01, 0xFF) or 0xD0 <= marker <= 0xD7:
            i += 2 if marker != 0xFF else 1
            continue
        i += 2 + int.from_bytes(data[i + 2:i + 4].tobytes(), "big")
    return None


def read_image(path, gray: bool = True) -> np.ndarray:
    """Read an image file (grey uint8 by default); raise ``ImageReadError`` saying why not."""
    img = _decode(path)
    return to_gray_u8(img, str(path)) if gray else to_bgr_u8(img, str(path))


def read_template(path) -> np.ndarray:
    """A marker's template image as BGR uint8 (:func:`read_image`), refused when it has
    transparent pixels: its alpha would be dropped and the hidden colour under it learned as the
    marker (a logo on a transparent background has no known outline). ``ImageReadError``."""
    img = _decode(path)
    if img.ndim == 3 and img.shape[2] == 4:
        alpha = np.nan_to_num(img[:, :, 3].astype(np.float64))
        n = int(np.count_nonzero(alpha < _opaque(img) - 1e-6))
        if n:
            share = 100.0 * n / alpha.size
            raise ImageReadError(f"{path}: {n} of its {alpha.size} pixels ({share:.1f} %) are transparent "
                                 "(alpha); a template is the marker's whole rectangle as it looks: flatten it onto "
                                 "the real background first")
    return to_bgr_u8(img, str(path))


def _opaque(img: np.ndarray) -> float:
    """The alpha of an opaque pixel of a 4-channel image: its type's full value (255, 65535), but
    255 for a uint16 image whose colour and alpha hold 8-bit values, and for float colour on a
    0-255 scale 255 (else 1.0)."""
    colour, alpha = img[:, :, :3], img[:, :, 3]
    if img.dtype == np.uint8:
        return 255.0
    if img.dtype == np.uint16:
        return 255.0 if int(colour.max()) < 256 and int(alpha.max()) < 256 else 65535.0
    finite = colour[np.isfinite(colour)]
    return 1.0 if finite.size == 0 or float(finite.max()) <= FLOAT_UNIT_TOP else 255.0


def _decode(path) -> np.ndarray:
    """An image file decoded as stored (any depth, alpha kept), its size checked first."""
    p = Path(path)
    if p.is_dir():
        try:
            os.listdir(p)
        except OSError as e:
            raise ImageReadError(f"{p}: a folder that cannot be listed ({e.strerror or e})") from None
        raise ImageReadError(f"{p}: is a folder, not an image file")
    try:
        data = np.fromfile(str(p), dtype=np.uint8)
    except OSError as e:
        raise ImageReadError(f"{p}: cannot read file ({e.strerror})") from None
    if data.size == 0:
        raise ImageReadError(f"{p}: file is empty")
    # Check the header's pixel count before decoding a possibly enormous image.
    size = header_size(data)
    if size is not None and size[0] * size[1] > MAX_PIXELS:
        raise ImageReadError(f"{p}: image is {size[0]}x{size[1]} px, above the {MAX_PIXELS // 1_000_000} MP limit")
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED | cv2.IMREAD_ANYDEPTH)
    if img is None:
        raise ImageReadError(f"{p}: not a readable image (unknown format, truncated or corrupt)")
    if img.shape[0] * img.shape[1] > MAX_PIXELS:
        raise ImageReadError(f"{p}: image is {img.shape[1]}x{img.shape[0]} px, above the {MAX_PIXELS // 1_000_000} MP limit")
    return img
