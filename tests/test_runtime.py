"""The torch-free runtime: real ONNX model, real detector, real numbers; torch is blocked."""
import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from helpers import camera, default_template, random_pose, warp_scene
from markerdepth.runtime.ranger import Ranger

BLOCK_TORCH = textwrap.dedent("""
    import sys
    class _Block:
        def find_spec(self, name, path=None, target=None):
            if name.split('.')[0] in ('torch', 'kornia', 'onnx', 'tqdm', 'matplotlib'):
                raise ImportError(f'{name} is blocked in this test')
            return None
    sys.meta_path.insert(0, _Block())
""")


def test_runtime_never_imports_torch(tiny_model, tmp_path):
    """Range real scenes in a process where importing torch/kornia/onnx fails."""
    import cv2

    rng = np.random.default_rng(21)
    truths = []
    for i in range(4):
        R, t = random_pose(rng, 0.6, 2.5, 35)
        img, _ = warp_scene(default_template(), R, t, camera(), seed=i)
        cv2.imwrite(str(tmp_path / f"s{i}.jpg"), img)
        truths.append(float(np.linalg.norm(t)))
    code = BLOCK_TORCH + textwrap.dedent(f"""
        import json, markerdepth
        from markerdepth import Ranger
        from markerdepth.cli import main
        r = Ranger({str(tiny_model)!r}, hfov_deg=62)
        res = [r.range({str(tmp_path)!r} + f'/s{{i}}.jpg').to_dict() for i in range(4)]
        bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'kornia', 'onnx')]
        print(json.dumps({{"res": res, "bad": bad}}))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout.strip().splitlines()[-1])
    assert data["bad"] == []
    for res, truth in zip(data["res"], truths):
        assert res["found"]
        assert abs(res["range_m"] - truth) / truth < 0.03
        assert res["range_sigma_m"] > 0
        assert len(res["corners_px"]) == 4 and 0 <= res["score"] <= 1


def test_result_fields_and_accuracy(tiny_model):
    from markerdepth.runtime.ranger import Ranger

    r = Ranger(tiny_model, hfov_deg=62)
    rng = np.random.default_rng(4)
    errs = []
    for i in range(6):
        R, t = random_pose(rng, 0.6, 2.0, 30)
        img, truth = warp_scene(default_template(), R, t, camera(), seed=10 + i)
        res = r.range(img, name=f"s{i}")
        assert res["found"]
        errs.append(abs(res["range_m"] - np.linalg.norm(t)) / np.linalg.norm(t))
        assert abs(res["depth_m"] - t[2]) / t[2] < 0.05
        assert np.allclose(np.linalg.norm(res["position_m"]), res["range_m"], rtol=1e-4)
        assert np.abs(np.asarray(res["corners_px"]) - truth).max() < 2.0
    assert np.median(errs) < 0.01


def test_not_found_gives_nulls(tiny_model):
    from markerdepth.runtime.ranger import Ranger

    r = Ranger(tiny_model, hfov_deg=62)
    res = r.range(np.full((480, 640), 90, np.uint8), name="blank")
    assert res["found"] is False
    for k in ("range_m", "depth_m", "view_angle_deg", "tilt_deg", "pan_deg", "range_sigma_m", "corners_px"):
        assert res[k] is None


def test_range_many_reports_bad_files_and_goes_on(tiny_model, tmp_path):
    import cv2

    from markerdepth.runtime.ranger import Ranger

    rng = np.random.default_rng(8)
    R, t = random_pose(rng, 0.8, 1.5, 20)
    img, _ = warp_scene(default_template(), R, t, camera(), seed=3)
    good = tmp_path / "good.jpg"
    cv2.imwrite(str(good), img)
    trunc = tmp_path / "truncated.jpg"
    trunc.write_bytes(good.read_bytes()[:200])
    text = tmp_path / "notes.jpg"
    text.write_text("not an image")
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    res = list(Ranger(tiny_model, hfov_deg=62).range_many([trunc, text, good, empty]))
    assert [bool(x.get("error")) for x in res] == [True, True, False, True]
    assert res[2]["found"]
    assert "empty" in res[3]["error"] and str(empty) in res[3]["error"]


def test_model_camera_and_scaled_frames(tiny_model):
    """Without --hfov the model's own camera is used; a half-size frame scales it."""
    import cv2

    from markerdepth.runtime.ranger import Ranger

    r = Ranger(tiny_model)
    assert np.allclose(r.intrinsics(640, 480), camera())
    assert np.allclose(r.intrinsics(320, 240)[:2], camera()[:2] / 2)
    rng = np.random.default_rng(2)
    R, t = random_pose(rng, 0.6, 0.9, 15)
    img, _ = warp_scene(default_template(), R, t, camera(), seed=5)
    small = cv2.resize(img, (320, 240), interpolation=cv2.INTER_AREA)
    res = r.range(small)
    assert res["found"]
    assert abs(res["range_m"] - np.linalg.norm(t)) / np.linalg.norm(t) < 0.03


def test_bad_hfov_is_refused(tiny_model):
    from markerdepth.errors import InputError
    from markerdepth.runtime.ranger import Ranger

    for bad in (0.5, 180, float("nan")):
        with pytest.raises(InputError, match="hfov"):
            Ranger(tiny_model, hfov_deg=bad)


def test_torch_agrees_with_onnx_on_the_trained_model(tiny_model):
    """The exported graph reproduces the torch model on detector-like inputs."""
    from markerdepth.export.onnx_export import random_valid_inputs
    from markerdepth.runtime.ranger import Ranger

    r = Ranger(tiny_model)
    c, k = random_valid_inputs(32, 0.40, 0.30, seed=9)
    out = r.regress(c, k)
    assert out["range_m"].shape == (32,) and out["position_m"].shape == (32, 3) and out["rotation"].shape == (32, 3, 3)
    assert np.all(out["range_sigma_m"] > 0)
    from markerdepth.geometry.planar import pose_ippe

    ref = np.array([np.linalg.norm(pose_ippe(ci, ki, 0.40, 0.30)[1]) for ci, ki in zip(c, k)])
    # the learned correction is bounded and small on clean corners
    assert np.median(np.abs(out["range_m"] / ref - 1)) < 0.01


def test_export_checks_large_markers_from_poses_in_front_of_the_camera(tmp_path):
    """The export's check inputs (``random_valid_inputs``) for markers of 1-20 m: every corner in
    front of the camera and in view-like positions, and a 2.6 x 2.0 m mural's range model
    exports (it had crashed `train` with "a point is behind the camera" after the detector's
    networks were trained). The default marker's draws are unchanged: their span is its own."""
    from markerdepth.export.onnx_export import build_metadata, export_onnx, random_valid_inputs
    from markerdepth.geometry.planar import pose_ippe
    from markerdepth.models.regressor import RangeRegressor

    for w, h in ((1.0, 0.88), (2.6, 2.0), (20.0, 15.0)):
        c, k = random_valid_inputs(64, w, h, image_size=(800, 640), hfov_deg=50.0, seed=2)
        assert c.shape == (64, 4, 2) and np.isfinite(c).all()
        for ci, ki in zip(c[:8], k[:8]):
            R, t = pose_ippe(ci.astype(np.float64), ki.astype(np.float64), w, h)
            assert t[2] > 0
    # the default marker's draws are the former sampler's, bit for bit (its span is the default's own)
    import math

    from markerdepth.geometry.camera import intrinsics_from_hfov
    from markerdepth.geometry.planar import marker_object_points, project_points, rotation_from_angles

    old_rng, K, old = np.random.default_rng(2), intrinsics_from_hfov(62.0, 640, 480), []
    while len(old) < 64:  # the sampler as it was before round 28
        r = math.exp(old_rng.uniform(math.log(0.3), math.log(10)))
        R = rotation_from_angles(*old_rng.uniform(-50, 50, 2), old_rng.uniform(-180, 180))
        t = np.array([old_rng.uniform(-0.3, 0.3) * r, old_rng.uniform(-0.2, 0.2) * r, r])
        q = project_points(marker_object_points(0.40, 0.30), R, t, K)
        if np.linalg.norm(q[0] - q[1]) >= 6:
            old.append(q)
    c, _ = random_valid_inputs(64, 0.40, 0.30, seed=2)
    assert np.array_equal(c, np.asarray(old, np.float32))
    model = RangeRegressor(2.6, 2.0)
    from markerdepth.detect.classical import DetectorConfig
    from markerdepth.geometry.camera import intrinsics_from_hfov

    camera = {"mode": "hfov", "hfov_deg": 50.0, "image_size": [800, 640],
              "intrinsics": [float(v) for v in intrinsics_from_hfov(50.0, 800, 640)]}
    meta = build_metadata(default_template(), {"name": "mural", "width_m": 2.6, "height_m": 2.0}, camera,
                          DetectorConfig().to_dict())
    report = export_onnx(model, meta, tmp_path / "mural.onnx")
    assert (tmp_path / "mural.onnx").is_file() and report["max_rel_diff"] < 1e-2


def test_threads_bound_opencv_and_blas(tiny_model):
    """``threads=1`` bounds OpenCV's pool and the OpenBLAS NumPy loaded (read back from the
    library itself), not only ONNX Runtime's."""
    import cv2
    from markerdepth.runtime.threads import _blas_libraries, blas_thread_counts

    r = Ranger(tiny_model, hfov_deg=62, threads=1)
    assert r.thread_pools["opencv"] == 1 and cv2.getNumThreads() == 1
    blas = [p for p in _blas_libraries() if "openblas" in p.name.lower()]
    assert blas, "NumPy's wheels ship OpenBLAS: it should have been found"
    assert all(r.thread_pools[p.name] == 1 for p in blas if p.name in r.thread_pools)
    assert any(p.name in r.thread_pools for p in blas)
    counts = blas_thread_counts()  # read back from each library
    assert counts and all(v == 1 for v in counts.values() if v is not None)


def test_ranger_builds_the_keypoint_index_only_when_needed(tiny_learned_model):
    r = Ranger(tiny_learned_model, hfov_deg=62)
    assert r.detector._features is None  # not built at construction: the learned detector seldom needs it
    assert len(r.detector.t_pts) >= 20 and r.detector._features is not None


def test_rigid_shape_residual_tells_views_from_squashed_fits():
    from markerdepth.geometry.planar import marker_object_points, project_points, rigid_shape_residual, rotation_from_angles

    K = camera()
    rng = np.random.default_rng(3)
    for _ in range(20):  # true views: the residual is the corner noise
        R, t = random_pose(rng, 0.6, 4.0, 50)
        c = project_points(marker_object_points(0.4, 0.3), R, t, K) + rng.normal(0, 0.2, (4, 2))
        assert rigid_shape_residual(c, K, 0.4, 0.3) < 0.5
    # the 4:3 marker squashed to 4:1.3 without the perspective a 64-degree tilt would give at 0.9 m
    squashed = np.array([[220, 200], [420, 200], [420, 265], [220, 265]], np.float64)
    assert rigid_shape_residual(squashed, K, 0.4, 0.3) > 0.03 * 65
    R = rotation_from_angles(64, 0, 0)
    tilted = project_points(marker_object_points(0.4, 0.3), R, np.array([0.0, 0.0, 0.9]), K)
    assert rigid_shape_residual(tilted, K, 0.4, 0.3) < 1e-3


def test_focal_from_rectangle_view_recovers_the_camera_of_a_view():
    """Ground truth: the focal length of 200 exact views (300-3000 px, tilts to 60 deg, non-square
    pixels) within 1e-9; None for a face-on view (every focal length fits it); shapes refused."""
    from markerdepth.errors import InputError
    from markerdepth.geometry.planar import (focal_from_rectangle_view, marker_object_points, project_points,
                                             rotation_from_angles)

    rng = np.random.default_rng(0)
    for _ in range(200):
        f = rng.uniform(300, 3000)
        R = rotation_from_angles(*rng.uniform(-60, 60, 2), rng.uniform(-180, 180))
        t = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), 1.0]) * rng.uniform(1, 5)
        c = project_points(marker_object_points(0.4, 0.3), R, t, (f, 1.01 * f, 320, 240))
        assert focal_from_rectangle_view(c, 0.4, 0.3, 320, 240, 1.01) == pytest.approx(f, rel=1e-9)
    face_on = project_points(marker_object_points(0.4, 0.3), np.eye(3), np.array([0.1, 0.0, 2.0]), (500, 500, 320, 240))
    assert focal_from_rectangle_view(face_on, 0.4, 0.3, 320, 240) is None
    with pytest.raises(InputError, match=r"got shape \(3, 2\)"):
        focal_from_rectangle_view(face_on[:3], 0.4, 0.3, 320, 240)


