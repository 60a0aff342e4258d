"""Shared pieces of the benchmark scripts (not part of the installed package).

* the held-out setting of issue 2 (``heldout_config``) and the seeds of the benchmark scenes,
  disjoint from the training pipeline's (``seed``, ``seed + 1_000_003``, ``seed + 2_000_003``);
* the issue's "classical reference" detector (``ClassicalReference``): plain OpenCV SIFT,
  ratio-test matching, a MAGSAC homography, an inlier gate;
* small statistics, Markdown and JSON helpers; host facts for the reports.
"""
from __future__ import annotations

import json
import math
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
HFOV_DEG = 62.0
IMAGE_SIZE = (640, 480)

# Scene seeds of the benchmarks. The training pipeline renders with seeds s, s + 1_000_003
# and s + 2_000_003 (s = the training seed, 0 by default); these are far from all of them.
SEED_BENCH_FRAMES = 8_100_001
SEED_TEST = 8_200_003
SEED_ABSENT = 8_300_007
SEED_CAPTURES = 8_400_011


def heldout_config(**overrides):
    """Issue 2's held-out setting as a ``SceneConfig``: 640x480 JPEG, hfov 62 deg, range
    0.6-6 m, view angle up to 55 deg, roll up to 20 deg (clutter, blur, noise, JPEG 60-95 are
    the renderer's defaults)."""
    from markerdepth.data_gen.render import SceneConfig

    kw = dict(image_size=IMAGE_SIZE, hfov_deg=(HFOV_DEG, HFOV_DEG), range_m=(0.6, 6.0),
              max_view_angle_deg=55.0, max_roll_deg=20.0)
    kw.update(overrides)
    return SceneConfig(**kw)


def captures_config():
    """The 40 face-on "captures" of issue 2 (power-fit data, ``--captured`` training data)."""
    from markerdepth.data_gen.render import SceneConfig

    return SceneConfig(image_size=IMAGE_SIZE, hfov_deg=(HFOV_DEG, HFOV_DEG), range_m=(0.6, 6.0), face_on=True,
                       max_view_angle_deg=0.0, max_roll_deg=0.0)


def default_marker():
    """``(template BGR uint8 (H, W, 3), MarkerSpec)`` of the bundled default marker (the
    package's own loader, ``markerdepth.apps.demo.default_marker``)."""
    from markerdepth.apps.demo import default_marker as packaged

    return packaged()


# --------------------------------------------------------------------------- reference detector
@dataclass
class RefDetection:
    """Outcome of the classical reference on one frame; ``corners`` ``(4, 2)`` px or None."""

    found: bool
    corners: np.ndarray | None
    inliers: int
    matches: int


class ClassicalReference:
    """Issue 2's "classical reference": OpenCV SIFT with default parameters on the frame and
    the template, Lowe's ratio test at 0.8 with a brute-force L2 matcher, ``cv2.findHomography``
    with ``USAC_MAGSAC`` at 3 px, accepted when at least ``min_inliers`` (10) matches are inliers.

    The template's features are computed once here (they belong to the marker, not to the
    frame); ``detect`` does the per-frame work, grey conversion included.
    ``template_gray``: ``(h, w)`` uint8. Corners are the template's outer outline
    ((-0.5, -0.5) .. (w - 0.5, h - 0.5)) mapped into the frame, TL, TR, BR, BL.
    """

    def __init__(self, template_gray: np.ndarray, ratio: float = 0.8, ransac_px: float = 3.0,
                 min_inliers: int = 10):
        t = np.asarray(template_gray)
        if t.ndim != 2 or t.dtype != np.uint8:
            raise ValueError(f"template_gray: expected (h, w) uint8, got {t.shape} {t.dtype}")
        self.sift = cv2.SIFT_create()
        kp, desc = self.sift.detectAndCompute(t, None)
        if desc is None or len(kp) < min_inliers:
            raise ValueError(f"template_gray: only {0 if desc is None else len(kp)} SIFT keypoints")
        self.t_pts = np.float32([k.pt for k in kp])
        self.t_desc = desc
        self.matcher = cv2.BFMatcher(cv2.NORM_L2)
        self.ratio, self.ransac_px, self.min_inliers = float(ratio), float(ransac_px), int(min_inliers)
        h, w = t.shape
        self.outline = np.float64([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])

    def detect(self, image: np.ndarray) -> RefDetection:
        """Detect the marker in a BGR ``(H, W, 3)`` or grey ``(H, W)`` uint8 frame."""
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        kp, desc = self.sift.detectAndCompute(gray, None)
        if desc is None or len(kp) < 2:
            return RefDetection(False, None, 0, 0)
        src, dst = [], []
        for pair in self.matcher.knnMatch(self.t_desc, desc, k=2):
            if len(pair) == 2 and pair[0].distance < self.ratio * pair[1].distance:
                src.append(self.t_pts[pair[0].queryIdx])
                dst.append(kp[pair[0].trainIdx].pt)
        if len(src) < self.min_inliers:
            return RefDetection(False, None, 0, len(src))
        H, mask = cv2.findHomography(np.float32(src), np.float32(dst), cv2.USAC_MAGSAC, self.ransac_px)
        if H is None or mask is None:
            return RefDetection(False, None, 0, len(src))
        n_inl = int(mask.sum())
        if n_inl < self.min_inliers:
            return RefDetection(False, None, n_inl, len(src))
        p = np.concatenate([self.outline, np.ones((4, 1))], 1) @ H.T
        corners = p[:, :2] / p[:, 2:3]
        if not np.all(np.isfinite(corners)):
            return RefDetection(False, None, n_inl, len(src))
        return RefDetection(True, corners, n_inl, len(src))


