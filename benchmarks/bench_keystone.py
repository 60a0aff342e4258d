"""The refiner's perspective (keystone) error against the marker's size in the frame.

Why: at 3 m the fused camera paths of ``trajectory_fusion.py`` leave the truth by up to 0.2 m
over stretches of 50-70 frames, where the corners fit the fused poses *better* than the true
ones: the corners themselves carry a slow error, and at that distance the quad's perspective
is what sets the tilt (a 1 degree tilt of a 0.4 x 0.3 m marker 56 px wide at 3.8 m changes the
difference of its top and bottom widths by about 0.08 px). This script measures that error
directly, without a detector or a sequence in between.

Method: the marker face-on (camera on its axis within +-5 cm, looking at its centre) at each
distance, ``--frames`` renderings each (clutter, noise, JPEG; no blur, no occluder), the refiner
started from the true corners plus Gaussian noise of ``--start-px`` and polished, as the
runtime does for the fit it keeps. For each distance: the mean error of the two keystones
(the top edge's length minus the bottom's, ``tb``; the left edge's minus the right's, ``lr``;
both 0 face-on) with its standard error, the tilt that such a keystone means (``tb``: about the
horizontal axis, ``tb / (w_px h_m / Z)`` radians; ``lr``: about the vertical one), and the
corners' RMS error. A mean keystone error several standard errors from 0 is a bias of the
refiner that no averaging over frames removes.

    python benchmarks/bench_keystone.py [--model RUN/marker.onnx] [--supersample 4] [--refine JSON] [--json OUT]

Without ``--model`` the bundled default marker and ``RefineConfig()`` (the runtime's defaults);
with it, the model file's template and refiner settings; ``--template`` another picture.
"""
from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from _common import default_marker, md_table, num, write_json


