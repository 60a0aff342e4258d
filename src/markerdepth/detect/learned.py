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
* two copies in view: the best-scoring one is returned, ``Detection.copies`` counts the copies
  that passed every gate and ``Detection.others`` holds their corners.
"""
from __future__ import annotations

import functools
import time
from dataclasses import asdict, dataclass
from typing import NamedTuple

import cv2
import numpy as np

from ..contract import NetworkGeometry
from ..errors import InputError
from ..geometry.planar import apply_homography, edge_lengths, homography_4pt
from .classical import Detection, TemplateDetector, quad_ok
from .proposals import apply_patch_correction, decode_proposals, extract_patches, to_frame_px, working_size
from .refine import QuadRefiner, RefineResult


@dataclass
class ProposerConfig:
    """Settings of the learned detector (stored in the model file's metadata). The networks'
    geometry is not a setting: it is the trained networks' (``NetworkGeometry``)."""

    min_score: float = 0.3       # centre-heatmap peak needed for a candidate
    max_candidates: int = 3      # peaks refined per frame, at most
    copy_min_score: float = 0.5  # after a marker is found, further peaks this strong are checked as copies
    patch_iters: int = 2         # passes of the patch network over each proposal
    # Refined correlation a fit needs: keypoint-confirmed (min_ecc) and refined directly from the
    # proposal (min_ecc_direct). Measured (issue 12, default marker, hfov 62): right fits on 600
    # held-out scenes 0.80-1.00 (none below 0.80; occluded ones fail at 0.42-0.69 either way);
    # every false alarm on 5000 hard absent scenes (shuffled tiles of the marker, colour-matched
    # photos) 0.71-0.79. At 0.6 / 0.7 -> 0.8: 8 -> 0 false alarms there (where 0.8 was chosen),
    # 3 -> 2 on 5000 fresh ones, detection unchanged; another photograph: 6 -> 2 false alarms,
    # 92.7 -> 91.3 % detected (its right fits reach lower). README, "Hard false alarms".
    min_ecc: float = 0.8
    min_ecc_direct: float = 0.8
    region_keypoints: bool = True  # try keypoints near a proposal the direct refinement did not confirm
    region_pad: float = 0.5      # keypoint region: the proposal's box grown by this times its size
    region_marker_px: float = 96.0  # the region is shrunk so the marker spans at most this
    region_level_match: bool = True  # match only the template scales near the proposal's (measured: faster, and finds as many)
    small_side_px: float = 30.0  # quads with a shorter side need more correlation (few pixels fit by chance) ...
    small_min_ecc: float = 0.9   # ... rising linearly to this at min_side_px (0.8 -> 0.9 over 30 -> 8 px)
    min_side_px: float = 8.0
    track_min_ecc: float = 0.6   # a tracked quad (previous frame's) is kept at this correlation
    max_corner_sigma_px: float = 3.0  # a fit whose corners are this uncertain (1 sigma, the refiner's covariance) ...
    max_corner_sigma_frac: float = 0.02  # ... or this share of its shortest side, whichever is larger, is refused:
    # the template does not pin it down (measured, 289 held-out scenes + 1500 absent: right fits at most 2.9 px,
    # wrong regions that pass the correlation gate 3.0 px and more)
    min_visible_frac: float = 0.5  # a quad mostly outside the frame is refused (extrapolated corners)
    fallback_classical: bool = False  # search the whole frame with keypoints when no proposal is confirmed (slow)
    screen_min: float = 0.3      # proposals after the first are refined only when the quick screen reaches this
    screen_first_below: float = 0.7  # ... and the first when its score is below this (0: never screened). Measured
    # (round 23, docs/detector.md): the first upright proposal scores >= 0.7 on 88 % of 300 held-out frames with the
    # marker and on 2 % of 100 without; screened below it, the same 291 of 300 found, absent frames 15 % faster (the
    # full refinement and keypoint search of a weak first peak), frames with the marker 1-3 % faster
    region_ecc_fallback: bool = False  # a keypoint quad the refiner refuses gets the keypoint detector's ECC (slow)
    try_rotations: bool = True   # each proposal refined is first screened with its corners relabelled by the
    # quarter turns under which the template looks alike (a tag: its border), see ``self_similar_turns``
    any_roll: bool = False       # nothing found at the networks' rolls (training's --max-roll, 45 deg): the
    # working frame turned by 90, 270 and 180 deg and proposed again (portrait cameras; older models: False)
    grey_networks: bool = False  # the networks see the frame grey (replicated to BGR): trained so, colour and
    # mono cameras give the same proposals (older models: colour)
    check_slips: bool = True     # a fit must beat the template's slipped copies of itself (``self_similar_moves``)
    slip_min_corr: float = 0.8   # ... the copies that correlate with the template at least this much
    slip_margin: float = 0.02    # ... by at least this much unweighted correlation
    slip_max_gap: float = 0.05   # ... and its unweighted correlation be within this of the robust one (real photos of a
    # chessboard: right fits 0.013 at most, two lattice fits across the board turned by 90 deg 0.11)

    @classmethod
    def from_dict(cls, d: dict | None, source: str = "ProposerConfig") -> "ProposerConfig":
        """Strictly: unknown keys and mistyped values are errors (``markerdepth.config``)."""
        from ..config import from_dict

        return from_dict(cls, d, source)

    def to_dict(self) -> dict:
        return asdict(self)


class Fit(NamedTuple):
    """One refined candidate: ``corners`` (4, 2) raw frame px (as the image stores them) or None
    when refused, ``ecc`` its correlation, ``why`` the refusal, ``cov`` the corners' (8, 8)
    covariance (raw px^2) or None, ``ideal`` / ``ideal_cov`` the same in the ideal (undistorted)
    camera's pixels (the same arrays without a lens): what the geometry uses."""

    corners: np.ndarray | None
    ecc: float | None
    why: str
    cov: np.ndarray | None = None
    ideal: np.ndarray | None = None
    ideal_cov: np.ndarray | None = None
    refined: RefineResult | None = None  # the refiner's result behind it (None: a keypoint quad as it is)

    @classmethod
    def unrefined(cls, corners: np.ndarray, ecc: float, lens) -> "Fit":
        """A keypoint quad kept as it is (raw px; no covariance: the refiner did not fit it)."""
        return cls(corners, ecc, "", None, _to_ideal(corners, lens), None)


class LearnedDetector:
    """Detect one marker with a proposer network, keypoints near each proposal, and a
    photometric refiner.

    ``run_proposer(x)`` maps a ``(1, h, w, 3)`` float32 working frame to the proposer's output
    ``(12, h/8, w/8)`` with the heat as probabilities; ``run_patch(p)`` maps ``(N, 64, 64, 3)``
    canonical patches to ``(N, 8)`` corner corrections (the patch network, ``patch_iters``
    passes on the working frame); ``geometry``: the networks' (stride, sizes, patches; the
    model file's ``detector.networks``). Each proposal's corners are then refined photometrically at
    full resolution (``QuadRefiner``) and must reach ``min_ecc_direct``; a proposal that fails
    is tried once more with keypoints in its region (``keypoints.detect_near``), refined the
    same way and held to ``min_ecc``. The corner labellings under which the template looks alike
    (``turns``, :func:`self_similar_turns`) are screened first (unweighted) and the best two
    refined. With ``config.any_roll`` a proposal refused as labelled gets its best-screened other
    labelling refined once, and a frame where nothing is confirmed is proposed again turned by
    quarter turns (the networks know rolls up to their training's 45 deg). Later proposals, and
    the first when its score is under ``screen_first_below``, are screened (``QuadRefiner.screen``)
    before they are refined (not those of a repetitive marker). A fit is finally checked against
    the template's own repeats (:func:`self_similar_moves`: a chessboard shifted by two squares,
    a tiled poster by a tile): it must explain the frame better than every such slipped copy of
    itself, or the slip is followed (once) and checked again, or the candidate is refused; and it
    must be explained whole (its unweighted correlation near the robust one), not by the part the
    robust weights keep.

    With a ``shape_check`` (the Ranger's: the quad must be a view of the marker for this camera,
    ``Ranger.shape_problem``) every refined candidate must also pass it; a quad refined onto the
    wrong place (a small marker's fit slipped by pixels) then lets the other ways be tried instead
    of ending the search. A keypoint quad kept unrefined meets it before it is returned.

    With a ``lens`` (a :class:`~markerdepth.geometry.camera.Camera` with distortion) the networks run
    on the raw frame and the refiner in the ideal camera's pixels, sampling the frame through
    the lens; results carry both (``Fit``).
    """

    def __init__(self, run_proposer, run_patch, keypoints: TemplateDetector, refiner: QuadRefiner,
                 config: ProposerConfig | None = None, geometry: NetworkGeometry | None = None,
                 shape_check=None):
        self.run_proposer = run_proposer
        # shape_check(ideal corners (4, 2), (W, H) of the frame) -> why the quad is no view of the marker
        # for this camera ('' when it is; the Ranger's rigid-pose test): a refined candidate that fails it
        # is refused like any other, so the next labelling, the keypoint search or the next proposal is tried
        self.shape_check = shape_check
        self.geometry = geometry or NetworkGeometry()
        self.run_patch = run_patch
        self.keypoints = keypoints
        self.refiner = refiner
        self.config = config or ProposerConfig()
        self.turns = self_similar_turns(refiner.template)
        self._moves: list | None = None  # self_similar_moves, made on first use

    @property
    def moves(self) -> list:
        """The template's slipped copies of itself (``self_similar_moves``), computed once."""
        if self._moves is None:
            self._moves = self_similar_moves(self.refiner.template, self.config.slip_min_corr) \
                if self.config.check_slips else []
        return self._moves

    def propose(self, bgr: np.ndarray) -> list[tuple[float, np.ndarray]]:
        """Candidate quads ``[(score, corners (4, 2) frame px)]``, best first: the proposer's
        peaks, each corrected by ``patch_iters`` passes of the patch network (no photometric
        refinement yet)."""
        small, scale, props = self._peaks(bgr)
        return [(s, self._corrected(small, scale, c)) for s, c in props]

    def _working(self, bgr: np.ndarray):
        """``(working frame, (sx, sy) working px per frame px)``."""
        g = self.geometry
        H, W = bgr.shape[:2]
        w, h, sx, sy = working_size(W, H, g.stride, g.work_pixels)
        small = bgr if (w, h) == (W, H) else cv2.resize(
            bgr, (w, h), interpolation=cv2.INTER_AREA if w < W else cv2.INTER_LINEAR)
        return small, (sx, sy)

    def _peaks(self, bgr: np.ndarray, turn: int = 0, small=None):
        """``(working frame, (sx, sy) frame px per working px, [(score, corners (4, 2)
        working px)])``: the proposer's peaks as decoded, best first; ``turn``: the working frame
        turned by ``turn`` quarter turns (counter-clockwise) first, the corners mapped back (the
        networks know rolls up to their training's; the turned frames cover the others)."""
        cfg = self.config
        if small is None:
            small, scale = self._working(bgr)
        else:
            small, scale = small
        view = cv2.rotate(small, _CV_TURN[turn]) if turn else small  # np.rot90's turn, 10x faster
        out = self.run_proposer(view[None].astype(np.float32))
        props = decode_proposals(out, self.geometry.stride, self.geometry.size_norm, cfg.min_score,
                                 cfg.max_candidates)
        if turn:
            A = _turn_affine(small.shape[0], small.shape[1], turn)
            props = [(sc, c @ A[:, :2].T + A[:, 2]) for sc, c in props]
        return small, scale, props

    def _corrected(self, small: np.ndarray, scale: tuple[float, float], corners: np.ndarray) -> np.ndarray:
        """One peak's corners ``(4, 2)`` working px after ``patch_iters`` passes of the patch
        network, in frame px (one peak at a time: most frames need only the first)."""
        c = np.asarray(corners, np.float64)[None]
        g = self.geometry
        for _ in range(self.config.patch_iters):
            patches, Hs = extract_patches(small, c, g.patch, g.patch_inner)
            c = apply_patch_correction(Hs, self.run_patch(patches), g.patch, g.patch_inner)
        return to_frame_px(c[0], *scale)

    def _screen(self, gray: np.ndarray, raw: np.ndarray, lens, weighted: bool = True) -> float:
        """``QuadRefiner.screen`` of raw-px corners (-1 where it gives none)."""
        return self._screens(gray, raw, (0,), lens, weighted)[0]

    def _screens(self, gray: np.ndarray, raw: np.ndarray, turns, lens, weighted: bool = True) -> dict[int, float]:
        """``{k: screen}`` of raw-px corners relabelled by each quarter turn ``k`` of ``turns``
        (``QuadRefiner.screen_turns``; -1 where it gives none)."""
        got = self.refiner.screen_turns(gray, _to_ideal(raw, lens), tuple(turns), weighted=weighted, lens=lens)
        return {k: -1.0 if sc is None else float(sc) for k, sc in zip(turns, got)}

    def _refine_direct(self, gray: np.ndarray, corners: np.ndarray, min_ecc: float, lens=None) -> Fit:
        """Refine raw-px ``corners``; a ``Fit`` with corners when every gate passes."""
        size = (gray.shape[1], gray.shape[0])
        why = quad_ok(corners, size, self.config.min_side_px)
        if why:
            return Fit(None, None, why)
        res = self.refiner.refine(gray, _to_ideal(corners, lens), lens=lens)
        if not res.ok or res.corners is None or res.ecc is None:
            return Fit(None, res.ecc, res.reason or "refinement failed")
        raw = _to_raw(res.corners, lens)
        need = max(min_ecc, self._small_quad_ecc(raw))
        if res.ecc < need:
            return Fit(None, res.ecc, f"photometric check failed (ecc {res.ecc:.3f} < {need:.3f})")
        why = quad_ok(raw, size, self.config.min_side_px)
        if not why:
            vis = visible_fraction(raw, size)
            if vis < self.config.min_visible_frac:
                why = f"marker mostly outside the frame ({100 * vis:.0f} % inside)"
        cov = _cov_to_raw(res.corner_cov, res.corners, lens)
        if not why and cov is not None:
            why = self._unpinned(raw, cov)
        if not why and self.shape_check is not None:
            why = self.shape_check(res.corners, size)
        if why:
            return Fit(None, res.ecc, why)
        return Fit(raw, res.ecc, "", cov, res.corners, res.corner_cov, res)

    def _fit(self, gray: np.ndarray, corners: np.ndarray, min_ecc: float, lens=None) -> Fit:
        """``corners`` (raw px) refined (:meth:`_refine_direct`), then checked against slips
        (:meth:`_verified`): every candidate's way to a fit."""
        return self._verified(gray, self._refine_direct(gray, corners, min_ecc, lens), min_ecc, lens)

    def _verified(self, gray: np.ndarray, fit: Fit, min_ecc: float, lens=None) -> Fit:
        """``fit`` checked against the template's slipped copies (``moves``): the unweighted
        correlation at the fit must beat every slipped copy's by ``slip_margin``. A better
        copy is refined and checked once more; a tie refuses the candidate (a repetitive
        marker whose true place cannot be told)."""
        if fit.corners is not None and self.turns:
            fit = self._turn_checked(gray, fit, lens)
        if fit.corners is None or not self.moves:
            return fit
        for attempt in range(2):
            own, best, alt = self._slip_scores(gray, fit.ideal, lens)
            if attempt == 0 and best > own:  # the fit slipped: follow the better copy
                moved = self._refine_direct(gray, _to_raw(alt, lens), min_ecc, lens)
                if moved.corners is not None:
                    fit = moved
                    continue
            if own < fit.ecc - self.config.slip_max_gap:
                # the robust weights hide part of the outline: a lattice fitted across itself (turned,
                # stretched) or a covered marker; a repetitive marker must be explained whole
                return Fit(None, fit.ecc, f"repetitive pattern: part of the outline does not match (unweighted "
                                          f"correlation {own:.3f} against {fit.ecc:.3f} weighted)")
            if best < own - self.config.slip_margin:
                return fit
            break
        return Fit(None, fit.ecc, f"repetitive pattern: a slipped copy fits as well (correlation "
                                  f"{best:.3f} against {own:.3f})")

    def _turn_checked(self, gray: np.ndarray, fit: Fit, lens=None) -> Fit:
        """``fit`` refused when one of its outline's other labellings (``turns``: a tag's quarter
        turns) explains the frame as well, unweighted: robust weights can drop the few cells that
        tell the turns apart, so a wrong turn may refine to a correlation of 0.99 (seen on a
        pasted tag whose right turn had failed)."""
        own, *others = self.refiner.screen_turns(gray, fit.ideal, (0, *self.turns), weighted=False, lens=lens)
        own = -1.0 if own is None else own
        for k, sc in zip(self.turns, others):
            if sc is not None and sc > own - self.config.slip_margin:
                return Fit(None, fit.ecc, f"self-similar marker: its outline turned by {90 * k} deg fits as well "
                                          f"(unweighted correlation {sc:.3f} against {own:.3f})")
        return fit

    def _slip_scores(self, gray: np.ndarray, ideal: np.ndarray, lens):
        """``(unweighted correlation at the fit, the best slipped copy's, that copy's ideal corners)``."""
        H = homography_4pt(self.refiner.outline, ideal)
        own = self.refiner.screen(gray, ideal, weighted=False, lens=lens)
        own = -1.0 if own is None else own
        best, alt = -1.0, ideal
        for move in self.moves:
            c = apply_homography(H, move)
            sc = self.refiner.screen(gray, c, weighted=False, lens=lens)
            if sc is not None and sc > best:
                best, alt = sc, c
        return own, best, alt

    def _unpinned(self, corners: np.ndarray, cov: np.ndarray) -> str:
        """Why ``corners`` (4, 2) raw px with covariance ``cov`` (8, 8) are not pinned down: their
        largest 1-sigma above ``max_corner_sigma_px`` or ``max_corner_sigma_frac`` of the shortest
        side, whichever is larger; '' when they are."""
        sig = float(np.sqrt(np.max(np.diag(cov))))
        limit = max(self.config.max_corner_sigma_px, self.config.max_corner_sigma_frac * float(edge_lengths(corners).min()))
        return f"corners not pinned down (sigma {sig:.1f} px > {limit:.1f})" if sig > limit else ""

    def _small_quad_ecc(self, corners: np.ndarray) -> float:
        """The correlation a quad this small needs: ``small_min_ecc`` at ``min_side_px``,
        falling linearly to 0 (no extra demand) at ``small_side_px``; fewer pixels match a
        wrong region by chance more easily (measured: a 17 px quad on flat paint at 0.77)."""
        cfg = self.config
        side = float(edge_lengths(corners).min())
        if side >= cfg.small_side_px:
            return 0.0
        t = (cfg.small_side_px - side) / max(cfg.small_side_px - cfg.min_side_px, 1e-9)
        return cfg.min_ecc_direct + min(1.0, t) * (cfg.small_min_ecc - cfg.min_ecc_direct)

    def _confirm(self, gray: np.ndarray, corners: np.ndarray, keypoints: bool = True, lens=None):
        """The proposal refined directly (its two best-screened corner labellings, see ``turns``),
        else (``keypoints``: the first proposal only, which bounds the time per frame) keypoints
        near it; each accepted fit verified against slips. ``(Fit, how)``."""
        cfg = self.config
        turns = [0]
        if cfg.try_rotations and self.turns:
            # relabellings screened without robust weights (with them, a tag's wrong turn refines to
            # a correlation of 0.99: the differing code cells are weighted out); the best two refined
            sc = self._screens(gray, corners, (0, *self.turns), lens, weighted=False)
            turns = sorted(sc, key=lambda k: -sc[k])[:2]
        why_direct, ecc = "", None
        for k in turns:
            fit = self._fit(gray, np.roll(corners, -k, axis=0), cfg.min_ecc_direct, lens)
            if fit.corners is not None:
                return fit, "direct" if k == 0 else "turned"
            why_direct, ecc = why_direct or fit.why, fit.ecc
        if cfg.any_roll:
            # refused as labelled: a marker rolled beyond the networks' training may be proposed in
            # place with its corners labelled from another corner (a chessboard's half turn then
            # anti-correlates, ecc near -1); the best-screened other labelling is refined once
            rest = [k for k in (1, 2, 3) if k not in turns]
            sc = self._screens(gray, corners, rest, lens, weighted=False)
            k = max(sc, key=sc.get) if sc else None
            if k is not None and sc[k] >= cfg.screen_min:
                fit = self._fit(gray, np.roll(corners, -k, axis=0), cfg.min_ecc_direct, lens)
                if fit.corners is not None:
                    return fit, "turned"
        if not (cfg.region_keypoints and keypoints):
            return Fit(None, ecc, f"direct: {why_direct}"), ""
        det = self.keypoints.detect_near(gray, corners, pad=cfg.region_pad, max_marker_px=cfg.region_marker_px,
                                         refine=False, level_match=cfg.region_level_match)
        if not det.found:
            return Fit(None, ecc, f"direct: {why_direct}; keypoints: {det.reason or 'refinement refused'}"), ""
        fit = self._fit(gray, det.corners, cfg.min_ecc, lens)
        if fit.corners is not None or not cfg.region_ecc_fallback:
            return (fit, "keypoints") if fit.corners is not None else \
                (Fit(None, fit.ecc, f"direct: {why_direct}; keypoints: {fit.why}"), "")
        # the sub-pixel refiner refused the keypoint quad (occlusion, a rough affine model): the
        # keypoint detector's own ECC (raw px, no lens model), with its own gate, then the refiner from there
        kd = self.keypoints
        H = cv2.getPerspectiveTransform(kd.outline.astype(np.float32), det.corners.astype(np.float32))
        rc, recc = kd.refine_ecc(gray, H.astype(np.float64), det.corners)
        need = kd.config.min_ecc_fallback if det.model == "affine+ecc" else kd.config.min_ecc
        if rc is not None and recc is not None and recc >= need:
            fit = self._fit(gray, rc, cfg.min_ecc, lens)
            if fit.corners is not None:
                return fit, "keypoints"
            if not self.moves:
                return Fit.unrefined(rc, recc, lens), "keypoints+ecc"
        return Fit(None, ecc, f"direct: {why_direct}; keypoints: refinement refused"), ""

    def detect(self, image: np.ndarray, hint: np.ndarray | None = None, lens=None) -> Detection:
        """Detect the marker in a BGR (or grey) frame. ``hint``: the previous frame's corners
        ``(4, 2)`` (raw px), refined first (tracking); the proposer runs when that fails.
        ``lens``: the frame's camera when it has distortion (see the class docstring)."""
        t0 = time.perf_counter()
        img = np.asarray(image)
        if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
            raise InputError(f"image: expected (H, W) grey or (H, W, 3) BGR, got shape {img.shape}")
        if img.dtype != np.uint8:
            raise InputError(f"image: expected uint8 pixels, got {img.dtype}")
        gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        bgr = img if img.ndim == 3 and not self.config.grey_networks else cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
        if hint is not None:
            fit = self._fit(gray, np.asarray(hint, np.float64).reshape(4, 2), self.config.track_min_ecc, lens)
            if fit.corners is not None:
                return self._found(gray, lens, fit, 1.0, [], t0, "track")
        small, scale, props = self._peaks(bgr)
        accepted, reasons = self._candidates(gray, small, scale, props, lens)
        for turn in ((1, 3, 2) if self.config.any_roll and not accepted else ()):
            # nothing at the networks' rolls: the frame turned (a portrait camera, a marker upside down);
            # there the best peak only (a repetitive marker's every peak: copies on a screen outscore
            # it), screened first, without the keypoint search (time on absent frames)
            _, _, props = self._peaks(bgr, turn, (small, scale))
            accepted, more = self._candidates(gray, small, scale, props if self.moves else props[:1], lens,
                                              first_pass=False)
            reasons += more
            if accepted:
                break
        if not accepted and self.config.fallback_classical:
            det = self.keypoints.detect(gray)
            if det.found:
                fit = self._fit(gray, det.corners, self.config.min_ecc, lens)
                if fit.corners is None and not self.moves:
                    fit = Fit.unrefined(det.corners, det.ecc, lens)
                if fit.corners is not None:
                    return self._found(gray, lens, fit, det.score, [], t0, "classical")
            reasons.append(f"classical: {det.reason or 'refused'}")
        if not accepted:
            # the two reasons shown: refined candidates' (and the keypoint search's) first, quick screens'
            # last (why a fit was refused tells more than a screen's low correlation), each in the order tried
            reasons = sorted(reasons, key=lambda why: why.startswith(_SCREENED)) or ["no proposal above the score threshold"]
            return Detection(False, reason="; ".join(reasons[:2]), ecc=None, ms=(time.perf_counter() - t0) * 1000)
        accepted.sort(key=lambda a: -a[0])
        _, fit, score, how = accepted[0]
        return self._found(gray, lens, fit, score, [a[1].corners for a in accepted[1:]], t0, how)

    def _candidates(self, gray: np.ndarray, small: np.ndarray, scale, props, lens, first_pass: bool = True):
        """The proposals confirmed: ``([(ecc * score, Fit, score, how)], reasons of the refused)``.
        In the ``first_pass`` the first proposal may get the keypoint search, and is refined
        unscreened when its score reaches ``screen_first_below``; below it, and for later proposals
        (and every one of a later pass), the screen as labelled must reach ``screen_min`` first (a
        weak first peak labelled from the wrong corner is then left to the turned passes of
        ``any_roll``: measured, the same detections)."""
        cfg = self.config
        accepted, reasons = [], []
        for score, raw in props:
            if accepted and score < cfg.copy_min_score:
                break  # one marker found; weaker peaks are not looked at as copies
            corners = self._corrected(small, scale, raw)
            if any(np.linalg.norm(corners.mean(0) - a[1].corners.mean(0)) < 0.3 * _size(a[1].corners) for a in accepted):
                continue  # a second peak on the marker already found
            first = first_pass and not reasons and not accepted
            # the quick screen needs corners within a fraction of the pattern's period: a repetitive
            # marker's (a chessboard's) proposal half a square off screens near 0 though it refines well
            if (not first or score < cfg.screen_first_below) and cfg.screen_min > 0 and not self.moves:
                sc = self._screen(gray, corners, lens)
                if sc < cfg.screen_min:
                    reasons.append(f"{_SCREENED} {max(sc, 0.0):.2f} < {cfg.screen_min:.2f}")
                    continue
            fit, how = self._confirm(gray, corners, keypoints=first, lens=lens)
            if fit.corners is None:
                reasons.append(fit.why)
                continue
            c = fit.corners
            if any(np.linalg.norm(c.mean(0) - a[1].corners.mean(0)) < 0.5 * _size(a[1].corners) for a in accepted):
                continue  # the same marker proposed twice
            accepted.append((fit.ecc * score, fit, score, how))
        return accepted, reasons

    def _found(self, gray: np.ndarray, lens, fit: Fit, score, others, t0, mode) -> Detection:
        """The detection of the fit kept, its corners polished (``QuadRefiner.polish``; the
        correlation and every gate are the fit's own, and the polished corners must meet its
        sigma gate too, ``_unpinned``). A keypoint quad kept unrefined meets the ``shape_check``
        here (the refined ones met it among their gates)."""
        if fit.refined is None and self.shape_check is not None:
            why = self.shape_check(fit.ideal, (gray.shape[1], gray.shape[0]))
            if why:
                return Detection(False, reason=why, ecc=fit.ecc, ms=(time.perf_counter() - t0) * 1000)
        if fit.refined is not None:
            res = self.refiner.polish(gray, fit.refined, lens)
            if res is not fit.refined:
                cov = _cov_to_raw(res.corner_cov, res.corners, lens)
                fit = Fit(_to_raw(res.corners, lens), fit.ecc, "", cov, res.corners, res.corner_cov, res)
                # the corners returned meet the fit's own sigma gate (a polish gone loose on a small quad
                # had left false alarms at 4-12 px sigma; never seen on a true detection: 0 of 513 held out)
                why = "" if cov is None else self._unpinned(fit.corners, cov)
                if why:
                    return Detection(False, reason=f"polished: {why}", ecc=fit.ecc, ms=(time.perf_counter() - t0) * 1000)
        ecc = float(fit.ecc)
        conf = float(score) * float(np.clip((ecc - 0.3) / 0.6, 0.0, 1.0))
        return Detection(True, corners=np.asarray(fit.corners, np.float64), score=conf, ecc=ecc,
                         ms=(time.perf_counter() - t0) * 1000, model=f"learned/{mode}", ideal_corners=fit.ideal,
                         corner_cov=fit.cov, ideal_corner_cov=fit.ideal_cov if fit.cov is not None else None,
                         copies=1 + len(others), others=[np.round(o, 3).tolist() for o in others])


_SCREENED = "screen"  # how a reason of a candidate refused by the quick screen begins (shown after the others)


def grey_view(bgr: np.ndarray) -> np.ndarray:
    """What grey networks see of a BGR (or grey) uint8 frame: its grey level in all three channels."""
    g = bgr if bgr.ndim == 2 else cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    return cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)


