"""Baselines: the thesis' curves (global least squares, intervals), formula, thin lens, PnP."""
import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest

from markerdepth.analysis.baselines import (CurveFit, FitError, fit_curve, fit_power, fit_quadratic, fit_rational,
                                   formula_range, formula_range_fov, marker_area, pnp_range, thin_lens_range)
from markerdepth.geometry.camera import intrinsics_from_hfov
from markerdepth.cli import baseline as cli_baseline
from markerdepth.errors import InputError
from markerdepth.geometry.planar import marker_object_points, project_points, rotation_from_angles

SHARED = Path(__file__).resolve().parents[2] / "shared"
CLOCK = SHARED / "data" / "thesis_tables" / "clock.csv"
needs_clock = pytest.mark.skipif(not CLOCK.is_file(), reason="shared thesis tables not present")


def _cli(argv):
    parser = argparse.ArgumentParser(prog="markerdepth")
    cli_baseline.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.func(args)


@needs_clock
def test_clock_table_reproduces_thesis_power_fit(capsys):
    assert _cli(["baseline", "fit", str(CLOCK), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == ["curve", "a", "b", "c", "ci95", "n", "rmse", "unit"]
    assert out["curve"] == "power" and out["unit"] == "ft" and out["n"] == 9
    assert out["b"] == pytest.approx(-0.1892, rel=0.01)
    assert out["c"] == pytest.approx(-6.169, rel=0.01)
    for k in "abc":
        lo, hi = out["ci95"][k]
        assert lo < out[k] < hi
    # The minimum is the global least-squares one: no exponent on a fine grid (with the
    # best (a, c) for each) reaches a lower SSR.
    from markerdepth.formats.labels import read_area_table

    t = read_area_table(CLOCK)
    x, y = np.array(t.area_px), np.array(t.distance)
    ssr = np.sum((out["a"] * x ** out["b"] + out["c"] - y) ** 2)
    assert ssr == pytest.approx(9 * out["rmse"] ** 2, rel=1e-9)
    for b in np.linspace(-3, 3, 6001):
        if abs(b) < 1e-9:
            continue
        X = np.stack([x**b, np.ones_like(x)], 1)
        coef, *_ = np.linalg.lstsq(X, y, rcond=None)
        assert np.sum((X @ coef - y) ** 2) >= ssr * (1 - 1e-9)


def test_power_fit_recovers_known_curve_and_intervals_cover_truth():
    rng = np.random.default_rng(0)
    x = np.geomspace(2e3, 5e5, 25)
    a, b, c = 950.0, -0.47, -0.8
    exact = fit_power(x, a * x**b + c)
    assert exact.converged
    assert [exact.params[k] for k in "abc"] == pytest.approx([a, b, c], rel=1e-6)
    covered = 0
    for _ in range(40):
        noisy = fit_power(x, a * x**b + c + rng.normal(0, 0.05, x.size))
        covered += noisy.ci95["b"][0] <= b <= noisy.ci95["b"][1]
    assert covered >= 34  # 95 % intervals: ~38 of 40 expected


def test_quadratic_and_rational_recover_known_curves():
    x = np.geomspace(5e3, 4e5, 12)
    q = fit_quadratic(x, 2e-11 * x**2 - 3e-5 * x + 12.0)
    assert [q.params[k] for k in ("p1", "p2", "p3")] == pytest.approx([2e-11, -3e-5, 12.0], rel=1e-6)
    p = [0.5, 3e5, 2e9, 4e4, 1e8]  # poles at negative areas only
    y = (p[0] * x**2 + p[1] * x + p[2]) / (x**2 + p[3] * x + p[4])
    r = fit_rational(x, y)
    assert r.converged and r.rmse < 1e-6
    assert r.predict([1e4, 1e5]) == pytest.approx((p[0] * np.array([1e4, 1e5]) ** 2 + p[1] * np.array([1e4, 1e5])
                                                   + p[2]) / (np.array([1e4, 1e5]) ** 2 + p[3] * np.array([1e4, 1e5]) + p[4]),
                                                  rel=1e-4)


def test_bad_tables_give_clear_errors():
    with pytest.raises(FitError, match="at least 3 rows"):
        fit_power([1e4, 2e4], [3.0, 2.0])
    with pytest.raises(FitError, match="at least 5 rows"):
        fit_rational([1e4, 2e4, 3e4, 4e4], [4.0, 3.0, 2.0, 1.0])
    with pytest.raises(InputError, match="positive"):
        fit_power([1e4, -2e4, 3e4], [3.0, 2.0, 1.0])
    with pytest.raises(InputError, match="distance"):
        fit_power([1e4, 2e4, 3e4], [3.0, 0.0, 1.0])
    with pytest.raises(FitError, match="all areas are equal"):
        fit_power([1e4, 1e4, 1e4, 1e4], [3.0, 2.0, 1.0, 2.0])
    with pytest.raises(InputError, match="--curve"):
        fit_curve("cubic", [1, 2, 3], [1, 2, 3])
    failed = CurveFit("power", {"a": 1.0, "b": -0.5, "c": 0.0}, {}, 3, 1.0, False, "m", "did not converge")
    with pytest.raises(FitError, match="did not converge"):
        failed.predict([1e4])


def test_bad_unit_column_is_an_error(tmp_path):
    t = tmp_path / "t.csv"
    t.write_text("area_px,distance_yd\n1000,2\n500,3\n200,4\n")
    with pytest.raises(InputError, match="not one of"):
        _cli(["baseline", "fit", str(t)])


def test_fit_json_round_trip_and_predict_cli(tmp_path, capsys):
    x = np.geomspace(1e4, 3e5, 8)
    fit = fit_power(x, 400.0 * x**-0.5 + 0.1, "m")
    f = tmp_path / "fit.json"
    f.write_text(json.dumps(fit.to_json()))
    back = CurveFit.from_json(json.loads(f.read_text()))
    assert back.predict(x) == pytest.approx(fit.predict(x), rel=1e-12)
    table = tmp_path / "areas.csv"
    table.write_text("area_px,note\n40000,a\n90000,b\n")
    assert _cli(["baseline", "predict", "--coeffs", str(f), "10000", "--table", str(table), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["area_px"] == [1e4, 4e4, 9e4]
    assert out["distance"] == pytest.approx([4.1, 2.1, 400 / 300 + 0.1], rel=1e-6)


def _face_on_corners(ranges, K, w=0.4, h=0.3):
    return np.stack([project_points(marker_object_points(w, h), np.eye(3), np.array([0.0, 0.0, z]), K)
                     for z in ranges])


def test_labels_jsonl_fit_on_face_on_captures_is_the_pinhole_law(tmp_path, capsys):
    K = intrinsics_from_hfov(62.0, 640, 480)
    ranges = np.geomspace(0.6, 6.0, 10)
    C = _face_on_corners(ranges, K)
    lines = [json.dumps({"image": f"c{i}.jpg", "range_m": float(r), "corners_px": C[i].tolist()})
             for i, r in enumerate(ranges)] + [json.dumps({"image": "none.jpg", "absent": True})]
    lab = tmp_path / "labels.jsonl"
    lab.write_text("\n".join(lines) + "\n")
    assert _cli(["baseline", "fit", str(lab), "--json", "--area", "quad"]) == 0
    out = json.loads(capsys.readouterr().out)
    # area = fx^2 W H / z^2  =>  z = sqrt(W H) fx * area^-1/2
    assert out["unit"] == "m" and out["n"] == 10
    assert out["b"] == pytest.approx(-0.5, abs=1e-4)
    assert out["a"] == pytest.approx(K[0] * math.sqrt(0.4 * 0.3), rel=1e-3)
    assert abs(out["c"]) < 1e-3
    lab.write_text(json.dumps({"image": "x.jpg", "range_m": 1.0}) + "\n")
    with pytest.raises(InputError, match="no corners_px"):
        _cli(["baseline", "fit", str(lab)])
    lab.write_text(json.dumps({"image": "x.jpg", "corners_px": C[0].tolist()}) + "\n")
    with pytest.raises(InputError, match="missing range_m"):
        _cli(["baseline", "fit", str(lab)])


def test_box_area_is_biased_by_roll_quad_area_is_not():
    K = intrinsics_from_hfov(62.0, 640, 480)
    c0 = project_points(marker_object_points(0.4, 0.3), np.eye(3), np.array([0, 0, 2.0]), K)
    c1 = project_points(marker_object_points(0.4, 0.3), rotation_from_angles(0, 0, 20), np.array([0, 0, 2.0]), K)
    assert marker_area(c1, "quad") == pytest.approx(marker_area(c0, "quad"), rel=1e-9)
    assert marker_area(c1, "box") < 0.95 * marker_area(c0, "box")
    with pytest.raises(InputError, match="--area"):
        marker_area(c0, "circle")


def test_formula_forms_agree_and_are_exact_face_on():
    K = intrinsics_from_hfov(62.0, 640, 480)
    z = np.array([0.8, 2.0, 5.0])
    C = _face_on_corners(z, K)
    d = formula_range(C, K, 0.4, 0.3)
    assert d == pytest.approx(z, rel=1e-9)  # face-on at the axis: depth = range
    vfov = math.degrees(2 * math.atan(240.0 / K[1]))
    d2 = formula_range_fov(C[:, 1, 0] - C[:, 0, 0], C[:, 3, 1] - C[:, 0, 1], 0.4, 0.3, 640, 480, 62.0, vfov)
    assert d2 == pytest.approx(d, rel=1e-9)
    # a wrong angle of view (the thesis' x1.10) scales the answer
    d3 = formula_range_fov(C[:, 1, 0] - C[:, 0, 0], C[:, 3, 1] - C[:, 0, 1], 0.4, 0.3, 640, 480, 62.0 * 1.1, vfov * 1.1)
    assert np.all(d3 < 0.95 * d)


def test_thin_lens_is_pinhole_plus_focal_length():
    K = intrinsics_from_hfov(62.0, 640, 480)
    z = np.array([0.8, 3.0])
    C = _face_on_corners(z, K)
    pitch = 2e-6
    v = thin_lens_range(C, K, 0.4, 0.3, pixel_pitch_m=pitch)
    assert v == pytest.approx(z + K[0] * pitch, rel=1e-6)
    assert thin_lens_range(C, K, 0.4, 0.3, edge="right", pixel_pitch_m=pitch) == pytest.approx(v, rel=1e-6)
    with pytest.raises(InputError, match="pixel pitch"):
        thin_lens_range(C, K, 0.4, 0.3, pixel_pitch_m=0.0)


def test_pnp_reference_recovers_range_of_tilted_marker():
    K = intrinsics_from_hfov(62.0, 640, 480)
    R = rotation_from_angles(25.0, -30.0, 10.0)
    t = np.array([0.3, -0.1, 2.5])
    c = project_points(marker_object_points(0.4, 0.3), R, t, K)
    out = pnp_range(c[None], K, 0.4, 0.3)
    assert out["range_m"][0] == pytest.approx(np.linalg.norm(t), rel=1e-6)
    assert out["view_angle_deg"][0] > 30.0
    # the formula ignores the tilt: clearly biased here
    assert abs(formula_range(c[None], K, 0.4, 0.3)[0] / np.linalg.norm(t) - 1) > 0.05
