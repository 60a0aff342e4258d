"""Synthetic scenes of a planar marker with exact labels (torch + kornia warps, OpenCV damage).

A scene is a room-like background (procedural or the user's photos), distractor pictures and
textured rectangles (never a copy of the marker), the marker itself at a sampled pose (with an
optional frame and drop shadow), an optional occluder over part of the marker, then camera
damage (lighting, blur, gamma, noise, JPEG). See ``data_gen/compose.py`` for the pixel
convention: the marker's physical outline is the template's outer boundary, template pixel
``(u, v)`` sits at marker metres ``X = ((u + 0.5) / w - 0.5) * width_m``,
``Y = ((v + 0.5) / h - 0.5) * height_m``, and ``corners_px`` are the projections of
``marker_object_points``.
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from markerdepth.config import check_positive
from markerdepth.errors import InputError
from markerdepth.geometry.camera import (Camera, check_hfov, check_image_size, focal_from_hfov, hfov_from_focal,
                                         intrinsics_from_hfov)
from markerdepth.geometry.planar import (angles_from_pose, edge_lengths, is_convex, marker_object_points,
                                         project_points, rotation_from_angles, shoelace_area)

from . import backgrounds as bg
from .compose import (Patch, blend, drop_shadow, jitter_quad, polygon_patch, scale_quad, to_tensor, warp_to_quad,
                      warp_to_quad_fast)
from .photometric import NoiseBank, apply_photometric, sample_photometric, to_u8


# The default marker's range span (its shorter side 0.3 m, a 62 deg camera 640 px wide): from where
# it fills the frame's width to where its shorter side is 16 px. Other markers and cameras get the
# span that gives the same image sizes (default_range_m).
DEFAULT_RANGE_M = (0.3, 10.0)
_DEFAULT_SCALE_M_PX = 0.3 * focal_from_hfov(62.0, 640)  # shorter side x focal length


def default_range_m(width_m: float, height_m: float, fx: float) -> tuple[float, float]:
    """The synthetic scenes' range span when none is given: :data:`DEFAULT_RANGE_M` scaled by the
    marker's shorter side times the camera's focal length ``fx`` (px), over the default marker's
    at 62 deg and 640 px, so that every marker is trained on the image sizes the default marker
    is (0.3-10 m for it: exactly that span). A 1 m poster seen through a 19 deg telephoto (fx
    2391 px at 800 px) gets 3.9-132 m, where 0.3-10 m had left its networks blind to it under
    about 240 px (a real photo's marker, 120 px wide, was missed); a 0.2 x 0.14 m box at 55 deg
    and 512 px, 0.13-4.2 m."""
    s = min(float(width_m), float(height_m)) * float(fx) / _DEFAULT_SCALE_M_PX
    return DEFAULT_RANGE_M[0] * s, DEFAULT_RANGE_M[1] * s



@dataclass
class SceneConfig:
    """What scenes to draw. Ranges ``(lo, hi)`` are sampled uniformly unless said otherwise."""

    image_size: tuple[int, int] = (640, 480)        # (W, H)
    hfov_deg: tuple[float, float] = (62.0, 62.0)    # per scene; equal bounds = a fixed camera
    range_m: tuple[float, float] = DEFAULT_RANGE_M   # log-uniform (over ranges where the marker fits)
    max_view_angle_deg: float = 60.0                # angle normal / line of sight, uniform in angle
    max_roll_deg: float = 180.0                     # |roll| <= this
    min_side_px: float = 10.0                       # resample poses whose shortest edge is below this
    face_on: bool = False       # R = I, centre within +-5% of the frame centre (thesis-like captures)
    background_dir: str | None = None               # user photos for backgrounds and distractor crops
    distractors: tuple[int, int] = (2, 8)           # number of distractor pictures/rectangles
    occlusion_prob: float = 0.25                    # chance of an occluder over part of the marker
    blur_prob: float = 0.5
    motion_blur_prob: float = 0.2
    max_blur_sigma: float = 1.5
    noise_sigma: tuple[float, float] = (0.0, 6.0)   # gaussian sensor noise, 8-bit units
    gain: tuple[float, float] = (0.6, 1.4)
    gamma: tuple[float, float] = (0.7, 1.4)
    jpeg_quality: tuple[int, int] = (60, 95)
    absent_fraction: float = 0.0                    # share of scenes rendered without the marker
    allow_cut: bool = False          # markers may be cut by the frame edge (>= min_visible_frac inside)
    min_visible_frac: float = 0.5
    edge_margin_px: float = 2.0      # corners at least this far inside the image (allow_cut=False)
    max_occluded_frac: float = 0.25  # an occluder covers at most this share of the marker's area
    frame_prob: float = 0.3          # picture frame (and sometimes a mat) around the marker
    shadow_prob: float = 0.3         # soft drop shadow behind the marker / distractors
    background_photo_prob: float = 0.7  # with background_dir: share of photo backgrounds
    flat_background: bool = False    # uniform grey background (tests, diagnostics)
    max_motion_px: float = 9.0       # motion-blur streak length
    color_cast: float = 0.05         # std of the per-channel white-balance error
    max_vignette: float = 0.35
    max_illumination: float = 0.35   # smooth light gradient strength
    max_template_side: int = 1280    # larger templates are shrunk once at start
    supersample: int = 1             # the marker (and its frame) drawn on an s x finer grid and area-averaged
    # (a camera's pixel integrates its area; 1: one bilinear sample per pixel, as the networks were trained)
    camera: dict | None = None       # a real camera (markerdepth.geometry.camera.Camera.to_dict() at image_size): its
    # intrinsics and lens; the scene is drawn for the ideal camera and seen through the lens (corners_px raw).
    # hfov_deg then scales its focal lengths (a spread around the camera's own angle of view)


def _pair(value, name: str, lo: float, hi: float) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in value)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected two numbers (min, max), got {value!r}") from None
    if not (math.isfinite(a) and math.isfinite(b)) or a > b or a < lo or b > hi:
        raise InputError(f"{name}: ({value[0]}, {value[1]}) must satisfy {lo} <= min <= max <= {hi}")
    return a, b


def check_config(cfg: SceneConfig) -> SceneConfig:
    """Raise ``InputError`` naming the first unusable field of ``cfg``; return it unchanged."""
    check_image_size(*cfg.image_size)
    h0, h1 = _pair(cfg.hfov_deg, "hfov_deg", 1.0, 179.0)
    check_hfov(h0), check_hfov(h1)
    r0, _ = _pair(cfg.range_m, "range_m", 0.0, math.inf)
    if r0 <= 0:
        raise InputError(f"range_m: minimum {r0} must be positive")
    if not 0 <= cfg.max_view_angle_deg < 90:
        raise InputError(f"max_view_angle_deg: {cfg.max_view_angle_deg} must be in [0, 90)")
    if not 0 <= cfg.max_roll_deg <= 180:
        raise InputError(f"max_roll_deg: {cfg.max_roll_deg} must be in [0, 180]")
    _pair(cfg.distractors, "distractors", 0, 1000)
    _pair(cfg.noise_sigma, "noise_sigma", 0, 255)
    _pair(cfg.gain, "gain", 0.01, 100)
    _pair(cfg.gamma, "gamma", 0.05, 20)
    _pair(cfg.jpeg_quality, "jpeg_quality", 1, 100)
    for name in ("occlusion_prob", "blur_prob", "motion_blur_prob", "absent_fraction", "min_visible_frac",
                 "max_occluded_frac", "frame_prob", "shadow_prob", "background_photo_prob"):
        v = getattr(cfg, name)
        if not 0.0 <= float(v) <= 1.0:
            raise InputError(f"{name}: {v} must be between 0 and 1")
    for name in ("max_blur_sigma", "min_side_px", "edge_margin_px", "max_motion_px", "color_cast",
                 "max_vignette", "max_illumination"):
        if not float(getattr(cfg, name)) >= 0:
            raise InputError(f"{name}: {getattr(cfg, name)} must be >= 0")
    if not 1 <= int(cfg.supersample) <= 8 or int(cfg.supersample) != cfg.supersample:
        raise InputError(f"supersample: {cfg.supersample} must be a whole number from 1 to 8")
    if int(cfg.max_template_side) < 16:
        raise InputError(f"max_template_side: {cfg.max_template_side} must be at least 16")
    if cfg.camera is not None:
        cam = Camera.from_dict(cfg.camera, "camera")
        if cam.size != tuple(cfg.image_size):
            raise InputError(f"camera: {cam.width}x{cam.height} does not match image_size "
                             f"{cfg.image_size[0]}x{cfg.image_size[1]} (use Camera.scaled)")
    return cfg


def probe_config(template_bgr, width_m: float, height_m: float, config: SceneConfig, seed: int = 0) -> None:
    """Check ``config`` completely in this process: its settings, and one scene drawn (a marker
    that cannot be placed at its ranges is refused), without the background photos (read once
    elsewhere). Called before a pool of workers starts from ``config``: a worker's start that fails
    is respawned by the pool forever. ``InputError`` naming the problem."""
    from dataclasses import replace

    SceneRenderer(template_bgr, width_m, height_m, replace(config, background_dir=None), seed).render_index(0)


def _as_bgr_template(template) -> np.ndarray:
    if not isinstance(template, np.ndarray) or template.dtype != np.uint8:
        raise InputError("template: expected a uint8 image array (H, W) or (H, W, 3|4)")
    if template.ndim == 2:
        template = cv2.cvtColor(template, cv2.COLOR_GRAY2BGR)
    elif template.ndim == 3 and template.shape[2] == 4:
        template = cv2.cvtColor(template, cv2.COLOR_BGRA2BGR)
    elif not (template.ndim == 3 and template.shape[2] == 3):
        raise InputError(f"template: unsupported shape {template.shape}")
    if min(template.shape[:2]) < 8:
        raise InputError(f"template: {template.shape[1]}x{template.shape[0]} px is too small (at least 8 px a side)")
    return np.ascontiguousarray(template)


class SceneRenderer:
    """Render labelled scenes of one marker. Deterministic per ``(seed, index)``."""

    def __init__(self, template_bgr: np.ndarray, width_m: float, height_m: float,
                 config: SceneConfig | None = None, seed: int = 0):
        self.config = check_config(config if config is not None else SceneConfig())
        self.width_m = check_positive(width_m, "width_m")
        self.height_m = check_positive(height_m, "height_m")
        self.seed = int(seed)
        tpl = _as_bgr_template(template_bgr)
        s = self.config.max_template_side / max(tpl.shape[:2])
        if s < 1:
            tpl = cv2.resize(tpl, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        self.template = tpl
        # Anti-aliasing pyramid, sqrt(2) steps, each level area-averaged from the full template.
        self.levels = []
        h, w = tpl.shape[:2]
        k = 0
        while True:
            f = 2.0 ** (-k / 2)
            lw, lh = max(int(round(w * f)), 1), max(int(round(h * f)), 1)
            if k and min(lw, lh) < 4:
                break
            lvl = tpl if k == 0 else cv2.resize(tpl, (lw, lh), interpolation=cv2.INTER_AREA)
            self.levels.append(to_tensor(lvl))
            k += 1
        self.photos = None
        if self.config.background_dir:
            W, H = self.config.image_size
            self.photos = bg.BackgroundPhotos(self.config.background_dir, max_side=int(1.5 * max(W, H)))
        self.object_points = marker_object_points(self.width_m, self.height_m)
        self._noise_bank: NoiseBank | None = None

    @property
    def noise_bank(self) -> NoiseBank:
        """Sensor-noise samples, made on first use from ``seed`` (the same in every worker)."""
        if self._noise_bank is None:
            W, H = self.config.image_size
            self._noise_bank = NoiseBank(W, H, seed=self.seed * 7919 + 17)
        return self._noise_bank

    # ---------------------------------------------------------------- poses
    def sample_pose(self, rng: np.random.Generator) -> dict:
        """A pose whose projection satisfies the config: ``{"R", "t", "intrinsics", "hfov_deg"}``.

        Range is log-uniform; poses that cannot be placed (marker too big for the frame, edges
        below ``min_side_px``) are resampled, first at the same range (30 tries), then with a
        new range, so ranges where the marker never fits are skipped.
        """
        cfg = self.config
        W, H = cfg.image_size
        lr0, lr1 = math.log(cfg.range_m[0]), math.log(cfg.range_m[1])
        for _ in range(300):
            hfov = float(rng.uniform(*cfg.hfov_deg))
            intr = self._intrinsics(hfov)
            rng_m = math.exp(rng.uniform(lr0, lr1))
            for _ in range(30):
                pose = self._try_pose(rng, rng_m, intr)
                if pose is not None:
                    R, t = pose
                    return {"R": R, "t": t, "intrinsics": intr, "hfov_deg": hfov}
        raise InputError(
            f"cannot place a {self.width_m} x {self.height_m} m marker in a {W}x{H} image at range "
            f"{cfg.range_m[0]}-{cfg.range_m[1]} m with min_side_px={cfg.min_side_px}: check the sizes")

    def _intrinsics(self, hfov: float) -> np.ndarray:
        """``(fx, fy, cx, cy)`` of a scene drawn at angle of view ``hfov``: the config's camera with
        its focal lengths scaled to that angle (its principal point kept), or the simple case."""
        W, H = self.config.image_size
        if self.config.camera is None:
            return intrinsics_from_hfov(hfov, W, H)
        c = self.config.camera
        k = focal_from_hfov(hfov, W) / focal_from_hfov(hfov_from_focal(float(c["fx"]), W), W)
        return np.array([c["fx"] * k, c["fy"] * k, c["cx"], c["cy"]], np.float64)

    def _lens(self, intr) -> Camera | None:
        """The config's lens on intrinsics ``intr``, or None (no camera, or no distortion)."""
        c = self.config.camera
        if c is None or not any(c.get("dist") or ()):
            return None
        W, H = self.config.image_size
        return Camera(W, H, *intr, c["dist"], c.get("model", "pinhole"), "camera")

    def _raw(self, q: np.ndarray, intr) -> np.ndarray:
        """Ideal-camera pixels -> where the lens shows them (identity without one)."""
        lens = self._lens(intr)
        return q if lens is None else lens.distort_points(q)

    def _rotation(self, d: np.ndarray, view: float, azim: float, roll: float) -> np.ndarray:
        """Marker rotation whose normal makes angle ``view`` (rad) with the sight line ``d``."""
        e1 = np.cross([0.0, 1.0, 0.0], d)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(d, e1)
        n = math.cos(view) * d + math.sin(view) * (math.cos(azim) * e1 + math.sin(azim) * e2)
        tilt = math.degrees(math.atan2(-n[1], n[2]))
        pan = math.degrees(math.atan2(n[0], math.hypot(n[1], n[2])))
        return rotation_from_angles(tilt, pan, roll)

    def _try_pose(self, rng, rng_m: float, intr: np.ndarray):
        cfg = self.config
        W, H = cfg.image_size
        fx, fy, cx, cy = intr
        m = cfg.edge_margin_px
        if cfg.face_on:
            R = np.eye(3)
            u = cx + rng.uniform(-0.05, 0.05) * W
            v = cy + rng.uniform(-0.05, 0.05) * H
        else:
            view = math.radians(rng.uniform(0.0, cfg.max_view_angle_deg))
            azim = rng.uniform(0.0, 2 * math.pi)
            roll = rng.uniform(-cfg.max_roll_deg, cfg.max_roll_deg)
            if cfg.allow_cut:
                u, v = rng.uniform(-0.5, W - 0.5), rng.uniform(-0.5, H - 0.5)
            else:  # extents of this attitude on the optical axis bound where the centre may go
                R0, t0 = self._rotation(np.array([0.0, 0.0, 1.0]), view, azim, roll), np.array([0.0, 0.0, rng_m])
                if np.any((self.object_points @ R0.T + t0)[:, 2] <= 1e-3):
                    return None
                q0 = project_points(self.object_points, R0, t0, intr)
                ulo, uhi = cx - q0[:, 0].min() - 0.5 + m, W - 0.5 - m - (q0[:, 0].max() - cx)
                vlo, vhi = cy - q0[:, 1].min() - 0.5 + m, H - 0.5 - m - (q0[:, 1].max() - cy)
                if ulo > uhi or vlo > vhi:
                    return None
                u, v = rng.uniform(ulo, uhi), rng.uniform(vlo, vhi)
        d = np.array([(u - cx) / fx, (v - cy) / fy, 1.0])
        d /= np.linalg.norm(d)
        if not cfg.face_on:
            R = self._rotation(d, view, azim, roll)
        t = rng_m * d
        if np.any((self.object_points @ R.T + t)[:, 2] <= 1e-3):
            return None
        q = self._raw(project_points(self.object_points, R, t, intr), intr)
        if not is_convex(q) or edge_lengths(q).min() < cfg.min_side_px:
            return None
        if cfg.allow_cut:
            if self._visible_frac(q) < cfg.min_visible_frac:
                return None
        elif (q[:, 0].min() < m - 0.5 or q[:, 1].min() < m - 0.5
              or q[:, 0].max() > W - 0.5 - m or q[:, 1].max() > H - 0.5 - m):
            return None
        return R, t

    def _visible_frac(self, quad: np.ndarray) -> float:
        W, H = self.config.image_size
        rect = np.array([[-0.5, -0.5], [W - 0.5, -0.5], [W - 0.5, H - 0.5], [-0.5, H - 0.5]], np.float32)
        area, _ = cv2.intersectConvexConvex(quad.astype(np.float32), rect)
        return float(area) / max(float(shoelace_area(quad)), 1e-9)

    # -------------------------------------------------------------- drawing
    def _background(self, rng) -> np.ndarray:
        cfg = self.config
        W, H = cfg.image_size
        if cfg.flat_background:
            return np.full((H, W, 3), 0.5, np.float32)
        if self.photos is not None and rng.random() < cfg.background_photo_prob:
            img = self.photos.crop(rng, W, H)
        else:
            img = bg.procedural_background(rng, W, H)
        return img.astype(np.float32) * np.float32(1 / 255)

    def _picture(self, rng, w: int, h: int) -> np.ndarray:
        """A distractor/occluder texture, BGR uint8 (never the marker)."""
        kind = rng.random()
        if self.photos is not None and kind < 0.3:
            return self.photos.crop(rng, w, h, min_frac=0.15)
        if kind < 0.65:
            return bg.procedural_picture(rng, w, h)
        fn = (bg.wood, bg.tiles, bg.noise_texture, bg.wall)[int(rng.integers(4))]
        return np.clip(fn(rng, w, h), 0, 255).astype(np.uint8)

    def _draw_distractors(self, canvas: np.ndarray, rng) -> None:
        cfg = self.config
        W, H = cfg.image_size
        for _ in range(int(rng.integers(cfg.distractors[0], cfg.distractors[1] + 1))):
            size = math.exp(rng.uniform(math.log(0.06), math.log(0.5))) * max(W, H)
            aspect = math.exp(rng.uniform(-0.7, 0.7))
            w, h = size * math.sqrt(aspect), size / math.sqrt(aspect)
            rot = rng.uniform(-4, 4) if rng.random() < 0.6 else rng.uniform(-180, 180)
            quad = jitter_quad(rng, rng.uniform(-0.1, 1.1) * W, rng.uniform(-0.1, 1.1) * H, w, h,
                               rot, rng.uniform(0.0, 0.12))
            tex = self._picture(rng, int(np.clip(w, 8, 224)), int(np.clip(h, 8, 224)))  # warps upsample larger ones
            if rng.random() < 0.3:
                frame_tex = np.full((4, 4, 3), rng.uniform(0, 255, 3), np.uint8)
                fr = warp_to_quad_fast(frame_tex, scale_quad(quad, 1 + rng.uniform(0.04, 0.15)), W, H)
                if fr is not None:
                    if rng.random() < cfg.shadow_prob:
                        drop_shadow(canvas, fr, rng)
                    blend(canvas, fr)
            patch = warp_to_quad_fast(tex, quad, W, H)
            if patch is not None:
                if rng.random() < cfg.shadow_prob:
                    drop_shadow(canvas, patch, rng)
                blend(canvas, patch)

    def _project(self, pose: dict, intr, grow_m: float = 0.0) -> np.ndarray:
        wm, hm = self.width_m + 2 * grow_m, self.height_m + 2 * grow_m
        return project_points(marker_object_points(wm, hm), pose["R"], pose["t"], intr)

    def _in_front(self, pose: dict, grow_m: float) -> bool:
        """Whether the marker's outline grown by ``grow_m`` (a picture frame around it) lies well in
        front of the camera (a large marker seen close and steeply may have its frame beside or
        behind the camera: then no frame is drawn)."""
        pts = marker_object_points(self.width_m + 2 * grow_m, self.height_m + 2 * grow_m)
        z = (pts @ np.asarray(pose["R"]).T + np.asarray(pose["t"]).reshape(1, 3))[:, 2]
        return bool(np.all(z > 0.2 * float(np.asarray(pose["t"])[2])))

    def _draw_marker(self, canvas: np.ndarray, rng, pose: dict, intr) -> Patch | None:
        cfg = self.config
        W, H = cfg.image_size
        quad = self._project(pose, intr)
        ss = int(cfg.supersample)
        shadow_src = None
        margin = rng.uniform(0.03, 0.12) * min(self.width_m, self.height_m)
        if rng.random() < cfg.frame_prob and self._in_front(pose, margin):
            colour = tuple(bg.wall_color(rng) / 255.0) if rng.random() < 0.5 else tuple(rng.uniform(0, 1, 3))
            fq = self._project(pose, intr, margin)
            wood_tex = to_tensor(np.clip(bg.wood(rng, 64, 64), 0, 255).astype(np.uint8)) if rng.random() < 0.35 else None
            frame = warp_to_quad(wood_tex, fq, W, H, color=colour, supersample=ss)
            layers = [frame]
            if rng.random() < 0.4:  # passe-partout (mat) between frame and picture
                mat_col = tuple(np.clip(rng.uniform(0.75, 1.0) + rng.normal(0, 0.03, 3), 0, 1))
                layers.append(warp_to_quad(None, self._project(pose, intr, margin * rng.uniform(0.3, 0.7)),
                                           W, H, color=mat_col, supersample=ss))
            shadow_src = frame
        else:
            layers = []
        level = self._level_for((quad + 0.5) * ss - 0.5)
        patch = warp_to_quad(level, quad, W, H, supersample=ss)
        if rng.random() < cfg.shadow_prob:
            src = shadow_src if shadow_src is not None else patch
            if src is not None:
                drop_shadow(canvas, src, rng)
        for layer in layers:
            if layer is not None:
                blend(canvas, layer)
        if patch is not None:
            blend(canvas, patch)
        return patch

    def _level_for(self, quad: np.ndarray):
        """Smallest pyramid level at least as large as the projected marker (anti-aliasing)."""
        e = edge_lengths(quad)
        pw, ph = max(e[0], e[2]), max(e[1], e[3])
        for lvl in reversed(self.levels):
            if lvl.shape[-1] >= pw and lvl.shape[-2] >= ph:
                return lvl
        return self.levels[0]

    def _occlude(self, canvas: np.ndarray, rng, marker: Patch, quad: np.ndarray) -> float:
        """Cover part (<= max_occluded_frac of the area) of the marker; return the covered share."""
        cfg = self.config
        W, H = cfg.image_size
        area = float(marker.alpha.sum())
        if area < 4:
            return 0.0
        e = int(rng.integers(4))
        anchor = quad[e] + rng.random() * (quad[(e + 1) % 4] - quad[e])
        size0 = rng.uniform(0.3, 0.8) * math.sqrt(area)
        anchor = anchor + rng.normal(0.0, 0.15 * size0, 2)
        blob = rng.random() < 0.5
        tex = self._picture(rng, int(np.clip(size0, 8, 256)), int(np.clip(size0, 8, 256)))
        for k in range(6):
            size = size0 * 0.7 ** k
            if blob:
                occ = polygon_patch(rng, anchor[0], anchor[1], size, W, H, tex)
            else:
                occ = warp_to_quad_fast(tex, jitter_quad(rng, anchor[0], anchor[1], size,
                                                               size * rng.uniform(0.4, 1.5),
                                                               rng.uniform(-180, 180), 0.1), W, H)
            if occ is None:
                continue
            frac = _overlap(marker, occ) / area
            if 0.0 < frac <= cfg.max_occluded_frac:
                blend(canvas, occ)
                return frac
        return 0.0

    # ------------------------------------------------------------ rendering
    def _render(self, poses, rng, intrinsics, absent: bool, damage: bool, distractors: bool):
        cfg = self.config
        W, H = cfg.image_size
        intr = np.asarray(intrinsics, np.float64).reshape(-1)
        if intr.shape != (4,) or not np.all(np.isfinite(intr)) or intr[0] <= 0 or intr[1] <= 0:
            raise InputError(f"intrinsics: expected finite (fx, fy, cx, cy) with fx, fy > 0, got {intrinsics!r}")
        label = {"width": W, "height": H, "fx": float(intr[0]), "fy": float(intr[1]), "cx": float(intr[2]),
                 "cy": float(intr[3]), "hfov_deg": hfov_from_focal(float(intr[0]), W)}
        if not absent and not poses:
            raise InputError("render: poses is empty (pass absent=True for a scene without the marker)")
        lens = self._lens(intr)
        if lens is None:
            canvas, occluded = self._compose(poses, rng, intr, absent, distractors)
        else:  # drawn for the ideal camera on a canvas that holds the whole raw view, then through the lens
            mx, my = self._lens_margin(lens)
            with self._canvas_size(W + 2 * mx, H + 2 * my):
                canvas, occluded = self._compose(poses, rng, intr + np.array([0.0, 0.0, mx, my]), absent,
                                                 distractors)
            canvas = _through_lens(canvas, lens, mx, my)
            label["dist"] = list(lens.dist)
        if not absent:
            quad = self._raw(self._project(poses[0], intr), intr)
            label.update(angles_from_pose(poses[0]["R"], poses[0]["t"]))
            label["corners_px"] = quad.tolist()
            label["min_side_px"] = float(edge_lengths(quad).min())
            label["occluded_frac"] = float(occluded)
            label["visible_frac"] = round(min(1.0, self._visible_frac(quad)), 6)
        else:
            label = {"absent": True, **label}
        if damage:
            params = sample_photometric(rng, cfg)
            img, jpeg = apply_photometric(canvas, params, rng, self.noise_bank)
            label.update(jpeg_quality=params.jpeg_quality, blur_sigma_px=params.blur_sigma,
                         motion_blur_px=params.motion_len, noise_sigma=params.noise_sigma)
        else:
            img, jpeg = to_u8(canvas), None
            label["jpeg_quality"] = None
        return img, label, jpeg

    def _compose(self, poses, rng, intr, absent: bool, distractors: bool):
        """The undamaged canvas (float32 BGR, the config's image size) and the occluded share."""
        cfg = self.config
        canvas = self._background(rng)
        if distractors:
            self._draw_distractors(canvas, rng)
        occluded = 0.0
        if not absent:
            patch = None
            for i in reversed(range(len(poses))):  # decoys first, the labelled marker on top
                p = self._draw_marker(canvas, rng, poses[i], intr)
                if i == 0:
                    patch = p
            if distractors and patch is not None and rng.random() < cfg.occlusion_prob:
                occluded = self._occlude(canvas, rng, patch, self._project(poses[0], intr))
        return canvas, occluded

    @contextlib.contextmanager
    def _canvas_size(self, width: int, height: int):
        """Draw on a ``width`` x ``height`` canvas meanwhile (the lens' ideal view is larger)."""
        cfg = self.config
        self.config = replace(cfg, image_size=(int(width), int(height)))
        try:
            yield
        finally:
            self.config = cfg

    @staticmethod
    def _lens_margin(lens: Camera) -> tuple[int, int]:
        """Margins (px, each side) of the ideal canvas that holds every raw pixel's ideal place
        (at most half the frame each side)."""
        W, H = lens.size
        t = np.linspace(0.0, 1.0, 33)
        border = np.concatenate([np.c_[t * (W - 1), 0 * t], np.c_[t * (W - 1), 0 * t + H - 1],
                                 np.c_[0 * t, t * (H - 1)], np.c_[0 * t + W - 1, t * (H - 1)]])
        u = lens.undistort_points(border)
        mx = max(0.0, -u[:, 0].min(), u[:, 0].max() - (W - 1)) + 2
        my = max(0.0, -u[:, 1].min(), u[:, 1].max() - (H - 1)) + 2
        return int(min(math.ceil(mx), W // 2)), int(min(math.ceil(my), H // 2))

    def render(self, poses: list[dict], rng: np.random.Generator, *, intrinsics, absent: bool = False,
               damage: bool = True, distractors: bool = True) -> tuple[np.ndarray, dict]:
        """Draw the marker at every pose (``{"R": (3, 3), "t": (3,)}``; ``poses[0]`` is labelled).

        ``intrinsics``: ``(fx, fy, cx, cy)``. ``distractors=False`` drops distractor pictures and
        occluders; ``damage=False`` skips the camera damage and JPEG. Returns
        ``(BGR uint8 (H, W, 3), label dict)`` (conventions' keys plus ``min_side_px``,
        ``occluded_frac``, ``visible_frac``, ``jpeg_quality``; ``{"absent": true, ...}`` when absent).
        """
        img, label, _ = self._render(poses, rng, intrinsics, absent, damage, distractors)
        return img, label

    def _index_args(self, index: int):
        rng = np.random.default_rng([self.seed, int(index)])
        absent = bool(rng.random() < self.config.absent_fraction)
        pose = self.sample_pose(rng)
        return rng, pose, absent

    def render_index(self, index: int) -> tuple[np.ndarray, dict]:
        """Scene number ``index``: deterministic per ``(seed, index)``, so workers can split a dataset."""
        rng, pose, absent = self._index_args(index)
        img, label, _ = self._render([pose], rng, pose["intrinsics"], absent, True, True)
        return img, label

    def render_index_jpeg(self, index: int) -> tuple[bytes, dict]:
        """Like :meth:`render_index` but returns the JPEG file bytes (what a dataset stores)."""
        rng, pose, absent = self._index_args(index)
        _, label, jpeg = self._render([pose], rng, pose["intrinsics"], absent, True, True)
        return jpeg, label


def _through_lens(canvas: np.ndarray, lens: Camera, mx: int, my: int, step: int = 8) -> np.ndarray:
    """The raw frame (the lens' size) of an ideal-camera ``canvas`` whose pixel ``(x + mx, y + my)``
    is the ideal camera's ``(x, y)``: each raw pixel samples its ideal place (the lens inverted on
    a ``step`` px grid and interpolated; bilinear)."""
    W, H = lens.size
    gx = np.arange(0, W + step, step, dtype=np.float64)
    gy = np.arange(0, H + step, step, dtype=np.float64)
    u = lens.undistort_points(np.stack(np.meshgrid(gx, gy), -1)).astype(np.float32)
    fx, fy = np.meshgrid(np.arange(W, dtype=np.float32) / step, np.arange(H, dtype=np.float32) / step)
    mapx = cv2.remap(u[..., 0], fx, fy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) + mx
    mapy = cv2.remap(u[..., 1], fx, fy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) + my
    return cv2.remap(canvas, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def _overlap(a: Patch, b: Patch) -> float:
    """Sum over pixels of ``alpha_a * alpha_b`` (px^2)."""
    ay, ax = a.box
    by, bx = b.box
    y0, y1 = max(ay.start, by.start), min(ay.stop, by.stop)
    x0, x1 = max(ax.start, bx.start), min(ax.stop, bx.stop)
    if y1 <= y0 or x1 <= x0:
        return 0.0
    pa = a.alpha[y0 - a.y0:y1 - a.y0, x0 - a.x0:x1 - a.x0]
    pb = b.alpha[y0 - b.y0:y1 - b.y0, x0 - b.x0:x1 - b.x0]
    return float((pa * pb).sum())
