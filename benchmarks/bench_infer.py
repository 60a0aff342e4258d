"""Time per 640x480 frame of the whole runtime path on ONE core, beside the classical reference.

Measured in one process on the same frames (rendered by the scene renderer at issue 2's
held-out setting: hfov 62 deg, range 0.6-6 m, view angle <= 55 deg, roll <= 20 deg, clutter,
blur, noise, JPEG 60-95; decoded before timing, so image decode is excluded):

* ``Ranger.range(frame)``: the markerdepth runtime (detector + ONNX regressor + result dict);
* the classical reference of issue 2: plain OpenCV SIFT (default parameters) on the frame and
  the template, ratio test 0.8 with a brute-force matcher, ``cv2.findHomography`` USAC_MAGSAC
  at 3 px, accepted with >= 10 inliers (template features computed once, outside the timing);

and per call (batch 1) the ONNX range model (``Ranger.regress``) beside ``cv2.solvePnP`` IPPE
(``markerdepth.geometry.planar.pose_ippe``) on the same corners. Both sides of each pair are timed
alternately, frame by frame, so a load change on the shared machine hits both; reported are
the median, p90 and p99 over frames (each frame's time = the median of ``--repeats`` runs) and
ratios against the reference. Detection rates are on the same frames ("correct": the corners'
mean distance from the true ones is under 25 % of the marker's size).

    python benchmarks/bench_infer.py --model RUN/marker.onnx [--frames 100] [--json out.json]

Without ``--model`` a small model is trained first (n_train=300, n_val=60, hfov 62; needs
torch) into a temporary folder, which the output says.
"""
from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # before NumPy / OpenCV / ONNX Runtime load their pools

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (HFOV_DEG, SEED_BENCH_FRAMES, ClassicalReference, default_marker, heldout_config,  # noqa: E402
                     host_info, md_table, num, pct, rate, render_set, stderr_progress, summary_ms, write_json)

cv2.setNumThreads(1)


def train_small_model(out_dir: Path, seed: int) -> Path:
    """Train a small hfov-62 model (n_train=300, n_val=60) into ``out_dir``; its ONNX path."""
    from markerdepth.training.pipeline import TrainOptions, run_training

    template, marker = default_marker()
    run_training(TrainOptions(template_bgr=template, marker=marker, out_dir=out_dir, hfov_deg=HFOV_DEG,
                              n_train=300, n_val=60, seed=seed), progress_factory=stderr_progress)
    return out_dir / "marker.onnx"


def render_frames(n: int, seed: int) -> tuple[list[np.ndarray], list[dict]]:
    """``n`` held-out scenes with the marker, as decoded BGR ``(480, 640, 3)`` frames + labels."""
    template, marker = default_marker()
    return render_set(template, marker.width_m, marker.height_m, heldout_config(), n, seed, "render frames")


def _timed(fn, x) -> tuple[object, float]:
    t0 = time.perf_counter_ns()
    out = fn(x)
    return out, (time.perf_counter_ns() - t0) / 1e6


def time_pair(fn_a, fn_b, items: list, repeats: int) -> tuple[np.ndarray, np.ndarray, list, list]:
    """Time ``fn_a`` and ``fn_b`` on every item, alternating which goes first.

    Returns ``(ms_a (N,), ms_b (N,), outputs_a, outputs_b)``: each item's median over
    ``repeats`` runs, and the outputs of the first run."""
    n = len(items)
    ta, tb = np.zeros((repeats, n)), np.zeros((repeats, n))
    out_a, out_b = [None] * n, [None] * n
    for r in range(repeats):
        for i, x in enumerate(items):
            if (i + r) % 2 == 0:
                ya, ta[r, i] = _timed(fn_a, x)
                yb, tb[r, i] = _timed(fn_b, x)
            else:
                yb, tb[r, i] = _timed(fn_b, x)
                ya, ta[r, i] = _timed(fn_a, x)
            if r == 0:
                out_a[i], out_b[i] = ya, yb
    return np.median(ta, 0), np.median(tb, 0), out_a, out_b


