"""``markerdepth train``: learn a marker from its template and export ``RUN/marker.onnx``."""
from __future__ import annotations

import argparse
from pathlib import Path

from ..contract import PRECISIONS
from ..errors import InputError
from ._camera import add_camera_args, camera_from_args
from . import _args

MAX_WORKERS = 64

HELP = """Train the learned detector (a proposer network on 320x240 scenes and a patch network
that sharpens its corners), render synthetic scenes of the marker, run that detector on them,
train the range regressor (physics-started MLP with uncertainty), validate on held-out scenes
beside the thesis' power fit, and export one self-contained ONNX file (range model and
detector networks) with a training report. About 13 minutes on 2 cores with the defaults
(769 s measured alone on a 2-core AMD EPYC, round 22; 620 s with --proposer-init generic,
round 25).

The camera must be known one way or the other:
  --camera FILE              a camera file (ROS camera_info YAML, OpenCV YAML/JSON/XML from
                             cv2.calibrateCamera or `markerdepth calibrate`): the scenes are
                             rendered through its lens, so the networks see its distortion;
  --hfov DEG                 horizontal angle of view of the whole image (no distortion), or
  --captured LABELS.jsonl    3+ real photos at known ranges (labels.jsonl); their ranges fix
                             the camera's scale (the thesis' situation, no angle of view).

Writes RUN/marker.onnx, RUN/checkpoint.pt (the weights, for `markerdepth export`), RUN/report.md
and RUN/report.json.
"""


