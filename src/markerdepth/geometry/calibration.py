"""Camera calibration (``markerdepth calibrate``): a :class:`~markerdepth.geometry.camera.Camera` from

* photos of a calibration board (:func:`calibrate_board`): a chessboard or a ChArUco board,
  OpenCV's ``calibrateCameraExtended`` (or ``cv2.fisheye.calibrate``) on the detected corners,
  with the intrinsics' standard deviations and each photo's reprojection error;
* the marker's own captured frames at known ranges (:func:`calibrate_from_captures`): a
  Levenberg-Marquardt fit of the focal length (fx = fy) and, where the frames constrain them,
  the principal point and k1, over the four corners of every frame and its measured range.

A calibration that is clearly bad is refused with an ``InputError`` that says why (see
:class:`BoardLimits` and :class:`CaptureOptions` for the thresholds; ``docs/camera.md``).
Pixel coordinates as everywhere: x right, y down, origin at the top-left pixel's centre.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..config import check_positive
from ..errors import InputError, MarkerDepthError
from .camera import FISHEYE, PINHOLE, Camera, check_image_size
from .lsq import levenberg_marquardt, normal_inverse

CHESSBOARD, CHARUCO = "chessboard", "charuco"
BOARDS = (CHESSBOARD, CHARUCO)
# standard: k1 k2 p1 p2 k3 (OpenCV's default); no-k3: k3 fixed at 0; rational: 8 coefficients
LENSES = ("standard", "no-k3", "rational", "fisheye")
_INTR_NAMES = ("fx", "fy", "cx", "cy")
_DIST_NAMES = {"standard": ("k1", "k2", "p1", "p2", "k3"), "no-k3": ("k1", "k2", "p1", "p2", "k3"),
               "rational": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"), "fisheye": ("k1", "k2", "k3", "k4")}
MIN_CHARUCO_CORNERS = 8


# ====================================================================== boards
@dataclass(frozen=True)
class Board:
    """A calibration target.

    * ``chessboard``: ``cols`` x ``rows`` INNER corners (OpenCV's ``patternSize``; a board of
      10 x 7 squares has 9 x 6), squares of ``square_m`` metres.
    * ``charuco``: ``cols`` x ``rows`` SQUARES (``cv2.aruco.CharucoBoard``'s size), squares of
      ``square_m``, ArUco markers of ``marker_m`` from the ``cv2.aruco`` dictionary named by
      ``dictionary`` (e.g. ``DICT_5X5_100``); ``legacy`` for boards made with OpenCV < 4.6.

    The square size scales only the board's poses, not the intrinsics.
    """

    kind: str = CHESSBOARD
    cols: int = 9
    rows: int = 6
    square_m: float = 0.025
    marker_m: float | None = None
    dictionary: str = "DICT_5X5_100"
    legacy: bool = False

    def __post_init__(self):
        if self.kind not in BOARDS:
            raise InputError(f"--board: {self.kind!r} is not one of {', '.join(BOARDS)}")
        lo = 3 if self.kind == CHESSBOARD else 2
        for name, v in (("--cols", self.cols), ("--rows", self.rows)):
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or not lo <= v <= 200:
                what = "inner corners" if self.kind == CHESSBOARD else "squares"
                raise InputError(f"{name}: {v!r} must be a whole number of {what}, {lo}-200")
        check_positive(self.square_m, "--square-m")
        if self.kind == CHARUCO:
            _check_charuco(self)

    @property
    def n_points(self) -> int:
        """Corners a complete view has."""
        return self.cols * self.rows if self.kind == CHESSBOARD else (self.cols - 1) * (self.rows - 1)

    def object_points(self) -> np.ndarray:
        """Chessboard inner corners in the board's frame, row by row, ``(cols * rows, 3)`` float32 m."""
        j, i = np.mgrid[0:self.rows, 0:self.cols]
        pts = np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], 1) * self.square_m
        return pts.astype(np.float32)

    def describe(self) -> str:
        if self.kind == CHESSBOARD:
            return f"chessboard {self.cols}x{self.rows} inner corners, {self.square_m * 1000:g} mm squares"
        return (f"ChArUco {self.cols}x{self.rows} squares, {self.square_m * 1000:g} mm squares, "
                f"{self.marker_m * 1000:g} mm {self.dictionary} markers")

    def to_json(self) -> dict:
        d = {"kind": self.kind, "cols": int(self.cols), "rows": int(self.rows), "square_m": float(self.square_m)}
        if self.kind == CHARUCO:
            d.update(marker_m=float(self.marker_m), dictionary=self.dictionary, legacy=bool(self.legacy))
        return d


def _check_charuco(board: Board) -> None:
    if not hasattr(cv2, "aruco") or not hasattr(cv2.aruco, "CharucoDetector"):
        raise InputError("--board charuco needs OpenCV 4.7 or newer with the aruco module")
    if board.marker_m is None:
        raise InputError("--marker-m: a ChArUco board needs the side of its ArUco markers (metres)")
    m = check_positive(board.marker_m, "--marker-m")
    if m >= board.square_m:
        raise InputError(f"--marker-m: the markers ({m} m) must be smaller than the squares ({board.square_m} m)")
    if not str(board.dictionary).startswith("DICT_") or not hasattr(cv2.aruco, str(board.dictionary)):
        raise InputError(f"--dictionary: {board.dictionary!r} is not a cv2.aruco dictionary (e.g. DICT_5X5_100)")
    n_markers = (board.cols * board.rows) // 2
    size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary)).bytesList.shape[0]
    if n_markers > size:
        raise InputError(f"--dictionary: {board.dictionary} has {size} markers, a {board.cols}x{board.rows} "
                         f"ChArUco board needs {n_markers}")


