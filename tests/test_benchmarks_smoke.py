"""The benchmark scripts keep running (tiny counts; the numbers themselves are not tested)."""
import json
import subprocess
import sys

import pytest

from helpers import REPO, default_template


@pytest.fixture(scope="module")
def physics_model(tmp_path_factory):
    from markerdepth.export.onnx_export import export_physics_model

    return export_physics_model(default_template(), "default", 0.40, 0.30, tmp_path_factory.mktemp("m") / "m.onnx")


def test_bench_infer_smoke(physics_model, tmp_path):
    out = tmp_path / "r.json"
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / "bench_infer.py"), "--model", str(physics_model),
                        "--frames", "3", "--calls", "20", "--repeats", "1", "--json", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "| `Ranger.range(frame)`" in r.stdout
    data = json.loads(out.read_text())
    assert data and isinstance(data, dict)


def test_bench_detector_smoke(tiny_learned_model, tmp_path):
    """Both detectors on a few frames, each timed twice; the JSON has every field the README
    quotes."""
    out = tmp_path / "d.json"
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / "bench_detector.py"), "--model",
                        str(tiny_learned_model), "--frames", "4", "--absent", "2", "--repeat", "2", "--json", str(out),
                        "--proposer", '{"region_level_match": false}', "--refine", '{"fine_iters": 5}'],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    data = json.loads(out.read_text())
    assert data["repeat"] == 2 and set(data["detectors"]) == {"learned", "classical"}
    assert data["overrides"]["proposer"] == '{"region_level_match": false}'
    for v in data["detectors"].values():
        assert v["n"] == 4 and v["n_absent"] == 2
        assert v["ms"]["median"] <= v["ms_first_pass"]["median"] + 1e-9
        assert {"by_side", "by_view_angle", "corner_rms_px", "range_error", "false_alarms"} <= set(v)
