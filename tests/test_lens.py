"""Real lenses: the Camera model (exact point (un)distortion, scaling, camera files), the
refiner and the learned detector through a distorting lens, the renderer seen through it, and
the check against a repetitive marker's slipped copies. Stand-in proposers: nothing trained."""
import json

import cv2
import numpy as np
import pytest

from markerdepth.geometry.camera import Camera, camera_from_metadata, load_camera_file, save_camera_file
from markerdepth.data_gen.render import SceneConfig, SceneRenderer, _through_lens
from markerdepth.detect import DetectorConfig, TemplateDetector
from markerdepth.detect.learned import LearnedDetector, ProposerConfig, self_similar_moves
from markerdepth.detect.refine import QuadRefiner, RefineConfig
from markerdepth.errors import InputError
from test_learned_detect import TPL, PerfectProposer, _quad, _rms, _scene

# a real 640x480 webcam-like lens: strong barrel distortion, principal point off centre
CAM = Camera(640, 480, 535.0, 536.0, 334.0, 246.0, [-0.28, 0.07, 0.0008, -0.0004, 0.0])


def _raw_scene(ideal_quads, seed=0):
    """The scene drawn for the ideal camera, then seen through ``CAM`` (exact raw corners)."""
    img = _scene(ideal_quads, seed=seed)
    return _through_lens(img, CAM, 0, 0), [CAM.distort_points(q) for q in ideal_quads]


def _learned(template, proposer, **cfg):
    kp = TemplateDetector(template, DetectorConfig())
    tpl = cv2.resize(template, (kp.tw, kp.th), interpolation=cv2.INTER_AREA)
    return LearnedDetector(proposer, lambda p: np.zeros((len(p), 8), np.float32), kp,
                           QuadRefiner(tpl, RefineConfig()), ProposerConfig(**cfg))


# ------------------------------------------------------------------ Camera
def test_undistort_inverts_distort_to_1e9_px_where_opencv_leaves_more():
    pts = np.random.default_rng(0).uniform([0, 0], [640, 480], (500, 2))
    ideal = CAM.undistort_points(pts)
    assert np.abs(CAM.distort_points(ideal) - pts).max() < 1e-7
    plain = cv2.undistortPoints(pts.reshape(-1, 1, 2), CAM.K, np.array(CAM.dist), P=CAM.K).reshape(-1, 2)
    assert np.abs(CAM.distort_points(plain) - pts).max() > 1e-4  # why the Gauss-Newton polish is there
    J = CAM.distortion_jacobian(ideal[:3])
    h = 1e-4
    num = (CAM.distort_points(ideal[:3] + [h, 0]) - CAM.distort_points(ideal[:3] - [h, 0])) / (2 * h)
    assert np.allclose(J[:, :, 0], num, atol=1e-6)


def test_no_distortion_is_the_identity_and_hfov_is_the_simple_case():
    c = Camera.from_hfov(62.0, 640, 480)
    assert not c.has_distortion and c.cx == 319.5 and c.cy == 239.5
    p = np.array([[10.0, 20.0]])
    assert np.array_equal(c.undistort_points(p), p) and abs(c.hfov_deg - 62.0) < 1e-9


def test_scaling_keeps_the_lens_and_refuses_another_aspect():
    half = CAM.scaled(320, 240)
    assert half.dist == CAM.dist and abs(half.fx - CAM.fx / 2) < 1e-9 and abs(half.cx - ((CAM.cx + 0.5) / 2 - 0.5)) < 1e-9
    # the same scene point: raw px scale with the image
    u = np.array([[600.0, 50.0]])
    assert np.allclose((CAM.undistort_points(u) + 0.5) / 2 - 0.5, half.undistort_points((u + 0.5) / 2 - 0.5), atol=1e-6)
    with pytest.raises(InputError, match="aspect"):
        CAM.scaled(640, 360)


@pytest.mark.parametrize("bad, match", [
    (dict(fx=-1.0), "focal"), (dict(dist=[0.1, 0.2, 0.3, 0.4, 0.5, 0.6]), "6 distortion"),
    (dict(model="weird"), "distortion model"), (dict(cx=float("nan")), "not finite")])
