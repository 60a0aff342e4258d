"""Photometric quad refiner: bad input, exact round trips, rendered scenes (accuracy from
perturbed corners, no shrink bias on clean renders, motion blur), and the correlation score
separating the marker from wrong regions."""
import cv2
import numpy as np
import pytest
from helpers import H_M, W_M, default_template

from markerdepth.detect.refine import QuadRefiner, RefineConfig, RefineResult
from markerdepth.errors import InputError

CLEAN = {"blur_prob": 0.0, "motion_blur_prob": 0.0, "occlusion_prob": 0.0, "noise_sigma": (0.0, 0.0),
         "jpeg_quality": (95, 95), "max_illumination": 0.0, "max_vignette": 0.0}


def held_out(**kw):
    """Issue 2's held-out setting (as ``benchmarks/_common.heldout_config``)."""
    from markerdepth.data_gen.render import SceneConfig

    base = {"image_size": (640, 480), "hfov_deg": (62.0, 62.0), "range_m": (0.6, 6.0), "max_view_angle_deg": 55.0,
            "max_roll_deg": 20.0}
    return SceneConfig(**{**base, **kw})


def scenes(cfg, seed: int, n: int):
    """``n`` rendered scenes: ``[(grey (480, 640) uint8, true corners (4, 2) or None when absent)]``."""
    from markerdepth.data_gen.render import SceneRenderer

    ren = SceneRenderer(default_template(), W_M, H_M, cfg, seed=seed)
    out = []
    for i in range(n):
        img, lab = ren.render_index(i)
        out.append((cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), None if lab.get("absent") else np.asarray(lab["corners_px"])))
    return out


def perturb(c: np.ndarray, rng, px: float = 3.0, scale: float = 0.03) -> np.ndarray:
    ang = rng.uniform(0, 2 * np.pi, 4)
    m = c.mean(0)
    return m + (c - m) * (1 + scale * rng.choice([-1.0, 1.0])) + px * np.stack([np.cos(ang), np.sin(ang)], 1)


def rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(((a - b) ** 2).sum(1).mean()))


def radial(est: np.ndarray, true: np.ndarray) -> float:
    u = true - true.mean(0)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return float(((est - true) * u).sum(1).mean())


@pytest.fixture(scope="module")
def refiner():
    return QuadRefiner(default_template(), RefineConfig.coarse_start())


def pasted(width: int):
    """The template area-resized to ``width`` px pasted at integer offset (100, 80) on grey:
    ``(frame, exact corners)``."""
    t = cv2.cvtColor(default_template(), cv2.COLOR_BGR2GRAY)
    h = round(width * 0.75)
    small = cv2.resize(t, (width, h), interpolation=cv2.INTER_AREA)
    frame = np.full((480, 640), 60, np.uint8)
    frame[80:80 + h, 100:100 + width] = small
    return frame, np.array([[99.5, 79.5], [99.5 + width, 79.5], [99.5 + width, 79.5 + h], [99.5, 79.5 + h]])


# ----------------------------------------------------------------------------- bad input
def test_bad_inputs_raise(refiner):
    frame, true = pasted(170)
    with pytest.raises(InputError, match="gray"):
        refiner.refine(frame.astype(np.float32), true)
    with pytest.raises(InputError, match="gray"):
        refiner.refine(np.dstack([frame] * 3), true)
    with pytest.raises(InputError, match="corners"):
        refiner.refine(frame, true[:3])
    with pytest.raises(InputError, match="NaN"):
        refiner.refine(frame, np.where(np.eye(4, 2, dtype=bool), np.nan, true))
    with pytest.raises(InputError, match="template"):
        QuadRefiner(np.zeros((50, 50), np.uint8))
    with pytest.raises(InputError, match="template"):
        QuadRefiner(np.zeros((50, 50, 2), np.uint8))
    with pytest.raises(InputError, match="too small"):
        QuadRefiner(np.arange(25, dtype=np.uint8).reshape(5, 5))


def test_implausible_quads_are_refused_not_raised(refiner):
    frame, true = pasted(170)
    for quad, why in [(true[[1, 0, 3, 2]], "convex"), (true[0] + 3 * (true - true[0]) / 170, "small"),
                      (true + 1000, "outside")]:
        r = refiner.refine(frame, quad)
        assert isinstance(r, RefineResult) and not r.ok and r.corners is None
        assert why in r.reason, r.reason


# ----------------------------------------------------------------------------- exact round trips
@pytest.mark.parametrize("width, tol", [(60, 0.08), (170, 0.08), (240, 0.15), (320, 0.25)])
def test_exact_paste_round_trip(refiner, width, tol):
    """The template pasted at known corners (grey and BGR templates): from 3 px + 3 % off to
    < 0.08 px. 240 and 320 px wide are fitted area-downscaled by 2, less exactly: the double
    area-averaging of the frame matches no template level exactly (a known 0.1-0.2 px residual)."""
    frame, true = pasted(width)
    rng = np.random.default_rng(width)
    grey = QuadRefiner(cv2.cvtColor(default_template(), cv2.COLOR_BGR2GRAY), RefineConfig.coarse_start())
    for q in (refiner, grey):
        for _ in range(2):
            c0 = perturb(true, rng, 3.0, 0.03)
            r = q.refine(frame, c0)
            assert r.ok, r.reason
            assert r.corners.shape == (4, 2) and r.corners.dtype == np.float64
            assert rms(r.corners, true) < tol, (rms(c0, true), rms(r.corners, true))
            assert r.ecc > 0.98 and r.iterations > 0 and r.ms > 0
            assert np.allclose(cv2.perspectiveTransform(q.outline[None].astype(np.float64), r.H)[0], r.corners)


