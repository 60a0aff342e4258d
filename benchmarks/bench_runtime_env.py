"""Issue 13: what the runtime costs before and around its frames, in whichever Python runs it.

* ``Ranger()`` construction time and resident memory after 100 frames: now (the keypoint
  fallback's template index built on first use) beside as before (built at construction,
  forced here with ``detector._index()``), each in a fresh process, alternately.
* Per-frame time with ``threads=1``, with NumPy's BLAS pool bounded (now) and not (as before:
  only OpenCV's and ONNX Runtime's pools were), each in a fresh process (the BLAS setting is
  process-wide), alternately. Run it once with NumPy 1.26 (multithreaded OpenBLAS) and once with
  NumPy 2 to compare the two; ``--blas-threads 16`` starts OpenBLAS with a 16-core machine's pool
  (on a 2-core machine the default pool is only 2 threads and hides most of the cost).

Frames: ``frames`` writes held-out scenes (needs the train extra) to a folder as PNG, so that a
runtime-only venv can time them:

    python benchmarks/bench_runtime_env.py frames --out /tmp/frames --n 100
    VENV/bin/python benchmarks/bench_runtime_env.py run --model run/marker.onnx --frames /tmp/frames
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import rss_mb  # noqa: E402


def child(args) -> None:
    """One measurement in this fresh process; prints one JSON line."""
    import cv2
    import numpy as np

    import markerdepth.runtime.ranger as rt

    if args.mode == "blas-unbounded":  # as before issue 13: OpenCV's pool only
        rt.limit_threads = lambda n: (cv2.setNumThreads(max(1, int(n))), {"opencv": n})[1]
    frames = [cv2.imread(str(p), cv2.IMREAD_COLOR) for p in sorted(Path(args.frames).glob("*.png"))[: args.n]]
    rss0 = rss_mb(os.getpid())
    t0 = time.perf_counter()
    r = rt.Ranger(args.model, hfov_deg=args.hfov, threads=1)
    if args.mode == "eager":
        r.detector._index()
    t_build = time.perf_counter() - t0
    rss_built = rss_mb(os.getpid())
    ms, found = [], 0
    for img in frames:
        t = time.perf_counter()
        found += bool(r.range(img)["found"])
        ms.append((time.perf_counter() - t) * 1000)
    print(json.dumps({"mode": args.mode, "construct_s": t_build, "rss_before_mb": rss0, "rss_built_mb": rss_built,
                      "rss_after_mb": rss_mb(os.getpid()), "frame_ms": ms, "found": found, "numpy": np.__version__,
                      "pools": r.thread_pools}))


def run(args) -> None:
    modes = ("lazy", "eager") if args.what == "construct" else ("blas-bounded", "blas-unbounded")
    res = {m: [] for m in modes}
    env = dict(os.environ)
    if args.blas_threads:  # a pool as large as a many-core machine's (NumPy 1.x starts one thread per core)
        env["OPENBLAS_NUM_THREADS"] = str(args.blas_threads)
    for i in range(args.repeat):
        for m in (modes if i % 2 == 0 else modes[::-1]):
            out = subprocess.run([sys.executable, __file__, "child", "--mode", m, "--model", args.model, "--frames",
                                  args.frames, "--n", str(args.n), "--hfov", str(args.hfov)],
                                 capture_output=True, text=True, check=True, env=env)
            res[m].append(json.loads(out.stdout.strip().splitlines()[-1]))
    import numpy as np

    print(f"Python {sys.version.split()[0]}, numpy {np.__version__}, {args.repeat} processes per mode, "
          f"{args.n} frames each" + (f", OPENBLAS_NUM_THREADS={args.blas_threads} at start" if args.blas_threads else "")
          + "\n")
    rows = []
    for m in modes:
        runs = res[m]
        fr = [v for r in runs for v in r["frame_ms"]]
        rows.append([m, f"{statistics.median(r['construct_s'] for r in runs) * 1000:.0f}",
                     f"{statistics.median(r['rss_built_mb'] for r in runs):.0f}",
                     f"{statistics.median(r['rss_after_mb'] for r in runs):.0f}",
                     f"{statistics.median(fr):.1f}", f"{np.percentile(fr, 99):.1f}",
                     f"{runs[0]['found']}/{len(runs[0]['frame_ms'])}", json.dumps(runs[0]["pools"])])
    base = statistics.median(v for r in res[modes[1]] for v in r["frame_ms"])
    now = statistics.median(v for r in res[modes[0]] for v in r["frame_ms"])
    print("| mode | Ranger() ms | RSS built MB | RSS after frames MB | frame median ms | frame p99 ms | found | pools |")
    print("|---|---|---|---|---|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    cb = statistics.median(r["construct_s"] for r in res[modes[1]])
    cn = statistics.median(r["construct_s"] for r in res[modes[0]])
    print(f"\nratios {modes[0]} / {modes[1]}: construction {cn / cb:.2f}, frame median {now / base:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"python": sys.version, "numpy": np.__version__, "runs": res}, indent=1))


def frames(args) -> None:
    import cv2

    from _common import default_marker, heldout_config, render_set

    tpl, marker = default_marker()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    imgs, _ = render_set(tpl, marker.width_m, marker.height_m, heldout_config(), args.n, 913_000_001, "frames")
    for i, img in enumerate(imgs):
        cv2.imwrite(str(out / f"frame_{i:04d}.png"), img)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("frames", help="write held-out frames as PNG (train extra)")
    f.add_argument("--out", required=True)
    f.add_argument("--n", type=int, default=100)
    for name in ("run", "child"):
        p = sub.add_parser(name)
        p.add_argument("--model", required=True)
        p.add_argument("--frames", required=True)
        p.add_argument("--n", type=int, default=100)
        p.add_argument("--hfov", type=float, default=62.0)
        if name == "run":
            p.add_argument("--what", choices=("construct", "threads"), default="construct")
            p.add_argument("--repeat", type=int, default=5)
            p.add_argument("--blas-threads", type=int, default=0,
                           help="start the children with OPENBLAS_NUM_THREADS=N (a many-core machine's pool on this one)")
            p.add_argument("--json")
        else:
            p.add_argument("--mode", required=True)
    args = ap.parse_args()
    {"frames": frames, "run": run, "child": child}[args.cmd](args)


if __name__ == "__main__":
    main()
