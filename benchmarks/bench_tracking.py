"""Issue 15's "the tracking hint used well in video" (and issue 12's "no silent wrong answer")
measured: rendered sequences of the default marker ranged three ways by one model, frame by frame
alternately, one thread:

* ``frame by frame``: no hint (every frame detected from scratch: what ``infer`` does);
* ``last corners``: the previous frame's corners as the hint (``track`` before round 27);
* ``constant velocity``: the hint ``markerdepth.apps.tracking.next_hint`` gives (``track`` now):
  the last corners moved on by their last frame-to-frame step, unless that step is a jump.

Each mode has its own ``Ranger`` (the hint is its state); the three are called in turn on every
frame, their order rotating from frame to frame. Per sequence and mode: frames found, frames whose
corners are more than ``--wrong-px`` (2 px) RMS off the rendered truth while reported found (a
silent wrong answer), the corner error's median / p90 / max, and the per-frame time's median and
p90 with its ratio to the frame-by-frame median of the same frames.

The sequences (``data_gen.sequences``, the renderer's damage on: blur, noise, JPEG; no distractors):
a camera circling at 1.5 m (r 0.5 m) and at 4 m (r 1.5 m), the GFV trolley at 1.2 m, and the marker
moving before a fixed camera: across the view while receding (two paths, one entering from the
frame's edge), and away from 0.6 to 6 m. Frame steps reach 20+ px on the fast paths.

    python benchmarks/bench_tracking.py --model RUN/marker.onnx [--frames 80] [--seed 1] [--json OUT]
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before NumPy / OpenCV / ONNX Runtime start their pools

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import HFOV_DEG, IMAGE_SIZE, default_marker, host_info, md_table, num, write_json  # noqa: E402

MODES = ("frame by frame", "last corners", "constant velocity")


def sequences(n: int) -> dict:
    """``{name: poses}``: the benchmark's camera and object paths, ``n`` frames each."""
    from markerdepth.data_gen.sequences import circle_path, line_path, look_at_poses, object_poses, trolley_path

    return {
        "circle 1.5 m": look_at_poses(circle_path(n, 0.5, centre=(0.0, 0.0, 1.5))),
        "circle 4 m": look_at_poses(circle_path(n, 1.5, centre=(0.0, 0.0, 4.0))),
        "trolley 1.2 m": look_at_poses(trolley_path(n, 1.2, 1.0)),
        "across from the edge": object_poses(line_path(n, (-0.8, 0.0, 1.2), (0.8, 0.2, 3.0)), 40.0),
        "across nearing": object_poses(line_path(n, (0.9, -0.3, 2.5), (-0.9, 0.3, 0.9)), 30.0),
        "away 0.6-6 m": object_poses(line_path(n, (0.0, 0.0, 0.6), (0.3, 0.1, 6.0)), 35.0),
    }


def hint_for(mode: str, prev, last):
    from markerdepth.apps.tracking import next_hint

    if mode == "frame by frame":
        return None
    if mode == "last corners":
        return None if last is None else np.asarray(last, float)
    return next_hint(prev, last)


def truth_corners(label: dict) -> np.ndarray:
    return np.asarray(label["corners_px"] if "corners_px" in label else label["markers"][0]["corners_px"], float)


