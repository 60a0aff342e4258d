"""Trajectories: positions from poses, the adaptive sigma gate, smoothing (real numbers)."""
from __future__ import annotations

import numpy as np
import pytest

from markerdepth.geometry.camera import intrinsics_from_hfov
from markerdepth.errors import InputError
from markerdepth.geometry.planar import marker_object_points, pose_ippe, project_points
from markerdepth.apps.trajectory import (adaptive_gate, camera_in_marker, clean_trajectory, gfv_camera_path,
                                    gfv_object_points, gfv_pan_angle, moving_average, parse_gates,
                                    parse_smooth, polynomial_smooth, positions_from_poses, running_fit)

W, H = 0.4, 0.3
INTR = intrinsics_from_hfov(62.0, 640, 480)


def look_at_pose(c_out: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose (marker -> camera) of a camera at ``c_out`` (issue frame, z out of the face)
    looking at the marker centre, camera y roughly along the marker's y."""
    ci = c_out * np.array([1.0, 1.0, -1.0])  # internal marker frame: z into the face
    z = -ci / np.linalg.norm(ci)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ ci


def test_camera_in_marker_face_on_and_known_pose():
    # Face-on at 2 m: camera on the marker's axis, z out of the face = +2.
    p = camera_in_marker(np.eye(3), np.array([0.0, 0.0, 2.0]))
    np.testing.assert_allclose(p, [[0.0, 0.0, 2.0]], atol=1e-12)
    c = np.array([0.7, -0.2, 1.9])
    R, t = look_at_pose(c)
    np.testing.assert_allclose(camera_in_marker(R, t)[0], c, atol=1e-12)
    obj = positions_from_poses(R[None], t[None], found=[True], mode="object")
    np.testing.assert_allclose(obj[0], t)
    miss = positions_from_poses(np.stack([R, R]), np.stack([t, t]), found=[True, False])
    assert np.all(np.isnan(miss[1])) and np.all(np.isfinite(miss[0]))
    with pytest.raises(InputError, match="mode"):
        positions_from_poses(R, t, mode="sideways")
    with pytest.raises(InputError, match="R: expected"):
        camera_in_marker(np.eye(2), t)


def test_gfv_pan_only_baseline_on_exact_data():
    # Pure translation, face-on (theta = 0): the path is the camera's displacement from frame 1.
    cams = np.array([[0.0, 0.0, 2.0], [0.3, 0.0, 2.0], [0.3, 0.0, 2.5], [-0.2, 0.1, 1.5]])
    obj = marker_object_points(W, H)
    corners, dists = [], []
    for c in cams:
        t = np.array([-c[0], -c[1], c[2]])  # R = I: t = -C_internal, C_internal = (x, y, -z)
        corners.append(project_points(obj, np.eye(3), t, INTR))
        dists.append(t[2])
    corners = np.array(corners)
    pts = gfv_object_points(corners, np.array(dists), W, H, INTR[2], INTR[3])
    # The object point equals the marker centre in the camera frame (exact for face-on views).
    np.testing.assert_allclose(pts[:, :2], [[-c[0], -c[1]] for c in cams], atol=1e-9)
    theta = gfv_pan_angle(corners)
    np.testing.assert_allclose(theta, 0.0, atol=1e-12)
    path = gfv_camera_path(pts, theta)
    np.testing.assert_allclose(path[:, 0], cams[:, 0] - cams[0, 0], atol=1e-9)
    np.testing.assert_allclose(path[:, 2], cams[0, 2] - cams[:, 2], atol=1e-9)
    # Pure pan of the camera about its own centre: the formula gives no motion.
    X1 = np.array([0.3, 0.0, 2.0])
    th = np.radians([0.0, 5.0, 10.0])
    Xn = np.stack([[X1[0] * np.cos(a) - X1[2] * np.sin(a), 0.0, X1[0] * np.sin(a) + X1[2] * np.cos(a)] for a in th])
    np.testing.assert_allclose(gfv_camera_path(Xn, th), 0.0, atol=1e-12)
    # Sign convention of the pan: positive when the bottom-left corner is higher (smaller y).
    q = np.array([[[0, 0], [10, 0], [10, 12], [0, 10]]], float)
    assert gfv_pan_angle(q)[0] == pytest.approx(np.arctan2(2, 10))
    q[0, 2, 1] = 8.0  # bottom-right now higher than bottom-left
    assert gfv_pan_angle(q)[0] == pytest.approx(-np.arctan2(2, 10))


def _circle_sequence(seed: int, noise_px: float = 0.15, n: int = 300, radius: float = 0.5):
    """A camera on a horizontal circle (x-z plane) in front of the marker, looking at it;
    per-frame poses from noisy corners through IPPE (like a real detector); 5 % of the frames
    see a half-size decoy elsewhere instead of the marker."""
    rng = np.random.default_rng(seed)
    phi = 2 * np.pi * np.arange(n) / n
    truth = np.stack([radius * np.cos(phi), np.zeros(n), 1.5 + radius * np.sin(phi)], axis=1)
    bad = np.zeros(n, bool)
    bad[rng.choice(n, n // 20, replace=False)] = True
    obj = marker_object_points(W, H)
    decoy = obj * 0.5 + np.array([0.5, 0.2, 0.0])
    Rs, ts = [], []
    for i in range(n):
        R, t = look_at_pose(truth[i])
        px = project_points(decoy if bad[i] else obj, R, t, INTR) + rng.normal(0, noise_px, (4, 2))
        Re, te = pose_ippe(px, INTR, W, H)
        Rs.append(Re)
        ts.append(te)
    return truth, bad, positions_from_poses(np.array(Rs), np.array(ts))


def test_circle_path_with_decoys_gate_and_smooth():
    """Issue 5's must-show on simulated detector noise (independent 0.15 px corner noise
    through IPPE: a good detector; the real one measured 0.68 px median with a heavy tail, see
    benchmarks/trajectory_circle.py), three runs of 300 frames: decoys rejected, <= 2 % of good
    frames lost (pooled; single runs vary between about 0.5 and 2.1 %), smoothed RMS error
    <= 2 % of the radius in every run."""
    radius = 0.5
    lost, good = 0, 0
    for seed in (0, 1, 2):
        truth, bad, raw = _circle_sequence(seed, radius=radius)
        # Raw per-frame noise is several % of the radius, decoys are far off.
        assert np.sqrt(np.mean(np.sum((raw - truth)[~bad] ** 2, axis=1))) > 0.04 * radius
        res = clean_trajectory(np.arange(len(raw)), raw, smooth="poly")
        g = res.gate
        assert g.gate_ok and g.chosen_gate in (3.0, 4.0, 5.0, 6.0)
        assert g.rates[g.chosen_gate] <= 0.07
        assert all(g.rates[a] >= g.rates[b] for a, b in [(3, 4), (4, 5), (5, 6)])
        assert g.rejected[bad].all(), "every corrupted frame is rejected"
        assert g.rejected[~bad].mean() <= 0.025
        lost += int(g.rejected[~bad].sum())
        good += int((~bad).sum())
        err = np.linalg.norm(res.smoothed - truth, axis=1)
        assert np.sqrt(np.mean(err ** 2)) <= 0.02 * radius
        summ = res.summary()
        assert summ["n_frames"] == 300 and summ["gate"]["n_rejected"] == int(g.rejected.sum())
    assert lost / good <= 0.02, "at most 2 % of the good frames lost"


def test_gate_picks_tightest_gate_under_max_reject():
    rng = np.random.default_rng(3)
    n = 400
    f = np.arange(n)
    truth = np.stack([np.sin(f / 40.0), 0.01 * f, np.cos(f / 60.0)], axis=1)
    raw = truth + rng.normal(0, 0.01, truth.shape)
    out = rng.choice(n, 20, replace=False)  # 5 % outliers at ~ 40 sigma
    raw[out] += rng.choice([-1, 1], (20, 3)) * 0.4
    raw[rng.choice(n, 10, replace=False)] = np.nan  # missing frames
    g = adaptive_gate(f, raw)
    assert g.chosen_gate == 3.0 and g.gate_ok
    assert np.all(g.rejected[out] | np.isnan(raw[out, 0]))
    assert g.sigma == pytest.approx([0.01] * 3, rel=0.2)
    # With a 2 % budget even the loosest gate rejects too much: loosest used, flagged.
    g2 = adaptive_gate(f, raw, max_reject=0.02)
    assert not g2.gate_ok and g2.chosen_gate == 6.0
    # Custom gates are honoured and sorted.
    g3 = adaptive_gate(f, raw, gates=(8, 2))
    assert set(g3.rates) == {2.0, 8.0}


def test_sigma_floor_keeps_deviations_below_the_ranging_precision():
    """A path measured to 0.1 mm with a few 5 mm wobbles: the plain robust sigma calls the
    wobbles outliers; a floor of 0.3 % of the 2 m distance (6 mm) keeps them, and 0.3 m
    decoys are still rejected."""
    rng = np.random.default_rng(4)
    n = 300
    f = np.arange(n)
    truth = np.stack([0.5 * np.sin(f / 50.0), np.zeros(n), 2.0 + 0.5 * np.cos(f / 50.0)], axis=1)
    raw = truth + rng.normal(0, 1e-4, truth.shape)
    wob = np.arange(20, 300, 40)
    raw[wob, 0] += 0.005
    dec = np.arange(35, 300, 50)
    raw[dec] += 0.3
    plain = adaptive_gate(f, raw)
    floored = adaptive_gate(f, raw, sigma_floor=0.003)
    assert plain.rejected[wob].all() and plain.rejected[dec].all()
    assert not floored.rejected[wob].any() and floored.rejected[dec].all()
    with pytest.raises(InputError, match="sigma_floor"):
        adaptive_gate(f, raw, sigma_floor=1.5)


def test_pose_branch_kept_only_when_it_reprojects_as_well():
    """Near face-on both IPPE branches fit; the one consistent with the last frame is kept
    only while its reprojection error is within 2x + 0.2 px of the best."""
    from markerdepth.geometry.planar import choose_consistent_rotation

    Ra, Rb = np.eye(3), np.diag([1.0, -1.0, -1.0])
    t = np.zeros(3)
    assert choose_consistent_rotation([(Ra, t, 0.1), (Rb, t, 0.25)], Rb)[0] is Rb
    assert choose_consistent_rotation([(Ra, t, 0.1), (Rb, t, 0.6)], Rb)[0] is Ra
    assert choose_consistent_rotation([(Ra, t, 0.1), (Rb, t, 0.25)], None)[0] is Ra


def test_running_fit_follows_a_curve_despite_outlier_bursts():
    f = np.arange(200)
    y = np.stack([0.002 * (f - 100) ** 2, np.sin(f / 15.0)], axis=1)
    bad = y.copy()
    bad[50:54] += 5.0  # a burst of 4 frames
    noisy = bad + np.random.default_rng(0).normal(0, 0.01, y.shape)
    fit, sig = running_fit(f, noisy)
    np.testing.assert_allclose(fit, y, atol=0.02)
    assert np.sqrt(np.mean((fit - y) ** 2)) < 0.006  # better than a single frame (0.01)
    np.testing.assert_allclose(np.median(sig, axis=0), 0.01, rtol=0.25)


def test_moving_average_ignores_rejected_and_fills_gaps():
    f = np.arange(10)
    p = np.stack([f.astype(float), np.zeros(10), np.ones(10)], axis=1)
    keep = np.ones(10, bool)
    keep[4] = False
    p[4] = 99.0
    s = moving_average(f, p, keep, 3).smoothed
    assert s[4, 0] == pytest.approx(4.0)  # mean of frames 3 and 5
    assert s[0, 0] == pytest.approx(0.5)
    assert s[5, 0] == pytest.approx(5.5)  # frames 5 and 6, frame 4 rejected
    none = moving_average(f, p, np.zeros(10, bool), 3).smoothed
    assert np.all(np.isnan(none))


def test_polynomial_order_selection_on_known_polynomial():
    rng = np.random.default_rng(7)
    f = np.arange(300)
    u = np.linspace(-1, 1, 300)
    y = np.stack([1 + 2 * u - 3 * u ** 3, 0.5 * u ** 2 + 0.2, np.full(300, 1.5)], axis=1)
    noisy = y + rng.normal(0, 0.02, y.shape)
    sm = polynomial_smooth(f, noisy, np.ones(300, bool))
    assert sm.orders == [3, 2, 0]
    assert sm.r2[0] > 0.995 and sm.r2_total > 0.99
    np.testing.assert_allclose(sm.smoothed, y, atol=0.01)
    # Residual norm: falls until the true order, flat afterwards.
    norms = sm.residual_norms[0]
    assert norms[2] > 3 * norms[3] and norms[3] - norms[5] < 0.02 * norms[3]
    # Kept frames only; no extrapolation outside their span.
    keep = np.ones(300, bool)
    keep[:10] = False
    sm2 = polynomial_smooth(f, noisy, keep)
    assert np.all(np.isnan(sm2.smoothed[:10])) and np.all(np.isfinite(sm2.smoothed[10:]))


def test_parsers_and_input_errors():
    assert parse_gates("6,3,4") == (3.0, 4.0, 6.0)
    assert parse_smooth("ma:5") == ("ma", 5) and parse_smooth("poly") == ("poly", None)
    for bad in ("", "a,b", "0,3"):
        with pytest.raises(InputError, match="--gates"):
            parse_gates(bad)
    for bad in ("ma:0", "ma:x", "spline"):
        with pytest.raises(InputError, match="--smooth"):
            parse_smooth(bad)
    with pytest.raises(InputError, match="strictly increasing"):
        adaptive_gate([0, 2, 1], np.zeros((3, 3)))
    with pytest.raises(InputError, match="max_reject"):
        adaptive_gate(None, np.zeros((5, 3)), max_reject=2)
    # All frames missing: nothing kept, no crash.
    g = adaptive_gate(None, np.full((5, 3), np.nan))
    assert g.n_valid == 0 and not g.inlier.any()


# ----------------------------------------------------------------- CLI, real pipeline
@pytest.mark.slow  # several seconds of real work: not in the fast tier
def test_track_cli_end_to_end_on_rendered_frames(tmp_path, capsys):
    import csv
    import json

    from helpers import default_template
    from markerdepth.cli import main
    from markerdepth.data_gen.render import SceneConfig, SceneRenderer
    from markerdepth.data_gen.sequences import circle_path, look_at_poses, render_sequence, write_sequence
    from markerdepth.export.onnx_export import export_physics_model

    model = export_physics_model(default_template(), "default", 0.4, 0.3, tmp_path / "m.onnx")
    cfg = SceneConfig(image_size=(640, 480), distractors=(0, 1), occlusion_prob=0.0, blur_prob=0.0,
                      motion_blur_prob=0.0, noise_sigma=(0.0, 1.0), jpeg_quality=(90, 95))
    ren = SceneRenderer(default_template(), W, H, cfg, seed=0)
    n = 24
    path = circle_path(n, 0.3, (0.0, 0.0, 1.4))
    bad = np.zeros(n, bool)
    bad[[5, 17]] = True
    folder = write_sequence(tmp_path / "seq", render_sequence(ren, look_at_poses(path), INTR, bad, seed=2))
    (folder / "frame_000010.jpg").write_bytes(b"truncated")  # one unreadable frame
    out = tmp_path / "track"
    rc = main(["track", "--model", str(model), str(folder), "--out", str(out), "--smooth", "ma:3",
               "--window", "7"])
    assert rc == 0
    rows = list(csv.DictReader((out / "trajectory.csv").open()))
    assert list(rows[0].keys()) == ["frame", "found", "inlier", "x_m", "y_m", "z_m", "xs_m", "ys_m", "zs_m",
                                    "sx_m", "sy_m", "sz_m", "reason"]
    assert len(rows) == n
    assert rows[10]["found"] == "0" and rows[10]["x_m"] == "" and rows[10]["xs_m"] != ""
    assert rows[10]["reason"].startswith("unreadable")
    kept = [r for r in rows if r["inlier"] == "1"]
    assert all(r["reason"] == "" and 0 < float(r["sx_m"]) < 0.2 for r in kept)  # fused: every kept frame has a sigma
    lines = [json.loads(x) for x in (out / "frames.jsonl").read_text().splitlines()]
    assert "error" in lines[10] and lines[10]["found"] is False and lines[10]["frame"] == 10
    good = [i for i in range(n) if not bad[i] and i != 10 and rows[i]["found"] == "1"]
    assert len(good) >= n - 4
    raw = np.array([[float(rows[i][k]) for k in ("x_m", "y_m", "z_m")] for i in good])
    assert np.median(np.linalg.norm(raw - path[good], axis=1)) < 0.1  # camera in the marker frame
    for i in np.flatnonzero(bad):  # the decoys, where detected, are rejected, and say why
        assert rows[i]["inlier"] == "0"
        assert rows[i]["found"] == "0" or rows[i]["reason"].startswith("corners off the fused motion")
    summ = json.loads((out / "summary.json").read_text())
    assert summ["fusion"]["method"] == "window" and summ["fusion"]["window_frames"] == 31
    assert summ["n_frames"] == n and summ["n_errors"] == 1 and summ["frames_read"] == n
    assert summ["gate"]["chosen_gate_sigma"] == 8  # the fused default (apps.tracking.FUSED_GATES)
    assert (out / "trajectory.png").stat().st_size > 5000 and (out / "trajectory_gfv.csv").exists()
    # Object mode: the marker in the camera frame, range = |position|.
    rc = main(["track", "--model", str(model), str(folder), "--out", str(tmp_path / "obj"), "--mode", "object",
               "--smooth", "none", "--no-plot", "--max-frames", "4"])
    assert rc == 0
    rows = list(csv.DictReader((tmp_path / "obj" / "trajectory.csv").open()))
    assert len(rows) == 4 and float(rows[0]["z_m"]) > 1.0 and rows[0]["xs_m"] == ""
    # The per-frame method (GFV gate on positions) stays an option: no sigma, the same frames.
    rc = main(["track", "--model", str(model), str(folder), "--out", str(tmp_path / "pf"), "--fusion", "none",
               "--no-plot", "--window", "7"])
    assert rc == 0
    rows_pf = list(csv.DictReader((tmp_path / "pf" / "trajectory.csv").open()))
    assert len(rows_pf) == n and all(r["sx_m"] == "" for r in rows_pf)
    assert json.loads((tmp_path / "pf" / "summary.json").read_text())["fusion"]["method"] == "none"
    # Bad input: a file that is no video, bad options.
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"\x00" * 100)
    capsys.readouterr()
    assert main(["track", "--model", str(model), str(junk), "--out", str(tmp_path / "j")]) == 2
    assert "cannot open as a video" in capsys.readouterr().err
    assert main(["track", "--model", str(model), str(folder), "--out", str(tmp_path / "j"), "--smooth", "spline"]) == 2
    assert "--smooth" in capsys.readouterr().err
    for opt, val in (("--fusion-window", "2"), ("--fusion-degree", "5"), ("--rotation-window", "-1")):
        assert main(["track", "--model", str(model), str(folder), "--out", str(tmp_path / "j"), opt, val]) == 2
        assert opt in capsys.readouterr().err


def test_smooth_rotations_removes_noise_and_a_flipped_frame():
    from markerdepth.geometry.planar import rotation_from_angles
    from markerdepth.apps.trajectory import smooth_rotations

    rng = np.random.default_rng(3)
    n = 40
    truth = [rotation_from_angles(10 * np.sin(i / 8), 15 * np.cos(i / 10), 2.0) for i in range(n)]
    noisy = [rotation_from_angles(10 * np.sin(i / 8) + rng.normal(0, 2), 15 * np.cos(i / 10) + rng.normal(0, 2), 2.0)
             for i in range(n)]
    noisy[20] = rotation_from_angles(-10 * np.sin(20 / 8), -15 * np.cos(2.0), 2.0)  # a mirror-branch flip
    found = np.ones(n, bool)
    found[5] = False
    out = smooth_rotations(np.arange(n), np.array(noisy), found, window=4)

    def err(Rs):
        return np.array([np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1))) for a, b in zip(truth, Rs)])

    e0, e1 = err(noisy), err(out)
    keep = found.copy()
    assert np.median(e1[keep]) < 0.8 * np.median(e0[keep])
    assert e1[20] < 3.0 < e0[20]
    assert np.allclose(out[5], noisy[5])
    assert np.allclose(np.einsum("nij,nkj->nik", out, out), np.eye(3), atol=1e-9)


def test_track_command_defaults_are_the_librarys():
    """The command's fusion and smoothing defaults are the library's (the CLI states them
    without importing NumPy)."""
    import argparse

    from markerdepth.cli import track
    from markerdepth.apps.pose_fusion import DEFAULT_DEGREE, DEFAULT_WINDOW
    from markerdepth.apps.tracking import DEFAULT_SMOOTH

    sub = argparse.ArgumentParser().add_subparsers()
    track.register(sub)
    args = sub.choices["track"].parse_args(["in", "--model", "m.onnx", "--out", "o"])
    assert (args.fusion, args.fusion_window, args.fusion_degree) == ("window", DEFAULT_WINDOW, DEFAULT_DEGREE)
    assert args.smooth == DEFAULT_SMOOTH == track.SMOOTH_DEFAULT