def test_a_view_refused_for_a_wrong_angle_of_view_names_the_right_one(tiny_model):
    """A true view through a 14 deg telephoto, judged with the 62 deg a user guessed, is refused
    by the shape test, and the reason names the angle of view that would explain it (a real
    photo's miss: 17-19 deg told 50); with that angle the quad passes. A quad no camera
    explains (a squashed rectangle) gets no such hint."""
    from markerdepth.geometry.camera import focal_from_hfov
    from markerdepth.geometry.planar import marker_object_points, project_points, rotation_from_angles

    f = focal_from_hfov(14.0, 640)
    quad = project_points(marker_object_points(0.4, 0.3), rotation_from_angles(35, 25, 10), np.array([0.2, 0.1, 6.0]),
                          (f, f, 319.5, 239.5))
    why = Ranger(tiny_model, hfov_deg=62).shape_problem(quad, (640, 480))
    assert "not a view of the marker" in why and "about 14 deg horizontal angle of view would explain it, not this 62" in why
    assert Ranger(tiny_model, hfov_deg=14).shape_problem(quad, (640, 480)) == ""
    squashed = np.array([[220, 200], [420, 200], [420, 265], [220, 265]], np.float64)
    assert "angle of view" not in Ranger(tiny_model, hfov_deg=62).shape_problem(squashed, (640, 480))
    nan_quad = quad.copy()
    nan_quad[2] = np.nan  # no pose at all: refused, without a hint (and without an error)
    assert "not a view of the marker" in Ranger(tiny_model, hfov_deg=62).shape_problem(nan_quad, (640, 480))