def run_sequence(model: str, frames, wrong_px: float) -> dict:
    from markerdepth.runtime.ranger import Ranger

    rangers = {m: Ranger(model, hfov_deg=HFOV_DEG, threads=1) for m in MODES}
    for r in rangers.values():
        r.range(frames[0][0])  # warm-up (the first call's session start), not timed
        r.set_track_hint(None)
    got = {m: {"ms": [], "err": [], "found": 0, "wrong": []} for m in MODES}
    prev = dict.fromkeys(MODES)
    last = dict.fromkeys(MODES)
    for i, (img, rec) in enumerate(frames):
        truth = truth_corners(rec.label)
        order = MODES[i % 3:] + MODES[:i % 3]
        for m in order:
            t0 = time.perf_counter()
            res = rangers[m].range(img)
            got[m]["ms"].append(1e3 * (time.perf_counter() - t0))
            c = np.asarray(res.corners_px, float) if res.found else None
            if c is not None:
                e = float(np.sqrt(((c - truth) ** 2).sum(1).mean()))
                got[m]["found"] += 1
                got[m]["err"].append(e)
                if e > wrong_px:
                    got[m]["wrong"].append({"frame": i, "corner_rms_px": round(e, 2),
                                            "corner_sigma_px": res.corner_sigma_px})
            prev[m], last[m] = last[m], c
            rangers[m].set_track_hint(hint_for(m, prev[m], last[m]))
    base = float(np.median(got["frame by frame"]["ms"]))
    out = {}
    for m in MODES:
        g = got[m]
        err = np.asarray(g["err"])
        med = float(np.median(g["ms"]))
        out[m] = {"frames": len(frames), "found": g["found"], "wrong": len(g["wrong"]), "wrong_frames": g["wrong"],
                  "corner_rms_median_px": float(np.median(err)) if err.size else None,
                  "corner_rms_p90_px": float(np.percentile(err, 90)) if err.size else None,
                  "corner_rms_max_px": float(err.max()) if err.size else None,
                  "ms_median": med, "ms_p90": float(np.percentile(g["ms"], 90)), "ratio_to_frame_by_frame": med / base}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, help="a model file of the default marker (markerdepth train / demo)")
    ap.add_argument("--frames", type=int, default=80, help="frames per sequence (default 80)")
    ap.add_argument("--seed", type=int, default=1, help="the sequences' damage seed (default 1)")
    ap.add_argument("--wrong-px", type=float, default=2.0, help="corner RMS (px) above which a found frame is wrong")
    ap.add_argument("--only", help="comma-separated sequence names (default: all)")
    ap.add_argument("--json", help="write the numbers here")
    args = ap.parse_args()
    if args.frames < 3:
        ap.error("--frames must be at least 3")

    from markerdepth.data_gen.render import SceneConfig, SceneRenderer
    from markerdepth.data_gen.sequences import render_sequence
    from markerdepth.geometry.camera import intrinsics_from_hfov

    tpl, marker = default_marker()
    W, H = IMAGE_SIZE
    intr = intrinsics_from_hfov(HFOV_DEG, W, H)
    ren = SceneRenderer(tpl, marker.width_m, marker.height_m, SceneConfig(image_size=(W, H), hfov_deg=(HFOV_DEG, HFOV_DEG)), 0)
    seqs = sequences(args.frames)
    if args.only:
        names = [s.strip() for s in args.only.split(",")]
        unknown = [s for s in names if s not in seqs]
        if unknown:
            ap.error(f"unknown sequence(s) {unknown}; known: {list(seqs)}")
        seqs = {k: seqs[k] for k in names}
    results, rows = {}, []
    totals = {m: {"frames": 0, "found": 0, "wrong": 0} for m in MODES}
    for name, poses in seqs.items():
        print(f"{name}: rendering {len(poses)} frames ...", file=sys.stderr, flush=True)
        frames = list(render_sequence(ren, poses, intr, seed=args.seed))
        res = run_sequence(args.model, frames, args.wrong_px)
        results[name] = res
        for m in MODES:
            r = res[m]
            for k in totals[m]:
                totals[m][k] += r[k]
            rows.append([name, m, f"{r['found']} / {r['frames']}", r["wrong"],
                         f"{num(r['corner_rms_median_px'], 3)} / {num(r['corner_rms_p90_px'], 3)} / {num(r['corner_rms_max_px'])}",
                         f"{num(r['ms_median'])} / {num(r['ms_p90'])}", f"{r['ratio_to_frame_by_frame']:.2f}x"])
    print(md_table(["sequence", "hint", "found", f"wrong (> {args.wrong_px:g} px)", "corner RMS median / p90 / max px",
                    "ms median / p90", "vs frame by frame"], rows))
    print()
    print(md_table(["hint", "found", "wrong"], [[m, f"{t['found']} / {t['frames']}", t["wrong"]] for m, t in totals.items()]))
    if args.json:
        write_json(args.json, {"benchmark": "bench_tracking", "model": args.model, "host": host_info(),
                               "frames_per_sequence": args.frames, "seed": args.seed, "wrong_px": args.wrong_px,
                               "sequences": results, "totals": totals})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
