"""``markerdepth evaluate``: the learned model against the thesis' baselines, one report."""
from __future__ import annotations

import argparse

from ..errors import InputError
from ._camera import add_camera_args, camera_from_args

HELP = """\
Image mode: detect the marker once in every labelled image, range the SAME detections with
every method the inputs allow (learned ONNX model, the thesis' power fit and other curves,
its pinhole formula, the GFV thin-lens estimate, calibrated PnP) and write into REPORT:
  metrics.json      all numbers (schema: docs/evaluate.md)
  report.md         comparison table, errors by range and view angle, detection table
  per_image.csv     every image, every method
  *.png             estimated vs actual, relative error vs range / view angle, histogram
Lines of labels.jsonl marked "absent": true count false alarms.
The power fit comes from --fit-baseline (face-on captures with range_m, and corners_px or
images) or else from the fit stored in the model at training time.

Area-table mode (--tables): leave-one-out comparison of the power fit and the area-only
learned model on captured area tables (needs torch). The area model's prior (strength,
exponent centre, residual weighting; the power fit itself is a candidate) is chosen by
cross-validation inside every fold; --lam fixes the former pinhole prior instead.

examples:
  markerdepth evaluate --model run/marker.onnx --labels test/labels.jsonl \\
      --fit-baseline captures/labels.jsonl --hfov 62 --out report
  markerdepth evaluate --tables shared/data/thesis_tables/*.csv --out report_tables
"""


def register(sub) -> None:
    p = sub.add_parser("evaluate", help="compare the model with the power-fit baseline and classical estimates",
                       description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", help="RUN/marker.onnx")
    p.add_argument("--labels", help="TEST/labels.jsonl with range_m per image (and view_angle_deg, corners_px if known)")
    p.add_argument("--fit-baseline", metavar="CAPTURES", help="labels.jsonl of face-on captures to fit the curves on")
    add_camera_args(p, "horizontal angle of view of the test camera (no distortion)")
    p.add_argument("--area", default="box", choices=("box", "quad"),
                   help="area for the curves: the thesis' box (default) or the true quad")
    p.add_argument("--tables", nargs="+", metavar="TABLE.csv", help="area-table mode: captured area tables")
    p.add_argument("--lam", type=float, default=None,
                   help="area-table mode: fix the area model's pinhole prior at this strength "
                        "(default: the prior is chosen by cross-validation)")
    p.add_argument("--out", required=True, metavar="REPORT", help="output folder")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..analysis import report
    from ..atomic import check_output_dir

    from pathlib import Path

    # the report's files (est_vs_actual.png, ...) must not land among the labelled images
    check_output_dir(args.out, input_dirs=[Path(f).parent for f in (args.labels, args.fit_baseline) if f])

    if args.tables:
        if args.model or args.labels:
            raise InputError("--tables (area-table mode) cannot be combined with --model/--labels")
        from ..analysis.evaluate_tables import evaluate_tables

        metrics = evaluate_tables(args.tables, args.out, args.lam)
        for name, t in metrics["tables"].items():
            pc = t["area_model"].get("prior_choice")
            if pc is not None:
                cv = "—" if pc["cv_mean_rel_err"] is None else f"{100 * pc['cv_mean_rel_err']:.2f} %"
                print(f"{name}: area model prior {pc['prior']['name']} (CV mean rel. err {cv}; {pc['reason']})")
    else:
        if not args.model or not args.labels:
            raise InputError("give --model RUN/marker.onnx and --labels TEST/labels.jsonl (or --tables CSV...)")
        if args.hfov is not None:
            from ..geometry.camera import check_hfov

            check_hfov(args.hfov)
        from ..analysis.evaluate import evaluate_images
        from ..progress import Progress

        metrics = evaluate_images(args.model, args.labels, args.out, fit_baseline=args.fit_baseline,
                                  hfov_deg=args.hfov, camera=camera_from_args(args), area=args.area,
                                  progress_factory=Progress)
        d = metrics["detection"]
        print(f"detected {d['detected']}/{d['n_present']} marker images, "
              f"{d['false_alarms']} false alarm(s) in {d['n_absent']} without; "
              f"{d['n_unreadable']} unreadable")
    print(report.format_comparison_table(metrics))
    print(f"report written to {args.out}/report.md")
    return 0
