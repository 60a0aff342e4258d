"""``markerdepth demo``: the whole job on the bundled default marker, end to end."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

HELP = """Train, export, range and evaluate on the bundled default marker (a 0.40 m x 0.30 m
landscape picture) with a 62 degree camera:

  1. train the marker (the learned detector, then synthetic scenes through it) -> OUT/model/marker.onnx
  2. render held-out test scenes (range 0.6-6 m, view angle up to 55 deg, roll up to 20 deg,
     clutter, blur, noise, JPEG; some without the marker) and 40 face-on "captures"
  3. range the test scenes with the ONNX model (torch-free runtime) -> OUT/results.jsonl
  4. evaluate every method on the same detections, the power fit fitted the thesis' way on the
     face-on captures -> OUT/report/ (report.md, metrics.json, plots), and print the table.

Takes about 9 minutes on 2 otherwise idle cores with the defaults (the learned detector's
networks are trained too; 14 minutes measured with the test suite beside it)."""


def register(sub) -> None:
    p = sub.add_parser("demo", help="train + export + range + compare with the power fit on the default marker",
                       description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="demo_run", help="output folder (default ./demo_run)")
    p.add_argument("--n-train", type=int, default=2000, help="synthetic training scenes (default 2000)")
    p.add_argument("--n-test", type=int, default=200, help="held-out test scenes, about this many with the marker (default 200)")
    p.add_argument("--n-absent", type=int, default=50, help="about this many more without it (default 50)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    p.set_defaults(func=run)


def run(args) -> int:
    from importlib import resources

    from ..errors import InputError
    from ..imageio import read_image
    from ..labels import read_marker_json
    from ..progress import Progress

    try:
        from markerdepth.data_gen.dataset import write_synth_dataset
        from markerdepth.data_gen.render import SceneConfig
        from markerdepth.training.pipeline import TrainOptions, run_training
    except ImportError as e:
        raise InputError(f"the demo trains a model and needs the 'train' extra (pip install 'markerdepth[train]'): {e}") from None
    from ..evaluate import evaluate_images
    from ..labels import expand_image_inputs
    from ..report import format_comparison_table
    from ..runtime import Ranger

    t0 = time.perf_counter()
    from ..atomic import check_output_dir

    out = check_output_dir(args.out)
    assets = resources.files("markerdepth") / "assets"
    template = read_image(Path(str(assets / "default_marker.png")), gray=False)
    marker = read_marker_json(Path(str(assets / "default_marker.json")))
    hfov = 62.0
    say = lambda msg: print(f"[demo {time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    say(f"1/4 training marker {marker.name!r} ({marker.width_m} x {marker.height_m} m), hfov {hfov} deg")
    report = run_training(TrainOptions(template_bgr=template, marker=marker, out_dir=out / "model", hfov_deg=hfov,
                                       seed=args.seed, n_train=args.n_train, workers=args.workers),
                          progress_factory=Progress)
    say(f"    trained in {report['seconds']} s -> {out / 'model' / 'marker.onnx'}")

    say("2/4 rendering held-out test scenes and face-on captures")
    n_all = args.n_test + args.n_absent
    test_cfg = SceneConfig(hfov_deg=(hfov, hfov), range_m=(0.6, 6.0), max_view_angle_deg=55.0, max_roll_deg=20.0,
                           absent_fraction=args.n_absent / max(n_all, 1))
    bar = Progress("render test", n_all)
    write_synth_dataset(out / "test", template, marker, n_all, test_cfg, seed=args.seed + 777, progress=bar.update)
    bar.close()
    cap_cfg = SceneConfig(hfov_deg=(hfov, hfov), range_m=(0.6, 6.0), face_on=True, max_view_angle_deg=0.0,
                          max_roll_deg=0.0)
    bar = Progress("render captures", 40)
    write_synth_dataset(out / "captures", template, marker, 40, cap_cfg, seed=args.seed + 999, progress=bar.update)
    bar.close()

    say("3/4 ranging the test scenes with the ONNX model (torch-free runtime)")
    ranger = Ranger(out / "model" / "marker.onnx", hfov_deg=hfov)
    paths = expand_image_inputs([out / "test"])
    n_found = 0
    with open(out / "results.jsonl", "w", encoding="utf-8") as fh:
        for res in ranger.range_many(paths):
            fh.write(json.dumps(res.to_dict(), allow_nan=False) + "\n")
            n_found += res.found
    say(f"    {len(paths)} images, marker found in {n_found} -> {out / 'results.jsonl'}")

    say("4/4 evaluating every method on the same detections")
    metrics = evaluate_images(out / "model" / "marker.onnx", out / "test" / "labels.jsonl", out / "report",
                              fit_baseline=out / "captures" / "labels.jsonl", hfov_deg=hfov)
    print()
    d = metrics["detection"]
    print(f"markerdepth demo: {d['n_images']} held-out scenes ({d['n_present']} with the marker, {d['n_absent']} "
          f"without), 62 deg camera, {marker.width_m} m picture at 0.6-6 m, view angle up to 55 deg")
    print(format_comparison_table(metrics))
    print(f"\nReport: {out / 'report' / 'report.md'}   total time {time.perf_counter() - t0:.0f} s")
    return 0