# ----------------------------------------------------------------------------- rendered scenes
def test_damaged_scenes_from_perturbed_corners(refiner):
    """Held-out damaged renders (blur, noise, JPEG, occluders, gamma, colour cast): from 3 px +
    3 % scale off, the median corner RMS ends under 0.5 px and far below the start."""
    rng = np.random.default_rng(11)
    e0, e1 = [], []
    for gray, true in scenes(held_out(), 4243, 20):
        c0 = perturb(true, rng)
        r = refiner.refine(gray, c0)
        e0.append(rms(c0, true))
        e1.append(rms(r.corners, true) if r.ok else rms(c0, true))
    assert np.median(e1) < 0.5, np.round(e1, 2)
    assert np.median(e1) < np.median(e0) / 5, (np.median(e0), np.median(e1))
    assert np.mean(np.array(e1) < 1.0) >= 0.75, np.round(e1, 2)


def test_no_shrink_bias_on_clean_renders(refiner):
    """Clean renders: the mean signed radial error is within 0.1 px (ECC shrank by ~0.35 px)."""
    rng = np.random.default_rng(5)
    rad, err = [], []
    for gray, true in scenes(held_out(**CLEAN), 777, 16):
        r = refiner.refine(gray, perturb(true, rng))
        assert r.ok, r.reason
        rad.append(radial(r.corners, true))
        err.append(rms(r.corners, true))
    assert abs(np.mean(rad)) < 0.1, np.round(rad, 3)
    assert np.median(err) < 0.25, np.round(err, 3)


def test_motion_blur_is_matched(refiner):
    """Motion-blurred renders: a blur kernel is matched and the corners end within ~1 px."""
    rng = np.random.default_rng(9)
    cfg = held_out(motion_blur_prob=1.0, blur_prob=0.0, occlusion_prob=0.0, max_motion_px=8.0)
    errs, blurred = [], 0
    for gray, true in scenes(cfg, 99, 8):
        r = refiner.refine(gray, perturb(true, rng))
        errs.append(rms(r.corners, true) if r.ok else 9.9)
        blurred += bool(r.blur)
    assert np.median(errs) < 0.8, np.round(errs, 2)
    assert blurred >= 4


def test_wrong_region_gets_low_correlation(refiner):
    """A marker-sized quad on scenes without the marker scores far below the true marker."""
    rng = np.random.default_rng(2)
    res = [refiner.refine(g, perturb(t, rng)) for g, t in scenes(held_out(occlusion_prob=0.0), 31, 6)]
    true_scores = [r.ecc for r in res if r.ok]
    assert len(true_scores) >= 5, [r.reason for r in res]
    wrong = []
    for gray, _ in scenes(held_out(absent_fraction=1.0), 32, 6):
        m = np.array([320.0, 240.0])
        quad = m + np.array([[-80.0, -60.0], [80.0, -60.0], [80.0, 60.0], [-80.0, 60.0]]) * rng.uniform(0.5, 1.5)
        r = refiner.refine(gray, quad)
        wrong.append(r.ecc if r.ecc is not None else -1.0)
    assert min(true_scores) > 0.8, true_scores
    assert max(wrong) < 0.6, wrong


def test_config_round_trip():
    cfg = RefineConfig.coarse_start(max_pixels=500, deblur=False)
    assert RefineConfig(**cfg.to_dict()) == cfg
    frame, true = pasted(120)
    r = QuadRefiner(default_template(), cfg).refine(frame, perturb(true, np.random.default_rng(0)))
    assert r.ok and r.blur == "" and rms(r.corners, true) < 0.1


def test_least_median_start_sees_past_a_high_contrast_occluder():
    """``_least_median_start`` (``RefineConfig.prefit_subsets``): with a fifth of the samples
    replaced by a high-contrast pattern (an occluding photograph), the plain least squares is
    dragged off the marker's appearance, the least-median start is not; without subsets it is the
    plain fit, and the setting is validated."""
    from markerdepth.detect._refine_core import lsq
    from markerdepth.detect.refine import _least_median_start

    rng = np.random.default_rng(4)
    n = 600
    t = rng.uniform(0, 1, n).astype(np.float32)
    x, y = rng.uniform(-1, 1, (2, n)).astype(np.float32)
    B = np.stack([t, t * t, np.ones(n, np.float32), x, y], 1)
    true = np.float32([150.0, -30.0, 40.0, 5.0, -3.0])
    Iw = B @ true + rng.normal(0, 1.0, n).astype(np.float32)
    occ = np.flatnonzero(x > 0.6)  # one side, a fifth of the samples
    Iw[occ] = rng.choice([0.0, 255.0], occ.size).astype(np.float32)
    plain = lsq(B, Iw)
    start = _least_median_start(B, Iw, plain, 16)
    ok = np.setdiff1d(np.arange(n), occ)
    assert np.median(np.abs(Iw[ok] - B[ok] @ start)) < 2.0 < np.median(np.abs(Iw[ok] - B[ok] @ plain))
    assert np.array_equal(_least_median_start(B, Iw, plain, 0), plain)
    assert np.array_equal(_least_median_start(B, Iw, plain, 16), start)  # seeded: the same every time
    with pytest.raises(InputError, match="prefit_subsets"):
        RefineConfig(prefit_subsets=-1)


