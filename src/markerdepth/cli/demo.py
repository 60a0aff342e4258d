"""``markerdepth demo``: the whole job on the bundled default marker, end to end."""
from __future__ import annotations

import argparse
import sys
import time

from . import _args

HELP = """Train, export, range and evaluate on the bundled default marker (a 0.40 m x 0.30 m
landscape picture) with a 62 degree camera:

  1. train the marker (the learned detector, then synthetic scenes through it) -> OUT/model/marker.onnx
  2. render held-out test scenes (range 0.6-6 m, view angle up to 55 deg, roll up to 20 deg,
     clutter, blur, noise, JPEG; some without the marker) and 40 face-on "captures"
  3. range the test scenes with the ONNX model (torch-free runtime) -> OUT/results.jsonl
  4. evaluate every method on the same detections, the power fit fitted the thesis' way on the
     face-on captures -> OUT/report/ (report.md, metrics.json, plots), and print the table.

Takes about 14 minutes on 2 otherwise idle cores with the defaults, most of it the training
(769 s measured alone, round 22; `markerdepth train --help`)."""


def register(sub) -> None:
    p = sub.add_parser("demo", help="train + export + range + compare with the power fit on the default marker",
                       description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="demo_run", help="output folder (default ./demo_run)")
    p.add_argument("--n-train", type=int, default=2000, help="synthetic training scenes (default 2000)")
    p.add_argument("--n-test", type=int, default=200, help="held-out test scenes, about this many with the marker (default 200)")
    p.add_argument("--n-absent", type=int, default=50, help="about this many more without it (default 50)")
    p.add_argument("--seed", type=_args.seed, default=0, help="random seed, 0 or more (default 0)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..analysis.report import format_comparison_table
    from ..apps.demo import HFOV_DEG, MAX_VIEW_ANGLE_DEG, RANGE_M, run_demo
    from ..atomic import check_output_dir
    from ..progress import Progress

    t0 = time.perf_counter()
    out = check_output_dir(args.out)
    res = run_demo(out, n_train=args.n_train, n_test=args.n_test, n_absent=args.n_absent, seed=args.seed,
                   workers=args.workers, progress_factory=Progress,
                   say=lambda msg: print(f"[demo {time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True))
    print()
    d = res.metrics["detection"]
    m = res.training["marker"]
    print(f"markerdepth demo: {d['n_images']} held-out scenes ({d['n_present']} with the marker, {d['n_absent']} "
          f"without), {HFOV_DEG:g} deg camera, {m['width_m']} m picture at {RANGE_M[0]:g}-{RANGE_M[1]:g} m, view angle "
          f"up to {MAX_VIEW_ANGLE_DEG:g} deg")
    print(format_comparison_table(res.metrics))
    print(f"\nReport: {res.report}   total time {time.perf_counter() - t0:.0f} s")
    return 0
