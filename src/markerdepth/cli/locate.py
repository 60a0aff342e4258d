"""``markerdepth locate``: the camera's position in a room from markers of known position."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ._camera import add_camera_args, camera_from_args

HELP = """Range every marker of the room map in one image (one model per marker, matched by
the model's marker name) and locate the camera: weighted least squares on the ranges of
three or more markers (plus the angles between them where the runtime gives directions),
or the full pose from one marker of known orientation. Robust to one wrong marker.
Prints JSON: position_m [x, y, z], sigma_m, covariance_m2, markers_used, markers_rejected,
method, and per marker what was seen. The room-map format is in docs/trajectories.md;
markers with a "model" key there need no --model."""


def register(sub) -> None:
    p = sub.add_parser("locate", help="camera position from several markers of known position",
                       description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("image", metavar="IMAGE")
    p.add_argument("--map", required=True, metavar="ROOM.json", help="room map (markers' positions)")
    p.add_argument("--model", action="append", default=[], metavar="M.onnx",
                   help="a markerdepth ONNX file; repeat for each marker (default: the map's 'model' keys)")
    add_camera_args(p, "camera horizontal angle of view, degrees (no distortion; default: each model's)")
    p.add_argument("--no-bearings", action="store_true", help="use the ranges only, not the markers' directions")
    p.add_argument("--angle-sigma", type=float, default=0.003,
                   help="1-sigma of the angle between two markers' directions, radians (default 0.003)")
    p.add_argument("--out", help="also write the JSON to this file")
    p.add_argument("--threads", type=int, default=1, help="CPU threads (default 1)")
    p.add_argument("--detector", choices=("auto", "learned", "classical"), default="auto",
                   help="auto: the model's learned detector when it has one (fast), else keypoints; "
                        "classical: keypoints over the whole frame (default auto)")
    p.set_defaults(func=run)


def model_paths(room, models: list) -> list[Path]:
    """The --model files, or the map's 'model' entries (relative to the map file)."""
    from ..errors import InputError

    if models:
        return [Path(m) for m in models]
    base = room.path.parent if room.path else Path(".")
    paths = [base / m.model for m in room.markers if m.model]
    if not paths:
        raise InputError("no --model given and the room map names no 'model' for its markers")
    return paths


def run(args) -> int:
    from ..apps.locate import locate_camera, observation_from_result, read_room_map
    from ..atomic import atomic_write_text, check_output_file
    from ..config import check_positive
    from ..errors import InputError
    from ..formats.imageio import read_image
    from ..runtime.ranger import Ranger

    if args.out is not None:  # never over the image or the map (the models are checked once the map names them)
        check_output_file(args.out, inputs=[args.image, args.map, getattr(args, "camera", None)])
    room = read_room_map(args.map)
    if args.out is not None:
        check_output_file(args.out, inputs=model_paths(room, args.model))
    angle_sigma = check_positive(args.angle_sigma, "--angle-sigma")
    rangers = {}
    camera = camera_from_args(args)
    for mp in model_paths(room, args.model):
        r = Ranger(mp, hfov_deg=args.hfov, camera=camera, threads=args.threads, detector=args.detector)
        name = r.marker.name
        if room.get(name) is None:
            raise InputError(f"{mp}: its marker {name!r} is not in {args.map} "
                             f"(markers: {', '.join(m.name for m in room.markers)})")
        if name in rangers:
            raise InputError(f"{mp}: a second model for marker {name!r}")
        rangers[name] = r
    img = read_image(args.image, gray=not any(r.wants_colour for r in rangers.values()))
    seen, obs = {}, []
    for name, r in rangers.items():
        res = r.range(img, name=str(args.image))
        seen[name] = {k: getattr(res, k) for k in ("found", "range_m", "range_sigma_m", "score", "corners_px")}
        o = observation_from_result(name, res)
        if o is not None:
            obs.append(o)
    result = locate_camera(room, obs, use_bearings=not args.no_bearings, angle_sigma_rad=angle_sigma)
    out = {"image": str(args.image), **result.to_json(), "markers_seen": seen}
    text = json.dumps(out, indent=2, allow_nan=False)
    print(text)
    if args.out:
        atomic_write_text(args.out, text + "\n")
    print(f"markerdepth locate: {len(obs)} of {len(rangers)} markers found, method {result.method}",
          file=sys.stderr)
    return 0