def keystones(q: np.ndarray) -> tuple[float, float]:
    """``(top - bottom, left - right)`` edge lengths (px) of a quad ``(4, 2)`` TL, TR, BR, BL."""
    from markerdepth.geometry.planar import edge_lengths

    top, right, bottom, left = edge_lengths(q)
    return float(top - bottom), float(left - right)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", help="take the template and refiner settings from this model file")
    ap.add_argument("--template", help="the marker's picture (default: the bundled default marker)")
    ap.add_argument("--width-m", type=float, default=0.40)
    ap.add_argument("--height-m", type=float, default=0.30)
    ap.add_argument("--hfov", type=float, default=62.0)
    ap.add_argument("--distances", default="1.6:4.0:0.2", metavar="START:STOP:STEP",
                    help="camera distances in metres, inclusive (default 1.6:4.0:0.2)")
    ap.add_argument("--frames", type=int, default=40, help="renderings per distance (default 40)")
    ap.add_argument("--start-px", type=float, default=0.5, help="noise of the start corners (px, default 0.5)")
    ap.add_argument("--supersample", type=int, default=1,
                    help="draw the marker on an s x finer grid, area-averaged (SceneConfig.supersample)")
    ap.add_argument("--refine", metavar="JSON", help="override refiner settings, e.g. "
                    "'{\"level_antialias\": 0.5, \"interp_var\": 0.1667}'")
    ap.add_argument("--seed", type=int, default=916_000_001)
    ap.add_argument("--json", help="also write the table as JSON here")
    args = ap.parse_args()
    try:
        lo, hi, step = (float(v) for v in args.distances.split(":"))
    except ValueError:
        ap.error(f"--distances: expected START:STOP:STEP in metres, got {args.distances!r}")
    if not (0 < lo <= hi and step > 0) or args.frames < 2:
        ap.error("--distances needs 0 < START <= STOP and STEP > 0; --frames at least 2")

    from markerdepth.data_gen.render import SceneConfig, SceneRenderer
    from markerdepth.data_gen.sequences import look_at_poses, render_sequence
    from markerdepth.detect.refine import QuadRefiner, RefineConfig
    from markerdepth.formats.imageio import read_image, to_gray_u8
    from markerdepth.geometry.camera import intrinsics_from_hfov

    if args.model:
        from markerdepth.runtime.ranger import Ranger

        r = Ranger(args.model, hfov_deg=args.hfov)
        if r.learned is None:
            ap.error(f"--model {args.model}: has no learned detector (no refiner settings)")
        tpl, cfg = r.learned.refiner.template, r.info.refine_config
    else:
        tpl, cfg = default_marker()[0], RefineConfig()
    if args.template:
        tpl = read_image(args.template, gray=False)
    if args.refine:
        try:
            over = json.loads(args.refine)
        except json.JSONDecodeError as e:
            ap.error(f"--refine: not JSON ({e})")
        if not isinstance(over, dict):
            ap.error("--refine: expected a JSON object of settings")
        cfg = RefineConfig.from_dict({**cfg.to_dict(), **over}, "--refine")
    refiner = QuadRefiner(tpl, cfg)
    scene = SceneConfig(image_size=(640, 480), distractors=(1, 3), occlusion_prob=0.0, motion_blur_prob=0.0,
                        noise_sigma=(0.0, 3.0), jpeg_quality=(80, 95), supersample=args.supersample)
    intr = intrinsics_from_hfov(args.hfov, 640, 480)
    rng = np.random.default_rng(args.seed)
    rows = []
    for k, z in enumerate(np.arange(lo, hi + 1e-9, step)):
        n = args.frames
        cams = np.stack([rng.uniform(-0.05, 0.05, n), rng.uniform(-0.05, 0.05, n), np.full(n, z)], axis=1)
        ren = SceneRenderer(tpl, args.width_m, args.height_m, scene, seed=args.seed + 7919 * k)
        err, width = [], []
        for img, rec in render_sequence(ren, look_at_poses(cams), intr, np.zeros(n, bool), seed=args.seed + k):
            truth = np.asarray(rec.label["corners_px"], np.float64)
            gray = to_gray_u8(img)
            fit = refiner.refine(gray, truth + rng.normal(0.0, args.start_px, (4, 2)))
            width.append(float(np.linalg.norm(truth[1] - truth[0])))
            if not fit.ok:
                continue
            q = refiner.polish(gray, fit).corners
            err.append([*np.subtract(keystones(q), keystones(truth)), float(np.sqrt(np.mean((q - truth) ** 2)))])
        e = np.asarray(err).reshape(-1, 3)
        m = len(e)
        w_px = float(np.median(width))
        row = {"distance_m": round(float(z), 3), "width_px": round(w_px, 1), "fitted": m, "frames": n}
        if m >= 2:
            se = e[:, :2].std(axis=0, ddof=1) / math.sqrt(m)
            h_px = w_px * args.height_m / args.width_m
            row.update(tb_mean_px=float(e[:, 0].mean()), tb_se_px=float(se[0]), lr_mean_px=float(e[:, 1].mean()),
                       lr_se_px=float(se[1]), tb_sd_px=float(e[:, 0].std(ddof=1)),
                       tb_tilt_deg=math.degrees(e[:, 0].mean() / (w_px * args.height_m / z)),
                       lr_tilt_deg=math.degrees(e[:, 1].mean() / (h_px * args.width_m / z)),
                       corner_rms_px_median=float(np.median(e[:, 2])))
        rows.append(row)
        print(f"  {z:.2f} m: {m}/{n} fitted", file=sys.stderr)

    def pm(r, key):
        return f"{r[key + '_mean_px']:+.3f} +- {r[key + '_se_px']:.3f}" if key + "_mean_px" in r else "-"

    print(md_table(["distance m", "width px", "fitted", "top-bottom keystone px", "tilt deg", "left-right px",
                    "tilt deg", "per-frame sd (tb) px", "corner RMS px"],
                   [[r["distance_m"], r["width_px"], f"{r['fitted']}/{r['frames']}", pm(r, "tb"),
                     num(r.get("tb_tilt_deg"), 2), pm(r, "lr"), num(r.get("lr_tilt_deg"), 2), num(r.get("tb_sd_px"), 3),
                     num(r.get("corner_rms_px_median"), 3)] for r in rows]))
    if args.json:
        write_json(args.json, {"model": args.model, "template": args.template, "supersample": args.supersample,
                               "frames": args.frames, "start_px": args.start_px, "refine": cfg.to_dict(),
                               "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
