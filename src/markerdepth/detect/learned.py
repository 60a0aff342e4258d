"""The learned detector: a per-marker proposer network (run by ONNX Runtime) finds candidate
quadrilaterals in a low-resolution copy of the frame, a patch network sharpens their corners,
a photometric refinement at full resolution makes each one sub-pixel and scores it; gates
decide (torch-free). See ``docs/detector.md``.

Behaviour at the edges, each tested:

* frames of any size >= 32 x 32 px: the proposer works on a copy of about 320 x 240 px (the
  frame's aspect kept), the refinement on the full frame;
* very dark frames are found (the refinement fits the gain); black, white, flat or clipped
  frames fail the photometric check: ``found`` is False with the reason;
* a marker cut by the frame edge: found (corners outside the frame extrapolated by the
  homography) when at least ``min_visible_frac`` of its area is inside and the check passes;
* two copies in view: the best-scoring one is returned, ``extra["copies"]`` counts the copies
  that passed every gate and ``extra["others"]`` holds their corners.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from ..errors import InputError
from .classical import Detection, TemplateDetector, quad_ok
from .proposals import apply_patch_correction, decode_proposals, extract_patches, to_frame_px, working_size
from .refine import QuadRefiner, RefineConfig


def default_refine_config() -> RefineConfig:
    """The refiner settings the learned detector uses. Its corners start within a few percent
    of the truth: a short smoothed first stage at full resolution (no half-resolution step),
    the frame's blur matched before the fine stage (motion streaks only when no Gaussian
    explains it to 0.97), 600 sampled pixels. Occluders: robust appearance weights before the
    first step and a correlation weighted by them; corners may move up to half the shortest
    side (proposals of foreshortened markers are that far off). Measured on 300 held-out
    scenes (``docs/detector.md``)."""
    return RefineConfig(coarse_min_side_px=1e9, deblur_after_fine=False, max_pixels=600, prefit_iters=3,
                        weighted_ecc=True, huber_iters=1, max_shift_frac=0.5, motion_below=0.97,
                        coarse_iters=4, fine_iters=6)


@dataclass
class ProposerConfig:
    """Settings of the learned detector (stored in the model file's metadata)."""

    stride: int = 8
    size_norm: float = 32.0
    work_pixels: int = 320 * 240
    min_score: float = 0.3       # centre-heatmap peak needed for a candidate
    max_candidates: int = 3      # peaks refined per frame, at most
    copy_min_score: float = 0.5  # after a marker is found, further peaks this strong are checked as copies
    patch_iters: int = 2         # passes of the patch network over each proposal
    min_ecc: float = 0.6         # refined correlation needed for a keypoint-confirmed proposal
    min_ecc_direct: float = 0.7  # correlation needed when the proposal is refined without keypoints
    region_keypoints: bool = True  # try keypoints near a proposal the direct refinement did not confirm
    region_pad: float = 0.5      # keypoint region: the proposal's box grown by this times its size
    region_marker_px: float = 96.0  # the region is shrunk so the marker spans at most this
    region_level_match: bool = True  # match only the template scales near the proposal's (measured: faster, and finds as many)
    small_side_px: float = 30.0  # quads with a shorter side need more correlation (few pixels fit by chance) ...
    small_min_ecc: float = 0.9   # ... rising linearly to this at min_side_px (0.7 -> 0.9 over 30 -> 8 px)
    min_side_px: float = 8.0
    track_min_ecc: float = 0.6   # a tracked quad (previous frame's) is kept at this correlation
    min_visible_frac: float = 0.5  # a quad mostly outside the frame is refused (extrapolated corners)
    fallback_classical: bool = False  # search the whole frame with keypoints when no proposal is confirmed (slow)
    screen_min: float = 0.3      # proposals after the first are refined only when the quick screen reaches this
    region_ecc_fallback: bool = False  # a keypoint quad the refiner refuses gets the keypoint detector's ECC (slow)
    try_rotations: bool = True   # each proposal refined is first screened with its corners relabelled by the
    # quarter turns under which the template looks alike (a tag: its border), see ``self_similar_turns``

    @classmethod
    def from_dict(cls, d: dict | None) -> "ProposerConfig":
        d = dict(d or {})
        known = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in known})

    def to_dict(self) -> dict:
        return asdict(self)


