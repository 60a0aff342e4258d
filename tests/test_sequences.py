"""Synthetic sequences and room views (data_gen.sequences) and frame sources (markerdepth.formats.video)."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from markerdepth.geometry.camera import intrinsics_from_hfov
from markerdepth.data_gen.render import SceneConfig, SceneRenderer
from markerdepth.data_gen.sequences import (WallMarker, camera_in_room, circle_path, corrupt_mask, decoy_pose,
                                            line_path, look_at_poses, marker_pose_in_camera, object_poses,
                                            render_sequence, room_view, trolley_path, visible, write_sequence)
from markerdepth.errors import InputError
from markerdepth.geometry.planar import marker_object_points, project_points
from markerdepth.apps.locate import rotation_from_normal
from markerdepth.apps.trajectory import camera_in_marker
from markerdepth.formats.video import open_frames

from helpers import default_template

W_M, H_M = 0.40, 0.30
SIZE = (320, 240)
INTR = intrinsics_from_hfov(62.0, *SIZE)


def _renderer(template=None, seed=0):
    cfg = SceneConfig(image_size=SIZE, distractors=(0, 2), occlusion_prob=0.0, blur_prob=0.2,
                      motion_blur_prob=0.0, noise_sigma=(0.0, 2.0), jpeg_quality=(85, 95))
    return SceneRenderer(default_template() if template is None else template, W_M, H_M, cfg, seed=seed)


def test_paths_and_look_at_poses_recover_the_camera():
    for path in (circle_path(40, 0.5, (0, 0, 1.5)), line_path(10, [-0.5, 0.1, 1.0], [0.5, -0.1, 2.0]),
                 trolley_path(25), circle_path(12, 0.2, (0, 0, 1.2), plane="xy")):
        poses = look_at_poses(path)
        got = np.array([camera_in_marker(p["R"], p["t"])[0] for p in poses])
        np.testing.assert_allclose(got, path, atol=1e-12)
        for p in poses:  # the marker centre projects to the principal point
            np.testing.assert_allclose(p["R"] @ p["R"].T, np.eye(3), atol=1e-12)
            c = project_points(np.zeros((1, 3)), p["R"], p["t"], INTR)[0]
            np.testing.assert_allclose(c, INTR[2:], atol=1e-9)
    # The trolley pans only: the camera's y axis stays the marker's y axis.
    for p in look_at_poses(trolley_path(9)):
        np.testing.assert_allclose(p["R"][1], [0, 1, 0], atol=1e-12)
    assert np.ptp(circle_path(8, 1.0, plane="xz")[:, 1]) == 0
    with pytest.raises(InputError, match="plane"):
        circle_path(8, 1.0, plane="yz")
    obj = object_poses(line_path(5, [-0.3, 0, 2], [0.3, 0, 2]))
    assert len(obj) == 5 and np.allclose(obj[2]["t"], [0, 0, 2])


def test_decoy_is_smaller_and_elsewhere():
    rng = np.random.default_rng(0)
    pose = look_at_poses([[0.2, 0.0, 1.2]])[0]
    obj = marker_object_points(W_M, H_M)
    q = project_points(obj, pose["R"], pose["t"], INTR)
    for _ in range(10):
        d = decoy_pose(pose, INTR, SIZE, rng, W_M, H_M)
        qd = project_points(obj, d["R"], d["t"], INTR)
        ratio = np.sqrt(cv2.contourArea(qd.astype(np.float32)) / cv2.contourArea(q.astype(np.float32)))
        assert 0.35 < ratio < 0.75
        assert np.linalg.norm(qd.mean(0) - q.mean(0)) >= 0.25 * SIZE[0] - 1e-6
    m = corrupt_mask(300, 0.05, rng)
    assert m.sum() == 15


def test_render_sequence_deterministic_with_truth_and_corruption(tmp_path):
    ren = _renderer()
    path = circle_path(6, 0.2, (0, 0, 1.2))
    poses = look_at_poses(path)
    bad = np.array([0, 0, 1, 0, 0, 0], bool)
    a = list(render_sequence(ren, poses, INTR, bad, seed=3))
    b = list(render_sequence(_renderer(), poses, INTR, bad, seed=3))
    for (ia, ra), (ib, rb) in zip(a, b):
        assert np.array_equal(ia, ib) and ra.to_json() == rb.to_json()
    truth_q = project_points(marker_object_points(W_M, H_M), poses[2]["R"], poses[2]["t"], INTR)
    assert a[2][1].corrupted and not np.allclose(a[2][1].label["corners_px"], truth_q, atol=5)
    np.testing.assert_allclose(a[0][1].label["corners_px"],
                               project_points(marker_object_points(W_M, H_M), poses[0]["R"], poses[0]["t"], INTR))
    np.testing.assert_allclose(a[2][1].camera_in_marker_m, path[2], atol=1e-12)
    # Written as frames + truth.jsonl, read back through the frame source.
    folder = write_sequence(tmp_path / "seq", iter(a))
    truth = [json.loads(x) for x in (tmp_path / "seq" / "truth.jsonl").read_text().splitlines()]
    assert [t["corrupted"] for t in truth] == bad.tolist()
    src = open_frames(folder)
    frames = list(src)
    assert len(frames) == 6 and src.n_read == 6 and not src.ended_early
    assert frames[0].image.shape == (SIZE[1], SIZE[0], 3)


def test_video_source_reads_counts_and_reports_truncation(tmp_path):
    ren = _renderer()
    poses = look_at_poses(line_path(12, [-0.2, 0, 1.2], [0.2, 0, 1.2]))
    video = write_sequence(tmp_path / "v", render_sequence(ren, poses, INTR, seed=1), video="walk.avi")
    src = open_frames(video)
    assert src.expected == 12
    n = sum(1 for f in src if f.image is not None and f.image.shape == (SIZE[1], SIZE[0], 3))
    assert n == 12 and not src.ended_early
    # A truncated copy: fewer frames, reported, no crash.
    data = video.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) // 2])
    src = open_frames(cut)
    got = sum(1 for _ in src)
    assert 0 < got < 12 and (src.ended_early or src.expected is None or src.expected < 12)
    # Not a video at all / missing / a single image / an empty folder: clear errors.
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video at all" * 10)
    with pytest.raises(InputError, match="cannot open|no readable frame"):
        open_frames(junk)
    with pytest.raises(InputError, match="no such"):
        open_frames(tmp_path / "missing.mp4")
    img = tmp_path / "one.png"
    cv2.imwrite(str(img), np.zeros((20, 20, 3), np.uint8))
    with pytest.raises(InputError, match="single image"):
        open_frames(img)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no image files"):
        open_frames(tmp_path / "empty")


def test_folder_source_reports_a_broken_frame_and_goes_on(tmp_path):
    d = tmp_path / "frames"
    d.mkdir()
    for i in range(3):
        cv2.imwrite(str(d / f"f{i}.png"), np.full((32, 32, 3), 40 * i, np.uint8))
    (d / "f1.png").write_bytes(b"broken")
    frames = list(open_frames(d, max_frames=3))
    assert [f.error is None for f in frames] == [True, False, True]
    assert "f1.png" in frames[1].error


def test_room_view_draws_several_markers_with_labels():
    tpl = default_template()
    other = cv2.flip(cv2.applyColorMap(cv2.cvtColor(tpl, cv2.COLOR_BGR2GRAY), cv2.COLORMAP_JET), 1)
    rens = {"a": _renderer(tpl), "b": _renderer(other, seed=1)}
    # Two markers on the far wall (x = 4, facing -x), camera at x = 1 looking along +x.
    R_wall = rotation_from_normal([-1, 0, 0])
    marks = [WallMarker("a", np.array([4.0, 0.5, 1.5]), R_wall, W_M, H_M),
             WallMarker("b", np.array([4.0, -0.6, 1.2]), R_wall, W_M, H_M),
             WallMarker("c", np.array([0.0, 0.0, 1.5]), rotation_from_normal([1, 0, 0]), W_M, H_M)]
    cam = np.array([1.0, 0.0, 1.3])
    R_cr = camera_in_room(cam, 0.0)
    img, labels = room_view(rens, marks, cam, R_cr, INTR, np.random.default_rng(0))
    assert set(labels) == {"a", "b"}  # c is behind the camera (and has no renderer)
    assert labels["a"]["range_m"] == pytest.approx(np.linalg.norm(marks[0].position - cam))
    # Marker "a" is to the camera's left (room +y = camera -x).
    assert np.mean(np.array(labels["a"]["corners_px"])[:, 0]) < SIZE[0] / 2
    # The pixels inside "b"'s quad differ from a plain background: it was drawn.
    q = np.array(labels["b"]["corners_px"], np.float32)
    mask = np.zeros(img.shape[:2], np.uint8)
    cv2.fillConvexPoly(mask, q.astype(np.int32), 1)
    assert img[mask > 0].std() > 10
    assert not visible(marks[2], marker_pose_in_camera(marks[2], cam, R_cr), INTR, SIZE)
    with pytest.raises(InputError, match="no marker is visible"):
        room_view(rens, marks, cam, camera_in_room(cam, 180.0), INTR, np.random.default_rng(0))
