"""Temporal pose fusion (``markerdepth.apps.pose_fusion``) and the path built on it
(``markerdepth.apps.tracking``): rotations, the analytic Jacobian, ground-truth round trips on
noisy corners of known camera paths, the Cramer-Rao bound, decoys, pose flips, bad input."""
from __future__ import annotations

import math

import numpy as np
import pytest

from markerdepth.geometry.camera import intrinsics_from_hfov
from markerdepth.data_gen.sequences import circle_path, look_at_poses, object_poses
from markerdepth.errors import InputError
from markerdepth.geometry.planar import marker_object_points, project_points
from markerdepth.apps.pose_fusion import (_residuals_and_jacobian, error_quantiles, exp_so3, fuse_poses, ippe_candidates,
                                     left_jacobian_so3, log_so3, position_bound, shift_polynomial)
from markerdepth.apps.tracking import FrameLog, track_path
from markerdepth.apps.trajectory import camera_in_marker

W, H = 0.4, 0.3
INTR = intrinsics_from_hfov(62.0, 640, 480)
NOISE = 0.15


def _corners(poses):
    obj = marker_object_points(W, H)
    return np.array([project_points(obj, p["R"], p["t"], INTR) for p in poses])


def _circle(n=120, radius=0.5, depth=2.0, seed=0):
    # 300 frames a turn (a camera circling in 10 s at 30 fps): the motion over a window is smooth
    truth = circle_path(n, radius, (0.0, 0.0, depth), turns=n / 300)
    poses = look_at_poses(truth)
    c = _corners(poses)
    return truth, poses, c + np.random.default_rng(seed).normal(0.0, NOISE, c.shape)


def test_so3_maps_round_trip_and_left_jacobian():
    rng = np.random.default_rng(0)
    w = rng.normal(0, 0.8, (50, 3))
    R = exp_so3(w)
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-12) and np.allclose(np.linalg.det(R), 1.0)
    assert np.allclose(log_so3(R), w, atol=1e-9)
    assert np.allclose(exp_so3(np.zeros(3)), np.eye(3)) and np.allclose(log_so3(np.eye(3)), 0.0)
    d = 1e-6 * rng.normal(size=3)
    lhs = exp_so3(w[0] + d)
    rhs = exp_so3(left_jacobian_so3(w[0]) @ d) @ exp_so3(w[0])
    assert np.abs(lhs - rhs).max() < 1e-11


@pytest.mark.parametrize("mode, v0", [("camera", [0.1, -0.05, -2.0]), ("object", [0.1, -0.05, 2.0])])
def test_analytic_jacobian_matches_finite_differences(mode, v0):
    rng = np.random.default_rng(1)
    obj = marker_object_points(W, H)
    V = np.vander(np.linspace(-1, 1, 7), 4, increasing=True)
    th = rng.normal(0, 0.05, (4, 6))
    th[0, 3:] = v0
    R0 = exp_so3(np.array([0.1, 0.2, 0.05]))
    meas = rng.normal(300, 50, (7, 4, 2))
    sig = np.full((7, 4, 2), 0.3)
    _, J = _residuals_and_jacobian(th, V, R0, obj, INTR, meas, sig, mode)
    Jn = np.zeros_like(J)
    for j in range(4):
        for c in range(6):
            d = np.zeros_like(th)
            d[j, c] = 1e-7
            rp, _ = _residuals_and_jacobian(th + d, V, R0, obj, INTR, meas, sig, mode)
            rm, _ = _residuals_and_jacobian(th - d, V, R0, obj, INTR, meas, sig, mode)
            Jn[:, :, j, c] = (rp - rm) / 2e-7
    assert np.abs(J - Jn).max() < 1e-6 * np.abs(Jn).max()


def test_shift_polynomial_recentres_exactly():
    th = np.random.default_rng(2).normal(size=(4, 6))
    tau = np.linspace(-1, 1, 9)
    shifted = shift_polynomial(th, 0.3, 3)
    assert np.allclose(np.vander(tau, 4, increasing=True) @ shifted,
                       np.vander(tau + 0.3, 4, increasing=True) @ th)