def charuco_board(board: Board):
    """The ``cv2.aruco.CharucoBoard`` a :class:`Board` of kind ``charuco`` describes."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary))
    cb = cv2.aruco.CharucoBoard((int(board.cols), int(board.rows)), float(board.square_m), float(board.marker_m), d)
    if board.legacy:
        cb.setLegacyPattern(True)
    return cb


@dataclass(frozen=True)
class BoardView:
    """One photo's detected board: ``object_points (N, 3)`` float32 m in the board's frame and
    ``image_points (N, 2)`` float32 raw px."""

    name: str
    object_points: np.ndarray
    image_points: np.ndarray


def _find_chessboard(gray: np.ndarray, board: Board) -> tuple[np.ndarray | None, str]:
    """Chessboard corners ``(N, 2)`` float32, or None and why not: found by the sector-based
    detector (the classic one where it fails), then refined by ``cornerSubPix``. The refinement
    matters: on synthetic photos of a distorted lens, the sector detector's own corners biased
    fx by +0.1 to +0.4 % (with or without its ACCURACY flag); refined, by 0.01 %."""
    size = (int(board.cols), int(board.rows))
    ok, c = cv2.findChessboardCornersSB(gray, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        ok, c = cv2.findChessboardCorners(gray, size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None, f"chessboard of {size[0]}x{size[1]} inner corners not found"
    c = c.reshape(-1, 2).astype(np.float32)
    grid = c.reshape(size[1], size[0], 2)
    step = min(float(np.linalg.norm(np.diff(grid, axis=1), axis=2).min()),
               float(np.linalg.norm(np.diff(grid, axis=0), axis=2).min()))
    win = int(np.clip(step / 3.0, 2, 11))  # the (2 win + 1) px window stays inside the neighbouring squares
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-3)
    return cv2.cornerSubPix(gray, c.reshape(-1, 1, 2), (win, win), (-1, -1), crit).reshape(-1, 2), ""


def _find_charuco(gray: np.ndarray, board: Board) -> tuple[tuple | None, str]:
    """ChArUco corners: ``((N, 3) object, (N, 2) image)`` or None and why not."""
    cb = charuco_board(board)
    corners, ids, _, marker_ids = cv2.aruco.CharucoDetector(cb).detectBoard(gray)
    n = 0 if ids is None else len(ids)
    if n < MIN_CHARUCO_CORNERS:
        seen = 0 if marker_ids is None else len(marker_ids)
        return None, (f"ChArUco board not found ({seen} ArUco markers, {n} chessboard corners; "
                      f"need {MIN_CHARUCO_CORNERS})")
    obj, img = cb.matchImagePoints(corners, ids)
    obj = np.asarray(obj, np.float32).reshape(-1, 3)
    xy = obj[:, :2] - obj[:, :2].mean(0)
    sv = np.linalg.svd(xy, compute_uv=False)
    if sv[1] < 1e-3 * sv[0]:
        return None, f"the {n} ChArUco corners found lie on one line"
    return (obj, np.asarray(img, np.float32).reshape(-1, 2)), ""


def find_board_corners(gray: np.ndarray, board: Board) -> tuple[tuple | None, str]:
    """The board in a grey uint8 image: ``((N, 3) object points m, (N, 2) image points px)``
    float32, or ``(None, reason)`` when it is not found."""
    if board.kind == CHARUCO:
        return _find_charuco(gray, board)
    c, why = _find_chessboard(gray, board)
    return ((board.object_points(), c), "") if c is not None else (None, why)


def _item_name(item, index: int) -> str:
    """The name of an image given as a path, an array (``image <index>``) or a ``(name, array)`` pair."""
    if isinstance(item, tuple) and len(item) == 2:
        return str(item[0])
    return f"image {index}" if isinstance(item, np.ndarray) else str(item)


def _load_gray(item, name: str) -> np.ndarray:
    """The grey uint8 image of a path, an array or a ``(name, array)`` pair."""
    from ..formats.imageio import read_image, to_gray_u8

    if isinstance(item, tuple) and len(item) == 2:
        return to_gray_u8(np.asarray(item[1]), name)
    if isinstance(item, np.ndarray):
        return to_gray_u8(item, name)
    return read_image(Path(item), gray=True)


def detect_board_views(images, board: Board) -> tuple[list[BoardView], dict[str, str], tuple[int, int] | None]:
    """Find the board in every image (paths, arrays or ``(name, array)`` pairs).

    Returns ``(views, rejected, image_size)``: an image that cannot be read, where the board is
    not found, or whose size differs from that of most photos showing the board goes to
    ``rejected`` (name -> reason); ``image_size`` is ``(W, H)`` of those (None if none). A stray
    photo of another size (even the first) does not decide the camera.
    """
    found, rejected = [], {}
    for i, item in enumerate(images):
        name = _item_name(item, i)
        try:
            gray = _load_gray(item, name)
        except MarkerDepthError as e:
            msg = str(e)
            rejected[name] = msg[len(name) + 2:] if msg.startswith(name + ": ") else msg
            continue
        pts, why = find_board_corners(gray, board)
        if pts is None:
            rejected[name] = why
        else:
            found.append(((gray.shape[1], gray.shape[0]), BoardView(name, pts[0], pts[1])))
    if not found:
        return [], rejected, None
    sizes = [wh for wh, _ in found]
    size = max(set(sizes), key=lambda wh: (sizes.count(wh), -sizes.index(wh)))
    views = []
    for wh, view in found:
        if wh == size:
            views.append(view)
        else:
            rejected[view.name] = f"image is {wh[0]}x{wh[1]}, most board photos are {size[0]}x{size[1]} (one camera, one size)"
    return views, rejected, size


# ================================================================ board fits
@dataclass(frozen=True)
class BoardLimits:
    """When a board calibration is refused (documented in ``docs/camera.md``).

    * fewer than ``min_views`` usable photos (3: fewer do not fix 4 intrinsics and distortion);
    * RMS reprojection error above ``max_rms_px`` (1 px: a good board photo set gives 0.1-0.5 px;
      more means blur, a bent board, or wrong ``--cols/--rows/--square-m``);
    * a focal length's standard deviation above ``max_focal_rel_std`` of it (2 %), or the
      principal point's above ``max_pp_std_frac`` of the image size (5 %): too few or too
      similar views;
    * the principal point outside the image, ``|fx / fy - 1|`` above ``max_aspect_dev`` (10 %),
      or a lens model that folds back (its radial distortion stops growing) inside the image.

    A photo whose own error exceeds ``outlier_factor`` (3) x the median and ``max_rms_px`` is
    dropped as misdetected and the rest are calibrated again.
    """

    min_views: int = 3
    max_rms_px: float = 1.0
    max_focal_rel_std: float = 0.02
    max_pp_std_frac: float = 0.05
    max_aspect_dev: float = 0.10
    outlier_factor: float = 3.0


@dataclass(frozen=True)
class BoardCalibration:
    """Result of :func:`calibrate_board`: the camera, its RMS reprojection error (px, over all
    corners), each used photo's RMS error, the photos rejected and why, the 1-sigma standard
    deviations of the fitted intrinsics and distortion coefficients (names ``fx fy cx cy k1
    ...``; empty for ``fisheye``, which OpenCV gives none for), the parameters held fixed, the
    views used and notes (advice that did not refuse the calibration)."""

    camera: Camera
    rms_px: float
    per_view_errors_px: dict
    rejected: dict
    std: dict
    fixed: tuple
    views: tuple
    board: Board
    lens: str
    coverage: float
    notes: tuple = ()

    @property
    def used(self) -> tuple[str, ...]:
        return tuple(v.name for v in self.views)

    def to_json(self) -> dict:
        return {"method": "board", "board": self.board.to_json(), "lens": self.lens,
                "camera": self.camera.to_dict(), "rms_px": self.rms_px,
                "per_view_errors_px": dict(self.per_view_errors_px), "std": dict(self.std),
                "fixed": list(self.fixed), "used": list(self.used), "rejected": dict(self.rejected),
                "coverage": self.coverage, "notes": list(self.notes)}


@dataclass(frozen=True)
class _Fit:
    rms: float
    K: np.ndarray
    dist: np.ndarray
    std: dict
    per_view: np.ndarray


def _opencv_fit(views, size: tuple[int, int], lens: str) -> _Fit:
    """``cv2.calibrateCameraExtended`` (or ``cv2.fisheye.calibrate``) on the views."""
    if lens == "fisheye":
        return _fisheye_fit(views, size)
    flags = {"standard": 0, "no-k3": cv2.CALIB_FIX_K3, "rational": cv2.CALIB_RATIONAL_MODEL}[lens]
    obj = [v.object_points.reshape(-1, 1, 3).astype(np.float32) for v in views]
    img = [v.image_points.reshape(-1, 1, 2).astype(np.float32) for v in views]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    try:
        rms, K, D, _, _, std_i, _, per_view = cv2.calibrateCameraExtended(obj, img, size, None, None, flags=flags,
                                                                          criteria=crit)
    except cv2.error as e:
        raise InputError(f"calibration failed in OpenCV ({str(e).strip().splitlines()[-1][:200]})") from None
    names = _INTR_NAMES + _DIST_NAMES[lens]
    std_i = np.asarray(std_i, np.float64).ravel()
    std = {n: float(s) for n, s in zip(names, std_i) if not (lens == "no-k3" and n == "k3")}
    D = np.asarray(D, np.float64).ravel()[:len(_DIST_NAMES[lens])]
    return _Fit(float(rms), np.asarray(K, np.float64), D, std, np.asarray(per_view, np.float64).ravel())


def _fisheye_fit(views, size: tuple[int, int]) -> _Fit:
    """``cv2.fisheye.calibrate``; per-view errors recomputed (it gives none, nor deviations)."""
    obj = [v.object_points.reshape(-1, 1, 3).astype(np.float64) for v in views]
    img = [v.image_points.reshape(-1, 1, 2).astype(np.float64) for v in views]
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    try:
        _, K, D, rvecs, tvecs = cv2.fisheye.calibrate(obj, img, size, np.zeros((3, 3)), np.zeros(4), flags=flags,
                                                      criteria=crit)
    except cv2.error as e:
        raise InputError(f"fisheye calibration failed in OpenCV ({str(e).strip().splitlines()[-1][:200]})") from None
    sq, per_view = 0.0, []
    for o, i, r, t in zip(obj, img, rvecs, tvecs):
        p, _ = cv2.fisheye.projectPoints(o, r, t, K, D)
        e2 = np.sum((p.reshape(-1, 2) - i.reshape(-1, 2)) ** 2, axis=1)
        per_view.append(math.sqrt(float(e2.mean())))
        sq += float(e2.sum())
    rms = math.sqrt(sq / sum(len(o) for o in obj))
    return _Fit(rms, np.asarray(K, np.float64), np.asarray(D, np.float64).ravel(), {}, np.asarray(per_view))


def _camera_of(fit: _Fit, size: tuple[int, int], lens: str, source: str) -> Camera:
    K = fit.K
    return Camera(size[0], size[1], K[0, 0], K[1, 1], K[0, 2], K[1, 2], fit.dist,
                  FISHEYE if lens == "fisheye" else PINHOLE, source)


def lens_fold_radius(camera: Camera) -> float | None:
    """Where the camera's radial distortion folds back inside the image: the distorted,
    normalised radius (``|(x - cx) / fx, (y - cy) / fy|``) at which it stops growing, or
    None when it grows monotonically out to the farthest image corner (tangential terms
    ignored). A fitted model that folds inside the image maps two directions onto one pixel:
    its higher coefficients were extrapolated beyond the board's coverage."""
    W, H = camera.size
    xs, ys = np.array([-0.5, W - 0.5]), np.array([-0.5, H - 0.5])
    rho = max(math.hypot((x - camera.cx) / camera.fx, (y - camera.cy) / camera.fy) for x in xs for y in ys)
    d = np.asarray(camera.dist, np.float64)
    if camera.model == FISHEYE:
        th = np.linspace(0.0, math.pi / 2 - 1e-4, 4000)
        rd = th * (1 + sum(d[i] * th ** (2 * i + 2) for i in range(4)))
    else:
        k = np.zeros(8)
        k[:min(len(d), 8)] = d[:8]
        r = np.linspace(0.0, max(5.0 * rho, 3.0), 8000)
        r2 = r * r
        rd = r * (1 + k[0] * r2 + k[1] * r2 ** 2 + k[4] * r2 ** 3) / (1 + k[5] * r2 + k[6] * r2 ** 2 + k[7] * r2 ** 3)
    drop = np.nonzero(np.diff(rd) <= 0)[0]
    reach = float(rd[:drop[0] + 1].max()) if len(drop) else float(rd.max())
    return None if reach >= rho else reach