# --------------------------------------------------------------------------- statistics
def summary_ms(values_ms) -> dict:
    """``{"n", "median", "p90", "p99", "mean"}`` of ``values_ms: (N,)`` (ms); None when empty."""
    v = np.asarray(values_ms, dtype=np.float64).reshape(-1)
    if v.size == 0:
        return {"n": 0, "median": None, "p90": None, "p99": None, "mean": None}
    return {"n": int(v.size), "median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
            "p99": float(np.percentile(v, 99)), "mean": float(v.mean())}


def rel_err_summary(est, actual) -> dict:
    """Relative range errors ``|est - actual| / actual`` over ``(N,)`` arrays (NaN est skipped):
    ``{"n", "median", "p90", "max"}`` as fractions, None when there is nothing."""
    from markerdepth.analysis.metrics import rel_error_summary

    s = rel_error_summary(est, actual)
    return {"n": s["n"], "median": s["median_rel_err"], "p90": s["p90_rel_err"], "max": s["max_rel_err"]}


def rate(k: int, n: int) -> float | None:
    return None if n == 0 else k / n


def pct(v, digits: int = 1) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{100 * v:.{digits}f} %"


def num(v, digits: int = 2) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def md_table(header: list[str], rows: list[list]) -> str:
    """A Markdown table (cells converted with ``str``)."""
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def rss_mb(pid: int) -> float | None:
    """Resident memory of process ``pid`` in MB (Linux ``/proc``), None when it cannot be read."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def host_info() -> dict:
    """Facts about the machine the numbers come from (the CPUs here are shared)."""
    load = os.getloadavg() if hasattr(os, "getloadavg") else (None, None, None)
    model = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            model = next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), "")
    except OSError:
        pass
    return {"python": platform.python_version(), "platform": platform.platform(), "cpu": model,
            "cpu_count": os.cpu_count(), "loadavg_1_5_15": [round(x, 2) for x in load if x is not None],
            "opencv": cv2.__version__, "numpy": np.__version__,
            "date": time.strftime("%Y-%m-%d %H:%M:%S %Z")}


def write_json(path, obj: dict) -> None:
    """Write ``obj`` as JSON atomically (NaN, e.g. a median of no detections, as null)."""
    from markerdepth.atomic import atomic_write_text

    from markerdepth.atomic import json_safe

    atomic_write_text(Path(path), json.dumps(json_safe(obj), indent=2, allow_nan=False) + "\n")


def stderr_progress(desc: str, total: int):
    """A bar on stderr, shown even when it is not a terminal (``markerdepth.progress``'s
    ``progress_factory(desc, total)`` convention)."""
    from markerdepth.progress import Progress

    return Progress(desc, total, enabled=True)


def render_set(template_bgr, width_m, height_m, config, n: int, seed: int, desc: str):
    """``n`` rendered JPEG scenes, decoded: ``(frames [(H, W, 3) uint8], labels [dict])``."""
    from markerdepth.data_gen.render import SceneRenderer

    ren = SceneRenderer(template_bgr, width_m, height_m, config, seed=seed)
    frames, labels = [], []
    bar = stderr_progress(desc, n)
    for i in range(n):
        jpeg, lab = ren.render_index_jpeg(i)
        frames.append(cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR))
        labels.append(lab)
        bar.update(1)
    bar.close()
    return frames, labels