# ----------------------------------------------------------------------------- occluders, screen
def _occluded(frame: np.ndarray, true: np.ndarray, frac: float, seed: int) -> np.ndarray:
    """``frame`` with a flat bright rectangle over the lower right ``frac`` of the quad's box
    (a hand, a cable, a sticker: nothing the template can explain)."""
    rng = np.random.default_rng(seed)
    out = frame.copy()
    lo, hi = true.min(0), true.max(0)
    w = (hi - lo) * np.sqrt(frac)
    x0, y0 = (hi - w).astype(int)
    out[y0:int(hi[1]) + 6, x0:int(hi[0]) + 6] = int(rng.integers(215, 240))
    return out


def test_robust_weights_keep_an_occluded_marker():
    """A tenth of the marker's box covered by a flat patch: robust appearance weights before
    the first step and a correlation weighted by them (the learned detector's settings) keep the
    corners within 0.2 px and the correlation near 1; without them the correlation drops by more
    than 0.2. (Blur matching is off here: an occluder's edge can pass for blur, a separate
    matter; measured on held-out scenes, weighting the blur's choice too did not help.)"""
    frame, true = pasted(170)
    occ = _occluded(frame, true, 0.1, 0)
    base = {**RefineConfig().to_dict(), "deblur": False}
    robust = QuadRefiner(default_template(), RefineConfig(**base))
    plain = QuadRefiner(default_template(), RefineConfig(**{**base, "prefit_iters": 0, "weighted_ecc": False}))
    rng = np.random.default_rng(4)
    for _ in range(3):
        c0 = perturb(true, rng, 2.0, 0.02)
        r = robust.refine(occ, c0)
        assert r.ok, r.reason
        assert rms(r.corners, true) < 0.2 and r.ecc > 0.97, (rms(r.corners, true), r.ecc)
        assert 0.5 < r.inliers < 1.0
        p = plain.refine(occ, c0)
        assert p.ecc is None or p.ecc < r.ecc - 0.2, (p.ecc, r.ecc)