def _to_ideal(raw: np.ndarray, lens) -> np.ndarray:
    return raw if lens is None else lens.undistort_points(raw)


def _to_raw(ideal: np.ndarray, lens) -> np.ndarray:
    return ideal if lens is None else lens.distort_points(ideal)


def _cov_to_raw(cov: np.ndarray | None, ideal: np.ndarray, lens) -> np.ndarray | None:
    """A corner covariance ``(8, 8)`` in ideal px^2 carried through the lens (its Jacobian at
    each corner) to raw px^2."""
    if cov is None or lens is None:
        return cov
    J = np.zeros((8, 8))
    for k, Jk in enumerate(lens.distortion_jacobian(ideal)):
        J[2 * k:2 * k + 2, 2 * k:2 * k + 2] = Jk
    return J @ cov @ J.T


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


def self_similar_moves(template: np.ndarray, min_corr: float = 0.8, side: int = 128,
                       max_moves: int = 12) -> list[np.ndarray]:
    """The template's slipped copies of itself: ``[(4, 2) corners, full-template px]``, each the
    outline moved by a shift (and quarter turn) under which the template matches itself at
    ``min_corr`` or more zero-mean normalised correlation over the overlap (at least half the
    template). A chessboard gives its two-square shifts (and one-square diagonals), a tiled
    poster its tiles; a photograph usually nothing.

    If the refiner settles on such a copy, the frame's true outline is the fit's homography
    applied to these corners. Moves that only relabel the same outline (a tag's quarter turns)
    are left out: they are told apart by screening the labellings, not here. Computed on a
    ``side`` px copy by FFT (masked correlation), best ``max_moves`` first."""
    g = template if template.ndim == 2 else cv2.cvtColor(template, cv2.COLOR_BGR2GRAY)
    H0, W0 = g.shape[:2]
    square = abs(W0 / H0 - 1.0) <= 0.1
    w, h = (side, side) if square else ((side, max(8, round(side * H0 / W0))) if W0 >= H0
                                        else (max(8, round(side * W0 / H0)), side))
    a = cv2.resize(g, (w, h), interpolation=cv2.INTER_AREA).astype(np.float64)
    if a.std() < 1e-6:
        return []
    outline_s = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    to_full = np.array([W0 / w, H0 / h])
    found = []
    for k in ((0, 1, 2, 3) if square else (0, 2)):
        b = np.rot90(a, -k)
        A = _turn_affine(h, w, -k)  # r: rotated-image px -> template px
        ncc, overlap = _masked_ncc(a, b)
        ncc = ncc.astype(np.float32)
        peaks = (ncc >= cv2.dilate(ncc, np.ones((5, 5), np.uint8))) & (ncc >= min_corr) \
            & (overlap >= 0.5 * w * h)
        for iy, ix in zip(*np.nonzero(peaks)):
            sy, sx = (iy if iy < h else iy - 2 * h), (ix if ix < w else ix - 2 * w)  # T(p) ~ R_k(p - s)
            sx, sy = sx + _vertex(ncc[iy, ix - 1], ncc[iy, ix], ncc[iy, (ix + 1) % ncc.shape[1]]), \
                sy + _vertex(ncc[iy - 1, ix], ncc[iy, ix], ncc[(iy + 1) % ncc.shape[0], ix])
            # the true outline is g^-1(outline), g(p) = r(p - s): g^-1(q) = r^-1(q) + s
            q = (outline_s - A[:, 2]) @ np.linalg.inv(A[:, :2]).T + [sx, sy]
            corners = (q + 0.5) * to_full - 0.5
            full_outline = (outline_s + 0.5) * to_full - 0.5
            same_set = max(float(np.min(np.linalg.norm(full_outline - c, axis=1))) for c in corners)
            if same_set < 0.08 * min(W0, H0):
                continue  # the same outline relabelled, or the template itself (its correlation peak's flank)
            found.append((round(float(ncc[iy, ix]) * 20) / 20, float(np.abs(q - outline_s).max()) / max(w, h),
                          corners))
    found.sort(key=lambda f: (-f[0], f[1]))  # the best copies first, the nearest of equals first
    return [c for _, _, c in found[:max_moves]]


