"""Shared fixtures: one tiny model trained by the real pipeline (render -> detect -> fit ->
export), reused by the runtime, CLI and evaluation tests.

Tiers: a test that uses a trained model (these fixtures, directly or through another fixture)
is marked ``slow`` here, as are the tests marked so by hand (several seconds of real work
each). ``pytest -m "not slow"`` is the fast tier (under a minute on 2 cores, every module
covered); ``pytest`` runs everything (README, ``.ci/run``)."""
from __future__ import annotations

import pytest

from helpers import default_template

TRAINED_FIXTURES = {"tiny_model", "tiny_learned_model", "tiny_report"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if TRAINED_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    """Path of a markerdepth ONNX file trained in ~30 s (hfov 62, 640x480, range 0.5-4 m) with
    the classical detector only (no proposer network)."""
    from markerdepth.formats.labels import MarkerSpec
    from markerdepth.training.pipeline import TrainOptions, run_training

    out = tmp_path_factory.mktemp("tiny_run")
    run_training(TrainOptions(template_bgr=default_template(), marker=MarkerSpec("default", 0.40, 0.30),
                                       out_dir=out, hfov_deg=62.0, n_train=150, n_val=50, n_captures=12,
                                       range_m=(0.5, 4.0), max_view_angle_deg=45.0, epochs=25, workers=2, seed=1,
                                       proposer=False))
    path = out / "marker.onnx"
    return path


@pytest.fixture(scope="session")
def tiny_learned_model(tmp_path_factory):
    """Path of a model with the learned detector, every stage trained for real but briefly
    (~1-2 min: 900 proposer scenes, 4 epochs, 200 patch steps; near markers, 0.6-2 m)."""
    from markerdepth.formats.labels import MarkerSpec
    from markerdepth.training.pipeline import TrainOptions, run_training
    from markerdepth.training.detector_nets import ProposerOptions

    out = tmp_path_factory.mktemp("tiny_learned_run")
    run_training(TrainOptions(template_bgr=default_template(), marker=MarkerSpec("default", 0.40, 0.30),
                              out_dir=out, hfov_deg=62.0, n_train=150, n_val=40, n_captures=8,
                              range_m=(0.6, 2.0), max_view_angle_deg=30.0, epochs=20, workers=2, seed=2,
                              proposer_options=ProposerOptions(n_train=900, n_val=60, epochs=4, patch_steps=200,
                                                               max_roll_deg=20.0)))
    return out / "marker.onnx"


@pytest.fixture(scope="session")
def tiny_report(tiny_model):
    import json

    return json.loads((tiny_model.parent / "report.json").read_text())