def test_a_found_quad_that_is_no_view_of_the_marker_is_refused(tiny_model):
    """The runtime's last gate (``Ranger.detect``, so ``range`` and ``evaluate`` agree): a detection
    whose quad no pose of the marker explains (here a squashed rectangle) is not found, with the
    reason; a true view passes; ``check_shape=False`` (calibration) lets it through."""
    from markerdepth.detect import Detection
    from markerdepth.geometry.planar import marker_object_points, project_points, rotation_from_angles

    r = Ranger(tiny_model, hfov_deg=62, detector="classical")
    img = np.full((480, 640, 3), 128, np.uint8)
    squashed = np.array([[220, 200], [420, 200], [420, 265], [220, 265]], np.float64)
    r._detect_classical = lambda image: Detection(True, squashed, score=0.9)
    res = r.range(img)
    assert res["found"] is False and "not a view of the marker" in res["reason"]
    det = r.detect(img)  # Ranger.detect refuses it too (what `evaluate` counts is what `infer` returns)
    assert not det.found and "not a view of the marker" in det.reason
    true = project_points(marker_object_points(0.4, 0.3), rotation_from_angles(30, 10, 5), np.array([0.1, 0.0, 1.5]),
                          r.intrinsics(640, 480))
    r._detect_classical = lambda image: Detection(True, true, score=0.9)
    res = r.range(img)
    assert res["found"] is True and abs(res["range_m"] - float(np.linalg.norm([0.1, 0.0, 1.5]))) < 0.02
    r.check_shape = False  # calibrate --captures: the camera is what is being measured
    r._detect_classical = lambda image: Detection(True, squashed, score=0.9)
    assert r.detect(img).found


