"""Training pieces: focal calibration from captured frames, the physics start, the report."""
import numpy as np
import pytest
import torch

from markerdepth.errors import InputError
from markerdepth.geometry.planar import marker_object_points, project_points, rotation_from_angles
from markerdepth.training.data import CapturedSet, DetectionSet, calibrate_focal
from markerdepth.training.trainer import keep_correction_if_better, predict

from helpers import camera, default_template


def _face_on(n, f, noise=0.0, seed=0, size=(640, 480)):
    rng = np.random.default_rng(seed)
    K = (f, f, (size[0] - 1) / 2, (size[1] - 1) / 2)
    cs, rs = [], []
    for _ in range(n):
        r = rng.uniform(0.6, 6.0)
        t = np.array([rng.uniform(-0.03, 0.03) * r, rng.uniform(-0.03, 0.03) * r, r])
        c = project_points(marker_object_points(0.4, 0.3), np.eye(3), t, K) + rng.normal(0, noise, (4, 2))
        cs.append(c)
        rs.append(np.linalg.norm(t))
    return CapturedSet(np.array(cs), np.array(rs), np.tile(size, (n, 1)), [""] * n, [])


def test_calibrate_focal_recovers_the_camera():
    f_true = camera()[0]
    assert abs(calibrate_focal(_face_on(40, f_true), 0.4, 0.3) / f_true - 1) < 1e-3
    assert abs(calibrate_focal(_face_on(40, f_true, noise=0.3, seed=1), 0.4, 0.3) / f_true - 1) < 0.01


def test_calibrate_focal_needs_three_frames():
    with pytest.raises(InputError, match="at least 3"):
        calibrate_focal(_face_on(2, 500.0), 0.4, 0.3)


def _noisy_set(n, seed, noise=0.3):
    rng = np.random.default_rng(seed)
    K = camera()
    cs, ks, rs = [], [], []
    while len(rs) < n:
        z = np.exp(rng.uniform(np.log(0.5), np.log(5)))
        R = rotation_from_angles(*rng.uniform(-40, 40, 2), rng.uniform(-20, 20))
        t = np.array([rng.uniform(-0.2, 0.2) * z, rng.uniform(-0.15, 0.15) * z, z])
        c = project_points(marker_object_points(0.4, 0.3), R, t, K)
        cs.append(c + rng.normal(0, noise, c.shape))
        ks.append(K)
        rs.append(np.linalg.norm(t))
    return DetectionSet(np.array(cs), np.array(ks), np.array(rs))


def test_untrained_model_is_the_physics():
    from markerdepth.models.regressor import RangeRegressor

    m = RangeRegressor(0.4, 0.3)
    ds = _noisy_set(50, 0, noise=0.0)
    pred = predict(m, ds.corners, ds.intrinsics)
    assert np.allclose(pred["range_m"], ds.range_m, rtol=1e-4)
    assert np.allclose(pred["range_m"], pred["analytic_range_m"], rtol=1e-6)


def test_fit_learns_sigma_and_is_never_worse_than_physics():
    from markerdepth.models.regressor import RangeRegressor
    from markerdepth.training.trainer import FitConfig, calibrate_sigma, fit, sigma_coverage

    torch.manual_seed(0)
    train, val = _noisy_set(400, 1), _noisy_set(150, 2)
    m = RangeRegressor(0.4, 0.3)
    fit(m, train, val, FitConfig(epochs=40, seed=0))
    dec = keep_correction_if_better(m, val)
    assert dec["learned"]["median_rel_err"] <= dec["analytic"]["median_rel_err"] * 1.001 or not dec["correction_kept"]
    final = predict(m, val.corners, val.intrinsics)
    e = np.abs(final["range_m"] - val.range_m) / val.range_m
    assert np.median(e) <= dec["analytic"]["median_rel_err"] * 1.001
    cov = sigma_coverage(m, val)
    # sigma was learned from data: roughly calibrated, not the initial 2 %
    assert 0.45 < cov["within_1_sigma"] < 0.95
    calibrate_sigma(m, val)
    cov = sigma_coverage(m, val)
    assert abs(cov["within_1_sigma"] - 0.683) < 0.02
    assert cov["within_2_sigma"] > 0.85


def test_training_report(tiny_report, tiny_model):
    r = tiny_report
    assert r["data"]["train_detected"] >= 50
    assert r["validation"]["learned"]["median_rel_err"] < 0.02
    assert r["export"]["max_rel_diff"] < 1e-3
    assert (tiny_model.parent / "report.md").read_text().startswith("# Training report")
    assert not list(tiny_model.parent.glob("*.part"))


def test_pipeline_refuses_unknown_camera(tmp_path):
    from helpers import default_template
    from markerdepth.formats.labels import MarkerSpec
    from markerdepth.training.pipeline import TrainOptions, run_training

    with pytest.raises(InputError, match="--hfov"):
        run_training(TrainOptions(default_template(), MarkerSpec("m", 0.4, 0.3), tmp_path))
    assert not (tmp_path / "marker.onnx").exists()


def test_the_default_range_span_gives_every_marker_the_default_markers_image_sizes(monkeypatch, tmp_path):
    """``data_gen.render.default_range_m``: exactly 0.3-10 m for the default marker (0.3 m shorter side) at 62 deg
    and 640 px; scaled by the shorter side times the focal length otherwise (a 1 m poster through a
    19 deg telephoto at 800 px: its 16 px far end is 132 m); ``train`` without ``--range-m`` renders
    that span, with it the span given."""
    from markerdepth.formats.labels import MarkerSpec
    from markerdepth.geometry.camera import intrinsics_from_hfov
    from markerdepth.training import pipeline

    from markerdepth.data_gen.render import default_range_m

    fx = float(intrinsics_from_hfov(62.0, 640, 480)[0])
    assert default_range_m(0.4, 0.3, fx) == (0.3, 10.0)
    assert default_range_m(0.3, 0.8, 2 * fx) == pytest.approx((0.6, 20.0))
    f19 = float(intrinsics_from_hfov(19.0, 800, 640)[0])
    near, far = default_range_m(1.0, 0.88, f19)
    assert 0.88 * f19 / far == pytest.approx(16.0, rel=0.02) and 1.0 * f19 / near == pytest.approx(620, rel=0.05)
    seen = []

    def stop(template, w, h, config, seed):
        seen.append(config.range_m)
        raise RuntimeError("stop: the scenes' span is known")

    monkeypatch.setattr("markerdepth.data_gen.render.probe_config", stop)
    for span, want in ((None, default_range_m(1.0, 0.88, f19)), ((2.0, 30.0), (2.0, 30.0))):
        with pytest.raises(RuntimeError, match="stop"):
            pipeline.run_training(pipeline.TrainOptions(
                template_bgr=default_template(), marker=MarkerSpec("poster", 1.0, 0.88), out_dir=tmp_path / "run",
                hfov_deg=19.0, image_size=(800, 640), range_m=span))
        assert seen[-1] == pytest.approx(want)
