"""The learned detector's logic with a stand-in proposer that proposes exactly where the marker
is (so these tests are deterministic and train nothing): refinement to sub-pixel corners, the
photometric gate, two copies, tracking, dark / saturated / flat frames, frame sizes, a marker
cut by the frame edge. The trained networks are tested in test_proposer.py and, end to end,
in test_learned_model.py."""
import cv2
import numpy as np
import pytest
import torch

from helpers import default_template
from markerdepth.detect import DetectorConfig, TemplateDetector
from markerdepth.detect.learned import LearnedDetector, ProposerConfig
from markerdepth.detect.proposals import working_size
from markerdepth.detect.refine import QuadRefiner, RefineConfig
from markerdepth.models.proposer import make_targets

TPL = default_template()


def _scene(quads, size=(640, 480), seed=0, gain=1.0, offset=0.0):
    """A textured background with the template pasted at each quad (exact corners)."""
    rng = np.random.default_rng(seed)
    W, H = size
    bg = cv2.GaussianBlur(rng.integers(0, 255, (H // 8, W // 8, 3), np.uint8), (3, 3), 0)
    img = cv2.resize(bg, (W, H), interpolation=cv2.INTER_LINEAR).astype(np.float32)
    h, w = TPL.shape[:2]
    src = np.float32([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    for q in quads:
        # pixel-centre convention: template px (u, v) -> frame px by Hm; drawn 4x supersampled
        # (frame x -> big 4x + 1.5) and area-averaged down
        Hm = _shift(1.5) @ np.diag([4.0, 4.0, 1.0]) @ cv2.getPerspectiveTransform(src, np.float32(q))
        big = cv2.warpPerspective(TPL, Hm, (4 * W, 4 * H), flags=cv2.INTER_LINEAR)
        mask = cv2.warpPerspective(np.ones((h, w), np.float32), Hm, (4 * W, 4 * H), flags=cv2.INTER_LINEAR)
        big = cv2.resize(big.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA)
        m = cv2.resize(mask, (W, H), interpolation=cv2.INTER_AREA)[..., None]
        img = img * (1 - m) + big * m
    return np.clip(img * gain + offset, 0, 255).astype(np.uint8)


def _shift(d):
    return np.array([[1, 0, d], [0, 1, d], [0, 0, 1]], np.float64)


def _quad(cx, cy, w, h, skew=0.0):
    return np.array([[cx - w / 2, cy - h / 2 + skew], [cx + w / 2, cy - h / 2], [cx + w / 2, cy + h / 2],
                     [cx - w / 2, cy + h / 2 - skew]], np.float64)


class PerfectProposer:
    """Proposes each of ``quads`` (frame px) at its place: the proposer's output computed from
    the true corners (``make_targets``), optionally off by ``error`` px per corner."""

    def __init__(self, quads, frame_size, error=0.0, seed=0, scores=None):
        W, H = frame_size
        w, h, sx, sy = working_size(W, H)
        rng = np.random.default_rng(seed)
        self.quads = []
        for q in quads:
            c = np.asarray(q, np.float64) + rng.normal(0, error, (4, 2)) if error else np.asarray(q, np.float64)
            c = np.stack([(c[:, 0] + 0.5) * sx - 0.5, (c[:, 1] + 0.5) * sy - 0.5], 1)
            self.quads.append(c)
        self.calls = 0
        self.scores = list(scores) if scores is not None else [1.0] * len(quads)

    def __call__(self, x):
        self.calls += 1
        _, h, w, _ = x.shape
        out = np.zeros((12, h // 8, w // 8), np.float32)
        for q, sc in zip(self.quads, self.scores):
            heat, reg, _ = make_targets(torch.from_numpy(q[None].astype(np.float32)), torch.tensor([True]),
                                        h // 8, w // 8)
            heat, reg = heat[0].numpy() * sc, reg[0].numpy()
            take = heat > out[0]
            out[0][take] = heat[take]
            out[1:, take] = reg[:, take]
        return out


def _detector(proposer, **cfg):
    kp = TemplateDetector(TPL, DetectorConfig())
    tpl = cv2.resize(TPL, (kp.tw, kp.th), interpolation=cv2.INTER_AREA)
    return LearnedDetector(proposer, lambda p: np.zeros((len(p), 8), np.float32), kp,
                           QuadRefiner(tpl, RefineConfig()), ProposerConfig(**cfg))


def _rms(a, b):
    return float(np.sqrt(((np.asarray(a) - np.asarray(b)) ** 2).sum(1).mean()))


def test_refines_a_coarse_proposal_to_subpixel():
    q = _quad(300, 220, 160, 120, skew=8)
    img = _scene([q])
    det = _detector(PerfectProposer([q], (640, 480), error=2.0)).detect(img)
    assert det.found, det.reason
    assert det.model == "learned/direct" and det.copies == 1
    assert _rms(det.corners, q) < 0.3
    assert 0.0 < det.score <= 1.0 and det.ecc > 0.9


def test_a_wrong_region_is_refused():
    q = _quad(300, 220, 160, 120)
    img = _scene([])  # no marker: the stand-in proposes empty background
    det = _detector(PerfectProposer([q], (640, 480)), region_keypoints=False).detect(img)
    assert not det.found and "direct" in det.reason


def test_two_copies_best_returned_and_counted():
    a, b = _quad(170, 200, 180, 135), _quad(480, 260, 110, 82)
    img = _scene([a, b], seed=1)
    det = _detector(PerfectProposer([a, b], (640, 480))).detect(img)
    assert det.found and det.copies == 2
    best, other = (a, b) if _rms(det.corners, a) < _rms(det.corners, b) else (b, a)
    assert _rms(det.corners, best) < 0.3
    assert _rms(det.others[0], other) < 0.5


def test_a_weak_second_peak_is_screened_not_refined():
    """After the marker is found, a further peak strong enough to be a copy is first screened
    (``QuadRefiner.screen``); on empty background it is dropped without a full refinement."""
    q, decoy = _quad(200, 200, 180, 135, skew=6), _quad(470, 300, 120, 90)
    img = _scene([q], seed=3)
    calls = {}
    for screen in (0.3, 0.0):
        det = _detector(PerfectProposer([q, decoy], (640, 480), scores=[1.0, 0.8]), screen_min=screen)
        real = det.refiner.refine
        n = [0]

        def counted(*a, _real=real, _n=n, **kw):
            _n[0] += 1
            return _real(*a, **kw)

        det.refiner.refine = counted
        out = det.detect(img)
        assert out.found and out.copies == 1 and _rms(out.corners, q) < 0.3
        calls[screen] = n[0]
    assert calls == {0.3: 1, 0.0: 2}


def test_a_weak_first_peak_is_screened_before_it_is_refined():
    """The first peak is refined without the screen (and may get the keypoint search) only when
    its score reaches ``screen_first_below``: a weak peak on empty background is dropped after the
    screen alone, a weak peak on the marker screens above ``screen_min`` and is found as before."""
    q = _quad(300, 220, 160, 120, skew=6)
    counts = {}
    for below in (0.7, 0.0):
        for present in (False, True):
            det = _detector(PerfectProposer([q], (640, 480), error=1.0, scores=[0.5]), screen_first_below=below)
            n = {"refine": 0, "screen": 0, "keypoints": 0}
            for name, obj, attr in (("refine", det.refiner, "refine"), ("screen", det.refiner, "screen_turns"),
                                    ("keypoints", det.keypoints, "detect_near")):
                real = getattr(obj, attr)

                def counted(*a, _real=real, _name=name, **kw):
                    n[_name] += 1
                    return _real(*a, **kw)

                setattr(obj, attr, counted)
            out = det.detect(_scene([q] if present else [], seed=4))
            assert out.found == present, out.reason
            if present:
                assert _rms(out.corners, q) < 0.3
            counts[below, present] = n
    assert counts[0.7, False] == {"refine": 0, "screen": 1, "keypoints": 0}
    assert counts[0.0, False] == {"refine": 1, "screen": 0, "keypoints": 1}
    assert counts[0.7, True]["screen"] == 1 and counts[0.7, True]["refine"] == 1
    assert counts[0.0, True]["screen"] == 0 and counts[0.0, True]["refine"] == 1


def test_a_candidate_failing_the_shape_check_lets_the_next_one_be_tried():
    """``shape_check`` (the Ranger's rigid-pose test) is one of the candidate's gates: a refined
    fit it refuses does not end the search (the next proposal is confirmed instead), every fit is
    shown to it in ideal px with the frame's size, and its reason is reported when all fail."""
    a, b = _quad(170, 200, 180, 135), _quad(480, 260, 110, 82)
    img = _scene([a, b], seed=1)
    seen = []

    def left_is_no_view(ideal, size):
        seen.append((np.array(ideal), size))
        return "no view (left)" if float(np.mean(ideal[:, 0])) < 320 else ""

    prop = PerfectProposer([a, b], (640, 480), scores=[1.0, 0.9])
    det = _detector(prop, region_keypoints=False)
    det.shape_check = left_is_no_view
    out = det.detect(img)
    assert out.found and out.copies == 1 and _rms(out.corners, b) < 0.3  # the left copy refused, the right one kept
    assert all(size == (640, 480) for _, size in seen) and any(_rms(c, a) < 0.3 for c, _ in seen)
    det.shape_check = lambda ideal, size: "no view at all"
    out = det.detect(img)
    assert not out.found and "no view at all" in out.reason
    det.shape_check = None  # without one: the best copy, as before
    out = det.detect(img)
    assert out.found and out.copies == 2 and _rms(out.corners, a) < 0.3


def test_tracking_hint_skips_the_proposer():
    q = _quad(320, 240, 200, 150, skew=5)
    img = _scene([q], seed=2)
    prop = PerfectProposer([q], (640, 480))
    det = _detector(prop).detect(img, hint=q + 1.5)
    assert det.found and det.model == "learned/track" and prop.calls == 0
    assert _rms(det.corners, q) < 0.3
    # a hint where the marker is not: the proposer runs and finds it
    det = _detector(prop).detect(img, hint=_quad(100, 100, 60, 45))
    assert det.found and det.model == "learned/direct" and prop.calls == 1


@pytest.mark.parametrize("gain,offset,found", [(0.15, 0.0, True), (0.0, 0.0, False), (0.0, 255.0, False),
                                               (4.0, 0.0, False)])
def test_dark_black_white_and_saturated_frames(gain, offset, found):
    """A dark but intact frame is found (the fit models gain); black, white and clipped
    frames are not, with a reason."""
    q = _quad(300, 220, 160, 120)
    img = _scene([q], seed=3, gain=gain, offset=offset)
    det = _detector(PerfectProposer([q], (640, 480)), region_keypoints=False).detect(img)
    assert det.found == found, det.reason
    if not found:
        assert det.reason


@pytest.mark.slow  # several seconds of real work: not in the fast tier
@pytest.mark.parametrize("size", [(1280, 960), (320, 240), (1600, 900)])
def test_frame_sizes_far_from_the_training_size(size):
    W, H = size
    s = W / 640
    q = _quad(300 * s, 0.45 * H, 150 * s, 112 * s, skew=4 * s)
    img = _scene([q], size=size, seed=4)
    det = _detector(PerfectProposer([q], size, error=1.0 * s)).detect(img)
    assert det.found, det.reason
    assert _rms(det.corners, q) < 0.3 * max(1.0, s)


def test_marker_cut_by_the_frame_edge():
    """Most of the marker inside: found with its corners outside the frame extrapolated; only a
    sliver inside: not found."""
    q = _quad(40, 240, 200, 150)  # a quarter of it outside the left edge
    img = _scene([q], seed=5)
    det = _detector(PerfectProposer([q], (640, 480)), region_keypoints=False).detect(img)
    assert det.found, det.reason
    assert _rms(det.corners, q) < 1.0
    sliver = _quad(-80, 240, 200, 150)
    det = _detector(PerfectProposer([sliver], (640, 480)), region_keypoints=False).detect(_scene([sliver], seed=5))
    assert not det.found


def test_bad_image_is_refused():
    from markerdepth.errors import InputError

    with pytest.raises(InputError, match="uint8"):
        _detector(PerfectProposer([], (64, 64))).detect(np.zeros((64, 64, 3), np.float32))
    with pytest.raises(InputError, match="shape"):
        _detector(PerfectProposer([], (64, 64))).detect(np.zeros((64, 64, 2), np.uint8))


def _tag_template():
    """A tag36h11 tag with one white cell of quiet zone all round (as printed), 400 px, BGR."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    tag = cv2.aruco.generateImageMarker(d, 0, 320)
    return cv2.cvtColor(cv2.copyMakeBorder(tag, 40, 40, 40, 40, cv2.BORDER_CONSTANT, value=255), cv2.COLOR_GRAY2BGR)


def test_self_similar_turns():
    """A tag looks alike under every quarter turn (its border), a photograph under none."""
    from markerdepth.detect.learned import self_similar_turns

    assert self_similar_turns(_tag_template()) == (1, 2, 3)
    assert self_similar_turns(TPL) == ()
    assert self_similar_turns(np.full((40, 40), 128, np.uint8)) == ()


def test_a_wrong_turn_of_a_tag_is_refused_however_well_it_refines():
    """A fit in a wrong quarter turn of a tag is refused, and the right one kept to a tenth of a
    pixel. Robust weights can drop the few code cells that tell the turns apart, so a wrong turn
    may refine to a correlation near 1 (a uniform pixel sample of a tag is mostly flat cells);
    such a fit is refused because one of its outline's other labellings explains the frame as
    well, unweighted (the turn check, exercised directly below on the right fit's outline
    relabelled). With its edge pixels sampled (``_refine_core.EDGE_SHARE``) the wrong turns of
    this tag already fail the correlation gate."""
    global TPL
    tag, saved = _tag_template(), TPL
    try:
        TPL = tag
        q = _quad(320, 240, 170, 170, skew=6)
        img = cv2.GaussianBlur(_scene([q], seed=4), (0, 0), 0.8)
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        det = _detector(PerfectProposer([q], (640, 480)), region_keypoints=False)
        for k in (1, 3):  # the outline labelled from another corner
            raw = det.refiner.refine(gray, np.roll(q, -k, axis=0))
            fit = det._fit(gray, np.roll(q, -k, axis=0), 0.8)
            assert fit.corners is None and ("self-similar marker" in fit.why or "photometric check" in fit.why), \
                (raw.ecc, fit.why)
        right = det._fit(gray, q, 0.8)
        assert right.corners is not None and _rms(right.corners, q) < 0.3, (right.why, right.corners)
        assert det._turn_checked(gray, right) is right  # the right turn passes its own turn check
        for k in (1, 2, 3):  # a fit on the right outline but labelled from another corner is refused
            wrong = right._replace(corners=np.roll(right.corners, -k, axis=0), ideal=np.roll(right.ideal, -k, axis=0))
            out = det._turn_checked(gray, wrong)
            assert out.corners is None and "self-similar marker" in out.why, out.why
    finally:
        TPL = saved


def test_a_turned_tag_proposed_with_relabelled_corners_is_found():
    """The proposer (trained on small rolls) proposes a tag seen upside down with its corners in
    the wrong order: the direct refinement fails, the relabelled corners are screened, and the
    right turn is refined to the true corners (`learned/turned`). Without the turns the wrong
    labelling is refined instead (measured on rendered tags at any roll: 73 % correct corners
    without, 92 % with)."""
    global TPL
    tag, saved = _tag_template(), TPL
    try:
        TPL = tag
        q = _quad(320, 240, 170, 170, skew=6)
        img = cv2.GaussianBlur(_scene([q], seed=4), (0, 0), 0.8)  # a camera's blur: a pasted two-level
        # template is a degenerate fit (its tone curve is its offset)
        wrong = np.roll(q, 2, axis=0)  # as if turned by 180 deg
        det = _detector(PerfectProposer([wrong], (640, 480)), region_keypoints=False)
        assert det.turns == (1, 2, 3)
        out = det.detect(img)
        assert out.found, out.reason
        # the right labelling (a wrong one is ~170 px off); on this pasted two-level tag the fit
        # itself drifts by a few px (rendered tags: 0.19 px median, benchmarks/README.md)
        assert out.model == "learned/turned" and _rms(out.corners, q) < 17
        off = _detector(PerfectProposer([wrong], (640, 480)), region_keypoints=False, try_rotations=False)
        res = off.detect(img)
        assert not res.found or _rms(res.corners, q) > 100
    finally:
        TPL = saved


class RollLimitedProposer:
    """Proposes the marker like a network trained for rolls up to 45 deg: only in the view (the
    working frame as given, or turned by quarter turns) where its TL -> TR edge points right
    within 45 deg; the corners exact, in the template's order, in that view's pixels."""

    def __init__(self, quad, frame_size):
        W, H = frame_size
        w, h, sx, sy = working_size(W, H)
        self.q = np.stack([(quad[:, 0] + 0.5) * sx - 0.5, (quad[:, 1] + 0.5) * sy - 0.5], 1)
        self.size = (w, h)
        self.views = []

    def __call__(self, x):
        _, h, w, _ = x.shape
        # which turn is this view? (np.rot90 counter-clockwise by k: (x, y) -> (y, W - 1 - x) for k = 1)
        W, H = self.size
        maps = {0: lambda p: p, 1: lambda p: np.c_[p[:, 1], W - 1 - p[:, 0]],
                2: lambda p: np.c_[W - 1 - p[:, 0], H - 1 - p[:, 1]], 3: lambda p: np.c_[H - 1 - p[:, 1], p[:, 0]]}
        ks = [k for k in maps if (w, h) == ((W, H) if k % 2 == 0 else (H, W))]
        out = np.zeros((12, h // 8, w // 8), np.float32)
        for k in ks:
            q = maps[k](self.q)
            e = q[1] - q[0]
            if abs(np.degrees(np.arctan2(e[1], e[0]))) <= 45 and self._is_view(x, k):
                heat, reg, _ = make_targets(torch.from_numpy(q[None].astype(np.float32)), torch.tensor([True]),
                                            h // 8, w // 8)
                out[0], out[1:] = heat[0].numpy(), reg[0].numpy()
                self.views.append(k)
        return out

    def _is_view(self, x, k):
        return getattr(self, "small", None) is None or np.array_equal(x[0], np.rot90(self.small, k).astype(np.float32))


@pytest.mark.parametrize("roll", [90, 180, 270])
def test_a_turned_marker_is_found_by_turning_the_frame(roll):
    c = np.array([320.0, 240.0])
    base = _quad(0, 0, 200, 150, skew=5)
    a = np.radians(roll)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    q = base @ R.T + c  # template order kept: TL is wherever the roll took it
    img = _scene([q], seed=3)
    small = cv2.resize(img, (320, 240), interpolation=cv2.INTER_AREA)  # the detector's working frame
    prop = RollLimitedProposer(q, (640, 480))
    prop.small = small
    det = _detector(prop, any_roll=True).detect(img)
    assert det.found, det.reason
    assert _rms(det.corners, q) < 0.3 and prop.views == [roll // 90]  # in the turned view, the template's order
    fixed = RollLimitedProposer(q, (640, 480))
    fixed.small = small
    assert not _detector(fixed, any_roll=False).detect(img).found
