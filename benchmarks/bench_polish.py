"""What the refiner's polish costs and buys: the same model file's runtime path with the polish
(``RefineConfig.polish_pixels``, the default 2000) and without it (0), alternately timed on the
same held-out frames in one process and one thread: per-frame median / p90 ms and their ratio,
detection, and the corners' RMS error against the renderer's truth (median / p90 over the frames
both found).

    python benchmarks/bench_polish.py --model RUN/marker.onnx [--frames 150] [--json OUT]
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from _common import default_marker, heldout_config, md_table, num, render_set, summary_ms, write_json


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--hfov", type=float, default=62.0, help="the frames' and the ranger's angle of view (default 62)")
    ap.add_argument("--seed", type=int, default=915_000_001)
    ap.add_argument("--json", help="also write the table as JSON here")
    args = ap.parse_args()

    from markerdepth.detect.refine import RefineConfig
    from markerdepth.runtime.ranger import Ranger

    tpl, marker = default_marker()
    frames, labels = render_set(tpl, marker.width_m, marker.height_m,
                                heldout_config(hfov_deg=(args.hfov, args.hfov)), args.frames, args.seed, "frames")
    base = Ranger(args.model, hfov_deg=args.hfov, threads=1)
    variants = {"polish (default)": base,
                "no polish": Ranger(args.model, hfov_deg=args.hfov, threads=1,
                                    refine_config=RefineConfig(**{**base.info.refine_config.to_dict(), "polish_pixels": 0}))}
    for rg in variants.values():  # warm-up
        rg.range(frames[0])
    ms = {k: [] for k in variants}
    corners = {k: [] for k in variants}
    for img in frames:  # alternately, so that load on the machine falls on both alike
        for name, rg in variants.items():
            t0 = time.perf_counter()
            res = rg.range(img)
            ms[name].append((time.perf_counter() - t0) * 1000.0)
            corners[name].append(np.asarray(res["corners_px"], float) if res["found"] else None)
    both = [i for i in range(len(frames)) if all(corners[k][i] is not None for k in variants)
            and not labels[i].get("absent")]
    ref = summary_ms(ms["no polish"])["median"]
    rows, out = [], {"model": args.model, "frames": len(frames), "variants": {}}
    for name in variants:
        err = [float(np.sqrt(np.mean((corners[name][i] - np.asarray(labels[i]["corners_px"])) ** 2))) for i in both]
        t = summary_ms(ms[name])
        found = sum(c is not None for c in corners[name]) / len(frames)
        med, p90 = (float(np.median(err)), float(np.percentile(err, 90))) if err else (None, None)
        out["variants"][name] = {"ms": t, "found": found, "corner_rms_px_median": med, "corner_rms_px_p90": p90,
                                 "ratio_median": t["median"] / ref}
        rows.append([name, f"{t['median']:.2f}", f"{t['p90']:.2f}", f"{t['median'] / ref:.2f}", f"{100 * found:.1f} %",
                     num(med, 3), num(p90, 3)])
    print(f"{args.model}: {len(frames)} held-out frames, one thread, alternately timed; corners over the {len(both)} "
          f"frames both found\n")
    print(md_table(["variant", "ms median", "ms p90", "ratio (median)", "found", "corner RMS px median", "p90"], rows))
    if args.json:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