def test_bad_cameras_are_refused_naming_the_field(bad, match):
    d = {**CAM.to_dict(), **bad}
    with pytest.raises(InputError, match=match):
        Camera(d["width"], d["height"], d["fx"], d["fy"], d["cx"], d["cy"], d["dist"], d["model"])


ROS = """image_width: 640
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [535.0, 0.0, 334.0, 0.0, 536.0, 246.0, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.28, 0.07, 0.0008, -0.0004, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
"""


def test_camera_files_ros_and_opencv_round_trip(tmp_path):
    (tmp_path / "ros.yaml").write_text(ROS, encoding="utf-8")
    assert load_camera_file(tmp_path / "ros.yaml") == CAM
    for ext in ("yaml", "json", "xml"):
        save_camera_file(CAM, tmp_path / f"cv.{ext}", rms_px=0.21)
        assert load_camera_file(tmp_path / f"cv.{ext}") == CAM
    own = tmp_path / "own.json"
    own.write_text(json.dumps(CAM.to_dict()), encoding="utf-8")
    assert load_camera_file(own) == CAM
    assert camera_from_metadata({"mode": "file", "image_size": [640, 480], "lens": CAM.to_dict()}) == CAM


@pytest.mark.parametrize("text, match", [
    ("image_width: 640\nimage_height: 480\n", "no camera matrix"),
    ("camera_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n", "no image size"),
    ("image_width: 640\nimage_height: 480\ncamera_matrix:\n  rows: 2\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0]\n",
     "6 numbers"),
    ("image_width: 640\nimage_height: 480\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [500, 0, 320, 0, 500, 240, 0, "
     "0.1, 1]\n", "fx 0 cx"),
    ("{not json", "not valid JSON")])
def test_bad_camera_files_name_the_file_and_the_problem(tmp_path, text, match):
    f = tmp_path / "cam.yaml"
    f.write_text(text, encoding="utf-8")
    with pytest.raises(InputError, match=match) as e:
        load_camera_file(f)
    assert str(f) in str(e.value)


# ------------------------------------------------------------- detection
def test_detector_through_the_lens_is_exact_where_a_homography_on_raw_pixels_is_not():
    q = _quad(470, 340, 230, 172, skew=6)  # off centre: the lens bends its edges by several px
    img, (raw_true,) = _raw_scene([q])
    prop = PerfectProposer([raw_true], (640, 480), error=2.0)
    det = _learned(TPL, prop).detect(img, lens=CAM)
    assert det.found, det.reason
    assert _rms(det.ideal_corners, q) < 0.2 and _rms(det.corners, raw_true) < 0.2
    naive = _learned(TPL, PerfectProposer([raw_true], (640, 480), error=2.0)).detect(img)
    # without the lens model the fit is a compromise across the bent outline
    if naive.found:
        assert _rms(CAM.undistort_points(naive.corners), q) > 2 * _rms(det.ideal_corners, q)
    cov = det.corner_cov
    assert cov.shape == (8, 8) and np.all(np.linalg.eigvalsh(cov) > 0)


def test_renderer_through_the_lens_labels_raw_corners():
    tpl = TPL
    cfg = SceneConfig(camera=CAM.to_dict(), hfov_deg=(CAM.hfov_deg,) * 2, range_m=(0.8, 1.6), flat_background=True)
    r = SceneRenderer(tpl, 0.4, 0.3, cfg, seed=2)
    ideal = SceneRenderer(tpl, 0.4, 0.3, SceneConfig(camera=CAM.with_(dist=[]).to_dict(),
                                                      hfov_deg=(CAM.hfov_deg,) * 2, flat_background=True), seed=2)
    pose = r.sample_pose(np.random.default_rng(4))
    img, lab = r.render([pose], np.random.default_rng(1), intrinsics=pose["intrinsics"], damage=False,
                        distractors=False)
    img0, lab0 = ideal.render([pose], np.random.default_rng(1), intrinsics=pose["intrinsics"], damage=False,
                              distractors=False)
    assert np.allclose(lab["corners_px"], CAM.distort_points(np.array(lab0["corners_px"])), atol=1e-9)
    assert lab["dist"] == list(CAM.dist)
    # undistorting the rendered frame gives the ideal camera's frame back (up to resampling)
    ys, xs = np.mgrid[0:480, 0:640].astype(np.float64)
    m = CAM.distort_points(np.stack([xs, ys], -1)).astype(np.float32)
    back = cv2.remap(img, m[..., 0], m[..., 1], cv2.INTER_LINEAR)
    assert float(np.abs(back.astype(float) - img0.astype(float)).mean()) < 1.5


