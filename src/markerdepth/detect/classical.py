"""Classical template detector: SIFT keypoints, ratio-test matching, a MAGSAC homography,
a quality gate, and a photometric (ECC) sub-pixel refinement of the homography.

The template's physical outline is its outer pixel boundary: template pixel coordinates
(-0.5, -0.5) .. (w - 0.5, h - 0.5) (origin at the top-left pixel's centre, as OpenCV). The
detected corners are that outline mapped into the frame, TL, TR, BR, BL.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from ..errors import InputError, TrainingError
from ..formats.imageio import to_gray_u8
from ..geometry.planar import (apply_homography as _apply_h, edge_lengths, picture_outline as _outline, side_lengths,
                               turn_crosses)
from .proposals import to_frame_px


@dataclass
class DetectorConfig:
    """Tunable detector settings (stored in the model file's metadata)."""

    max_template_side: int = 480  # template is resized so its longer side is at most this
    max_features: int = 2000  # SIFT features kept in a frame
    ratio: float = 0.8  # Lowe's ratio test
    ransac_px: float = 4.0  # MAGSAC threshold, pixels
    min_inliers: int = 6
    min_inlier_frac: float = 0.03  # inliers / ratio-test matches
    min_side_px: float = 8.0
    refine: bool = True  # ECC photometric refinement
    ecc_iters: int = 40
    min_ecc: float = 0.55  # minimum ECC correlation coefficient for a detection
    max_refine_shift_px: float = 6.0  # a refinement moving a corner further than this (relative to size) is refused
    equalize: bool = False  # histogram-equalise frames (strong lighting changes)
    max_frame_side: int = 1280
    matcher: str = "flann"  # approximate kd-tree matching ("bf": exact brute force, ~5x slower)
    flann_checks: int = 128
    affine_fallback: bool = True  # try an affine model + ECC when the homography fails
    min_inliers_affine: int = 5
    min_ecc_fallback: float = 0.75  # larger frames are searched downscaled, refined at full size
    contrast_threshold: float = 0.03  # SIFT contrast threshold (OpenCV default 0.04): more features on small markers
    template_levels: int = 4
    view_foreshortening: float = 0.45  # simulated oblique template views (0 disables)  # template pyramid levels described by SIFT

    @classmethod
    def from_dict(cls, d: dict | None, source: str = "DetectorConfig") -> "DetectorConfig":
        """Strictly: unknown keys and mistyped values are errors (``markerdepth.config``)."""
        from ..config import from_dict

        return from_dict(cls, d, source)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Detection:
    """Result of one detection (both detectors'). ``corners``: ``(4, 2)`` float64 raw frame px
    (TL, TR, BR, BL) or None; ``ideal_corners``: the same in the ideal (undistorted) camera's
    pixels (``Ranger.detect`` fills it for both detectors; the range is computed from them);
    ``corner_cov`` / ``ideal_corner_cov``: ``(8, 8)`` px^2 covariance of the corners
    (``x0, y0, ..., y3``; the learned detector's refiner, see ``RefineResult.corner_cov``) or
    None; ``model``: how it was found (``homography``, ``affine+ecc``, ``learned/direct``,
    ``learned/turned``, ``learned/keypoints``, ``learned/track``, ...); ``copies``: the copies of
    the marker that passed every gate, ``others`` the corners of the ones not returned;
    ``downscaled``: the scale a large frame was searched at (keypoints), None when it was not."""

    found: bool
    corners: np.ndarray | None = None
    score: float = 0.0
    inliers: int = 0
    matches: int = 0
    ecc: float | None = None
    ms: float = 0.0
    reason: str = ""
    model: str = ""
    ideal_corners: np.ndarray | None = None
    corner_cov: np.ndarray | None = None
    ideal_corner_cov: np.ndarray | None = None
    copies: int = 1
    others: list = field(default_factory=list)
    downscaled: float | None = None


def _search_region(gray: np.ndarray, roi):
    """``(the part of gray to search, its offset (2,) float32)``; ``(None, None)`` when the
    region ``roi`` (x0, y0, x1, y1), clipped to the frame, is under 16 px on a side."""
    if roi is None:
        return gray, np.zeros(2, np.float32)
    H_img, W_img = gray.shape
    x0, y0, x1, y1 = (int(v) for v in roi)
    x0, y0 = max(0, x0), max(0, y0)
    x1, y1 = min(W_img, x1), min(H_img, y1)
    if x1 - x0 < 16 or y1 - y0 < 16:
        return None, None
    return gray[y0:y1, x0:x1], np.array([x0, y0], np.float32)


def _ratio_matches(knn, tp: np.ndarray, kp, same_px: float, ratio: float) -> tuple[list, list]:
    """Template and frame points of the matches that pass the ratio test against the nearest
    neighbour at another template location (the same point seen at another template scale,
    within ``same_px``, is no competitor)."""
    src, dst = [], []
    for m in knn:
        if not m:
            continue
        best = m[0]
        p0 = tp[best.trainIdx]
        second = None
        for cand in m[1:]:
            q = tp[cand.trainIdx]
            if abs(q[0] - p0[0]) + abs(q[1] - p0[1]) > same_px:
                second = cand
                break
        if second is None or best.distance < ratio * second.distance:
            src.append(p0)
            dst.append(kp[best.queryIdx].pt)
    return src, dst


def quad_ok(corners: np.ndarray, image_size: tuple[int, int], min_side: float) -> str:
    """'' when the quad is plausible, else the reason it is not."""
    if not np.all(np.isfinite(corners)):
        return "non-finite corners"
    if not np.all(turn_crosses(corners) > 0):  # TL,TR,BR,BL is clockwise on screen (y down)
        return "quad not convex or mirrored"
    sides = edge_lengths(corners)
    if sides.min() < min_side:
        return f"quad too small (shortest side {sides.min():.1f} px)"
    if sides[0] / sides[2] > 4 or sides[2] / sides[0] > 4 or sides[1] / sides[3] > 4 or sides[3] / sides[1] > 4:
        return "quad too foreshortened"
    w, h = image_size
    if np.any(np.abs(corners[:, 0] - w / 2) > 2.5 * w) or np.any(np.abs(corners[:, 1] - h / 2) > 2.5 * h):
        return "quad far outside the frame"
    return ""


class TemplateDetector:
    """Finds one planar marker, given its template image, in grey frames.

    Raises ``TrainingError`` when the template has too little texture for keypoints.
    """

    def __init__(self, template, config: DetectorConfig | None = None, name: str = "template", lazy: bool = False):
        self.config = config or DetectorConfig()
        gray = to_gray_u8(np.asarray(template), name)
        h0, w0 = gray.shape
        s = min(1.0, self.config.max_template_side / max(h0, w0))
        if s < 1.0:
            gray = cv2.resize(gray, (round(w0 * s), round(h0 * s)), interpolation=cv2.INTER_AREA)
        self.template = gray
        self.th, self.tw = gray.shape
        self.original_size = (w0, h0)
        self._name = name
        self._sift = cv2.SIFT_create(nfeatures=self.config.max_features, contrastThreshold=self.config.contrast_threshold)
        self._sift_region = cv2.SIFT_create(nfeatures=400, contrastThreshold=self.config.contrast_threshold)
        if self.config.matcher not in ("flann", "bf"):
            raise InputError(f"detector matcher {self.config.matcher!r} is not 'flann' or 'bf'")
        # matches closer than this in the template are "the same point" for the ratio test
        self._same_point_px = 0.03 * max(self.tw, self.th)
        self._level_matchers: dict[tuple[int, ...], tuple] = {}
        self._features = None  # (points, descriptors, levels, matcher): built by _index, now or on first use
        if not lazy:
            self._index()
        self.outline = _outline(self.tw, self.th)
        self._ecc_cache: dict[int, tuple[np.ndarray, float, float]] = {}

    def _index(self) -> tuple:
        """The template's keypoint index ``(points, descriptors, levels, matcher)``, built on
        first use (``lazy=True``: a runtime whose learned detector seldom falls back to
        keypoints does not pay the ~0.7 s at construction)."""
        if self._features is None:
            pts, descs, levels = self._template_features(self.template)
            if len(pts) < 20:
                raise TrainingError(
                    f"{self._name}: the template has too little texture ({len(pts)} keypoints, need 20); "
                    "use a photo of a textured object or a printed tag")
            if self.config.matcher == "flann":
                matcher = cv2.FlannBasedMatcher(dict(algorithm=1, trees=4), dict(checks=self.config.flann_checks))
            else:
                matcher = cv2.BFMatcher(cv2.NORM_L2)
            matcher.add([descs])
            cv2.setRNGSeed(12345)  # FLANN's randomised kd-trees: the same index in every process and instance
            matcher.train()
            self._features = (pts, descs, levels, matcher)
        return self._features

    @property
    def t_pts(self) -> np.ndarray:
        """(N, 2) template pixel positions of the keypoint index's features."""
        return self._index()[0]

    @property
    def t_desc(self) -> np.ndarray:
        return self._index()[1]

    @property
    def t_level(self) -> np.ndarray:
        """(N,) template pyramid level (scale 0.5 ** level) of each feature."""
        return self._index()[2]

    @property
    def _matcher(self):
        return self._index()[3]

    def _template_features(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """SIFT features of the template at several scales (1, 1/2, 1/4, 1/8) and, at each,
        under simulated foreshortening (ASIFT-style views), in template pixel coordinates.

        A far marker shows only the coarse structure, which the downscaled copies describe as
        it appears in the frame; a steeply viewed one is matched by the foreshortened views.
        """
        pts, descs, lvls = [], [], []
        h, w = gray.shape
        for level in range(self.config.template_levels):
            s = 0.5 ** level
            if min(w, h) * s < 24:
                break
            img = gray if level == 0 else cv2.resize(gray, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
            sx, sy = img.shape[1] / w, img.shape[0] / h
            # template px -> level px
            S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
            for V in self._views(img.shape[1], img.shape[0]):
                view = img if V is None else cv2.warpPerspective(img, V, (img.shape[1], img.shape[0]),
                                                                 flags=cv2.INTER_AREA, borderMode=cv2.BORDER_REPLICATE)
                kp, desc = self._sift.detectAndCompute(view, None)
                if desc is None or not kp:
                    continue
                p = np.float64([k.pt for k in kp])
                M = np.linalg.inv(S) if V is None else np.linalg.inv(V @ S)
                p = _apply_h(M, p)
                keep = (p[:, 0] > -0.5) & (p[:, 0] < w - 0.5) & (p[:, 1] > -0.5) & (p[:, 1] < h - 0.5)
                pts.append(p[keep].astype(np.float32))
                descs.append(desc[keep])
                lvls.append(np.full(int(keep.sum()), level, np.int16))
        if not pts:
            return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), np.zeros(0, np.int16)
        return np.concatenate(pts), np.concatenate(descs), np.concatenate(lvls)

    def _views(self, w: int, h: int) -> list:
        """Homographies of simulated oblique views of a ``w`` x ``h`` image (None = as is):
        the far edge shrunk to ``1 - k`` of its length, left/right/top/bottom."""
        out = [None]
        k = self.config.view_foreshortening
        if k <= 0:
            return out
        src = np.float32([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]])
        dx, dy = 0.5 * k * (w - 1), 0.5 * k * (h - 1)
        sq = 1.0 - 0.5 * k  # the foreshortened direction also compresses
        for far in ("left", "right", "top", "bottom"):
            d = src.copy()
            if far in ("left", "right"):
                d[:, 0] = (d[:, 0] - (w - 1) / 2) * sq + (w - 1) / 2
                i = (0, 3) if far == "left" else (1, 2)
                d[i[0], 1] += dy
                d[i[1], 1] -= dy
            else:
                d[:, 1] = (d[:, 1] - (h - 1) / 2) * sq + (h - 1) / 2
                i = (0, 1) if far == "top" else (3, 2)
                d[i[0], 0] += dx
                d[i[1], 0] -= dx
            out.append(cv2.getPerspectiveTransform(src, d).astype(np.float64))
        return out

    # ------------------------------------------------------------------ public
    def detect(self, image, roi: tuple[int, int, int, int] | None = None) -> Detection:
        """Detect the marker in ``image`` (grey or colour array). ``roi`` = (x0, y0, x1, y1) limits
        the keypoint search (tracking); corners are in full-frame pixels.

        Frames whose longer side exceeds ``config.max_frame_side`` are searched on a
        downscaled copy; the homography is then refined (ECC) on the full-resolution frame.
        """
        t0 = time.perf_counter()
        gray = to_gray_u8(np.asarray(image))
        h, w = gray.shape
        s = self.config.max_frame_side / max(h, w)
        if s < 1.0:
            small = cv2.resize(gray, (max(16, round(w * s)), max(16, round(h * s))), interpolation=cv2.INTER_AREA)
            sx, sy = small.shape[1] / w, small.shape[0] / h
            sroi = None if roi is None else (roi[0] * sx, roi[1] * sy, roi[2] * sx, roi[3] * sy)
            det = self._detect(small, sroi)
            if det.found:
                c = to_frame_px(det.corners, sx, sy)
                H = cv2.getPerspectiveTransform(self.outline.astype(np.float32), c.astype(np.float32))
                refined, ecc = self.refine_ecc(gray, H, c) if self.config.refine else (None, det.ecc)
                det.corners = c if refined is None else refined
                det.ecc = det.ecc if ecc is None else ecc
                det.downscaled = float(s)
        else:
            det = self._detect(gray, roi)
        det.ms = (time.perf_counter() - t0) * 1000.0
        return det

    def detect_near(self, gray: np.ndarray, corners: np.ndarray, pad: float = 0.5, max_marker_px: float = 128.0,
                    refine: bool = True, level_match: bool = True) -> Detection:
        """Keypoint detection in the region around an approximate quad ``corners`` ((4, 2) px).

        The region (the quad's box grown by ``pad`` times its size) is cut out and shrunk so the
        marker spans at most ``max_marker_px``, which bounds the keypoint work whatever the
        marker's size; the homography found there is mapped back to the full frame and, with
        ``refine``, refined (ECC) on it. With ``level_match`` only the template features within a
        factor of about 2 of the marker's scale there are matched (exactly). Corners are
        full-frame pixels.
        """
        t0 = time.perf_counter()
        c = np.asarray(corners, np.float64).reshape(4, 2)
        lo, hi = c.min(0), c.max(0)
        ext = float(max(hi - lo))
        H_img, W_img = gray.shape
        x0, y0 = (int(max(0, np.floor(v))) for v in lo - pad * ext - 8)
        x1, y1 = int(min(W_img, np.ceil(hi[0] + pad * ext + 8))), int(min(H_img, np.ceil(hi[1] + pad * ext + 8)))
        if x1 - x0 < 16 or y1 - y0 < 16:
            return Detection(False, reason="empty search region")
        s = min(1.0, max_marker_px / max(ext, 1.0))
        crop = gray[y0:y1, x0:x1]
        if s < 1.0:
            crop = cv2.resize(crop, (max(16, round((x1 - x0) * s)), max(16, round((y1 - y0) * s))),
                              interpolation=cv2.INTER_AREA)
        sx, sy = crop.shape[1] / (x1 - x0), crop.shape[0] / (y1 - y0)
        # template levels within a factor ~2 of the marker's scale in the region
        rel = max(ext * s, 1.0) / max(self.tw, self.th)
        lv = -np.log2(rel)
        levels = tuple(int(v) for v in range(self.config.template_levels) if abs(v - lv) <= 1.0)
        if not levels or not np.isin(self.t_level, levels).any():
            levels = (int(self.t_level.max()),)
        det = self._detect(crop, None, refine=False, levels=levels if level_match else None)
        if det.found:
            q = to_frame_px(det.corners, sx, sy) + np.array([x0, y0], np.float64)
            det.corners = q
            if refine and self.config.refine:
                H = cv2.getPerspectiveTransform(self.outline.astype(np.float32), q.astype(np.float32))
                refined, ecc = self.refine_ecc(gray, H.astype(np.float64), q)
                need = self.config.min_ecc_fallback if det.model == "affine+ecc" else self.config.min_ecc
                if refined is None or ecc is None or ecc < need:
                    det = Detection(False, inliers=det.inliers, matches=det.matches, ecc=ecc,
                                    reason=f"photometric check failed (ecc {ecc if ecc is None else round(ecc, 3)})")
                else:
                    det.corners, det.ecc = refined, ecc
        det.ms = (time.perf_counter() - t0) * 1000.0
        return det

    # ----------------------------------------------------------------- private
    def _level_matcher(self, levels: tuple[int, ...]):
        """(exact matcher, feature indices) over the template features of ``levels`` (cached)."""
        key = tuple(sorted(set(int(v) for v in levels)))
        if key not in self._level_matchers:
            idx = np.nonzero(np.isin(self.t_level, key))[0]
            m = cv2.BFMatcher(cv2.NORM_L2)
            m.add([self.t_desc[idx]])
            m.train()
            self._level_matchers[key] = (m, idx)
        return self._level_matchers[key]

    def _detect(self, gray: np.ndarray, roi, refine: bool | None = None, levels: tuple[int, ...] | None = None
                ) -> Detection:
        """Keypoints, matching, homography, gates (and ECC unless ``refine`` is False).
        ``levels``: match only the template features of these pyramid levels (region search,
        where the marker's scale is known), with an exact matcher and fewer frame features."""
        cfg = self.config
        H_img, W_img = gray.shape
        search, offset = _search_region(gray, roi)
        if search is None:
            return Detection(False, reason="empty search region")
        if cfg.equalize:
            search = cv2.equalizeHist(search)
        sift = self._sift if levels is None else self._sift_region
        kp, desc = sift.detectAndCompute(search, None)
        if desc is None or len(kp) < cfg.min_inliers:
            return Detection(False, reason="too few keypoints in frame")
        if levels is None:
            knn = self._matcher.knnMatch(desc, k=4)
            tp = self.t_pts
        else:
            matcher, idx = self._level_matcher(levels)
            knn = matcher.knnMatch(desc, k=4)
            tp = self.t_pts[idx]
        src, dst = _ratio_matches(knn, tp, kp, self._same_point_px, cfg.ratio)
        n_match = len(src)
        if n_match < cfg.min_inliers:
            return Detection(False, matches=n_match, reason=f"too few matches ({n_match})")
        src = np.float32(src)
        dst = np.float32(dst) + offset
        H, n_inl, why = self._fit_homography(src, dst, n_match, (W_img, H_img))
        fallback = False
        if why and cfg.affine_fallback:
            # few or degenerate matches (small, distant markers): an affine model needs fewer
            # and is stable where perspective is weak; ECC then restores the perspective and
            # must succeed with a higher correlation than usual.
            Ha, n_aff, why_a = self._fit_affine(src, dst, (W_img, H_img))
            if not why_a:
                H, n_inl, why, fallback = Ha, n_aff, "", True
        if why:
            return Detection(False, matches=n_match, inliers=n_inl, reason=why)
        corners = _apply_h(H, self.outline)
        ecc = None
        if refine is False:
            if fallback and not cfg.refine:
                return Detection(False, matches=n_match, inliers=n_inl, reason="affine fallback needs refinement")
        elif cfg.refine:
            refined, ecc = self.refine_ecc(gray, H, corners)
            if refined is not None:
                corners = refined
            need = cfg.min_ecc_fallback if fallback else cfg.min_ecc
            if ecc is None or ecc < need or (fallback and refined is None):
                return Detection(False, matches=n_match, inliers=n_inl, ecc=ecc,
                                 reason=f"photometric check failed (ecc {ecc if ecc is None else round(ecc, 3)})")
        elif fallback:
            return Detection(False, matches=n_match, inliers=n_inl, reason="affine fallback needs refinement")
        score = (1.0 - math.exp(-n_inl / 20.0)) * (1.0 if ecc is None else float(np.clip((ecc - 0.3) / 0.6, 0, 1)))
        return Detection(True, corners=corners.astype(np.float64), score=float(score), inliers=n_inl,
                         matches=n_match, ecc=ecc, model="affine+ecc" if fallback else "homography")

    def _fit_homography(self, src, dst, n_match, size):
        """MAGSAC homography + least-squares polish; (H, inliers, '' or why not)."""
        cfg = self.config
        H, mask = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, cfg.ransac_px, maxIters=2000, confidence=0.999)
        if H is None or mask is None:
            return None, 0, "no homography"
        inl = mask.ravel().astype(bool)
        n_inl = int(inl.sum())
        if n_inl < cfg.min_inliers or n_inl < cfg.min_inlier_frac * n_match:
            return None, n_inl, f"too few inliers ({n_inl}/{n_match})"
        H2, _ = cv2.findHomography(src[inl], dst[inl], 0)
        if H2 is not None:
            H = H2
        why = quad_ok(_apply_h(H, self.outline), size, cfg.min_side_px)
        return (None if why else H), n_inl, why

    def _fit_affine(self, src, dst, size):
        """RANSAC affine model as a homography; (H, inliers, '' or why not)."""
        cfg = self.config
        A, mask = cv2.estimateAffine2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=cfg.ransac_px,
                                       maxIters=2000, confidence=0.999)
        if A is None or mask is None:
            return None, 0, "no affine model"
        n_inl = int(mask.sum())
        if n_inl < cfg.min_inliers_affine:
            return None, n_inl, f"too few affine inliers ({n_inl})"
        H = np.vstack([A, [0.0, 0.0, 1.0]])
        why = quad_ok(_apply_h(H, self.outline), size, cfg.min_side_px)
        return (None if why else H), n_inl, why

    def _scaled_template(self, scale: float) -> tuple[np.ndarray, float, float]:
        """Template resized to about ``scale`` (<= 1), cached by size; returns (img, sx, sy)."""
        tw = max(16, int(round(self.tw * scale)))
        if tw not in self._ecc_cache:
            th = max(16, int(round(self.th * tw / self.tw)))
            img = self.template if tw >= self.tw else cv2.resize(self.template, (tw, th), interpolation=cv2.INTER_AREA)
            self._ecc_cache[tw] = (img, img.shape[1] / self.tw, img.shape[0] / self.th)
        return self._ecc_cache[tw]

    def refine_ecc(self, gray: np.ndarray, H: np.ndarray, corners: np.ndarray):
        """OpenCV's ECC homography refinement of ``corners`` (4, 2) px, ``H`` template px -> frame px,
        on the template scaled near the quad's size: ``(corners or None, correlation or None)``."""
        cfg = self.config
        sides = side_lengths(np.asarray(corners))
        scale = float(np.clip(max(sides[0], sides[2]) / self.tw, 0.05, 1.0))
        # never refine on a template bigger than needed; cap work at ~160 px wide
        scale = min(scale, 160.0 / self.tw) if self.tw > 160 else scale
        tpl, sx, sy = self._scaled_template(scale)
        # template-pixel coords -> scaled-template coords: x_s = (x + 0.5) * sx - 0.5
        S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
        W0 = (H @ np.linalg.inv(S)).astype(np.float32)
        W0 /= W0[2, 2]
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, cfg.ecc_iters, 1e-4)
        try:
            ecc, W = cv2.findTransformECC(tpl, gray, W0.copy(), cv2.MOTION_HOMOGRAPHY, crit, None, 3)
        except cv2.error:
            # ECC did not converge (e.g. a flat or heavily occluded region): score the
            # unrefined homography by its correlation instead.
            return None, self._correlation(gray, W0, tpl)
        outline_s = _outline(tpl.shape[1], tpl.shape[0])
        new = _apply_h(W.astype(np.float64), outline_s)
        shift = np.abs(new - corners).max()
        if not np.all(np.isfinite(new)) or shift > max(cfg.max_refine_shift_px, 0.05 * sides.min()):
            return None, self._correlation(gray, W0, tpl)
        if quad_ok(new, (gray.shape[1], gray.shape[0]), cfg.min_side_px):
            return None, self._correlation(gray, W0, tpl)
        return new, float(ecc)

    @staticmethod
    def _correlation(gray: np.ndarray, W: np.ndarray, tpl: np.ndarray) -> float:
        """Zero-mean normalised correlation between the template and the frame warped back."""
        back = cv2.warpPerspective(gray, W.astype(np.float64), (tpl.shape[1], tpl.shape[0]),
                                   flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        a = tpl.astype(np.float32).ravel() - tpl.mean()
        b = back.astype(np.float32).ravel() - back.mean()
        den = float(np.linalg.norm(a) * np.linalg.norm(b))
        return float(a @ b / den) if den > 0 else 0.0
