"""Sub-pixel photometric refinement of a marker's quadrilateral (NumPy + OpenCV, torch-free).

Given approximate corners (from a coarse proposer or a keypoint homography), :class:`QuadRefiner`
aligns the template to the frame under a homography and returns the refined corners and a
correlation score (the false-alarm check).

Method: inverse-compositional Gauss-Newton (Baker & Matthews) on the template, coarse to fine:

* the frame's neighbourhood of the quad is area-downscaled when the marker's longer side exceeds
  ``RefineConfig.max_side_px``; the template is taken from an area-averaged pyramid (sqrt(2)
  steps; optionally anti-aliased, ``RefineConfig.level_antialias``) at the first level at least as
  large as the marker there (the frame is interpolated, never aliased), smoothed a little more to
  match the frame's coarser pixels;
* both are smoothed by the same Gaussian at each stage; the fit runs on an even pseudo-random
  subsample of at most ``max_pixels`` template pixels (cost independent of the marker's size);
* a rim inside the outline, measured in *frame* pixels (plus the smoothing's and the blur's
  reach), is left out: there the frame mixes the marker with its background (anti-aliasing,
  blur), which otherwise shrinks the quad;
* appearance: per pixel ``frame = sum_c (a_c T_c + q_c T_c^2) + b + c x + d y`` over the
  template's channels (grey, or BGR so that a colour cast cannot bias the fit), i.e. gain, tone
  curve and a linear illumination gradient, solved jointly with the geometry each iteration
  (appearance cannot leak into the geometry); Huber, then Tukey weights (occluders, glare),
  optionally fitted on the appearance alone before the first step (``prefit_iters``, started
  from the least median of random subsets' fits: ``prefit_subsets``) and used
  to weight the final correlation (``weighted_ecc``): the learned detector's settings;
* blur: after the fine stage the frame's blur is estimated (a Gaussian of continuous sigma,
  folded into the template's smoothing, or a linear motion streak from a small bank) by the
  correlation it gives, and the fit is repeated with the template blurred alike and the rim
  widened by the blur's reach (a symmetric blur mismatch otherwise biases the fit at the mask's
  border, and the motion-blurred edge is contaminated over half the streak).

* the gated stages' corners are held to their start by a weak Gaussian prior (MAP,
  ``corner_prior_frac``: 5 % of the start's shortest side, weighed by the residuals' robust
  scale; the corner covariance stays the data's): a corner that no pixel pins down (under an
  occluder) stays near the proposal instead of running off with the occluder's texture;

* :meth:`QuadRefiner.polish`: the one fit a detector keeps is fitted once more, without the
  prior, on ``polish_pixels`` (2000) template pixels, its gain allowed to vary linearly over the marker
  (``gain_gradient``: light falls off across a surface and multiplies its reflectance; the
  additive gradient alone leaves 0.1-2.7 px of corner error under a 30 % gain ramp). The stages'
  600 pixels leave a sampling error of about 0.25 px RMS on the corners of held-out sequences,
  2000 about 0.13 px. The learned detector polishes only the fit it returns; its correlation
  and gates are the unpolished fit's (a gain gradient in the gated stages let 3 more of 5000
  hard absent scenes through). Its template levels are anti-aliased and the frame's bilinear
  sampling modelled (``polish_level_antialias``, ``polish_interp_var``): the plain area-averaged
  levels leave a keystone bias of 0.1-0.3 px on markers under about 60 px, a tilt of degrees.

:meth:`QuadRefiner.screen` scores corners as given (no alignment), for a cheap look at a weak
candidate or at the turns of a self-similar marker.

Pixel convention (the project's): the marker's physical outline is the template's outer pixel
boundary, template pixel coordinates ``(-0.5, -0.5) .. (w - 0.5, h - 0.5)``, mapped into the
frame by the homography; corners are TL, TR, BR, BL, ``(4, 2)`` float pixels.
"""
from __future__ import annotations

import functools
import math
import time
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from ..errors import InputError
from ..geometry.planar import (apply_homography as apply_h, edge_lengths, homography_4pt, picture_outline as outline,
                               side_lengths, turn_crosses)
from ._refine_core import (EDGE_SHARE, N_AFFINE, Level, antialiased_level, blur_bank, edge_distance, lsq, lsq_normal,
                           scale_px, two_level)