# ------------------------------------------------------- repetitive markers
def _chessboard(cols=10, rows=7, sq=24, margin=0):
    b = np.full((rows * sq + 2 * margin, cols * sq + 2 * margin), 255, np.uint8)
    for i in range(rows):
        for j in range(cols):
            if (i + j) % 2 == 0:
                b[margin + i * sq:margin + (i + 1) * sq, margin + j * sq:margin + (j + 1) * sq] = 0
    return cv2.cvtColor(b, cv2.COLOR_GRAY2BGR)


def test_moves_of_a_chessboard_are_its_square_shifts_and_a_photo_has_none():
    board = _chessboard()
    moves = self_similar_moves(board)
    sq = 24
    shifts = {tuple(np.round((m[0] - [-0.5, -0.5]) / sq).astype(int)) for m in moves}
    assert {(1, 1), (-1, -1), (2, 0), (0, 2)} <= shifts
    assert self_similar_moves(TPL) == []


def _board_scene(board, quad, seed=0, paper=30):
    """The board on a sheet of white paper ``paper`` px wider all round, on a textured background."""
    import test_learned_detect as tld

    rng = np.random.default_rng(seed)
    bg = cv2.GaussianBlur(rng.integers(0, 255, (60, 80, 3), np.uint8), (3, 3), 0)
    img = cv2.resize(bg, (640, 480), interpolation=cv2.INTER_LINEAR)
    h, w = board.shape[:2]
    src = np.float32([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    H = cv2.getPerspectiveTransform(src, np.float32(quad))
    sheet = cv2.copyMakeBorder(board, paper, paper, paper, paper, cv2.BORDER_CONSTANT, value=(245, 245, 245))
    Hs = H @ np.array([[1, 0, -paper], [0, 1, -paper], [0, 0, 1.0]])
    img = cv2.warpPerspective(sheet, Hs, (640, 480), dst=img, borderMode=cv2.BORDER_TRANSPARENT,
                              flags=cv2.INTER_AREA)
    del tld
    return cv2.GaussianBlur(img, (0, 0), 0.7)


def test_a_slipped_proposal_on_a_chessboard_is_followed_to_the_true_board():
    board = _chessboard()
    q = _quad(320, 240, 300, 210, skew=5)
    img = _board_scene(board, q)
    sq = 300 / 10
    slipped = q + np.array([2 * sq, 0.0])  # two squares right: the pattern matches where it overlaps
    det = _learned(board, PerfectProposer([slipped], (640, 480)), region_keypoints=False,
                   any_roll=True).detect(img)
    assert det.found, det.reason
    assert _rms(det.corners, q) < 0.1 * sq, "a slipped fit returned as found"
    without = _learned(board, PerfectProposer([slipped], (640, 480)), region_keypoints=False, check_slips=False,
                       any_roll=True).detect(img)
    assert not without.found or _rms(without.corners, q) > 0.5 * sq  # what the check protects against


def test_a_chessboard_whose_true_place_cannot_be_told_is_refused():
    board = _chessboard()
    big = _chessboard(cols=14, rows=11)  # the frame shows a larger board: every 10x7 window fits
    q = _quad(320, 240, 420, 330)
    img = _board_scene(big, q)
    inner = np.array([[0.0, 0.0], [10, 0], [10, 7], [0, 7]]) * 30 + q[0] + [60, 60]
    det = _learned(board, PerfectProposer([inner], (640, 480)), region_keypoints=False, any_roll=True).detect(img)
    assert not det.found and "repetitive" in det.reason
