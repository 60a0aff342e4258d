"""``markerdepth track``: follow the marker through a video or a folder of frames."""
from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
from pathlib import Path

from ._camera import add_camera_args, camera_from_args

SMOOTH_DEFAULT = "poly"

HELP = """Range the marker in every frame of a video (OpenCV) or a folder of frames, then
turn the frames into a path: by default each frame's pose is fused with its neighbours'
(temporal pose fusion: a smooth-motion fit to the corners of the frames about it, which
resolves the planar pose ambiguity and cuts the lateral error of near face-on views), the
GFV paper's adaptive sigma gate rejects frames whose corners disagree with that motion, and
the kept frames are smoothed.

Writes into DIR:
  frames.jsonl     one result per frame, each frame's own measurement (infer's fields plus
                   "frame"; unreadable frames get "error"), written as the frames come into
                   frames.jsonl.partial and moved into place when all are ranged: Ctrl-C
                   keeps the partial file
  trajectory.csv   frame, found, inlier, x_m, y_m, z_m, xs_m, ys_m, zs_m, sx_m, sy_m, sz_m, reason
                   --mode camera: the camera in the marker's frame (origin at its centre,
                   x right along its width, y down its height, z out of its face towards
                   the camera); --mode object: the marker's centre in the camera's frame.
                   x/y/z: the frame's (fused) position; xs/ys/zs: the smoothed path (empty
                   where undefined); sx/sy/sz: the position's 1-sigma per axis (fusion only);
                   reason: why a frame is not kept (empty when kept)
  trajectory_gfv.csv  the GFV paper's pan-only formulas on the same frames (baseline;
                   camera mode only)
  trajectory.png   top view (x against z): kept, rejected and smoothed points (with
                   matplotlib, the train or plots extra; skipped with a note without it)
  summary.json     fusion (window, degree, residual scale, pose flips resolved), chosen gate,
                   rejection rate per gate, why frames were not kept, smoothing, counts
Memory stays constant over long videos (frames are read one at a time)."""


def register(sub) -> None:
    p = sub.add_parser("track", help="trajectory of the camera (or the marker) through a video",
                       description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", metavar="VIDEO_OR_FRAME_FOLDER")
    p.add_argument("--model", required=True, help="markerdepth ONNX file")
    add_camera_args(p, "camera horizontal angle of view, degrees (no distortion; default: the model's)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--mode", choices=("camera", "object"), default="camera",
                   help="camera: camera moving, marker fixed (default); object: camera fixed, marker moving")
    p.add_argument("--fusion", choices=("window", "none"), default="window",
                   help="window: each frame's pose fitted to the corners of the frames about it under a smooth "
                        "motion (temporal pose fusion; the gate judges each frame's corners against that motion); "
                        "none: each frame's own pose and the GFV paper's gate on positions (default window)")
    p.add_argument("--fusion-window", type=int, default=31, help="frames per fusion window (default 31)")
    p.add_argument("--fusion-degree", type=int, default=3,
                   help="degree of the motion polynomial over a fusion window, 0-3 (default 3)")
    p.add_argument("--smooth", default=SMOOTH_DEFAULT,
                   help=f"ma:N (moving average of N frames), poly, or none (default {SMOOTH_DEFAULT})")
    p.add_argument("--gates", default=None,
                   help="gates to try (z of each frame's residuals), the tightest rejecting at most --max-reject is used; "
                        "default 8 with fusion (measured: docs/trajectories.md), the GFV paper's 3,4,5,6 with "
                        "--fusion none; 3,4,5,6 with fusion is the paper's rule on the fused residuals")
    p.add_argument("--sigma-floor", type=float, default=0.003,
                   help="--fusion none: the gate's sigma is at least this fraction of the distance (the ranging precision; "
                        "default 0.003; 0 = the paper's plain robust sigma)")
    p.add_argument("--max-reject", type=float, default=0.07,
                   help="largest acceptable rejection rate of a gate (default 0.07)")
    p.add_argument("--window", type=int, default=15,
                   help="--fusion none: frames in the running fit of the gate (default 15)")
    p.add_argument("--rotation-window", type=int, default=3,
                   help="--fusion none, camera mode: smooth the marker's rotation over +-N frames before computing the camera's "
                        "position (near face-on, the rotation from four corners is ill-conditioned): fewer frames "
                        "lost to the gate; 0 = per-frame rotations (default 3)")
    p.add_argument("--max-frames", type=int, help="stop after this many frames")
    p.add_argument("--threads", type=int, default=1, help="CPU threads (default 1)")
    p.add_argument("--detector", choices=("auto", "learned", "classical"), default="auto",
                   help="auto: the model's learned detector when it has one (fast), else keypoints; "
                        "classical: keypoints over the whole frame (default auto)")
    p.add_argument("--no-plot", action="store_true", help="skip trajectory.png")
    p.set_defaults(func=run)


def _fmt(v) -> str:
    return "" if v is None or not math.isfinite(v) else f"{v:.6f}"


def write_csv(path: Path, frames, found, inlier, raw, smooth, sigma=None, reasons=None) -> None:
    """``trajectory.csv``'s columns (see HELP); ``sigma: (N, 3)`` and ``reasons`` optional."""
    import numpy as np

    from ..atomic import atomic_write_text

    sigma = np.full_like(np.asarray(raw, float), np.nan) if sigma is None else sigma
    reasons = [""] * len(frames) if reasons is None else reasons
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["frame", "found", "inlier", "x_m", "y_m", "z_m", "xs_m", "ys_m", "zs_m", "sx_m", "sy_m", "sz_m",
                "reason"])
    for i in range(len(frames)):
        w.writerow([int(frames[i]), int(bool(found[i])), int(bool(inlier[i]))]
                   + [_fmt(float(v)) for v in raw[i]] + [_fmt(float(v)) for v in smooth[i]]
                   + [_fmt(float(v)) for v in sigma[i]] + [reasons[i]])
    atomic_write_text(path, buf.getvalue())