def test_the_learned_detector_applies_the_rangers_shape_check(tiny_learned_model):
    """The same rigid-pose test gates the learned detector's candidates (so a refused fit lets the
    next way be tried) and the Ranger's result: ``Ranger.shape_problem``, '' for a true view, the
    reason for a squashed quad."""
    from markerdepth.geometry.planar import marker_object_points, project_points, rotation_from_angles

    r = Ranger(tiny_learned_model, hfov_deg=62)
    assert r.learned.shape_check == r.shape_problem
    w_m, h_m = r.marker.width_m, r.marker.height_m
    true = project_points(marker_object_points(w_m, h_m), rotation_from_angles(30, 10, 5), np.array([0.1, 0.0, 1.5]),
                          r.intrinsics(640, 480))
    assert r.shape_problem(true, (640, 480)) == ""
    squashed = np.array([[220, 200], [420, 200], [420, 265], [220, 265]], np.float64)
    assert "not a view of the marker" in r.shape_problem(squashed, (640, 480))


def test_range_result_is_typed_and_its_dict_is_the_results_line(tiny_model):
    """``Ranger.range`` returns a ``RangeResult``: typed fields, ``to_dict()`` the results
    file's line (the conventions' fields in their order; ``ms``/``reason``/``error`` only when
    set), and read access as that dict for older callers."""
    from markerdepth.runtime.ranger import NUMERIC_FIELDS, RangeResult, empty_result

    rng = np.random.default_rng(5)
    R, t = random_pose(rng, 0.8, 1.5, 20)
    img, _ = warp_scene(default_template(), R, t, camera(), seed=3)
    r = Ranger(tiny_model, hfov_deg=62)
    res = r.range(img, name="a.jpg")
    assert isinstance(res, RangeResult) and res.found and res.image == "a.jpg"
    d = res.to_dict()
    assert list(d) == ["image", "found", *NUMERIC_FIELDS, "corner_sigma_px", "corners_px", "score", "position_m",
                       "rotation", "ms"]
    assert res.range_m == d["range_m"] == res["range_m"] and abs(res.range_m - np.linalg.norm(t)) < 0.05 * res.range_m
    json.dumps(d, allow_nan=False)
    miss = r.range(np.full((480, 640, 3), 128, np.uint8), name="grey.jpg")
    assert not miss.found and miss.range_m is None and miss.get("reason")
    assert list(miss.to_dict())[:9] == ["image", "found", *NUMERIC_FIELDS, "corners_px"]
    bad = empty_result("x.jpg", error="cannot read").to_dict()
    assert bad["error"] == "cannot read" and "reason" not in bad and "ms" not in bad


def test_polished_corners_that_are_not_pinned_down_are_refused(tiny_learned_model):
    """The corners returned meet the fit's own sigma gate: a polish whose covariance grew past it
    (false alarms on small quads at 4-12 px sigma) refuses the detection, naming it; the same frame
    with the polish as it is is found."""
    from dataclasses import replace

    from markerdepth.geometry.planar import rotation_from_angles

    r = Ranger(tiny_learned_model, hfov_deg=62)
    img, _ = warp_scene(default_template(), rotation_from_angles(15, 10, 5), np.array([0.05, 0.0, 1.2]),
                        r.intrinsics(640, 480), seed=4)
    assert r.detect(img).found
    polish = r.learned.refiner.polish

    def loose(gray, res, lens=None):
        out = polish(gray, res, lens)
        return replace(out, corner_cov=out.corner_cov * 1e4) if out.corner_cov is not None else out

    r.learned.refiner.polish = loose
    det = r.detect(img)
    assert not det.found and "polished: corners not pinned down" in det.reason
