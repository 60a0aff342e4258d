"""Fetch, ground truth and dataset writer of the real-photograph benchmark (``real_photos.py``).

See ``real_photos.py``'s docstring for the source package, its licence, the ground-truth
method and its measured own error. This module holds the pieces:

* :func:`fetch`: ``apt-get download opencv-doc`` (Debian's ordinary client) into a cache
  folder, then only the needed files out of the ``.deb`` (an ``ar`` archive holding
  ``data.tar.*``), with their SHA-256 in ``manifest.json``; idempotent.
* :func:`ground_truth`: per camera, ``cv2.findChessboardCorners`` + ``cv2.cornerSubPix`` on
  all 54 inner corners, corners put in the sheet's own order (:func:`canonical_grid`), a full
  ``cv2.calibrateCameraExtended`` (5 coefficients) from all the camera's photos, each photo's
  pose by ``cv2.solvePnP`` on its 54 corners; and the ground truth's own error: pose noise,
  leave-one-out calibration, held-out stereo consistency, OpenCV's own shipped calibration.
* :func:`write_dataset`: ``labels.jsonl`` (conventions), copies of the photos, camera files
  (ROS ``camera_info`` YAML and OpenCV FileStorage YAML), ``template.png``, ``marker.json``,
  ``ground_truth.json``; and the same photos undistorted onto the ideal camera.

Nothing here is part of the installed package; the photos never enter the repository.
"""
from __future__ import annotations

import hashlib
import io
import json
import math
import os
import shutil
import subprocess
import tarfile
from pathlib import Path

import cv2
import numpy as np

# --------------------------------------------------------------------------- the source
PACKAGE = "opencv-doc"  # Debian: "OpenCV documentation and examples"
PACKAGE_VERSION = "4.6.0+dfsg-12"  # Debian 12 (bookworm); upstream OpenCV 4.6.0
LICENSE = "Apache-2.0 AND BSD-3-Clause"
LICENSE_NOTE = ("debian/copyright of opencv-doc, stanza 'Files: *' (samples/data/ is not listed apart): "
                "'License: Apache-2.0 AND BSD-3-Clause' (upstream relicensed to Apache-2.0; much of the tree "
                "remains BSD-3-Clause). Permissive; the project still does not commit the photos.")
DEB_DATA = "usr/share/doc/opencv-doc/examples/data/"  # upstream samples/data/
VIEWS = (1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14)  # upstream ships no left10 / right10
CAMERAS = ("left", "right")
PHOTOS = {cam: [f"{cam}{i:02d}.jpg" for i in VIEWS] for cam in CAMERAS}
# Real photographs in the same package that hold no chessboard: "absent" scenes (false alarms).
# Each was looked at; synthetic renders, paintings and drawings are left out.
ABSENT = ("aero1.jpg", "aero3.jpg", "aloeL.jpg", "apple.jpg", "baboon.jpg", "basketball1.png", "board.jpg",
          "box_in_scene.png", "building.jpg", "butterfly.jpg", "ela_original.jpg", "fruits.jpg", "graf1.png",
          "graf3.png", "home.jpg", "left.jpg", "leuvenA.jpg", "leuvenB.jpg", "licenseplate_motion.jpg",
          "messi5.jpg", "orange.jpg", "pca_test1.jpg", "right.jpg", "rubberwhale1.png", "squirrel_cls.jpg",
          "stuff.jpg", "text_defocus.jpg", "text_motion.jpg")
# OpenCV's own calibration of the left camera, shipped beside the photos (a cross-check).
EXTRA = ("left_intrinsics.yml", "stereo_calib.xml")
# Two photo markers' templates and ground truth, for ``real_photo_markers.py`` (their photos,
# graf1.png, graf3.png and box_in_scene.png, are among ABSENT: none holds the chessboard).
PHOTO_MARKERS = ("H1to3p.xml", "box.png")
ALL_FILES = tuple(PHOTOS["left"]) + tuple(PHOTOS["right"]) + ABSENT + EXTRA + PHOTO_MARKERS

# --------------------------------------------------------------------------- the marker
PATTERN = (9, 6)  # inner corners per row, rows (cv2.findChessboardCorners' patternSize)
BOARD_SQUARES = (10, 7)  # the chessboard's squares: columns, rows (its outer ones cut by the paper, below)
# The sheet's square size is not in the data. OpenCV's own left_intrinsics.yml (shipped beside the
# photos) was made with --square_size 0.025; we take that. Relative range errors do not depend on it.
SQUARE_M = 0.025
TEMPLATE_SQUARE_PX = 64
# Two markers on the same sheet, both centred on the board's centre (so their ranges are the same):
#  * inner8x5: the 8 x 5 full squares inside the outer inner corners; its outline runs through the
#    four outer inner corners (X-corners, measured directly) and along visible square edges.
#  * full10x7: the 10 x 7 squares region, one square beyond the outer inner corners. NOT what the
#    sheet shows: the paper cuts the outer columns to about half a square (measured: the left and
#    right columns' black squares end 0.54 and 0.50 squares beyond the outer inner corners; the top
#    and bottom rows 0.97 and 0.95: see ground_truth.json "printed_extent"), so its left and right
#    edges lie on the paper margin and the clipboard, not on a printed edge.
MARKERS = {
    "inner8x5": {"squares": (8, 5), "name": "opencv_chessboard_inner_8x5",
                 "note": "the 8 x 5 full squares between the outer inner corners of OpenCV's 9 x 6 sample "
                         "chessboard; outline TL, TR, BR, BL = the four outer inner corners; TL square black"},
    "printed9x7": {"squares": (9, 7), "name": "opencv_chessboard_printed_9x7",
                   "note": "what the sheet prints: the 9 x 6 inner corners' board with its top and bottom rows "
                           "whole and its outer columns half a square wide (the paper's cut, measured 0.54 / 0.50), "
                           "9 x 7 squares of extent; TL (a half square) black; the outline is the printed "
                           "pattern's boundary against the white paper"},
    "full10x7": {"squares": (10, 7), "name": "opencv_chessboard_10x7",
                 "note": "the 10 x 7 squares region (one square beyond the outer inner corners); TL square black. "
                         "The sheet does NOT print it whole: the outer columns are cut to about half a square, so "
                         "the outline's left and right edges lie off the printed pattern (see ground_truth.json "
                         "printed_extent)"},
}
DEFAULT_MARKER = "inner8x5"


