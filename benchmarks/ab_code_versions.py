"""Issue 15's per-frame time of two versions of the runtime code, the same model file, the same
frames: another checkout's ``src/markerdepth`` (``--old-src``, e.g. a ``git worktree`` of the
previous commit) loaded beside this one and the two alternated frame by frame, on one thread.

The old package is copied to a temporary folder under another import name (``mdold``: the package
imports itself relatively, so the copy is self-contained for the runtime path) and both
``Ranger``\\s are built from the one ``--model``. Frames: ``--frames`` held-out scenes of the
model's own marker and camera (range 0.6-6 m scaled by its width / 0.40 m) and ``--absent`` ones
without it, ranged ``--passes`` times, the order of the two versions swapped every frame. Besides
the times (median, p90, p99, mean per version and their ratios), every frame's two results are
compared: found or not, and the largest corner difference.

    git worktree add /tmp/old HEAD~1
    python benchmarks/ab_code_versions.py --old-src /tmp/old/src/markerdepth --model RUN/marker.onnx \\
        [--frames 150] [--absent 100] [--passes 2] [--json OUT]
"""
from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # before NumPy / OpenCV / ONNX Runtime start their pools

import argparse  # noqa: E402
import importlib  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import host_info, md_table, num, render_set, heldout_config, write_json  # noqa: E402

cv2.setNumThreads(1)
SEED_FRAMES = 8_950_001  # bench_breakdown's seeds
SEED_ABSENT = 8_960_003


def old_ranger_class(old_src: Path, tmp: Path):
    """``Ranger`` of the package at ``old_src`` (a ``markerdepth`` source folder), imported as ``mdold``."""
    if not (old_src / "__init__.py").is_file() or not (old_src / "runtime" / "ranger.py").is_file():
        raise SystemExit(f"--old-src {old_src}: not a markerdepth source folder (no __init__.py / runtime/ranger.py)")
    shutil.copytree(old_src, tmp / "mdold", ignore=shutil.ignore_patterns("__pycache__"))
    sys.path.insert(0, str(tmp))
    return importlib.import_module("mdold.runtime.ranger").Ranger


def compare(old, new, frames, passes: int) -> dict:
    ts = {"old": [], "new": []}
    found = {"old": 0, "new": 0}
    mismatches, max_diff = 0, 0.0
    for p in range(passes):
        for i, f in enumerate(frames):
            res = {}
            for v in (("old", "new") if (i + p) % 2 == 0 else ("new", "old")):
                r = old if v == "old" else new
                t0 = time.perf_counter()
                res[v] = r.range(f)
                ts[v].append((time.perf_counter() - t0) * 1000.0)
                found[v] += bool(res[v].found)
            a, b = res["old"], res["new"]
            if a.found != b.found:
                mismatches += 1
            elif a.found:
                max_diff = max(max_diff, float(np.abs(np.asarray(a.corners_px) - np.asarray(b.corners_px)).max()))
    o, n = np.asarray(ts["old"]), np.asarray(ts["new"])

    def stats(x):
        return {"median": float(np.median(x)), "p90": float(np.percentile(x, 90)), "p99": float(np.percentile(x, 99)),
                "mean": float(x.mean())}
    return {"frames": len(frames), "passes": passes, "old_ms": stats(o), "new_ms": stats(n),
            "ratio_median": float(np.median(n) / np.median(o)), "ratio_mean": float(n.mean() / o.mean()),
            "found": found, "found_mismatches": mismatches, "max_corner_diff_px": max_diff}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old-src", required=True, type=Path, help="the other version's src/markerdepth folder")
    ap.add_argument("--model", required=True)
    ap.add_argument("--frames", type=int, default=150, help="held-out frames with the marker (default 150)")
    ap.add_argument("--absent", type=int, default=100, help="frames without it (default 100)")
    ap.add_argument("--passes", type=int, default=2, help="passes over the frames (default 2)")
    ap.add_argument("--json", help="also write the numbers as JSON here")
    args = ap.parse_args()
    if args.frames < 1 or args.absent < 0 or args.passes < 1:
        ap.error("--frames and --passes must be >= 1, --absent >= 0")
    from markerdepth.runtime.ranger import Ranger

    with tempfile.TemporaryDirectory() as tmp:
        old = old_ranger_class(args.old_src.resolve(), Path(tmp))(args.model, threads=1)
        new = Ranger(args.model, threads=1)
        tpl, m = new.info.template, new.marker
        tpl = tpl if tpl.ndim == 3 else cv2.cvtColor(tpl, cv2.COLOR_GRAY2BGR)
        cam = new.metadata["camera"]
        hfov = float(cam.get("hfov_deg") or cam.get("calibrated_hfov_deg") or 62.0)
        k = m.width_m / 0.40
        cfg = dict(hfov_deg=(hfov, hfov), range_m=(0.6 * k, 6.0 * k))
        sets = {"with the marker": render_set(tpl, m.width_m, m.height_m, heldout_config(**cfg), args.frames,
                                              SEED_FRAMES, "frames")[0]}
        if args.absent:
            sets["without it"] = render_set(tpl, m.width_m, m.height_m, heldout_config(absent_fraction=1.0, **cfg),
                                            args.absent, SEED_ABSENT, "absent frames")[0]
        for r in (old, new):  # warm-up: caches, the lazy keypoint index
            for f in sets["with the marker"][:5]:
                r.range(f)
        out = {"benchmark": "ab_code_versions", "model": args.model, "old_src": str(args.old_src), "host": host_info()}
        rows = []
        for name, frames in sets.items():
            res = out[name] = compare(old, new, frames, args.passes)
            rows.append([name, f"{res['frames']} x {res['passes']}", num(res["old_ms"]["median"]),
                         num(res["new_ms"]["median"]), num(res["ratio_median"], 3), num(res["ratio_mean"], 3),
                         f"{res['found']['old']} / {res['found']['new']}", res["found_mismatches"],
                         f"{res['max_corner_diff_px']:.2g}"])
    print(md_table(["frames", "frames x passes", "old ms median", "new ms median", "new / old median",
                    "new / old mean", "found old / new", "found differs", "max corner diff px"], rows))
    if args.json:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
