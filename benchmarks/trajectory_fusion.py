"""Issue 14's table: camera trajectories with and without temporal pose fusion, beside the
physical bound, on rendered sequences at 1.5, 2 and 3 m and radii 0.3-0.8 m (and the
object-moving mode).

Each sequence (300 frames, 5 % decoy frames: the real marker hidden and a smaller copy
elsewhere) is rendered by the scene renderer, ranged once by ``markerdepth track`` with its
defaults (the row "default"), and its ``frames.jsonl`` replayed through
``markerdepth.apps.tracking.track_path`` for the other settings (the same per-frame measurements).

Columns: decoys rejected (or missed), good frames lost, per-frame position error of the kept
good frames (median / p90, mm) before fusion (each frame's own pose) and after, the Cramer-Rao
bound of each (one frame's four corners / the fusion window's corners, for the measured corner
noise), the smoothed path's RMS over the radius, the unsmoothed path's (``raw_rms_over_radius``) and its
slow part (``slow_rms_over_radius``: the RMS of the 31-frame running mean of the error, what no
smoother of that span removes), and the 1-sigma coverage of the fused sigmas.

    python benchmarks/trajectory_fusion.py --model RUN/marker.onnx [--frames 300] [--out DIR]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
CAMERA_SETS = [(1.5, 0.3), (1.5, 0.5), (1.5, 0.8), (2.0, 0.3), (2.0, 0.5), (2.0, 0.8), (3.0, 0.3), (3.0, 0.5),
               (3.0, 0.8)]
OBJECT_SETS = [(1.5, 0.3), (2.5, 0.5)]  # (depth of the path's centre, radius) in the camera frame
SLOW_SPAN = 31  # frames: the slow error is the running mean of the position error over this span


def load_log(frames_jsonl: Path, cam):
    from markerdepth.apps.tracking import FrameLog

    log, raw = FrameLog(), []
    for line in frames_jsonl.read_text().splitlines():
        r = json.loads(line)
        if r.get("found") and r.get("rotation") is not None:
            c = np.asarray(r["corners_px"], float)
            log.add(r["frame"], cam.undistort_points(c), r.get("corner_sigma_px"), r["rotation"], r["position_m"])
            raw.append(c)
        else:
            log.add(r["frame"], status=r.get("error") or "marker not found")
            raw.append(np.full((4, 2), np.nan))
    return log, np.asarray(raw)


def slow_rms(err, keep, span: int = SLOW_SPAN) -> float:
    """RMS of the ``span``-frame running mean of the position errors ``err (N, 3)`` over the
    ``keep`` frames: the slow part of the error, which no smoother of that span removes."""
    e = np.where(keep[:, None], err, np.nan)
    n, h = len(e), span // 2
    lp = np.array([np.nanmean(e[max(0, i - h):i + h + 1], axis=0) if keep[max(0, i - h):i + h + 1].any()
                   else np.full(3, np.nan) for i in range(n)])
    return float(np.sqrt(np.nanmean(np.sum(lp ** 2, axis=1))))


def evaluate(tr, truth, bad, radius):
    p = tr.trajectory.raw
    inl = tr.trajectory.gate.inlier
    sm = tr.trajectory.smoothed
    good = ~bad
    e = np.linalg.norm(p - truth, axis=1)
    keep = inl & good
    es = np.linalg.norm(sm - truth, axis=1)
    out = {"decoys_rejected": float((~inl[bad]).mean()) if bad.any() else None,
           "good_lost": float((~inl[good]).mean()),
           "pos_med_mm": float(np.median(e[keep]) * 1000), "pos_p90_mm": float(np.percentile(e[keep], 90) * 1000),
           "smoothed_rms_over_radius": float(np.sqrt(np.nanmean(es[good] ** 2)) / radius) if np.isfinite(es).any()
           else None,
           "gate": tr.trajectory.gate.chosen_gate, "gate_ok": tr.trajectory.gate.gate_ok,
           "raw_rms_over_radius": float(np.sqrt(np.mean(np.sum((p - truth)[keep] ** 2, axis=1))) / radius),
           "slow_rms_over_radius": slow_rms(p - truth, keep) / radius}
    s = tr.sigma_m
    if np.isfinite(s[keep]).any():
        z = np.abs(p[keep] - truth[keep]) / s[keep]
        out["coverage_1sigma"] = float(np.mean(z < 1.0))
        out["coverage_2sigma"] = float(np.mean(z < 2.0))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--corrupt", type=float, default=0.05)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--quick", action="store_true", help="one camera and one object sequence")
    ap.add_argument("--only", action="append", default=[], metavar="TEXT",
                    help="run only the sequences whose name holds TEXT (e.g. 'camera 3 m'; repeatable)")
    ap.add_argument("--supersample", type=int, default=1,
                    help="draw the marker on an s x finer grid, area-averaged (SceneConfig.supersample; default 1)")
    ap.add_argument("--out", default="/tmp/markerdepth_bench_fusion")
    ap.add_argument("--json", help="also write the table as JSON here")
    args = ap.parse_args()

    from markerdepth.geometry.camera import Camera, intrinsics_from_hfov
    from markerdepth.cli import main as cli
    from markerdepth.apps.tracking import DEFAULT_SMOOTH as SMOOTH_DEFAULT
    from markerdepth.data_gen.render import SceneConfig, SceneRenderer
    from markerdepth.data_gen.sequences import (circle_path, corrupt_mask, look_at_poses, object_poses,
                                                render_sequence, write_sequence)
    from markerdepth.apps.pose_fusion import error_quantiles, position_bound
    from markerdepth.apps.tracking import track_path
    from markerdepth.apps.trajectory import DEFAULT_GATES

    out = Path(args.out)
    tpl = cv2.imread(str(REPO / "src/markerdepth/assets/default_marker.png"), cv2.IMREAD_COLOR)
    W, H = 0.40, 0.30
    cfg = SceneConfig(image_size=(640, 480), distractors=(1, 3), occlusion_prob=0.0, motion_blur_prob=0.1,
                      noise_sigma=(0.0, 3.0), jpeg_quality=(80, 95), supersample=args.supersample)
    intr = intrinsics_from_hfov(62.0, 640, 480)
    camera = Camera.from_hfov(62.0, 640, 480)
    sets = [("camera", d, r) for d, r in CAMERA_SETS] + [("object", d, r) for d, r in OBJECT_SETS]
    if args.quick:
        sets = [("camera", 2.0, 0.5), ("object", 1.5, 0.3)]
    variants = {
        "per-frame, GFV gate, ma:3 (previous default)": dict(fusion="none", smooth="ma:3"),
        "per-frame, GFV gate, poly": dict(fusion="none", smooth="poly"),
        "fused, none": dict(fusion="window", smooth="none"),
        "fused, ma:3": dict(fusion="window", smooth="ma:3"),
        "fused, ma:9": dict(fusion="window", smooth="ma:9"),
        "fused, poly": dict(fusion="window", smooth="poly"),
        "fused, poly, GFV gates 3-6": dict(fusion="window", smooth="poly", gates=DEFAULT_GATES),
        "fused, poly, gate 6 only": dict(fusion="window", smooth="poly", gates=(6.0,)),
    }
    rows = []
    for index, (mode, depth, radius) in enumerate(sets):
        name = f"{mode} {depth:g} m r {radius:g} m"
        seed = args.seed + index  # a sequence's seed does not depend on which others run
        if args.only and not any(text in name for text in args.only):
            continue
        ren = SceneRenderer(tpl, W, H, cfg, seed=seed)
        if mode == "camera":
            truth = circle_path(args.frames, radius, (0.0, 0.0, depth))
            poses = look_at_poses(truth)
        else:
            truth = circle_path(args.frames, radius, (0.0, 0.0, depth), plane="xy")
            poses = object_poses(truth)
        bad = corrupt_mask(args.frames, args.corrupt, np.random.default_rng(seed))
        seq = out / name.replace(" ", "_")
        t0 = time.perf_counter()
        recs = []

        def frames():
            for img, rec in render_sequence(ren, poses, intr, bad, seed=seed):
                recs.append(rec)
                yield img, rec

        folder = write_sequence(seq / "seq", frames())
        t_render = time.perf_counter() - t0
        t0 = time.perf_counter()
        rc = cli(["track", "--model", args.model, "--hfov", "62", str(folder), "--out", str(seq / "track"),
                  "--mode", mode, "--no-plot"])
        t_track = time.perf_counter() - t0
        if rc:
            return rc
        log, raw_c = load_log(seq / "track" / "frames.jsonl", camera)
        truth = np.array([r.camera_in_marker_m if mode == "camera" else r.marker_in_camera_m for r in recs])
        lab = np.array([np.asarray(r.label.get("corners_px") or np.full((4, 2), np.nan), float) for r in recs])
        ok_c = ~bad & np.all(np.isfinite(raw_c.reshape(len(raw_c), -1)), axis=1)
        corner_rms = float(np.sqrt(np.mean((raw_c[ok_c] - lab[ok_c]) ** 2)))
        Rt = np.array([p["R"] for p in poses])
        tt = np.array([p["t"] for p in poses])
        b1 = error_quantiles(position_bound(Rt, tt, intr, W, H, corner_rms, 1, mode=mode))
        bw = error_quantiles(position_bound(Rt, tt, intr, W, H, corner_rms, 31, 3, mode=mode))
        row = {"sequence": name, "mode": mode, "depth_m": depth, "radius_m": radius, "frames": args.frames,
               "decoys": int(bad.sum()), "found_good": float(ok_c.sum() / (~bad).sum()),
               "corner_rms_px": round(corner_rms, 3),
               "bound_single_med_mm": b1[0] * 1000, "bound_single_p90_mm": b1[1] * 1000,
               "bound_fused_med_mm": bw[0] * 1000, "bound_fused_p90_mm": bw[1] * 1000,
               "seconds_render": round(t_render, 1), "seconds_track": round(t_track, 1), "results": {}}
        summ = json.loads((seq / "track" / "summary.json").read_text())
        for vname, kw in [("default (" + summ["fusion"]["method"] + f", {SMOOTH_DEFAULT})", {})] + list(variants.items()):
            base = dict(mode=mode, smooth=SMOOTH_DEFAULT)  # each method's default gates
            base.update(kw)
            t0 = time.perf_counter()
            tr = track_path(log, camera.intrinsics, W, H, **base)
            res = evaluate(tr, truth, bad, radius)
            res["ms_per_frame_path"] = round(1000 * (time.perf_counter() - t0) / args.frames, 2)
            row["results"][vname] = res
        rows.append(row)
        d = row["results"]
        print(f"{name}: found {row['found_good']:.3f} corners {corner_rms:.3f} px | bound single {b1[0]*1000:.1f}/"
              f"{b1[1]*1000:.1f} fused {bw[0]*1000:.1f}/{bw[1]*1000:.1f} mm", file=sys.stderr)
        for vname, res in d.items():
            print(f"   {vname:48s} decoys {res['decoys_rejected']:.2f} lost {100*res['good_lost']:.1f}% pos "
                  f"{res['pos_med_mm']:.1f}/{res['pos_p90_mm']:.1f} mm smoothed {100*(res['smoothed_rms_over_radius'] or np.nan):.2f}% "
                  f"raw {100*res['raw_rms_over_radius']:.2f}% slow {100*res['slow_rms_over_radius']:.2f}% "
                  f"cov1 {res.get('coverage_1sigma', float('nan')):.2f} ({res['ms_per_frame_path']} ms/frame)",
                  file=sys.stderr)
    table = {"frames": args.frames, "corrupt": args.corrupt, "model": args.model, "supersample": args.supersample,
             "rows": rows}
    print(json.dumps(table, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(table, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
