"""Training data: synthetic scenes run through the real detector, and captured photos.

Rendering and detection run in worker processes (``workers``), each scene deterministic
by ``(seed, index)``, so a dataset is reproducible whatever the number of workers.
"""
from __future__ import annotations

import multiprocessing as mp
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from markerdepth.detect import DetectorConfig, TemplateDetector
from markerdepth.errors import InputError, MarkerDepthError
from markerdepth.formats.imageio import read_image
from markerdepth.formats.labels import read_labels
from .workers import raise_init_error, run_guarded


@dataclass
class DetectionSet:
    """Detected corners with ground truth. corners: (N, 4, 2); intrinsics: (N, 4); range_m: (N,);
    corner_cov: (N, 8, 8) px^2, the detector's corner covariance (zeros where it gives none), or
    None for no covariance at all."""

    corners: np.ndarray
    intrinsics: np.ndarray
    range_m: np.ndarray
    labels: list = field(default_factory=list)  # per row: the label dict
    n_scenes: int = 0  # scenes tried (found or not)
    n_absent: int = 0
    false_alarms: int = 0
    misses: list = field(default_factory=list)  # labels of present-but-missed scenes
    corner_cov: np.ndarray | None = None

    @property
    def n(self) -> int:
        return len(self.range_m)

    def covariances(self) -> np.ndarray:
        """``corner_cov``, or zeros ``(N, 8, 8)`` when there is none."""
        return np.zeros((self.n, 8, 8)) if self.corner_cov is None else self.corner_cov

    @staticmethod
    def concat(sets: list["DetectionSet"]) -> "DetectionSet":
        sets = [s for s in sets if s is not None and s.n]
        if not sets:
            return DetectionSet(np.zeros((0, 4, 2)), np.zeros((0, 4)), np.zeros(0))
        cov = None if all(s.corner_cov is None for s in sets) else np.concatenate([s.covariances() for s in sets])
        return DetectionSet(np.concatenate([s.corners for s in sets]), np.concatenate([s.intrinsics for s in sets]),
                            np.concatenate([s.range_m for s in sets]), sum((s.labels for s in sets), []),
                            sum(s.n_scenes for s in sets), corner_cov=cov)


# ----------------------------------------------------------------- workers
_STATE: dict = {}


def make_detect(template_bgr: np.ndarray, det: DetectorConfig | str | Path, camera: dict | None = None):
    """A function ``BGR uint8 image -> Detection``: the classical detector for a
    ``DetectorConfig``, or the runtime's detector of a model file (a path), learned included
    (with the model's own camera and lens). ``Detection.ideal_corners`` is set: the
    corners in the ideal camera's pixels (``camera``: ``Camera.to_dict()`` of the frames, for the
    classical detector; a model file knows its own)."""
    if isinstance(det, DetectorConfig):
        import cv2

        from markerdepth.geometry.camera import Camera

        td = TemplateDetector(template_bgr, det)
        lens = Camera.from_dict(camera) if camera is not None else None

        def detect(img):
            d = td.detect(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img)
            if d.found:
                cam = None if lens is None else lens.scaled(img.shape[1], img.shape[0])
                d.ideal_corners = d.corners if cam is None else cam.undistort_points(d.corners)
            return d

        return detect
    from markerdepth.runtime.ranger import Ranger

    ranger = Ranger(det, threads=1)
    return ranger.detect


def _init_worker(template_bgr, width_m, height_m, config, seed, det_cfg):
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    from markerdepth.data_gen.render import SceneRenderer

    _STATE["renderer"] = SceneRenderer(template_bgr, width_m, height_m, config, seed)
    _STATE["detect"] = make_detect(template_bgr, det_cfg, config.camera)


def _init_guarded(*args):
    run_guarded(_STATE, _init_worker, *args)


def _render_detect(index: int) -> tuple[dict, np.ndarray | None, np.ndarray | None]:
    """``(label, ideal-camera corners or None, their covariance or None)``: what the range model learns from."""
    raise_init_error(_STATE)
    img, label = _STATE["renderer"].render_index(index)
    det = _STATE["detect"](img)
    if not det.found:
        return label, None, None
    cov = det.ideal_corner_cov if det.ideal_corner_cov is not None else det.corner_cov
    return label, det.ideal_corners if det.ideal_corners is not None else det.corners, cov


def synthetic_detections(template_bgr: np.ndarray, width_m: float, height_m: float, config, n: int, seed: int,
                         det_cfg: DetectorConfig | str | Path, workers: int = 2, progress=None) -> DetectionSet:
    """Render ``n`` scenes (``SceneRenderer.render_index(i)``), detect (``make_detect``), collect
    the found ones."""
    from markerdepth.data_gen.render import probe_config

    probe_config(template_bgr, width_m, height_m, config, seed)  # here, not in the workers' start (respawned forever)
    args = (template_bgr, width_m, height_m, config, seed, det_cfg if isinstance(det_cfg, DetectorConfig)
            else str(det_cfg))
    results = []
    if workers <= 1:
        _init_worker(*args)
        for i in range(n):
            results.append(_render_detect(i))
            if progress:
                progress(1)
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, initializer=_init_guarded, initargs=args) as pool:  # its exit terminates it
            for r in pool.imap(_render_detect, range(n), chunksize=8):
                results.append(r)
                if progress:
                    progress(1)
    return _collect(results)