def _vertex(a: float, b: float, c: float) -> float:
    """Offset (-0.5..0.5) of the vertex of the parabola through ``(-1, a), (0, b), (1, c)``."""
    den = a - 2.0 * b + c
    return float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) if den < 0 else 0.0


_CV_TURN = {1: cv2.ROTATE_90_COUNTERCLOCKWISE, 2: cv2.ROTATE_180, 3: cv2.ROTATE_90_CLOCKWISE}  # np.rot90(img, k)


@functools.lru_cache(maxsize=32)
def _turn_affine(h: int, w: int, turn: int) -> np.ndarray:
    """``(2, 3)``: px of an ``(h, w)`` image turned by ``np.rot90(img, turn)`` -> px of the image."""
    xs, ys = np.mgrid[0:h, 0:w][::-1]
    return _affine_from_grids(np.rot90(xs, turn), np.rot90(ys, turn))


def _affine_from_grids(rx: np.ndarray, ry: np.ndarray) -> np.ndarray:
    """``(2, 3)`` affine map from a rotated image's px to the source's, given the source
    coordinates ``rx, ry`` at each rotated pixel (an exact quarter-turn map)."""
    h, w = rx.shape
    src = np.array([[0, 0], [w - 1, 0], [0, h - 1]], np.float64)
    dst = np.array([[rx[0, 0], ry[0, 0]], [rx[0, w - 1], ry[0, w - 1]], [rx[h - 1, 0], ry[h - 1, 0]]])
    M = np.linalg.solve(np.c_[src, np.ones(3)], dst)  # (3, 2)
    return M.T


