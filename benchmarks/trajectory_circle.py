"""Issue 5 must-show, end to end: a 300-frame circular camera path with 5 % corrupted frames
(the real marker hidden, a smaller copy elsewhere), rendered by the scene renderer, ranged by
a real model through ``markerdepth track``; RMS error of the gated and smoothed trajectory
against the truth, share of corrupted frames rejected, share of good frames lost.

    python benchmarks/trajectory_circle.py --model RUN/marker.onnx [--frames 300] [--out DIR]

Without --model a physics-start model (untrained regressor, needs torch) is exported.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--radius", type=float, default=0.5)
    ap.add_argument("--depth", type=float, default=1.5, help="distance of the circle's centre from the marker")
    ap.add_argument("--corrupt", type=float, default=0.05)
    ap.add_argument("--smooth", default="poly")
    ap.add_argument("--rotation-window", type=int, default=3, help="track --rotation-window (default 3; 0: per-frame rotations)")
    ap.add_argument("--sigma-floor", type=float, default=0.003, help="track --sigma-floor (default 0.003)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="/tmp/markerdepth_bench_circle")
    args = ap.parse_args()

    from markerdepth.geometry.camera import intrinsics_from_hfov
    from markerdepth.cli import main as cli
    from markerdepth.data_gen.render import SceneConfig, SceneRenderer
    from markerdepth.data_gen.sequences import circle_path, corrupt_mask, look_at_poses, render_sequence, write_sequence

    out = Path(args.out)
    tpl = cv2.imread(str(REPO / "src/markerdepth/assets/default_marker.png"), cv2.IMREAD_COLOR)
    model = args.model
    if model is None:
        from markerdepth.export.onnx_export import export_physics_model

        model = str(export_physics_model(tpl, "default", 0.40, 0.30, out / "physics.onnx"))
    cfg = SceneConfig(image_size=(640, 480), distractors=(1, 3), occlusion_prob=0.0, motion_blur_prob=0.1,
                      noise_sigma=(0.0, 3.0), jpeg_quality=(80, 95))
    ren = SceneRenderer(tpl, 0.40, 0.30, cfg, seed=args.seed)
    intr = intrinsics_from_hfov(62.0, 640, 480)
    truth = circle_path(args.frames, args.radius, (0.0, 0.0, args.depth))
    bad = corrupt_mask(args.frames, args.corrupt, np.random.default_rng(args.seed))
    t0 = time.perf_counter()
    folder = write_sequence(out / "seq", render_sequence(ren, look_at_poses(truth), intr, bad, seed=args.seed))
    t_render = time.perf_counter() - t0
    t0 = time.perf_counter()
    rc = cli(["track", "--model", model, "--hfov", "62", str(folder), "--out", str(out / "track"),
              "--sigma-floor", str(args.sigma_floor),
              "--smooth", args.smooth, "--rotation-window", str(args.rotation_window)])
    t_track = time.perf_counter() - t0
    if rc:
        return rc
    rows = list(csv.DictReader((out / "track" / "trajectory.csv").open()))
    f = lambda r, k: float(r[k]) if r[k] else np.nan  # noqa: E731
    raw = np.array([[f(r, k) for k in ("x_m", "y_m", "z_m")] for r in rows])
    sm = np.array([[f(r, k) for k in ("xs_m", "ys_m", "zs_m")] for r in rows])
    found = np.array([r["found"] == "1" for r in rows])
    inl = np.array([r["inlier"] == "1" for r in rows])
    err_s = np.linalg.norm(sm - truth, axis=1)
    err_r = np.linalg.norm(raw - truth, axis=1)
    summ = json.loads((out / "track" / "summary.json").read_text())
    res = {
        "frames": args.frames, "radius_m": args.radius, "depth_m": args.depth, "corrupted": int(bad.sum()),
        "model": model, "smooth": args.smooth, "rotation_window": args.rotation_window, "sigma_floor": args.sigma_floor,
        "found_good": float(found[~bad].mean()), "found_corrupted": int(found[bad].sum()),
        "corrupted_rejected_or_missed": float((~inl[bad]).mean()),
        "good_lost": float((~inl[~bad]).mean()),
        "good_lost_by_gate": float((found & ~inl)[~bad].mean()),
        "raw_rms_good_over_radius": float(np.sqrt(np.nanmean(err_r[~bad & found] ** 2)) / args.radius),
        "smoothed_rms_over_radius": float(np.sqrt(np.nanmean(err_s ** 2)) / args.radius),
        "smoothed_defined": int(np.isfinite(err_s).sum()),
        "gate": summ["gate"]["chosen_gate_sigma"], "rates": summ["gate"]["rejection_rate_by_gate"],
        "smoothing": summ["smoothing"].get("orders"), "r2_total": summ["smoothing"].get("r2_total"),
        "seconds_render": round(t_render, 1), "seconds_track": round(t_track, 1),
        "ms_per_frame_track": round(1000 * t_track / args.frames, 1),
    }
    print(json.dumps(res, indent=2))
    (out / "result.json").write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
