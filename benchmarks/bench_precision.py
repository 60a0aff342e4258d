"""Issue 13: the model file at each precision against fp32, rebuilt from one training run's
checkpoint (``markerdepth export``), on the same held-out frames and absent scenes.

For fp32 (re-exported), fp16 and int8: file size, time per frame on one core (the whole
``Ranger.range`` path, decode excluded; the files timed alternately frame by frame), detection
rate, wrong regions, false alarms on absent scenes, corner RMS and relative range error; and
whether each stays within 10 % of fp32's errors (the issue's bar for keeping a precision).

    python benchmarks/bench_precision.py --run runs/default --frames 300 --absent 300
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _common import (default_marker, heldout_config, md_table, num, pct, rel_err_summary, render_set,  # noqa: E402
                     summary_ms)



def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="training run folder (with checkpoint.pt), default marker")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--absent", type=int, default=300)
    ap.add_argument("--json")
    args = ap.parse_args()

    from markerdepth.analysis.evaluate import is_wrong_region
    from markerdepth.export.onnx_export import export_checkpoint
    from markerdepth.contract import PRECISIONS
    from markerdepth.runtime.ranger import Ranger

    tpl, marker = default_marker()
    frames, labels = render_set(tpl, marker.width_m, marker.height_m, heldout_config(), args.frames, 913_100_001,
                                "held-out")
    absent, _ = render_set(tpl, marker.width_m, marker.height_m, heldout_config(absent_fraction=1.0), args.absent,
                           913_200_001, "absent")
    tmp = Path(tempfile.mkdtemp())
    rangers, sizes = {}, {}
    for p in PRECISIONS:
        path = tmp / f"{p}.onnx"
        export_checkpoint(args.run, path, precision=p)
        sizes[p] = path.stat().st_size
        rangers[p] = Ranger(path, hfov_deg=62.0, threads=1)
    original = Ranger(Path(args.run) / "marker.onnx", hfov_deg=62.0, threads=1)
    same = 0
    stats = {p: {"ms": [], "found": 0, "wrong": 0, "corner_err": [], "est": [], "true": [], "fa": 0,
                "ms_absent": []} for p in PRECISIONS}
    for i, (img, lab) in enumerate(zip(frames, labels)):
        order = PRECISIONS if i % 2 == 0 else PRECISIONS[::-1]
        for p in order:
            t = time.perf_counter()
            r = rangers[p].range(img)
            stats[p]["ms"].append((time.perf_counter() - t) * 1000)
            if p == "fp32":
                o = original.range(img)
                same += all(o[k] == r[k] for k in ("found", "range_m", "corners_px", "range_sigma_m", "score"))
            if not r["found"]:
                continue
            c, true = np.asarray(r["corners_px"]), np.asarray(lab["corners_px"])
            if is_wrong_region(c, true):
                stats[p]["wrong"] += 1
                continue
            stats[p]["found"] += 1
            stats[p]["corner_err"].append(float(np.sqrt(((c - true) ** 2).sum(1).mean())))
            stats[p]["est"].append(r["range_m"])
            stats[p]["true"].append(lab["range_m"])
    for i, img in enumerate(absent):
        for p in (PRECISIONS if i % 2 == 0 else PRECISIONS[::-1]):
            t = time.perf_counter()
            stats[p]["fa"] += bool(rangers[p].range(img)["found"])
            stats[p]["ms_absent"].append((time.perf_counter() - t) * 1000)
    rows, out = [], {"frames": args.frames, "absent": args.absent, "precisions": {}}
    base = None
    for p in PRECISIONS:
        s = stats[p]
        rr = rel_err_summary(s["est"], s["true"])
        ms, ms_absent = summary_ms(s["ms"]), summary_ms(s["ms_absent"])
        corner = float(np.sqrt(np.mean(np.square(s["corner_err"])))) if s["corner_err"] else None
        e = {"bytes": sizes[p], "ms": ms, "ms_absent": ms_absent, "detected": s["found"] / args.frames, "wrong": s["wrong"],
             "false_alarms": s["fa"], "corner_rms_px": corner, "range_rel": rr}
        if base is None:
            base = e
        miss = 1 - e["detected"]
        def within(v, ref):  # within 10 % of fp32's (nothing measured on either side: no verdict against it)
            return v is None or ref is None or v <= 1.1 * ref + 1e-12

        keep = (miss <= 1.1 * (1 - base["detected"]) + 1e-9 and e["wrong"] <= base["wrong"]
                and e["false_alarms"] <= base["false_alarms"] and within(rr["median"], base["range_rel"]["median"])
                and within(corner, base["corner_rms_px"]))
        e["within_10pct_of_fp32"] = bool(keep)
        out["precisions"][p] = e
        rows.append([p, f"{sizes[p] / 1024:.0f}", num(ms["median"], 1), num(ms["p99"], 1),
                     f"{ms['median'] / base['ms']['median']:.2f}", num(ms_absent["median"], 1),
                     "-" if ms_absent["median"] is None else f"{ms_absent['median'] / base['ms_absent']['median']:.2f}",
                     pct(e["detected"]), s["wrong"], s["fa"],
                     num(corner, 3), pct(rr["median"], 2), pct(rr["p90"], 2), "yes" if keep else "no"])
    out["fp32_identical_to_original"] = same
    print(f"{args.run}: {args.frames} held-out frames, {args.absent} absent scenes, one core; the re-exported fp32 "
          f"file gives exactly the original marker.onnx's result on {same}/{args.frames} frames\n")
    print(md_table(["precision", "KiB", "ms median", "ms p99", "time / fp32", "absent ms", "absent / fp32", "detected", "wrong", "false alarms",
                    "corner RMS px", "range err median", "range err p90", "within 10 % of fp32"], rows))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