def register(sub) -> None:
    p = sub.add_parser("train", help="train a marker and export RUN/marker.onnx",
                       description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--template", required=True, help="template image of the marker (a photo or scan, fronto-parallel)")
    p.add_argument("--width-m", type=float, required=True, help="physical width of the marker, metres")
    p.add_argument("--height-m", type=float, required=True, help="physical height of the marker, metres")
    p.add_argument("--out", required=True, help="run folder to write (created)")
    p.add_argument("--name", help="marker name (default: the template's file name)")
    add_camera_args(p, "camera horizontal angle of view, degrees (1-179; no distortion, centred principal point)")
    p.add_argument("--image-size", default="640x480", help="camera image size WxH (default 640x480)")
    p.add_argument("--captured", action="append", default=[], metavar="LABELS.jsonl",
                   help="labels.jsonl of real photos at known ranges (repeatable)")
    p.add_argument("--seed", type=_args.seed, default=0, help="random seed, 0 or more (default 0)")
    p.add_argument("--n-train", type=int, default=2000, help="synthetic training scenes (default 2000)")
    p.add_argument("--n-val", type=int, default=400, help="synthetic validation scenes (default 400)")
    p.add_argument("--range-m", type=float, nargs=2, default=None, metavar=("MIN", "MAX"),
                   help="range span of the synthetic scenes, metres (default: 0.3 10 for a marker whose shorter "
                        "side is 0.3 m and a 62 deg camera 640 px wide, scaled by the shorter side times the "
                        "camera's focal length: the same image sizes for every marker and camera, from filling "
                        "the frame's width to a 16 px shorter side)")
    p.add_argument("--max-view-angle", type=float, default=60.0, help="largest view angle rendered, degrees (default 60)")
    p.add_argument("--backgrounds", help="folder of background photos to use besides procedural ones")
    p.add_argument("--epochs", type=int, default=300, help="training epochs (early stopping; default 300)")
    p.add_argument("--workers", type=int, default=2, help="render/detect worker processes (default 2)")
    p.add_argument("--no-proposer", action="store_true",
                   help="skip the learned detector (proposer and patch networks); the model then uses keypoints")
    p.add_argument("--proposer-scenes", type=int, default=6000,
                   help="320x240 scenes the proposer network is trained on (default 6000)")
    p.add_argument("--proposer-epochs", type=int, default=None,
                   help="proposer training epochs (default: 16 from random weights, 11 with --proposer-init "
                        "generic)")
    p.add_argument("--proposer-init", choices=("scratch", "generic"), default="scratch",
                   help="the proposer's starting weights: scratch (default: random weights, 16 epochs) or generic "
                        "(weights the package ships, trained once on 16 other planar objects; 11 epochs: training "
                        "620 s instead of 769 s, but measured on the default marker 283 and 289 of 300 held-out "
                        "frames found against 290 and 291 from scratch, two seeds each)")
    p.add_argument("--patch-steps", type=int, default=1000,
                   help="training steps of the patch network, 128 patches each (default 1000)")
    p.add_argument("--max-roll", type=float, default=45.0,
                   help="largest roll the detector networks are trained for, degrees (default 45). Any other "
                        "roll (a portrait camera, a marker upside down) is found by proposing again in the "
                        "frame turned by 90, 270 and 180 degrees when nothing is found as it is (see --fixed-roll)")
    p.add_argument("--fixed-roll", action="store_true",
                   help="do not look in turned frames (a camera that is never rolled by more than --max-roll: "
                        "faster on frames without the marker); the range model is then trained for --max-roll only")
    p.add_argument("--precision", choices=PRECISIONS, default="fp32",
                   help="the detector networks' weights in RUN/marker.onnx (default fp32; what fp16 and int8 "
                        "are and cost: `markerdepth export --help`, which rebuilds the file at another "
                        "precision later). RUN/checkpoint.pt keeps float32 weights")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..atomic import check_output_dir
    from ..formats.imageio import read_template
    from ..formats.labels import make_marker_spec
    from ..geometry.camera import check_hfov, parse_image_size
    from ..progress import Progress

    check_output_dir(args.out)  # before 13 minutes of training, not after
    template = read_template(args.template)
    marker = make_marker_spec(args.name or Path(args.template).stem, args.width_m, args.height_m)
    if args.hfov is not None:
        check_hfov(args.hfov)
    size = parse_image_size(args.image_size)
    if args.n_train < 100 or args.n_val < 40:
        raise InputError("--n-train must be at least 100 and --n-val at least 40")
    if args.proposer_epochs is None:  # the start's own number (torch-free import)
        from markerdepth.training.detector_nets import EPOCHS_BY_INIT

        args.proposer_epochs = EPOCHS_BY_INIT[args.proposer_init]
    if args.proposer_scenes < 200 or args.proposer_epochs < 1 or args.patch_steps < 20:
        raise InputError("--proposer-scenes must be at least 200, --proposer-epochs at least 1 "
                         "and --patch-steps at least 20")
    if args.proposer_scenes // 32 * args.proposer_epochs < 20:  # the one-cycle schedule's warm-up needs them
        raise InputError(f"--proposer-scenes {args.proposer_scenes} x --proposer-epochs {args.proposer_epochs} "
                         "give fewer than 20 training steps (32 scenes each); raise one of them")
    if args.epochs < 1:
        raise InputError(f"--epochs {args.epochs}: must be at least 1")
    if not 1 <= args.workers <= MAX_WORKERS:
        raise InputError(f"--workers {args.workers}: must be 1 to {MAX_WORKERS} (processes, each with its own memory)")
    if not 0 <= args.max_view_angle < 90:
        raise InputError(f"--max-view-angle {args.max_view_angle}: must be in [0, 90) degrees")
    if not 0 <= args.max_roll <= 180:
        raise InputError(f"--max-roll {args.max_roll}: must be between 0 and 180 degrees")
    if args.range_m is not None and not (0 < args.range_m[0] < args.range_m[1]):
        raise InputError(f"--range-m: need 0 < MIN < MAX, got {args.range_m[0]} {args.range_m[1]}")
    try:
        from markerdepth.training.detector_nets import ProposerOptions
        from markerdepth.training.pipeline import TrainOptions, run_training
    except ImportError as e:
        raise InputError(f"training needs the 'train' extra (pip install 'markerdepth[train]'): {e}") from None
    opt = TrainOptions(template_bgr=template, marker=marker, out_dir=Path(args.out), hfov_deg=args.hfov,
                       camera=camera_from_args(args),
                       image_size=size, captured=args.captured, seed=args.seed, n_train=args.n_train,
                       n_val=args.n_val, range_m=None if args.range_m is None else tuple(args.range_m),
                       max_view_angle_deg=args.max_view_angle,
                       background_dir=args.backgrounds, workers=max(1, args.workers), epochs=args.epochs,
                       proposer=not args.no_proposer, any_roll=not args.fixed_roll, precision=args.precision,
                       proposer_options=ProposerOptions(n_train=args.proposer_scenes, epochs=args.proposer_epochs,
                                                        max_roll_deg=args.max_roll, patch_steps=args.patch_steps,
                                                        seed=args.seed, init=args.proposer_init))
    run_training(opt, progress_factory=Progress)
    print(Path(args.out) / "report.md")
    print((Path(args.out) / "report.md").read_text(encoding="utf-8"))
    return 0
