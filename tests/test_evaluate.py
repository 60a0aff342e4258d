"""evaluate: metrics on arrays, the whole image-mode report on tiny real scenes with a real
exported model, and area-table mode on the thesis' tables."""
import argparse
import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from markerdepth.cli import evaluate as cli_evaluate
from markerdepth.errors import InputError
from markerdepth.analysis.evaluate import binned_errors, failed_method, method_metrics
from markerdepth.geometry.planar import rotation_from_angles
from markerdepth.analysis.report import format_comparison_table

from helpers import H_M, W_M, camera, default_template, warp_scene

SHARED = Path(__file__).resolve().parents[2] / "shared"
TABLES = [SHARED / "data" / "thesis_tables" / f"{n}.csv" for n in ("clock", "scenery", "art_box")]


def _cli(argv):
    parser = argparse.ArgumentParser(prog="markerdepth")
    cli_evaluate.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.func(args)


def test_method_metrics_known_numbers():
    act = np.array([1.0, 2.0, 4.0, 5.0])
    est = np.array([1.1, 1.8, 4.0, np.nan])
    m = method_metrics(est, act, n_present=5, n_detected=4, false_alarms=1, ms_total=8.0)
    assert m["n"] == 3 and m["failed"] == 1 and m["status"] == "ok"
    assert m["median_rel_err"] == pytest.approx(0.1)
    assert m["max_rel_err"] == pytest.approx(0.1)
    assert m["mean_rel_err"] == pytest.approx(0.2 / 3)
    assert m["thesis_accuracy_pct"] == pytest.approx(100 * (1 - 0.2 / 3))
    assert m["mae_m"] == pytest.approx(0.1)
    assert m["bias_rel"] == pytest.approx(0.0)
    assert m["detect_rate"] == pytest.approx(0.8) and m["false_alarms"] == 1
    assert m["ms_per_frame"] == pytest.approx(2.0)
    f = failed_method("no power fit", 5, 4, 1)
    assert f["status"] == "failed" and f["median_rel_err"] is None
    json.dumps(f, allow_nan=False)  # never NaN in the JSON
    table = format_comparison_table({"methods": {"learned": m, "power_fit": f}})
    assert "FAILED: no power fit" in table and "10.00 %" in table


def test_binned_errors_by_range():
    act = np.array([0.5, 0.7, 1.2, 3.0])
    b = binned_errors(act, act, {"x": act * np.array([1.1, 1.0, 0.8, np.nan])}, (0.0, 1.0, 2.0, 4.0))
    assert [(r["lo"], r["n"]) for r in b["rows"]] == [(0.0, 2), (1.0, 1), (2.0, 1)]
    assert b["rows"][0]["median_rel_err"]["x"] == pytest.approx(0.05)
    assert b["rows"][1]["median_rel_err"]["x"] == pytest.approx(0.2)
    assert b["rows"][2]["median_rel_err"]["x"] is None




