"""The whole job on the bundled default marker, end to end (``markerdepth demo``; needs the
``train`` extra): train, render held-out scenes and face-on captures, range the scenes with
the ONNX model, evaluate every method on the same detections. Library code: it reports
through ``say(message)`` and ``progress_factory(desc, total)`` and prints nothing."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from ..progress import silent

HFOV_DEG = 62.0          # the demo's camera: 640 x 480, 62 deg horizontal angle of view, no distortion
RANGE_M = (0.6, 6.0)     # the held-out scenes and captures
MAX_VIEW_ANGLE_DEG = 55.0
MAX_ROLL_DEG = 20.0
N_CAPTURES = 40          # face-on captures the power fit is fitted on, the thesis' way
SEED_OFFSETS = {"test": 777, "captures": 999}


@dataclass
class DemoResult:
    model: Path            # OUT/model/marker.onnx
    results: Path          # OUT/results.jsonl
    report: Path           # OUT/report/report.md
    training: dict         # the training report
    metrics: dict          # evaluate_images' metrics
    n_images: int
    n_found: int


def default_marker():
    """``(template BGR uint8, MarkerSpec)`` of the bundled default marker."""
    from importlib import resources

    from ..formats.imageio import read_image
    from ..formats.labels import read_marker_json

    assets = resources.files("markerdepth") / "assets"
    return (read_image(Path(str(assets / "default_marker.png")), gray=False),
            read_marker_json(Path(str(assets / "default_marker.json"))))


def run_demo(out: Path, n_train: int = 2000, n_test: int = 200, n_absent: int = 50, seed: int = 0, workers: int = 2,
             progress_factory=silent, say=lambda msg: None) -> DemoResult:
    """Run the four steps into the folder ``out`` (checked by the caller) and return where
    everything went with the metrics. Without the ``train`` extra: ``InputError``."""
    from ..errors import InputError

    try:
        from markerdepth.data_gen.dataset import write_synth_dataset
        from markerdepth.data_gen.render import SceneConfig
        from markerdepth.training.pipeline import TrainOptions, run_training
    except ImportError as e:
        raise InputError(f"the demo trains a model and needs the 'train' extra (pip install 'markerdepth[train]'): "
                         f"{e}") from None

    from ..analysis.evaluate import evaluate_images
    from ..formats.labels import expand_image_inputs
    from ..runtime.ranger import Ranger

    template, marker = default_marker()
    model = out / "model" / "marker.onnx"
    say(f"1/4 training marker {marker.name!r} ({marker.width_m} x {marker.height_m} m), hfov {HFOV_DEG} deg")
    training = run_training(TrainOptions(template_bgr=template, marker=marker, out_dir=out / "model",
                                         hfov_deg=HFOV_DEG, seed=seed, n_train=n_train, workers=workers),
                            progress_factory=progress_factory)
    say(f"    trained in {training['seconds']} s -> {model}")

    say("2/4 rendering held-out test scenes and face-on captures")
    n_all = n_test + n_absent
    view = dict(hfov_deg=(HFOV_DEG, HFOV_DEG), range_m=RANGE_M)
    for name, n, cfg in (("test", n_all, SceneConfig(**view, max_view_angle_deg=MAX_VIEW_ANGLE_DEG,
                                                     max_roll_deg=MAX_ROLL_DEG, absent_fraction=n_absent / max(n_all, 1))),
                         ("captures", N_CAPTURES, SceneConfig(**view, face_on=True, max_view_angle_deg=0.0,
                                                              max_roll_deg=0.0))):
        with progress_factory(f"render {name}", n) as bar:
            write_synth_dataset(out / name, template, marker, n, cfg, seed=seed + SEED_OFFSETS[name],
                                progress=bar.update)

    say("3/4 ranging the test scenes with the ONNX model (torch-free runtime)")
    ranger = Ranger(model, hfov_deg=HFOV_DEG)
    paths = expand_image_inputs([out / "test"])
    n_found = 0
    with open(out / "results.jsonl", "w", encoding="utf-8") as fh:
        for res in ranger.range_many(paths):
            fh.write(json.dumps(res.to_dict(), allow_nan=False) + "\n")
            n_found += res.found
    say(f"    {len(paths)} images, marker found in {n_found} -> {out / 'results.jsonl'}")

    say("4/4 evaluating every method on the same detections")
    metrics = evaluate_images(model, out / "test" / "labels.jsonl", out / "report",
                              fit_baseline=out / "captures" / "labels.jsonl", hfov_deg=HFOV_DEG)
    return DemoResult(model, out / "results.jsonl", out / "report" / "report.md", training, metrics, len(paths),
                      n_found)
