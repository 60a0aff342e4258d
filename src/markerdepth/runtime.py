"""The torch-free runtime: detect the marker, measure its quadrilateral, range it with the
exported ONNX model. Needs only NumPy, OpenCV and ONNX Runtime.

    from markerdepth import Ranger
    ranger = Ranger("run/marker.onnx", hfov_deg=62)
    result = ranger.range("frame.jpg")      # dict, fields as in the conventions
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from .camera import check_hfov, intrinsics_from_hfov, scale_intrinsics
from .detect import Detection, DetectorConfig, TemplateDetector
from .errors import InputError, MarkerDepthError
from .imageio import read_image, to_gray_u8
from .labels import MarkerSpec
from .model_file import decode_template, load_session_and_metadata

NUMERIC_FIELDS = ("range_m", "depth_m", "view_angle_deg", "tilt_deg", "pan_deg", "range_sigma_m")


def empty_result(name: str | None, **extra) -> dict:
    """A result for a frame where the marker was not found: numeric fields are null."""
    r = {"image": name, "found": False}
    r.update({k: None for k in NUMERIC_FIELDS})
    r.update({"corners_px": None, "score": 0.0, "position_m": None, "rotation": None})
    r.update(extra)
    return r


class Ranger:
    """Range one marker in images with a markerdepth ONNX file.

    ``hfov_deg`` overrides the model's camera (horizontal angle of view of the whole image).
    ``threads`` is the ONNX Runtime / OpenCV thread budget (1 suits small CPUs).
    """

    def __init__(self, model_path, hfov_deg: float | None = None, threads: int = 1,
                 detector_config: DetectorConfig | None = None):
        import cv2

        cv2.setNumThreads(max(1, int(threads)))
        self.model_path = Path(model_path)
        self.session, self.metadata = load_session_and_metadata(model_path, threads)
        m = self.metadata["marker"]
        self.marker = MarkerSpec(str(m.get("name", "marker")), float(m["width_m"]), float(m["height_m"]))
        self.hfov_deg = None if hfov_deg is None else check_hfov(hfov_deg)
        template = decode_template(self.metadata["template"], str(self.model_path))
        cfg = detector_config or DetectorConfig.from_dict(self.metadata["detector"].get("config"))
        self.detector = TemplateDetector(template, cfg, name=f"{self.model_path} template")
        self.output_names = list(self.metadata["io"]["outputs"])
        self._hint: np.ndarray | None = None

    # -------------------------------------------------------------- camera
    def intrinsics(self, width: int, height: int) -> np.ndarray:
        """``(fx, fy, cx, cy)`` for a ``width`` x ``height`` frame of this camera."""
        if self.hfov_deg is not None:
            return intrinsics_from_hfov(self.hfov_deg, width, height)
        cam = self.metadata["camera"]
        if cam["mode"] == "hfov" and cam.get("hfov_deg"):
            return intrinsics_from_hfov(float(cam["hfov_deg"]), width, height)
        if cam.get("intrinsics"):
            return scale_intrinsics(np.asarray(cam["intrinsics"], float), tuple(cam["image_size"]), (width, height))
        raise InputError(f"{self.model_path}: the model knows no camera; pass --hfov DEG")

    # ------------------------------------------------------------ pieces
    def set_track_hint(self, corners) -> None:
        """Search near ``corners`` ((4, 2) px of the previous frame) first; None clears it."""
        self._hint = None if corners is None else np.asarray(corners, np.float64).reshape(4, 2)

    def detect(self, image) -> Detection:
        """Detect the marker in a grey or colour array (tracking hint first, if set)."""
        gray = to_gray_u8(np.asarray(image))
        if self._hint is not None:
            lo, hi = self._hint.min(0), self._hint.max(0)
            pad = 0.5 * (hi - lo) + 24
            det = self.detector.detect(gray, roi=(*(lo - pad), *(hi + pad)))
            if det.found:
                return det
        return self.detector.detect(gray)

    def regress(self, corners, intrinsics) -> dict:
        """Run the ONNX model. corners: (N, 4, 2) px; intrinsics: (N, 4). Returns (N,...) arrays."""
        c = np.asarray(corners, np.float32).reshape(-1, 4, 2)
        k = np.asarray(intrinsics, np.float32).reshape(-1, 4)
        if len(c) != len(k):
            raise InputError(f"regress: {len(c)} corner sets but {len(k)} intrinsics rows")
        outs = self.session.run(self.output_names, {"corners": c, "intrinsics": k})
        return {n: np.asarray(v, np.float64) for n, v in zip(self.output_names, outs)}

    # ------------------------------------------------------------- whole
    def range(self, image, name: str | None = None) -> dict:
        """Range one image (path, or grey/BGR/BGRA array). Returns a result dict (conventions).

        A path that cannot be read raises ``ImageReadError``; ``range_many`` turns that into
        an ``error`` entry and goes on.
        """
        t0 = time.perf_counter()
        if isinstance(image, (str, Path)):
            name = name if name is not None else str(image)
            gray = read_image(image, gray=True)
        else:
            gray = to_gray_u8(np.asarray(image), name or "image")
        h, w = gray.shape
        det = self.detect(gray)
        if not det.found:
            return empty_result(name, ms=round((time.perf_counter() - t0) * 1000, 2), reason=det.reason)
        intr = self.intrinsics(w, h)
        est = self.regress(det.corners[None], intr[None])
        res = {"image": name, "found": True}
        for k in NUMERIC_FIELDS:
            res[k] = float(est[k][0])
        res["corners_px"] = np.round(det.corners, 3).tolist()
        res["score"] = round(float(det.score), 4)
        res["position_m"] = [float(v) for v in est["position_m"][0]]
        res["rotation"] = np.round(est["rotation"][0], 6).tolist()
        res["ms"] = round((time.perf_counter() - t0) * 1000, 2)
        return res

    def range_many(self, paths: Iterable) -> Iterator[dict]:
        """Range many image files; an unreadable one yields ``{"image", "found": False, "error"}``."""
        for p in paths:
            try:
                yield self.range(p)
            except MarkerDepthError as e:
                yield empty_result(str(p), error=str(e))