def _collect(results) -> DetectionSet:
    corners, intr, rng, labels, misses, covs = [], [], [], [], [], []
    n_absent = false_alarms = 0
    for label, c, cov in results:
        if label.get("absent"):
            n_absent += 1
            false_alarms += c is not None
            continue
        if c is None:
            misses.append(label)
            continue
        corners.append(c)
        covs.append(cov)
        intr.append([label["fx"], label["fy"], label["cx"], label["cy"]])
        rng.append(label["range_m"])
        labels.append(label)
    ds = DetectionSet(np.asarray(corners, np.float64).reshape(-1, 4, 2), np.asarray(intr, np.float64).reshape(-1, 4),
                      np.asarray(rng, np.float64), labels, len(results), n_absent, false_alarms, misses)
    if any(c is not None for c in covs):
        ds.corner_cov = np.stack([np.zeros((8, 8)) if c is None else np.asarray(c, np.float64) for c in covs])
    return ds


# ---------------------------------------------------------------- captured
@dataclass
class CapturedSet:
    """Captured photos with known ranges: corners (N, 4, 2) ideal-camera px (raw without a known
    lens), range_m (N,), image sizes (N, 2)."""

    corners: np.ndarray
    range_m: np.ndarray
    sizes: np.ndarray
    paths: list
    errors: list  # (path, reason) of frames that could not be used


def captured_detections(label_files, detect, progress=None) -> CapturedSet:
    """Detect the marker in every captured photo of the given ``labels.jsonl`` files;
    ``detect``: ``BGR image -> Detection`` (``make_detect``).

    A photo that cannot be read or where the marker is not found is reported in ``errors``;
    the others are used.
    """
    corners, ranges, sizes, paths, errors = [], [], [], [], []
    for lf in label_files:
        for rec in read_labels(lf, require_range=True):
            if rec.absent:
                continue
            try:
                img = read_image(rec.image, gray=False)
            except MarkerDepthError as e:
                errors.append((str(rec.image), str(e)))
                continue
            det = detect(img)
            if progress:
                progress(1)
            if not det.found:
                errors.append((str(rec.image), f"marker not found ({det.reason})"))
                continue
            corners.append(det.ideal_corners if det.ideal_corners is not None else det.corners)
            ranges.append(rec.range_m)
            sizes.append((img.shape[1], img.shape[0]))
            paths.append(str(rec.image))
    return CapturedSet(np.asarray(corners, np.float64).reshape(-1, 4, 2), np.asarray(ranges, np.float64),
                       np.asarray(sizes, np.int64).reshape(-1, 2), paths, errors)


def calibrate_focal(captured: CapturedSet, width_m: float, height_m: float) -> float:
    """Focal length (px) that best explains captured ranges: 1-D robust fit of the closed-form
    pose range to the known ranges (the thesis' situation: no angle of view, known distances).

    Needs three or more frames of one image size.
    """
    from markerdepth.geometry.planar import pose_ippe

    if captured.corners.shape[0] < 3:
        raise InputError(f"need at least 3 captured frames with the marker found to fix the camera's scale, "
                         f"got {captured.corners.shape[0]}")
    if len({tuple(s) for s in captured.sizes.tolist()}) != 1:
        raise InputError("captured frames must all have the same image size to calibrate one camera")
    w, h = captured.sizes[0]

    def cost(f):
        intr = (f, f, (w - 1) / 2, (h - 1) / 2)
        res = []
        for c, r in zip(captured.corners, captured.range_m):
            _, t = pose_ippe(c, intr, width_m, height_m)
            res.append(np.log(np.linalg.norm(t) / r))
        return float(np.median(np.abs(res))), float(np.median(res))

    # range is (to first order) proportional to f: one multiplicative update, then golden search
    f = float(w)
    for _ in range(3):
        _, med = cost(f)
        f = f * np.exp(-med)
    lo, hi = f * 0.8, f * 1.25
    g = (np.sqrt(5) - 1) / 2
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    for _ in range(40):
        if cost(a)[0] < cost(b)[0]:
            hi, b = b, a
            a = hi - g * (hi - lo)
        else:
            lo, a = a, b
            b = lo + g * (hi - lo)
    return float((lo + hi) / 2)


def check_captured_files(files) -> list[Path]:
    out = []
    for f in files or []:
        p = Path(f)
        if not p.is_file():
            raise InputError(f"--captured {p}: labels file not found")
        out.append(p)
    return out