def test_fusion_recovers_a_circling_camera_near_the_bound():
    truth, poses, c = _circle()
    n = len(truth)
    cands = ippe_candidates(c, INTR, W, H)
    single = np.array([camera_in_marker(cs[0][0], cs[0][1])[0] for cs in cands])
    e_single = np.linalg.norm(single - truth, axis=1)
    fz = fuse_poses(np.arange(n), c, np.full((n, 4), NOISE), INTR, W, H)
    e = np.linalg.norm(fz.position_m - truth, axis=1)
    assert np.all(np.isfinite(e))
    # the lateral error of near face-on views: several times below one frame's
    assert np.median(e) < 0.35 * np.median(e_single) and np.percentile(e, 90) < 0.35 * np.percentile(e_single, 90)
    R = np.array([p["R"] for p in poses])
    t = np.array([p["t"] for p in poses])
    b_single = error_quantiles(position_bound(R, t, INTR, W, H, NOISE, 1))
    b_fused = error_quantiles(position_bound(R, t, INTR, W, H, NOISE, 31, 3))
    assert b_fused[0] < 0.5 * b_single[0]
    assert np.median(e) < 1.4 * b_fused[0] and np.median(e_single) > 0.9 * b_single[0]  # nothing beats the bound
    # sigmas that mean what they say: per-axis 1-sigma coverage near 68 %
    z = np.abs(fz.position_m - truth) / fz.sigma_m
    assert 0.55 < np.mean(z < 1.0) < 0.85 and np.mean(z < 3.0) > 0.97
    assert 0.8 < np.median(fz.scale) < 1.25  # the corners are as precise as their sigmas say
    assert np.allclose(fz.position_m, camera_in_marker(fz.R, fz.t), atol=1e-9)


def test_single_frame_bound_matches_the_scatter_of_ippe():
    pose = look_at_poses(np.array([[0.3, 0.0, 1.8]]))[0]
    c0 = _corners([pose])[0]
    rng = np.random.default_rng(3)
    cs = c0 + rng.normal(0.0, NOISE, (400, 4, 2))
    cands = ippe_candidates(cs, INTR, W, H)
    # the branch nearest the truth: the bound is local, the flips are what fusion removes
    pos = np.array([camera_in_marker(*min(cc, key=lambda x: np.linalg.norm(x[0] - pose["R"])))[0] for cc in cands])
    cov = position_bound(pose["R"][None], pose["t"][None], INTR, W, H, NOISE, 1)[0]
    ratio = np.std(pos, axis=0) / np.sqrt(np.diag(cov))
    assert np.all(ratio > 0.9) and np.all(ratio < 1.6)  # a lower bound, and a close one


def test_object_mode_round_trip():
    n = 90
    centres = circle_path(n, 0.3, (0.0, 0.0, 1.5), plane="xy", turns=n / 300)
    poses = object_poses(centres)
    c = _corners(poses) + np.random.default_rng(4).normal(0.0, NOISE, (n, 4, 2))
    fz = fuse_poses(np.arange(n), c, None, INTR, W, H, mode="object")
    e = np.linalg.norm(fz.position_m - centres, axis=1)
    assert np.median(e) < 0.004 and np.allclose(fz.position_m, fz.t)
    ang = [math.degrees(math.acos(np.clip((np.trace(fz.R[i].T @ poses[i]["R"]) - 1) / 2, -1, 1))) for i in range(n)]
    assert np.median(ang) < 0.5


@pytest.mark.slow  # several seconds of real work: not in the fast tier
def test_track_path_rejects_decoys_and_resolves_pose_flips():
    truth, poses, c = _circle(n=150, seed=5)
    n = len(truth)
    bad = np.zeros(n, bool)
    bad[[20, 21, 60, 110, 111, 112]] = True
    c[bad] += np.array([60.0, -25.0])  # a decoy elsewhere: four consistent corners, the wrong place
    log = FrameLog()
    for i in range(n):
        if i == 90:
            log.add(i, status="marker not found")
        else:
            log.add(i, c[i], [NOISE] * 4, np.eye(3), [0.0, 0.0, 2.0])
    tr = track_path(log, INTR, W, H)
    inl = tr.trajectory.gate.inlier
    assert not inl[bad].any()
    assert all(tr.reasons[i].startswith("corners off the fused motion") for i in np.flatnonzero(bad))
    assert tr.reasons[90] == "marker not found" and not inl[90]
    good = ~bad
    good[90] = False
    assert np.mean(~inl[good]) <= 0.02
    e = np.linalg.norm(tr.trajectory.raw - truth, axis=1)
    assert np.percentile(e[good], 90) < 0.03
    assert tr.fusion["pose_flips_resolved"] > 0  # some frames' own best branch was the mirror one
    summ = tr.summary()
    assert bad.sum() <= summ["why_not_kept"]["corners off the fused motion"] <= bad.sum() + 2
    # the per-frame method on the same log: flips and decoys make it worse
    tr0 = track_path(log, INTR, W, H, fusion="none", rotation_window=0)
    e0 = np.linalg.norm(tr0.trajectory.raw - truth, axis=1)
    assert np.nanmedian(e0[good]) > 2 * np.median(e[good])