class LearnedDetector:
    """Detect one marker with a proposer network, keypoints near each proposal, and a
    photometric refiner.

    ``run_proposer(x)`` maps a ``(1, h, w, 3)`` float32 working frame to the proposer's output
    ``(12, h/8, w/8)`` with the heat as probabilities; ``run_patch(p)`` maps ``(N, 64, 64, 3)``
    canonical patches to ``(N, 8)`` corner corrections (the patch network, ``patch_iters``
    passes on the working frame). Each proposal's corners are then refined photometrically at
    full resolution (``QuadRefiner``) and must reach ``min_ecc_direct``; a proposal that fails
    is tried once more with keypoints in its region (``keypoints.detect_near``), refined the
    same way and held to ``min_ecc``. For a template that looks alike under quarter turns
    (``turns``, from :func:`self_similar_turns`) each proposal's corner labellings are screened
    first (unweighted) and the best two refined. Later proposals are screened
    (``QuadRefiner.screen``) before they are refined.
    """

    def __init__(self, run_proposer, run_patch, keypoints: TemplateDetector, refiner: QuadRefiner,
                 config: ProposerConfig | None = None):
        self.run_proposer = run_proposer
        self.run_patch = run_patch
        self.keypoints = keypoints
        self.refiner = refiner
        self.config = config or ProposerConfig()
        self.turns = self_similar_turns(refiner.template)

    def propose(self, bgr: np.ndarray) -> list[tuple[float, np.ndarray]]:
        """Candidate quads ``[(score, corners (4, 2) frame px)]``, best first: the proposer's
        peaks, each corrected by ``patch_iters`` passes of the patch network (no photometric
        refinement yet)."""
        small, scale, props = self._peaks(bgr)
        return [(s, self._corrected(small, scale, c)) for s, c in props]

    def _peaks(self, bgr: np.ndarray):
        """``(working frame, (sx, sy) frame px per working px, [(score, corners (4, 2)
        working px)])``: the proposer's peaks as decoded, best first."""
        cfg = self.config
        H, W = bgr.shape[:2]
        w, h, sx, sy = working_size(W, H, cfg.stride, cfg.work_pixels)
        small = bgr if (w, h) == (W, H) else cv2.resize(
            bgr, (w, h), interpolation=cv2.INTER_AREA if w < W else cv2.INTER_LINEAR)
        out = self.run_proposer(small[None].astype(np.float32))
        return small, (sx, sy), decode_proposals(out, cfg.stride, cfg.size_norm, cfg.min_score, cfg.max_candidates)

    def _corrected(self, small: np.ndarray, scale: tuple[float, float], corners: np.ndarray) -> np.ndarray:
        """One peak's corners ``(4, 2)`` working px after ``patch_iters`` passes of the patch
        network, in frame px (one peak at a time: most frames need only the first)."""
        c = np.asarray(corners, np.float64)[None]
        for _ in range(self.config.patch_iters):
            patches, Hs = extract_patches(small, c)
            c = apply_patch_correction(Hs, self.run_patch(patches))
        return to_frame_px(c[0], *scale)

    def _refine_direct(self, gray: np.ndarray, corners: np.ndarray, min_ecc: float):
        """Refine ``corners``; ``(corners, ecc, '', corner covariance (8, 8) or None)`` when every
        gate passes, else ``(None, ecc, why, None)``."""
        size = (gray.shape[1], gray.shape[0])
        why = quad_ok(corners, size, self.config.min_side_px)
        if why:
            return None, None, why, None
        res = self.refiner.refine(gray, corners)
        if not res.ok or res.corners is None or res.ecc is None:
            return None, res.ecc, res.reason or "refinement failed", None
        need = max(min_ecc, self._small_quad_ecc(res.corners))
        if res.ecc < need:
            return None, res.ecc, f"photometric check failed (ecc {res.ecc:.3f} < {need:.3f})", None
        why = quad_ok(res.corners, size, self.config.min_side_px)
        if not why:
            vis = visible_fraction(res.corners, size)
            if vis < self.config.min_visible_frac:
                why = f"marker mostly outside the frame ({100 * vis:.0f} % inside)"
        return (None, res.ecc, why, None) if why else (res.corners, res.ecc, "", res.corner_cov)

    def _small_quad_ecc(self, corners: np.ndarray) -> float:
        """The correlation a quad this small needs: ``small_min_ecc`` at ``min_side_px``,
        falling linearly to 0 (no extra demand) at ``small_side_px``; fewer pixels match a
        wrong region by chance more easily (measured: a 17 px quad on flat paint at 0.77)."""
        cfg = self.config
        side = float(np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1).min())
        if side >= cfg.small_side_px:
            return 0.0
        t = (cfg.small_side_px - side) / max(cfg.small_side_px - cfg.min_side_px, 1e-9)
        return cfg.min_ecc_direct + min(1.0, t) * (cfg.small_min_ecc - cfg.min_ecc_direct)

    def _confirm(self, gray: np.ndarray, corners: np.ndarray, keypoints: bool = True):
        """The proposal refined directly (for a self-similar template: its two best-screened
        corner labellings), else (``keypoints``: the first proposal only, which bounds the time
        per frame) keypoints near it. ``(corners or None, ecc, why, how, corner covariance or None)``."""
        cfg = self.config
        turns = [0]
        if cfg.try_rotations and self.turns:
            # the proposer was trained on rolls up to --max-roll: a marker that looks alike turned by
            # 90 / 180 deg further round is proposed with its corners relabelled. The relabellings
            # are screened without robust weights (with them, a tag's wrong turn refines to a
            # correlation of 0.99: the differing code cells are weighted out) and the best two refined
            sc = {k: self.refiner.screen(gray, np.roll(corners, -k, axis=0), weighted=False) for k in (0, *self.turns)}
            turns = sorted(sc, key=lambda k: -(-1.0 if sc[k] is None else sc[k]))[:2]
        why_direct = ""
        for k in turns:
            c, ecc, why, cov = self._refine_direct(gray, np.roll(corners, -k, axis=0), cfg.min_ecc_direct)
            if c is not None:
                return c, ecc, "", "direct" if k == 0 else "turned", cov
            why_direct = why_direct or why
        if not (cfg.region_keypoints and keypoints):
            return None, ecc, f"direct: {why_direct}", "", None
        det = self.keypoints.detect_near(gray, corners, pad=cfg.region_pad, max_marker_px=cfg.region_marker_px,
                                         refine=False, level_match=cfg.region_level_match)
        if det.found:
            c, ecc, why, cov = self._refine_direct(gray, det.corners, cfg.min_ecc)
            if c is not None:
                return c, ecc, "", "keypoints", cov
            if not cfg.region_ecc_fallback:
                return None, ecc, f"direct: {why_direct}; keypoints: {why}", "", None
            # the sub-pixel refiner refused the keypoint quad (occlusion, a rough affine model):
            # the keypoint detector's own ECC, with its own gate, then the refiner from there
            kd = self.keypoints
            H = cv2.getPerspectiveTransform(kd.outline.astype(np.float32), det.corners.astype(np.float32))
            rc, recc = kd._refine(gray, H.astype(np.float64), det.corners)
            need = kd.config.min_ecc_fallback if det.extra.get("model") == "affine+ecc" else kd.config.min_ecc
            if rc is not None and recc is not None and recc >= need:
                c, ecc, _, cov = self._refine_direct(gray, rc, cfg.min_ecc)
                return (c, ecc, "", "keypoints", cov) if c is not None else (rc, recc, "", "keypoints+ecc", None)
        return None, ecc, f"direct: {why_direct}; keypoints: {det.reason or 'refinement refused'}", "", None

    def detect(self, image: np.ndarray, hint: np.ndarray | None = None) -> Detection:
        """Detect the marker in a BGR (or grey) frame. ``hint``: the previous frame's corners
        ``(4, 2)``, refined first (tracking); the proposer runs when that fails."""
        t0 = time.perf_counter()
        img = np.asarray(image)
        if img.ndim == 2:
            bgr, gray = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), img
        elif img.ndim == 3 and img.shape[2] == 3:
            bgr, gray = img, cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        else:
            raise InputError(f"image: expected (H, W) grey or (H, W, 3) BGR, got shape {img.shape}")
        if img.dtype != np.uint8:
            raise InputError(f"image: expected uint8 pixels, got {img.dtype}")
        if hint is not None:
            c, ecc, _, cov = self._refine_direct(gray, np.asarray(hint, np.float64).reshape(4, 2),
                                                 self.config.track_min_ecc)
            if c is not None:
                return self._found(c, ecc, 1.0, [], t0, "track", cov)
        small, scale, props = self._peaks(bgr)
        accepted, reasons = [], [] if props else ["no proposal above the score threshold"]
        for score, raw in props:
            if accepted and score < self.config.copy_min_score:
                break  # one marker found; weaker peaks are not looked at as copies
            corners = self._corrected(small, scale, raw)
            if any(np.linalg.norm(corners.mean(0) - a[1].mean(0)) < 0.3 * _size(a[1]) for a in accepted):
                continue  # a second peak on the marker already found
            first = not reasons and not accepted
            if not first and self.config.screen_min > 0:
                sc = self.refiner.screen(gray, corners)
                if sc is None or sc < self.config.screen_min:
                    reasons.append(f"screen {0.0 if sc is None else sc:.2f} < {self.config.screen_min:.2f}")
                    continue
            c, ecc, why, how, cov = self._confirm(gray, corners, keypoints=first)
            if c is None:
                reasons.append(why)
                continue
            if any(np.linalg.norm(c.mean(0) - a[1].mean(0)) < 0.5 * _size(a[1]) for a in accepted):
                continue  # the same marker proposed twice
            accepted.append((ecc * score, c, ecc, score, how, cov))
        if not accepted and self.config.fallback_classical:
            det = self.keypoints.detect(gray)
            if det.found:
                c, ecc, _, cov = self._refine_direct(gray, det.corners, self.config.min_ecc)
                if c is None:
                    c, ecc = det.corners, det.ecc
                return self._found(c, ecc, det.score, [], t0, "classical", cov)
            reasons.append(f"classical: {det.reason}")
        if not accepted:
            return Detection(False, reason="; ".join(reasons[:2]), ecc=None, ms=(time.perf_counter() - t0) * 1000)
        accepted.sort(key=lambda a: -a[0])
        _, c, ecc, score, how, cov = accepted[0]
        return self._found(c, ecc, score, [a[1] for a in accepted[1:]], t0, how, cov)

    @staticmethod
    def _found(corners, ecc, score, others, t0, mode, cov=None) -> Detection:
        conf = float(score) * float(np.clip((ecc - 0.3) / 0.6, 0.0, 1.0))
        extra = {"model": f"learned/{mode}", "copies": 1 + len(others)}
        if cov is not None:
            extra["corner_cov"] = cov  # (8, 8) frame px^2, see RefineResult.corner_cov
        if others:
            extra["others"] = [np.round(o, 3).tolist() for o in others]
        return Detection(True, corners=np.asarray(corners, np.float64), score=conf, ecc=float(ecc),
                         ms=(time.perf_counter() - t0) * 1000, extra=extra)