def board_coverage(views, size: tuple[int, int]) -> float:
    """Fraction (0-1) of the image inside the union of the boards' convex hulls."""
    s = 8
    mask = np.zeros(((size[1] + s - 1) // s, (size[0] + s - 1) // s), np.uint8)
    for v in views:
        hull = cv2.convexHull(np.round((v.image_points + 0.5) / s).astype(np.int32).reshape(-1, 1, 2))
        cv2.fillConvexPoly(mask, hull, 1)
    return float(mask.mean())


def board_problems(camera: Camera, fit_rms: float, std: dict, limits: BoardLimits) -> list[str]:
    """Why a board calibration is not to be trusted (empty: it is accepted)."""
    out = [f"the views do not constrain {k} (its deviation is {v})" for k, v in std.items() if not math.isfinite(v)]
    if fit_rms > limits.max_rms_px:
        out.append(f"RMS reprojection error {fit_rms:.3f} px is above {limits.max_rms_px:g} px (blurred or "
                   f"overexposed photos, a board that is not flat, or a wrong --cols/--rows/--square-m?)")
    W, H = camera.size
    if not (-0.5 <= camera.cx <= W - 0.5 and -0.5 <= camera.cy <= H - 0.5):
        out.append(f"principal point ({camera.cx:.1f}, {camera.cy:.1f}) lies outside the {W}x{H} image")
    if abs(camera.fx / camera.fy - 1.0) > limits.max_aspect_dev:
        out.append(f"fx / fy = {camera.fx / camera.fy:.3f}: pixels this far from square are implausible "
                   f"(more than {limits.max_aspect_dev:.0%} off)")
    for k, f in (("fx", camera.fx), ("fy", camera.fy)):
        if k in std and math.isfinite(std[k]) and std[k] > limits.max_focal_rel_std * f:
            out.append(f"{k} is uncertain: +- {std[k]:.1f} px is {std[k] / f:.1%} of {f:.1f} (limit "
                       f"{limits.max_focal_rel_std:.0%}; photograph the board tilted by 20-45 deg in several "
                       f"directions)")
    for k, n in (("cx", W), ("cy", H)):
        if k in std and math.isfinite(std[k]) and std[k] > limits.max_pp_std_frac * n:
            out.append(f"{k} is uncertain: +- {std[k]:.1f} px is {std[k] / n:.1%} of the image size (limit "
                       f"{limits.max_pp_std_frac:.0%})")
    fold = lens_fold_radius(camera)
    if fold is not None:
        out.append(f"the fitted lens model folds back at {fold:.2f} focal lengths from the centre, inside the "
                   f"image: its distortion was extrapolated beyond the board; cover the image corners with the "
                   f"board or use --lens no-k3")
    return out


def _outliers(per_view: np.ndarray, limits: BoardLimits) -> np.ndarray:
    """Indices of views whose error is ``outlier_factor`` x the median and above ``max_rms_px``."""
    med = float(np.median(per_view))
    return np.nonzero(per_view > max(limits.outlier_factor * med, limits.max_rms_px))[0]


def _rejected_summary(rejected: dict) -> str:
    if not rejected:
        return ""
    items = list(rejected.items())
    more = f"; and {len(items) - 3} more" if len(items) > 3 else ""
    return " Rejected: " + "; ".join(f"{Path(k).name}: {v}" for k, v in items[:3]) + more


def calibrate_views(views, image_size, board: Board, lens: str = "standard", limits: BoardLimits = BoardLimits(),
                    rejected: dict | None = None) -> BoardCalibration:
    """Calibrate from detected board views (:func:`detect_board_views`); ``rejected`` (name ->
    reason) is carried into the result. One pass drops misdetected views (see
    :class:`BoardLimits`). Raises ``InputError`` for a refused calibration."""
    if lens not in LENSES:
        raise InputError(f"--lens: {lens!r} is not one of {', '.join(LENSES)}")
    rejected = dict(rejected or {})
    views = list(views)
    if len(views) < limits.min_views:
        raise InputError(f"calibration refused: {len(views)} usable view(s) of the {board.describe()}, need at "
                         f"least {limits.min_views} (better 10-20, tilted in different directions)."
                         + _rejected_summary(rejected))
    size = check_image_size(*image_size)
    fit = _opencv_fit(views, size, lens)
    bad = _outliers(fit.per_view, limits)
    if len(bad) and len(views) - len(bad) >= limits.min_views:
        med = float(np.median(fit.per_view))
        for i in bad:
            rejected[views[i].name] = (f"reprojection error {fit.per_view[i]:.2f} px, over {limits.outlier_factor:g}x "
                                       f"the median {med:.2f} px (board misdetected or moved?)")
        views = [v for i, v in enumerate(views) if i not in set(bad.tolist())]
        fit = _opencv_fit(views, size, lens)
    camera = _camera_of(fit, size, lens, f"calibration ({board.describe()}, {len(views)} views)")
    problems = board_problems(camera, fit.rms, fit.std, limits)
    if problems:
        raise InputError("calibration refused: " + "; ".join(problems) + "." + _rejected_summary(rejected))
    return _board_result(camera, fit, views, rejected, board, lens, size)


def _board_result(camera, fit: _Fit, views, rejected, board, lens, size) -> BoardCalibration:
    cov = board_coverage(views, size)
    notes = []
    if cov < 0.5:
        notes.append(f"the boards covered {cov:.0%} of the image: distortion near the edges is extrapolated; "
                     f"add photos with the board near the image's corners")
    if len(views) < 8:
        notes.append(f"{len(views)} views: 10-20 give steadier results")
    if lens == "fisheye":
        notes.append("fisheye: OpenCV gives no standard deviations; the uncertainty checks were skipped")
    return BoardCalibration(camera, float(fit.rms), {v.name: float(e) for v, e in zip(views, fit.per_view)},
                            rejected, dict(fit.std), ("k3",) if lens == "no-k3" else (), tuple(views), board,
                            lens, cov, tuple(notes))


def calibrate_board(images, board: Board, lens: str = "standard",
                    limits: BoardLimits = BoardLimits()) -> BoardCalibration:
    """A camera from photos of a calibration board.

    ``images``: paths, grey/BGR arrays or ``(name, array)`` pairs, all of one size. Unreadable
    photos and photos without the board are reported in ``rejected``, the others used.
    ``lens``: ``standard`` (k1 k2 p1 p2 k3, OpenCV's default), ``no-k3`` (k3 held at 0: few or
    central views), ``rational`` (8 coefficients, wide lenses) or ``fisheye`` (``cv2.fisheye``).
    Raises ``InputError`` when the calibration is refused (:class:`BoardLimits`)."""
    if lens not in LENSES:
        raise InputError(f"--lens: {lens!r} is not one of {', '.join(LENSES)}")
    views, rejected, size = detect_board_views(images, board)
    if size is None:
        raise InputError(f"calibration refused: 0 usable view(s) of the {board.describe()} (none readable "
                         "with the board found)." + _rejected_summary(rejected))
    return calibrate_views(views, size, board, lens, limits, rejected)


# ============================================================ marker captures
@dataclass(frozen=True)
class CaptureOptions:
    """Noise model, gates and limits of :func:`calibrate_from_captures` (``docs/camera.md``).

    Noise (weights the residuals; the uncertainties are scaled up, never down, by the fit's
    reduced chi-square): ``corner_sigma_px`` (0.5 px per corner coordinate) and
    ``range_sigma_rel`` (1 % of the range: a tape measure to the marker's centre).

    Gates of ``auto`` (``fit_principal_point`` / ``fit_k1`` None): the principal point is
    fitted with at least ``min_views_pp`` (6) frames whose marker normals spread by at least
    ``min_tilt_spread_deg`` (8 deg RMS) in both image directions, k1 with at least
    ``min_views_k1`` (6) frames and ``min_far_corners`` (8) corners beyond ``far_radius``
    (50 %) of the half-diagonal from the image centre; a parameter so fitted is dropped again
    (held fixed) when its 1-sigma exceeds ``max_pp_std_frac`` (2 %) of the image width or
    ``max_k1_std`` (0.05).

    Refused: fewer than ``min_views`` (3) frames, RMS corner error above ``max_rms_px`` (2 px),
    RMS range misfit above ``max_range_rms_rel`` (5 %), f's 1-sigma above
    ``max_focal_rel_std`` (2 %), or the principal point outside the image."""

    corner_sigma_px: float = 0.5
    range_sigma_rel: float = 0.01
    min_views: int = 3
    min_views_pp: int = 6
    min_tilt_spread_deg: float = 8.0
    min_views_k1: int = 6
    min_far_corners: int = 8
    far_radius: float = 0.5
    max_pp_std_frac: float = 0.02
    max_k1_std: float = 0.05
    max_rms_px: float = 2.0
    max_range_rms_rel: float = 0.05
    max_focal_rel_std: float = 0.02


@dataclass(frozen=True)
class CaptureCalibration:
    """Result of :func:`calibrate_from_captures`: the camera (fx = fy = f), which of ``f cx cy
    k1`` were fitted and which held fixed (name -> why, and at what value), their 1-sigma
    uncertainties (``std``; the fitted ones), the RMS corner reprojection error (px), the RMS
    relative range misfit, and both per frame (signed ``(range_fit - range) / range``)."""

    camera: Camera
    fitted: tuple
    fixed: dict
    std: dict
    rms_px: float
    range_rms_rel: float
    per_view_errors_px: dict
    per_view_range_error_rel: dict
    notes: tuple = ()
    rejected: dict = field(default_factory=dict)  # frames the caller could not use: name -> why

    def to_json(self) -> dict:
        return {"method": "captures", "camera": self.camera.to_dict(), "fitted": list(self.fitted),
                "fixed": dict(self.fixed), "std": dict(self.std), "rms_px": self.rms_px,
                "range_rms_rel": self.range_rms_rel, "per_view_errors_px": dict(self.per_view_errors_px),
                "per_view_range_error_rel": dict(self.per_view_range_error_rel), "rejected": dict(self.rejected),
                "notes": list(self.notes)}


@dataclass(frozen=True)
class _Frames:
    """The data: object points ``(4, 3)``, corners ``(N, 4, 2)`` raw px, ranges ``(N,)`` m."""

    obj: np.ndarray
    corners: np.ndarray
    ranges: np.ndarray
    size: tuple
    opts: CaptureOptions


_CAP_NAMES = ("f", "cx", "cy", "k1")


def _view_terms(c: np.ndarray, pose: np.ndarray, obj, corners, rng: float, opts: CaptureOptions):
    """One frame's weighted residuals ``(9,)`` (8 corner coordinates, 1 range) and their
    Jacobians with respect to ``c = (f, cx, cy, k1)`` ``(9, 4)`` and the pose ``(rvec, tvec)`` ``(9, 6)``."""
    f, cx, cy, k1 = c
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    proj, jac = cv2.projectPoints(obj, pose[:3], pose[3:], K, np.array([k1, 0.0, 0.0, 0.0, 0.0]))
    sp, sr = opts.corner_sigma_px, opts.range_sigma_rel * rng
    r = np.empty(9)
    r[:8] = (proj.reshape(-1) - corners.reshape(-1)) / sp
    Jc = np.zeros((9, 4))
    Jc[:8, 0] = jac[:, 6] + jac[:, 7]
    Jc[:8, 1:3] = jac[:, 8:10]
    Jc[:8, 3] = jac[:, 10]
    Jc[:8] /= sp
    Jp = np.zeros((9, 6))
    Jp[:8] = jac[:, :6] / sp
    t = pose[3:]
    nt = float(np.linalg.norm(t))
    r[8] = (nt - rng) / sr
    Jp[8, 3:] = t / (nt * sr)
    return r, Jc, Jp


@dataclass(frozen=True)
class _Solution:
    """The fit's state: cost (sum of squared weighted residuals), residuals ``(N, 9)`` and the
    Jacobian ``(9 N, k + 6 N)`` (the free intrinsics' columns first, then each pose's six)."""

    cost: float
    residuals: np.ndarray
    jacobian: np.ndarray


def _stacked(c, poses, data: _Frames, free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All frames' weighted residuals ``(N, 9)`` and the Jacobian ``(9 N, k + 6 N)``."""
    n, k = len(poses), int(free.sum())
    R, J = np.zeros((n, 9)), np.zeros((9 * n, k + 6 * n))
    for i in range(n):
        R[i], Jc, Jp = _view_terms(c, poses[i], data.obj, data.corners[i], data.ranges[i], data.opts)
        J[9 * i:9 * i + 9, :k] = Jc[:, free]
        J[9 * i:9 * i + 9, k + 6 * i:k + 6 * i + 6] = Jp
    return R, J


def _lm(c, poses, data: _Frames, free: np.ndarray, max_iter: int = 100):
    """Levenberg-Marquardt (``lsq``) over the free intrinsics and all poses together. Returns
    ``(c, poses, solution)``; a step to f <= 0 or a marker behind the camera is rejected."""
    k, n = int(free.sum()), len(poses)

    def unpack(p):
        c_p = c.copy()
        c_p[free] = p[:k]
        return c_p, p[k:].reshape(n, 6)

    cache = {}

    def residual(p):
        c_p, poses_p = unpack(p)
        if c_p[0] <= 0 or np.any(poses_p[:, 5] <= 0):
            return np.full(9 * n, np.inf)
        cache["R"], cache["J"] = _stacked(c_p, poses_p, data, free)
        cache["p"] = p.copy()
        return cache["R"].ravel()

    def jacobian(p):
        if not np.array_equal(cache.get("p"), p):
            residual(p)
        return cache["J"]

    fit = levenberg_marquardt(residual, jacobian, np.concatenate([c[free], poses.ravel()]), max_iter=max_iter,
                              ftol=1e-12, xtol=1e-10)
    c_fit, poses_fit = unpack(fit.params)
    J = jacobian(fit.params)  # the solution's own evaluation, cached unless a rejected trial came after it
    return c_fit, poses_fit, _Solution(float((cache["R"] ** 2).sum()), cache["R"], J)


def _check_captures(corners_list, ranges_m, image_size, width_m, height_m, names, opts) -> tuple[_Frames, list]:
    from .planar import check_corners, marker_object_points

    c = check_corners(np.asarray(corners_list, np.float64) if len(corners_list) else np.zeros((0, 4, 2)),
                      "captured corners")
    c = c.reshape(-1, 4, 2)
    r = np.asarray(ranges_m, np.float64).reshape(-1)
    if len(r) != len(c):
        raise InputError(f"captured frames: {len(c)} sets of corners but {len(r)} ranges")
    if not np.all(np.isfinite(r)) or np.any(r <= 0):
        raise InputError("captured frames: every range_m must be a positive number")
    if len(c) < opts.min_views:
        raise InputError(f"calibration refused: {len(c)} captured frame(s) with the marker's corners, need at least "
                         f"{opts.min_views} at known ranges (better 10 or more, at different ranges and angles)")
    size = check_image_size(*image_size)
    w, h = check_positive(width_m, "--width-m"), check_positive(height_m, "--height-m")
    names = [str(n) for n in names] if names is not None else [f"frame {i}" for i in range(len(c))]
    if len(names) != len(c):
        raise InputError(f"captured frames: {len(names)} names for {len(c)} frames")
    return _Frames(marker_object_points(w, h), c, r, size, opts), names


def _start(initial: Camera | None, size) -> np.ndarray:
    """``(f, cx, cy, k1)`` to start from: ``initial``'s, or f = W (hfov 53 deg) at the centre."""
    W, H = size
    if initial is None:
        return np.array([float(W), (W - 1) / 2.0, (H - 1) / 2.0, 0.0])
    if initial.model != PINHOLE or any(v != 0.0 for v in initial.dist[1:]):
        raise InputError(f"{initial.source}: calibrating from captures fits k1 only; give a start camera "
                         f"without k2, p1, p2, k3... (or none)")
    cam = initial.scaled(W, H)
    return np.array([math.sqrt(cam.fx * cam.fy), cam.cx, cam.cy, cam.dist[0] if cam.dist else 0.0])


def _ippe_poses(c: np.ndarray, data: _Frames) -> np.ndarray:
    """Each frame's pose ``(N, 6)`` (rvec, tvec) by IPPE on its undistorted corners."""
    cam = Camera(*data.size, c[0], c[0], c[1], c[2], [c[3]] if c[3] else (), PINHOLE, "start")
    ideal = cam.undistort_points(data.corners)
    K = cam.K
    out = np.zeros((len(ideal), 6))
    for i, q in enumerate(ideal):
        ok, rvec, tvec = cv2.solvePnP(data.obj.reshape(4, 1, 3), q.reshape(4, 1, 2), K, None,
                                      flags=cv2.SOLVEPNP_IPPE)
        if not ok or tvec[2, 0] <= 0:
            raise InputError(f"captured frame {i}: its corners admit no pose of the marker (a crossed or "
                             f"degenerate quadrilateral?)")
        out[i, :3], out[i, 3:] = rvec.ravel(), tvec.ravel()
    return out


def _initial_focal(c: np.ndarray, data: _Frames) -> np.ndarray:
    """Scale f until the IPPE ranges match the measured ones in the median (range ~ f)."""
    c = c.copy()
    for _ in range(4):
        t = _ippe_poses(c, data)[:, 3:]
        c[0] *= float(np.exp(-np.median(np.log(np.linalg.norm(t, axis=1) / data.ranges))))
    return c


def tilt_spread_deg(poses: np.ndarray) -> float:
    """How far the marker normals tilt from the optical axis in their least tilted image
    direction, RMS over frames, degrees (0 for face-on frames or tilts about one axis only)."""
    n = np.array([cv2.Rodrigues(p[:3])[0][:, 2] for p in poses])[:, :2]
    ev = np.linalg.eigvalsh(n.T @ n / len(n))
    return math.degrees(math.asin(min(1.0, math.sqrt(max(float(ev[0]), 0.0)))))


def _far_corners(data: _Frames) -> int:
    W, H = data.size
    centre = np.array([(W - 1) / 2.0, (H - 1) / 2.0])
    r = np.linalg.norm(data.corners.reshape(-1, 2) - centre, axis=1) / math.hypot(W / 2.0, H / 2.0)
    return int((r > data.opts.far_radius).sum())


def _gate(group: str, data: _Frames, poses: np.ndarray) -> str:
    """Why the frames do not constrain ``group`` (``pp`` or ``k1``); empty when they do."""
    o, n = data.opts, len(poses)
    if group == "pp":
        spread = tilt_spread_deg(poses)
        if n < o.min_views_pp or spread < o.min_tilt_spread_deg:
            return (f"the principal point needs >= {o.min_views_pp} frames tilted >= {o.min_tilt_spread_deg:g} deg "
                    f"RMS in both directions ({n} frames, {spread:.1f} deg)")
        return ""
    far = _far_corners(data)
    if n < o.min_views_k1 or far < o.min_far_corners:
        return (f"k1 needs >= {o.min_views_k1} frames and >= {o.min_far_corners} corners beyond "
                f"{o.far_radius:.0%} of the half-diagonal ({n} frames, {far} such corners)")
    return ""


def _stds(solution: _Solution, free: np.ndarray, n_views: int) -> dict:
    """1-sigma of the free intrinsics: their block of ``(J^T J)^-1`` (the poses marginalised)
    under the assumed noise, scaled by the reduced chi-square where that is above 1; ``inf``
    for all when the frames leave a combination of the parameters unconstrained."""
    k = int(free.sum())
    dof = max(3 * n_views - k, 1)
    inv = normal_inverse(solution.jacobian, rcond=1e-5)
    names = [n for n, f in zip(_CAP_NAMES, free) if f]
    if inv is None:
        return {n: math.inf for n in names}
    cov = inv[:k, :k] * max(1.0, solution.cost / dof)
    return {n: float(math.sqrt(max(cov[i, i], 0.0))) for i, n in enumerate(names)}


def _too_uncertain(group: str, std: dict, data: _Frames) -> str:
    o = data.opts
    if group == "pp":
        s = max(std["cx"], std["cy"])
        lim = o.max_pp_std_frac * data.size[0]
        return f"fitted +- {s:.1f} px, above {lim:.1f} px ({o.max_pp_std_frac:.0%} of the width)" if s > lim else ""
    return f"fitted +- {std['k1']:.3f}, above {o.max_k1_std:g}" if std["k1"] > o.max_k1_std else ""


def _fit_groups(c, poses, data: _Frames, choices: dict):
    """Fit f, then add the principal point and k1 where ``choices`` (group -> True / False /
    None for auto) and the frames allow. Returns ``(c, poses, blocks, free, fixed)``, ``fixed``
    naming each parameter held, its value and why."""
    free = np.array([True, False, False, False])
    c, poses, blocks = _lm(c, poses, data, free)
    fixed = {}
    for group, idx, keys in (("pp", [1, 2], ("cx", "cy")), ("k1", [3], ("k1",))):
        choice = choices[group]
        why = "as asked" if choice is False else ("" if choice else _gate(group, data, poses))
        if not why:
            trial = free.copy()
            trial[idx] = True
            c2, p2, b2 = _lm(c, poses, data, trial)
            why = "" if choice else _too_uncertain(group, _stds(b2, trial, len(poses)), data)
            if not why:
                c, poses, blocks, free = c2, p2, b2, trial
                continue
        held = "held at " + ", ".join(f"{c[i]:.6g}" for i in idx)
        fixed.update({k: f"{held} {why}" if why == "as asked" else f"{held}: {why}" for k in keys})
    return c, poses, blocks, free, fixed


def calibrate_from_captures(corners_list, ranges_m, image_size, width_m: float, height_m: float, names=None,
                            fit_principal_point: bool | None = None, fit_k1: bool | None = None,
                            initial: Camera | None = None,
                            options: CaptureOptions = CaptureOptions()) -> CaptureCalibration:
    """A camera from the marker's own frames at known ranges.

    ``corners_list (N, 4, 2)``: the marker's corners TL TR BR BL in raw px of ``image_size``
    ``(W, H)`` images; ``ranges_m (N,)``: the measured range to the marker's centre; the marker
    is ``width_m`` x ``height_m``. Fits f (fx = fy) always; the principal point and k1 where the
    frames constrain them (``None``: decided by the gates of :class:`CaptureOptions`; True /
    False: forced), the rest held at ``initial``'s values (default: image centre, k1 = 0).
    Levenberg-Marquardt over the intrinsics and every frame's pose, on the corners'
    reprojection errors and the ranges. Raises ``InputError`` when refused."""
    data, names = _check_captures(corners_list, ranges_m, image_size, width_m, height_m, names, options)
    c = _initial_focal(_start(initial, data.size), data)
    poses = _ippe_poses(c, data)
    c, poses, blocks, free, fixed = _fit_groups(c, poses, data, {"pp": fit_principal_point, "k1": fit_k1})
    std = _stds(blocks, free, len(poses))
    R = blocks.residuals
    err_px = np.sqrt((R[:, :8] ** 2).reshape(-1, 4, 2).sum(2).mean(1)) * options.corner_sigma_px
    err_rng = R[:, 8] * options.range_sigma_rel
    rms_px = float(np.sqrt(np.mean(err_px ** 2)))
    rng_rms = float(np.sqrt(np.mean(err_rng ** 2)))
    W, H = data.size
    camera = Camera(W, H, c[0], c[0], c[1], c[2], [c[3], 0.0, 0.0, 0.0, 0.0] if free[3] or c[3] else (), PINHOLE,
                    f"calibration ({len(poses)} captured frames)")
    problems = _capture_problems(camera, std, rms_px, rng_rms, options)
    if problems:
        raise InputError("calibration refused: " + "; ".join(problems) + ".")
    notes = () if len(poses) >= 10 else (f"{len(poses)} frames: 10 or more at different ranges give steadier results",)
    return CaptureCalibration(camera, tuple(n for n, f in zip(_CAP_NAMES, free) if f), fixed, std, rms_px, rng_rms,
                              dict(zip(names, map(float, err_px))), dict(zip(names, map(float, err_rng))), notes)


def _capture_problems(camera: Camera, std: dict, rms_px: float, rng_rms: float, o: CaptureOptions) -> list[str]:
    loose = [k for k, v in std.items() if not math.isfinite(v)]
    out = [f"the frames do not constrain {', '.join(loose)} together (too few or too alike; let "
           f"--fit-principal-point / --fit-k1 decide)"] if loose else []
    if rms_px > o.max_rms_px:
        out.append(f"RMS corner reprojection error {rms_px:.2f} px is above {o.max_rms_px:g} px (corners misdetected, "
                   f"or the wrong --width-m / --height-m?)")
    if rng_rms > o.max_range_rms_rel:
        out.append(f"the ranges disagree with the corners by {rng_rms:.1%} RMS, above {o.max_range_rms_rel:.0%} "
                   f"(ranges measured to another point than the marker's centre, or in another unit?)")
    if math.isfinite(std.get("f", 0.0)) and std.get("f", 0.0) > o.max_focal_rel_std * camera.fx:
        out.append(f"f is uncertain: +- {std['f']:.1f} px is {std['f'] / camera.fx:.1%} of {camera.fx:.1f} (limit "
                   f"{o.max_focal_rel_std:.0%}; add frames at other ranges)")
    W, H = camera.size
    if not (-0.5 <= camera.cx <= W - 0.5 and -0.5 <= camera.cy <= H - 0.5):
        out.append(f"principal point ({camera.cx:.1f}, {camera.cy:.1f}) lies outside the {W}x{H} image")
    return out
