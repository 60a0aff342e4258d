"""Real photographs of two PHOTO markers (a poster-like wall region and a box face): is the
marker found, and where are its corners, in a real camera's photo?

``real_photos.py`` measures a printed chessboard; this measures what the mission names first,
a picture on a wall and a box face, in real photos with other pictures and boxes around them.

Source
------
Debian package ``opencv-doc`` 4.6.0+dfsg-12, ``/usr/share/doc/opencv-doc/examples/data/``,
licence Apache-2.0 AND BSD-3-Clause: fetched by ``real_photos_data.fetch`` (the same cache as
``real_photos.py``; never committed).

* ``graf``: the "graffiti" pair of the Oxford affine-covariant-regions data, ``graf1.png`` and
  ``graf3.png`` (800 x 640, one wall from two viewpoints, the second turned about 40 deg), with
  the pair's homography ``H1to3p.xml`` shipped beside them. The template is graf1's region
  x 150-649, y 100-539 (500 x 440 px: a man and a rooster, inside a wall of other graffiti).
  Ground truth in graf3: H1to3p applied to the region's outline (the dataset's homographies are
  quoted as accurate to about 1 px). graf1 itself is also ranged (the template's own photo:
  a check of the pipeline, not of the method).
* ``box``: ``box.png`` (a cookie box's face, 324 x 223, grey) and ``box_in_scene.png`` (512 x
  384, grey: the box among other boxes, its right part covered by another box). Reference
  corners: SIFT matches (ratio 0.7) and a RANSAC homography refitted on its inliers; its inlier
  RMS is printed and recorded. A reference, not independent ground truth.

Neither marker's physical size nor either camera is known: sizes are assumed (graf 1.0 x 0.88
m, box 0.20 x 0.1377 m), so ranges are not checked, only detection and corners. The camera
matters all the same: the shape test judges a quad by the camera the model is told, and
graf3's quad is a view of the region for a camera of about 19 deg (``focal_from_rectangle_view``
on the ground truth); trained with a guessed 50 deg, the marker is refused there, with the
angle that would explain it in the reason.

Variants of each photo (the ground truth mapped along exactly): as shot; scaled by 0.7, 0.5
and 0.35 (INTER_AREA: a farther marker); turned a quarter clockwise (portrait); grey (the
colour photo's); JPEG quality 40. Absent: the other real photos of ``real_photos_data.ABSENT``
(the 28 without a chessboard, less the ones that hold this marker).

Usage::

    python benchmarks/real_photo_markers.py prepare            # fetch; write OUT/graf, OUT/box
    markerdepth train --template OUT/graf/template.png --width-m 1.0 --height-m 0.88 \\
        --hfov 19 --image-size 800x640 --out RUN_GRAF
    markerdepth train --template OUT/box/template.png --width-m 0.20 --height-m 0.1377 \\
        --hfov 55 --image-size 512x384 --out RUN_BOX
    python benchmarks/real_photo_markers.py evaluate --marker graf --model RUN_GRAF/marker.onnx
    python benchmarks/real_photo_markers.py evaluate --marker box --model RUN_BOX/marker.onnx

Nothing here is part of the installed package.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real_photos_data as rpd  # noqa: E402

DEFAULT_CACHE = Path("/work/realdata/cache")
DEFAULT_OUT = Path("/work/realdata/photo_markers")
RESULTS = Path(__file__).resolve().parent / "results"
GRAF_REGION = (150, 100, 650, 540)  # x0, y0, x1, y1 (exclusive) of graf1.png: the template
MARKERS = {
    "graf": {"scenes": ("graf3.png", "graf1.png"), "size_m": (1.0, 0.88), "own": ("graf1.png", "graf3.png")},
    "box": {"scenes": ("box_in_scene.png",), "size_m": (0.20, 0.1377), "own": ("box_in_scene.png",)},
}


def read_h13(path: Path) -> np.ndarray:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        H = fs.getNode("H13").mat()
    finally:
        fs.release()
    if H is None or H.shape != (3, 3):
        raise RuntimeError(f"{path}: no 3 x 3 matrix H13")
    return H.astype(np.float64)


def outline(w: int, h: int) -> np.ndarray:
    """A ``w`` x ``h`` px image's outline corners (TL TR BR BL), pixel-centre coordinates."""
    return np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64) - 0.5


def graf_truth(files: Path) -> tuple[np.ndarray, dict]:
    x0, y0, x1, y1 = GRAF_REGION
    img = cv2.imread(str(files / "graf1.png"), cv2.IMREAD_COLOR)
    template = img[y0:y1, x0:x1].copy()
    c1 = outline(x1 - x0, y1 - y0) + [x0, y0]
    c3 = cv2.perspectiveTransform(c1[None], read_h13(files / "H1to3p.xml"))[0]
    return template, {"graf3.png": {"corners_px": c3.tolist(), "source": "H1to3p.xml (Oxford)"},
                      "graf1.png": {"corners_px": c1.tolist(), "source": "the template's own region"}}