@pytest.mark.parametrize("n, seed", [(40, 2), (60, 2), (90, 0)])
def test_decoys_in_fast_motion_are_rejected(n, seed):
    """A full circle in 40-90 frames at 1.5 m (windows halved to 5-15 frames) with half-size
    copies elsewhere on 5 % of the frames: every decoy rejected (before: a short window centred
    on a decoy followed it with a cubic through five frames, or a shorter window worse than the
    longer one was kept, and its own large scale made every frame in it look good; measured
    3 of 3 and 2 of 4 decoys kept in two of these)."""
    from markerdepth.data_gen.sequences import circle_path

    truth = circle_path(n, 0.8, (0.0, 0.0, 1.5), turns=1.0)
    rng = np.random.default_rng(seed)
    c = _corners(look_at_poses(truth))
    c = c + rng.normal(0, NOISE, c.shape)
    bad = np.zeros(n, bool)
    bad[rng.choice(np.arange(3, n - 3), max(2, n // 20), replace=False)] = True
    for i in np.flatnonzero(bad):
        m = c[i].mean(0)
        c[i] = m + 0.55 * (c[i] - m) + rng.uniform(-150, 150, 2)
    log = FrameLog()
    for i in range(n):
        log.add(i, c[i], [NOISE] * 4, np.eye(3), [0.0, 0.0, 2.0])
    tr = track_path(log, INTR, W, H)
    inl = tr.trajectory.gate.inlier
    assert not inl[bad].any(), np.flatnonzero(inl & bad)
    assert np.mean(~inl[~bad]) <= 0.06
    assert tr.fusion["frames_on_a_shorter_window"] > n // 2
    # a kept frame's final score is within the chosen gate (scores after the refit are gated too)
    g = tr.trajectory.gate
    assert np.all(g.score[inl] <= g.chosen_gate)


def test_bad_input_is_refused_with_the_name():
    c = np.zeros((5, 4, 2))
    with pytest.raises(InputError, match="corners"):
        fuse_poses(np.arange(4), c, None, INTR, W, H)
    with pytest.raises(InputError, match="window"):
        fuse_poses(np.arange(5), c, None, INTR, W, H, window=2)
    with pytest.raises(InputError, match="degree"):
        fuse_poses(np.arange(5), c, None, INTR, W, H, degree=4)
    with pytest.raises(InputError, match="mode"):
        fuse_poses(np.arange(5), c, None, INTR, W, H, mode="drone")
    with pytest.raises(InputError, match="strictly increasing"):
        fuse_poses([0, 1, 1, 2, 3], c, None, INTR, W, H)
    with pytest.raises(InputError, match="corner_sigma"):
        fuse_poses(np.arange(5), c, np.ones((5, 3)), INTR, W, H)
    log = FrameLog()
    with pytest.raises(InputError, match="no frames"):
        track_path(log, INTR, W, H)
    log.add(0, status="marker not found")
    with pytest.raises(InputError, match="fusion"):
        track_path(log, INTR, W, H, fusion="kalman")
    # nothing found: an empty path, no crash
    tr = track_path(log, INTR, W, H)
    assert not tr.trajectory.gate.inlier.any() and tr.reasons == ["marker not found"]


class _StandInRanger:
    """What ``tracking.range_sequence`` uses of a ``Ranger``: the camera (hfov 62), the hints it is
    given (kept in ``hints``), and ``range`` answered by ``result(image, name)``."""

    def __init__(self, result):
        self.result, self.hints = result, []

    def camera_for(self, w, h):
        from markerdepth.geometry.camera import Camera

        return Camera.from_hfov(62.0, w, h)

    def set_track_hint(self, corners):
        self.hints.append(corners)

    def range(self, image, name=None):
        return self.result(image, name)


def _found(name, corners):
    from markerdepth.runtime.ranger import RangeResult

    return RangeResult(name, True, range_m=1.5, corners_px=[list(map(float, c)) for c in corners],
                       corner_sigma_px=[0.1] * 4, position_m=[0.0, 0.0, 1.5], rotation=np.eye(3).tolist())


def test_range_sequence_logs_every_frame_and_keeps_one_camera():
    """``tracking.range_sequence`` with a stand-in ranger: found frames logged with their ideal
    corners and pose, the next frame hinted with them; an unreadable frame and a frame of another
    size are errors of their own frame (the others ranged), each reported through ``on_frame``."""
    from markerdepth.runtime.ranger import RangeResult
    from markerdepth.apps.tracking import range_sequence
    from markerdepth.formats.video import Frame

    quad = [[100.0, 100.0], [200.0, 100.0], [200.0, 180.0], [100.0, 180.0]]

    dark, bright = np.zeros((480, 640, 3), np.uint8), np.full((480, 640, 3), 200, np.uint8)
    frames = [Frame(0, "a", dark), Frame(1, "b", None, "b: cannot decode"), Frame(2, "c", bright),
              Frame(3, "d", np.zeros((240, 320, 3), np.uint8)), Frame(4, "e", dark)]
    seen = []
    r = _StandInRanger(lambda image, name: RangeResult(name, reason="marker not found") if image.mean() > 100
                       else _found(name, quad))
    seq = range_sequence(r, frames, on_frame=lambda res, err: seen.append((res["frame"], res["found"], err)))
    assert [s[:2] for s in seen] == [(0, True), (1, False), (2, False), (3, False), (4, True)]
    assert seen[1][2] == "b: cannot decode" and "one camera per sequence" in seen[3][2] and seen[2][2] is None
    assert seq.n_errors == 2 and seq.log.status[2] == "marker not found" and seq.log.status[1].startswith("unreadable")
    assert seq.log.kinds == ["", "unreadable", "marker not found", "unreadable", ""]
    f, corners, sig, R, t, found = seq.log.arrays()
    assert found.tolist() == [True, False, False, False, True]
    np.testing.assert_allclose(corners[0], quad)  # an ideal camera: the ideal corners are the raw ones
    assert np.isnan(seq.ranges[1:4]).all() and seq.ranges[0] == 1.5
    assert [h is None for h in r.hints] == [False, True, True, True, False]
    np.testing.assert_array_equal(r.hints[0], quad)  # no frame before: the corners themselves
    np.testing.assert_array_equal(r.hints[4], quad)  # the frame before not found: no step to add


def test_range_sequence_hints_where_the_marker_will_be():
    """A marker moving 7 px right and 2 px down per frame: from the second found frame on, the
    hint is the next frame's true quad (constant velocity), not the last one; a jump (a decoy
    found elsewhere) hints its own corners without a step."""
    from markerdepth.apps.tracking import range_sequence
    from markerdepth.formats.video import Frame

    base = np.array([[100.0, 100.0], [200.0, 100.0], [200.0, 180.0], [100.0, 180.0]])
    quads = [base + k * np.array([7.0, 2.0]) for k in range(4)] + [base + [300.0, 150.0]]

    img = np.zeros((480, 640, 3), np.uint8)
    r = _StandInRanger(lambda image, name: _found(name, quads[int(name)]))
    range_sequence(r, [Frame(k, str(k), img) for k in range(5)])
    np.testing.assert_array_equal(r.hints[0], quads[0])
    for k in (1, 2):
        np.testing.assert_allclose(r.hints[k], quads[k + 1], atol=1e-12)
    np.testing.assert_array_equal(r.hints[4], quads[4])  # a 300 px jump: the corners themselves


def test_next_hint_steps_refuses_bad_corners_and_caps_jumps():
    from markerdepth.apps.tracking import HINT_MAX_STEP_FRAC, next_hint
    from markerdepth.errors import InputError

    q = np.array([[10.0, 10.0], [50.0, 12.0], [48.0, 40.0], [12.0, 38.0]])
    assert next_hint(q, None) is None and next_hint(None, None) is None
    np.testing.assert_array_equal(next_hint(None, q), q)
    out = next_hint(q, q + [3.0, -1.0])
    np.testing.assert_allclose(out, q + [6.0, -2.0])
    # a perspective change: each corner goes on by its own step
    moved = q + np.array([[1.0, 0.0], [2.0, 1.0], [3.0, 2.0], [0.0, -1.0]])
    np.testing.assert_allclose(next_hint(q, moved), q + 2 * (moved - q))
    # the cap: the last quad's shortest side is 28.1 px; a step just under half of it is a motion, over it a jump
    side = float(np.linalg.norm(np.roll(q, -1, 0) - q, axis=1).min())
    under, over = 0.99 * HINT_MAX_STEP_FRAC * side, 1.01 * HINT_MAX_STEP_FRAC * side
    np.testing.assert_allclose(next_hint(q - [under, 0.0], q), q + [under, 0.0])
    np.testing.assert_array_equal(next_hint(q - [over, 0.0], q), q)
    assert next_hint(q, q) is not q  # a copy: the caller's array is not handed back
    for bad, name in ((q[:3], "last"), (np.full((4, 2), np.nan), "last")):
        with pytest.raises(InputError, match=name):
            next_hint(q, bad)
    with pytest.raises(InputError, match=r"prev.*\(3, 2\)"):
        next_hint(q[:3], q)
    with pytest.raises(InputError, match="prev"):
        next_hint(np.full((4, 2), np.inf), q)