def _correct(corners, label: dict) -> bool:
    from markerdepth.analysis.evaluate import is_wrong_region

    return corners is not None and not is_wrong_region(np.asarray(corners, np.float64),
                                                        np.asarray(label["corners_px"], np.float64))


def _ratio(a, b):
    return None if a is None or b is None or b <= 0 else a / b


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", help="markerdepth ONNX file (default: train a small one in a temp folder)")
    ap.add_argument("--hfov", type=float, default=HFOV_DEG, help="camera hfov for ranging (default 62)")
    ap.add_argument("--frames", type=int, default=100, help="number of held-out frames (default 100)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per frame; each frame's median counts (default 3)")
    ap.add_argument("--calls", type=int, default=2000, help="timed regressor / IPPE calls (default 2000)")
    ap.add_argument("--seed", type=int, default=0, help="offset added to the frames' scene seed (default 0)")
    ap.add_argument("--json", help="also write the numbers as JSON here")
    args = ap.parse_args(argv)
    if args.frames < 1 or args.repeats < 1 or args.calls < 1:
        ap.error("--frames, --repeats and --calls must be at least 1")

    from markerdepth.geometry.planar import pose_ippe
    from markerdepth.runtime.ranger import Ranger

    notes = []
    tmp = None
    model = args.model
    if model is None:
        tmp = tempfile.TemporaryDirectory(prefix="markerdepth_bench_infer_")
        t0 = time.perf_counter()
        model = str(train_small_model(Path(tmp.name), args.seed))
        notes.append(f"no --model given: trained a small model (n_train=300, n_val=60, hfov 62) in "
                     f"{time.perf_counter() - t0:.0f} s into a temporary folder")
    host_before = host_info()
    frames, labels = render_frames(args.frames, SEED_BENCH_FRAMES + args.seed)

    ranger = Ranger(model, hfov_deg=args.hfov, threads=1)
    cv2.setNumThreads(1)
    ref = ClassicalReference(ranger.detector.template)
    for f in frames[:3]:  # warm-up: lazy allocations, ECC template cache, ORT first run
        ranger.range(f)
        ref.detect(f)

    ms_rt, ms_ref, res_rt, res_ref = time_pair(ranger.range, ref.detect, frames, args.repeats)
    n = len(frames)
    det_rt = sum(bool(r["found"]) for r in res_rt)
    det_ref = sum(bool(r.found) for r in res_ref)
    ok_rt = sum(bool(r["found"]) and _correct(r["corners_px"], lab) for r, lab in zip(res_rt, labels))
    ok_ref = sum(r.found and _correct(r.corners, lab) for r, lab in zip(res_ref, labels))
    s_rt, s_ref = summary_ms(ms_rt), summary_ms(ms_ref)

    # ---- the range model per call, beside IPPE on the same corners
    found_c = [np.asarray(r["corners_px"], np.float64) for r in res_rt if r["found"]]
    corner_src = "the runtime's detections"
    if not found_c:
        found_c = [np.asarray(lab["corners_px"], np.float64) for lab in labels]
        corner_src = "the true corners (the runtime detected nothing)"
    intr = ranger.intrinsics(frames[0].shape[1], frames[0].shape[0])
    w_m, h_m = ranger.marker.width_m, ranger.marker.height_m
    k1 = intr[None]

    def reg(c):
        return float(ranger.regress(c[None], k1)["range_m"][0])

    def ippe(c):
        return float(np.linalg.norm(pose_ippe(c, intr, w_m, h_m)[1]))

    for c in found_c[:5]:
        reg(c), ippe(c)
    items = [found_c[i % len(found_c)] for i in range(args.calls)]
    ms_reg, ms_pnp, r_reg, r_pnp = time_pair(reg, ippe, items, 1)
    s_reg, s_pnp = summary_ms(ms_reg), summary_ms(ms_pnp)
    agree = np.abs(np.array(r_reg) - np.array(r_pnp)) / np.array(r_pnp)

    out = {
        "benchmark": "bench_infer", "model": str(model) if tmp is None else "(small model trained here)",
        "frames": n, "repeats": args.repeats, "scene_seed": SEED_BENCH_FRAMES + args.seed, "hfov_deg": args.hfov,
        "notes": notes,
        "frame_ms": {
            "runtime": {**s_rt, "detected": det_rt, "correct": ok_rt, "detect_rate": rate(det_rt, n)},
            "reference": {**s_ref, "detected": det_ref, "correct": ok_ref, "detect_rate": rate(det_ref, n)},
            "ratio_runtime_over_reference": {k: _ratio(s_rt[k], s_ref[k]) for k in ("median", "p90", "p99")},
            "median_per_frame_ratio": float(np.median(ms_rt / ms_ref)),
        },
        "regress_ms": {"corners_from": corner_src, "corner_sets": len(found_c), "calls": args.calls,
                       "onnx_regress": s_reg, "pose_ippe": s_pnp,
                       "ratio_regress_over_ippe": {k: _ratio(s_reg[k], s_pnp[k]) for k in ("median", "p90", "p99")},
                       "median_rel_diff_range": float(np.median(agree))},
        "targets": {"issue2_frame_ms_max": 100.0, "issue4_frame_ms_median_max": 10.0, "issue4_frame_ms_p99_max": 20.0},
        "host_before": host_before, "host_after": host_info(),
    }

    def frame_row(name, s, det, ok, ratios):
        return [name, num(s["median"], 1), num(s["p90"], 1), num(s["p99"], 1),
                " / ".join(num(ratios[k], 2) for k in ("median", "p90", "p99")),
                f"{det}/{n} ({pct(rate(det, n))})", f"{ok}/{n} ({pct(rate(ok, n))})"]

    ones = {"median": 1.0, "p90": 1.0, "p99": 1.0}
    rr = out["frame_ms"]["ratio_runtime_over_reference"]
    print(f"## bench_infer: whole runtime path per 640x480 frame, one core ({n} held-out frames, "
          f"{args.repeats} runs each, decode excluded)\n")
    for note in notes:
        print(f"Note: {note}.\n")
    print(md_table(["path", "median ms", "p90 ms", "p99 ms", "ratio vs reference (median / p90 / p99)",
                    "detected", "correct corners"],
                   [frame_row("`Ranger.range(frame)` (markerdepth runtime)", s_rt, det_rt, ok_rt, rr),
                    frame_row("classical reference (SIFT, ratio 0.8, MAGSAC 3 px, >= 10 inliers)", s_ref, det_ref,
                              ok_ref, ones)]))
    print(f"\nMedian of the per-frame ratios runtime / reference: {out['frame_ms']['median_per_frame_ratio']:.2f}.")
    med, p99 = s_rt["median"], s_rt["p99"]
    print(f"Targets: issue 2 <= 100 ms per frame: {'met' if med <= 100 else 'MISSED'} (median {med:.1f} ms); "
          f"issue 4 <= 10 ms median and <= 20 ms p99: {'met' if med <= 10 and p99 <= 20 else 'MISSED'} "
          f"(median {med:.1f} ms, p99 {p99:.1f} ms).\n")
    rg = out["regress_ms"]["ratio_regress_over_ippe"]
    print(f"## Range model per call (batch 1), one core ({args.calls} calls over {len(found_c)} corner sets from "
          f"{corner_src})\n")
    print(md_table(["call", "median ms", "p90 ms", "p99 ms", "ratio vs IPPE (median / p90 / p99)"],
                   [["`ranger.regress` (ONNX Runtime, 1 thread)", num(s_reg["median"], 4), num(s_reg["p90"], 4),
                     num(s_reg["p99"], 4), " / ".join(num(rg[k], 2) for k in ("median", "p90", "p99"))],
                    ["`cv2.solvePnP` IPPE (`pose_ippe`)", num(s_pnp["median"], 4), num(s_pnp["p90"], 4),
                     num(s_pnp["p99"], 4), "1.00 / 1.00 / 1.00"]]))
    print(f"\nMedian relative difference of the two ranges on these corners: {pct(float(np.median(agree)), 2)}.")
    hb, ha = host_before, out["host_after"]
    print(f"\nHost: {hb['cpu']} ({hb['cpu_count']} CPUs, shared), load average before {hb['loadavg_1_5_15']}, "
          f"after {ha['loadavg_1_5_15']}; {hb['date']}.")
    if args.json:
        write_json(args.json, out)
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
