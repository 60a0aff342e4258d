"""Synthetic scene renderer: labels, pixel-accurate placement, determinism, options."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from markerdepth.data_gen.compose import outline, warp_to_quad
from markerdepth.data_gen.photometric import jpeg_round_trip, motion_kernel
from markerdepth.data_gen.render import SceneConfig, SceneRenderer
from markerdepth.errors import InputError
from markerdepth.geometry.planar import angles_from_pose, marker_object_points, project_points, rotation_from_angles

torch.set_num_threads(1)
W_M, H_M = 0.40, 0.30


def textured_template(w=240, h=180, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 6, w // 6, 3), dtype=np.uint8)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    cv2.circle(img, (w // 4, h // 3), h // 6, (0, 0, 255), -1)
    return img


def clean_config(**kw) -> SceneConfig:
    """No distractors, frames, shadows or damage: only the marker on flat grey."""
    base = dict(flat_background=True, frame_prob=0.0, shadow_prob=0.0, occlusion_prob=0.0, distractors=(0, 0))
    base.update(kw)
    return SceneConfig(**base)


def pose_at(tilt, pan, roll, t):
    return {"R": rotation_from_angles(tilt, pan, roll), "t": np.asarray(t, float)}


def coverage(img: np.ndarray) -> np.ndarray:
    """Alpha of a white marker over the 0.5-grey flat background, from the rendered uint8 image."""
    g = img.astype(np.float64).mean(axis=2)
    return np.clip((g - 128.0) / (255.0 - 128.0), 0.0, 1.0)


def polygon_area_centroid(q: np.ndarray):
    x, y = q[:, 0], q[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cr = x * yn - xn * y
    a = cr.sum() / 2
    return abs(a), np.array([((x + xn) * cr).sum() / (6 * a), ((y + yn) * cr).sum() / (6 * a)])


def test_kornia_warp_follows_pixel_centre_convention():
    rng = np.random.default_rng(1)
    src = rng.random((1, 3, 8, 8), dtype=np.float32)
    quad = outline(8, 8) + np.array([5.5, 3.0])  # pure shift by (+5.5, +3) px
    p = warp_to_quad(torch.from_numpy(src), quad, 32, 32)
    col = np.zeros((32, 32, 3), np.float32)
    col[p.box] = p.color
    s = src[0].transpose(1, 2, 0)
    # dst(x, y) = src(x - 5.5, y - 3): average of columns x-6 and x-5
    expect = 0.5 * (s[:, 0:7] + s[:, 1:8])
    np.testing.assert_allclose(col[3:11, 6:13], expect, atol=1e-5)
    alpha = np.zeros((32, 32), np.float32)
    alpha[p.box] = p.alpha
    assert alpha.sum() == pytest.approx(64.0, abs=1e-3)
    assert alpha[3:11, 6:13].min() == pytest.approx(1.0)
    assert alpha[5, 5] == pytest.approx(0.5) and alpha[5, 13] == pytest.approx(0.5)


def test_sampled_poses_and_labels_match_config():
    cfg = SceneConfig(max_view_angle_deg=55.0, max_roll_deg=20.0)
    r = SceneRenderer(textured_template(), W_M, H_M, cfg, seed=3)
    rng = np.random.default_rng(0)
    obj = marker_object_points(W_M, H_M)
    views, ranges = [], []
    for _ in range(50):
        pose = r.sample_pose(rng)
        a = angles_from_pose(pose["R"], pose["t"])
        q = project_points(obj, pose["R"], pose["t"], pose["intrinsics"])
        assert 0.3 <= a["range_m"] <= 10.0
        assert a["view_angle_deg"] <= 55.0 + 1e-6 and abs(a["roll_deg"]) <= 20.0 + 1e-6
        assert q.min() >= 1.5 and q[:, 0].max() <= 640 - 2.5 and q[:, 1].max() <= 480 - 2.5
        assert np.linalg.norm(np.roll(q, -1, 0) - q, axis=1).min() >= 10.0
        views.append(a["view_angle_deg"])
        ranges.append(a["range_m"])
    assert max(views) > 40 and min(views) < 15  # large angles are well represented
    assert max(ranges) > 4 and min(ranges) < 1.2
    # Rendered labels: corners are the projection of the pose, angles agree with angles_from_pose.
    pose = r.sample_pose(rng)
    img, lab = r.render([pose], rng, intrinsics=pose["intrinsics"])
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    np.testing.assert_allclose(lab["corners_px"], project_points(obj, pose["R"], pose["t"], pose["intrinsics"]))
    for k, v in angles_from_pose(pose["R"], pose["t"]).items():
        assert lab[k] == pytest.approx(v)
    assert lab["fx"] == pytest.approx(pose["intrinsics"][0]) and lab["hfov_deg"] == pytest.approx(62.0)
    assert (lab["width"], lab["height"], lab["cx"], lab["cy"]) == (640, 480, 319.5, 239.5)


@pytest.mark.parametrize("tilt,pan,roll,t", [
    (0.0, 0.0, 0.0, (0.05, -0.03, 1.2)),        # face-on, template magnified 1.5x
    (35.0, -40.0, 17.0, (-0.1, 0.05, 1.6)),     # strong perspective
    (20.0, 25.0, -120.0, (0.3, 0.2, 6.0)),      # far: ~35 px wide, uses a pyramid level
])
def test_marker_lands_on_labelled_quad_subpixel(tilt, pan, roll, t):
    white = np.full((180, 240, 3), 255, np.uint8)
    r = SceneRenderer(white, W_M, H_M, clean_config())
    pose = pose_at(tilt, pan, roll, t)
    intr = r.sample_pose(np.random.default_rng(0))["intrinsics"]
    img, lab = r.render([pose], np.random.default_rng(0), intrinsics=intr, damage=False, distractors=False)
    q = np.asarray(lab["corners_px"])
    area, cen = polygon_area_centroid(q)
    a = coverage(img)
    ys, xs = np.mgrid[0:480, 0:640]
    perimeter = np.linalg.norm(np.roll(q, -1, 0) - q, axis=1).sum()
    edge_offset = (a.sum() - area) / perimeter  # mean outward shift of the edges, px
    assert abs(edge_offset) < 0.05, edge_offset
    cc = np.array([(a * xs).sum(), (a * ys).sum()]) / a.sum()
    assert np.abs(cc - cen).max() < 0.05, (cc, cen)


def test_template_interior_maps_to_marker_metres():
    # Black block over template pixels u in [60, 119], v in [45, 89]: physical u -0.5 .. 119.5.
    tpl = np.full((180, 240, 3), 255, np.uint8)
    tpl[45:90, 60:120] = 0
    r = SceneRenderer(tpl, W_M, H_M, clean_config())
    pose = pose_at(25.0, -30.0, 10.0, (0.02, 0.03, 1.0))
    intr = r.sample_pose(np.random.default_rng(0))["intrinsics"]
    img, _ = r.render([pose], np.random.default_rng(0), intrinsics=intr, damage=False, distractors=False)
    u0, u1, v0, v1 = 59.5, 119.5, 44.5, 89.5
    X = lambda u: ((u + 0.5) / 240 - 0.5) * W_M
    Y = lambda v: ((v + 0.5) / 180 - 0.5) * H_M
    block = np.array([[X(u0), Y(v0), 0], [X(u1), Y(v0), 0], [X(u1), Y(v1), 0], [X(u0), Y(v1), 0]])
    qb = project_points(block, pose["R"], pose["t"], intr)
    area, cen = polygon_area_centroid(qb)
    dark = np.clip(1.0 - img.astype(np.float64).mean(axis=2) / 255.0, 0, 1)
    x0, y0 = np.floor(qb.min(0)).astype(int) - 3
    x1, y1 = np.ceil(qb.max(0)).astype(int) + 4
    d = dark[y0:y1, x0:x1]
    ys, xs = np.mgrid[y0:y1, x0:x1]
    assert d.sum() == pytest.approx(area, rel=0.01)
    cc = np.array([(d * xs).sum(), (d * ys).sum()]) / d.sum()
    assert np.abs(cc - cen).max() < 0.1, (cc, cen)


def test_far_marker_is_antialiased():
    # A 1-px checkerboard seen ~30 px wide must average to grey, not alias into a pattern.
    tpl = ((np.indices((300, 400)).sum(0) % 2) * 255).astype(np.uint8)
    r = SceneRenderer(tpl, W_M, H_M, clean_config())
    intr = r.sample_pose(np.random.default_rng(0))["intrinsics"]
    img, lab = r.render([pose_at(10, 15, 5, (0, 0, 7.0))], np.random.default_rng(0), intrinsics=intr,
                        damage=False, distractors=False)
    q = np.asarray(lab["corners_px"])
    mask = np.zeros((480, 640), np.uint8)
    cv2.fillConvexPoly(mask, np.round(q).astype(np.int32), 1)
    mask = cv2.erode(mask, np.ones((5, 5), np.uint8))
    vals = img[..., 0][mask > 0].astype(float)
    assert vals.size > 200
    assert abs(vals.mean() - 127.5) < 12 and vals.std() < 12


def test_render_index_is_deterministic():
    tpl = textured_template()
    a = SceneRenderer(tpl, W_M, H_M, seed=5)
    b = SceneRenderer(tpl, W_M, H_M, seed=5)
    img1, lab1 = a.render_index(7)
    img2, lab2 = b.render_index(7)
    assert np.array_equal(img1, img2) and lab1 == lab2
    jpeg1, labj = a.render_index_jpeg(7)
    assert labj == lab1 and np.array_equal(cv2.imdecode(np.frombuffer(jpeg1, np.uint8), cv2.IMREAD_COLOR), img1)
    assert b.render_index_jpeg(7)[0] == jpeg1
    img3, lab3 = a.render_index(8)
    assert not np.array_equal(img1, img3) and lab3["corners_px"] != lab1["corners_px"]
    img4, _ = SceneRenderer(tpl, W_M, H_M, seed=6).render_index(7)
    assert not np.array_equal(img1, img4)


def test_absent_scenes_have_no_marker():
    tpl = textured_template()
    r = SceneRenderer(tpl, W_M, H_M, SceneConfig(absent_fraction=1.0), seed=2)
    for i in range(3):
        _, lab = r.render_index(i)
        assert lab["absent"] is True and "corners_px" not in lab and "range_m" not in lab
        assert set(lab) >= {"width", "height", "fx", "fy", "cx", "cy", "hfov_deg"}
    clean = SceneRenderer(tpl, W_M, H_M, clean_config())
    pose = clean.sample_pose(np.random.default_rng(1))
    img_abs, _ = clean.render([pose], np.random.default_rng(1), intrinsics=pose["intrinsics"], absent=True,
                              damage=False)
    img_pre, _ = clean.render([pose], np.random.default_rng(1), intrinsics=pose["intrinsics"], damage=False)
    assert np.all(img_abs == 128) and np.any(img_pre != 128)


def test_face_on_poses():
    r = SceneRenderer(textured_template(), W_M, H_M, SceneConfig(face_on=True, range_m=(0.8, 6.0)), seed=1)
    for i in range(5):
        _, lab = r.render_index(i)
        assert lab["tilt_deg"] == 0.0 and lab["pan_deg"] == 0.0 and lab["roll_deg"] == 0.0
        c = np.mean(lab["corners_px"], axis=0)
        assert abs(c[0] - 319.5) <= 0.05 * 640 + 1 and abs(c[1] - 239.5) <= 0.05 * 480 + 1


def test_damage_options_within_bounds():
    cfg = SceneConfig(jpeg_quality=(70, 75), occlusion_prob=1.0, hfov_deg=(50.0, 80.0))
    r = SceneRenderer(textured_template(), W_M, H_M, cfg, seed=4)
    occluded = []
    for i in range(8):
        _, lab = r.render_index(i)
        assert 70 <= lab["jpeg_quality"] <= 75
        assert 50.0 <= lab["hfov_deg"] <= 80.0
        assert lab["fx"] == pytest.approx(320 / math.tan(math.radians(lab["hfov_deg"]) / 2))
        assert 0.0 <= lab["occluded_frac"] <= 0.25
        occluded.append(lab["occluded_frac"])
    assert sum(o > 0 for o in occluded) >= 5


def test_allow_cut_keeps_half_visible():
    cfg = SceneConfig(allow_cut=True, range_m=(0.5, 2.0))
    r = SceneRenderer(textured_template(), W_M, H_M, cfg, seed=9)
    labs = [r.render_index(i)[1] for i in range(12)]
    assert all(lab["visible_frac"] >= 0.5 for lab in labs)
    assert any(lab["visible_frac"] < 0.999 for lab in labs)


def test_decoy_pose_is_drawn_but_not_labelled():
    tpl = textured_template()
    r = SceneRenderer(tpl, W_M, H_M, clean_config())
    intr = r.sample_pose(np.random.default_rng(0))["intrinsics"]
    real, decoy = pose_at(0, 0, 0, (-0.3, 0, 2.0)), pose_at(0, 0, 0, (0.6, 0, 4.0))
    one, lab1 = r.render([real], np.random.default_rng(0), intrinsics=intr, damage=False)
    two, lab2 = r.render([real, decoy], np.random.default_rng(0), intrinsics=intr, damage=False)
    assert lab1["corners_px"] == lab2["corners_px"]
    qd = project_points(marker_object_points(W_M, H_M), decoy["R"], decoy["t"], intr)
    cx, cy = np.round(qd.mean(0)).astype(int)
    assert np.all(one[cy, cx] == 128) and not np.all(two[cy, cx] == 128)


def test_bad_inputs_raise_clear_errors():
    tpl = textured_template()
    with pytest.raises(InputError, match="range_m"):
        SceneRenderer(tpl, W_M, H_M, SceneConfig(range_m=(0.0, 1.0)))
    with pytest.raises(InputError, match="hfov"):
        SceneRenderer(tpl, W_M, H_M, SceneConfig(hfov_deg=(0.5, 60.0)))
    with pytest.raises(InputError, match="width_m"):
        SceneRenderer(tpl, -1.0, H_M)
    with pytest.raises(InputError, match="too small"):
        SceneRenderer(tpl[:4, :4], W_M, H_M)
    with pytest.raises(InputError, match="cannot place"):  # a 5 m marker never fits at 0.3-0.5 m
        SceneRenderer(tpl, 5.0, 4.0, SceneConfig(range_m=(0.3, 0.5))).sample_pose(np.random.default_rng(0))


def test_photometric_helpers():
    k = motion_kernel(5.0, 0.0)
    assert k.sum() == pytest.approx(1.0, abs=1e-5)
    assert k.shape == (5, 5) and k[2].sum() > 0.95  # a horizontal streak
    img = np.full((16, 16, 3), 100, np.uint8)
    dec, data = jpeg_round_trip(img, 80)
    assert data[:2] == b"\xff\xd8" and np.abs(dec.astype(int) - 100).max() <= 2
    with pytest.raises(ValueError):
        jpeg_round_trip(img, 0)


@pytest.mark.slow  # several seconds of real work: not in the fast tier
def test_a_large_marker_seen_close_never_puts_its_frame_behind_the_camera():
    """A 2.6 x 2.0 m mural at 0.3-10 m, hfov 50, 800x640 (a report of a crash: "a point is behind
    the camera" when its picture frame was drawn): every scene renders."""
    from markerdepth.data_gen.render import SceneConfig, SceneRenderer

    from helpers import default_template

    cfg = SceneConfig(image_size=(800, 640), hfov_deg=(50.0, 50.0), range_m=(0.3, 10.0), frame_prob=1.0,
                      max_view_angle_deg=60.0, distractors=(0, 1))
    ren = SceneRenderer(default_template(), 2.6, 2.0, cfg, seed=0)
    for i in range(40):
        img, lab = ren.render_index(i)
        assert img.shape == (640, 800, 3) and len(lab["corners_px"]) == 4


def _exact_coverage(quad: np.ndarray, w: int, h: int, sub: int = 32) -> np.ndarray:
    """Each pixel's covered share of a convex clockwise (y down) quad, from ``sub x sub`` point samples."""
    o = (np.arange(sub) + 0.5) / sub - 0.5
    ys, xs = np.mgrid[0:h, 0:w]
    px = np.broadcast_to(xs[:, :, None, None] + o[None, None, None, :], (h, w, sub, sub)).reshape(h, w, -1)
    py = np.broadcast_to(ys[:, :, None, None] + o[None, None, :, None], (h, w, sub, sub)).reshape(h, w, -1)
    inside = np.ones(px.shape, bool)
    for k in range(4):
        a, b = quad[k], quad[(k + 1) % 4]
        inside &= (b[0] - a[0]) * (py - a[1]) - (b[1] - a[1]) * (px - a[0]) >= 0
    return inside.mean(-1)


def test_supersampled_warp_integrates_each_pixels_area():
    """``supersample``: each pixel's alpha is the share of its area the quad covers (as a camera's
    pixel integrates its light), within 0.01 at every pixel of a perspective quad at 8x (one bilinear
    sample per pixel: 0.09 off at a corner), and the alpha's total and centroid are the quad's area
    and centroid; the colour of a flat quad is its colour wherever it covers; the labels of a
    supersampled scene are the same."""
    quad = np.array([[10.3, 8.7], [50.6, 12.2], [47.1, 55.4], [6.8, 44.9]])
    p = warp_to_quad(None, quad, 64, 64, color=(0.2, 0.6, 0.9), supersample=8)
    alpha = np.zeros((64, 64), np.float32)
    alpha[p.box] = p.alpha
    exact = _exact_coverage(quad, 64, 64, 64)
    assert np.abs(alpha - exact).max() < 0.01
    one = warp_to_quad(None, quad, 64, 64, color=(0.2, 0.6, 0.9))
    alpha1 = np.zeros((64, 64), np.float32)
    alpha1[one.box] = one.alpha
    assert np.abs(alpha1 - exact).max() > 0.05
    area, centroid = polygon_area_centroid(quad)
    assert alpha.sum() == pytest.approx(area, rel=2e-3)
    ys, xs = np.mgrid[0:64, 0:64]
    np.testing.assert_allclose([(xs * alpha).sum() / alpha.sum(), (ys * alpha).sum() / alpha.sum()], centroid, atol=0.01)
    covered = p.alpha > 0.01
    np.testing.assert_allclose(p.color[covered], np.broadcast_to([0.2, 0.6, 0.9], p.color[covered].shape), atol=1e-4)
    cfg = clean_config(blur_prob=0.0, motion_blur_prob=0.0, noise_sigma=(0.0, 0.0))
    a = SceneRenderer(textured_template(), W_M, H_M, cfg, seed=2).render_index(0)
    b = SceneRenderer(textured_template(), W_M, H_M, SceneConfig(**{**cfg.__dict__, "supersample": 4}), seed=2).render_index(0)
    assert a[1]["corners_px"] == b[1]["corners_px"]
    assert 0 < np.abs(a[0].astype(float) - b[0].astype(float)).mean() < 3.0
    with pytest.raises(InputError, match="supersample"):
        SceneRenderer(textured_template(), W_M, H_M, SceneConfig(supersample=0))