def _write_set(folder: Path, poses, absent=0, broken=False, face_on=False):
    folder.mkdir(parents=True, exist_ok=True)
    K = camera()
    tpl = default_template()
    lines = []
    for i, (R, t) in enumerate(poses):
        img, corners = warp_scene(tpl, R, t, K, seed=i)
        cv2.imwrite(str(folder / f"s{i}.jpg"), img)
        n = R[:, 2]
        va = float(np.degrees(np.arccos(abs(n @ t) / np.linalg.norm(t))))
        lines.append({"image": f"s{i}.jpg", "range_m": float(np.linalg.norm(t)), "view_angle_deg": va,
                      "corners_px": corners.tolist(), **dict(zip(("fx", "fy", "cx", "cy"), map(float, K)))})
    rng = np.random.default_rng(5)
    for j in range(absent):
        bg = cv2.GaussianBlur((rng.random((480, 640, 3)) * 255).astype(np.uint8), (0, 0), 3)
        cv2.imwrite(str(folder / f"a{j}.jpg"), bg)
        lines.append({"image": f"a{j}.jpg", "absent": True})
    if broken:
        (folder / "broken.jpg").write_bytes(b"not a jpeg")
        lines.append({"image": "broken.jpg", "range_m": 2.0})
    (folder / "labels.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    return folder / "labels.jsonl"


def test_image_mode_end_to_end(tmp_path, tiny_model, capsys):
    pytest.importorskip("matplotlib")
    test_poses = [(rotation_from_angles(a, b, r), np.array([x, y, z])) for a, b, r, x, y, z in [
        (0, 0, 0, 0.0, 0.0, 1.0), (20, -15, 10, 0.1, 0.05, 1.5), (-30, 25, -15, -0.15, 0.0, 1.2),
        (40, 10, 5, 0.05, -0.1, 2.0), (10, -40, 0, 0.0, 0.1, 0.9), (5, 5, 20, 0.2, 0.0, 2.5)]]
    labels = _write_set(tmp_path / "test", test_poses, absent=2, broken=True)
    caps = _write_set(tmp_path / "caps", [(np.eye(3), np.array([0.0, 0.0, z])) for z in (0.7, 1.0, 1.4, 2.0, 2.8, 3.5)])
    out = tmp_path / "report"
    assert _cli(["evaluate", "--model", str(tiny_model), "--labels", str(labels), "--fit-baseline", str(caps),
                 "--hfov", "62", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| method |" in printed
    m = json.loads((out / "metrics.json").read_text())
    d = m["detection"]
    assert (d["n_images"], d["n_present"], d["n_absent"], d["n_unreadable"]) == (9, 6, 2, 1)
    assert d["detected"] >= 5 and d["false_alarms"] == 0 and d["wrong_region"] == 0
    meth = m["methods"]
    assert {"learned", "power_fit", "power_fit_quad", "quadratic", "rational", "formula", "thin_lens",
            "pnp_ippe"} <= set(meth)
    for name, r in meth.items():
        assert r["n"] == d["detected"] or r["status"] == "failed", name
    # the regressor at its physics start and calibrated PnP use the exact camera: sub-percent;
    # the area curves, fitted face-on, are clearly worse on tilted markers
    assert meth["learned"]["median_rel_err"] < 0.01
    assert meth["pnp_ippe"]["median_rel_err"] < 0.01
    assert meth["power_fit"]["max_rel_err"] > 3 * meth["learned"]["max_rel_err"]
    assert m["baseline_fit"]["fits"]["power_fit"]["b"] == pytest.approx(-0.5, abs=0.01)
    assert m["bins"]["range_m"]["rows"] and m["bins"]["view_angle_deg"]["rows"]
    for f in ("report.md", "per_image.csv", "est_vs_actual.png", "rel_err_vs_range.png",
              "rel_err_vs_view_angle.png", "error_hist.png"):
        assert (out / f).stat().st_size > 0, f
    rows = list(csv.DictReader((out / "per_image.csv").open()))
    assert len(rows) == 9
    broken = [r for r in rows if r["image"].endswith("broken.jpg")][0]
    assert broken["error"] and broken["found"] == "0"
    md = (out / "report.md").read_text()
    assert "## Detection (the thesis' table)" in md and "by view angle" in md


@pytest.mark.slow  # several seconds of real work: not in the fast tier
def test_image_mode_without_power_fit_marks_it_failed(tmp_path):
    pytest.importorskip("matplotlib")
    from markerdepth.analysis.evaluate import evaluate_images
    from markerdepth.export.onnx_export import export_physics_model

    # an untrained model file carries no power fit; without --fit-baseline there is none
    tiny_model = export_physics_model(default_template(), "default", W_M, H_M, tmp_path / "m.onnx")
    labels = _write_set(tmp_path / "t", [(np.eye(3), np.array([0.0, 0.0, 1.3]))])
    m = evaluate_images(tiny_model, labels, tmp_path / "r", hfov_deg=62.0)
    assert m["methods"]["power_fit"]["status"] == "failed"
    assert "--fit-baseline" in m["methods"]["power_fit"]["message"]
    assert "FAILED" in (tmp_path / "r" / "report.md").read_text()


def test_labels_without_ranges_are_an_error(tmp_path, tiny_model):
    lab = tmp_path / "labels.jsonl"
    lab.write_text(json.dumps({"image": "x.jpg"}) + "\n")
    with pytest.raises(InputError, match="missing range_m"):
        _cli(["evaluate", "--model", str(tiny_model), "--labels", str(lab), "--out", str(tmp_path / "r")])


@pytest.mark.slow  # several seconds of real work: not in the fast tier
@pytest.mark.skipif(not all(p.is_file() for p in TABLES), reason="shared thesis tables not present")
def test_area_table_mode_area_model_not_worse_than_power_fit(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("matplotlib")
    out = tmp_path / "tables"
    assert _cli(["evaluate", "--tables", *map(str, TABLES), "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["tables"]) == {"clock", "scenery", "art_box"}
    assert m["tables"]["clock"]["power_fit"]["b"] == pytest.approx(-0.1892, rel=0.01)
    assert m["lam"] is None and m["prior_selection"] == "cross-validation"
    tie = 1e-9  # the same fit up to float rounding
    for name, t in m["tables"].items():
        loo = t["loo"]
        assert loo["power_fit"]["n"] == t["n"] and loo["area_model"]["n"] == t["n"]
        # the learned variant, its prior chosen inside every fold, must not be worse than the
        # power fit on the held-out rows (thesis accuracy and mean / median relative error, LOO)
        assert loo["area_model"]["thesis_accuracy_pct"] >= loo["power_fit"]["thesis_accuracy_pct"] - tie, name
        assert loo["area_model"]["mean_rel_err"] <= loo["power_fit"]["mean_rel_err"] + tie, name
        assert loo["area_model"]["median_rel_err"] <= loo["power_fit"]["median_rel_err"] + tie, name
        li = t["loo_interior"]
        assert li["area_model"]["thesis_accuracy_pct"] >= li["power_fit"]["thesis_accuracy_pct"] - tie, name
        pc = t["area_model"]["prior_choice"]
        assert pc["n_candidates"] > 2 and pc["cv_mean_rel_err"] is not None and pc["reason"]
        assert all(r["area_model_prior"] for r in t["rows"])
        assert m["verdict"][name] == {"mean_rel_err": True, "median_rel_err": True}
    assert m["verdict"]["pooled"] == {"mean_rel_err": True, "median_rel_err": True}
    assert (out / "loo_est_vs_actual.png").stat().st_size > 0
    report = (out / "report.md").read_text()
    assert "leave-one-out" in report and "chosen prior" in report and "power fit (no prior)" in report


def test_area_model_recovers_the_pinhole_law():
    pytest.importorskip("torch")
    from markerdepth.models.area_model import describe, fit_area_model, predict_area_model

    area = np.geomspace(5e3, 5e5, 9)
    d = 300.0 * area**-0.5
    model = fit_area_model(area, d)
    p = describe(model)
    assert p["b"] == pytest.approx(-0.5, abs=1e-4) and abs(p["c"]) < 1e-3
    assert predict_area_model(model, [1e4]) == pytest.approx([3.0], rel=1e-4)
    with pytest.raises(ValueError, match="positive"):
        fit_area_model([1e4, -1.0], [1.0, 2.0])


def test_tables_mode_rejects_tiny_tables(tmp_path):
    pytest.importorskip("torch")
    t = tmp_path / "t.csv"
    t.write_text("area_px,distance_m\n1000,2\n500,3\n200,4\n")
    with pytest.raises(InputError, match="at least 4 rows"):
        _cli(["evaluate", "--tables", str(t), "--out", str(tmp_path / "o")])
