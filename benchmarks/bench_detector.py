"""Issue 4's "What it must show" for one trained model: its learned detector against the
classical keypoint detector (the same model file, ``detector="classical"``), in one run on the
same held-out frames.

Scenes (seeds disjoint from training): ``--frames`` 640x480 JPEG scenes of the model's own
marker (the template stored in the model file) at the held-out setting of issue 2 (view angle
up to 55 deg, roll up to 20 deg, clutter, blur, noise, JPEG 60-95), range 0.6-6 m scaled by
the marker's width / 0.40 m, at ``--hfov`` (default: the model's camera; another value tests
another lens); ``--absent`` scenes without the marker. Each frame is decoded once; the whole
runtime path (``Ranger.range`` on the decoded array: detection, refinement, the ONNX range
model) is timed per frame, the two detectors alternating, on one core. Each frame is ranged
``--repeat`` times (default 3) and its time is the fastest of them: on a shared machine other
processes' interruptions otherwise dominate the tail (the first pass's times are reported
too, as ``ms_first_pass``). Detection is deterministic, so the repeats return the same result.

Reports, per detector: detection rate overall, by the marker's shortest side and by view
angle; RMS corner error (median, p90) on the correctly detected frames; range error (median,
p90) told the field of view; false alarms; time per frame (median, p90, p99) and the
per-frame time ratio against the classical detector.

    python benchmarks/bench_detector.py --model RUN/marker.onnx [--frames 300] [--absent 1000] [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # the refiner's small solves: one thread

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (heldout_config, host_info, md_table, num, pct, rate, rel_err_summary,  # noqa: E402
                     render_set, summary_ms, write_json)

SEED_FRAMES = 8_600_011
SEED_ABSENT = 8_700_013
SIDE_BINS = ((0.0, 40.0, "< 40 px"), (40.0, 60.0, "40-60 px"), (60.0, math.inf, ">= 60 px"))
ANGLE_BINS = ((0.0, 20.0, "0-20 deg"), (20.0, 40.0, "20-40 deg"), (40.0, 55.0 + 1e-9, "40-55 deg"))
TARGETS = {"detect_rate": 0.95, "detect_rate_ge60": 0.99, "detect_rate_40_60": 0.90, "corner_rms_median_px": 0.5,
           "range_median": 0.005, "range_p90": 0.02, "false_alarms": 0, "ms_median": 10.0, "ms_p99": 20.0}


def corner_rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(((np.asarray(a) - np.asarray(b)) ** 2).sum(1).mean()))


def score(results: list[dict], labels: list[dict], absent_results: list[dict], ms: np.ndarray) -> dict:
    from markerdepth.analysis.evaluate import is_wrong_region
    from markerdepth.geometry.uncertainty import sigma_coverage

    correct, rms, est, true, sig = [], [], [], [], []
    for r, lab in zip(results, labels):
        truth = np.asarray(lab["corners_px"], np.float64)
        ok = bool(r["found"]) and not is_wrong_region(np.asarray(r["corners_px"], np.float64), truth)
        correct.append(ok)
        if ok:
            rms.append(corner_rms(r["corners_px"], truth))
            est.append(r["range_m"])
            true.append(lab["range_m"])
            sig.append(r["range_sigma_m"])
    correct = np.asarray(correct)
    side = np.asarray([lab["min_side_px"] for lab in labels])
    angle = np.asarray([lab["view_angle_deg"] for lab in labels])

    def bins(values, spec):
        out = {}
        for lo, hi, name in spec:
            sel = (values >= lo) & (values < hi)
            out[name] = {"n": int(sel.sum()), "rate": rate(int(correct[sel].sum()), int(sel.sum()))}
        return out

    rms_a = np.asarray(rms) if rms else np.full(1, np.nan)
    return {"n": len(labels), "detect_rate": rate(int(correct.sum()), len(labels)),
            "found_wrong_region": int(sum(bool(r["found"]) for r in results) - correct.sum()),
            "by_side": bins(side, SIDE_BINS), "by_view_angle": bins(angle, ANGLE_BINS),
            "corner_rms_px": {"median": float(np.median(rms_a)), "p90": float(np.percentile(rms_a, 90))},
            "range_error": rel_err_summary(np.asarray(est), np.asarray(true)),
            "sigma": sigma_coverage(est, true, sig),  # how well range_sigma_m describes the errors
            "false_alarms": int(sum(bool(r["found"]) for r in absent_results)), "n_absent": len(absent_results),
            "ms": summary_ms(ms)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, help="a markerdepth ONNX file with a learned detector")
    ap.add_argument("--hfov", type=float, help="field of view of the test scenes and the ranging (default: the model's)")
    ap.add_argument("--frames", type=int, default=300, help="scenes with the marker (default 300)")
    ap.add_argument("--absent", type=int, default=1000, help="scenes without it (default 1000)")
    ap.add_argument("--seed", type=int, default=0, help="offset added to the scene seeds (default 0)")
    ap.add_argument("--repeat", type=int, default=3, help="time each frame this many times, keep the fastest (default 3)")
    ap.add_argument("--only-learned", action="store_true", help="skip the classical detector (quick tuning runs)")
    ap.add_argument("--refine", metavar="JSON", help='override refiner settings, e.g. \'{"max_pixels": 600}\'')
    ap.add_argument("--proposer", metavar="JSON", help='override the learned detector\'s settings (ProposerConfig), '
                    'e.g. \'{"region_level_match": true}\'')
    ap.add_argument("--grey", action="store_true", help="range grey copies of the frames (a mono sensor)")
    ap.add_argument("--k1", type=float, default=0.0,
                    help="render the frames through a lens with this radial distortion (e.g. -0.3) and range them "
                         "with that camera (Ranger(camera=...)); 0: an ideal pinhole camera")
    ap.add_argument("--max-roll", type=float, default=20.0, help="largest roll of the held-out scenes (default 20)")
    ap.add_argument("--supersample", type=int, default=1,
                    help="draw the marker on an s x finer grid, area-averaged, as a camera's pixels integrate the "
                         "light (SceneConfig.supersample; default 1: one sample per pixel)")
    ap.add_argument("--json", help="also write the numbers as JSON here")
    args = ap.parse_args(argv)
    if args.frames < 1 or args.absent < 0 or args.repeat < 1:
        ap.error("--frames and --repeat must be >= 1 and --absent >= 0")
    overrides = {}
    for name in ("refine", "proposer"):
        try:
            overrides[name] = json.loads(getattr(args, name) or "{}")
        except json.JSONDecodeError as e:
            ap.error(f"--{name}: not JSON ({e.msg})")
        if not isinstance(overrides[name], dict):
            ap.error(f"--{name}: expected a JSON object of settings")
    import torch

    from markerdepth.runtime.model_file import decode_template
    from markerdepth.runtime.ranger import Ranger

    torch.set_num_threads(1)  # the renderer's warps
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    from markerdepth.detect.learned import ProposerConfig
    from markerdepth.detect.refine import RefineConfig

    settings = {}  # the file's settings with the overrides, as whole configs (Ranger takes them)
    if args.refine or args.proposer:
        lrn = Ranger(args.model, hfov_deg=args.hfov, threads=1).learned
        if lrn is None:
            ap.error(f"{args.model} has no learned detector")
        if args.refine:
            settings["refine_config"] = RefineConfig.from_dict({**lrn.refiner.config.to_dict(), **overrides["refine"]})
        if args.proposer:
            settings["proposer_config"] = ProposerConfig.from_dict({**lrn.config.to_dict(), **overrides["proposer"]})
    rangers = {"learned": Ranger(args.model, hfov_deg=args.hfov, threads=1, **settings),
               "classical": Ranger(args.model, hfov_deg=args.hfov, threads=1, detector="classical")}
    if rangers["learned"].detector_kind != "learned":
        ap.error(f"{args.model} has no learned detector")
    if args.only_learned:
        del rangers["classical"]
    meta = rangers["learned"].metadata
    m = meta["marker"]
    w_m, h_m = float(m["width_m"]), float(m["height_m"])
    hfov = args.hfov if args.hfov is not None else float(meta["camera"].get("hfov_deg") or
                                                         meta["camera"].get("calibrated_hfov_deg"))
    from markerdepth.geometry.camera import Camera

    camera = Camera.from_hfov(hfov, 640, 480)
    if args.k1:  # the same intrinsics, a real lens: the frames rendered through it, ranged with its camera file
        camera = camera.with_(dist=[args.k1, 0.0, 0.0, 0.0, 0.0])
    for r in rangers.values():
        r.hfov_deg, r.camera = (None, camera) if args.k1 else (hfov, None)
        r._cameras.clear()
    tpl = decode_template(meta["template"], args.model)
    tpl = tpl if tpl.ndim == 3 else cv2.cvtColor(tpl, cv2.COLOR_GRAY2BGR)
    k = w_m / 0.40
    cam = {"camera": camera.to_dict()} if args.k1 else {}
    cfg = heldout_config(hfov_deg=(hfov, hfov), range_m=(0.6 * k, 6.0 * k), max_roll_deg=args.max_roll,
                         supersample=args.supersample, **cam)
    frames, labels = render_set(tpl, w_m, h_m, cfg, args.frames, SEED_FRAMES + args.seed, "render scenes")
    absent, _ = render_set(tpl, w_m, h_m, heldout_config(hfov_deg=(hfov, hfov), absent_fraction=1.0,
                                                                supersample=args.supersample, **cam),
                           args.absent, SEED_ABSENT + args.seed, "render absent scenes")
    if args.grey:
        frames = [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in frames]
        absent = [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in absent]
    for f in frames[:3]:
        for r in rangers.values():
            r.range(f)
    names = list(rangers)
    res = {n: [] for n in names}
    ms = {n: [] for n in names}
    first = {n: [] for n in names}
    for i, f in enumerate(frames + absent):
        order = names if i % 2 == 0 else names[::-1]
        best = {n: math.inf for n in names}
        for rep in range(args.repeat):
            for n in order:
                a = time.perf_counter()
                out = rangers[n].range(f)
                t = (time.perf_counter() - a) * 1000.0
                best[n] = min(best[n], t)
                if rep == 0:
                    first[n].append(t)
                    res[n].append(out)
        for n in names:
            ms[n].append(best[n])
    nf = len(frames)
    scores = {n: score(res[n][:nf], labels, res[n][nf:], np.asarray(ms[n][:nf])) for n in names}
    for n in names:
        scores[n]["ms_absent"] = summary_ms(ms[n][nf:])
        scores[n]["ms_first_pass"] = summary_ms(first[n][:nf])
        if "classical" in ms:
            scores[n]["per_frame_ratio_vs_classical"] = float(np.median(np.asarray(ms[n][:nf]) /
                                                                       np.asarray(ms["classical"][:nf])))
    out = {"benchmark": "bench_detector", "model": str(args.model), "marker": m, "hfov_deg": hfov,
           "grey": bool(args.grey), "k1": args.k1, "max_roll_deg": args.max_roll, "supersample": args.supersample,
           "range_m": [0.6 * k, 6.0 * k], "frames": nf, "absent": len(absent), "targets_issue4": TARGETS,
           "seeds": [SEED_FRAMES + args.seed, SEED_ABSENT + args.seed], "repeat": args.repeat,
           "overrides": {"refine": args.refine, "proposer": args.proposer}, "detectors": scores,
           "training": {"seconds": meta.get("training", {}).get("seconds")}, "host": host_info(),
           "total_s": round(time.perf_counter() - t0, 1)}
    if args.json:
        write_json(args.json, out)
    report(out)
    return 0


def report(out: dict) -> None:
    s = out["detectors"]
    extra = "".join(f", {t}" for t, on in (("grey frames", out.get("grey")), (f"lens k1 {out.get('k1')}", out.get("k1")),
                                           (f"roll <= {out.get('max_roll_deg')}", True)) if on)
    print(f"\n#### bench_detector: {out['marker'].get('name')} ({out['marker']['width_m']} x "
          f"{out['marker']['height_m']} m), hfov {out['hfov_deg']:g}{extra}, {out['frames']} scenes + "
          f"{out['absent']} without the marker\n")
    rows = []
    for n, v in s.items():
        rows.append([n, pct(v["detect_rate"]), *[pct(v["by_side"][b[2]]["rate"]) for b in SIDE_BINS],
                     *[pct(v["by_view_angle"][b[2]]["rate"]) for b in ANGLE_BINS],
                     f"{v['false_alarms']} / {v['n_absent']}", str(v["found_wrong_region"])])
    rows.append(["target", ">= 95 %", "", ">= 90 %", ">= 99 %", "", "", "", "0", ""])
    print(md_table(["detector", "detected", *[b[2] for b in SIDE_BINS], *[b[2] for b in ANGLE_BINS],
                    "false alarms", "wrong region"], rows))
    rows = []
    for n, v in s.items():
        re = v["range_error"]
        rows.append([n, num(v["corner_rms_px"]["median"]), num(v["corner_rms_px"]["p90"]), pct(re["median"], 2),
                     pct(re["p90"], 2), num(v["ms"]["median"], 1), num(v["ms"]["p90"], 1), num(v["ms"]["p99"], 1),
                     num(v["ms_absent"]["median"], 1), num(v.get("per_frame_ratio_vs_classical"), 3),
                     f"{num(v['ms_first_pass']['median'], 1)} / {num(v['ms_first_pass']['p99'], 1)}"
                     if "ms_first_pass" in v else ""])
    rows.append(["target", "<= 0.5", "", "<= 0.5 %", "<= 2 %", "<= 10", "", "<= 20", "", "", ""])
    print()
    print(md_table(["detector", "corner RMS median px", "p90 px", "range err median", "p90", "ms median",
                    "ms p90", "ms p99", "ms absent median", "per-frame ratio vs classical",
                    "first pass ms median / p99"], rows))
    rows = [[n, *[pct(v["sigma"].get(f"within_{k}_sigma"), 1) for k in (1, 2, 3)], str(v["sigma"].get("beyond_5_sigma", "")),
             pct(v["sigma"].get("median_sigma_rel"), 2)] for n, v in s.items()]
    rows.append(["ideal", "68.3 %", "95.4 %", "99.7 %", "", ""])
    print()
    print(md_table(["detector", "range within 1 sigma", "2 sigma", "3 sigma", "beyond 5 sigma", "median sigma"], rows))
    print(f"\n(times: the fastest of {out.get('repeat', 1)} passes per frame; the first pass's in the last column)")
    print(f"\n(training of this model: {out['training']['seconds']} s; this run {out['total_s']} s)")


if __name__ == "__main__":
    sys.exit(main())
