"""The benchmark scripts keep running (tiny counts; the numbers themselves are not tested)."""
import json
import subprocess
import sys

import pytest

from helpers import REPO, default_template


def _bench(script: str, *args, timeout: int = 300) -> subprocess.CompletedProcess:
    """``benchmarks/<script> args...`` run in a fresh interpreter, its output captured as text."""
    return subprocess.run([sys.executable, str(REPO / "benchmarks" / script), *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def physics_model(tmp_path_factory):
    from markerdepth.export.onnx_export import export_physics_model

    return export_physics_model(default_template(), "default", 0.40, 0.30, tmp_path_factory.mktemp("m") / "m.onnx")


@pytest.mark.slow  # several seconds of real work: not in the fast tier
def test_bench_infer_smoke(physics_model, tmp_path):
    out = tmp_path / "r.json"
    r = _bench("bench_infer.py", "--model", str(physics_model), "--frames", "3", "--calls", "20", "--repeats", "1",
               "--json", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "| `Ranger.range(frame)`" in r.stdout
    data = json.loads(out.read_text())
    assert data and isinstance(data, dict)


def test_bench_detector_smoke(tiny_learned_model, tmp_path):
    """Both detectors on a few frames, each timed twice; the JSON has every field the README
    quotes."""
    out = tmp_path / "d.json"
    r = _bench("bench_detector.py", "--model", str(tiny_learned_model), "--frames", "4", "--absent", "2",
               "--repeat", "2", "--json", str(out), "--proposer", '{"region_level_match": false}', "--refine",
               '{"fine_iters": 5}', timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    data = json.loads(out.read_text())
    assert data["repeat"] == 2 and set(data["detectors"]) == {"learned", "classical"}
    assert data["overrides"]["proposer"] == '{"region_level_match": false}'
    for v in data["detectors"].values():
        assert v["n"] == 4 and v["n_absent"] == 2
        assert v["ms"]["median"] <= v["ms_first_pass"]["median"] + 1e-9
        assert {"by_side", "by_view_angle", "corner_rms_px", "range_error", "false_alarms"} <= set(v)


def test_bench_false_alarms_smoke(tiny_learned_model, tmp_path):
    """Hard absent scenes (the marker's own pieces, shuffled tiles, mirrored copies, colour-matched
    photos) and present ones through the runtime; the JSON counts every scene once."""
    out = tmp_path / "fa.json"
    r = _bench("bench_false_alarms.py", "--model", str(tiny_learned_model), "--absent", "12", "--chunk", "5",
               "--present", "3", "--json", str(out), timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    data = json.loads(out.read_text())
    assert sum(n for n, _ in data["by_kind"].values()) == 12
    assert len(data["false_alarms"]) == sum(a for _, a in data["by_kind"].values())
    assert "| all | 12 |" in r.stdout


def test_bench_precision_smoke(tiny_learned_model, tmp_path):
    """fp32 / fp16 / int8 rebuilt from the run's checkpoint, on the same frames; the re-exported
    fp32 file ranges exactly as the original."""
    out = tmp_path / "p.json"
    r = _bench("bench_precision.py", "--run", str(tiny_learned_model.parent), "--frames", "3", "--absent", "2",
               "--json", str(out), timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    data = json.loads(out.read_text())
    assert set(data["precisions"]) == {"fp32", "fp16", "int8"} and data["fp32_identical_to_original"] == 3


def test_bench_polish_smoke(tiny_learned_model, tmp_path):
    """Both variants on a few frames; the JSON has the fields the README quotes."""
    out = tmp_path / "p.json"
    r = _bench("bench_polish.py", "--model", str(tiny_learned_model), "--frames", "3", "--json", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    data = json.loads(out.read_text())
    assert set(data["variants"]) == {"polish (default)", "no polish"}
    for v in data["variants"].values():
        assert {"ms", "found", "corner_rms_px_median", "ratio_median"} <= set(v)


def test_bench_breakdown_smoke(tiny_learned_model, tmp_path):
    """A few frames with and without the marker: every part is reported, the parts and the rest
    add up to the whole path's mean, and the proposer ran at least once a frame."""
    out = tmp_path / "b.json"
    r = _bench("bench_breakdown.py", "--model", str(tiny_learned_model), "--frames", "3", "--absent", "2", "--json",
               str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    data = json.loads(out.read_text())
    for key in ("present", "absent"):
        parts = data[key]["parts"]
        assert set(parts) == {"proposer", "patch network", "refine", "screen", "polish", "keypoints near",
                              "range model", "rest"}
        assert parts["proposer"]["calls_per_frame"] >= 1.0
        total = sum(p["mean_ms"] for p in parts.values())
        assert total == pytest.approx(data[key]["whole_ms"]["mean"], rel=1e-6)


def test_bench_keystone_smoke(tmp_path):
    """Two distances, three frames each, the bundled marker and the runtime's refiner settings:
    every row has its keystone means, standard errors and tilts, and the table is printed."""
    out = tmp_path / "k.json"
    r = _bench("bench_keystone.py", "--distances", "2.0:2.4:0.4", "--frames", "3", "--json", str(out), "--refine",
               '{"level_antialias": 0.5}')
    assert r.returncode == 0, r.stderr[-2000:]
    assert "| distance m | width px |" in r.stdout
    data = json.loads(out.read_text())
    assert data["refine"]["level_antialias"] == 0.5
    assert [row["distance_m"] for row in data["rows"]] == [2.0, 2.4]
    for row in data["rows"]:
        assert row["fitted"] >= 2
        assert {"tb_mean_px", "tb_se_px", "lr_mean_px", "tb_tilt_deg", "corner_rms_px_median"} <= set(row)
        assert abs(row["tb_mean_px"]) < 2.0 and row["corner_rms_px_median"] < 1.0  # sub-pixel fits of a clean face-on marker


def test_bench_keystone_refuses_bad_distances():
    r = _bench("bench_keystone.py", "--distances", "3:2:0.1", timeout=120)
    assert r.returncode == 2 and "--distances" in r.stderr


def test_bench_gn_iteration_smoke(tmp_path):
    """One Gauss-Newton iteration's per-pixel work as NumPy + OpenCV and as an ONNX graph: both
    give the same normal equations (to float32 rounding), and the JSON has both times."""
    out = tmp_path / "gn.json"
    r = _bench("bench_gn_iteration.py", "--calls", "3", "--json", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    cases = json.loads(out.read_text())["cases"]
    assert [c["pixels"] for c in cases] == [600, 2000]
    for c in cases:
        assert c["max_rel_diff_normal_equations"] < 1e-5
        assert c["tukey_clamped_share"] > 0  # the agreement covers the weights' clamp too
        assert c["numpy_us"] > 0 and c["ort_us"] > 0


def test_ab_code_versions_smoke(tiny_learned_model, tmp_path):
    """Two copies of the runtime code (here: this checkout's own, so they must agree frame by
    frame) alternated on the same frames; the JSON has both versions' times."""
    out = tmp_path / "ab.json"
    r = _bench("ab_code_versions.py", "--old-src", str(REPO / "src" / "markerdepth"), "--model",
               str(tiny_learned_model), "--frames", "3", "--absent", "2", "--passes", "1", "--json", str(out),
               timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    data = json.loads(out.read_text())
    for name in ("with the marker", "without it"):
        res = data[name]
        assert res["found_mismatches"] == 0 and res["max_corner_diff_px"] == 0.0
        assert res["old_ms"]["median"] > 0 and res["new_ms"]["median"] > 0
    bad = _bench("ab_code_versions.py", "--old-src", str(tmp_path), "--model", str(tiny_learned_model))
    assert bad.returncode != 0 and "not a markerdepth source folder" in bad.stderr


@pytest.mark.slow  # several seconds of real work: not in the fast tier
def test_bench_tracking_smoke(tiny_learned_model, tmp_path):
    """One short sequence, the three hints: every mode ranged every frame, the frame-by-frame
    mode is its own time baseline, and an unknown sequence name is refused by name."""
    out = tmp_path / "t.json"
    r = _bench("bench_tracking.py", "--model", str(tiny_learned_model), "--frames", "4", "--only", "circle 1.5 m",
               "--json", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    data = json.loads(out.read_text())
    seq = data["sequences"]["circle 1.5 m"]
    assert set(seq) == {"frame by frame", "last corners", "constant velocity"}
    assert all(m["frames"] == 4 and 0 <= m["wrong"] <= m["found"] <= 4 for m in seq.values())
    assert seq["frame by frame"]["ratio_to_frame_by_frame"] == pytest.approx(1.0)
    bad = _bench("bench_tracking.py", "--model", str(tiny_learned_model), "--only", "spiral", timeout=120)
    assert bad.returncode == 2 and "spiral" in bad.stderr


def test_real_photo_markers_maps_its_truth_along_with_each_variant():
    """``real_photo_markers.variants``: the truth corners follow the photo when it is scaled and
    turned to portrait (a dot drawn at each corner lands where the mapped corner says, within
    the scaling's half pixel); the grey and JPEG copies keep them."""
    import numpy as np

    sys.path.insert(0, str(REPO / "benchmarks"))
    import real_photo_markers as rpm

    img = np.zeros((64, 80, 3), np.uint8)
    truth = np.array([[10.0, 8.0], [70.0, 12.0], [60.0, 50.0], [14.0, 44.0]])
    for x, y in truth.astype(int):
        img[y - 1:y + 2, x - 1:x + 2] = 255  # 3 x 3 dots: they survive the 0.35 scaling
    seen = set()
    for name, im, t in rpm.variants(img, truth):
        seen.add(name)
        g = im if im.ndim == 2 else im[..., 0]
        for x, y in t:
            xi, yi = int(round(x)), int(round(y))
            assert g[max(yi - 1, 0):yi + 2, max(xi - 1, 0):xi + 2].max() > 40, (name, x, y)
    assert seen == {"as shot", "x0.7", "x0.5", "x0.35", "portrait", "grey", "jpeg40"}
    assert rpm.outline(4, 3).tolist() == [[-0.5, -0.5], [3.5, -0.5], [3.5, 2.5], [-0.5, 2.5]]
