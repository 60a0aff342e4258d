"""``markerdepth synth``: render labelled synthetic scenes of a marker (needs the train extra)."""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from ..errors import InputError
from ..geometry.camera import check_hfov, parse_image_size
from . import _args

MAX_SCENES = 10_000_000  # about 300 GB of 640 x 480 JPEGs

ASSETS = Path(__file__).resolve().parent.parent / "assets"

EPILOG = """\
examples:
  markerdepth synth --template clock.png --width-m 0.30 --height-m 0.30 --out synth/clock --n 5000
  markerdepth synth --out synth/default --n 100            # the bundled 0.40 x 0.30 m picture
  markerdepth synth --template tag.png --width-m 0.2 --height-m 0.2 --out synth/tag \\
      --hfov 70 --range-m 0.5 4 --backgrounds ~/photos/rooms --absent-fraction 0.1

The output folder gets scene_00000.jpg ..., labels.jsonl (one JSON object per image: range_m,
depth_m, view/tilt/pan/roll angles, corners_px TL TR BR BL, intrinsics, jpeg_quality ...),
template.png and marker.json. Scene k depends only on (--seed, k).
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "synth", help="render labelled synthetic scenes of a marker",
        description="Render photo-like 'camera images' of a planar marker in cluttered rooms with "
                    "exact labels (range, angles, corners), for training and testing.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--template", metavar="IMAGE",
                   help="the marker's template image (its outer boundary is the marker's outline); "
                        "default: the bundled 0.40 x 0.30 m picture")
    p.add_argument("--width-m", type=float, metavar="W", help="physical width of the marker, metres")
    p.add_argument("--height-m", type=float, metavar="H", help="physical height of the marker, metres")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created if needed)")
    p.add_argument("--n", type=int, default=100, help="number of scenes (default 100)")
    p.add_argument("--hfov", type=float, default=None, metavar="DEG",
                   help="horizontal angle of view of the camera, degrees (default 62; no distortion)")
    p.add_argument("--camera", metavar="FILE",
                   help="a real camera file (ROS camera_info YAML, OpenCV YAML/JSON/XML): its intrinsics, its "
                        "size and its lens; scenes are seen through the lens (labels: raw corners, fx fy cx cy dist)")
    p.add_argument("--image-size", default=None, metavar="WxH", help="image size (default 640x480, or the camera's)")
    p.add_argument("--seed", type=_args.seed, default=0, help="random seed, 0 or more (default 0)")
    p.add_argument("--range-m", type=float, nargs=2, default=None, metavar=("MIN", "MAX"),
                   help="camera-to-marker range, metres, sampled log-uniformly (default: train's, 0.3 10 for a "
                        "0.3 m shorter side at 62 deg and 640 px, scaled by the shorter side times the focal length)")
    p.add_argument("--max-view-angle", type=float, default=60.0, metavar="DEG",
                   help="largest angle between the marker's normal and the line of sight (default 60)")
    p.add_argument("--max-roll", type=float, default=180.0, metavar="DEG",
                   help="largest in-plane rotation, degrees (default 180: any)")
    p.add_argument("--face-on", action="store_true",
                   help="marker parallel to the image plane near the frame centre (thesis-like captures)")
    p.add_argument("--allow-cut", action="store_true", help="allow markers partly outside the frame")
    p.add_argument("--absent-fraction", type=float, default=0.0, metavar="F",
                   help="share of scenes without the marker, 0-1 (default 0)")
    p.add_argument("--backgrounds", metavar="DIR", help="folder of your own photos (jpg/png) used as backgrounds")
    p.add_argument("--name", help="marker name for marker.json (default: the template's file stem)")
    p.set_defaults(func=run)


def _marker_inputs(args):
    """Template path and (name, width, height), falling back to the bundled default marker."""
    from ..formats.labels import make_marker_spec

    if args.template is None:
        meta = json.loads((ASSETS / "default_marker.json").read_text(encoding="utf-8"))
        path = ASSETS / "default_marker.png"
        width = meta["width_m"] if args.width_m is None else args.width_m
        height = meta["height_m"] if args.height_m is None else args.height_m
        name = args.name or meta.get("name", "default_marker")
    else:
        if args.width_m is None or args.height_m is None:
            raise InputError("--width-m and --height-m are required with --template")
        path = Path(args.template)
        width, height = args.width_m, args.height_m
        name = args.name or path.stem
    return path, make_marker_spec(name, width, height)


def build_config(args, marker):
    """A ``SceneConfig`` from the parsed arguments for ``marker`` (a ``MarkerSpec``; raises ``InputError``
    on bad values)."""
    from markerdepth.data_gen.render import SceneConfig, check_config, default_range_m

    camera = None
    if args.camera is not None:
        if args.hfov is not None:
            raise InputError("give --camera FILE or --hfov DEG, not both")
        from ..geometry.camera import load_camera_file

        camera = load_camera_file(args.camera)
        if args.image_size is not None:
            camera = camera.scaled(*parse_image_size(args.image_size))
        hfov = camera.hfov_deg
    else:
        hfov = check_hfov(62.0 if args.hfov is None else args.hfov)
    size = camera.size if camera is not None else parse_image_size(args.image_size or "640x480")
    if args.range_m is None:  # train's default span
        from ..geometry.camera import focal_from_hfov

        fx = camera.fx if camera is not None else focal_from_hfov(hfov, size[0])
        lo, hi = default_range_m(marker.width_m, marker.height_m, fx)
    else:
        lo, hi = (float(v) for v in args.range_m)
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo <= 0 or hi < lo:
        raise InputError(f"--range-m: {lo} {hi} must be positive with MIN <= MAX")
    if not 0 <= args.max_view_angle < 90:
        raise InputError(f"--max-view-angle: {args.max_view_angle} must be in [0, 90)")
    if not 0 <= args.max_roll <= 180:
        raise InputError(f"--max-roll: {args.max_roll} must be in [0, 180]")
    if not 0 <= args.absent_fraction <= 1:
        raise InputError(f"--absent-fraction: {args.absent_fraction} must be between 0 and 1")
    if args.backgrounds is not None and not Path(args.backgrounds).is_dir():
        raise InputError(f"--backgrounds: {args.backgrounds} is not a folder")
    cfg = SceneConfig(image_size=size, hfov_deg=(hfov, hfov), camera=None if camera is None else camera.to_dict(),
                      range_m=(lo, hi),
                      max_view_angle_deg=float(args.max_view_angle), max_roll_deg=float(args.max_roll),
                      face_on=bool(args.face_on), allow_cut=bool(args.allow_cut),
                      absent_fraction=float(args.absent_fraction), background_dir=args.backgrounds)
    return check_config(cfg)


def run(args) -> int:
    if not 1 <= args.n <= MAX_SCENES:  # scene names, memory of the labels and the disk all assume fewer
        raise InputError(f"--n: {args.n} must be 1 to {MAX_SCENES:,} scenes")
    path, marker = _marker_inputs(args)
    from ..atomic import check_output_dir
    from ..formats.imageio import read_template

    try:  # the train extra; imported here so the CLI itself stays torch-free
        import torch

        from markerdepth.data_gen.dataset import write_synth_dataset
        from markerdepth.data_gen.render import SceneRenderer
    except ImportError as e:
        raise InputError(f"synth needs the 'train' extra (pip install 'markerdepth[train]'): {e}") from None
    # synth writes template.png and scenes: never into the template's or the backgrounds' folder
    out = check_output_dir(args.out, input_dirs=[Path(path).parent, args.backgrounds])
    old = sorted(out.glob("scene_*.jpg"))
    if (out / "labels.jsonl").exists() or old:
        # new scenes over an old dataset's, then an interrupt: the old labels would describe new images
        held = ([("labels.jsonl")] if (out / "labels.jsonl").exists() else []) + ([f"{len(old)} scene files"] if old else [])
        raise InputError(f"--out {out}: already holds a dataset ({', '.join(held)}); choose an empty folder or "
                         "remove them first")
    template = read_template(path)
    cfg = build_config(args, marker)

    from ..progress import Progress

    torch.set_num_threads(1)
    renderer = SceneRenderer(template, marker.width_m, marker.height_m, cfg, seed=args.seed)
    if renderer.photos is not None:
        for f, why in renderer.photos.skipped:
            print(f"markerdepth synth: warning: skipping background {why}", file=sys.stderr)
    with Progress("synth", args.n) as bar:
        labels = write_synth_dataset(args.out, template, marker, args.n, cfg, args.seed,
                                     progress=bar.update, renderer=renderer)
    print(f"wrote {args.n} scenes of {marker.name!r} ({marker.width_m} x {marker.height_m} m) to {labels}")
    return 0
