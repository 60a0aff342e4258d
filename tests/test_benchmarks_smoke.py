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
