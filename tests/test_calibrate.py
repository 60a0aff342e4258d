"""Calibration (issue 10): board photos rendered through a known lens with real barrel
distortion, captured marker frames projected with a known camera, and `markerdepth calibrate`."""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from markerdepth.geometry.calibration import (Board, BoardLimits, BoardView, CaptureOptions, board_problems, calibrate_board,
                                     calibrate_from_captures, calibrate_views, charuco_board, lens_fold_radius,
                                     tilt_spread_deg)
from markerdepth.geometry.camera import Camera, load_camera_file, save_camera_file
from markerdepth.cli import main
from markerdepth.errors import InputError
from markerdepth.geometry.planar import marker_object_points, rotation_from_angles

# the camera the photos are taken with: strong barrel distortion, principal point off-centre
TRUE = Camera(640, 480, 520.0, 521.0, 331.5, 236.0, [-0.28, 0.07, 0.0, 0.0, 0.0], source="truth")
COLS, ROWS, SQ = 9, 6, 0.025  # inner corners, square side (m)
BOARD = Board("chessboard", COLS, ROWS, SQ)
PPS = 24  # texture pixels per square
SS = 2  # supersampling of the rendered photos


# ------------------------------------------------------------------ rendering
def ideal_map(cam: Camera, step: int = 4) -> np.ndarray:
    """For every pixel of the SS-times supersampled raw photo, where the ideal (undistorted)
    camera sees it: ``(H*SS, W*SS, 2)`` float32. ``Camera.undistort_points`` exactly on a grid of
    ``step`` px, bilinear between (under 0.02 px off at this lens)."""
    W, H = cam.size
    gx = np.arange(-2 * step, W + 2 * step, step, dtype=np.float64)
    gy = np.arange(-2 * step, H + 2 * step, step, dtype=np.float64)
    grid = np.stack(np.meshgrid(gx, gy), -1)
    coarse = cam.undistort_points(grid.reshape(-1, 2)).reshape(grid.shape)
    fx = ((np.arange(W * SS) + 0.5) / SS - 0.5 - gx[0]) / step
    fy = ((np.arange(H * SS) + 0.5) / SS - 0.5 - gy[0]) / step
    ix, iy = np.floor(fx).astype(int), np.floor(fy).astype(int)
    ax, ay = (fx - ix)[None, :, None], (fy - iy)[:, None, None]
    top = (1 - ax) * coarse[iy][:, ix] + ax * coarse[iy][:, ix + 1]
    bottom = (1 - ax) * coarse[iy + 1][:, ix] + ax * coarse[iy + 1][:, ix + 1]
    return ((1 - ay) * top + ay * bottom).astype(np.float32)


