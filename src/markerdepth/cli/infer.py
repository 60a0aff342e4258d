"""``markerdepth infer``: range images with an exported model (torch-free)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ._camera import add_camera_args, camera_from_args

HELP = """Find the marker in each image, measure its quadrilateral and range it with the
ONNX model. Writes one JSON line per image (fields: image, found, range_m, depth_m,
view_angle_deg, tilt_deg, pan_deg, corners_px, corner_sigma_px, score, range_sigma_m,
position_m, rotation; range_sigma_m includes the corners' own uncertainty, corner_sigma_px, where
the learned detector fixed them).
An image that cannot be read (or a path that does not exist) gets an "error" field and the run
goes on. --out is written as OUT.partial and moved into place when the run ends: an interrupted
run leaves OUT.partial (what was ranged so far, marked partial by its name) and never a
half-written OUT; a second run writing the same OUT meanwhile is refused.
Needs only numpy, opencv and onnxruntime."""


def register(sub) -> None:
    p = sub.add_parser("infer", help="range images with RUN/marker.onnx",
                       description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("inputs", nargs="+", metavar="IMAGES_OR_FOLDERS", help="image files and/or folders of images")
    p.add_argument("--model", required=True, action="append",
                   help="markerdepth ONNX file (from `markerdepth train`); repeat it to range several markers in "
                        "each image: one result line per image and marker, with a 'marker' field")
    add_camera_args(p, "camera horizontal angle of view, degrees (no distortion; default: the model's camera)")
    p.add_argument("--out", help="results file (JSON lines; default: standard output)")
    p.add_argument("--annotate", metavar="DIR", help="also write annotated copies of the images here")
    p.add_argument("--threads", type=int, default=1, help="CPU threads (default 1)")
    p.add_argument("--detector", choices=("auto", "learned", "classical"), default="auto",
                   help="auto: the model's learned detector when it has one (fast), else keypoints; "
                        "classical: keypoints over the whole frame (default auto)")
    p.set_defaults(func=run)


def annotate(image_path, results: list[dict], out_file: Path) -> None:
    """Draw each found quadrilateral (TL corner in red) with its range and sigma."""
    import cv2
    import numpy as np

    from ..atomic import atomic_write_bytes
    from ..formats.imageio import read_image

    img = read_image(image_path, gray=False).copy()
    texts = []
    for result in results:
        name = f"{result['marker']}: " if result.get("marker") else ""
        if result.get("found"):
            c = np.asarray(result["corners_px"], np.float64)
            cv2.polylines(img, [np.round(c * 4).astype(np.int32)], True, (0, 255, 0), 2, cv2.LINE_AA, shift=2)
            cv2.circle(img, tuple(np.round(c[0]).astype(int)), 4, (0, 0, 255), -1)
            text = f"{name}{result['range_m']:.3f} m +- {result['range_sigma_m']:.3f}  view {result['view_angle_deg']:.0f} deg"
            texts.append((text, (int(c[:, 0].min()), max(15, int(c[:, 1].min()) - 8))))
        else:
            texts.append((f"{name}marker not found", (10, 25 + 22 * len(texts))))
    for text, org in texts:
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    atomic_write_bytes(out_file, buf.tobytes())


def range_with_all(rangers, path) -> list[dict]:
    """Read ``path`` once and range it with every ranger; an unreadable file gives each an
    error entry."""
    from ..errors import MarkerDepthError
    from ..formats.imageio import read_image
    from ..runtime.ranger import empty_result

    try:
        img = read_image(path, gray=not any(r.wants_colour for r in rangers))
    except MarkerDepthError as e:
        return [empty_result(str(path), error=str(e)).to_dict() for _ in rangers]
    out = []
    for r in rangers:
        try:
            out.append(r.range(img, name=str(path)).to_dict())
        except MarkerDepthError as e:
            out.append(empty_result(str(path), error=str(e)).to_dict())
    return out


def run(args) -> int:
    from ..atomic import check_output_dir, check_output_file, results_writer
    from ..formats.labels import expand_image_inputs, unique_names
    from ..progress import Progress
    from ..runtime.ranger import Ranger

    paths = expand_image_inputs(args.inputs, keep_missing=True)
    if args.out is not None:  # never over an image, a model or the camera file it reads
        check_output_file(args.out, inputs=[*paths, *args.model, getattr(args, "camera", None)])
    ann = check_output_dir(args.annotate, "--annotate") if args.annotate else None
    camera = camera_from_args(args)
    rangers = [Ranger(m, hfov_deg=args.hfov, camera=camera, threads=args.threads, detector=args.detector)
               for m in args.model]
    names = unique_names(paths, "_annotated.jpg") if ann else []
    n_found = n_err = 0
    with results_writer(args.out) as out, Progress("infer", len(paths), enabled=None if args.out else False) as bar:
        for i, path in enumerate(paths):
            results = range_with_all(rangers, path)
            for r, res in zip(rangers, results):
                if len(rangers) > 1:
                    res["marker"] = r.marker.name
                out.write(json.dumps(res, allow_nan=False) + "\n")
            out.flush()
            n_found += any(res.get("found") for res in results)
            if results[0].get("error"):
                n_err += 1
                print(f"markerdepth infer: {results[0]['error']}", file=sys.stderr)
            elif ann:
                annotate(path, results, ann / names[i])
            bar.update()
    print(f"markerdepth infer: {len(paths)} images, marker found in {n_found}, {n_err} unreadable", file=sys.stderr)
    return 0
