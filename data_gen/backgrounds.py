"""Procedural room backgrounds, photo-like distractor pictures and user background photos.

Everything here is NumPy/OpenCV, BGR ``uint8`` images ``(H, W, 3)``, driven only by the
``numpy.random.Generator`` it is given (so scenes are reproducible per seed and index).
Shapes are drawn with ``cv2.LINE_AA`` so edges look like a camera's, not like jaggies.
"""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from markerdepth.errors import ImageReadError, InputError
from markerdepth.formats.imageio import read_image
from markerdepth.formats.labels import IMAGE_EXTS


def _grid(w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Broadcastable pixel coordinates ``xx (1, w)`` and ``yy (h, 1)``, float32."""
    return np.arange(w, dtype=np.float32)[None, :], np.arange(h, dtype=np.float32)[:, None]


def fractal_noise(rng: np.random.Generator, w: int, h: int, base_cells: float = 4.0,
                  octaves: int = 4, persistence: float = 0.5) -> np.ndarray:
    """Multi-octave value noise in [0, 1], ``(h, w)`` float32 (upsampled random grids).

    Octaves are summed on a grid about 6 px per finest cell and resized once to ``(w, h)``.
    """
    aspect = h / max(w, 1)
    cells = [base_cells * 2 ** o for o in range(octaves)]
    cells = [c for c in cells if int(c) + 2 <= w and int(c * aspect) + 2 <= h] or cells[:1]
    ww = int(min(w, 6 * (int(cells[-1]) + 2)))
    wh = int(min(h, max(2, round(ww * aspect))))
    out = np.zeros((wh, ww), np.float32)
    amp = 1.0
    for c in cells:
        gw, gh = max(2, int(c) + 2), max(2, int(c * aspect) + 2)
        small = rng.random((gh, gw), dtype=np.float32)
        out += amp * cv2.resize(small, (ww, wh), interpolation=cv2.INTER_CUBIC)
        amp *= persistence
    if (ww, wh) != (w, h):
        out = cv2.resize(out, (w, h), interpolation=cv2.INTER_CUBIC)
    lo, hi = float(out.min()), float(out.max())
    out -= lo
    out *= 1.0 / max(hi - lo, 1e-6)
    return out


def wall_color(rng: np.random.Generator) -> np.ndarray:
    """A plausible wall/furniture colour (BGR, 0-255): mostly pale and unsaturated."""
    hue = rng.uniform(0, 180)
    sat = rng.choice([rng.uniform(0, 40), rng.uniform(40, 160)], p=[0.75, 0.25])
    val = rng.choice([rng.uniform(150, 245), rng.uniform(40, 150)], p=[0.7, 0.3])
    hsv = np.array([[[hue, sat, val]]], np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0].astype(np.float32)


def random_color(rng: np.random.Generator) -> np.ndarray:
    """Any colour (BGR float32, 0-255)."""
    return rng.uniform(0, 255, 3).astype(np.float32)


def natural_color(rng: np.random.Generator) -> np.ndarray:
    """A colour as found in photos: moderate saturation and brightness (BGR float32, 0-255)."""
    hsv = np.array([[[rng.uniform(0, 180), 255 * rng.beta(1.5, 2.5), 255 * rng.beta(2.5, 2.0)]]], np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0].astype(np.float32)


def _colorize(t: np.ndarray, c0: np.ndarray, c1: np.ndarray) -> np.ndarray:
    """Map a ``(h, w)`` field in [0, 1] to colours between ``c0`` and ``c1``, ``(h, w, 3)`` uint8."""
    t = np.ascontiguousarray(t, np.float32)
    m = np.stack([np.asarray(c1, np.float32) - c0, np.asarray(c0, np.float32)], axis=1)  # (3, 2)
    return cv2.convertScaleAbs(cv2.transform(t[..., None], m))


def _to_u8(img: np.ndarray) -> np.ndarray:
    return img if img.dtype == np.uint8 else np.clip(img, 0, 255).astype(np.uint8)


def wall(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """Painted wall: one colour with soft shading and fine plaster texture, uint8."""
    c = wall_color(rng)
    shade = fractal_noise(rng, w, h, base_cells=rng.uniform(1, 3), octaves=2) - 0.5
    fine = fractal_noise(rng, w, h, base_cells=rng.uniform(20, 60), octaves=2) - 0.5
    f = 1.0 + rng.uniform(0.05, 0.25) * shade + rng.uniform(0.01, 0.06) * fine
    return cv2.convertScaleAbs(cv2.transform(f[..., None], c.reshape(3, 1)))


def noise_texture(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """Fractal noise through a random two-colour ramp (carpet, stone, foliage), uint8."""
    t = fractal_noise(rng, w, h, base_cells=rng.uniform(2, 24), octaves=int(rng.integers(2, 6)),
                      persistence=rng.uniform(0.35, 0.7))
    c0, c1 = (wall_color(rng), natural_color(rng)) if rng.random() < 0.5 else (natural_color(rng), random_color(rng))
    return _colorize(t, c0, c1)


def wood(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """Wood grain: warped sinusoidal stripes in browns, uint8."""
    xx, yy = _grid(w, h)
    th = rng.uniform(0, math.pi)
    s = xx * math.cos(th) + yy * math.sin(th)
    period = rng.uniform(4, 30)
    warp = fractal_noise(rng, w, h, base_cells=rng.uniform(1, 4), octaves=3)
    g = 0.5 + 0.5 * np.sin(2 * math.pi * (s / period + rng.uniform(1, 6) * warp))
    g = cv2.pow(g.astype(np.float32), float(rng.uniform(0.5, 3.0)))
    base = np.array([rng.uniform(20, 90), rng.uniform(50, 130), rng.uniform(90, 200)], np.float32)
    dark = base * rng.uniform(0.4, 0.75)
    return _colorize(g, dark, base)


def tiles(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """Tiles, planks, checks or wallpaper stripes with per-tile variation and grout, uint8.

    Drawn axis-aligned on a square canvas covering the image's diagonal, then rotated.
    """
    d = int(math.ceil(math.hypot(w, h))) + 2
    su = rng.uniform(8, 90)
    sv = su * rng.choice([1.0, rng.uniform(0.2, 0.5), 1e4])  # square tiles, planks, or stripes
    nx, ny = max(1, int(round(d / su))), max(1, int(round(d / sv)))
    if rng.random() < 0.4:
        table = ((np.arange(nx)[None, :] + np.arange(ny)[:, None]) % 2).astype(np.float32)
    else:
        table = rng.random((ny, nx), dtype=np.float32)
    c0, c1 = wall_color(rng), (wall_color(rng) if rng.random() < 0.6 else random_color(rng))
    img = cv2.resize(_colorize(table, c0, c1), (d, d), interpolation=cv2.INTER_NEAREST)
    grout = tuple(float(c) for c in c0 * rng.uniform(0.4, 0.8))
    gw = int(rng.integers(1, 4))
    for i in range(1, nx):
        x = int(round(i * d / nx))
        cv2.line(img, (x, 0), (x, d), grout, gw)
    for j in range(1, ny):
        y = int(round(j * d / ny))
        cv2.line(img, (0, y), (d, y), grout, gw)
    ang = float(rng.choice([0.0, rng.uniform(-15, 15), rng.uniform(0, 180)], p=[0.4, 0.4, 0.2]))
    m = cv2.getRotationMatrix2D((d / 2, d / 2), ang, 1.0)
    m[:, 2] += [w / 2 - d / 2, h / 2 - d / 2]
    return cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def clutter(rng: np.random.Generator, img: np.ndarray, count: int) -> np.ndarray:
    """Draw ``count`` random rectangles, circles, polygons and lines on a uint8 image in place."""
    h, w = img.shape[:2]
    for _ in range(count):
        col = tuple(float(c) for c in (wall_color(rng) if rng.random() < 0.5 else natural_color(rng)))
        kind = int(rng.choice(4, p=[0.45, 0.1, 0.15, 0.3]))
        size = rng.uniform(0.03, 0.35) * max(w, h)
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        if kind == 0:  # rotated rectangle (furniture, box, door)
            box = cv2.boxPoints(((cx, cy), (size, size * rng.uniform(0.2, 2.5)), rng.uniform(-20, 20)))
            cv2.fillConvexPoly(img, np.round(box * 16).astype(np.int32), col, cv2.LINE_AA, 4)
        elif kind == 1:  # circle or ellipse (plate, clock, lamp)
            size *= 0.5
            axes = (int(size * 8), int(size * rng.uniform(0.3, 1.0) * 8))
            cv2.ellipse(img, (int(cx * 16), int(cy * 16)), (axes[0] * 2, axes[1] * 2), rng.uniform(0, 180),
                        0, 360, col, -1 if rng.random() < 0.7 else int(rng.integers(1, 4)), cv2.LINE_AA, 4)
        elif kind == 2:  # random polygon
            n = int(rng.integers(3, 8))
            ang = np.sort(rng.uniform(0, 2 * math.pi, n))
            rad = size * rng.uniform(0.3, 0.6, n)
            pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1)
            cv2.fillPoly(img, [np.round(pts * 16).astype(np.int32)], col, cv2.LINE_AA, 4)
        else:  # straight line (shelf edge, cable, skirting)
            a = rng.uniform(0, math.pi)
            d = np.array([math.cos(a), math.sin(a)]) * size * 2
            p0 = np.round((np.array([cx, cy]) - d) * 16).astype(int)
            p1 = np.round((np.array([cx, cy]) + d) * 16).astype(int)
            cv2.line(img, tuple(int(v) for v in p0), tuple(int(v) for v in p1), col, int(rng.integers(1, 6)), cv2.LINE_AA, 4)
    return img


def room(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """A wall with a floor, skirting, furniture blocks and shelves, uint8."""
    img = wall(rng, w, h)
    if rng.random() < 0.7:  # floor below a (slightly tilted) horizon
        y0 = rng.uniform(0.45, 1.05) * h
        slope = rng.uniform(-0.15, 0.15)
        floor = (wood if rng.random() < 0.5 else (tiles if rng.random() < 0.5 else noise_texture))(rng, w, h)
        pts = np.array([[-1, y0 - slope * (w / 2 + 1)], [w + 1, y0 + slope * (w / 2 + 1)], [w + 1, h + 1], [-1, h + 1]])
        mask = np.zeros((h, w), np.uint8)
        cv2.fillConvexPoly(mask, np.round(pts * 16).astype(np.int32), 255, cv2.LINE_AA, 4)
        a = cv2.merge([mask, mask, mask])
        img = cv2.add(cv2.multiply(floor, a, scale=1 / 255), cv2.multiply(img, 255 - a, scale=1 / 255))
    for _ in range(int(rng.integers(0, 4))):  # furniture / cupboards / door frames
        x0, x1 = np.sort(rng.uniform(-0.1, 1.1, 2)) * w
        y0 = rng.uniform(0.2, 0.9) * h
        col = tuple(float(c) for c in wall_color(rng) * rng.uniform(0.4, 1.0))
        pts = np.array([[x0, y0], [x1, y0], [x1, h + 5], [x0, h + 5]])
        cv2.fillConvexPoly(img, np.round(pts * 16).astype(np.int32), col, cv2.LINE_AA, 4)
        cv2.line(img, (int(x0 * 16), int(y0 * 16)), (int(x1 * 16), int(y0 * 16)),
                 tuple(c * 0.7 for c in col), int(rng.integers(1, 5)), cv2.LINE_AA, 4)
    return img


_KINDS = (wall, noise_texture, wood, tiles, room)
_KIND_P = np.array([0.2, 0.15, 0.12, 0.13, 0.4])


def procedural_background(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """A random room-like background, BGR uint8 ``(h, w, 3)``.

    Large images get their base texture at half resolution (upsampled: a slightly defocused
    room, 4x cheaper); the clutter on top is drawn at full resolution with sharp edges.
    """
    kind = _KINDS[int(rng.choice(len(_KINDS), p=_KIND_P))]
    if w * h > 160_000:
        img = cv2.resize(kind(rng, (w + 1) // 2, (h + 1) // 2), (w, h), interpolation=cv2.INTER_LINEAR)
    else:
        img = kind(rng, w, h)
    return clutter(rng, img, int(rng.integers(0, 12)))


def _shade(rng: np.random.Generator, img: np.ndarray, strength: float) -> np.ndarray:
    """Multiply a uint8 image by a smooth random light field (1 +- strength) and add grain."""
    h, w = img.shape[:2]
    f = 1.0 + strength * (fractal_noise(rng, w, h, base_cells=rng.uniform(1, 3), octaves=2) - 0.5) * 2
    grain = (rng.random((h, w), dtype=np.float32) - 0.5) * np.float32(rng.uniform(4, 16))
    return cv2.convertScaleAbs(img.astype(np.float32) * f[..., None] + grain[..., None])


def _ellipse(img, rng, cx, cy, ax, ay, col, shaded: bool) -> None:
    """Filled antialiased ellipse; ``shaded`` draws concentric rings darker outward (a 3-D look)."""
    ang = rng.uniform(0, 180)
    steps = 6 if shaded else 1
    for k in range(steps):
        f = 1.0 - k / steps
        c = tuple(float(v) * (0.55 + 0.45 * (k + 1) / steps) for v in col) if shaded else tuple(float(v) for v in col)
        axes = (max(int(ax * f * 16), 1), max(int(ay * f * 16), 1))
        ox, oy = (1 - f) * ax * 0.3, -(1 - f) * ay * 0.3  # highlight towards the upper left
        cv2.ellipse(img, (int((cx - ox) * 16), int((cy + oy) * 16)), axes, ang, 0, 360, c, -1, cv2.LINE_AA, 4)


def procedural_picture(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """A photo-like picture (landscape, still life, painting, poster), BGR uint8 ``(h, w, 3)``."""
    w, h = max(int(w), 4), max(int(h), 4)
    style = int(rng.choice(4, p=[0.35, 0.25, 0.2, 0.2]))
    xx, yy = _grid(w, h)
    vgrad = np.ascontiguousarray(np.broadcast_to(yy / h, (h, w)))
    if style == 0:  # landscape: sky gradient with clouds, ridges, bushes
        sky0 = np.array([rng.uniform(150, 255), rng.uniform(100, 220), rng.uniform(40, 200)], np.float32)
        img = _colorize(vgrad, sky0, natural_color(rng))
        clouds = np.clip(fractal_noise(rng, w, h, rng.uniform(2, 5), 4) - rng.uniform(0.4, 0.7), 0, 1)
        img = np.clip(img + (clouds * rng.uniform(100, 250))[..., None], 0, 255).astype(np.uint8)
        base = rng.uniform(0.35, 0.6)
        tex = noise_texture(rng, w, h).astype(np.float32) * 0.4
        for k in range(int(rng.integers(1, 4))):
            xs = np.linspace(-1, w + 1, 24)
            ridge = (base + 0.12 * k) * h - rng.uniform(0.03, 0.2) * h * fractal_noise(rng, 24, 1, 3, 3)[0]
            pts = np.concatenate([np.stack([xs, ridge], 1), [[w + 1, h + 1], [-1, h + 1]]])
            mask = np.zeros((h, w), np.uint8)
            cv2.fillPoly(mask, [np.round(pts * 16).astype(np.int32)], 255, cv2.LINE_AA, 4)
            tint = natural_color(rng) / 255.0
            layer = (np.roll(tex, int(k * w / 3), axis=1) + 255 * 0.6 * tint) * (0.9 - 0.2 * k)
            a = (mask.astype(np.float32) / 255)[..., None]
            img = (img * (1 - a) + layer * a).astype(np.uint8)
        for _ in range(int(rng.integers(0, 10))):
            col = natural_color(rng) * rng.uniform(0.3, 0.8)
            _ellipse(img, rng, rng.uniform(0, w), rng.uniform(0.5, 1.0) * h, rng.uniform(0.02, 0.12) * w,
                     rng.uniform(0.03, 0.15) * h, col, True)
    elif style == 1:  # still life / portrait: backdrop gradient, a table, shaded round objects
        img = _colorize(vgrad, natural_color(rng), natural_color(rng))
        ty = rng.uniform(0.55, 0.85) * h
        cv2.rectangle(img, (0, int(ty)), (w, h), tuple(float(c) for c in natural_color(rng)), -1)
        for _ in range(int(rng.integers(1, 6))):
            r = rng.uniform(0.06, 0.3) * min(w, h)
            _ellipse(img, rng, rng.uniform(0.1, 0.9) * w, ty - rng.uniform(0.2, 1.0) * r, r,
                     r * rng.uniform(0.6, 1.3), natural_color(rng), True)
    elif style == 2:  # painting: colour noise field and brush strokes
        img = noise_texture(rng, w, h)
        for _ in range(int(rng.integers(10, 40))):
            p0 = (int(rng.uniform(0, w) * 16), int(rng.uniform(0, h) * 16))
            a, L = rng.uniform(0, 2 * math.pi), rng.uniform(0.05, 0.4) * max(w, h)
            p1 = (int(p0[0] + 16 * L * math.cos(a)), int(p0[1] + 16 * L * math.sin(a)))
            cv2.line(img, p0, p1, tuple(float(c) for c in natural_color(rng)),
                     max(1, int(rng.uniform(0.01, 0.06) * max(w, h))), cv2.LINE_AA, 4)
    else:  # poster / book cover / calendar: flat colour, shapes and text
        img = np.ascontiguousarray(np.broadcast_to(natural_color(rng).astype(np.uint8), (h, w, 3)))
        clutter(rng, img, int(rng.integers(1, 6)))
    if style == 3 or rng.random() < 0.1:
        for _ in range(int(rng.integers(1, 6))):
            text = "".join(chr(int(c)) for c in rng.integers(65, 91, int(rng.integers(3, 14))))
            scale = rng.uniform(0.15, 1.0) * h / 120
            org = (int(rng.uniform(0, 0.6) * w), int(rng.uniform(0.1, 1.0) * h))
            col = tuple(float(c) for c in random_color(rng))
            cv2.putText(img, text, org, int(rng.integers(0, 8)), scale, col, max(1, int(scale * 1.5)), cv2.LINE_AA)
    return _shade(rng, img, rng.uniform(0.05, 0.3))


class BackgroundPhotos:
    """User photos for backgrounds and distractor crops.

    Every image file in ``folder`` (non-recursive, sorted) is read once, shrunk so its longer
    side is at most ``max_side`` px and kept in memory (uint8). Unreadable files are skipped and
    listed in ``skipped`` as ``(path, reason)``; a folder with no readable image raises
    ``InputError``.
    """

    def __init__(self, folder, max_side: int = 960, max_images: int = 500):
        p = Path(folder)
        if not p.is_dir():
            raise InputError(f"--backgrounds: {p} is not a folder")
        files = sorted(q for q in p.iterdir() if q.is_file() and q.suffix.lower() in IMAGE_EXTS)[:max_images]
        self.images: list[np.ndarray] = []
        self.skipped: list[tuple[str, str]] = []
        for f in files:
            try:
                img = read_image(f, gray=False)
            except ImageReadError as e:
                self.skipped.append((str(f), str(e)))
                continue
            s = max_side / max(img.shape[:2])
            if s < 1:
                img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
            self.images.append(np.ascontiguousarray(img))
        if not self.images:
            raise InputError(f"--backgrounds: no readable jpg/png image in {p}")

    def __len__(self) -> int:
        return len(self.images)

    def crop(self, rng: np.random.Generator, w: int, h: int, min_frac: float = 0.3) -> np.ndarray:
        """A random crop (random scale, position, mirror) resized to ``(h, w, 3)`` uint8."""
        img = self.images[int(rng.integers(len(self.images)))]
        ih, iw = img.shape[:2]
        aspect = w / h
        frac = rng.uniform(min_frac, 1.0)
        cw = min(iw, ih * aspect) * frac
        ch = cw / aspect
        x0 = rng.uniform(0, iw - cw)
        y0 = rng.uniform(0, ih - ch)
        # Affine crop+resize in one step (sub-pixel crop origin keeps the distribution smooth).
        sx, sy = w / cw, h / ch
        m = np.array([[sx, 0, -x0 * sx + 0.5 * (sx - 1)], [0, sy, -y0 * sy + 0.5 * (sy - 1)]])
        out = cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        return out[:, ::-1].copy() if rng.random() < 0.5 else out