def render(cam: Camera, ideal: np.ndarray, R, t, texture: np.ndarray, ppm: float, offset_px: float,
           seed: int) -> np.ndarray:
    """A grey photo of a planar texture at pose ``(R, t)`` (board metres -> camera) through the
    lens: each raw pixel looks up its ideal pixel (``ideal``), the board point there (inverse of
    ``K [r1 r2 t]``) and the texture (``ppm`` px per metre, board origin at texture px
    ``offset_px - 0.5``); 2x supersampled, then a little blur and noise."""
    Hm = cam.K @ np.column_stack([R[:, 0], R[:, 1], t])
    to_tex = np.array([[ppm, 0, offset_px - 0.5], [0, ppm, offset_px - 0.5], [0, 0, 1]]) @ np.linalg.inv(Hm)
    tp = cv2.perspectiveTransform(ideal.reshape(-1, 1, 2).astype(np.float64), to_tex).reshape(ideal.shape)
    tp = tp.astype(np.float32)
    big = cv2.remap(texture, tp[..., 0], tp[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=128)
    img = cv2.GaussianBlur(cv2.resize(big, cam.size, interpolation=cv2.INTER_AREA).astype(np.float32), (0, 0), 0.6)
    return np.clip(img + np.random.default_rng(seed).normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)


def chessboard_texture(margin: int = 1) -> np.ndarray:
    """(COLS+1) x (ROWS+1) squares, the first black, and ``margin`` white squares around."""
    nx, ny = COLS + 1 + 2 * margin, ROWS + 1 + 2 * margin
    tex = np.full((ny * PPS, nx * PPS), 235, np.uint8)
    for j in range(ROWS + 1):
        for i in range(COLS + 1):
            if (i + j) % 2 == 0:
                y0, x0 = (j + margin) * PPS, (i + margin) * PPS
                tex[y0:y0 + PPS, x0:x0 + PPS] = 20
    return tex


def board_poses(n: int, centre, seed: int = 0, z=(0.33, 0.45), reach=(0.5, 1.0), fov=(0.36, 0.27)):
    """Board poses tilted 30-45 deg in turn in every direction, the board pushed towards the
    image's edges and corners (``centre``: the board's centre in its own frame, m)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        a = 2 * math.pi * i / n
        R = rotation_from_angles(38 * math.sin(a) + rng.uniform(-5, 5), 38 * math.cos(a) + rng.uniform(-5, 5),
                                 rng.uniform(-20, 20))
        zz, k = rng.uniform(*z), rng.uniform(*reach)
        c = np.array([fov[0] * math.cos(a + 0.8) * zz * k, fov[1] * math.sin(a + 0.8) * zz * k, zz])
        out.append((R, c - R @ np.asarray(centre, np.float64)))
    return out


def chessboard_photos(cam: Camera, n: int, seed: int = 0, **pose_kw) -> list[tuple[str, np.ndarray]]:
    ideal, tex = ideal_map(cam), chessboard_texture()
    centre = ((COLS - 1) * SQ / 2, (ROWS - 1) * SQ / 2, 0.0)  # object points start at the first inner corner
    return [(f"photo_{i:02d}", render(cam, ideal, R, t, tex, PPS / SQ, 2 * PPS, seed + i))
            for i, (R, t) in enumerate(board_poses(n, centre, seed, **pose_kw))]


@pytest.fixture(scope="module")
def photos():
    return chessboard_photos(TRUE, 10, seed=0)


@pytest.fixture(scope="module")
def result(photos):
    return calibrate_board(photos, BOARD)


# ---------------------------------------------------------------- board tests
def test_board_recovers_the_lens_and_agrees_with_opencv(result):
    cam = result.camera
    assert abs(cam.fx / TRUE.fx - 1) < 0.003 and abs(cam.fy / TRUE.fy - 1) < 0.003
    assert abs(cam.dist[0] - TRUE.dist[0]) < 0.02
    assert abs(cam.cx - TRUE.cx) < 2.0 and abs(cam.cy - TRUE.cy) < 2.0
    assert len(cam.dist) == 5 and result.fixed == ()
    # cv2.calibrateCamera run directly on the same corners
    obj = [v.object_points for v in result.views]
    img = [v.image_points for v in result.views]
    rms, K, D, _, _ = cv2.calibrateCamera(obj, img, TRUE.size, None, None)
    assert abs(cam.fx / K[0, 0] - 1) < 0.003 and abs(cam.dist[0] - D[0, 0]) < 0.02
    assert abs(result.rms_px - rms) < 1e-6
    assert result.rms_px < 0.1  # refined corners: 0.03 px here (the sector detector alone: 0.11-0.14 px)
    assert set(result.std) == {"fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"}
    assert 0 < result.std["fx"] < 0.003 * cam.fx and 0 < result.std["k1"] < 0.01
    errs = np.array(list(result.per_view_errors_px.values()))
    assert list(result.per_view_errors_px) == list(result.used) and len(result.used) + len(result.rejected) == 10
    assert len(result.used) >= 7
    assert math.isclose(math.sqrt(np.mean(errs ** 2)), result.rms_px, rel_tol=1e-3)  # same points per view
    json.dumps(result.to_json(), allow_nan=False)


def test_unreadable_and_boardless_images_are_reported_the_rest_used(photos, tmp_path):
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG not really")
    stray = ("stray", np.full((459, 612), 128, np.uint8))  # first, another size, no board: decides nothing
    blank = ("blank", np.full((480, 640), 128, np.uint8))
    first = photos[0][1] if isinstance(photos[0], tuple) else cv2.imread(str(photos[0]), cv2.IMREAD_GRAYSCALE)
    small = ("small", cv2.resize(first, (320, 240), interpolation=cv2.INTER_AREA))  # a board, another camera
    res = calibrate_board([stray, broken, blank, small] + photos[:6], BOARD)
    assert "not a readable image" in res.rejected[str(broken)]
    assert "not found" in res.rejected["blank"] and "not found" in res.rejected["stray"]
    assert "320x240" in res.rejected["small"] and "640x480" in res.rejected["small"]
    assert len(res.used) + len(res.rejected) == 10 and len(res.used) >= 4
    assert abs(res.camera.fx / TRUE.fx - 1) < 0.005


def test_too_few_views_or_no_board_is_refused(photos):
    with pytest.raises(InputError, match=r"2 usable view\(s\).*at least 3"):
        calibrate_board(photos[:2], BOARD)
    with pytest.raises(InputError, match="0 usable view.*blank.*not found"):
        calibrate_board([("blank", np.zeros((480, 640), np.uint8))], BOARD)
    with pytest.raises(InputError, match="--cols"):
        Board("chessboard", 2, 6, 0.025)
    with pytest.raises(InputError, match="--marker-m"):
        Board("charuco", 7, 5, 0.03)
    with pytest.raises(InputError, match="DICT_4X4_50 has 50 markers"):
        Board("charuco", 12, 10, 0.03, 0.02, "DICT_4X4_50")


def test_noisy_corners_are_refused_and_one_misdetected_view_is_dropped(result):
    rng = np.random.default_rng(3)
    views = list(result.views)
    noisy = [BoardView(v.name, v.object_points,
                       (v.image_points + rng.normal(0, 2.0, v.image_points.shape)).astype(np.float32)) for v in views]
    with pytest.raises(InputError, match="RMS reprojection error .* above 1 px"):
        calibrate_views(noisy, TRUE.size, BOARD)
    bad = views[2].image_points.copy()
    bad[:27] += 4.0  # half the board shifted: a misdetection
    views[2] = BoardView(views[2].name, views[2].object_points, bad)
    res = calibrate_views(views, TRUE.size, BOARD)
    assert views[2].name in res.rejected and "reprojection error" in res.rejected[views[2].name]
    assert views[2].name not in res.used and abs(res.camera.fx / TRUE.fx - 1) < 0.003


@pytest.mark.parametrize("lens", ["no-k3", "rational"])
def test_other_lens_models_describe_the_same_lens(result, lens):
    res = calibrate_views(result.views, TRUE.size, BOARD, lens=lens)
    assert len(res.camera.dist) == (5 if lens == "no-k3" else 8) and abs(res.camera.fx / TRUE.fx - 1) < 0.003
    assert (res.camera.dist[4] == 0.0 and res.fixed == ("k3",)) if lens == "no-k3" else "k6" in res.std
    # where the boards were, the fitted camera shows each line of sight where the true one does
    pts = np.concatenate([v.image_points for v in result.views]).astype(np.float64)
    rays = (TRUE.undistort_points(pts) - TRUE.intrinsics[2:]) / TRUE.intrinsics[:2]
    cam = res.camera
    assert np.abs(cam.distort_points(rays * cam.intrinsics[:2] + cam.intrinsics[2:]) - pts).max() < 0.5


def test_implausible_cameras_are_refused_with_the_reason():
    limits = BoardLimits()
    assert board_problems(TRUE, 0.1, {"fx": 0.2}, limits) == []
    off = TRUE.with_(cx=-40.0)
    assert any("outside" in p for p in board_problems(off, 0.1, {}, limits))
    assert any("fx is uncertain" in p for p in board_problems(TRUE, 0.1, {"fx": 20.0}, limits))
    assert any("fx / fy" in p for p in board_problems(TRUE.with_(fy=400.0), 0.1, {}, limits))
    folding = TRUE.with_(dist=[-0.28, 0.07, 0.0, 0.0, -0.6])  # k3 turns the radius back inside the image
    assert lens_fold_radius(TRUE) is None and lens_fold_radius(folding) is not None
    assert any("folds back" in p for p in board_problems(folding, 0.1, {}, limits))


def test_camera_file_round_trips(result, tmp_path):
    for ext in (".yaml", ".json", ".xml"):
        path = tmp_path / f"camera{ext}"
        save_camera_file(result.camera, path, result.rms_px, {"std_fx": result.std["fx"]})
        back = load_camera_file(path)
        assert back.size == result.camera.size and back.model == "pinhole"
        np.testing.assert_allclose(back.K, result.camera.K, rtol=1e-12)
        np.testing.assert_allclose(back.dist, result.camera.dist, rtol=1e-12, atol=1e-15)


def test_charuco_board():
    board = Board("charuco", 7, 5, 0.03, 0.022, "DICT_4X4_50")
    pad = 40
    tex = cv2.copyMakeBorder(charuco_board(board).generateImage((7 * 40, 5 * 40), marginSize=0), pad, pad, pad, pad,
                             cv2.BORDER_CONSTANT, value=255)
    ideal = ideal_map(TRUE)
    imgs = [render(TRUE, ideal, R, t, tex, 40 / 0.03, pad, i)
            for i, (R, t) in enumerate(board_poses(7, (0.105, 0.075, 0.0), seed=5))]
    res = calibrate_board(imgs, board)
    assert abs(res.camera.fx / TRUE.fx - 1) < 0.005 and abs(res.camera.dist[0] - TRUE.dist[0]) < 0.02
    assert len(res.used) >= 6 and res.rms_px < 0.3


def test_fisheye_lens():
    fe = Camera(640, 480, 280.0, 280.0, 322.0, 243.0, [0.08, -0.02, 0.01, -0.002], model="fisheye")
    photos = chessboard_photos(fe, 9, seed=1, z=(0.22, 0.3), reach=(0.4, 0.9), fov=(0.8, 0.6))
    res = calibrate_board(photos, BOARD, lens="fisheye")
    assert res.camera.model == "fisheye" and len(res.camera.dist) == 4
    assert abs(res.camera.fx / fe.fx - 1) < 0.005 and abs(res.camera.cx - fe.cx) < 2.0
    assert res.std == {} and any("fisheye" in n for n in res.notes)


# ------------------------------------------------------------- capture tests
CAP_CAM = Camera(640, 480, 600.0, 600.0, 331.0, 234.0, [-0.12, 0.0, 0.0, 0.0, 0.0], source="truth")
W_M, H_M = 0.40, 0.30


def captures(cam: Camera, n: int, seed: int = 0, face_on: bool = False, noise_px: float = 0.0,
             noise_rel: float = 0.0):
    """``(corners (n, 4, 2), ranges (n,))`` of a 0.40 x 0.30 m marker at 0.8-3 m, projected with
    ``cam`` (its lens included), all four corners inside the image."""
    rng = np.random.default_rng(seed)
    obj = marker_object_points(W_M, H_M)
    corners, ranges = [], []
    while len(corners) < n:
        z = rng.uniform(0.8, 3.0)
        R = np.eye(3) if face_on else rotation_from_angles(*rng.uniform(-30, 30, 2), rng.uniform(-15, 15))
        t = np.array([*(rng.uniform(-1, 1, 2) * np.array(cam.size) / 2 / cam.fx * z), z])
        p, _ = cv2.projectPoints(obj, cv2.Rodrigues(R)[0], t, cam.K, np.asarray(cam.dist or np.zeros(5)))
        p = p.reshape(4, 2)
        if p.min() < 0 or p[:, 0].max() > cam.width - 1 or p[:, 1].max() > cam.height - 1:
            continue
        corners.append(p + rng.normal(0, noise_px, (4, 2)))
        ranges.append(np.linalg.norm(t) * (1 + rng.normal(0, noise_rel)))
    return np.array(corners), np.array(ranges)


def test_captures_face_on_fit_the_focal_only():
    cam = Camera.from_hfov(56.0, 640, 480)
    c, r = captures(cam, 8, seed=1, face_on=True)
    res = calibrate_from_captures(c, r, cam.size, W_M, H_M)
    assert res.fitted == ("f",) and set(res.fixed) == {"cx", "cy", "k1"}
    assert "principal point needs" in res.fixed["cx"] and "0.0 deg" in res.fixed["cx"]
    assert res.fixed["k1"].startswith("held at 0: ")  # face-on frames tell k1 from f too poorly
    assert abs(res.camera.fx / cam.fx - 1) < 1e-4 and res.camera.fx == res.camera.fy
    assert 0 < res.std["f"] < 0.01 * cam.fx  # from the assumed noise (0.5 px, 1 % of the range)
    assert res.rms_px < 1e-6 and res.range_rms_rel < 1e-6


def test_captures_fit_principal_point_and_k1_where_constrained():
    c, r = captures(CAP_CAM, 12, seed=0)
    res = calibrate_from_captures(c, r, CAP_CAM.size, W_M, H_M)
    assert res.fitted == ("f", "cx", "cy", "k1") and res.fixed == {}
    cam = res.camera
    assert abs(cam.fx / CAP_CAM.fx - 1) < 0.01
    assert abs(cam.cx - CAP_CAM.cx) < 1.0 and abs(cam.cy - CAP_CAM.cy) < 1.0 and abs(cam.dist[0] + 0.12) < 0.01
    assert all(0 < res.std[k] for k in ("f", "cx", "cy", "k1")) and res.std["cx"] < 0.02 * 640
    assert tilt_spread_deg(np.array([[0, 0, 0, 0, 0, 1.0]] * 4)) == 0.0
    held = calibrate_from_captures(c, r, CAP_CAM.size, W_M, H_M, fit_principal_point=False)
    assert "as asked" in held.fixed["cx"] and held.camera.cx == 319.5 and "k1" in held.fitted
    json.dumps(res.to_json(), allow_nan=False)


def test_capture_uncertainty_covers_the_error():
    """With noise as assumed (0.5 px, 1 %) the error of f is within 3 sigma in 9 seeds of 10."""
    hits = 0
    for seed in range(10):
        c, r = captures(CAP_CAM, 20, seed=100 + seed, noise_px=0.5, noise_rel=0.01)
        res = calibrate_from_captures(c, r, CAP_CAM.size, W_M, H_M)
        assert abs(res.camera.fx / CAP_CAM.fx - 1) < 0.02
        hits += abs(res.camera.fx - CAP_CAM.fx) < 3 * res.std["f"]
    assert hits >= 9


def test_bad_captures_are_refused():
    c, r = captures(CAP_CAM, 10, seed=2)
    with pytest.raises(InputError, match="2 captured frame.*at least 3"):
        calibrate_from_captures(c[:2], r[:2], CAP_CAM.size, W_M, H_M)
    wrong = r.copy()
    wrong[::2] *= 1.3  # half the ranges measured to the wall behind
    with pytest.raises(InputError, match="ranges disagree"):
        calibrate_from_captures(c, wrong, CAP_CAM.size, W_M, H_M, options=CaptureOptions(max_rms_px=50))
    with pytest.raises(InputError, match="ranges"):
        calibrate_from_captures(c, r[:5], CAP_CAM.size, W_M, H_M)
    same = np.repeat(c[:1], 3, 0), np.repeat(r[:1], 3)  # one frame thrice: 3 constraints for 4 intrinsics
    with pytest.raises(InputError, match="do not constrain f, cx, cy, k1"):
        calibrate_from_captures(*same, CAP_CAM.size, W_M, H_M, fit_principal_point=True, fit_k1=True)
    assert calibrate_from_captures(*same, CAP_CAM.size, W_M, H_M).fitted == ("f",)


# ------------------------------------------------------------------------ CLI
def test_cli_board_end_to_end(photos, tmp_path, capsys):
    folder = tmp_path / "photos"
    folder.mkdir()
    for name, img in photos[:6]:
        cv2.imwrite(str(folder / f"{name}.png"), img)
    (folder / "broken.jpg").write_bytes(b"\xff\xd8 broken")
    out = tmp_path / "cal" / "camera.yaml"
    rc = main(["calibrate", "--board", "chessboard", "--cols", "9", "--rows", "6", "--square-m", "0.025", str(folder),
               "--out", str(out)])
    text = capsys.readouterr()
    assert rc == 0, text.err
    assert "RMS reprojection error" in text.out and "k1 =" in text.out and "broken.jpg" in text.out
    cam = load_camera_file(out)
    assert abs(cam.fx / TRUE.fx - 1) < 0.005 and abs(cam.dist[0] - TRUE.dist[0]) < 0.02
    assert "std_fx" in out.read_text()
    out_json = tmp_path / "camera.json"
    assert main(["calibrate", "--board", "chessboard", "--cols", "9", "--rows", "6", "--square-m", "0.025",
                 str(folder), "--out", str(out_json), "--json", "--lens", "no-k3"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["method"] == "board" and d["fixed"] == ["k3"] and "k3" not in d["std"]
    assert load_camera_file(out_json).dist[4] == 0.0


def test_cli_checks_the_output_and_arguments_before_working(tmp_path, capsys):
    args = ["calibrate", "--board", "chessboard", "--cols", "9", "--rows", "6", "--square-m", "0.025",
            str(tmp_path / "missing")]
    assert main(args + ["--out", str(tmp_path / "camera.txt")]) == 2
    assert "must end in .yaml" in capsys.readouterr().err
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(args + ["--out", str(blocker / "camera.yaml")]) == 2
    assert "cannot write" in capsys.readouterr().err  # refused before the missing photos are noticed
    assert main(args + ["--out", str(tmp_path / "c.yaml")]) == 2
    assert "missing" in capsys.readouterr().err
    assert main(["calibrate", "--board", "chessboard", "--cols", "9", "x", "--out", str(tmp_path / "c.yaml")]) == 2
    assert "--rows" in capsys.readouterr().err
    assert main(["calibrate", "--out", str(tmp_path / "c.yaml")]) == 2
    assert "--captures" in capsys.readouterr().err
    assert main(["calibrate", "--captures", "l.jsonl", "--lens", "fisheye", "--out", str(tmp_path / "c.yaml")]) == 2
    assert "--lens: not an option of --captures" in capsys.readouterr().err


def _write_labels(tmp_path, corners, ranges, drop_corners_of=None):
    lines = []
    for i, (c, r) in enumerate(zip(corners, ranges)):
        d = {"image": f"f{i:02d}.jpg", "range_m": float(r), "width": 640 if i else 320, "height": 480 if i else 240}
        if i != drop_corners_of:
            d["corners_px"] = np.asarray(c).tolist()
        lines.append(json.dumps(d))
    lines.append(json.dumps({"image": "empty.jpg", "absent": True}))
    (tmp_path / "labels.jsonl").write_text("\n".join(lines) + "\n")
    (tmp_path / "marker.json").write_text(json.dumps({"name": "m", "width_m": W_M, "height_m": H_M}))
    return tmp_path / "labels.jsonl"


def test_cli_captures_end_to_end(tmp_path, capsys):
    c, r = captures(CAP_CAM, 12, seed=0)
    c = np.concatenate([c[:1] / 2, c])  # frame 0: a 320x240 frame, skipped
    r = np.concatenate([r[:1], r])
    labels = _write_labels(tmp_path, c, r, drop_corners_of=3)
    out = tmp_path / "camera.json"
    assert main(["calibrate", "--captures", str(labels), "--out", str(out), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["method"] == "captures" and d["fitted"] == ["f", "cx", "cy", "k1"]
    assert "corners_px" in d["rejected"]["f03.jpg"] and len(d["per_view_errors_px"]) == 11
    assert "320x240, most frames are 640x480" in d["rejected"]["f00.jpg"]
    cam = load_camera_file(out)
    assert abs(cam.fx / CAP_CAM.fx - 1) < 0.01 and abs(cam.dist[0] + 0.12) < 0.01
    assert main(["calibrate", "--captures", str(labels), "--out", str(out), "--fit-k1", "no"]) == 0
    text = capsys.readouterr().out
    assert "fixed: held at 0 as asked" in text and "fitted f cx cy)" in text


def test_cli_captures_with_a_model_detect_the_corners(tmp_path, capsys, monkeypatch):
    """--model: corners from Ranger.detect (a stand-in here: training a model takes 30 s); a
    frame where it finds nothing is skipped with the reason."""
    import markerdepth.runtime.ranger as runtime
    from markerdepth.detect import Detection
    from markerdepth.formats.labels import MarkerSpec

    c, r = captures(CAP_CAM, 8, seed=4)

    class FakeRanger:
        wants_colour = False
        marker = MarkerSpec("fake", W_M, H_M)

        def __init__(self, path, **kw):
            assert str(path).endswith("m.onnx")

        def detect(self, img):
            i = int(img[0, 0])
            return Detection(True, c[i]) if i < len(c) else Detection(False, reason="nothing like it")

    monkeypatch.setattr(runtime, "Ranger", FakeRanger)
    lines = []
    for i in range(len(c) + 1):
        img = np.zeros((480, 640), np.uint8)
        img[0, 0] = i if i < len(c) else 200
        cv2.imwrite(str(tmp_path / f"f{i}.png"), img)
        lines.append(json.dumps({"image": f"f{i}.png", "range_m": float(r[i % len(r)])}))
    (tmp_path / "labels.jsonl").write_text("\n".join(lines) + "\n")
    out = tmp_path / "camera.yaml"
    assert main(["calibrate", "--captures", str(tmp_path / "labels.jsonl"), "--model", str(tmp_path / "m.onnx"),
                 "--out", str(out), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert "nothing like it" in d["rejected"]["f8.png"] and len(d["per_view_errors_px"]) == 8
    assert abs(load_camera_file(out).fx / CAP_CAM.fx - 1) < 0.01
