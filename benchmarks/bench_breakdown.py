"""Issue 15's "where the time goes": the runtime path of one model file split into its parts, per
frame, on held-out frames with the marker and on absent ones, one thread.

Each part is timed by wrapping the runtime's own callables (in this script only; the library is
not changed): the proposer network (``Ranger._run_proposer``, once per pass: upright, then the
quarter turns on frames where nothing is found at the networks' rolls), the patch network
(``_run_patch``), the photometric refinement (``QuadRefiner.refine``), its quick screens
(``screen``: later proposals, corner labellings, the slip check), the polish of the fit kept
(``polish``), the keypoint search near a refused proposal (``TemplateDetector.detect_near``),
the range model (``Ranger.regress``) and the rest (grey conversion, working copy, decoding the
proposals, gates, Python glue) as the whole path's time minus the parts. Per part: calls per
frame and the median / mean ms per frame, and its share of the mean frame; the whole path's
median / p90 / p99.

With ``--report RUN/report.json`` (``markerdepth train``'s) the training's time is split the
same way (rendering the proposer's scenes, the proposer, the patch network, the rest: the range
model's scenes through the detector and its fit).

    python benchmarks/bench_breakdown.py --model RUN/marker.onnx [--frames 150] [--absent 150]
        [--report RUN/report.json] [--json OUT]
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before NumPy / OpenCV / ONNX Runtime start their pools

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (default_marker, heldout_config, host_info,  # noqa: E402
                     md_table, num, render_set, summary_ms, write_json)

SEED_FRAMES = 8_950_001
SEED_ABSENT = 8_960_003
PARTS = ("proposer", "patch network", "refine", "screen", "polish", "keypoints near", "range model")


class Clock:
    """Accumulates the time and calls of wrapped callables, per part, for the current frame."""

    def __init__(self):
        self.ms = dict.fromkeys(PARTS, 0.0)
        self.calls = dict.fromkeys(PARTS, 0)

    def wrap(self, part: str, fn):
        def timed(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                self.ms[part] += (time.perf_counter() - t0) * 1000.0
                self.calls[part] += 1
        return timed

    def take(self) -> tuple[dict, dict]:
        out = (dict(self.ms), dict(self.calls))
        for p in PARTS:
            self.ms[p], self.calls[p] = 0.0, 0
        return out


def instrumented(model: str, hfov: float):
    """A ``Ranger`` whose parts report to a :class:`Clock`; ``(ranger, clock)``."""
    from markerdepth.runtime.ranger import Ranger

    rg = Ranger(model, hfov_deg=hfov, threads=1)
    if rg.learned is None:
        raise SystemExit(f"{model}: no learned detector; this benchmark splits the learned path")
    clk = Clock()
    L = rg.learned
    L.run_proposer = clk.wrap("proposer", L.run_proposer)
    L.run_patch = clk.wrap("patch network", L.run_patch)
    L.refiner.refine = clk.wrap("refine", L.refiner.refine)
    L.refiner.screen_turns = clk.wrap("screen", L.refiner.screen_turns)  # screen() calls it too
    L.refiner.polish = clk.wrap("polish", L.refiner.polish)
    L.keypoints.detect_near = clk.wrap("keypoints near", L.keypoints.detect_near)
    rg.regress = clk.wrap("range model", rg.regress)
    return rg, clk


def run(rg, clk, frames) -> dict:
    """Every frame ranged once (after one warm-up): per-part and whole-path times."""
    rg.range(frames[0])
    clk.take()
    whole, parts, calls, found = [], {p: [] for p in PARTS}, {p: [] for p in PARTS}, 0
    for f in frames:
        t0 = time.perf_counter()
        r = rg.range(f)
        whole.append((time.perf_counter() - t0) * 1000.0)
        found += bool(r.found)
        ms, n = clk.take()
        for p in PARTS:
            parts[p].append(ms[p])
            calls[p].append(n[p])
    whole_a = np.asarray(whole)
    rest = whole_a - np.sum([parts[p] for p in PARTS], axis=0)
    out = {"frames": len(frames), "found": found, "whole_ms": summary_ms(whole_a), "parts": {}}
    for p, v in list(parts.items()) + [("rest", rest)]:
        v = np.asarray(v)
        out["parts"][p] = {"calls_per_frame": float(np.mean(calls[p])) if p in calls else None,
                           "median_ms": float(np.median(v)), "mean_ms": float(v.mean()),
                           "share_of_mean": float(v.mean() / whole_a.mean())}
    return out


def table(res: dict) -> str:
    rows = [[p, num(d["calls_per_frame"], 2) if d["calls_per_frame"] is not None else "",
             num(d["median_ms"]), num(d["mean_ms"]), f"{100 * d['share_of_mean']:.0f} %"]
            for p, d in res["parts"].items()]
    w = res["whole_ms"]
    rows.append(["**whole path**", "", num(w["median"]), num(w["mean"]),
                 f"p90 {num(w['p90'])}, p99 {num(w['p99'])}"])
    return md_table(["part", "calls / frame", "median ms", "mean ms", "share of the mean frame"], rows)


def training_split(report_path: str) -> dict:
    r = json.loads(Path(report_path).read_text())
    p = r.get("proposer") or {}
    total = float(r["seconds"])
    pn = p.get("patch_net") or {}
    # trained in its own process while the proposer trained (round 20 on): its wall-time share is the wait after it
    patch = pn.get("seconds_after_proposer") if pn.get("concurrent") else pn.get("seconds")
    parts = {"render proposer scenes": p.get("seconds_render"), "train proposer": p.get("seconds_train"),
             (f"train patch network (beyond the proposer's time: trained beside it, {pn.get('seconds')} s in all)"
              if pn.get("concurrent") else "train patch network"): patch}
    known = sum(v for v in parts.values() if v)
    parts["the rest (range model's scenes through the detector, its fit, export)"] = total - known
    return {"total_s": total, "parts_s": parts, "proposer_steps": p.get("steps"),
            "patch_steps": (p.get("patch_net") or {}).get("steps")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--frames", type=int, default=150, help="held-out frames with the marker (default 150)")
    ap.add_argument("--absent", type=int, default=150, help="frames without it (default 150)")
    ap.add_argument("--hfov", type=float, default=62.0)
    ap.add_argument("--own-marker", action="store_true",
                    help="render the model file's own template and size (a tag model) instead of the default marker")
    ap.add_argument("--report", help="a training run's report.json: its time split too")
    ap.add_argument("--json", help="also write the numbers as JSON here")
    args = ap.parse_args()
    if args.frames < 1 or args.absent < 0:
        ap.error("--frames must be >= 1 and --absent >= 0")

    rg, clk = instrumented(args.model, args.hfov)
    if args.own_marker:
        tpl, w_m, h_m = rg.info.template, rg.marker.width_m, rg.marker.height_m
    else:
        tpl, marker = default_marker()
        w_m, h_m = marker.width_m, marker.height_m
    cfg = heldout_config(hfov_deg=(args.hfov, args.hfov))
    present, _ = render_set(tpl, w_m, h_m, cfg, args.frames, SEED_FRAMES, "frames")
    out = {"benchmark": "bench_breakdown", "model": args.model, "host": host_info(),
           "present": run(rg, clk, present)}
    print(f"## With the marker ({args.frames} held-out frames, {out['present']['found']} found)\n")
    print(table(out["present"]))
    if args.absent:
        absent, _ = render_set(tpl, w_m, h_m, heldout_config(
            hfov_deg=(args.hfov, args.hfov), absent_fraction=1.0), args.absent, SEED_ABSENT, "absent frames")
        out["absent"] = run(rg, clk, absent)
        print(f"\n## Without it ({args.absent} frames, {out['absent']['found']} false alarms)\n")
        print(table(out["absent"]))
    if args.report:
        out["training"] = tr = training_split(args.report)
        print(f"\n## Training ({tr['total_s']:.0f} s)\n")
        print(md_table(["stage", "seconds", "share"],
                       [[k, num(v, 1), f"{100 * v / tr['total_s']:.0f} %"] for k, v in tr["parts_s"].items()]))
    if args.json:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
