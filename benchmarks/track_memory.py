"""Issue 5 must-show: a 1000-frame 640x480 video processed by ``markerdepth track`` without
memory growth. Renders the video (a camera on a trolley path past the marker, MJPG AVI), runs
``track`` in a child process and samples its resident memory (VmRSS) every 0.5 s.

    python benchmarks/track_memory.py --model RUN/marker.onnx [--frames 1000]

Reports RSS after the first 10 % of the run, at the end, the peak, and the growth per 100
frames from a straight-line fit over the last 80 % of the samples.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))
from _common import rss_mb  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--out", default="/tmp/markerdepth_bench_memory")
    args = ap.parse_args()

    from markerdepth.geometry.camera import intrinsics_from_hfov
    from markerdepth.data_gen.render import SceneConfig, SceneRenderer
    from markerdepth.data_gen.sequences import look_at_poses, render_sequence, trolley_path, write_sequence

    out = Path(args.out)
    video = out / "video" / "trolley.avi"
    if not video.exists():
        tpl = cv2.imread(str(REPO / "src/markerdepth/assets/default_marker.png"), cv2.IMREAD_COLOR)
        cfg = SceneConfig(image_size=(640, 480), distractors=(1, 3), occlusion_prob=0.0)
        ren = SceneRenderer(tpl, 0.40, 0.30, cfg, seed=0)
        poses = look_at_poses(trolley_path(args.frames, depth_m=1.8, half_width_m=0.7))
        t0 = time.perf_counter()
        write_sequence(out / "video", render_sequence(ren, poses, intrinsics_from_hfov(62, 640, 480), seed=0),
                       video="trolley.avi", fps=25)
        print(f"rendered {args.frames} frames in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    cmd = [sys.executable, "-m", "markerdepth", "track", "--model", args.model, str(video),
           "--out", str(out / "track"), "--smooth", "ma:3"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    samples = []
    while proc.poll() is None:
        r = rss_mb(proc.pid)
        if r is not None:
            samples.append((time.perf_counter() - t0, r))
        time.sleep(0.5)
    err = proc.stderr.read()
    if proc.returncode:
        print(err, file=sys.stderr)
        return proc.returncode
    wall = time.perf_counter() - t0
    t = np.array([s[0] for s in samples])
    m = np.array([s[1] for s in samples])
    tail = t >= 0.2 * wall
    slope = np.polyfit(t[tail], m[tail], 1)[0] if tail.sum() > 3 else float("nan")
    frames_per_s = args.frames / wall
    summ = json.loads((out / "track" / "summary.json").read_text())
    res = {"frames": summ["frames_read"], "found": summ["n_found"], "wall_s": round(wall, 1),
           "rss_mb_at_10pct": round(float(m[t >= 0.1 * wall][0]), 1), "rss_mb_end": round(float(m[-1]), 1),
           "rss_mb_peak": round(float(m.max()), 1),
           "rss_growth_mb_per_100_frames": round(float(slope / frames_per_s * 100), 3), "samples": len(m)}
    print(json.dumps(res, indent=2))
    (out / "result.json").write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
