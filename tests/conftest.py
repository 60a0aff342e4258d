"""Shared fixtures: one tiny model trained by the real pipeline (render -> detect -> fit ->
export), reused by the runtime, CLI and evaluation tests."""
from __future__ import annotations

import pytest

from helpers import default_template


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    """Path of a markerdepth ONNX file trained in ~30 s (hfov 62, 640x480, range 0.5-4 m)."""
    from markerdepth.labels import MarkerSpec
    from markerdepth.training.pipeline import TrainOptions, run_training

    out = tmp_path_factory.mktemp("tiny_run")
    run_training(TrainOptions(template_bgr=default_template(), marker=MarkerSpec("default", 0.40, 0.30),
                                       out_dir=out, hfov_deg=62.0, n_train=150, n_val=50, n_captures=12,
                                       range_m=(0.5, 4.0), max_view_angle_deg=45.0, epochs=25, workers=2, seed=1))
    path = out / "marker.onnx"
    return path


@pytest.fixture(scope="session")
def tiny_report(tiny_model):
    import json

    return json.loads((tiny_model.parent / "report.json").read_text())