@dataclass
class RefineConfig:
    """Tunable refiner settings; the defaults are the runtime's (the learned detector's: its
    corners start within a few percent of the truth). :meth:`coarse_start` gives the settings
    for starts further off (a coarse half-resolution stage first, more iterations).

    The defaults: a short smoothed first stage at full resolution (no half-resolution step), the
    frame's blur matched before the fine stage (motion streaks only when no Gaussian explains it
    to 0.97), 600 sampled pixels. Occluders: robust appearance weights before the first step, a
    correlation weighted by them, and a weak prior holding each corner to its start (a corner no
    pixel pins down cannot run off with an occluder's texture); corners may move up to half the
    shortest side (proposals of foreshortened markers are that far off). Measured on 300 held-out
    scenes (``docs/detector.md``).
    """

    max_side_px: int = 160         # larger markers are fitted area-downscaled by round(longer side / this)
    max_pixels: int = 600          # Gauss-Newton on at most this many template pixels (even subsample)
    coarse_pixels: int = 600       # ... in the coarse stage
    rim_px: float = 1.5            # frame px inside the outline left out (anti-aliased edge)
    coarse_min_side_px: float = 1e9  # a half-resolution stage first when the marker is at least this big
    coarse_sigma: float = 1.0      # smoothing (template px) of the coarse stage (x 2 without the half step)
    fine_sigma: float = 0.6        # smoothing (template px) of the fine stage
    match_blur: float = 0.25       # extra template variance per ((level / frame scale)^2 - 1)
    # The frame is sampled bilinearly at the template's pixels, at every phase between the frame's
    # pixel centres: on average a smoothing of 1/6 frame px^2 per axis (u (1 - u) at phase u).
    # match_blur covers the part that grows with the scale ratio; interp_var (template px^2 at a
    # ratio of 1, scaled by min(ratio^2, 1)) adds the rest, 1/6 in full. level_antialias: the
    # template pyramid's anti-aliasing Gaussian (level px; 0: plain area averages). Both off by
    # default (measured, round 19, docs/detector.md: together they take the keystone bias of ideal
    # sharp frames 54-100 px wide from 0.03-0.14 px to within 0.045 px and their corner RMS from
    # 0.031-0.049 to 0.022-0.030 px, issue 14's 3 m paths from 4.8-8.0 to 3.0-5.1 %, the same
    # false alarms on 2 x 5000 hard absent scenes; but on 300 held-out scenes of the one-sample
    # renderer 94.7 -> 94.0 % detected)
    interp_var: float = 0.0
    level_antialias: float = 0.0
    # The polish's own values of the two, on by default: the polish refits the one fit kept after
    # every gate, so they change its corners, never what is detected (round 21, docs/detector.md:
    # the keystone bias of 53-59 px markers 0.23-0.32 -> 0.11-0.22 px, issue 14's 3 m paths
    # 4.8-8.1 -> 3.9-7.2 %, held-out corners 0.19 -> 0.18 px, detection unchanged)
    polish_interp_var: float = 1.0 / 6.0
    polish_level_antialias: float = 0.5
    coarse_iters: int = 4
    corner_prior_frac: float = 0.05  # the gated stages' corners held to their start by a Gaussian prior whose sigma is
    corner_prior_px: float = 1.0     # ... this share of the start quad's shortest side, at least this many px (frac 0:
    # none). Measured (rounds 21-22, docs/detector.md): 300 held-out scenes 287 -> 291 found (the runaway fits of
    # occluded small markers), 2 x 5000 hard absent scenes 1 + 2 -> 0 + 1 false alarms, real photos and tags as before,
    # ~5 % per frame. Where the appearance model misses the light (a 30 % gain ramp) the prior holds a gated fit up to
    # 4.6 px off (2.5 without): the polish (no prior, a gain gradient, polish_iters 4) takes it back within 0.08 px
    fine_iters: int = 6
    coarse_eps_px: float = 0.05    # a stage stops when no corner moves more than this (stage px)
    fine_eps_px: float = 0.01
    max_step_frac: float = 0.1     # a Gauss-Newton step moving a corner by more than this share of the template is damped
    huber: float = 1.5             # Huber threshold (robust standard deviations), first iterations
    tukey: float = 4.0             # Tukey biweight threshold afterwards (0: Huber throughout)
    huber_iters: int = 1
    prefit_iters: int = 3          # robust appearance-only fits at the start geometry (weights for the first step)
    prefit_subsets: int = 16       # ... started from the best of this many random pixel subsets' fits (least median
    # of absolute residuals) or the plain least squares, whose fit a high-contrast occluder drags so that the scale
    # the weights are judged by swamps it (0: the plain start). Measured (docs/detector.md): 300 held-out scenes
    # 285 -> 287 found (round 21; round 20: 286 -> 288), 2 x 5000 hard absent scenes the same false alarms
    # (present 95.0 -> 96.0 %), real photos and rendered tags unchanged
    weighted_ecc: bool = True      # the correlation weighted by the final robust weights (occluders left out)
    deblur: bool = True            # estimate the frame's blur (Gaussian or linear streak) and match it
    deblur_after_fine: bool = False  # estimate it after the fine stage and refit (else before it: faster)
    refit_iters: int = 4           # iterations of that refit
    polish_pixels: int = 2000      # the fit kept, once more on this many template pixels (0: not); the stages' 600
    polish_iters: int = 4          # ... leave about 0.25 px of sampling error on held-out corners, 2000 about 0.13 px.
    # Iterations: the Tukey weights' re-estimation makes the polish converge slowly (each step about half the last;
    # held-out median steps 0.21, 0.11, 0.06, 0.03 px): 2 leave a gated fit 4.6 px off under a gain ramp 0.53 px off,
    # 4 leave it 0.07 px off (round 22: held-out range p90 0.51 -> 0.45 %, +1.7 ms per polish)
    polish_sigma: float = 0.6      # smoothing (template px) of that polish
    gain_gradient: bool = True     # ... whose gain may vary linearly over the marker (light x reflectance)
    deblur_min_sigma: float = 0.4  # a Gaussian blur below this (template px) is not refitted
    deblur_below: float = 0.995    # ... when the sharp template's correlation is below this
    deblur_min_gain: float = 0.003  # a kernel must raise the correlation by this
    motion_below: float = 0.97     # motion streaks are tried only when the best Gaussian correlates below this
    max_shift_px: float = 8.0      # refused when a corner moves further than this ...
    max_shift_frac: float = 0.5    # ... or this share of the marker's shortest side, whichever is larger
    min_side_px: float = 6.0       # initial / refined quads with a shorter side are refused
    min_pixels: int = 40           # fewer usable template pixels than this: refused
    cov_scale: float = 2.5         # the corner covariance's standard deviations are multiplied by this (measured:
    # the median Mahalanobis distance of the learned detector's corners on 2 x 300 held-out scenes: 2.64 and 2.30)

    def __post_init__(self):
        for name in ("match_blur", "interp_var", "level_antialias", "polish_interp_var", "polish_level_antialias",
                     "corner_prior_frac", "corner_prior_px"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InputError(f"RefineConfig.{name}: must be a finite number >= 0, got {v!r}")
        if not (isinstance(self.prefit_subsets, int) and self.prefit_subsets >= 0):
            raise InputError(f"RefineConfig.prefit_subsets: must be a whole number >= 0, got {self.prefit_subsets!r}")

    @classmethod
    def coarse_start(cls, **overrides) -> "RefineConfig":
        """Settings for corners that start far off (the keypoint detector's, a perturbed truth):
        a half-resolution stage first for markers of 40 px and more, 1000 sampled pixels, 8 + 8
        iterations, three Huber iterations, the blur matched after the fine stage, no robust
        pre-fit or weighted correlation, corners allowed to move 15 % of the shortest side, no corner
        prior."""
        base = dict(coarse_min_side_px=40.0, deblur_after_fine=True, max_pixels=1000, prefit_iters=0,
                    weighted_ecc=False, huber_iters=3, max_shift_frac=0.15, motion_below=1.0, coarse_iters=8,
                    fine_iters=8, corner_prior_frac=0.0)
        return cls(**{**base, **overrides})

    @classmethod
    def from_dict(cls, d: dict | None, source: str = "RefineConfig") -> "RefineConfig":
        """Strictly: unknown keys and mistyped values are errors (``markerdepth.config``)."""
        from ..config import from_dict

        return from_dict(cls, d, source)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class RefineResult:
    """Outcome of :meth:`QuadRefiner.refine`.

    ``corners``: refined ``(4, 2)`` float64 px (TL, TR, BR, BL), or None when refused.
    ``ecc``: zero-mean normalised correlation (-1..1) between the frame warped back by the
    refined homography and the template's grey level (blurred like the frame when a blur was
    matched), both with a linear illumination gradient removed, over the fitted pixels (weighted
    by the robust weights with ``weighted_ecc``): the false-alarm check (None when the alignment
    failed before it could be computed). ``inliers``: the mean robust weight of the fitted pixels
    (1: the template explains them all; an occluder or a misalignment lowers it). ``ok``: the
    refinement converged to a plausible quad; the correlation is *not* gated here (threshold
    ``ecc``). ``reason``: why not ok. ``blur``: name of the matched blur kernel ('' = none).
    ``H``: ``(3, 3)`` homography, full-template px -> frame px, or None. ``corner_cov``:
    ``(8, 8)`` covariance (frame px^2) of the corners flattened as ``x0, y0, x1, ..., y3``: the
    robustly weighted Gauss-Newton normal equations of the last stage, inverted, with the
    appearance parameters marginalised out and the residuals' weighted variance, its standard
    deviations times ``RefineConfig.cov_scale`` (samples of a smoothed, interpolated frame are
    correlated, so the raw figure is too small; the factor is measured on held-out scenes). Large
    where the template is plain or covered near a corner. None when refused.
    """

    corners: np.ndarray | None
    ecc: float | None
    ok: bool
    reason: str = ""
    iterations: int = 0
    blur: str = ""
    ms: float = 0.0
    H: np.ndarray | None = None
    inliers: float | None = None
    corner_cov: np.ndarray | None = None


def _solve_normal(M: np.ndarray, rhs: np.ndarray) -> np.ndarray | None:
    """``M x = rhs``; singular ``M`` (e.g. a binary template, whose T^2 is its offset) gets a
    trace of ridge (in place) and one more try; None when it stays singular."""
    try:
        return np.linalg.solve(M, rhs)
    except np.linalg.LinAlgError:
        M.flat[::M.shape[0] + 1] += 1e-9 * (np.trace(M) + 1.0)
        try:
            return np.linalg.solve(M, rhs)
        except np.linalg.LinAlgError:
            return None


def _warp_marginal(M: np.ndarray) -> np.ndarray | None:
    """The warp block ``(8, 8)`` of ``M^-1`` for a normal matrix ``M`` (warp parameters first,
    then appearance): the inverse of the Schur complement ``A - B D^+ B^T``, the appearance block
    ``D`` pseudo-inverted. The same as ``inv(M)[:8, :8]`` when ``M`` is well conditioned, and
    still right when appearance columns are collinear (a two-level template, whose square is an
    affine function of itself): there ``inv(M)`` amplifies round-off into the warp block (a
    pasted tag's corner sigma came out 19 px on one CPU and under 3 px on another). None when
    the warp itself is not determined."""
    A, B, D = M[:8, :8], M[:8, 8:], M[8:, 8:]
    if D.size:
        ev, V = np.linalg.eigh(0.5 * (D + D.T))
        keep = ev > 1e-10 * max(float(ev.max()), 1e-300)
        D_pinv = (V[:, keep] / ev[keep]) @ V[:, keep].T
        A = A - B @ D_pinv @ B.T
    try:
        out = np.linalg.inv(0.5 * (A + A.T))
    except np.linalg.LinAlgError:
        return None
    return out if np.all(np.isfinite(out)) else None


def quad_problem(corners: np.ndarray, min_side: float) -> str:
    """'' when ``corners (4, 2)`` is a convex TL TR BR BL quad with sides >= ``min_side``, else why not."""
    if not np.all(turn_crosses(corners) > 0):
        return "quad not convex or not in TL, TR, BR, BL order"
    side = float(edge_lengths(corners).min())
    if side < min_side:
        return f"quad too small (shortest side {side:.1f} px)"
    return ""


@dataclass
class _Stage:
    """One resolution of the frame: ``img`` (float32, smoothed by ``sigma`` template px) and the
    map ``to_img`` from working px."""

    img: np.ndarray
    to_img: np.ndarray


class QuadRefiner:
    """Refines a marker's quad in grey frames by photometric alignment of its template.

    ``template``: the marker's template, uint8 ``(h, w)`` grey or ``(h, w, 3)`` BGR (its outline
    is the template's outer pixel boundary). With a BGR template the frame's grey level is
    modelled from the three colour channels, so a colour cast or white-balance error of the
    camera does not bias the fit; frames are always grey. Raises ``InputError`` on an unusable
    template. Not thread-safe (per-level caches); use one instance per thread.
    """

    def __init__(self, template: np.ndarray, config: RefineConfig | None = None):
        t = template
        if (not isinstance(t, np.ndarray) or t.dtype != np.uint8
                or not (t.ndim == 2 or (t.ndim == 3 and t.shape[2] == 3))):
            raise InputError("template: expected a uint8 (h, w) or (h, w, 3) array, got "
                             f"{getattr(t, 'dtype', type(t).__name__)} {getattr(t, 'shape', '')}")
        if min(t.shape[:2]) < 8:
            raise InputError(f"template: {t.shape[1]}x{t.shape[0]} px is too small (at least 8 px a side)")
        if float(t.std()) < 1.0:
            raise InputError("template: the template is flat (no texture to align)")
        self.config = config or RefineConfig()
        self.template = t
        if t.ndim == 3 and np.array_equal(t[..., 0], t[..., 1]) and np.array_equal(t[..., 0], t[..., 2]):
            t = t[..., 0]  # a grey template stored as BGR: one channel (three equal ones make the fit singular)
        self.th, self.tw = t.shape[:2]
        self.outline = outline(self.tw, self.th)
        # a two-level template (a tag, a chessboard) gets no tone curve (not identifiable) and
        # samples its edges (a uniform sample is mostly flat cells)
        self.two_level = two_level(t)
        self.tone = not self.two_level
        cfg = self.config
        self.levels = self._pyramid(t, cfg.level_antialias)
        self.polish_levels = (self.levels if cfg.polish_level_antialias == cfg.level_antialias
                              else self._pyramid(t, cfg.polish_level_antialias, self.levels[0]))
        self._bank = blur_bank()  # linear streaks
        self._max_reach = max(max(r for _, _, r in self._bank), 3.6)
        self._first_round = [k for k, (n, _, _) in enumerate(self._bank) if "5.5@" in n]
        self._neighbours = {k: [j for j, (m, _, _) in enumerate(self._bank) if m.split("@")[1] == n.split("@")[1] and j != k]
                            for k, (n, _, _) in enumerate(self._bank)}

    def _pyramid(self, t: np.ndarray, aa: float, full: Level | None = None) -> list[Level]:
        """The template's levels, each side 2^-1/2 of the previous one's down to 6 px, those
        below the full template area-averaged after an anti-aliasing Gaussian of ``aa`` level px
        (0: plain area averages). ``full``: the full-template level, already built (no
        anti-aliasing there: the same for every ``aa``)."""
        levels, k = ([full], 1) if full is not None else ([], 0)
        while True:
            f = 2.0 ** (-k / 2)
            lw, lh = max(round(self.tw * f), 1), max(round(self.th * f), 1)
            if k and min(lw, lh) < 6:
                return levels
            a = 0.0 if k == 0 else aa
            img = t if k == 0 else (antialiased_level(t, lw, lh, a) if a > 0 else
                                    cv2.resize(t, (lw, lh), interpolation=cv2.INTER_AREA))
            levels.append(Level(img, self.tw, self.th, 2 * max(self.config.max_pixels, self.config.polish_pixels),
                                tone=self.tone, blur=a, edge_share=EDGE_SHARE if self.two_level else 0.0))
            k += 1

    # ------------------------------------------------------------------ public
    def refine(self, gray: np.ndarray, corners: np.ndarray, lens=None) -> RefineResult:
        """Refine ``corners`` ``(4, 2)`` px (TL, TR, BR, BL) in the grey ``(H, W)`` uint8 frame.

        ``lens``: the frame's :class:`~markerdepth.geometry.camera.Camera` when it has distortion; then
        ``corners`` (in and out) are *ideal* pixels (the same camera without distortion) and the
        frame is sampled through the lens (``Camera.distort_points``), so the homography model
        stays exact for a real lens. Raises ``InputError`` for a frame that is not 2-D uint8 or corners that are not a
        finite ``(4, 2)`` array; an implausible quad (not convex, too small, outside the frame)
        or a failed alignment gives ``ok=False`` with the reason.
        """
        t0 = time.perf_counter()
        res = self._refine(gray, _check_inputs(gray, corners), lens)
        res.ms = (time.perf_counter() - t0) * 1000.0
        return res

    def screen(self, gray: np.ndarray, corners: np.ndarray, weighted: bool = True, lens=None) -> float | None:
        """How well the template explains the frame at ``corners`` ``(4, 2)`` px as they are
        (no alignment): the robustly weighted correlation (see :class:`RefineResult`'s ``ecc``;
        ``weighted=False``: every pixel counts alike) of the coarse stage's smoothed template over
        ``coarse_pixels`` pixels, about a third of the cost of :meth:`refine`. A cheap screen
        before refining a weak candidate, and (unweighted) the way to tell the turns of a
        self-similar marker apart: robust weights would drop the cells that differ. None when the
        quad is implausible or too few pixels are usable. ``lens`` and input errors as ``refine``."""
        return self.screen_turns(gray, corners, (0,), weighted, lens)[0]

    def screen_turns(self, gray: np.ndarray, corners: np.ndarray, turns=(0,), weighted: bool = True,
                     lens=None) -> list[float | None]:
        """:meth:`screen` of ``corners`` ``(4, 2)`` relabelled by each quarter turn ``k`` of ``turns``
        (``np.roll(corners, -k, axis=0)``: the same outline, corner ``k`` first), the working frame
        cut and smoothed once for all of them (a self-similar marker's labellings: the same values
        as one :meth:`screen` each, about half the time for the second and later)."""
        c0 = _check_inputs(gray, corners)
        cfg = self.config
        if not turns:
            return []
        if quad_problem(c0, cfg.min_side_px) or not _overlaps(c0, gray.shape):
            return [None] * len(turns)
        work, to_work = self._working_for(gray, c0, lens)  # a relabelling permutes the sides: the same frame
        sig = 2.0 * cfg.coarse_sigma
        smoothed: dict[float, np.ndarray] = {}
        out = []
        for k in turns:
            H_w, size = self._placed(to_work, np.roll(c0, -k, axis=0))
            lvl, extra, ratio = self._level_for(size)
            if sig / ratio not in smoothed:
                smoothed[sig / ratio] = cv2.GaussianBlur(work, (0, 0), sig / ratio)
            img = smoothed[sig / ratio]
            H_s = H_w @ np.linalg.inv(lvl.to_level)
            sig_t = math.hypot(sig, extra)
            idx = self._pixels(H_s, lvl, img.shape, cfg.rim_px * float(to_work[0, 0]) + 2.0 * sig, sig_t,
                               cfg.coarse_pixels)
            if idx.size < cfg.min_pixels:
                out.append(None)
                continue
            B = lvl.basis(lvl.prepared(sig_t)[0][idx], idx)
            Iw = self._sample(_Stage(img, np.eye(3)), H_s, lvl.pts32[idx][:, None])
            w = self._robust_appearance(B, Iw, max(cfg.prefit_iters, 2))[1] if weighted else None
            out.append(_correlation(B, Iw, lvl.C, None if w is None else w[:, 0]))
        return out

    def polish(self, gray: np.ndarray, res: RefineResult, lens=None) -> RefineResult:
        """``res`` (an accepted :meth:`refine` result, its blur model kept) fitted once more on
        ``polish_pixels`` template pixels (``polish_iters`` Gauss-Newton iterations): the fine
        stages' few hundred pixels leave a sampling error on the corners (about 0.25 px RMS on
        held-out sequences; 0.13 px on 2000 pixels), and this last step costs one stage for the
        one fit kept, not one per candidate. ``res`` itself when polishing is off, not accepted
        or fails (the correlation stays the gated one's)."""
        cfg = self.config
        if cfg.polish_pixels <= cfg.max_pixels or not res.ok or res.corners is None:
            return res
        t0 = time.perf_counter()
        c0 = _check_inputs(gray, res.corners)
        work, to_work, H_w, size = self._setup(gray, c0, lens)
        rim = cfg.rim_px * float(to_work[0, 0])
        sig = cfg.polish_sigma
        lvl, ratio, stage, H_s, sig_t = self._full_res(work, H_w, size, sig, polish=True)
        kname, kernel, reach, sig_t = self._blur_model(res.blur, sig_t)
        H_s, n, why, (_, inliers, cov) = self._stage(stage, H_s, lvl, sig, sig_t, rim + reach / ratio,
                                                     cfg.polish_iters, cfg.fine_eps_px, kname, kernel,
                                                     budget=cfg.polish_pixels, want_cov=True,
                                                     gain_gradient=cfg.gain_gradient, correlate=False)
        if why:
            return res
        out = self._checked(H_s, lvl, to_work, c0, res.ecc, res.iterations + n, kname, inliers, cov)
        out.ms = res.ms + (time.perf_counter() - t0) * 1000.0
        return out if out.ok else res

    def _blur_model(self, name: str, sig_t: float):
        """``(name, kernel or None, reach template px, template smoothing)`` of a blur that
        :meth:`_best_blur` named (``''``: none; ``gaussS``: folded into the smoothing)."""
        if not name:
            return "", None, 0.0, sig_t
        if name.startswith("gauss"):
            g = float(name[5:])
            return name, None, 2.0 * g, math.hypot(sig_t, g)
        for kname, kernel, reach in self._bank:
            if kname == name:
                return kname, kernel, reach, sig_t
        raise InputError(f"blur: unknown kernel {name!r}")

    # ----------------------------------------------------------------- private
    def _refine(self, gray: np.ndarray, c0: np.ndarray, lens=None) -> RefineResult:
        cfg = self.config
        why = quad_problem(c0, cfg.min_side_px)
        if why:
            return RefineResult(None, None, False, "initial " + why)
        if not _overlaps(c0, gray.shape):
            return RefineResult(None, None, False, "initial quad outside the frame")
        work, to_work, H_w, size = self._setup(gray, c0, lens)
        rim = cfg.rim_px * float(to_work[0, 0])  # frame px -> working px
        prior = self._prior(H_w)
        H_w, iters, why = self._coarse(work, H_w, size, rim, prior)
        if why:
            return RefineResult(None, None, False, "coarse: " + why, iters)
        # fine, with the frame's blur matched
        sig = cfg.fine_sigma
        lvl, ratio, stage, H_s, sig_t = self._full_res(work, H_w, size, sig)
        if cfg.deblur and not cfg.deblur_after_fine:
            kname, kernel, reach, sig_t = self._best_blur(stage, H_s, lvl, sig, sig_t, rim)
        else:
            kname, kernel, reach = "", None, 0.0
        H_s, n, why, (score, inliers, cov) = self._stage(stage, H_s, lvl, sig, sig_t, rim + reach / ratio,
                                                         cfg.fine_iters, cfg.fine_eps_px, kname, kernel,
                                                         want_cov=True, prior=prior)
        iters += n
        if why:
            return RefineResult(None, None, False, "fine: " + why, iters)
        if cfg.deblur and cfg.deblur_after_fine:
            kname, kernel, reach, sig_b = self._best_blur(stage, H_s, lvl, sig, sig_t, rim)
            if kname:  # again with the frame's blur matched and the rim widened by its reach
                H_b, n, why_b, (s_b, i_b, c_b) = self._stage(stage, H_s, lvl, sig, sig_b, rim + reach / ratio,
                                                              cfg.refit_iters, cfg.fine_eps_px, kname, kernel,
                                                              want_cov=True, prior=prior)
                iters += n
                if why_b:
                    kname = ""
                else:
                    H_s, score, inliers, cov = H_b, s_b, i_b, c_b
        return self._checked(H_s, lvl, to_work, c0, score, iters, kname, inliers, cov)

    def _prior(self, H_w: np.ndarray):
        """``(start corners (4, 2) working px, prior sigma px)`` of the corner prior, or None."""
        cfg = self.config
        if cfg.corner_prior_frac <= 0:
            return None
        c = apply_h(H_w, self.outline)
        return c, max(cfg.corner_prior_px, cfg.corner_prior_frac * float(edge_lengths(c).min()))

    def _coarse(self, work: np.ndarray, H_w: np.ndarray, size: float, rim: float, prior=None):
        """The coarse stage: at half resolution for markers of ``coarse_min_side_px`` and more,
        else at full resolution with more smoothing. ``(H_w, iterations, why it failed or '')``."""
        cfg = self.config
        if size >= cfg.coarse_min_side_px:
            half = cv2.pyrDown(work)
            to_img = scale_px(half.shape[1] / work.shape[1], half.shape[0] / work.shape[0])
            sig_c, rim_c, base = cfg.coarse_sigma, rim * to_img[0, 0] + 0.5, half
        else:
            to_img, sig_c, rim_c, base = np.eye(3), 2.0 * cfg.coarse_sigma, rim, work
        lvl, extra, ratio = self._level_for(size * to_img[0, 0])
        stage = _Stage(cv2.GaussianBlur(base, (0, 0), sig_c / ratio), to_img)
        H_s, n, why, _ = self._stage(stage, to_img @ H_w @ np.linalg.inv(lvl.to_level), lvl, sig_c,
                                     math.hypot(sig_c, extra), rim_c, cfg.coarse_iters, cfg.coarse_eps_px,
                                     budget=cfg.coarse_pixels, prior=prior)
        if why:
            return H_w, n, why
        return np.linalg.inv(to_img) @ H_s @ lvl.to_level, n, ""

    def _full_res(self, work: np.ndarray, H_w: np.ndarray, size: float, sigma: float, polish: bool = False):
        """The full-resolution stage (the fine stages', the polish's: ``polish``) smoothed by
        ``sigma`` template px: ``(level, level / frame scale, stage, working homography in level
        px, template smoothing)``."""
        lvl, extra, ratio = self._level_for(size, polish)
        stage = _Stage(cv2.GaussianBlur(work, (0, 0), sigma / ratio), np.eye(3))
        return lvl, ratio, stage, H_w @ np.linalg.inv(lvl.to_level), math.hypot(sigma, extra)

    def _checked(self, H_s, lvl: Level, to_work, c0, score, iters, kname, inliers, cov) -> RefineResult:
        """The refined quad of the stage homography ``H_s`` (``lvl`` px -> working px; ``to_work``:
        frame px -> working px), refused when not finite, implausible or moved too far from
        ``c0``; the covariance in frame px^2."""
        cfg = self.config
        H_f = np.linalg.inv(to_work) @ H_s @ lvl.to_level
        H_f /= H_f[2, 2]
        new = apply_h(H_f, self.outline)
        if not np.all(np.isfinite(new)):
            return RefineResult(None, score, False, "non-finite corners", iters)
        why = quad_problem(new, cfg.min_side_px)
        if why:
            return RefineResult(None, score, False, "refined " + why, iters)
        moved = float(np.linalg.norm(new - c0, axis=1).max())
        limit = max(cfg.max_shift_px, cfg.max_shift_frac * float(edge_lengths(c0).min()))
        if moved > limit:
            return RefineResult(None, score, False, f"a corner moved {moved:.1f} px (limit {limit:.1f})", iters)
        if cov is not None:  # stage px (the fine stage works in working px) -> frame px
            cov = cov * (cfg.cov_scale / float(to_work[0, 0])) ** 2
        return RefineResult(new, score, True, "", iters, kname, H=H_f, inliers=inliers, corner_cov=cov)

    def _setup(self, gray: np.ndarray, c0: np.ndarray, lens=None):
        """``(working frame, frame px -> working px (3, 3), full-template px -> working px
        (3, 3), the quad's geometric-mean side in working px)``; with a ``lens``, frame px are
        the ideal camera's."""
        work, to_work = self._working_for(gray, c0, lens)
        return (work, to_work, *self._placed(to_work, c0))

    def _working_for(self, gray: np.ndarray, c0: np.ndarray, lens=None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_working_frame` of the corners ``c0 (4, 2)`` (its size set by their longest side)."""
        return self._working_frame(gray, c0, float(side_lengths(c0).max()), lens)

    def _placed(self, to_work: np.ndarray, c0: np.ndarray) -> tuple[np.ndarray, float]:
        """``(full-template px -> working px (3, 3), the quad's geometric-mean side in working px)``
        of the corners ``c0 (4, 2)``, given the working frame's map ``to_work``."""
        H_w = to_work @ homography_4pt(self.outline, c0)
        ws = side_lengths(apply_h(H_w, self.outline))
        return H_w, math.sqrt(0.25 * (ws[0] + ws[2]) * (ws[1] + ws[3]))

    def _working_frame(self, gray: np.ndarray, c0: np.ndarray, longest: float,
                       lens=None) -> tuple[np.ndarray, np.ndarray]:
        """The quad's neighbourhood as float32, area-downscaled by an integer factor ``d`` (exact
        box averages, no resampling jitter) so the marker's longer side is about
        ``max_side_px`` (``d = round(longest / max_side_px)``); and the ``(3, 3)`` map
        frame px -> working px. With a ``lens`` the neighbourhood is the ideal camera's
        (``c0`` in ideal px), sampled from the raw frame through the lens (:func:`_ideal_crop`)."""
        Hh, Wh = gray.shape
        d = max(1, round(longest / self.config.max_side_px))
        pad = 4.0 + 0.1 * longest
        if lens is not None:  # ideal px may lie beyond the raw frame; bounded by a frame's margin
            lo, hi = np.array([-0.5 * Wh, -0.5 * Hh]), np.array([1.5 * Wh, 1.5 * Hh])
        else:
            lo, hi = np.zeros(2), np.array([Wh, Hh], np.float64)
        x0 = int(max(lo[0], math.floor(c0[:, 0].min() - pad)))
        y0 = int(max(lo[1], math.floor(c0[:, 1].min() - pad)))
        x1 = int(min(hi[0], math.ceil(c0[:, 0].max() + pad) + 1))
        y1 = int(min(hi[1], math.ceil(c0[:, 1].max() + pad) + 1))
        x1, y1 = x0 + max(d, (x1 - x0) // d * d), y0 + max(d, (y1 - y0) // d * d)  # whole blocks of d x d
        crop = (gray[y0:y1, x0:x1].astype(np.float32) if lens is None
                else _ideal_crop(gray, lens, x0, y0, x1, y1))
        shift = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1.0]])
        if d == 1:
            return crop, shift
        work = cv2.resize(crop, ((x1 - x0) // d, (y1 - y0) // d), interpolation=cv2.INTER_AREA)
        return work, scale_px(1.0 / d, 1.0 / d) @ shift

    def _level_for(self, size: float, polish: bool = False) -> tuple[Level, float, float]:
        """``(level, extra, ratio)``: the smallest template level whose geometric-mean side is at
        least ``size`` px (the frame is then interpolated, never aliased), the template smoothing
        (px) matching its extra sharpness (``match_blur`` per ``ratio^2 - 1``, and the frame's
        bilinear sampling: ``interp_var``), and template px per frame px. ``polish``: from the
        polish's levels, with its ``polish_interp_var``."""
        cfg = self.config
        levels = self.polish_levels if polish else self.levels
        lvl = levels[0]
        for cand in reversed(levels):
            if math.sqrt(cand.w * cand.h) >= size:
                lvl = cand
                break
        ratio = math.sqrt(lvl.w * lvl.h) / max(size, 1e-6)
        r2 = ratio * ratio
        iv = cfg.polish_interp_var if polish else cfg.interp_var
        return lvl, math.sqrt(max(r2 - 1.0, 0.0) * cfg.match_blur + iv * min(r2, 1.0)), ratio

    def _pixels(self, H_s: np.ndarray, lvl: Level, shape, rim: float, sig_t: float,
                budget: int | None = None) -> np.ndarray:
        """Template pixels used (indices into the level's candidates): mapped inside the image, at least
        ``rim`` stage px inside the outline, beyond the smoothing's reach (2 sigma) of the
        template's border; at most ``budget`` (default ``max_pixels``) of them, an even subsample
        of the first ``2 max(budget, max_pixels)`` candidates (what the level held before the
        polish's larger budget made it keep more: the gated stages' pixels do not depend on it)."""
        n = 2 * max(budget or 0, self.config.max_pixels)
        x, y = cv2.perspectiveTransform(lvl.pts[:n, None], H_s)[:, 0].T.copy()  # (n,) each, contiguous
        h, w = shape
        ok = (x >= 0) & (y >= 0) & (x <= w - 1) & (y <= h - 1)
        ok &= edge_distance(apply_h(H_s, lvl.outline), x, y) >= rim
        ok &= lvl.border[:n] >= 2.0 * sig_t + 0.5
        return np.flatnonzero(ok)[:budget or self.config.max_pixels]  # candidates are in a shuffled order

    @staticmethod
    def _sample(stage: _Stage, H_s: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """The stage image at template pixels ``pts (n, 1, 2)`` float32 (``Level.pts32[idx][:, None]``)
        mapped by ``H_s`` (bilinear), ``(n,)``."""
        p = cv2.perspectiveTransform(pts, H_s)
        return cv2.remap(stage.img, p, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel()

    def _stage(self, stage: _Stage, H_s, lvl: Level, sigma: float, sig_t: float, rim: float, iters: int,
               eps: float, kname: str = "", kernel: np.ndarray | None = None, budget: int | None = None,
               want_cov: bool = False, gain_gradient: bool = False, correlate: bool = True, prior=None):
        """Gauss-Newton iterations (``sigma``: smoothing of the frame, ``sig_t``: of the template,
        template px; ``rim``: stage px); ``(H_s, iterations, '' or why it failed, (correlation,
        mean robust weight, corner covariance (8, 8) stage px^2 or None))`` (the correlation of
        the last iteration's samples, see :func:`_correlation`, None without ``correlate``; with
        ``want_cov``, the covariance from the last iteration's normal equations, see
        :class:`RefineResult`). ``gain_gradient``: the appearance's gain varies linearly over the
        marker (:meth:`Level.basis`).

        The model is linearised in the warp with the previous iteration's tone-curve slopes and
        gains, and solved jointly for the warp update and the appearance.
        """
        cfg = self.config
        T_all, Gx_all, Gy_all = lvl.prepared(sig_t, kname, kernel)
        idx = self._pixels(H_s, lvl, stage.img.shape, rim + 2.0 * sigma, sig_t, budget)
        if idx.size < cfg.min_pixels:
            return H_s, 0, f"too few usable pixels ({idx.size})", (None, 0.0, None)
        T = T_all[idx]
        B = lvl.basis(T, idx, gain_gradient)
        C, m = lvl.C, idx.size
        Kx, Ky = _gradient_basis(T, Gx_all[idx], Gy_all[idx], (lvl.xn[idx, None], lvl.yn[idx, None])
                                 if gain_gradient else None)
        X1, X2 = lvl.X1[idx], lvl.X2[idx]
        pts = lvl.pts32[idx][:, None]
        J = np.empty((m, 8 + B.shape[1]), np.float32)
        J[:, 8:] = B
        M = res = w_used = None
        Iw = self._sample(stage, H_s, pts)
        coef, w = self._start_appearance(lvl.basis(T, idx) if gain_gradient else B, B.shape[1], Iw, C)
        q_old = apply_h(H_s, lvl.outline)
        max_step = cfg.max_step_frac * max(lvl.w, lvl.h)
        c0 = None if prior is None else apply_h(stage.to_img, prior[0])  # the prior's centre in stage px
        n = 0
        for n in range(1, iters + 1):
            _warp_jacobian(coef, Kx, Ky, X1, X2, J[:, :8])
            Jw = J * w
            M, rhs = (Jw.T @ J).astype(np.float64), (Jw.T @ Iw).astype(np.float64)
            M_fit = M
            if prior is not None:  # MAP: |corners - start|^2 / sigma_p^2 against the residuals / their scale^2
                lam = _robust_scale(np.abs(Iw - J[:, 8:] @ coef)) ** 2 / (prior[1] * stage.to_img[0, 0]) ** 2
                Jc = self._corner_jacobian(H_s, lvl)
                M_fit = M.copy()
                M_fit[:8, :8] += lam * (Jc.T @ Jc)
                rhs[:8] += lam * (Jc.T @ (c0 - q_old).ravel())
            sol = _solve_normal(M_fit, rhs)
            if sol is None:
                return H_s, n, "singular normal equations (flat region)", (None, 0.0, None)
            sol32 = sol.astype(np.float32)
            coef = sol32[8:]
            res = Iw - J @ sol32
            w_used = w
            w = self._weights(np.abs(res), huber=n <= cfg.huber_iters)
            H_new, q_new, step = self._compose(H_s, sol[:8], lvl, q_old)
            if step > max_step:  # a damped step (far from the optimum the linearisation overshoots)
                H_new, q_new, step = self._compose(H_s, sol[:8] * (max_step / step), lvl, q_old)
            if not np.all(np.isfinite(q_new)):
                return H_s, n, "diverged", (None, 0.0, None)
            H_s, q_old = H_new, q_new
            if step < eps:
                break
            Iw = self._sample(stage, H_s, pts)
        cov = None if M is None or not want_cov else self._corner_cov(M, res, w_used, H_s, lvl)
        score = _correlation(B, Iw, C, w[:, 0] if cfg.weighted_ecc else None) if correlate else None
        return H_s, n, "", (score, float(w.mean()), cov)

    def _start_appearance(self, B0: np.ndarray, n_cols: int, Iw: np.ndarray, C: int):
        """The appearance coefficients ``(n_cols,)`` and robust weights ``(n, 1)`` a stage starts
        from: the robust pre-fit over ``B0`` (gain, tone curve, offset, additive gradient: a gain
        gradient must not explain an occluder away), the other coefficients 0."""
        pre, w = self._robust_appearance(B0, Iw, self.config.prefit_iters)
        coef = np.zeros(n_cols, np.float32)
        coef[:2 * C], coef[-N_AFFINE:] = pre[:2 * C], pre[-N_AFFINE:]
        return coef, w

    @staticmethod
    def _corner_cov(M: np.ndarray, res: np.ndarray, w: np.ndarray, H_s: np.ndarray, lvl: Level) -> np.ndarray | None:
        """Covariance ``(8, 8)`` (stage px^2) of the corners of ``H_s`` (the level's outline
        mapped) from the last Gauss-Newton iteration: its weighted normal
        matrix ``M`` (warp parameters first, then appearance), residuals ``res (n,)`` and weights
        ``w (n, 1)``. The warp block of ``M^-1`` (appearance marginalised out) times the weighted
        residual variance, mapped to the corners by :meth:`_corner_jacobian`. None when ``M`` is
        singular or too few pixels carry weight."""
        wv = w[:, 0].astype(np.float64)
        dof = float(wv.sum()) - M.shape[0]
        if dof < 1.0:
            return None
        s2 = float(wv @ (res.astype(np.float64) ** 2)) / dof
        cov_p = _warp_marginal(M)
        if cov_p is None:
            return None
        cov_p = s2 * cov_p
        G = QuadRefiner._corner_jacobian(H_s, lvl)
        cov = G @ cov_p @ G.T
        cov = 0.5 * (cov + cov.T)
        return cov if np.all(np.isfinite(cov)) else None

    def _robust_appearance(self, B: np.ndarray, Iw: np.ndarray, iters: int):
        """Appearance coefficients ``(k,)`` fitted to the samples ``Iw (n,)`` over the basis
        ``B (n, k)`` at fixed geometry, by ``iters`` reweighted fits (Huber, then Tukey), and
        the robust weights ``(n, 1)`` (ones when ``iters`` is 0): occluders and glare get weight
        0 before the first geometric step."""
        m = len(Iw)
        coef, w = lsq(B, Iw), np.ones((m, 1), np.float32)
        if iters and self.config.prefit_subsets:
            coef = _least_median_start(B, Iw, coef, self.config.prefit_subsets)
        for k in range(iters):
            w = self._weights(np.abs(Iw - B @ coef), huber=k == 0)
            Bw = B * w
            coef = lsq_normal(Bw.T @ B, Bw.T @ Iw)
        return coef, w

    def _weights(self, ae: np.ndarray, huber: bool) -> np.ndarray:
        """Robust weights ``(n, 1)`` for absolute residuals ``ae (n,)``, in units of their robust
        standard deviation (1.4826 x the median): Huber at ``huber`` (or when ``tukey`` is 0), else
        Tukey's biweight."""
        cfg = self.config
        scale = _robust_scale(ae) + 1e-6
        if huber or cfg.tukey <= 0:
            return (1.0 / np.maximum(ae * np.float32(1.0 / (cfg.huber * scale)), 1.0))[:, None]
        r = np.minimum(ae * np.float32(1.0 / (cfg.tukey * scale)), 1.0)
        return ((1.0 - r * r) ** 2)[:, None]

    @staticmethod
    def _corner_jacobian(H_s: np.ndarray, lvl: Level) -> np.ndarray:
        """``(8, 8)``: d (corners of :meth:`_compose`'s ``H``: the level's outline mapped; flattened
        x0, y0, x1, ..., y3) /
        d ``dp`` at ``dp = 0``. The update is ``H_s N^-1 D^-1 N`` with ``D^-1 = I - Delta(dp)`` to
        first order, so each corner's homogeneous point moves by ``-H_s N^-1 E_k N c``."""
        A = H_s @ lvl.N_inv
        b = lvl.outline_h  # (3, 4): the outline normalised, homogeneous
        h = A @ b
        dh = -A[:, _DP_ROW][:, :, None] * b[_DP_COL][None]  # (3, 8, 4)
        dq = (dh[:2] - (h[:2] / h[2])[:, None, :] * dh[2][None]) / h[2][None, None, :]  # (2, 8, 4)
        return dq.transpose(2, 0, 1).reshape(8, 8)

    @staticmethod
    def _compose(H_s: np.ndarray, dp: np.ndarray, lvl: Level, q_old: np.ndarray):
        """Inverse-compositional update ``H_s o W(dp)^-1`` (``dp``: 8 parameters, normalised
        coords): ``(H, its corners (4, 2): the level's outline mapped, largest corner move against
        ``q_old``)``."""
        H = H_s @ (lvl.N_inv @ _inv_update(*dp.tolist()) @ lvl.N)
        H /= H[2, 2]
        q = apply_h(H, lvl.outline)
        return H, q, float(np.abs(q - q_old).max())

    def _best_blur(self, stage: _Stage, H_s, lvl: Level, sigma: float, sig_t: float, rim: float):
        """The blur that explains the frame best: ``(name, kernel or None, reach template px,
        template smoothing)``. An isotropic blur is a Gaussian of continuous sigma (a parabola
        through the best of 0, 0.6, 1.2, 1.8 px and its neighbours) folded into the template's
        smoothing; a linear streak (4 directions at 5.5 px, then 3 and 8.5 px at the best one)
        is used when it beats that by ``deblur_min_gain``. Nothing when the sharp template
        already correlates above ``deblur_below``."""
        cfg = self.config
        none = ("", None, 0.0, sig_t)
        idx = self._pixels(H_s, lvl, stage.img.shape, rim + 2.0 * sigma + self._max_reach, sig_t)
        if idx.size < cfg.min_pixels:
            return none
        Iw = self._sample(stage, H_s, lvl.pts32[idx][:, None])
        G = lvl.basis(np.zeros((idx.size, 0), np.float32), idx)  # offset and gradient
        Q = np.linalg.qr(G)[0].astype(np.float32)
        res = Iw - Q @ (Q.T @ Iw)
        rr = float(res @ res)
        if rr <= 0:
            return none

        def corr(sig: float, name: str = "", ker=None) -> float:
            T = lvl.prepared(sig, name, ker)[0][idx]
            A = np.concatenate([T, T * T], 1)
            A -= Q @ (Q.T @ A)
            b = A.T @ res
            return math.sqrt(max(float(b @ lsq_normal(A.T @ A, b)), 0.0) / rr)

        grid = [0.0, 0.6, 1.2, 1.8]
        c = [corr(sig_t)]
        if c[0] >= cfg.deblur_below:
            return none
        for g in grid[1:]:
            c.append(corr(math.hypot(sig_t, g)))
            if c[-1] < c[-2]:
                break
        k = int(np.argmax(c))
        g_best, c_best = grid[k], c[k]
        if 0 < k < len(c) - 1:  # parabola through the best and its neighbours (even spacing)
            den = c[k - 1] - 2 * c[k] + c[k + 1]
            if den < 0:
                g_best = grid[k] + 0.6 * float(np.clip(0.5 * (c[k - 1] - c[k + 1]) / den, -0.5, 0.5))
        gauss = (f"gauss{g_best:.1f}" if g_best >= cfg.deblur_min_sigma else "", None, 2.0 * g_best,
                 math.hypot(sig_t, g_best))
        if c_best >= cfg.motion_below:
            return gauss
        scores = {j: corr(sig_t, *self._bank[j][:2]) for j in self._first_round}
        j = max(scores, key=scores.get)
        if scores[j] < c_best + cfg.deblur_min_gain:
            return gauss
        for i in self._neighbours[j]:
            scores[i] = corr(sig_t, *self._bank[i][:2])
        j = max(scores, key=scores.get)
        name, ker, reach = self._bank[j]
        return name, ker, reach, sig_t


def _check_inputs(gray: np.ndarray, corners) -> np.ndarray:
    """Validate a refiner call's frame and corners; the corners as ``(4, 2)`` float64."""
    if not isinstance(gray, np.ndarray) or gray.dtype != np.uint8 or gray.ndim != 2:
        raise InputError("gray: expected a uint8 (H, W) array, got "
                         f"{getattr(gray, 'dtype', type(gray).__name__)} {getattr(gray, 'shape', '')}")
    if min(gray.shape) < 8:
        raise InputError(f"gray: {gray.shape[1]}x{gray.shape[0]} px is too small")
    c0 = np.asarray(corners, dtype=np.float64)
    if c0.shape != (4, 2):
        raise InputError(f"corners: expected shape (4, 2), got {tuple(c0.shape)}")
    if not np.all(np.isfinite(c0)):
        raise InputError("corners: contains NaN or infinite values")
    return c0


def _ideal_crop(gray: np.ndarray, lens, x0: int, y0: int, x1: int, y1: int, step: int = 4) -> np.ndarray:
    """The ideal (undistorted) camera's pixels ``x0 <= x < x1, y0 <= y < y1`` sampled from the raw
    frame ``gray`` through ``lens`` (bilinear; raw positions outside the frame replicate its
    border), float32 ``(y1 - y0, x1 - x0)``. The lens is evaluated on a ``step`` px grid and
    interpolated (exact at the grid's quarter-pixel steps; in between, for k1 = -0.3 at the
    edge of a 640 px frame, about 0.004 px)."""
    w, h = x1 - x0, y1 - y0
    gx = np.arange(x0, x1 + step, step, dtype=np.float64)
    gy = np.arange(y0, y1 + step, step, dtype=np.float64)
    pts = np.stack(np.meshgrid(gx, gy), -1)
    raw = lens.distort_points(pts).astype(np.float32)  # (gh, gw, 2)
    # linear interpolation of the coarse grid to every pixel (cv2.resize would align corners differently)
    fx = (np.arange(w, dtype=np.float32)) / step
    fy = (np.arange(h, dtype=np.float32)) / step
    mx = cv2.remap(raw[..., 0], *np.meshgrid(fx, fy), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    my = cv2.remap(raw[..., 1], *np.meshgrid(fx, fy), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return cv2.remap(gray, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float32)


def _overlaps(c0: np.ndarray, shape) -> bool:
    """Whether the quad's bounding box meets the ``(H, W)`` frame."""
    Hh, Wh = shape
    return not (c0[:, 0].max() < 0 or c0[:, 1].max() < 0 or c0[:, 0].min() > Wh - 1 or c0[:, 1].min() > Hh - 1)


def _inv_update(p0, p1, p2, p3, p4, p5, p6, p7) -> np.ndarray:
    """The inverse ``(3, 3)`` of the warp update ``[[1 + p0, p1, p2], [p3, 1 + p4, p5], [p6, p7, 1]]``
    by its adjugate (scalar arithmetic: a tenth of ``np.linalg.inv``'s call overhead, the same values
    to rounding for the near-identity updates of a fit); NaNs when it is singular, so the step is
    refused as diverged."""
    a, e = 1.0 + p0, 1.0 + p4
    A, B, C = e - p5 * p7, p5 * p6 - p3, p3 * p7 - e * p6
    det = a * A + p1 * B + p2 * C
    r = 1.0 / det if det != 0.0 else math.nan
    return np.array([[A * r, (p2 * p7 - p1) * r, (p1 * p5 - p2 * e) * r],
                     [B * r, (a - p2 * p6) * r, (p2 * p3 - a * p5) * r],
                     [C * r, (p1 * p6 - a * p7) * r, (a * e - p1 * p3) * r]])


_DP_ROW = np.array([0, 0, 0, 1, 1, 1, 2, 2])  # where each of the 8 warp parameters sits in the update
_DP_COL = np.array([0, 1, 2, 0, 1, 2, 0, 1])  # matrix (see ``QuadRefiner._compose``)
_LUMA_BGR = np.array([0.114, 0.587, 0.299], np.float32)  # OpenCV's BGR -> grey weights


def _gradient_basis(T, Gx, Gy, xy=None):
    """``(Kx, Ky)``, each ``(n, k)``: the template gradients ``Gx, Gy (n, C)`` times the derivative
    of each appearance term of :meth:`Level.basis` (before its offset and additive gradient) with
    respect to the template value ``T (n, C)``: the gains' ``1``, the tone curve's ``2 T`` and, with
    ``xy`` (the normalised coordinates ``(xn, yn)``, each ``(n, 1)``: a gain gradient), ``xn`` and
    ``yn``. The modelled frame's gradient is then ``Kx @ coef[:k]``."""
    parts_x, parts_y = [Gx, Gx * T * 2.0], [Gy, Gy * T * 2.0]
    if xy is not None:
        x, y = xy
        parts_x += [Gx * x, Gx * y]
        parts_y += [Gy * x, Gy * y]
    return np.concatenate(parts_x, 1), np.concatenate(parts_y, 1)


def _warp_jacobian(coef, Kx, Ky, X1, X2, out: np.ndarray) -> np.ndarray:
    """``out (n, 8)`` := the derivative of the modelled frame w.r.t. the warp: the template
    gradient seen through the tone curves and the gain, ``sum_c (a_c [+ e_c x + f_c y] + 2 q_c T_c)
    grad T_c`` (``coef``: the appearance coefficients; ``Kx, Ky``: :func:`_gradient_basis`), times
    the warp's ``X1, X2 (n, 8)``."""
    k = Kx.shape[1]
    gx, gy = Kx @ coef[:k], Ky @ coef[:k]
    np.multiply(gx[:, None], X1, out=out)
    out += gy[:, None] * X2
    return out


def _least_median_start(B: np.ndarray, Iw: np.ndarray, coef: np.ndarray, n_subsets: int, seed: int = 12345):
    """The appearance coefficients ``(k,)`` among ``coef`` (the plain fit) and the least-squares
    fits to ``n_subsets`` random subsets of ``k + 2`` samples (small, so that with a fifth of the
    samples occluded most subsets miss the occluder; a fixed seed: deterministic) whose
    absolute residuals over all of ``B (n, k)``, ``Iw (n,)`` have the smallest median (LMedS):
    with a fifth of the marker under an occluder, some subsets miss it and their fit explains the
    rest, so the robust weights that follow can see the occluder."""
    m, k = B.shape
    size = k + 2
    if m <= 3 * size or n_subsets < 1:
        return coef
    sel = _subsets(m, size, n_subsets, seed)  # (N, k + 2)
    Bs, ys = B[sel].astype(np.float64), Iw[sel].astype(np.float64)  # (N, k + 2, k), (N, k + 2)
    c = lsq_normal(np.swapaxes(Bs, 1, 2) @ Bs, np.einsum("nsk,ns->nk", Bs, ys))  # (N, k): the subsets' fits at once
    med = _medians(np.abs(np.concatenate([(B @ coef)[None], c @ B.T]) - Iw[None, :]))  # (1 + N,): the plain fit's first
    med[1:][~np.all(np.isfinite(c), axis=1)] = np.inf
    j = int(np.argmin(med))  # the first of the smallest: the plain fit unless a subset's is smaller
    return coef if j == 0 else c[j - 1].astype(coef.dtype, copy=False)


@functools.lru_cache(maxsize=4096)
def _subsets(m: int, size: int, n: int, seed: int) -> np.ndarray:
    """``n`` random subsets ``(n, size)`` of ``range(m)`` without replacement (the same for the
    same arguments: a fresh generator of ``seed``; cached, read-only). Drawing them costs about
    0.7 ms and the sample count ``m`` varies from fit to fit (40 .. ``polish_pixels``), so the
    cache holds every count a runtime meets (about 1 KB each; 64 entries missed on most screens)."""
    rng = np.random.default_rng(seed)
    out = np.stack([rng.choice(m, size=size, replace=False) for _ in range(n)]).astype(np.int32)
    out.flags.writeable = False
    return out


def _robust_scale(ae: np.ndarray) -> float:
    """The robust standard deviation of absolute residuals ``ae (n,)``: 1.4826 x their (upper) median."""
    m = len(ae)
    return float(np.partition(ae, m // 2)[m // 2]) * 1.4826


def _medians(a: np.ndarray) -> np.ndarray:
    """``np.median(a, axis=1)`` of ``a (N, m)`` by one partition (the mean of the two middle values when ``m`` is even)."""
    m = a.shape[1]
    h = m // 2
    if m % 2:
        return np.partition(a, h, axis=1)[:, h].astype(np.float64)
    p = np.partition(a, h, axis=1)  # one kth: NumPy's partition at two is about 8x slower at 2000 columns
    lower = p[:, :h].max(axis=1)  # the lower middle value: the largest below position h
    return 0.5 * (lower.astype(np.float64) + p[:, h].astype(np.float64))


def _correlation(B: np.ndarray, Iw: np.ndarray, C: int, w: np.ndarray | None = None) -> float:
    """Zero-mean normalised correlation of the frame samples ``Iw (n,)`` with the template's grey
    level (from the appearance basis ``B`` of :meth:`Level.basis`: channels first, offset and
    additive gradient last), both with the offset and the linear additive gradient removed.

    Deliberately stricter than the fitted model (no per-channel gains, no tone curve): a wrong
    region cannot be explained by re-weighting the channels."""
    t = B[:, :C] @ (_LUMA_BGR if C == 3 else np.ones(C, np.float32))
    G = B[:, -N_AFFINE:]
    if w is not None:
        sw = np.sqrt(np.maximum(w, 0.0)).astype(np.float32)
        t, G, Iw = t * sw, G * sw[:, None], Iw * sw
    t = t - G @ lsq(G, t)
    res = Iw - G @ lsq(G, Iw)
    den = float(np.linalg.norm(t) * np.linalg.norm(res))
    return float(t @ res / den) if den > 0 else 0.0