def _masked_ncc(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Zero-mean normalised correlation of ``a (h, w)`` with ``b (h, w)`` shifted by ``s``,
    over their overlap, for every shift: ``(ncc, overlap px)``, each ``(2h, 2w)`` with shift
    ``s`` at index ``s mod (2h, 2w)`` (``a(p)`` against ``b(p - s)``)."""
    if a.shape != b.shape:
        raise InputError(f"_masked_ncc: shapes {a.shape} and {b.shape} differ")
    h, w = a.shape
    shape = (2 * h, 2 * w)

    def F(x):
        return np.fft.rfft2(x, shape)

    def corr(fa, fb):  # sum_p f(p) g(p - s)
        return np.fft.irfft2(fa * np.conj(fb), shape)

    ma, mb = np.ones_like(a), np.ones_like(b)
    Fa, Fb, Fma, Fmb = F(a), F(b), F(ma), F(mb)
    n = np.maximum(corr(Fma, Fmb), 0.0)
    safe = np.maximum(n, 1.0)
    sa, sb = corr(Fa, Fmb), corr(Fma, Fb)
    saa, sbb, sab = corr(F(a * a), Fmb), corr(Fma, F(b * b)), corr(Fa, Fb)
    va = np.maximum(saa - sa * sa / safe, 0.0)
    vb = np.maximum(sbb - sb * sb / safe, 0.0)
    den = np.sqrt(va * vb)
    ncc = np.where((den > 1e-6 * safe * (a.var() + 1e-12)) & (n > 8), (sab - sa * sb / safe) / np.maximum(den, 1e-12), 0.0)
    return ncc, n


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