def self_similar_turns(template: np.ndarray, min_corr: float = 0.3) -> tuple[int, ...]:
    """The quarter turns ``k`` (1, 2, 3: 90, 180, 270 deg clockwise relabellings of the corners)
    under which ``template`` (grey or BGR uint8) correlates with itself at ``min_corr`` or more
    (zero-mean normalised, on a 64 px copy): 1 and 3 only for a square-ish template (aspect
    within 10 %). A tag's border makes it alike under every turn; a photograph under none."""
    g = template if template.ndim == 2 else cv2.cvtColor(template, cv2.COLOR_BGR2GRAY)
    h, w = g.shape[:2]
    square = abs(w / h - 1.0) <= 0.1
    small = cv2.resize(g, (64, 64) if square else (64, max(8, round(64 * h / w))),
                       interpolation=cv2.INTER_AREA).astype(np.float64)
    small -= small.mean()
    norm = float((small * small).sum())
    if norm <= 0:
        return ()
    out = []
    for k in ((1, 2, 3) if square else (2,)):
        rot = np.rot90(small, -k)  # clockwise: the template's corner k lands where TL was
        if float((small * rot).sum()) / norm >= min_corr:
            out.append(k)
    return tuple(out)


def visible_fraction(corners: np.ndarray, size: tuple[int, int]) -> float:
    """Share of the quad's area inside the ``(W, H)`` frame (its outer pixel boundary)."""
    W, H = size
    quad = np.asarray(corners, np.float32).reshape(4, 2)
    area = float(cv2.contourArea(quad))
    if area <= 0:
        return 0.0
    frame = np.float32([[-0.5, -0.5], [W - 0.5, -0.5], [W - 0.5, H - 0.5], [-0.5, H - 0.5]])
    inter, _ = cv2.intersectConvexConvex(quad, frame)
    return float(inter) / area


def _size(corners: np.ndarray) -> float:
    return float(np.linalg.norm(corners.max(0) - corners.min(0)))