def plot_top_view(path: Path, raw, inlier, rejected, smooth, mode: str) -> None:
    """Top view (x against z) of the raw, rejected and smoothed points (matplotlib Agg)."""
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..atomic import atomic_write_bytes

    fig, ax = plt.subplots(figsize=(6.4, 5.2), dpi=100)
    ax.scatter(raw[inlier, 0], raw[inlier, 2], s=6, c="tab:blue", alpha=0.6, label=f"kept ({int(inlier.sum())})")
    ax.scatter(raw[rejected, 0], raw[rejected, 2], s=22, marker="x", c="tab:red", label=f"rejected ({int(rejected.sum())})")
    ok = np.all(np.isfinite(smooth), axis=1)
    if ok.any():
        ax.plot(smooth[ok, 0], smooth[ok, 2], "-", c="k", lw=1.5, label="smoothed")
    if mode == "camera":
        ax.plot([0], [0], "s", c="tab:green", ms=8, label="marker")
        ax.set_title("camera in the marker's frame (top view)")
        ax.set_ylabel("z (m, out of the marker's face)")
    else:
        ax.plot([0], [0], "^", c="tab:green", ms=8, label="camera")
        ax.set_title("marker in the camera's frame (top view)")
        ax.set_ylabel("z (m, along the optical axis)")
    ax.set_xlabel("x (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _plot(path, traj, mode: str) -> None:
    """The top view, when matplotlib is installed (the train / plots extra; a device install
    has none: then a note on stderr)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print("markerdepth track: no plot (matplotlib is not installed: pip install 'markerdepth[plots]')",
              file=sys.stderr)
        return
    plot_top_view(path, traj.raw, traj.gate.inlier, traj.gate.rejected, traj.smoothed, mode)


def _checked_options(args):
    """Every numeric option's range checked before any work; returns the parsed gates."""
    from ..apps.trajectory import parse_gates, parse_smooth
    from ..errors import InputError

    gates = None if args.gates is None else parse_gates(args.gates)
    parse_smooth(args.smooth)
    if not 0.0 <= args.sigma_floor < 1.0:
        raise InputError(f"--sigma-floor: {args.sigma_floor} must be within 0-1 (a fraction of the distance)")
    if not 0.0 <= args.max_reject <= 1.0:
        raise InputError(f"--max-reject: {args.max_reject} must be between 0 and 1")
    if args.window < 3:
        raise InputError(f"--window: {args.window} must be at least 3 frames")
    if args.fusion_window < 3:
        raise InputError(f"--fusion-window: {args.fusion_window} must be at least 3 frames")
    if not 0 <= args.fusion_degree <= 3:
        raise InputError(f"--fusion-degree: {args.fusion_degree} must be 0-3")
    if args.rotation_window < 0:
        raise InputError(f"--rotation-window: {args.rotation_window} must be 0 or more frames")
    return gates


def run(args) -> int:
    import numpy as np

    from ..apps.tracking import gfv_path, range_sequence, track_path
    from ..atomic import atomic_write_text, check_output_dir, json_safe, results_writer
    from ..errors import InputError
    from ..formats.video import open_frames
    from ..progress import Progress
    from ..runtime.ranger import Ranger

    gates = _checked_options(args)
    from pathlib import Path

    # trajectory.png written among the frames would be read back as a frame by the next run
    out = check_output_dir(args.out, input_dirs=[args.input] if Path(args.input).is_dir() else [])
    if out.exists() and not out.is_dir():
        raise InputError(f"--out: {out} exists and is not a folder")
    src = open_frames(args.input, max_frames=args.max_frames)
    ranger = Ranger(args.model, hfov_deg=args.hfov, camera=camera_from_args(args), threads=args.threads,
                    detector=args.detector)
    out.mkdir(parents=True, exist_ok=True)
    with results_writer(out / "frames.jsonl") as fh, Progress("track", len(src)) as bar:
        def on_frame(res: dict, error: str | None) -> None:
            if error is not None:
                print(f"markerdepth track: {error}", file=sys.stderr)
            fh.write(json.dumps(res, allow_nan=False) + "\n")
            bar.update()

        seq = range_sequence(ranger, src, on_frame)
    if not len(seq.log):
        raise InputError(f"{args.input}: no frames could be read")
    cam, n_err = seq.camera, seq.n_errors
    intr = cam.intrinsics if cam is not None else np.array([1.0, 1.0, 0.0, 0.0])
    tr = track_path(seq.log, intr, ranger.marker.width_m, ranger.marker.height_m, mode=args.mode, fusion=args.fusion,
                    fusion_window=args.fusion_window, fusion_degree=args.fusion_degree, gates=gates,
                    max_reject=args.max_reject, smooth=args.smooth, window=args.window,
                    sigma_floor=args.sigma_floor, rotation_window=args.rotation_window)
    traj = tr.trajectory
    f, raw = traj.frames, traj.raw
    found = np.all(np.isfinite(raw), axis=1)
    write_csv(out / "trajectory.csv", f, found, traj.gate.inlier, raw, traj.smoothed, tr.sigma_m, tr.reasons)
    gfv = gfv_path(seq, ranger.marker.width_m, ranger.marker.height_m, found) if args.mode == "camera" else None
    if gfv is not None:
        write_csv(out / "trajectory_gfv.csv", f, found, found, gfv, np.full_like(raw, np.nan))
    if not args.no_plot:
        _plot(out / "trajectory.png", traj, args.mode)
    summary = tr.summary()
    summary.update(mode=args.mode, model=str(args.model), input=str(args.input), source=src.kind,
                   frames_expected=src.expected, frames_read=src.n_read, ended_early=src.ended_early,
                   n_errors=n_err, detector=ranger.detector_kind)
    atomic_write_text(out / "summary.json", json.dumps(json_safe(summary), indent=2, allow_nan=False) + "\n")
    g = traj.gate
    msg = (f"markerdepth track: {src.n_read} frames, marker found in {int(found.sum())}, gate {g.chosen_gate:g} sigma "
           f"rejected {int(g.rejected.sum())} ({100 * g.rates[g.chosen_gate]:.1f} %), {n_err} unreadable")
    if src.ended_early:
        msg += f"; the video ended early ({src.n_read} of {src.expected} announced frames)"
    print(msg, file=sys.stderr)
    return 0
