"""Issue 10: a benchmark on REAL photographs with independent ground truth.

Source
------
Debian package ``opencv-doc`` 4.6.0+dfsg-12 (Debian 12 "bookworm"; upstream OpenCV 4.6.0),
``/usr/share/doc/opencv-doc/examples/data/`` (upstream ``samples/data/``). Licence
**Apache-2.0 AND BSD-3-Clause** (the package's ``debian/copyright``, stanza ``Files: *``;
``samples/data`` is not listed apart). Fetched with Debian's ordinary client
(``apt-get download opencv-doc``, 96 MB), of which only 58 files are kept in the
cache; the photos are never committed.

* 26 photos with the marker: ``left01..09, 11..14.jpg`` and ``right...`` (upstream has no
  ``*10``): a stereo pair of real 640x480 grey cameras (simultaneous views; the rig has a
  3.3-square baseline), a printed chessboard of 9 x 6 inner corners on a clipboard, hand-held
  at 0.27-0.43 m (at the assumed square size), view angle 12-50 deg, in landscape (8 photos) and
  portrait (18) poses, strong barrel distortion (k1 -0.285 / -0.299). The background shows a
  monitor with chessboard pictures on it (a real distractor).
* 28 real photos from the same folder without the chessboard (``aero1.jpg``, ``building.jpg``,
  ``box_in_scene.png``, ...; every one was looked at; renders, drawings and paintings left out):
  ``absent`` lines, for false alarms.

Other packages looked at: Debian ``opencv-data`` 4.6.0 (1.3 MB: cascades only); the PyPI wheels
of ``pycbd``, ``checkerboard``, ``libcbdetect``, ``bbo-calibcam``, ``opencv-calibrate`` (no
images); Debian ``visp-images-data`` 3.5.0-1 (GPL-2, 75 MB: four real photos of a 6 x 6 dot grid,
``calibration/grid36-0[1-4].pgm``, and one real photo of 12 AprilTags whose reference poses are
ViSP's own detector's output, not independent; not used here). The ``opencv-python`` sdist on
PyPI is said to carry the same ``samples/data``; not fetched (pip builds an sdist's metadata).

The marker (what was found about the sheet)
-------------------------------------------
The square size is not in the data; we take 0.025 m, the ``--square_size`` OpenCV's own
``left_intrinsics.yml`` records for these photos. Ranges scale with it; relative range errors
do not. Two markers on the one sheet, both centred on the board's centre (same range):

* ``inner8x5`` (default, recommended): the 8 x 5 full squares inside the outer inner corners,
  0.20 x 0.125 m. Its outline corners ARE the four outer inner corners (X-corners, measured
  directly); its edges are printed square edges.
* ``full10x7``: the 10 x 7 squares region (one square beyond the outer inner corners),
  0.25 x 0.175 m, as first planned. **The sheet does not print it whole**: measured through each
  photo's pose (``printed_extent`` in ``ground_truth.json``), the outer columns' black squares end
  0.54 (left) and 0.50 (right) squares beyond the outer inner corners, the top and bottom rows'
  0.97 and 0.95: the paper cuts the outer columns to about half a square, so this outline's left
  and right edges lie on the white margin and the clipboard, half a square off anything printed,
  and a template of 10 full columns does not look like the sheet there. Use it only knowingly.

Both templates have their TL square black (square (row, col) black where row + col is even);
a 10 x 7 (or 8 x 5) board turned by a half-turn swaps its colours, so "TL black, x right and
y down seen from the printed side" fixes the same physical corner of the sheet in every photo
(``real_photos_data.canonical_grid``).

Ground truth (``real_photos_data.ground_truth``)
------------------------------------------------
Per camera: ``cv2.findChessboardCorners`` (9 x 6) + ``cv2.cornerSubPix`` on all 54 inner
corners of every photo (all 13 + 13 found), a full ``cv2.calibrateCameraExtended`` from all the
camera's photos (flags 0: fx, fy, cx, cy, k1 k2 p1 p2 k3); each photo's board pose by
``cv2.solvePnP`` + ``solvePnPRefineLM`` on its 54 corners. Range = |t| (camera centre to the
board's centre); ``corners_px`` = the marker's outline projected with the lens distortion (raw
pixels, as the conventions want).

Its own error, as measured (``python benchmarks/real_photos.py build``; every number below is
in ``results/real_photos_ground_truth.json``; "%" of range):

=============================================  =====================  =====================
check                                          left camera            right camera
=============================================  =====================  =====================
calibration RMS reprojection (13 x 54 corners) 0.177 px               0.180 px
per-photo pose-fit RMS, median / max           0.17 / 0.23 px         0.18 / 0.21 px
focal length 1-sigma (calibration)             0.075 %                0.078 %
range 1-sigma of the pose fit, median          0.017 %                0.019 %
leave-one-out calibration (calibrate without   range 0.015 / 0.041 %  range 0.023 / 0.121 %
the photo, pose it): median / max |diff|       inner8x5 corners       inner8x5 corners
                                               0.02 / 0.05 px;        0.03 / 0.06 px;
                                               full10x7 0.03 / 0.78   full10x7 0.06 / 0.73
other calibration flags (fix aspect, fix k3,   <= 0.08 % range        <= 0.15 % range
zero tangential, rational 8), max |diff|
inner8x5 corners: fitted (projected) vs the    0.26 / 0.35 px         0.24 / 0.35 px
detected X-corners, median / max RMS
held-out stereo: each pair's right-camera      range 0.035 / 0.078 % (13 pairs, signed median
range and outline predicted from the left      -0.02 %); outline RMS inner8x5 0.20 / 0.57 px,
pose through the rig fitted on the other 12    full10x7 0.23 / 0.68 px
OpenCV's own calibration shipped beside the    ranges +0.63 % (0.60-0.65 %, all one sign): its
photos (left_intrinsics.yml, another corner    fx 535.92 against our 533.01; corners 0.11 px
finder, aspect fixed, one view at 1.18 px)     (inner8x5), 0.24 px (full10x7) median
=============================================  =====================  =====================

The corner finder's window matters at the sheet's cut outer columns: one window for all corners
(min(11, 0.4 s)) gave calibration RMS 0.181 / 0.249 px, a pose RMS of 0.64 px on right05 (its
outer-column corners pulled up to 3 px by the paper edge), and focal lengths 0.05 % / 0.14 %
longer; the narrower window on those columns is what is used.

So, relative to the assumed square size, the ground-truth ranges are consistent to about
0.05-0.15 % (leave-one-out, stereo, calibration flags), with a common-scale uncertainty of up to
about 0.6 % (our calibration against OpenCV's own of the same photos: a focal-length error scales
every range of a camera alike, and the stereo check cannot see it); the inner8x5 corners are good
to about 0.1-0.3 px (0.57 px worst, stereo-predicted); the full10x7 corners to about 0.8 px where
its outline reaches beyond the radius the calibration's corners cover
(``outline_beyond_calibration_data``, 14 of 26 photos), and its outline leaves the image in 9 of
the 26 photos (``corners_inside_image`` false). Range 0.27-0.43 m (at 0.025 m squares), view angle
12-50 deg, 8 landscape and 18 portrait views.

Running it
----------
::

    python benchmarks/real_photos.py fetch                      # once: apt-get download + extract
    python benchmarks/real_photos.py build --out-root /work/realdata
        # -> /work/realdata/opencv_chessboard_inner8x5/, ..._inner8x5_undistorted/,
        #    ..._full10x7/, ..._full10x7_undistorted/ (each: labels.jsonl, labels_left.jsonl,
        #    labels_right.jsonl, labels_absent.jsonl, images/, absent/, camera_left.yaml (OpenCV
        #    FileStorage), camera_left_ros.yaml (ROS camera_info), camera_right*.yaml,
        #    template.png, marker.json, ground_truth.json, SOURCE.txt)
    python benchmarks/real_photos.py evaluate --model MARKER.onnx \\
        --dataset /work/realdata/opencv_chessboard_inner8x5 [--json OUT.json]

The ``_undistorted`` folders hold the same photos remapped by ``cv2.undistort`` onto the same
K without distortion (PNG), their corners projected without distortion and camera files with
zero distortion: the comparison of a lens-aware run with one on ideal images.

``evaluate`` runs, per photo, ``markerdepth.runtime.ranger.Ranger(model, camera=CAMERA_FILE,
threads=1).range(path)`` (the camera's file) and reports found rate, false alarms on the 28 absent photos, corner RMS against
``corners_px``, range relative error median / p90 / max, and "wrong corners" (found with corner
RMS above min(10 px, 5 % of the marker's size): counted as false alarms, not as detections),
per camera and per orientation; beside it, on the same photos: the project's keypoint detector
(``detector="classical"``); issue 2's classical reference (``_common.ClassicalReference``: SIFT +
MAGSAC) with IPPE on its quad; and two chessboard-free classical rangers applied to the model's
own detected quad after undistorting it with the camera file: ``cv2.solvePnP`` IPPE on the 4
corners (``baselines.pnp_range``), the thesis' pinhole formula (``baselines.formula_range``: its
axis-aligned box, so it breaks for the rolled, portrait views) and the same formula on the quad's
edge lengths (``pinhole_edges_on_model_quad``, roll-proof; no view-angle correction).
The power fit needs face-on captures of known distance, which these photos are not; it is left
out. Markdown to stdout; JSON to ``--json`` (default ``results/real_photos_<dataset>.json``).

The model must be made for the dataset's ``template.png`` and ``marker.json`` (a different
marker size is warned about: ranges then scale by the ratio). No model was trained for it yet.
A first run with the untrained physics model (``export.onnx_export.export_physics_model`` on the
template; only the keypoint detector) found 0 of 26 photos on inner8x5, inner8x5_undistorted and
full10x7 (mostly "quad not convex or mirrored" and "photometric check failed": keypoints on a
repetitive chessboard match the wrong squares), and issue 2's SIFT reference 0 of 26; neither
false-alarmed on the 28 absent photos (``results/real_photos_*_physics_untrained.json``). With
the true corners fed to the same Ranger (a throwaway check), ``Ranger(camera=...)`` gives back
``range_m`` to 0.00 % on every photo of all three folders: labels, camera files and the runtime's
lens handling agree. Note for training on inner8x5: on the sheet the squares go on beyond its
outline (one more row of full squares above and below, half-squares left and right).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real_photos_data as rpd  # noqa: E402
from _common import host_info, md_table, write_json  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
DEFAULT_CACHE = Path("/work/realdata/cache")
DEFAULT_ROOT = Path("/work/realdata")


# --------------------------------------------------------------------------- build
def dataset_dirs(root, markers=tuple(rpd.MARKERS)) -> dict:
    root = Path(root)
    return {(m, u): root / f"opencv_chessboard_{m}{'_undistorted' if u else ''}" for m in markers for u in (False, True)}


def check_labels(folder) -> float:
    """Self-check: IPPE on each line's own (undistorted) corners must give back its range_m
    (the labels' corners and range are one pose). Returns the largest relative difference."""
    from markerdepth.analysis.baselines import pnp_range
    from markerdepth.geometry.camera import Camera
    from markerdepth.formats.labels import read_labels, read_marker_json

    folder = Path(folder)
    spec = read_marker_json(folder / "marker.json")
    worst = 0.0
    for rec in read_labels(folder / "labels.jsonl"):
        if rec.absent:
            continue
        e = rec.extra
        cam = Camera(e["width"], e["height"], e["fx"], e["fy"], e["cx"], e["cy"], e["dist"])
        ideal = cam.undistort_points(np.asarray(e["corners_px"]))
        r = pnp_range(ideal[None], cam.intrinsics, spec.width_m, spec.height_m)["range_m"][0]
        worst = max(worst, abs(r / rec.range_m - 1.0))
    return worst


def check_template(folder) -> tuple[float, float]:
    """Self-check of the template's colour order and the corner order: each photo undistorted,
    its labelled quad warped onto the template, the correlation with the template (inner 90 %)
    and with the template turned by a half-turn. Returns (min correlation, max half-turn one)."""
    import cv2

    from markerdepth.geometry.camera import load_camera_file
    from markerdepth.geometry.planar import picture_outline
    from markerdepth.formats.labels import read_labels

    folder = Path(folder)
    tpl = cv2.imread(str(folder / "template.png"), cv2.IMREAD_GRAYSCALE).astype(np.float64)
    h, w = tpl.shape
    m = np.zeros(tpl.shape, bool)
    m[int(0.05 * h):int(0.95 * h), int(0.05 * w):int(0.95 * w)] = True
    cams = {c: load_camera_file(folder / f"camera_{c}.yaml") for c in rpd.CAMERAS}
    lo, hi = 1.0, -1.0
    for rec in read_labels(folder / "labels.jsonl"):
        if rec.absent:
            continue
        cam = cams[rec.extra["camera"]]
        im = cv2.imread(str(rec.image), cv2.IMREAD_GRAYSCALE)
        if cam.has_distortion:
            im = cv2.undistort(im, cam.K, np.asarray(cam.dist))
        ideal = cam.undistort_points(np.asarray(rec.extra["corners_px"]))
        H = cv2.getPerspectiveTransform(ideal.astype(np.float32), picture_outline(w, h).astype(np.float32))
        warp = cv2.warpPerspective(im, H, (w, h)).astype(np.float64)
        lo = min(lo, float(np.corrcoef(warp[m], tpl[m])[0, 1]))
        hi = max(hi, float(np.corrcoef(warp[m], tpl[::-1, ::-1][m])[0, 1]))
    return lo, hi


def gt_summary(gt: dict, manifest: dict) -> dict:
    """The ground truth's own-error numbers (no photos), for ``results/``."""
    cams = {}
    for cam, c in gt["cameras"].items():
        ph = [gt["photos"][n] for n in c["photos"]]
        cams[cam] = {k: c[k] for k in ("photos", "skipped", "image_size", "rms_px", "fx", "fy", "cx", "cy", "dist",
                                       "std_fx_fy_cx_cy_k1_k2_p1_p2_k3", "fx_rel_sigma", "per_view_rms_px",
                                       "loo_range_rel", "loo_corner_rms_px", "calib_flag_range_rel",
                                       "calib_flag_sensitivity", "max_normalised_radius_of_corners")}
        cams[cam]["pose_range_sigma_rel"] = rpd._summ([p["pose_range_sigma_rel"] for p in ph])
        cams[cam]["reproj_rms_px"] = rpd._summ([p["reproj_rms_px"] for p in ph])
        cams[cam]["range_m"] = rpd._summ([p["range_m"] for p in ph])
        cams[cam]["view_angle_deg"] = rpd._summ([p["view_angle_deg"] for p in ph])
        cams[cam]["orientation"] = {m: {o: sum(p["markers"][m]["orientation"] == o for p in ph)
                                        for o in ("landscape", "portrait")} for m in rpd.MARKERS}
        cams[cam]["outline_inside_image"] = {m: sum(p["markers"][m]["corners_inside_image"] for p in ph)
                                             for m in rpd.MARKERS}
        cams[cam]["outline_beyond_calibration_data"] = {
            m: sum(p["markers"][m]["outline_beyond_calibration_data"] for p in ph) for m in rpd.MARKERS}
        cams[cam]["inner8x5_fitted_vs_detected_corner_rms_px"] = rpd._summ(
            [p["markers"]["inner8x5"]["detected_corner_diff_rms_px"] for p in ph])
        cams[cam]["pose_corner_sigma_rms_px"] = {m: rpd._summ([p["markers"][m]["pose_corner_sigma_rms_px"] for p in ph])
                                                 for m in rpd.MARKERS}
    per_photo = {n: {k: p[k] for k in ("camera", "range_m", "view_angle_deg", "roll_deg", "reproj_rms_px",
                                        "pose_range_sigma_rel", "loo_range_rel", "calib_flag_range_rel")
                     if k in p} | {k: p[k] for k in ("stereo_loo_range_rel", "opencv_shipped_calib_range_rel") if k in p}
                 | {"markers": {m: {k: v for k, v in pm.items() if k != "corners_px"} for m, pm in p["markers"].items()}}
                 for n, p in gt["photos"].items()}
    return {"schema": "markerdepth-real-photos-gt/1", "source": manifest, "square_m": gt["square_m"],
            "markers": gt["markers"], "method": gt["method"], "cameras": cams, "stereo": gt["stereo"],
            "opencv_shipped_left_calibration": gt.get("opencv_shipped_left_calibration"),
            "printed_extent": gt["printed_extent"], "photos": per_photo, "host": host_info()}


def print_gt_tables(s: dict) -> None:
    c = s["cameras"]
    f = lambda v, d=3: "n/a" if v is None else f"{v:.{d}f}"  # noqa: E731
    p = lambda v, d=3: "n/a" if v is None else f"{100 * v:.{d}f} %"  # noqa: E731
    rows = []
    for cam in rpd.CAMERAS:
        x = c[cam]
        rows.append([cam, len(x["photos"]), f(x["rms_px"]),
                     f"{f(x['reproj_rms_px']['median'], 2)} / {f(x['reproj_rms_px']['max'], 2)}",
                     p(x["fx_rel_sigma"]), p(x["pose_range_sigma_rel"]["median"]),
                     f"{p(x['loo_range_rel']['median'])} / {p(x['loo_range_rel']['max'])}",
                     " ; ".join(f"{m} {f(x['loo_corner_rms_px'][m]['median'], 2)} / "
                                f"{f(x['loo_corner_rms_px'][m]['max'], 2)}" for m in rpd.MARKERS),
                     p(max(v["max"] for v in x["calib_flag_range_rel"].values()), 2)])
    print(md_table(["camera", "photos", "calib RMS px", "pose RMS px median / max", "fx 1-sigma",
                    "range sigma (pose fit) median", "LOO range diff median / max", "LOO outline RMS px median / max",
                    "other calib flags: max range diff"], rows))
    st = s["stereo"]
    print()
    print(f"Held-out stereo ({st['pairs']} pairs, RMS {st['rms_px_all_pairs']:.3f} px, baseline "
          f"{st['baseline_squares']:.2f} squares): right range from the left pose |diff| median "
          f"{p(st['held_out_range_rel']['median'])}, max {p(st['held_out_range_rel']['max'])}; outline RMS "
          + "; ".join(f"{m} median {f(st['held_out_corner_rms_px'][m]['median'], 2)} px, max "
                      f"{f(st['held_out_corner_rms_px'][m]['max'], 2)} px" for m in rpd.MARKERS))
    o = s.get("opencv_shipped_left_calibration")
    if o:
        print(f"OpenCV's shipped left calibration (fx {o['fx']:.2f} vs ours {c['left']['fx']:.2f}): ranges differ by "
              f"median {100 * o['range_rel_signed_median']:+.3f} % (max |diff| {p(o['range_rel']['max'])}); outline RMS "
              + "; ".join(f"{m} median {f(o['corner_rms_px'][m]['median'], 2)} px" for m in rpd.MARKERS))
    pe = s["printed_extent"]["edges_squares_beyond_outer_inner_corners"]
    print("Printed pattern: outer black squares end " + ", ".join(
        f"{k} {v['median']:.2f} (n {v['n']})" for k, v in pe.items()) + " squares beyond the outer inner corners "
          "(a full outer square: 1.00)")


def cmd_fetch(a) -> int:
    rpd.fetch(a.cache, keep_deb=a.keep_deb)
    return 0


def cmd_build(a) -> int:
    man = rpd.fetch(a.cache, keep_deb=a.keep_deb)
    print(f"source: {man['package']} {man['version']} ({man['license']})")
    gt = rpd.ground_truth(Path(a.cache) / "files", square_m=a.square_m)
    for (m, und), d in dataset_dirs(a.out_root).items():
        rpd.write_dataset(gt, man, Path(a.cache) / "files", d, marker=m, undistorted=und)
        worst = check_labels(d)
        print(f"  self-check {d.name}: IPPE on the labelled corners gives back range_m to {100 * worst:.2e} %")
        if worst > 1e-4:
            raise RuntimeError(f"{d}: labels inconsistent (IPPE on corners_px differs from range_m by {worst:.2e})")
        lo, hi = check_template(d)
        print(f"  self-check {d.name}: photos warped onto template.png by their corners correlate >= {lo:.3f} "
              f"with it, <= {hi:.3f} with it turned by a half-turn")
        if lo < 0.5 or hi > 0.0:
            raise RuntimeError(f"{d}: template colour order or corner order inconsistent with the photos")
    s = gt_summary(gt, man)
    print()
    print_gt_tables(s)
    out = Path(a.json) if a.json else RESULTS / "real_photos_ground_truth.json"
    write_json(out, s)
    print(f"\nwrote {out}")
    return 0


# --------------------------------------------------------------------------- evaluate
def make_ranger(model, camera_file, camera, detector: str, log=print):
    """``(Ranger(model, camera=CAMERA_FILE, threads=1), "camera_file")``."""
    from markerdepth.runtime.ranger import Ranger

    return Ranger(model, camera=str(camera_file), threads=1, detector=detector), "camera_file"


def _corner_rms(found, truth) -> float:
    return float(np.sqrt(np.mean(np.sum((np.asarray(found) - np.asarray(truth)) ** 2, axis=1))))


def _quad_size(c) -> float:
    from markerdepth.geometry.planar import shoelace_area

    return math.sqrt(max(float(shoelace_area(np.asarray(c))), 1e-9))


def pinhole_edges_range(ideal, intr, spec) -> float:
    """The thesis' pinhole formula on the quad's edge lengths instead of its axis-aligned box
    (so that it survives roll): mean of ``W fx / mean(top, bottom edge)`` and ``H fy /
    mean(left, right edge)``, ideal pixels. No pose, no view-angle correction."""
    from markerdepth.geometry.planar import edge_lengths

    e = edge_lengths(np.asarray(ideal)[None])[0]  # TL-TR, TR-BR, BR-BL, BL-TL
    fx, fy = float(intr[0]), float(intr[1])
    return 0.5 * (spec.width_m * fx / (0.5 * (e[0] + e[2])) + spec.height_m * fy / (0.5 * (e[1] + e[3])))


def summarize(rows: list[dict], n_absent: int, fa: int) -> dict:
    """Metrics of one method over photo rows (``found``, ``wrong``, ``corner_rms_px``, ``rel_err``)."""
    n = len(rows)
    found = [r for r in rows if r["found"]]
    wrong = [r for r in found if r.get("wrong")]
    ok = [r for r in found if not r.get("wrong")]

    def st(vals):
        v = np.abs(np.asarray([x for x in vals if x is not None and math.isfinite(x)], np.float64))
        if v.size == 0:
            return {"n": 0, "median": None, "p90": None, "max": None}
        return {"n": int(v.size), "median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
                "max": float(v.max())}

    return {"n_photos": n, "found": len(found), "found_rate": len(found) / n if n else None,
            "correct": len(ok), "correct_rate": len(ok) / n if n else None, "wrong_corners": len(wrong),
            "false_alarms_absent": fa, "n_absent": n_absent,
            "corner_rms_px": st(r.get("corner_rms_px") for r in ok),
            "corner_rms_px_all_found": st(r.get("corner_rms_px") for r in found),
            "range_rel_err": st(r.get("rel_err") for r in ok),
            "range_rel_err_all_found": st(r.get("rel_err") for r in found),
            "range_bias_rel_median": (float(np.median([r["rel_err"] for r in ok if r.get("rel_err") is not None]))
                                      if any(r.get("rel_err") is not None for r in ok) else None)}


def cmd_evaluate(a) -> int:
    import cv2

    from markerdepth.analysis.baselines import formula_range, pnp_range
    from markerdepth.geometry.camera import load_camera_file
    from markerdepth.errors import MarkerDepthError
    from markerdepth.formats.imageio import read_image
    from markerdepth.formats.labels import read_labels, read_marker_json

    cv2.setNumThreads(1)
    ds = Path(a.dataset)
    spec = read_marker_json(ds / "marker.json")
    recs = read_labels(ds / "labels.jsonl")
    present = [r for r in recs if not r.absent]
    absent = [r for r in recs if r.absent] if not a.no_absent else []
    cams = {c: (ds / f"camera_{c}.yaml", load_camera_file(ds / f"camera_{c}.yaml")) for c in rpd.CAMERAS}
    detectors = ["auto"] + ([] if a.no_classical else ["classical"])
    rangers, modes = {}, {}
    for det in detectors:
        for c, (path, cam) in cams.items():
            rangers[(det, c)], modes[(det, c)] = make_ranger(a.model, path, cam, det)
    r0 = rangers[("auto", "left")]
    if abs(r0.marker.width_m / spec.width_m - 1) > 0.01 or abs(r0.marker.height_m / spec.height_m - 1) > 0.01:
        print(f"WARNING: the model's marker ({r0.marker.name}, {r0.marker.width_m} x {r0.marker.height_m} m) is not "
              f"this dataset's ({spec.name}, {spec.width_m} x {spec.height_m} m): ranges will scale by the ratio")
    sift = None
    if not a.no_sift:
        from _common import ClassicalReference

        tpl = cv2.imread(str(ds / "template.png"), cv2.IMREAD_GRAYSCALE)
        try:
            sift = ClassicalReference(tpl)
        except ValueError as e:
            print(f"SIFT reference: not usable on this template ({e})")
    methods = [f"model_{d}" for d in detectors] + ["ippe_on_model_quad", "formula_on_model_quad",
                                                   "pinhole_edges_on_model_quad"] \
        + (["sift_reference_ippe"] if sift is not None else [])
    per = {m: [] for m in methods}
    t0 = time.time()
    for rec in present:
        e = rec.extra
        cam_name = e["camera"]
        cam = cams[cam_name][1]
        truth = np.asarray(e["corners_px"], np.float64)
        size = _quad_size(truth)
        thr = min(a.wrong_px, a.wrong_frac * size)
        base = {"image": Path(rec.image).name, "camera": cam_name, "orientation": e.get("orientation"),
                "range_m": rec.range_m, "view_angle_deg": e.get("view_angle_deg"), "marker_px": size,
                "corners_inside_image": e.get("corners_inside_image"), "wrong_threshold_px": thr}

        def add(method, found, corners=None, rng=None, extra=None):
            row = {**base, "found": bool(found)}
            if found:
                cr = _corner_rms(corners, truth)
                row.update({"corner_rms_px": cr, "wrong": cr > thr, "corners_px": np.round(corners, 3).tolist(),
                            "range_est_m": None if rng is None or not math.isfinite(rng) else float(rng),
                            "rel_err": None if rng is None or not math.isfinite(rng) else float(rng / rec.range_m - 1)})
            row.update(extra or {})
            per[method].append(row)

        quad = None
        for det in detectors:
            try:
                res = rangers[(det, cam_name)].range(str(rec.image))
            except MarkerDepthError as err:
                res = {"found": False, "error": str(err)}
            c = np.asarray(res["corners_px"], np.float64) if res.get("found") else None
            add(f"model_{det}", res.get("found"), c, res.get("range_m"),
                {"ms": res.get("ms"), "score": res.get("score"), "range_sigma_m": res.get("range_sigma_m"),
                 **{k: res[k] for k in ("error", "reason") if res.get(k)}})
            if det == "auto":
                quad = c
        if quad is not None:
            ideal = cam.undistort_points(quad)
            add("ippe_on_model_quad", True, quad,
                float(pnp_range(ideal[None], cam.intrinsics, spec.width_m, spec.height_m)["range_m"][0]))
            add("formula_on_model_quad", True, quad,
                float(formula_range(ideal[None], cam.intrinsics, spec.width_m, spec.height_m)[0]))
            add("pinhole_edges_on_model_quad", True, quad, pinhole_edges_range(ideal, cam.intrinsics, spec))
        else:
            for m in ("ippe_on_model_quad", "formula_on_model_quad", "pinhole_edges_on_model_quad"):
                add(m, False)
        if sift is not None:
            img = read_image(rec.image, gray=True)
            d = sift.detect(img)
            rng = None
            if d.found:
                rng = float(pnp_range(cam.undistort_points(d.corners)[None], cam.intrinsics, spec.width_m,
                                      spec.height_m)["range_m"][0])
            add("sift_reference_ippe", d.found, d.corners if d.found else None, rng, {"inliers": d.inliers})
        print(f"  {Path(rec.image).name}: " + ", ".join(
            f"{m} {'-' if not per[m][-1]['found'] else ('WRONG' if per[m][-1]['wrong'] else 'ok')}"
            for m in methods[:len(detectors)] + (["sift_reference_ippe"] if sift is not None else [])), file=sys.stderr)
    # absent photos: any detection is a false alarm
    fa = {m: 0 for m in methods}
    absent_rows = []
    for rec in absent:
        row = {"image": Path(rec.image).name}
        for det in detectors:
            rg = rangers[(det, "left")]
            try:
                res = rg.range(str(rec.image))
                found = bool(res.get("found"))
            except MarkerDepthError:  # e.g. a camera file for 640x480 and a photo of another aspect
                found = bool(rg.detect(read_image(rec.image, gray=not rg.wants_colour)).found)
            row[f"model_{det}"] = found
            fa[f"model_{det}"] += found
        for m in ("ippe_on_model_quad", "formula_on_model_quad", "pinhole_edges_on_model_quad"):
            fa[m] = fa["model_auto"]
        if sift is not None:
            found = bool(sift.detect(read_image(rec.image, gray=True)).found)
            row["sift_reference_ippe"] = found
            fa["sift_reference_ippe"] += found
        absent_rows.append(row)
    # summaries
    groups = {"all": lambda r: True, "left": lambda r: r["camera"] == "left", "right": lambda r: r["camera"] == "right",
              "landscape": lambda r: r["orientation"] == "landscape", "portrait": lambda r: r["orientation"] == "portrait",
              "outline_inside_image": lambda r: bool(r["corners_inside_image"]),
              "outline_partly_outside": lambda r: not r["corners_inside_image"]}
    summary = {m: {g: summarize([r for r in per[m] if f(r)], len(absent) if g == "all" else 0, fa[m] if g == "all" else 0)
                   for g, f in groups.items()} for m in methods}
    out = {"schema": "markerdepth-real-photos/1", "dataset": str(ds), "model": str(a.model), "marker": spec.to_json(),
           "camera_mode": {f"{d}/{c}": v for (d, c), v in modes.items()},
           "wrong_corners_rule": f"found with corner RMS > min({a.wrong_px} px, {a.wrong_frac:.0%} of "
                                 "sqrt(true quad area))",
           "n_present": len(present), "n_absent": len(absent), "summary": summary, "photos": per,
           "absent": absent_rows, "seconds": round(time.time() - t0, 1), "host": host_info()}
    gt_path = ds / "ground_truth.json"
    if gt_path.is_file():
        src = json.loads(gt_path.read_text()).get("source", {})
        out["source"] = {k: src.get(k) for k in ("package", "version", "license")}
    print_eval_tables(out)
    dest = Path(a.json) if a.json else RESULTS / f"real_photos_{ds.name}.json"
    write_json(dest, out)
    print(f"\nwrote {dest}")
    return 0


def print_eval_tables(out: dict) -> None:
    def pc(v, d=1):
        return "n/a" if v is None else f"{100 * v:.{d}f} %"

    def nm(v, d=2):
        return "n/a" if v is None else f"{v:.{d}f}"

    print(f"\n## {Path(out['dataset']).name}: {out['n_present']} photos with the marker, {out['n_absent']} without "
          f"(camera: {', '.join(sorted(set(out['camera_mode'].values())))})\n")
    rows = []
    for m, s in out["summary"].items():
        a = s["all"]
        rows.append([m, f"{a['found']}/{a['n_photos']}", f"{a['correct']}/{a['n_photos']}", a["wrong_corners"],
                     f"{a['false_alarms_absent']}/{a['n_absent']}", nm(a["corner_rms_px"]["median"]),
                     nm(a["corner_rms_px"]["p90"]), pc(a["range_rel_err"]["median"], 2), pc(a["range_rel_err"]["p90"], 2),
                     pc(a["range_rel_err"]["max"], 2), pc(a["range_bias_rel_median"], 2)])
    print(md_table(["method", "found", "correct", "wrong corners", "false alarms (absent)", "corner RMS px median",
                    "p90", "range err median", "p90", "max", "bias (median signed)"], rows))
    print()
    rows = []
    for m, s in out["summary"].items():
        cells = [m]
        for g in ("left", "right", "landscape", "portrait", "outline_inside_image", "outline_partly_outside"):
            x = s[g]
            cells.append("-" if not x["n_photos"] else
                         f"{x['correct']}/{x['n_photos']}, {nm(x['corner_rms_px']['median'])} px, "
                         f"{pc(x['range_rel_err']['median'], 2)}")
        rows.append(cells)
    print(md_table(["method (correct, corner RMS median, range err median)", "left", "right", "landscape", "portrait",
                    "outline inside image", "outline partly outside"], rows))
    print(f"\nWrong corners: {out['wrong_corners_rule']}; counted as false alarms, not detections.")


# --------------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="See the module docstring for the source, licence and ground-truth error.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("fetch", help="apt-get download opencv-doc; keep only the needed files (idempotent)")
    f.add_argument("--cache", type=Path, default=DEFAULT_CACHE)
    f.add_argument("--keep-deb", action="store_true", help="keep the 96 MB .deb in the cache")
    b = sub.add_parser("build", help="fetch, ground truth, and the dataset folders")
    b.add_argument("--cache", type=Path, default=DEFAULT_CACHE)
    b.add_argument("--keep-deb", action="store_true")
    b.add_argument("--out-root", type=Path, default=DEFAULT_ROOT, help="datasets go to OUT_ROOT/opencv_chessboard_*")
    b.add_argument("--square-m", type=float, default=rpd.SQUARE_M, help="assumed square size (m); default 0.025")
    b.add_argument("--json", help="ground-truth summary JSON (default results/real_photos_ground_truth.json)")
    e = sub.add_parser("evaluate", help="range every photo of a dataset with a model; beside it classical references")
    e.add_argument("--model", required=True, help="markerdepth ONNX file for this marker (template.png, marker.json)")
    e.add_argument("--dataset", type=Path, default=DEFAULT_ROOT / f"opencv_chessboard_{rpd.DEFAULT_MARKER}",
                   help="a folder built by `build` (an *_undistorted one for the distortion-free variant)")
    e.add_argument("--json", help="results JSON (default results/real_photos_<dataset folder>.json)")
    e.add_argument("--wrong-px", type=float, default=10.0)
    e.add_argument("--wrong-frac", type=float, default=0.05)
    e.add_argument("--no-classical", action="store_true", help="skip the keypoint detector (detector='classical')")
    e.add_argument("--no-sift", action="store_true", help="skip issue 2's SIFT reference")
    e.add_argument("--no-absent", action="store_true", help="skip the 28 photos without the marker")
    a = ap.parse_args(argv)
    return {"fetch": cmd_fetch, "build": cmd_build, "evaluate": cmd_evaluate}[a.cmd](a)


if __name__ == "__main__":
    sys.exit(main())