def marker_size_m(marker: str = DEFAULT_MARKER, square_m: float = SQUARE_M) -> tuple[float, float]:
    c, r = MARKERS[marker]["squares"]
    return c * square_m, r * square_m


def inner_object_points(square_m: float = SQUARE_M) -> np.ndarray:
    """The 54 inner corners in the board frame (origin at the board's centre, x right along the
    10 squares, y down along the 7, z into the sheet), row-major (6 rows of 9), ``(54, 3)`` m."""
    c, r = np.meshgrid(np.arange(PATTERN[0]) - (PATTERN[0] - 1) / 2, np.arange(PATTERN[1]) - (PATTERN[1] - 1) / 2)
    return np.stack([c.ravel() * square_m, r.ravel() * square_m, np.zeros(c.size)], 1).astype(np.float64)


def outer_object_points(marker: str = DEFAULT_MARKER, square_m: float = SQUARE_M) -> np.ndarray:
    """A marker's outline TL, TR, BR, BL in the board frame, ``(4, 3)`` metres."""
    from markerdepth.geometry.planar import marker_object_points

    return marker_object_points(*marker_size_m(marker, square_m))


def render_template(marker: str = DEFAULT_MARKER, square_px: int = TEMPLATE_SQUARE_PX) -> np.ndarray:
    """The marker's squares, BGR uint8 ``(rows s, cols s, 3)``: the TL square black (square
    (row, col) black where row + col is even). Both markers' TL squares are black on the sheet
    (the 8 x 5 one starts at the board's square (1, 1), of the same parity as (0, 0))."""
    if marker == "printed9x7":  # the 10 x 7 board with half a square cut off left and right
        full = render_template("full10x7", square_px)
        return np.ascontiguousarray(full[:, square_px // 2:full.shape[1] - square_px // 2])
    cols, rows = MARKERS[marker]["squares"]
    r, c = np.mgrid[0:rows * square_px, 0:cols * square_px] // square_px
    g = np.where((r + c) % 2 == 0, 0, 255).astype(np.uint8)
    return cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)


# --------------------------------------------------------------------------- fetch
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _ar_members(deb: Path):
    """``(name, bytes)`` of each member of a Debian ``ar`` archive."""
    with open(deb, "rb") as fh:
        if fh.read(8) != b"!<arch>\n":
            raise RuntimeError(f"{deb}: not a Debian package (no ar magic)")
        while True:
            hdr = fh.read(60)
            if len(hdr) < 60:
                return
            name = hdr[:16].decode("ascii").strip().rstrip("/")
            size = int(hdr[48:58].decode("ascii").strip())
            data = fh.read(size)
            if size % 2:
                fh.read(1)
            yield name, data


def _extract(deb: Path, wanted: dict[str, Path]) -> None:
    """Extract ``{member path inside data.tar: destination}`` out of ``deb``."""
    for name, data in _ar_members(deb):
        if not name.startswith("data.tar"):
            continue
        if name.endswith(".zst"):  # Python's tarfile cannot read zstd (before 3.14): dpkg-deb can
            proc = subprocess.run(["dpkg-deb", "--fsys-tarfile", str(deb)], check=True, capture_output=True)
            data, mode = proc.stdout, "r:"
        else:
            mode = "r:*"
        left = dict(wanted)
        with tarfile.open(fileobj=io.BytesIO(data), mode=mode) as tf:
            for m in tf:
                key = m.name[2:] if m.name.startswith("./") else m.name
                if key in left and m.isfile():
                    dest = left.pop(key)
                    dest.parent.mkdir(parents=True, exist_ok=True)
                    tmp = dest.with_name(dest.name + ".part")
                    with tf.extractfile(m) as src, open(tmp, "wb") as out:
                        shutil.copyfileobj(src, out)
                    os.replace(tmp, dest)
        if left:
            raise RuntimeError(f"{deb}: lacks {', '.join(sorted(left))}")
        return
    raise RuntimeError(f"{deb}: no data.tar member")


def fetch(cache, keep_deb: bool = False, log=print) -> dict:
    """Put the photos into ``cache/files/`` (once); return the manifest.

    ``apt-get download opencv-doc=4.6.0+dfsg-12`` (falling back to the candidate version apt
    offers, named in the manifest), then only :data:`ALL_FILES` out of it. The ``.deb`` (96 MB)
    is deleted afterwards unless ``keep_deb``. Idempotent: a cache whose manifest and files'
    SHA-256 agree is used as it is.
    """
    cache = Path(cache)
    files = cache / "files"
    man_path = cache / "manifest.json"
    if man_path.is_file():
        man = json.loads(man_path.read_text())
        ok = all((files / n).is_file() and _sha256(files / n) == man["sha256"].get(n) for n in ALL_FILES)
        if ok:
            log(f"fetch: cached {man['package']} {man['version']} ({man['license']}), {len(ALL_FILES)} files "
                f"in {files}")
            return man
    cache.mkdir(parents=True, exist_ok=True)
    debdir = cache / "deb"
    debdir.mkdir(exist_ok=True)
    debs = sorted(debdir.glob(f"{PACKAGE}_*.deb"))
    if not debs:
        if shutil.which("apt-get") is None:
            raise RuntimeError("fetch: apt-get not found (a Debian machine is needed to fetch opencv-doc)")
        for spec in (f"{PACKAGE}={PACKAGE_VERSION}", PACKAGE):
            log(f"fetch: apt-get download {spec} (into {debdir}) ...")
            r = subprocess.run(["apt-get", "download", spec], cwd=debdir, capture_output=True, text=True)
            debs = sorted(debdir.glob(f"{PACKAGE}_*.deb"))
            if r.returncode == 0 and debs:
                break
            log(f"fetch: {spec}: {(r.stderr or r.stdout).strip().splitlines()[-1:]}")
        if not debs:
            raise RuntimeError("fetch: apt-get download opencv-doc failed (run `apt-get update` first?)")
    deb = debs[-1]
    version = deb.name.split("_")[1].replace("%3a", ":")
    if version != PACKAGE_VERSION:
        log(f"fetch: WARNING: got {PACKAGE} {version}, not {PACKAGE_VERSION} (the numbers in the docstring)")
    log(f"fetch: extracting {len(ALL_FILES)} files from {deb.name} ({deb.stat().st_size / 1e6:.1f} MB)")
    _extract(deb, {DEB_DATA + n: files / n for n in ALL_FILES})
    man = {"package": PACKAGE, "version": version, "source": "Debian (apt-get download)", "license": LICENSE,
           "license_note": LICENSE_NOTE, "deb": deb.name, "deb_sha256": _sha256(deb),
           "deb_path_prefix": "/" + DEB_DATA, "sha256": {n: _sha256(files / n) for n in ALL_FILES}}
    man_path.write_text(json.dumps(man, indent=2) + "\n")
    if not keep_deb:
        deb.unlink()
    log(f"fetch: {PACKAGE} {version} ({LICENSE}): {len(ALL_FILES)} files in {files}")
    return man


# --------------------------------------------------------------------------- corners
def canonical_grid(gray: np.ndarray, corners: np.ndarray) -> tuple[np.ndarray | None, dict]:
    """The 54 detected corners ``(54, 2)`` put in the sheet's own order: 6 rows of 9, row 0 at
    the marker's top, the sheet's TL square black.

    ``findChessboardCorners`` may start the grid at either end. Of the grid's four orderings
    (as found, rows reversed, columns reversed, both), two keep the template's handedness
    (x right, y down: the cross product of the row and column steps is positive in image
    coordinates, for a sheet seen from its printed side); of those two (a half-turn apart),
    the one whose TL square is black is taken. A 10 x 7 board turned by a half-turn swaps its
    colours (9 + 6 odd), so the choice is unique. The colour is read from the 40 squares between
    inner corners: mean grey of those with (row + col) even (the TL square's colour) against
    the odd ones. Returns ``(None, info)`` when the contrast is too weak to tell.
    """
    g = np.asarray(corners, np.float64).reshape(PATTERN[1], PATTERN[0], 2)
    cands = [g, g[::-1], g[:, ::-1], g[::-1, ::-1]]
    keep = []
    for c in cands:
        ex = c[0, -1] - c[0, 0]
        ey = c[-1, 0] - c[0, 0]
        if ex[0] * ey[1] - ex[1] * ey[0] > 0:
            keep.append(c)
    if len(keep) != 2:
        return None, {"reason": "handedness undecided"}
    img = gray.astype(np.float64)
    out = []
    for c in keep:
        even, odd = [], []
        for r in range(PATTERN[1] - 1):
            for k in range(PATTERN[0] - 1):
                q = np.array([c[r, k], c[r, k + 1], c[r + 1, k + 1], c[r + 1, k]])
                ctr = q.mean(0)
                # the square's central region: shrink its quad towards the centre (a robust mean)
                inner = ctr + 0.5 * (q - ctr)
                mask = np.zeros(gray.shape, np.uint8)
                cv2.fillConvexPoly(mask, np.round(inner * 16).astype(np.int32), 1, cv2.LINE_8, 4)
                v = float(np.median(img[mask > 0])) if mask.any() else float(img[int(round(ctr[1])), int(round(ctr[0]))])
                ((even if (r + k) % 2 == 0 else odd)).append(v)
        out.append((float(np.mean(even)), float(np.mean(odd))))
    contrast = [o - e for e, o in out]  # TL black: even squares dark
    i = int(np.argmax(contrast))
    info = {"even_mean": out[i][0], "odd_mean": out[i][1], "contrast": contrast[i]}
    if contrast[i] < 30.0 or contrast[1 - i] > -30.0:
        info["reason"] = "square colours unclear"
        return None, info
    return keep[i].reshape(-1, 2), info


def find_corners(gray: np.ndarray) -> tuple[np.ndarray | None, dict]:
    """All 54 inner corners, sub-pixel, in the sheet's order (``(54, 2)`` px), or None.

    ``cv2.findChessboardCorners`` (adaptive threshold + normalise, OpenCV's defaults), the grid
    put in the sheet's order (:func:`canonical_grid`), then ``cv2.cornerSubPix`` (zero zone
    none, 100 iterations or 1e-4 px) with a half-window of min(11, 0.4 s) px for the inner
    columns (s: the smallest corner spacing in the photo; 11 is OpenCV's tutorial value on these
    very photos) and min(11, 0.25 s) for the two outer columns (grid columns 0 and 8): the
    paper cuts the board's outer columns to about half a square, and a window reaching the paper's
    edge pulls those corners by up to 3 px (right05: calibration RMS 0.249 px with one window for
    all, 0.180 px so; the worst photo's pose RMS 0.64 -> 0.21 px).
    """
    ok, c = cv2.findChessboardCorners(gray, PATTERN, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None, {"reason": "findChessboardCorners failed"}
    grid, info = canonical_grid(gray, c.reshape(-1, 2))
    if grid is None:
        return None, info
    g = grid.reshape(PATTERN[1], PATTERN[0], 2)
    spacing = float(min(np.linalg.norm(np.diff(g, axis=0), axis=2).min(), np.linalg.norm(np.diff(g, axis=1), axis=2).min()))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
    out = g.astype(np.float32).copy()
    halves = {}
    for name, cols, frac in (("outer_columns", [0, PATTERN[0] - 1], 0.25),
                             ("inner_columns", list(range(1, PATTERN[0] - 1)), 0.4)):
        half = int(max(2, min(11, math.floor(frac * spacing))))
        pts = np.ascontiguousarray(out[:, cols].reshape(-1, 1, 2))
        pts = cv2.cornerSubPix(gray, pts, (half, half), (-1, -1), crit)
        out[:, cols] = pts.reshape(PATTERN[1], len(cols), 2)
        halves[name] = half
    info.update({"subpix_half_window": halves, "min_spacing_px": spacing})
    return out.reshape(-1, 2).astype(np.float64), info


# --------------------------------------------------------------------------- geometry
def _K(c: dict) -> np.ndarray:
    return np.array([[c["fx"], 0.0, c["cx"]], [0.0, c["fy"], c["cy"]], [0.0, 0.0, 1.0]])


def _pose(obj, img, K, D):
    """``cv2.solvePnP`` (iterative) then ``cv2.solvePnPRefineLM`` on all corners: ``(rvec, tvec)``."""
    ok, rvec, tvec = cv2.solvePnP(obj, img.reshape(-1, 1, 2), K, D, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise RuntimeError("solvePnP failed")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img.reshape(-1, 1, 2), K, D, rvec, tvec)
    return rvec.reshape(3), tvec.reshape(3)


def _project(obj, rvec, tvec, K, D) -> np.ndarray:
    p, _ = cv2.projectPoints(np.asarray(obj, np.float64).reshape(-1, 1, 3), np.asarray(rvec, np.float64),
                             np.asarray(tvec, np.float64), K, D)
    return p.reshape(-1, 2)


def _pose_cov(obj, img, rvec, tvec, K, D) -> tuple[np.ndarray, float]:
    """Covariance of ``(rvec, tvec)`` from the pose fit alone (intrinsics held):
    ``sigma^2 (J^T J)^-1``, ``sigma^2`` the residual variance (2N - 6 degrees of freedom)."""
    p, J = cv2.projectPoints(obj.reshape(-1, 1, 3), rvec, tvec, K, D)
    res = p.reshape(-1, 2) - img
    s2 = float((res ** 2).sum() / (res.size - 6))
    Jp = J[:, :6]
    return s2 * np.linalg.inv(Jp.T @ Jp), math.sqrt(s2)


def _calibrate(objs, imgs, size, flags: int = 0):
    """``cv2.calibrateCameraExtended``; the standard model (k1 k2 p1 p2 k3) with ``flags`` 0."""
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, K, D, rv, tv, sd_int, _sd_ext, per_view = cv2.calibrateCameraExtended(
        [o.reshape(-1, 1, 3).astype(np.float32) for o in objs], [i.reshape(-1, 1, 2).astype(np.float32) for i in imgs],
        size, None, None, flags=flags, criteria=crit)
    return float(rms), K, D.reshape(-1), sd_int.reshape(-1), per_view.reshape(-1)


def _rms(a, b) -> float:
    return float(np.sqrt(np.mean(np.sum((np.asarray(a) - np.asarray(b)) ** 2, axis=-1))))


def _orientation(corners) -> str:
    """``landscape`` when the marker's long side (TL->TR) is within 45 deg of the image's
    horizontal, else ``portrait``."""
    c = np.asarray(corners)
    v = (c[1] - c[0]) + (c[2] - c[3])
    return "landscape" if abs(v[0]) >= abs(v[1]) else "portrait"


def _summ(v) -> dict:
    a = np.abs(np.asarray(v, np.float64))
    if a.size == 0:
        return {"n": 0, "median": None, "p90": None, "max": None}
    return {"n": int(a.size), "median": float(np.median(a)), "p90": float(np.percentile(a, 90)), "max": float(a.max())}


def load_opencv_left_intrinsics(path) -> tuple[np.ndarray, np.ndarray] | None:
    """K, D of OpenCV's own ``left_intrinsics.yml`` (or None)."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            return None
        return fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat().reshape(-1)
    finally:
        fs.release()


def _inside(corners, size) -> bool:
    c = np.asarray(corners)
    return bool(np.all((c >= -0.5) & (c <= np.array(size, np.float64) - 0.5)))


# --------------------------------------------------------------------------- ground truth
def ground_truth(files_dir, square_m: float = SQUARE_M, log=print) -> dict:
    """Calibrate each camera, pose each photo, project each marker's outline, and measure the
    ground truth's own error (see the module docstring and ``real_photos.py``)."""
    from markerdepth.geometry.planar import angles_from_pose

    files_dir = Path(files_dir)
    obj = inner_object_points(square_m)
    outers = {m: outer_object_points(m, square_m) for m in MARKERS}
    out = {"square_m": square_m, "markers": {m: {"squares": list(MARKERS[m]["squares"]), "name": MARKERS[m]["name"],
                                                 "size_m": list(marker_size_m(m, square_m)), "note": MARKERS[m]["note"]}
                                             for m in MARKERS},
           "method": {"corners": "cv2.findChessboardCorners (9 x 6, ADAPTIVE_THRESH | NORMALIZE_IMAGE) + "
                                 "grid put in the sheet's order (handedness + TL square black); cv2.cornerSubPix (half-"
                                 "window min(11, 0.4 s) px, the two outer columns min(11, 0.25 s); s the smallest corner "
                                 "spacing; 100 it / 1e-4 px)",
                      "calibration": "cv2.calibrateCameraExtended per camera, all its photos x 54 corners, flags 0 "
                                     "(fx, fy, cx, cy, k1 k2 p1 p2 k3)",
                      "pose": "cv2.solvePnP (ITERATIVE) + solvePnPRefineLM on the photo's 54 corners",
                      "range": "|t|: camera centre to the board's centre (= each marker's centre)",
                      "corners_px": "the marker outline's 4 corners projected with cv2.projectPoints, WITH the lens "
                                    "distortion (raw pixels)"},
           "cameras": {}, "photos": {}}
    grids = {}
    for cam in CAMERAS:
        names, imgs, skipped = [], [], {}
        size = None
        for n in PHOTOS[cam]:
            gray = cv2.imread(str(files_dir / n), cv2.IMREAD_GRAYSCALE)
            if gray is None:
                raise RuntimeError(f"{files_dir / n}: cannot be read (run fetch again)")
            size = (gray.shape[1], gray.shape[0])
            grid, info = find_corners(gray)
            if grid is None:
                skipped[n] = info
                log(f"  {n}: skipped ({info.get('reason')})")
                continue
            names.append(n)
            imgs.append(grid)
            grids[n] = (grid, info)
        objs = [obj] * len(imgs)
        rms, K, D, sd_int, per_view = _calibrate(objs, imgs, size)
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        radii = np.concatenate([np.linalg.norm(cv2.undistortPoints(g.reshape(-1, 1, 2), K, D).reshape(-1, 2), axis=1)
                                for g in imgs])
        r_max = float(radii.max())
        cal = {"photos": names, "skipped": skipped, "image_size": list(size), "rms_px": rms,
               "fx": float(fx), "fy": float(fy), "cx": float(cx), "cy": float(cy), "dist": [float(v) for v in D],
               "std_fx_fy_cx_cy_k1_k2_p1_p2_k3": [float(v) for v in sd_int[:9]],
               "fx_rel_sigma": float(sd_int[0] / fx), "per_view_rms_px": dict(zip(names, map(float, per_view))),
               "max_normalised_radius_of_corners": r_max}
        # the model's sensitivity: the same data with other usual calibration flags
        sens = {}
        for label, fl in (("fix_aspect_ratio", cv2.CALIB_FIX_ASPECT_RATIO), ("fix_k3", cv2.CALIB_FIX_K3),
                          ("zero_tangent", cv2.CALIB_ZERO_TANGENT_DIST), ("rational_8", cv2.CALIB_RATIONAL_MODEL)):
            rms2, K2, D2, _, _ = _calibrate(objs, imgs, size, fl)
            dr = [np.linalg.norm(_pose(obj, g, K2, D2)[1]) for g in imgs]
            sens[label] = {"rms_px": rms2, "fx": float(K2[0, 0]), "fy": float(K2[1, 1]), "range_rel": dr}
        log(f"{cam}: {len(names)} of {len(PHOTOS[cam])} photos, calibration RMS {rms:.3f} px, fx {fx:.2f} fy {fy:.2f} "
            f"cx {cx:.2f} cy {cy:.2f}, dist {np.round(D, 4).tolist()} (1-sigma fx {sd_int[0]:.2f} px = "
            f"{100 * sd_int[0] / fx:.3f} %)")
        loo = {"range": [], **{m: [] for m in MARKERS}}
        for i, n in enumerate(names):
            rvec, tvec = _pose(obj, imgs[i], K, D)
            R, _ = cv2.Rodrigues(rvec)
            cov, sig = _pose_cov(obj, imgs[i], rvec, tvec, K, D)
            g = np.concatenate([np.zeros(3), tvec / np.linalg.norm(tvec)])
            # leave-one-out: calibrate without this photo, pose it with those intrinsics
            _, K2, D2, _, _ = _calibrate(objs[:i] + objs[i + 1:], imgs[:i] + imgs[i + 1:], size)
            rv2, tv2 = _pose(obj, imgs[i], K2, D2)
            p = {"camera": cam, "rvec": rvec.tolist(), "tvec_m": tvec.tolist(), **angles_from_pose(R, tvec),
                 "reproj_rms_px": _rms(_project(obj, rvec, tvec, K, D), imgs[i]), "residual_sigma_px": sig,
                 "pose_range_sigma_rel": float(math.sqrt(g @ cov @ g) / np.linalg.norm(tvec)),
                 "loo_range_rel": float(np.linalg.norm(tv2) / np.linalg.norm(tvec) - 1.0),
                 "loo_rvec": rv2.tolist(), "loo_tvec_m": tv2.tolist(), "corner_info": grids[n][1],
                 "calib_flag_range_rel": {k: float(v["range_rel"][i] / np.linalg.norm(tvec) - 1.0)
                                          for k, v in sens.items()},
                 "markers": {}}
            loo["range"].append(p["loo_range_rel"])
            for m, outer in outers.items():
                corners = _project(outer, rvec, tvec, K, D)
                ideal = cv2.undistortPoints(corners.reshape(-1, 1, 2), K, D).reshape(-1, 2)
                _, Jc = cv2.projectPoints(outer.reshape(-1, 1, 3), rvec, tvec, K, D)
                cc = Jc[:, :6] @ cov @ Jc[:, :6].T
                c2 = _project(outer, rv2, tv2, K2, D2)
                rad = float(np.linalg.norm(ideal, axis=1).max())
                p["markers"][m] = {
                    "corners_px": corners.tolist(), "corners_inside_image": _inside(corners, size),
                    "orientation": _orientation(corners), "outline_normalised_radius_max": rad,
                    "outline_beyond_calibration_data": bool(rad > r_max),
                    "pose_corner_sigma_rms_px": float(math.sqrt(max(np.trace(cc), 0.0) / 4.0)),
                    "loo_corner_rms_px": _rms(c2, corners),
                    "loo_corner_max_px": float(np.linalg.norm(c2 - corners, axis=1).max())}
                if m == "inner8x5":  # its outline corners are measured X-corners: fitted vs detected
                    det = imgs[i][[0, PATTERN[0] - 1, PATTERN[0] * PATTERN[1] - 1, PATTERN[0] * (PATTERN[1] - 1)]]
                    p["markers"][m]["detected_corner_diff_rms_px"] = _rms(corners, det)
                loo[m].append(p["markers"][m]["loo_corner_rms_px"])
            out["photos"][n] = p
        cal["loo_range_rel"] = _summ(loo["range"])
        cal["loo_corner_rms_px"] = {m: _summ(loo[m]) for m in MARKERS}
        cal["calib_flag_range_rel"] = {k: _summ(np.array(v["range_rel"]) / np.array(
            [np.linalg.norm(out["photos"][n]["tvec_m"]) for n in names]) - 1.0) for k, v in sens.items()}
        for v in sens.values():
            del v["range_rel"]
        cal["calib_flag_sensitivity"] = sens
        out["cameras"][cam] = cal
        log(f"{cam}: leave-one-out range |diff| median {100 * cal['loo_range_rel']['median']:.3f} % max "
            f"{100 * cal['loo_range_rel']['max']:.3f} %; outline corners RMS diff "
            + "; ".join(f"{m} median {cal['loo_corner_rms_px'][m]['median']:.3f} px max "
                        f"{cal['loo_corner_rms_px'][m]['max']:.3f} px" for m in MARKERS))
        log(f"{cam}: other calibration flags change the ranges by at most "
            + ", ".join(f"{k} {100 * v['max']:.3f} %" for k, v in cal["calib_flag_range_rel"].items()))
    # OpenCV's own left calibration (shipped beside the photos): another pipeline on the same photos
    ocv = load_opencv_left_intrinsics(files_dir / "left_intrinsics.yml")
    if ocv is not None:
        Ko, Do = ocv
        dr, dc = [], {m: [] for m in MARKERS}
        for n in out["cameras"]["left"]["photos"]:
            p = out["photos"][n]
            rv, tv = _pose(obj, grids[n][0], Ko, Do)
            dr.append(float(np.linalg.norm(tv) / p["range_m"] - 1.0))
            p["opencv_shipped_calib_range_rel"] = dr[-1]
            for m in MARKERS:
                dc[m].append(_rms(_project(outers[m], rv, tv, Ko, Do), p["markers"][m]["corners_px"]))
        out["opencv_shipped_left_calibration"] = {
            "file": "left_intrinsics.yml", "flags": "CALIB_FIX_ASPECT_RATIO (its 'flags: 2'), its own corners",
            "avg_reprojection_error_px": 0.3926, "fx": float(Ko[0, 0]), "fy": float(Ko[1, 1]), "cx": float(Ko[0, 2]),
            "cy": float(Ko[1, 2]), "dist": [float(v) for v in Do], "range_rel": _summ(dr),
            "range_rel_signed_median": float(np.median(dr)), "corner_rms_px": {m: _summ(dc[m]) for m in MARKERS}}
        log(f"left with OpenCV's shipped left_intrinsics.yml (fx {Ko[0, 0]:.2f}): range differs by median "
            f"{100 * np.median(dr):+.3f} % (max |diff| {100 * np.max(np.abs(dr)):.3f} %), corners RMS "
            + "; ".join(f"{m} median {np.median(dc[m]):.3f} px max {np.max(dc[m]):.3f} px" for m in MARKERS))
    out["stereo"] = _stereo_check(out, grids, obj, outers, square_m, log)
    out["printed_extent"] = printed_extent(files_dir, out, square_m)
    pe = out["printed_extent"]
    log("printed pattern: outer black squares end "
        + ", ".join(f"{k} {v['median']:.2f}" for k, v in pe["edges_squares_beyond_outer_inner_corners"].items())
        + " squares beyond the outer inner corners (a full square would be 1.00)")
    return out


def _stereo_check(out, grids, obj, outers, square_m, log) -> dict:
    """Held-out stereo consistency: the two cameras saw each view at once. For each pair,
    ``cv2.stereoCalibrate`` (intrinsics fixed) on the OTHER pairs gives the rig (R, T); the left
    camera's board pose carried through it predicts the right camera's range and outline."""
    cams = out["cameras"]
    pairs = [v for v in VIEWS if f"left{v:02d}.jpg" in out["photos"] and f"right{v:02d}.jpg" in out["photos"]]
    if len(pairs) < 4:
        return {"pairs": len(pairs), "note": "too few pairs"}
    KD = {cam: (_K(cams[cam]), np.array(cams[cam]["dist"])) for cam in CAMERAS}
    size = tuple(cams["left"]["image_size"])
    L = [grids[f"left{v:02d}.jpg"][0] for v in pairs]
    Rr = [grids[f"right{v:02d}.jpg"][0] for v in pairs]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)

    def stereo(idx):
        o = [obj.reshape(-1, 1, 3).astype(np.float32)] * len(idx)
        rms, *_, R, T, _E, _F = cv2.stereoCalibrate(
            o, [L[i].reshape(-1, 1, 2).astype(np.float32) for i in idx],
            [Rr[i].reshape(-1, 1, 2).astype(np.float32) for i in idx],
            KD["left"][0], KD["left"][1], KD["right"][0], KD["right"][1], size, flags=cv2.CALIB_FIX_INTRINSIC,
            criteria=crit)
        return float(rms), R, T.reshape(3)

    rms_all, R_all, T_all = stereo(list(range(len(pairs))))
    dr, dc = [], {m: [] for m in MARKERS}
    for i, v in enumerate(pairs):
        _, R, T = stereo([j for j in range(len(pairs)) if j != i])
        pl = out["photos"][f"left{v:02d}.jpg"]
        pr = out["photos"][f"right{v:02d}.jpg"]
        Rl, _ = cv2.Rodrigues(np.array(pl["rvec"]))
        rv2 = cv2.Rodrigues(R @ Rl)[0]
        t2 = R @ np.array(pl["tvec_m"]) + T
        dr.append(float(np.linalg.norm(t2) / pr["range_m"] - 1.0))
        pr["stereo_loo_range_rel"] = dr[-1]
        for m in MARKERS:
            e = _rms(_project(outers[m], rv2, t2, *KD["right"]), pr["markers"][m]["corners_px"])
            dc[m].append(e)
            pr["markers"][m]["stereo_loo_corner_rms_px"] = e
    res = {"pairs": len(pairs), "rms_px_all_pairs": rms_all, "baseline_m": float(np.linalg.norm(T_all)),
           "baseline_squares": float(np.linalg.norm(T_all) / square_m), "T_m": T_all.tolist(),
           "rotation_deg": float(np.degrees(np.linalg.norm(cv2.Rodrigues(R_all)[0]))),
           "held_out_range_rel": _summ(dr), "held_out_range_rel_signed_median": float(np.median(dr)),
           "held_out_corner_rms_px": {m: _summ(dc[m]) for m in MARKERS}}
    log(f"stereo: {len(pairs)} pairs, RMS {rms_all:.3f} px, baseline {res['baseline_squares']:.2f} squares "
        f"({100 * res['baseline_m']:.2f} cm at {100 * square_m:.1f} cm squares), rotation {res['rotation_deg']:.2f} deg; "
        f"held-out right range from the left pose |diff| median {100 * res['held_out_range_rel']['median']:.3f} % max "
        f"{100 * res['held_out_range_rel']['max']:.3f} %; outline RMS "
        + "; ".join(f"{m} median {res['held_out_corner_rms_px'][m]['median']:.3f} px max "
                    f"{res['held_out_corner_rms_px'][m]['max']:.3f} px" for m in MARKERS))
    return res


def printed_extent(files_dir, gt: dict, square_m: float = SQUARE_M) -> dict:
    """Where the printed pattern ends: for each black square of the outer columns and rows, the
    distance (in squares, along the plane) from the outer inner corners' line to the square's
    outer edge, where the grey profile sampled through the pose crosses mid-way between that
    square's black and its inner neighbour's white. A full square reads 1.0."""
    files_dir = Path(files_dir)
    res = {"left": [], "right": [], "top": [], "bottom": []}
    t = np.arange(0.1, 1.6, 0.005)
    for n, p in gt["photos"].items():
        c = gt["cameras"][p["camera"]]
        K, D = _K(c), np.array(c["dist"])
        im = cv2.imread(str(files_dir / n), cv2.IMREAD_GRAYSCALE).astype(np.float32)
        size = np.array(c["image_size"])

        def samp(xy):
            xy = np.asarray(xy, np.float64).reshape(-1, 2)
            uv = _project(np.concatenate([xy * square_m, np.zeros((len(xy), 1))], 1), p["rvec"], p["tvec_m"], K, D)
            ok = np.all((uv >= 0) & (uv <= size - 1), axis=1)
            v = cv2.remap(im, uv[:, None, 0].astype(np.float32), uv[:, None, 1].astype(np.float32),
                          cv2.INTER_LINEAR).ravel()
            return np.where(ok, v, np.nan)

        def edge(start, d, white_pt):
            v = samp(np.array(start)[None] + t[:, None] * np.array(d)[None])
            if np.isnan(v).any():
                return None
            black = float(np.median(v[(t > 0.1) & (t < 0.3)]))
            white = float(samp([white_pt])[0])
            k = np.where(v > 0.5 * (black + white))[0]
            return float(t[k[0]]) if len(k) and white - black > 40 else None

        # board squares (row, col) black where row + col is even; inner corners at x = -4..4, y = -2.5..2.5
        for y in (-3.0, -1.0, 1.0, 3.0):  # column 0, rows 0, 2, 4, 6
            res["left"].append(edge((-4.0, y), (-1, 0), (-3.5, y)))
        for y in (-2.0, 0.0, 2.0):  # column 9, rows 1, 3, 5
            res["right"].append(edge((4.0, y), (1, 0), (3.5, y)))
        for x in (-4.5, -2.5, -0.5, 1.5, 3.5):  # rows 0 and 6, even columns
            res["top"].append(edge((x, -2.5), (0, -1), (x, -2.0)))
            res["bottom"].append(edge((x, 2.5), (0, 1), (x, 2.0)))
    return {"method": "per outer black square, the distance along the plane (squares) from the outer inner "
                      "corners' line to where the grey profile through the pose crosses mid-way between the "
                      "square's black and its inner neighbour's white; a full square reads 1.0",
            "edges_squares_beyond_outer_inner_corners": {k: _summ([x for x in v if x is not None]) for k, v in res.items()}}


# --------------------------------------------------------------------------- dataset
def ros_camera_info_yaml(cam_name: str, width: int, height: int, K: np.ndarray, D) -> str:
    """A ROS ``camera_info`` YAML (camera_calibration_parsers' layout)."""
    def mat(rows, cols, vals):
        return f"  rows: {rows}\n  cols: {cols}\n  data: [" + ", ".join(repr(float(v)) for v in vals) + "]\n"

    D = list(np.asarray(D, np.float64).reshape(-1)) or [0.0] * 5
    P = np.hstack([K, np.zeros((3, 1))])
    return (f"image_width: {width}\nimage_height: {height}\ncamera_name: {cam_name}\n"
            f"camera_matrix:\n{mat(3, 3, K.reshape(-1))}distortion_model: plumb_bob\n"
            f"distortion_coefficients:\n{mat(1, len(D), D)}rectification_matrix:\n{mat(3, 3, np.eye(3).reshape(-1))}"
            f"projection_matrix:\n{mat(3, 4, P.reshape(-1))}")


def write_dataset(gt: dict, manifest: dict, files_dir, out_dir, marker: str = DEFAULT_MARKER,
                  undistorted: bool = False, log=print) -> Path:
    """Write one dataset folder for ``marker``: the raw photos, or with ``undistorted`` the
    photos remapped by ``cv2.undistort`` onto the same ``K`` without distortion (PNG)."""
    from markerdepth.atomic import atomic_write_text
    from markerdepth.geometry.camera import Camera, load_camera_file, save_camera_file
    from markerdepth.formats.labels import write_jsonl

    files_dir, out = Path(files_dir), Path(out_dir)
    for sub in ("images", "absent"):
        if (out / sub).is_dir():
            shutil.rmtree(out / sub)
        (out / sub).mkdir(parents=True)
    W_m, H_m = marker_size_m(marker, gt["square_m"])
    outer = outer_object_points(marker, gt["square_m"])
    cams = {}
    for cam in CAMERAS:
        c = gt["cameras"][cam]
        w, h = c["image_size"]
        dist = [0.0] * 5 if undistorted else c["dist"]
        camera = Camera(w, h, c["fx"], c["fy"], c["cx"], c["cy"], dist, "pinhole", f"{cam} camera")
        cams[cam] = camera
        extra = {"camera_name": f"opencv_sample_{cam}",
                 "calibration": f"markerdepth benchmarks/real_photos.py: cv2.calibrateCameraExtended, "
                                f"{len(c['photos'])} photos x 54 corners, k1 k2 p1 p2 k3"
                                + ("; the images were undistorted onto this ideal camera" if undistorted else "")}
        save_camera_file(camera, out / f"camera_{cam}.yaml", rms_px=c["rms_px"], extra=extra)
        atomic_write_text(out / f"camera_{cam}_ros.yaml",
                          ros_camera_info_yaml(f"opencv_sample_{cam}", w, h, camera.K, dist))
        for f in (f"camera_{cam}.yaml", f"camera_{cam}_ros.yaml"):
            back = load_camera_file(out / f)
            if not np.allclose(back.intrinsics, camera.intrinsics) or not np.allclose(list(back.dist) or [0.0] * 5, dist):
                raise RuntimeError(f"{f}: reads back differently: {back}")
    rows, per_cam = [], {cam: [] for cam in CAMERAS}
    for n, p in gt["photos"].items():
        cam = p["camera"]
        c = gt["cameras"][cam]
        pm = p["markers"][marker]
        src = files_dir / n
        if undistorted:
            K = _K(c)
            und = cv2.undistort(cv2.imread(str(src), cv2.IMREAD_UNCHANGED), K, np.array(c["dist"]), None, K)
            name = f"images/{Path(n).stem}.png"
            cv2.imwrite(str(out / name), und)
            corners = _project(outer, p["rvec"], p["tvec_m"], K, np.zeros(5))
        else:
            name = f"images/{n}"
            shutil.copyfile(src, out / name)
            corners = np.asarray(pm["corners_px"])
        camera = cams[cam]
        gt_err = {k: p[k] for k in ("reproj_rms_px", "pose_range_sigma_rel", "loo_range_rel", "stereo_loo_range_rel")
                  if k in p}
        gt_err.update({k: pm[k] for k in ("pose_corner_sigma_rms_px", "loo_corner_rms_px", "stereo_loo_corner_rms_px",
                                          "outline_beyond_calibration_data") if k in pm})
        row = {"image": name, "range_m": p["range_m"], "depth_m": p["depth_m"],
               "view_angle_deg": p["view_angle_deg"], "tilt_deg": p["tilt_deg"], "pan_deg": p["pan_deg"],
               "roll_deg": p["roll_deg"], "corners_px": np.round(corners, 4).tolist(),
               "fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy, "dist": list(camera.dist),
               "width": camera.width, "height": camera.height, "hfov_deg": camera.hfov_deg,
               "camera": cam, "camera_file": f"camera_{cam}.yaml", "orientation": pm["orientation"],
               "corners_inside_image": _inside(corners, camera.size), "gt_error": gt_err,
               "source": f"{manifest['package']} {manifest['version']}: {manifest['deb_path_prefix']}{n}"}
        rows.append(row)
        per_cam[cam].append(row)
    absent = []
    for n in ABSENT:
        shutil.copyfile(files_dir / n, out / "absent" / n)
        absent.append({"image": f"absent/{n}", "absent": True,
                       "source": f"{manifest['package']} {manifest['version']}: {manifest['deb_path_prefix']}{n}"})
    write_jsonl(out / "labels.jsonl", rows + absent)
    for cam in CAMERAS:
        write_jsonl(out / f"labels_{cam}.jsonl", per_cam[cam])
    write_jsonl(out / "labels_absent.jsonl", absent)
    cv2.imwrite(str(out / "template.png"), render_template(marker))
    atomic_write_text(out / "marker.json", json.dumps(
        {"name": MARKERS[marker]["name"], "width_m": W_m, "height_m": H_m, "squares": list(MARKERS[marker]["squares"]),
         "square_m": gt["square_m"], "note": MARKERS[marker]["note"] + "; the square size is assumed (not in the data)"},
        indent=2) + "\n")
    atomic_write_text(out / "ground_truth.json", json.dumps(
        {"source": manifest, "marker": marker, "undistorted": undistorted, **gt}, indent=2, allow_nan=False) + "\n")
    atomic_write_text(out / "SOURCE.txt", (
        f"Photos from the Debian package {manifest['package']} {manifest['version']} "
        f"({manifest['deb_path_prefix']}), licence {manifest['license']}.\n{manifest['license_note']}\n"
        f"Marker: {MARKERS[marker]['name']}: {MARKERS[marker]['note']}.\n"
        "Built by markerdepth benchmarks/real_photos.py build; ground truth and its own error in ground_truth.json.\n"
        + ("Images: cv2.undistort onto the calibrated K (no distortion), PNG; camera files without distortion.\n"
           if undistorted else "")))
    log(f"dataset: {out} ({marker}{', undistorted' if undistorted else ''}: {len(rows)} photos with the marker, "
        f"{len(absent)} without)")
    return out
