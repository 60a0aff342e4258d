"""``markerdepth calibrate``: a camera file from photos of a calibration board, or from the
marker's own captured frames at known ranges (torch-free)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..errors import InputError, MarkerDepthError

HELP = """\
Calibrate the camera and write a camera file for --camera (OpenCV FileStorage: YAML for
.yaml/.yml, JSON for .json, XML for .xml; the keys cv2.calibrateCamera users write).

From photos of a calibration board (10-20 photos; tilt the board 20-45 deg in several
directions and put it near every corner of the image; keep it flat and sharp):
  chessboard  --cols/--rows count INNER corners (a board of 10 x 7 squares is 9 x 6)
  charuco     --cols/--rows count SQUARES; also --marker-m and --dictionary
  Photos that cannot be read or show no board are listed and skipped.
  Lens models (--lens): standard = k1 k2 p1 p2 k3 (OpenCV's default), no-k3 (k3 held at 0),
  rational (8 coefficients, wide angle), fisheye (cv2.fisheye: k1..k4).

From the marker's own photos at measured ranges (--captures labels.jsonl: image, range_m to
the marker's centre and corners_px, or --model to find the corners): fits f (fx = fy) and,
where the frames constrain them, the principal point (>= 6 frames, tilted in both directions)
and k1 (corners far from the centre), with 1-sigma uncertainties; the others are held.

Refused (exit 2, saying why): fewer than 3 usable views; RMS reprojection error above
--max-rms (1 px for boards, 2 px for captures); a focal length uncertain by more than 2 %;
the principal point outside the image or (boards) uncertain by more than 5 % of the image;
fx/fy more than 10 % apart; a lens model that folds back inside the image. See docs/camera.md.

examples:
  markerdepth calibrate --board chessboard --cols 9 --rows 6 --square-m 0.025 photos/ --out camera.yaml
  markerdepth calibrate --board charuco --cols 7 --rows 5 --square-m 0.04 --marker-m 0.03 \\
      --dictionary DICT_5X5_100 photos/*.jpg --out camera.json --json
  markerdepth calibrate --captures captured/labels.jsonl --width-m 0.40 --height-m 0.30 --out camera.yaml
  markerdepth calibrate --captures captured/labels.jsonl --model run/marker.onnx --out camera.yaml
  markerdepth infer --model run/marker.onnx --camera camera.yaml frames/
"""

_TRI = {"auto": None, "yes": True, "no": False}


def register(sub) -> None:
    p = sub.add_parser("calibrate", help="camera file from board photos or captured frames at known ranges",
                       description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("inputs", nargs="*", metavar="IMAGES_OR_FOLDERS", help="board photos and/or folders of them")
    src = p.add_argument_group("board photos")
    src.add_argument("--board", choices=("chessboard", "charuco"), help="the calibration target in the photos")
    src.add_argument("--cols", type=int, help="chessboard: inner corners across; charuco: squares across")
    src.add_argument("--rows", type=int, help="chessboard: inner corners down; charuco: squares down")
    src.add_argument("--square-m", type=float, help="side of one square, metres")
    src.add_argument("--marker-m", type=float, help="charuco: side of the ArUco markers, metres")
    src.add_argument("--dictionary", default="DICT_5X5_100",
                     help="charuco: cv2.aruco dictionary (default DICT_5X5_100)")
    src.add_argument("--legacy", action="store_true", help="charuco: board made by OpenCV < 4.6 (legacy pattern)")
    src.add_argument("--lens", choices=("standard", "no-k3", "rational", "fisheye"), default="standard",
                     help="distortion model (default standard: k1 k2 p1 p2 k3)")
    cap = p.add_argument_group("captured frames of the marker")
    cap.add_argument("--captures", metavar="LABELS.jsonl", help="frames at known ranges (range_m, corners_px)")
    cap.add_argument("--width-m", type=float, help="marker width, metres (default: marker.json beside the labels)")
    cap.add_argument("--height-m", type=float, help="marker height, metres")
    cap.add_argument("--model", help="find the corners with this markerdepth ONNX file instead of corners_px")
    cap.add_argument("--fit-principal-point", choices=tuple(_TRI), default="auto",
                     help="auto (default): where the frames constrain it; yes / no: force")
    cap.add_argument("--fit-k1", choices=tuple(_TRI), default="auto", help="auto (default), yes or no")
    p.add_argument("--max-rms", type=float, help="refuse above this RMS reprojection error, px "
                                                 "(default 1 for boards, 2 for captures)")
    p.add_argument("--out", required=True, help="camera file to write (.yaml, .yml, .json or .xml)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=run)


def check_writable(path, inputs=()) -> Path:
    """Refuse an output path that is no camera file or cannot be written, before any work."""
    from ..atomic import check_output_file

    p = Path(path)
    if p.suffix.lower() not in (".yaml", ".yml", ".json", ".xml"):
        raise InputError(f"--out {p}: a camera file must end in .yaml, .yml, .json or .xml")
    return check_output_file(p, inputs=inputs)


def board_from_args(args):
    from ..geometry.calibration import Board

    missing = [n for n, v in (("--cols", args.cols), ("--rows", args.rows), ("--square-m", args.square_m)) if v is None]
    if missing:
        raise InputError(f"--board {args.board} needs {', '.join(missing)}")
    return Board(args.board, args.cols, args.rows, args.square_m, args.marker_m, args.dictionary, args.legacy)


def check_mode(args) -> None:
    """Exactly one of --board / --captures, and no option of the other one."""
    if bool(args.board) == bool(args.captures):
        raise InputError("give either --board (with photos of the board) or --captures LABELS.jsonl")
    if args.board:
        stray = [n for n, v in (("--model", args.model), ("--width-m", args.width_m), ("--height-m", args.height_m))
                 if v is not None]
        stray += [n for n, v in (("--fit-principal-point", args.fit_principal_point), ("--fit-k1", args.fit_k1))
                  if v != "auto"]
    else:
        stray = ["--lens"] if args.lens != "standard" else []
        stray += [n for n, v in (("--cols", args.cols), ("--rows", args.rows), ("--square-m", args.square_m),
                                 ("--marker-m", args.marker_m)) if v is not None]
    if stray:
        raise InputError(f"{', '.join(stray)}: not an option of --{'board' if args.board else 'captures'}")


def run(args) -> int:
    check_mode(args)
    out = check_writable(args.out, inputs=[getattr(args, "captures", None), getattr(args, "model", None)])
    if args.max_rms is not None and not args.max_rms > 0:
        raise InputError(f"--max-rms: {args.max_rms} must be a positive number of pixels")
    result = run_board(args) if args.board else run_captures(args)
    from ..geometry.camera import save_camera_file

    save_camera_file(result.camera, out, result.rms_px, _file_extras(result))
    print(json.dumps(result.to_json(), allow_nan=False) if args.json else format_result(result))
    print(f"markerdepth calibrate: wrote {out}", file=sys.stderr)
    return 0


def run_board(args):
    from ..formats.labels import expand_image_inputs
    from ..geometry.calibration import BoardLimits, calibrate_board

    if not args.inputs:
        raise InputError("--board: give the photos of the board (files and/or folders)")
    board = board_from_args(args)
    paths = expand_image_inputs(args.inputs, keep_missing=True)  # a missing photo is one of the rejected, listed
    if not paths:
        raise InputError(f"no images in {', '.join(args.inputs)}")
    limits = BoardLimits() if args.max_rms is None else BoardLimits(max_rms_px=args.max_rms)
    return calibrate_board(paths, board, args.lens, limits)


def run_captures(args):
    from ..geometry.calibration import CaptureOptions, calibrate_from_captures

    if args.inputs:
        raise InputError("--captures takes its images from the labels file; drop the image arguments")
    ranger = None
    if args.model:
        from ..runtime.ranger import Ranger

        ranger = Ranger(args.model, check_shape=False)  # the model's camera is what is being calibrated
    width_m, height_m = marker_size(args, ranger)
    frames, rejected = load_captures(args.captures, ranger)
    if not frames:
        raise InputError(f"{args.captures}: no usable frames." + _why(rejected))
    opts = CaptureOptions() if args.max_rms is None else CaptureOptions(max_rms_px=args.max_rms)
    try:
        res = calibrate_from_captures([f[1] for f in frames], [f[2] for f in frames], frames[0][3], width_m, height_m,
                                      names=[f[0] for f in frames], fit_principal_point=_TRI[args.fit_principal_point],
                                      fit_k1=_TRI[args.fit_k1], options=opts)
    except InputError as e:
        raise InputError(str(e) + _why(rejected)) from None
    import dataclasses

    return dataclasses.replace(res, rejected=rejected)


def _why(rejected: dict) -> str:
    if not rejected:
        return ""
    items = list(rejected.items())
    return " Skipped: " + "; ".join(f"{Path(k).name}: {v}" for k, v in items[:3]) + (
        f"; and {len(items) - 3} more" if len(items) > 3 else "")


def marker_size(args, ranger) -> tuple[float, float]:
    """``--width-m/--height-m``, else marker.json beside the labels, else the model's marker."""
    from ..formats.labels import make_marker_spec, read_marker_json

    if (args.width_m is None) != (args.height_m is None):
        raise InputError("give both --width-m and --height-m")
    if args.width_m is not None:
        m = make_marker_spec("marker", args.width_m, args.height_m)
    elif (Path(args.captures).parent / "marker.json").is_file():
        m = read_marker_json(Path(args.captures).parent / "marker.json")
    elif ranger is not None:
        m = ranger.marker
    else:
        raise InputError("--captures: give the marker's --width-m and --height-m (no marker.json beside the labels)")
    return m.width_m, m.height_m


def load_captures(labels, ranger) -> tuple[list, dict]:
    """``([(name, corners (4, 2), range_m, (W, H)), ...], rejected)`` from a labels file:
    ``corners_px`` of each line, or the ``ranger``'s detection in its image. Frames of another
    size than the most common one are rejected (one calibration, one image size)."""
    from collections import Counter

    from ..formats.labels import read_labels, relpath

    frames, rejected = [], {}
    base = Path(labels).parent
    for rec in read_labels(labels, require_range=True):
        if rec.absent:
            continue
        name = relpath(rec.image, base)
        try:
            corners, size = _frame(rec, ranger)
        except MarkerDepthError as e:
            msg = str(e)
            rejected[name] = msg.split(": ", 1)[1] if msg.startswith(str(rec.image) + ": ") else msg
            continue
        frames.append((name, corners, rec.range_m, size))
    if frames:
        common = Counter(f[3] for f in frames).most_common(1)[0][0]
        for f in frames:
            if f[3] != common:
                rejected[f[0]] = f"image is {f[3][0]}x{f[3][1]}, most frames are {common[0]}x{common[1]}"
        frames = [f for f in frames if f[3] == common]
    return frames, rejected


def _frame(rec, ranger):
    """``(corners (4, 2), (W, H))`` of one label line."""
    import numpy as np

    from ..formats.imageio import read_image

    if ranger is not None:
        img = read_image(rec.image, gray=not ranger.wants_colour)
        det = ranger.detect(img)
        if not det.found:
            raise InputError(f"marker not found ({det.reason or 'no detection'})")
        return np.asarray(det.corners, np.float64).reshape(4, 2), (img.shape[1], img.shape[0])
    c = rec.get("corners_px")
    if c is None:
        raise InputError("no corners_px (give --model to find the marker)")
    try:
        c = np.asarray(c, np.float64).reshape(4, 2)
    except (TypeError, ValueError):
        raise InputError(f"line {rec.line}: corners_px must be 4 [x, y] pairs") from None
    w, h = rec.get("width"), rec.get("height")
    if isinstance(w, int) and isinstance(h, int) and not isinstance(w, bool):
        return c, (w, h)
    img = read_image(rec.image, gray=True)
    return c, (img.shape[1], img.shape[0])


def _file_extras(result) -> dict:
    """Keys written beside the camera into the file: how it was calibrated, 1-sigma deviations."""
    d = result.to_json()
    extra = {"calibration_method": d["method"], "calibration_views": len(result.per_view_errors_px)}
    if d["method"] == "board":
        extra["calibration_target"] = result.board.describe()
    for k, v in result.std.items():
        extra[f"std_{k}"] = float(v)
    return extra


def format_result(res) -> str:
    """A short human-readable table: RMS, the parameters with 1-sigma, per-view errors."""
    d = res.to_json()
    cam = res.camera
    lines = []
    if d["method"] == "board":
        lines.append(f"calibrated from {len(res.views)} of {len(res.views) + len(res.rejected)} photos "
                     f"({res.board.describe()}; lens {res.lens}; boards covered {res.coverage:.0%} of the image)")
    else:
        lines.append(f"calibrated from {len(res.per_view_errors_px)} captured frames (fitted {' '.join(res.fitted)})")
    lines.append(f"RMS reprojection error {res.rms_px:.3f} px" + (
        f"; ranges fit to {res.range_rms_rel:.2%} RMS" if d["method"] == "captures" else ""))
    lines.append(f"image {cam.width}x{cam.height}, hfov {cam.hfov_deg:.2f} deg")
    lines += _param_lines(res)
    lines.append("per view (RMS px):")
    lines += [f"  {e:7.3f}  {n}" for n, e in res.per_view_errors_px.items()]
    for n, why in res.rejected.items():
        lines.append(f"  rejected {n}: {why}")
    lines += [f"note: {n}" for n in res.notes]
    return "\n".join(lines)


def _param_lines(res) -> list[str]:
    """``name = value +- sigma`` lines; a parameter held fixed says why (captures model k1 only)."""
    cam = res.camera
    if cam.model == "fisheye":
        names = ("k1", "k2", "k3", "k4")
    else:
        names = ("k1",) if hasattr(res, "fitted") else ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
    dist = list(cam.dist) + [0.0] * (len(names) - len(cam.dist))
    vals = [("fx", cam.fx), ("fy", cam.fy), ("cx", cam.cx), ("cy", cam.cy)] + list(zip(names, dist))
    fixed = res.fixed if isinstance(res.fixed, dict) else {k: "held at 0" for k in res.fixed}
    std = dict(res.std)
    if "f" in std:
        std["fx"] = std["fy"] = std["f"]
    out = []
    for n, v in vals:
        unit = " px" if n in ("fx", "fy", "cx", "cy") else ""
        if n in std:
            out.append(f"  {n:>3} = {v:12.5f} +- {std[n]:.5f}{unit}")
        elif n in fixed:
            out.append(f"  {n:>3} = {v:12.5f}{unit}   fixed: {fixed[n]}")
        else:
            out.append(f"  {n:>3} = {v:12.5f}{unit}")
    return out