def box_truth(files: Path) -> tuple[np.ndarray, dict]:
    t = cv2.imread(str(files / "box.png"), cv2.IMREAD_GRAYSCALE)
    s = cv2.imread(str(files / "box_in_scene.png"), cv2.IMREAD_GRAYSCALE)
    sift = cv2.SIFT_create()
    k1, d1 = sift.detectAndCompute(t, None)
    k2, d2 = sift.detectAndCompute(s, None)
    good = [a for a, b in cv2.BFMatcher().knnMatch(d1, d2, k=2) if a.distance < 0.7 * b.distance]
    p1 = np.float32([k1[g.queryIdx].pt for g in good])
    p2 = np.float32([k2[g.trainIdx].pt for g in good])
    _, inl = cv2.findHomography(p1, p2, cv2.RANSAC, 2.0)
    keep = inl.ravel() > 0
    H, _ = cv2.findHomography(p1[keep], p2[keep], 0)
    res = cv2.perspectiveTransform(p1[keep][None], H)[0] - p2[keep]
    c = cv2.perspectiveTransform(outline(t.shape[1], t.shape[0])[None], H)[0]
    return cv2.cvtColor(t, cv2.COLOR_GRAY2BGR), {"box_in_scene.png": {
        "corners_px": c.tolist(), "source": "SIFT + RANSAC homography (a reference, not ground truth)",
        "sift_inliers": int(keep.sum()), "sift_inlier_rms_px": float(np.sqrt((res ** 2).sum(1).mean()))}}


def cmd_prepare(a) -> int:
    rpd.fetch(a.cache)
    files = Path(a.cache) / "files"
    for name, make in (("graf", graf_truth), ("box", box_truth)):
        template, truth = make(files)
        d = Path(a.out) / name
        d.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(d / "template.png"), template)
        (d / "truth.json").write_text(json.dumps(truth, indent=1) + "\n")
        print(f"{name}: {d / 'template.png'} {template.shape[1]}x{template.shape[0]}, truth for {', '.join(truth)}")
    return 0


def variants(img: np.ndarray, truth: np.ndarray):
    """``(name, image, corners)``: the photo as shot, scaled, turned a quarter, grey, JPEG 40."""
    h, w = img.shape[:2]
    yield "as shot", img, truth
    for s in (0.7, 0.5, 0.35):
        im = cv2.resize(img, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
        yield f"x{s}", im, (truth + 0.5) * [im.shape[1] / w, im.shape[0] / h] - 0.5
    yield "portrait", cv2.rotate(img, cv2.ROTATE_90_CLOCKWISE), np.stack([h - 1 - truth[:, 1], truth[:, 0]], 1)
    yield "grey", (cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img), truth
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 40])
    yield "jpeg40", cv2.imdecode(buf, cv2.IMREAD_UNCHANGED), truth


def cmd_evaluate(a) -> int:
    from markerdepth.runtime.ranger import Ranger

    spec = MARKERS[a.marker]
    files = Path(a.cache) / "files"
    truth = json.loads((Path(a.out) / a.marker / "truth.json").read_text())
    r = Ranger(a.model, hfov_deg=a.hfov, threads=1)
    rows = []
    for scene in spec["scenes"]:
        img = cv2.imread(str(files / scene), cv2.IMREAD_UNCHANGED)
        for name, im, t in variants(img, np.asarray(truth[scene]["corners_px"])):
            det = r.detect(im)
            row = {"image": scene, "variant": name, "found": bool(det.found)}
            if det.found:
                e = np.linalg.norm(np.asarray(det.corners) - t, axis=1)
                sig = None if det.corner_cov is None else float(np.sqrt(np.max(np.diag(det.corner_cov))))
                row.update(corner_err_px=[round(float(v), 3) for v in e], rms_px=float(np.sqrt((e ** 2).mean())),
                           ecc=float(det.ecc), corner_sigma_max_px=sig, how=det.model)
            else:
                row["reason"] = det.reason
            rows.append(row)
    absent = [n for n in rpd.ABSENT if n not in spec["own"]]
    alarms = []
    for n in absent:
        det = r.detect(cv2.imread(str(files / n), cv2.IMREAD_UNCHANGED))
        if det.found:
            alarms.append({"image": n, "ecc": float(det.ecc), "corners_px": np.round(det.corners, 2).tolist()})
    print("| photo | variant | found | corner errors px (TL TR BR BL) | RMS px | ecc |")
    print("| --- | --- | --- | --- | --- | --- |")
    for row in rows:
        if row["found"]:
            print(f"| {row['image']} | {row['variant']} | yes | {' '.join(f'{v:.2f}' for v in row['corner_err_px'])} "
                  f"| {row['rms_px']:.2f} | {row['ecc']:.3f} |")
        else:
            print(f"| {row['image']} | {row['variant']} | **no** | {row['reason'][:400]} | | |")
    print(f"\nfalse alarms: {len(alarms)} / {len(absent)} real photos without the marker")
    out = {"marker": a.marker, "model": str(a.model), "hfov_override": a.hfov, "truth": truth, "rows": rows,
           "found": sum(x["found"] for x in rows), "of": len(rows), "absent": len(absent), "false_alarms": alarms}
    path = Path(a.json) if a.json else RESULTS / f"real_photo_markers_{a.marker}.json"
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {path}")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    pr = sub.add_parser("prepare", help="fetch the photos; write each marker's template.png and truth.json")
    ev = sub.add_parser("evaluate", help="detect the marker in its real photos and their variants; false alarms")
    for q in (pr, ev):
        q.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help="real_photos_data.fetch's cache")
        q.add_argument("--out", type=Path, default=DEFAULT_OUT, help="where the templates and truth.json live")
    ev.add_argument("--marker", choices=sorted(MARKERS), required=True)
    ev.add_argument("--model", required=True, help="markerdepth ONNX file trained on OUT/MARKER/template.png")
    ev.add_argument("--hfov", type=float, default=None, help="the camera's angle of view (default: the model's)")
    ev.add_argument("--json", help="results JSON (default results/real_photo_markers_MARKER.json)")
    a = p.parse_args(argv)
    return cmd_prepare(a) if a.cmd == "prepare" else cmd_evaluate(a)


if __name__ == "__main__":
    raise SystemExit(main())
