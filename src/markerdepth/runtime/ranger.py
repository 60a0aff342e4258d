"""The torch-free runtime: detect the marker, measure its quadrilateral, range it with the
exported ONNX model. Needs only NumPy, OpenCV and ONNX Runtime.

    from markerdepth import Ranger
    ranger = Ranger("run/marker.onnx", hfov_deg=62)
    result = ranger.range("frame.jpg")      # RangeResult; result.to_dict(): the conventions' fields
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from ..config import reals
from ..contract import IMAGE_INPUT, PATCH_INPUT, RANGE_INPUTS
from ..detect import Detection, DetectorConfig, TemplateDetector
from ..detect.learned import LearnedDetector, ProposerConfig
from ..detect.proposals import MIN_FRAME_SIDE
from ..detect.refine import QuadRefiner, RefineConfig
from ..errors import InputError, MarkerDepthError
from ..formats.imageio import MAX_PIXELS, read_image, to_bgr_u8, to_gray_u8
from ..geometry.camera import Camera, check_hfov, hfov_from_focal, load_camera_file
from ..geometry.planar import (check_corners, check_intrinsics, edge_lengths, focal_from_rectangle_view,
                              rigid_shape_residual, shoelace_area)
from ..geometry.uncertainty import N_PERTURBED, corner_sigmas, perturbed_corners, propagated_variance
from .model_file import load_model
from .threads import limit_threads

# A found quad must be a view of the marker for this camera: the best rigid pose of the marker's
# rectangle may miss its corners by at most this share of its shortest side (or SHAPE_MIN_PX,
# whichever is larger). Measured (issue 12, default marker): true detections miss by 0.2 % of
# their side (median), 3 % at the 99th percentile, the few above 1.5 % with corners 6-36 % off;
# fits of the template squashed across pieces or shuffled copies of itself miss by 1.4-12 %.
SHAPE_MAX_FRAC = 0.015
SHAPE_MIN_PX = 1.0
NUMERIC_FIELDS = ("range_m", "depth_m", "view_angle_deg", "tilt_deg", "pan_deg", "range_sigma_m")


@dataclass
class RangeResult:
    """One image's result (``Ranger.range``). ``to_dict()`` is the results-file line (the
    conventions' fields, strict JSON: a found result holds only finite numbers). It also reads
    like that dict (``result["range_m"]``, ``result.get("reason")``) for code written against
    the dicts earlier versions returned.

    ``range_m`` (camera centre to marker centre), ``depth_m``, ``view_angle_deg``, ``tilt_deg``,
    ``pan_deg``, ``range_sigma_m``: None when not found; ``corners_px`` (4 x [x, y], raw px,
    TL TR BR BL), ``corner_sigma_px`` (4), ``position_m`` (3, marker centre in the camera
    frame), ``rotation`` (3 x 3, marker to camera); ``score`` in [0, 1]; ``ms`` the time taken;
    ``reason`` why it was not found, ``error`` why the image could not be read.
    """

    image: str | None
    found: bool = False
    range_m: float | None = None
    depth_m: float | None = None
    view_angle_deg: float | None = None
    tilt_deg: float | None = None
    pan_deg: float | None = None
    range_sigma_m: float | None = None
    corners_px: list | None = None
    corner_sigma_px: list | None = None
    score: float = 0.0
    position_m: list | None = None
    rotation: list | None = None
    ms: float | None = None
    reason: str | None = None
    error: str | None = None

    def to_dict(self) -> dict:
        """The results-file fields (``ms``, ``reason`` and ``error`` only when set)."""
        d = {"image": self.image, "found": self.found, **{k: getattr(self, k) for k in NUMERIC_FIELDS}}
        if self.found:  # the order earlier versions wrote
            d.update(corner_sigma_px=self.corner_sigma_px, corners_px=self.corners_px)
        else:
            d.update(corners_px=self.corners_px, corner_sigma_px=self.corner_sigma_px)
        d.update(score=self.score, position_m=self.position_m, rotation=self.rotation)
        d.update({k: getattr(self, k) for k in ("ms", "reason", "error") if getattr(self, k) is not None})
        return d

    # read access as the dict of to_dict()
    def __getitem__(self, key: str):
        return self.to_dict()[key]

    def get(self, key: str, default=None):
        return self.to_dict().get(key, default)

    def __contains__(self, key) -> bool:
        return key in self.to_dict()

    def keys(self):
        return self.to_dict().keys()


def empty_result(name: str | None, **extra) -> RangeResult:
    """A result for a frame where the marker was not found (``reason``) or that could not be
    read (``error``): numeric fields are None."""
    return RangeResult(name, **extra)


class Ranger:
    """Range one marker in images with a markerdepth ONNX file.

    The camera: ``camera`` (a :class:`~markerdepth.geometry.camera.Camera` or a camera file: ROS
    ``camera_info`` YAML, OpenCV FileStorage YAML / JSON / XML), else ``hfov_deg`` (horizontal
    angle of view of the whole image, no distortion, principal point at the centre), else the
    model's own camera. With lens distortion the detector refines the marker in the ideal
    camera's pixels and the range uses them; ``corners_px`` stay raw (where the image shows
    them). Frames of another size than the camera's are handled by scaling its intrinsics (the
    same aspect only). ``threads`` bounds every thread pool a frame touches: ONNX Runtime's (per
    session), OpenCV's and the BLAS library NumPy uses (both process-wide; see
    :mod:`markerdepth.runtime.threads`). 1 suits small CPUs. The keypoint fallback's template index is
    built on first use.
    ``detector``: ``"auto"`` (the model's: the learned proposer when the file has one),
    ``"learned"`` or ``"classical"`` (keypoints over the whole frame). The detection settings
    are the model file's; ``detector_config`` (keypoints), ``proposer_config`` (the learned
    detector) and ``refine_config`` (its sub-pixel refiner), each a whole typed config
    (``DetectorConfig``, ``ProposerConfig``, ``RefineConfig``; ``from_dict`` loads one
    strictly), replace the file's. ``check_shape``: refuse a quad that is no view of the marker
    for this camera (:meth:`shape_problem`); False only where the camera itself is being measured
    (``markerdepth calibrate --captures``: a wrong focal length must not refuse the captures).
    """

    def __init__(self, model_path, hfov_deg: float | None = None, threads: int = 1,
                 detector_config: DetectorConfig | None = None, detector: str = "auto", camera=None,
                 proposer_config: ProposerConfig | None = None, refine_config: RefineConfig | None = None,
                 check_shape: bool = True):
        import cv2

        if not isinstance(check_shape, bool):
            raise InputError(f"check_shape: {check_shape!r} is not True or False")
        if not isinstance(model_path, (str, os.PathLike)):
            raise InputError(f"model: expected a model file's path, got {type(model_path).__name__}")
        self.check_shape = check_shape
        self.thread_pools = limit_threads(threads)  # OpenCV and NumPy's BLAS; ONNX Runtime's per session
        if camera is not None and hfov_deg is not None:
            raise InputError("give a camera (file) or an angle of view (--hfov), not both")
        if not (camera is None or isinstance(camera, (Camera, str, os.PathLike))):
            raise InputError(f"camera: expected a Camera or a camera file's path, got {type(camera).__name__}")
        self.camera = camera if camera is None or isinstance(camera, Camera) else load_camera_file(camera)
        self.model_path = Path(model_path)
        self.session, self.info = load_model(model_path, threads)  # the metadata, typed, read once
        self.metadata = self.info.metadata
        self.marker = self.info.marker
        self.hfov_deg = None if hfov_deg is None else check_hfov(hfov_deg)
        self._model_camera = self.info.camera
        self._cameras: dict[tuple[int, int], Camera] = {}
        template = self.info.template
        cfg = detector_config or self.info.detector_config
        kind = self.info.detector_kind
        # with a learned detector the keypoint index is a fallback: built on first use
        self.detector = TemplateDetector(template, cfg, name=f"{self.model_path} template",
                                         lazy=kind == "learned" and detector != "classical")
        self.output_names = list(self.info.outputs)
        self._hint: np.ndarray | None = None
        if detector not in ("auto", "learned", "classical"):
            raise InputError(f"detector {detector!r} is not 'auto', 'learned' or 'classical'")
        if detector == "learned" and kind != "learned":
            raise InputError(f"{self.model_path}: this model has no learned detector (kind {kind!r}); "
                             "retrain it with this markerdepth, or use the classical detector")
        self.learned: LearnedDetector | None = None
        self._part: dict[str, dict] = {}
        if kind == "learned":
            self._part = self.info.part_feeds
            if detector != "classical":
                tpl = template if template.shape[:2] == self.detector.template.shape else cv2.resize(
                    template, (self.detector.tw, self.detector.th), interpolation=cv2.INTER_AREA)
                refiner = QuadRefiner(tpl, refine_config or self.info.refine_config)
                self.learned = LearnedDetector(self._run_proposer, self._run_patch, self.detector, refiner,
                                               config=proposer_config or self.info.proposer_config,
                                               geometry=self.info.networks, shape_check=self.shape_problem)
        self.detector_kind = "learned" if self.learned is not None else "classical"

    @property
    def wants_colour(self) -> bool:
        """True when the detector uses colour (the learned one): pass BGR frames, not grey."""
        return self.learned is not None

    def _run_proposer(self, x: np.ndarray) -> np.ndarray:
        out = self.session.run([self.info.proposal_output], {**self._part["proposal"], IMAGE_INPUT: x})
        return out[0][0]

    def _run_patch(self, patches: np.ndarray) -> np.ndarray:
        return self.session.run([self.info.patch_output], {**self._part["patch"], PATCH_INPUT: patches})[0]

    # -------------------------------------------------------------- camera
    def camera_for(self, width: int, height: int) -> Camera:
        """The :class:`Camera` of a ``width`` x ``height`` frame (see the class docstring)."""
        cam = self._known_camera(width, height)
        if cam is None:
            raise InputError(f"{self.model_path}: the model knows no camera; pass --camera FILE or --hfov DEG")
        return cam

    def _known_camera(self, width: int, height: int) -> Camera | None:
        """:meth:`camera_for`, or None when no camera is known at all (cached per frame size)."""
        key = (int(width), int(height))
        if key not in self._cameras:
            meta = self.metadata["camera"]
            if self.camera is not None:
                cam = self.camera.scaled(*key)
            elif self.hfov_deg is not None:
                cam = Camera.from_hfov(self.hfov_deg, *key)
            elif meta["mode"] == "hfov" and meta.get("hfov_deg"):
                cam = Camera.from_hfov(float(meta["hfov_deg"]), *key)
            elif self._model_camera is not None:
                cam = self._model_camera.scaled(*key)
            else:
                return None
            self._cameras[key] = cam
        return self._cameras[key]

    def intrinsics(self, width: int, height: int) -> np.ndarray:
        """``(fx, fy, cx, cy)`` for a ``width`` x ``height`` frame of this camera."""
        return self.camera_for(width, height).intrinsics

    # ------------------------------------------------------------ pieces
    def set_track_hint(self, corners) -> None:
        """Search near ``corners`` ((4, 2) px of the previous frame) first; None clears it."""
        if corners is None:
            self._hint = None
            return
        c = reals(corners, "track hint (4 [x, y] corners)")
        if c.size != 8:  # (4, 2), OpenCV's (4, 1, 2) or flat (8,)
            raise InputError(f"track hint: expected 4 [x, y] corners, got shape {c.shape}")
        self._hint = c.reshape(4, 2)

    def _lens(self, width: int, height: int) -> Camera | None:
        """The frame's camera when its lens distorts (None otherwise, when no camera is known at
        all, or when the frame's aspect is not the camera's: detection needs none; ranging then
        refuses, in :meth:`camera_for`)."""
        try:
            cam = self._known_camera(width, height)
        except InputError:  # another aspect than the camera file's
            return None
        return cam if cam is not None and cam.has_distortion else None

    def _frame(self, image, name: str) -> np.ndarray:
        """An image array as the detector takes it (BGR uint8 for the learned one, else grey),
        checked: an array at all, of 2 or 3 dimensions, at most ``MAX_PIXELS`` (as files are),
        at least ``MIN_FRAME_SIDE`` px a side for the learned detector; errors name ``name``."""
        if isinstance(image, (str, bytes, Path)) or image is None:
            raise InputError(f"{name}: expected an image array, got {type(image).__name__} (range() reads files)")
        arr = np.asarray(image)
        if arr.ndim not in (2, 3):
            raise InputError(f"{name}: expected an (H, W) or (H, W, C) image array, got shape {arr.shape}")
        if arr.shape[0] * arr.shape[1] > MAX_PIXELS:  # as a file of this size is, before any conversion
            raise InputError(f"{name}: {arr.shape[1]}x{arr.shape[0]} px is above the {MAX_PIXELS // 1_000_000} MP limit")
        colour = self.wants_colour
        ready = arr.dtype == np.uint8 and (arr.ndim == 3 and arr.shape[2] == 3 if colour else arr.ndim == 2)
        img = arr if ready else (to_bgr_u8 if colour else to_gray_u8)(arr, name)
        if self.learned is not None and min(img.shape[:2]) < MIN_FRAME_SIDE:  # named here: the detector knows no name
            raise InputError(f"{name}: {img.shape[1]}x{img.shape[0]} px is too small for the learned detector "
                             f"(at least {MIN_FRAME_SIDE} px a side)")
        return img

    def detect(self, image) -> Detection:
        """Detect the marker in a grey or BGR array (tracking hint first, if set).
        ``Detection.ideal_corners`` holds the corners in the ideal camera's pixels. A quad that is
        no view of the marker for this camera (:meth:`shape_problem`) is not found, whichever
        detector gave it (the learned one applies it itself, among each candidate's gates, on the
        quad its gates judged: before a polish, which must not carry a wrong fit past it)."""
        img = np.asarray(image)
        if not (img.dtype == np.uint8 and img.ndim in (2, 3) and (img.ndim == 2 or img.shape[2] == 3)
                and min(img.shape[:2]) >= MIN_FRAME_SIDE):
            img = self._frame(image, "image")  # odd arrays checked and converted (a uint8 frame passes as it is)
        size = (img.shape[1], img.shape[0])
        if self.learned is not None:
            return self.learned.detect(np.ascontiguousarray(img), hint=self._hint, lens=self._lens(*size))
        det = self._detect_classical(img)
        if det.found:  # keypoints and ECC on the raw frame; the geometry wants ideal px
            lens = self._lens(*size)
            det.ideal_corners = det.corners if lens is None else lens.undistort_points(det.corners)
            why = self.shape_problem(det.ideal_corners, size)
            if why:
                return Detection(False, reason=why, ecc=det.ecc, ms=det.ms)
        return det

    def _detect_classical(self, image) -> Detection:
        gray = to_gray_u8(np.asarray(image))
        if self._hint is not None:
            lo, hi = self._hint.min(0), self._hint.max(0)
            pad = 0.5 * (hi - lo) + 24
            det = self.detector.detect(gray, roi=(*(lo - pad), *(hi + pad)))
            if det.found:
                return det
        return self.detector.detect(gray)

    def shape_problem(self, ideal: np.ndarray, size: tuple[int, int]) -> str:
        """Why the quad ``ideal`` ((4, 2) ideal px of a ``(W, H)`` frame) is no view of the marker
        for this camera, or '' when it is: its best rigid pose must reproject within
        ``SHAPE_MAX_FRAC`` of its shortest side (at least ``SHAPE_MIN_PX``). '' also when no camera
        is known for the frame (nothing to judge by; ranging then refuses), and without
        ``check_shape``."""
        if not self.check_shape:
            return ""
        try:
            cam = self._known_camera(*size)
        except InputError:  # another aspect than the camera file's
            return ""
        if cam is None:
            return ""
        miss = rigid_shape_residual(ideal, cam.intrinsics, self.marker.width_m, self.marker.height_m)
        limit = max(SHAPE_MAX_FRAC * float(edge_lengths(ideal).min()), SHAPE_MIN_PX) if np.isfinite(miss) else 0.0
        if miss <= limit:
            return ""
        hint = self._other_camera(ideal, cam, miss, limit) if np.isfinite(miss) else ""
        return (f"not a view of the marker for this camera: its best pose misses the corners by {miss:.1f} px RMS "
                f"(limit {limit:.1f}){hint}")

    def _other_camera(self, ideal: np.ndarray, cam: Camera, miss: float, limit: float) -> str:
        """For a quad the shape test refused by ``miss`` px (``limit`` allowed): the angle of view
        under which it is a view of the marker (its best pose then misses by at most half the
        limit and a third of ``miss``), when there is one within 1-179 deg; '' otherwise. A wrong
        ``--hfov`` or camera file refuses true views (a 19 deg telephoto told 50 deg missed by
        20 px, on a real photo), and frame after frame of the marker then names about the same
        angle. One frame cannot tell: a wrong fit is often some camera's view of the marker too
        (on 250 rendered chessboard results with the right 62 deg camera, 18 refused fits named
        74-100 deg), so the hint says so. With a lens the corners were undistorted by the told
        camera, so the angle named is only approximate."""
        fx, fy, cx, cy = (float(v) for v in cam.intrinsics)
        f = focal_from_rectangle_view(ideal, self.marker.width_m, self.marker.height_m, cx, cy, fy / fx)
        hfov = None if f is None else hfov_from_focal(f, cam.width)
        if hfov is None or not 1.0 <= hfov <= 179.0:
            return ""
        fits = rigid_shape_residual(ideal, (f, f * fy / fx, cx, cy), self.marker.width_m, self.marker.height_m)
        if not fits <= min(0.5 * limit, miss / 3.0):
            return ""
        return (f" (a camera of about {hfov:.0f} deg horizontal angle of view would explain "
                f"it, not this {hfov_from_focal(fx, cam.width):.0f} deg one; so can a wrong fit: if the marker's frames "
                f"keep naming one angle, check --hfov or the camera file)")

    def regress(self, corners, intrinsics) -> dict:
        """Run the ONNX model. corners: (N, 4, 2) (or one (4, 2)) px; intrinsics: (N, 4) (or one
        (4,)) ``fx, fy, cx, cy``. Returns (N,...) arrays. Refused (``InputError``): other shapes,
        anything but finite real numbers, a focal length that is not positive, a quad of no area."""
        c = check_corners(corners, "regress: corners")
        if c.ndim not in (2, 3):
            raise InputError(f"regress: corners: expected (N, 4, 2) or (4, 2), got shape {c.shape}")
        c, k = c.reshape(-1, 4, 2), check_intrinsics(intrinsics, None, "regress: intrinsics").reshape(-1, 4)
        area = shoelace_area(c)
        if np.any(area < 1e-6):
            raise InputError(f"regress: corners: quad {int(np.flatnonzero(area < 1e-6)[0])} has no area")
        c, k = c.astype(np.float32), k.astype(np.float32)
        if len(c) != len(k):
            raise InputError(f"regress: {len(c)} corner sets but {len(k)} intrinsics rows")
        if len(c) == 0:  # never fed to the graph: a batch of 0 fails on some runtimes (ORT 1.17, Node)
            shapes = {o.name: o.shape for o in self.session.get_outputs()}
            return {n: np.zeros([0] + [d if isinstance(d, int) else 0 for d in shapes[n][1:]]) for n in self.output_names}
        feed = {**dict(zip(RANGE_INPUTS, (c, k))), **self._part.get("range", {})}
        outs = self.session.run(self.output_names, feed)
        return {n: np.asarray(v, np.float64) for n, v in zip(self.output_names, outs)}

    # ------------------------------------------------------------- whole
    def range(self, image, name: str | None = None) -> RangeResult:
        """Range one image (path, or grey/BGR/BGRA array). Returns a :class:`RangeResult`.

        A path that cannot be read raises ``ImageReadError``; ``range_many`` turns that into
        an ``error`` entry and goes on.
        """
        t0 = time.perf_counter()
        if isinstance(image, (str, Path)):
            name = name if name is not None else str(image)
            img = self._frame(read_image(image, gray=not self.wants_colour), name)
        else:
            img = self._frame(image, name or "image")
        h, w = img.shape[:2]
        det = self.detect(img)
        if not det.found:
            return empty_result(name, ms=round((time.perf_counter() - t0) * 1000, 2), reason=det.reason)
        cam = self.camera_for(w, h)
        intr = cam.intrinsics
        ideal = det.ideal_corners  # both detectors' (Ranger.detect, which also refused quads of no view)
        cov = det.ideal_corner_cov if det.ideal_corner_cov is not None else det.corner_cov
        if cov is None:
            est = self.regress(ideal[None], intr[None])
        else:  # the quad and its 16 one-coordinate nudges in one call: the corners' share of the sigma
            est = self.regress(perturbed_corners(ideal[None])[0], np.repeat(intr[None], N_PERTURBED, axis=0))
        num = {k: float(est[k][0]) for k in NUMERIC_FIELDS}
        corner_sigma = None
        if cov is not None:
            var = float(propagated_variance(est["range_m"][None], cov[None])[0])
            num["range_sigma_m"] = float(np.hypot(num["range_sigma_m"], np.sqrt(var)))
            corner_sigma = np.round(corner_sigmas(det.corner_cov if det.corner_cov is not None else cov), 3).tolist()
        bad = [k for k in NUMERIC_FIELDS if not np.isfinite(num[k])]
        if bad or not np.all(np.isfinite(est["position_m"][0])):
            # a degenerate camera or quad: never a found result holding a non-finite number
            return empty_result(name, ms=round((time.perf_counter() - t0) * 1000, 2),
                                reason=f"non-finite estimate ({', '.join(bad) or 'position_m'}): check the camera")
        return RangeResult(name, True, **num, corners_px=np.round(det.corners, 3).tolist(),
                           corner_sigma_px=corner_sigma, score=round(float(det.score), 4),
                           position_m=[float(v) for v in est["position_m"][0]],
                           rotation=np.round(est["rotation"][0], 6).tolist(),
                           ms=round((time.perf_counter() - t0) * 1000, 2))

    def range_many(self, paths: Iterable) -> Iterator[RangeResult]:
        """Range many image files; an unreadable one yields a result with ``error`` set."""
        for p in paths:
            try:
                yield self.range(p)
            except MarkerDepthError as e:
                yield empty_result(str(p), error=str(e))