def test_weighted_correlation_ignores_zero_weight_samples():
    """``_correlation`` with weights: samples of weight 0 do not count (the marker's correlation
    is the same with a corrupted half given weight 0 as without that half)."""
    from markerdepth.detect.refine import _correlation

    rng = np.random.default_rng(0)
    n = 400
    T = rng.uniform(0, 1, (n, 1)).astype(np.float32)
    xy = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    B = np.concatenate([T, T * T, np.ones((n, 1), np.float32), xy], 1)
    Iw = (0.8 * T[:, 0] + 0.1 + 0.05 * rng.normal(size=n)).astype(np.float32)
    bad = Iw.copy()
    bad[: n // 2] = rng.uniform(0, 1, n // 2)
    w = np.r_[np.zeros(n // 2), np.ones(n - n // 2)].astype(np.float32)
    half = _correlation(B[n // 2:], Iw[n // 2:], 1)
    assert _correlation(B, bad, 1, w) == pytest.approx(half, abs=1e-5)
    assert _correlation(B, bad, 1) < half - 0.2


def test_screen_scores_without_refining(refiner):
    """``screen``: high at the true corners, still clearly positive 2 px off, low on an empty
    region; None for an implausible quad; bad input raises like ``refine``."""
    frame, true = pasted(170)
    at_truth = refiner.screen(frame, true)
    off = refiner.screen(frame, perturb(true, np.random.default_rng(1), 2.0, 0.02))
    assert at_truth > 0.95 and off > 0.6, (at_truth, off)
    assert refiner.screen(frame, true) == at_truth  # deterministic
    gray, _ = scenes(held_out(absent_fraction=1.0), 32, 1)[0]
    wrong = refiner.screen(gray, true + np.array([150.0, 100.0]))
    assert wrong is not None and wrong < 0.5, wrong
    assert refiner.screen(frame, true[[1, 0, 3, 2]]) is None
    with pytest.raises(InputError, match="corners"):
        refiner.screen(frame, true[:3])
    with pytest.raises(InputError, match="gray"):
        refiner.screen(frame.astype(np.float32), true)


def test_screen_turns_equals_one_screen_per_labelling(refiner):
    """``screen_turns``: the relabelled corners' screens, sharing the working frame, exactly what
    one ``screen`` of each ``np.roll(corners, -k)`` gives (weighted and not); the true labelling
    first; None for an implausible quad; no turns, no screens."""
    frame, true = pasted(170)
    c = perturb(true, np.random.default_rng(2), 1.0, 0.01)
    for weighted in (False, True):
        got = refiner.screen_turns(frame, c, (0, 1, 2, 3), weighted=weighted)
        assert got == [refiner.screen(frame, np.roll(c, -k, axis=0), weighted=weighted) for k in range(4)]
        assert got[0] > max(got[1:]) + 0.3, got
    assert refiner.screen_turns(frame, true[[1, 0, 3, 2]], (0, 2)) == [None, None]
    assert refiner.screen_turns(frame, true, ()) == []


# ----------------------------------------------------------------------------- corner covariance
def _noisy(frame: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.clip(frame + rng.normal(0, sigma, frame.shape), 0, 255).astype(np.uint8)


def test_corner_covariance_matches_the_scatter_over_noise():
    """The raw corner covariance (``cov_scale`` 1) against the truth it estimates: the same
    pasted marker under 24 draws of white pixel noise (sigma 6 grey levels), refined from
    perturbed corners. The reported per-corner sigma (median over draws) is within a factor 1.6
    of the corners' actual scatter about the truth, per corner; a symmetric positive definite
    (8, 8) every time. (Rendered scenes' noise is blurred, JPEG-coded and resampled, hence
    correlated: there the default ``cov_scale`` of 2.5 is what matches, see docs/detector.md.)"""
    frame, true = pasted(120)
    ref = QuadRefiner(default_template(), RefineConfig(**{**RefineConfig().to_dict(), "deblur": False,
                                                          "cov_scale": 1.0}))
    rng = np.random.default_rng(7)
    errs, sig = [], []
    for s in range(24):
        r = ref.refine(_noisy(frame, 6.0, s), perturb(true, rng, 1.5, 0.01))
        assert r.ok, r.reason
        C = r.corner_cov
        assert C.shape == (8, 8) and np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
        errs.append(r.corners - true)
        sig.append(np.sqrt(np.diag(C).reshape(4, 2).sum(1)))
    scatter = np.sqrt((np.asarray(errs) ** 2).sum(2).mean(0))  # (4,) rms distance per corner
    reported = np.median(np.asarray(sig), 0)
    assert np.all(reported > scatter / 1.6) and np.all(reported < scatter * 1.6), (reported, scatter)


def test_corner_covariance_grows_where_a_corner_is_covered():
    """A flat patch over the lower right corner (BR, index 2): that corner's reported sigma is the
    largest and at least twice what it is on the uncovered marker; more noise, more sigma."""
    frame, true = pasted(170)
    ref = QuadRefiner(default_template(), RefineConfig(**{**RefineConfig().to_dict(), "deblur": False}))

    def sig(img):
        r = ref.refine(img, true + 0.7)
        assert r.ok, r.reason
        return np.sqrt(np.diag(r.corner_cov).reshape(4, 2).sum(1))

    clean = sig(_noisy(frame, 3.0, 1))
    covered = sig(_noisy(_occluded(frame, true, 0.12, 0), 3.0, 1))
    assert int(np.argmax(covered)) == 2 and covered[2] > 2.0 * clean[2], (clean, covered)
    assert np.all(sig(_noisy(frame, 9.0, 1)) > 1.5 * clean)


def test_corner_prior_weighs_the_start_against_the_data():
    """``corner_prior_frac``: the gated stages' corners held to their start by a Gaussian prior
    (MAP against the residuals' robust scale). A prior far tighter than the data pins the corners
    to the start; one far looser gives the fit without a prior; the default-sized one (5 % of the
    side) on a clean marker moves the fit by less than 0.05 px and leaves the corner covariance the
    data's (the sigma gate must still see a corner the template does not pin down). It is on by
    default; ``coarse_start`` (far-off starts) has none."""
    frame, true = _noisy(pasted(120)[0], 3.0, 2), pasted(120)[1]
    base = {**RefineConfig().to_dict(), "deblur": False, "corner_prior_frac": 0.0}
    c0 = perturb(true, np.random.default_rng(3), 1.5, 0.01)

    def fit(**kw):
        r = QuadRefiner(default_template(), RefineConfig(**{**base, **kw})).refine(frame, c0)
        assert r.ok, r.reason
        return r

    free = fit()
    assert rms(free.corners, true) < 0.1
    assert rms(fit(corner_prior_frac=1e-9, corner_prior_px=1e-4).corners, c0) < 0.01
    assert rms(fit(corner_prior_frac=1e6).corners, free.corners) < 1e-3
    mid = fit(corner_prior_frac=0.05)
    assert rms(mid.corners, free.corners) < 0.05
    ratio = np.sqrt(np.diag(mid.corner_cov) / np.diag(free.corner_cov))
    assert np.all((ratio > 0.8) & (ratio < 1.25)), ratio
    assert RefineConfig().corner_prior_frac == 0.05 and RefineConfig.coarse_start().corner_prior_frac == 0.0
    with pytest.raises(InputError, match="corner_prior"):
        RefineConfig(corner_prior_frac=-0.1)


def test_refused_refinements_carry_no_covariance(refiner):
    frame, true = pasted(170)
    r = refiner.refine(frame, true + 1000)
    assert not r.ok and r.corner_cov is None


def test_corner_jacobian_matches_finite_differences(refiner):
    """The analytic d corners / d warp parameters of the inverse-compositional update against
    central differences through ``_compose`` itself, on a foreshortened homography (float64)."""
    lvl = refiner.levels[1]
    H = np.array([[1.3, 0.2, 40.0], [-0.1, 0.9, 25.0], [4e-4, -6e-4, 1.0]])
    G = QuadRefiner._corner_jacobian(H, lvl)
    q = QuadRefiner._compose(H, np.zeros(8), lvl, np.zeros((4, 2)))[1]
    num = np.empty((8, 8))
    for k in range(8):
        dp = np.zeros(8)
        dp[k] = 1e-6
        up = QuadRefiner._compose(H, dp, lvl, q)[1]
        down = QuadRefiner._compose(H, -dp, lvl, q)[1]
        num[:, k] = ((up - down) / 2e-6).ravel()
    assert np.allclose(G, num, rtol=1e-5, atol=1e-6 * np.abs(num).max())


# ----------------------------------------------------------------------------- light and pixels
@pytest.mark.parametrize("gx, gy", [(0.3, 0.0), (0.0, 0.3), (0.25, 0.25)])
def test_polish_with_a_gain_gradient_removes_its_bias(gx, gy):
    """Light that falls off across the marker multiplies its reflectance: a 30 % gain ramp over
    the paste leaves the stages' fit (an additive gradient only) 0.1-2.7 px off; the polish
    with the gain gradient in its appearance model (the default) brings it within 0.1 px, the
    polish without it only to 0.14-1.2 px. With the corner prior (the default) one start's gated
    fit ends 4.6 px off: the polish has no prior and enough iterations to come back."""
    frame, true = pasted(170)
    h, w = frame.shape
    gain = 1.0 + gx * ((np.arange(w) - 185) / 85.0)[None, :] + gy * ((np.arange(h) - 144) / 64.0)[:, None]
    lit = np.clip(frame * gain, 0, 255).round().astype(np.uint8)
    errs = {}
    for gg in (True, False):
        ref = QuadRefiner(default_template(), RefineConfig(gain_gradient=gg, deblur=False))
        rng = np.random.default_rng(1)
        res = [ref.polish(lit, ref.refine(lit, perturb(true, rng, 1.5, 0.01))) for _ in range(4)]
        assert all(r.ok for r in res)
        errs[gg] = [rms(r.corners, true) for r in res]
    assert max(errs[True]) < 0.1, errs
    assert np.mean(errs[False]) > 2.0 * np.mean(errs[True]), errs


def test_polish_fits_on_more_pixels_and_keeps_the_gated_correlation():
    """``polish``: the accepted fit once more on ``polish_pixels`` template pixels. On 16 damaged
    held-out scenes the median corner error falls by more than 15 % (measured 0.20 -> 0.15 px);
    the correlation is the fit's own; with polishing off, or for a refused result, the result
    comes back as it is."""
    ref = QuadRefiner(default_template(), RefineConfig())
    rng = np.random.default_rng(2)
    before, after = [], []
    for gray, true in scenes(held_out(occlusion_prob=0.0), 3, 16):
        if true is None:
            continue
        r = ref.refine(gray, perturb(true, rng, 1.0, 0.01))
        if not r.ok:
            continue
        p = ref.polish(gray, r)
        assert p.ok and p.ecc == r.ecc and p.corner_cov is not None and p.blur == r.blur
        before.append(rms(r.corners, true))
        after.append(rms(p.corners, true))
    assert len(before) >= 12
    assert np.median(after) < 0.85 * np.median(before), (np.median(before), np.median(after))
    off = QuadRefiner(default_template(), RefineConfig(polish_pixels=0))
    gray, true = scenes(held_out(occlusion_prob=0.0), 3, 1)[0]
    r = off.refine(gray, true)
    assert off.polish(gray, r) is r
    refused = RefineResult(None, None, False, "no")
    assert ref.polish(gray, refused) is refused


def test_polish_refuses_an_unknown_blur_name():
    ref = QuadRefiner(default_template(), RefineConfig())
    frame, true = pasted(170)
    r = ref.refine(frame, true)
    r.blur = "smear9"
    with pytest.raises(InputError, match="smear9"):
        ref.polish(frame, r)


def test_two_level_pictures_are_told_from_photographs():
    """A printed tag and a chessboard are two-level (no tone curve is fitted for them: it is not
    identifiable); the bundled photograph, a gradient and a three-level picture are not."""
    from markerdepth.detect._refine_core import two_level

    tag = cv2.aruco.generateImageMarker(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11), 0, 200)
    chess = ((np.indices((70, 90)) // 10).sum(0) % 2 * 255).astype(np.uint8)
    assert two_level(tag) and two_level(cv2.cvtColor(chess, cv2.COLOR_GRAY2BGR))
    assert two_level(cv2.resize(tag, (150, 150), interpolation=cv2.INTER_AREA))  # a few grey edge pixels
    assert not two_level(default_template())
    assert not two_level(np.tile(np.arange(256, dtype=np.uint8), (40, 1)))
    assert not two_level(np.repeat(np.array([0, 128, 255], np.uint8), 300).reshape(30, 30))
    assert QuadRefiner(cv2.cvtColor(tag, cv2.COLOR_GRAY2BGR)).tone is False
    assert QuadRefiner(default_template()).tone is True


def test_warp_marginal_is_the_inverses_warp_block_and_survives_collinear_appearance():
    """``_warp_marginal(M)`` is ``inv(M)[:8, :8]`` for a well-conditioned normal matrix, and for
    one whose appearance columns are collinear (a duplicated column) it is the marginal of the
    same problem without the duplicate, where ``inv`` is round-off."""
    from markerdepth.detect.refine import _warp_marginal

    rng = np.random.default_rng(0)
    J = rng.normal(size=(400, 13))
    M = J.T @ J
    np.testing.assert_allclose(_warp_marginal(M), np.linalg.inv(M)[:8, :8], rtol=1e-9, atol=1e-12)
    Jd = np.concatenate([J, J[:, 9:10] * 2.0], 1)  # an appearance column twice (scaled)
    np.testing.assert_allclose(_warp_marginal(Jd.T @ Jd), np.linalg.inv(M)[:8, :8], rtol=1e-6, atol=1e-12)
    Jw = J.copy()
    Jw[:, 3] = 0.0  # a warp parameter the data do not see
    assert _warp_marginal(Jw.T @ Jw) is None or not np.all(np.isfinite(_warp_marginal(Jw.T @ Jw)))


# ------------------------------------------------------------------ anti-aliased template levels
def test_antialiased_level_keeps_flat_areas_and_removes_aliasing():
    """A uniform picture stays uniform; a grating finer than the level's pixels (period 3 source
    px, reduced 8x) is folded into a false low-frequency pattern by a plain area average, and
    all but removed by the anti-aliased one."""
    from markerdepth.detect._refine_core import antialiased_level

    flat = np.full((360, 480, 3), 117, np.uint8)
    out = antialiased_level(flat, 60, 45, 0.5)
    assert out.shape == (45, 60, 3) and out.dtype == np.float32 and np.allclose(out, 117.0, atol=1e-3)
    x = np.arange(480, dtype=np.float64)
    grating = np.tile((127.5 + 100 * np.sin(2 * np.pi * x / 3.0)).astype(np.uint8), (360, 1))
    plain = cv2.resize(grating, (60, 45), interpolation=cv2.INTER_AREA).astype(np.float64)
    aa = antialiased_level(grating, 60, 45, 0.5).astype(np.float64)
    assert plain[5:-5, 5:-5].std() > 1.0  # the aliased false pattern
    assert aa[5:-5, 5:-5].std() < 0.1 * plain[5:-5, 5:-5].std()
    assert abs(aa[5:-5, 5:-5].mean() - grating.mean()) < 1.0  # the mean level is kept


def test_level_blur_counts_towards_the_requested_smoothing():
    """A level that already carries a Gaussian of ``blur`` px is smoothed by only the rest:
    its prepared template equals that of the sharp level smoothed to the same total."""
    from markerdepth.detect._refine_core import Level

    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(rng.integers(0, 256, (64, 80)).astype(np.float32), (0, 0), 1.0)
    pre = cv2.GaussianBlur(img, (0, 0), 0.5, borderType=cv2.BORDER_REPLICATE)
    sharp, blurred = Level(img, 80, 64, 500), Level(pre, 80, 64, 500, blur=0.5)
    naive = Level(pre, 80, 64, 500)  # the same pre-blurred picture, its blur not counted
    for sigma in (1.2, 2.0):  # (OpenCV's kernels of sigma under 1 are too coarse to compose exactly)
        a, b, c = (lvl.prepared(sigma)[0] for lvl in (sharp, blurred, naive))
        inner = (sharp.border >= 8)[:len(a)]
        assert np.abs(a - b)[inner].max() < 3e-3  # Gaussians compose: 0.5 then sqrt(s^2 - 0.25) = s
        assert np.abs(a - b)[inner].mean() < 0.3 * np.abs(a - c)[inner].mean()


def test_refine_config_refuses_negative_blur_settings():
    for name in ("match_blur", "interp_var", "level_antialias"):
        with pytest.raises(InputError, match=name):
            RefineConfig(**{name: -0.1})
    with pytest.raises(InputError, match="interp_var"):
        RefineConfig.from_dict({"interp_var": float("inf")}, "model")


def _camera_like(tpl: np.ndarray, width: float, cx: float, cy: float, rng):
    """The picture drawn camera-like: warped 4x supersampled (bilinear) onto grey and
    area-averaged (each pixel its area's mean light), light noise. ``(grey frame, corners)``."""
    from markerdepth.geometry.planar import homography_4pt, picture_outline

    h = width * tpl.shape[0] / tpl.shape[1]
    q = np.array([[cx - width / 2, cy - h / 2], [cx + width / 2, cy - h / 2], [cx + width / 2, cy + h / 2],
                  [cx - width / 2, cy + h / 2]])
    H = homography_4pt(picture_outline(tpl.shape[1], tpl.shape[0]), (q + 0.5) * 4 - 0.5)
    big = cv2.warpPerspective(tpl.astype(np.float32), H, (640 * 4, 480 * 4), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=-1)
    big[(big < 0).any(axis=-1) if big.ndim == 3 else big < 0] = 90.0
    img = cv2.resize(big, (640, 480), interpolation=cv2.INTER_AREA)
    img = np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)
    return (cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img), q


def test_least_median_start_batched_is_the_plain_loop():
    """The batched subsets' fits choose what one least-squares fit per subset, scored by its
    median absolute residual, chooses (the same subsets: one seeded generator), on random
    problems with and without an occluder; the cached subsets are read-only."""
    from markerdepth.detect._refine_core import lsq
    from markerdepth.detect.refine import _least_median_start, _subsets

    def loop(B, Iw, coef, n, seed=12345):
        rng = np.random.default_rng(seed)
        best, best_med = coef, float(np.median(np.abs(Iw - B @ coef)))
        for _ in range(n):
            c = lsq(B[(sel := rng.choice(len(B), size=B.shape[1] + 2, replace=False))], Iw[sel])
            med = float(np.median(np.abs(Iw - B @ c)))
            if med < best_med:
                best, best_med = c, med
        return best

    rng = np.random.default_rng(7)
    for _ in range(40):
        m, k = int(rng.integers(40, 601)), int(rng.integers(3, 10))
        B = rng.normal(size=(m, k)).astype(np.float32)
        Iw = (B @ rng.normal(size=k) + rng.normal(0, 0.1, m)).astype(np.float32)
        Iw[:int(m * rng.uniform(0, 0.4))] += rng.uniform(0, 5)
        plain = lsq(B, Iw)
        np.testing.assert_allclose(_least_median_start(B, Iw, plain, 16), loop(B, Iw, plain, 16), atol=1e-4)
    with pytest.raises(ValueError):
        _subsets(600, 11, 16, 12345)[0, 0] = 1


@pytest.mark.slow  # 72 refinements of camera-like frames
def test_antialiased_levels_remove_the_keystone_bias_of_a_small_marker():
    """The default marker 58 px wide, drawn camera-like at random sub-pixel offsets, refined from
    its corners (+0.5 px) and polished: with plain area-averaged levels its top edge comes out
    longer than its bottom one on average (the content's aliasing: about 0.08 px; 0.12 with two
    polish iterations); with anti-aliased levels and the interpolation variance the mean is near
    0 (paired, frame by frame), in every stage or in the polish alone (whose gated fit is the
    plain one's)."""
    tpl = default_template()
    rng = np.random.default_rng(11)
    frames = [_camera_like(tpl, 58.0, 320 + rng.uniform(-8, 8), 240 + rng.uniform(-8, 8), rng) for _ in range(24)]
    starts = [q + rng.normal(0, 0.5, (4, 2)) for _, q in frames]

    def keystone_errors(cfg):
        r = QuadRefiner(tpl, cfg)
        out, fits = [], []
        for (frame, q), c0 in zip(frames, starts):
            fit = r.refine(frame, c0)
            assert fit.ok, fit.reason
            c = r.polish(frame, fit).corners
            out.append((np.linalg.norm(c[1] - c[0]) - np.linalg.norm(c[2] - c[3]))
                       - (np.linalg.norm(q[1] - q[0]) - np.linalg.norm(q[2] - q[3])))
            fits.append(fit)
        return np.asarray(out), fits

    plain, plain_fits = keystone_errors(RefineConfig(polish_level_antialias=0.0, polish_interp_var=0.0))
    camera_like = dict(level_antialias=0.5, interp_var=1.0 / 6.0)
    polish_only = dict(polish_level_antialias=0.5, polish_interp_var=1.0 / 6.0)
    aa = keystone_errors(RefineConfig(**camera_like, **polish_only))[0]
    pol, pol_fits = keystone_errors(RefineConfig(**polish_only))
    assert plain.mean() > 0.06, plain.mean()
    for better in (aa, pol):
        d = plain - better
        assert d.mean() > 5 * d.std(ddof=1) / np.sqrt(len(d)), (plain.mean(), better.mean())
        assert abs(better.mean()) < 0.5 * plain.mean(), (plain.mean(), better.mean())
    # the polish's own settings change the corners kept, never the gated fit (its corners, its correlation)
    for a, b in zip(plain_fits, pol_fits):
        assert np.array_equal(a.corners, b.corners) and a.ecc == b.ecc


def test_candidate_order_takes_its_share_of_edge_pixels():
    """The candidates of a two-level picture: 75 % of every prefix at its edges (where its
    smoothed gradient is above a tenth of the largest), each pixel once; without a share, the
    fixed random order photographs have always had."""
    from markerdepth.detect._refine_core import EDGE_LEVEL, candidate_order

    board = np.kron((np.indices((6, 8)).sum(axis=0) % 2) * 255, np.ones((10, 10))).astype(np.uint8)  # 60 x 80
    g = cv2.GaussianBlur(board.astype(np.float32), (0, 0), 1.0)
    mag = np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1)).ravel()
    edge = mag > EDGE_LEVEL * mag.max()
    order = candidate_order(board, 2000, 0.75)
    assert len(order) == 2000 and len(np.unique(order)) == 2000 and order.min() >= 0 and order.max() < board.size
    for k in (100, 400, 1000):
        assert abs(edge[order[:k]].mean() - 0.75) <= 0.01
    everything = candidate_order(board, 10 * board.size, 0.75)  # more asked than there are: all, once
    assert sorted(everything.tolist()) == list(range(board.size))
    assert np.array_equal(candidate_order(board, 500), np.random.default_rng(12345).permutation(board.size)[:500])


def test_two_level_templates_sample_their_edges_and_photographs_do_not():
    from markerdepth.detect._refine_core import EDGE_SHARE

    board = cv2.cvtColor(np.kron((np.indices((6, 8)).sum(axis=0) % 2) * 255,
                                 np.ones((40, 40))).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    tag_like, photo = QuadRefiner(board, RefineConfig()), QuadRefiner(default_template(), RefineConfig())
    assert not tag_like.tone and photo.tone
    lvl = tag_like.levels[2]
    g = cv2.GaussianBlur(lvl.img.mean(axis=2), (0, 0), 1.0)
    mag = np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1)).ravel()
    share = (mag[lvl.candidates[:600]] > 0.1 * mag.max()).mean()
    assert abs(share - EDGE_SHARE) < 0.02
    p = photo.levels[2]
    assert np.array_equal(p.candidates, np.random.default_rng(12345).permutation(p.w * p.h)[:len(p.candidates)])


def test_inverse_update_matches_numpy_and_refuses_a_singular_step():
    from markerdepth.detect.refine import _inv_update

    rng = np.random.default_rng(7)
    for _ in range(200):
        p = rng.normal(size=8) * 10 ** rng.uniform(-6, -0.5)
        D = np.array([[1 + p[0], p[1], p[2]], [p[3], 1 + p[4], p[5]], [p[6], p[7], 1.0]])
        np.testing.assert_allclose(_inv_update(*p.tolist()), np.linalg.inv(D), rtol=0, atol=1e-13)
    assert np.isnan(_inv_update(-1.0, 0, 0, 0, 0, 0, 0, 0)).all()  # first column zero: no inverse


def test_cheap_quad_helpers_equal_the_rolled_forms():
    from markerdepth.geometry.planar import edge_lengths, shoelace_area, side_lengths, turn_crosses

    c = np.random.default_rng(3).normal(size=(5, 4, 2)) * 40
    nxt = np.roll(c, -1, axis=-2)
    assert np.array_equal(edge_lengths(c), np.linalg.norm(nxt - c, axis=-1))
    x, y = c[..., 0], c[..., 1]
    assert np.array_equal(shoelace_area(c), 0.5 * np.abs((x * np.roll(y, -1, -1) - np.roll(x, -1, -1) * y).sum(-1)))
    d = np.roll(c[0], -1, axis=0) - c[0]
    assert np.array_equal(turn_crosses(c[0]), d[:, 0] * np.roll(d[:, 1], -1) - d[:, 1] * np.roll(d[:, 0], -1))
    assert np.array_equal(side_lengths(c[1]), np.linalg.norm(np.roll(c[1], -1, axis=0) - c[1], axis=1))
    assert np.isnan(side_lengths(np.full((4, 2), np.nan))).all()  # unchecked: a degenerate fit's NaN is not an error
    with pytest.raises(InputError, match=r"\(4, 2\)"):
        turn_crosses(c[:, :3].reshape(-1, 2)[:3])


def test_vectorised_solvers_equal_their_loop_forms():
    """``homography_4pt``'s sliced system, ``lsq_normal``'s diagonal-view ridge and
    ``align_labelling``'s index array give the loop / trace / np.roll forms' values bit for bit."""
    from markerdepth.detect._refine_core import lsq_normal
    from markerdepth.detect.proposals import align_labelling
    from markerdepth.geometry.planar import homography_4pt

    rng = np.random.default_rng(11)
    for _ in range(50):
        src = rng.normal(size=(4, 2)) * 100
        dst = src + rng.normal(size=(4, 2)) * 10
        a, b = np.zeros((8, 8)), np.zeros(8)
        for i, ((x, y), (u, v)) in enumerate(zip(src, dst)):
            a[2 * i] = [x, y, 1, 0, 0, 0, -u * x, -u * y]
            a[2 * i + 1] = [0, 0, 0, x, y, 1, -v * x, -v * y]
            b[2 * i], b[2 * i + 1] = u, v
        assert np.array_equal(homography_4pt(src, dst), np.append(np.linalg.solve(a, b), 1.0).reshape(3, 3))
    for shape in ((9, 9), (16, 9, 9), (2, 3, 5, 5)):
        A = rng.normal(size=shape[:-1] + (shape[-1] + 3,)).astype(np.float32)
        M = A @ np.swapaxes(A, -1, -2)
        rhs = rng.normal(size=shape[:-1])
        k = shape[-1]
        ref = M.astype(np.float64)
        ref[..., np.arange(k), np.arange(k)] += 1e-9 * (np.trace(ref, axis1=-2, axis2=-1)[..., None] + 1.0)
        want = np.linalg.solve(ref, rhs[..., None])[..., 0].astype(np.float32)
        assert np.array_equal(lsq_normal(M, rhs), want)
        assert np.array_equal(lsq_normal(np.asfortranarray(M) if M.ndim == 2 else M, rhs), want)  # ridged whatever the layout
    corners = rng.normal(size=(4, 2, 9))
    ref_shifts = np.stack([np.roll(corners, -k, axis=0) for k in range(4)])
    best = np.argmin(((ref_shifts - corners[:, :, 4][None, :, :, None]) ** 2).sum((1, 2)), axis=0)
    assert np.array_equal(align_labelling(corners, 4), ref_shifts[best, :, :, np.arange(9)].transpose(1, 2, 0))


def test_a_singular_update_is_refused_as_diverged_not_raised(refiner):
    """An exactly singular Gauss-Newton update (``np.linalg.inv`` would raise) gives non-finite
    corners, which a stage refuses as diverged."""
    lvl = refiner.levels[0]
    H = np.eye(3)
    _, q, _ = QuadRefiner._compose(H, np.array([-1.0, 0, 0, 0, 0, 0, 0, 0]), lvl, lvl.outline)
    assert not np.all(np.isfinite(q))
