"""``markerdepth evaluate``: every ranging method on the same detections, one report.

Image mode (``evaluate_images``): run the model's detector once per labelled image, then
feed the SAME quadrilaterals to every method its inputs allow:

* ``learned``         the exported ONNX regressor (``Ranger.regress``);
* ``power_fit``       the thesis' ``a * area^b + c`` on the thesis' box area, fitted on face-on
                      captures (``--fit-baseline``) or taken from the model's metadata;
* ``power_fit_quad``  the same curve on the true quadrilateral area (captures only);
* ``quadratic``, ``rational``  the thesis' other curves (captures only, where a fit exists);
* ``formula``         the thesis' pinhole formula from the angles of view (needs intrinsics);
* ``thin_lens``       the GFV paper's ``v = (1 + m) f / m`` (bottom edge, 1.4 um pitch);
* ``pnp_ippe``        the calibrated reference, ``cv2.solvePnP`` IPPE (the label line's
                      ``fx, fy, cx, cy`` when present, otherwise the model's camera).

``metrics.json`` schema (``"schema": "markerdepth-evaluate/1"``)::

    {"schema", "mode": "images", "model", "labels", "marker": {name, width_m, height_m},
     "camera": {"hfov_deg": float | null, "source": "--hfov" | "model"},
     "detection": {"n_images", "n_present", "n_absent", "n_unreadable", "detected", "missed",
                   "false_alarms", "wrong_region", "detect_rate", "false_alarm_rate",
                   "false_positive_pct", "missed_pct", "accuracy_pct", "ms_per_frame"},
     "baseline_fit": {"source": str | null, "n": int, "fits": {curve_name: CurveFit.to_json()}},
     "methods": {name: {"status": "ok" | "failed", "message": str, "n", "failed",
                        "detect_rate", "false_alarms", "median_rel_err", "p90_rel_err",
                        "max_rel_err", "mean_rel_err", "bias_rel", "mae_m",
                        "thesis_accuracy_pct", "ms_per_frame"}},
     "bins": {"range_m" | "view_angle_deg": {"edges": [...], "rows": [{"lo", "hi", "n",
              "median_rel_err": {method: float | null}}]}},
     "plots": bool}   # false when matplotlib is absent (the PNGs are then not written)

Relative errors are ``|estimate - actual| / actual`` (fractions, not %); the thesis'
``accuracy %`` is ``100 * (1 - rel_err)`` averaged over the detections. ``false_alarms``
counts detections on lines marked ``absent``; ``wrong_region`` counts detections on
present lines whose corners are far from the labelled ``corners_px`` (mean corner error
above 25 % of the marker's size), the thesis' "detector latched on the wrong region".
A failed method has ``status: "failed"``, a ``message`` and null numbers, never NaN.
See ``docs/evaluate.md``.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError, MarkerDepthError
from ..formats.imageio import read_image
from ..formats.labels import UNIT_TO_M, LabelRecord, read_labels, relpath
from ..progress import silent
from .baselines import CurveFit, fit_curve, formula_range, marker_area, pnp_range, thin_lens_range
from .metrics import finite_or_none, rel_error_summary

SCHEMA = "markerdepth-evaluate/1"
METHODS = ("learned", "power_fit", "power_fit_quad", "quadratic", "rational", "formula", "thin_lens", "pnp_ippe")
RANGE_EDGES = (0.0, 0.3, 0.6, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 10.0, 20.0, math.inf)
ANGLE_EDGES = (0.0, 15.0, 30.0, 45.0, 60.0, 90.0)
WRONG_REGION_FRAC = 0.25


# --------------------------------------------------------------------------- metrics
_f = finite_or_none


def method_metrics(est, actual, n_present: int, n_detected: int, false_alarms: int,
                   ms_total: float) -> dict:
    """Metrics of one method. ``est, actual: (N,)`` metres over the detections (NaN in
    ``est`` = the method produced nothing for that detection: counted in ``failed``)."""
    s = rel_error_summary(est, actual)
    out = {"status": "ok", "message": "", "n": s["n"], "failed": s["failed"],
           "detect_rate": _f(n_detected / n_present) if n_present else None,
           "false_alarms": int(false_alarms)}
    if s["n"] == 0:
        out.update(status="failed", message="no estimates")
    out.update({k: s[k] for k in ("median_rel_err", "p90_rel_err", "max_rel_err", "mean_rel_err", "bias_rel")},
               mae_m=s["mae"], thesis_accuracy_pct=s["thesis_accuracy_pct"])
    size = s["n"] + s["failed"]
    out["ms_per_frame"] = _f(ms_total / size) if size else None
    return out


def failed_method(message: str, n_present: int, n_detected: int, false_alarms: int) -> dict:
    """A clearly marked failed method row (no numbers)."""
    out = method_metrics(np.full(1, np.nan), np.ones(1), n_present, n_detected, false_alarms, 0.0)
    out.update(status="failed", message=message, n=0, failed=0, ms_per_frame=None)
    return out


def binned_errors(key_values, actual, estimates: dict, edges) -> dict:
    """Median relative error per method in bins of ``key_values: (N,)`` (NaN = unknown)."""
    kv = np.asarray(key_values, dtype=np.float64)
    act = np.asarray(actual, dtype=np.float64)
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = np.isfinite(kv) & (kv >= lo) & (kv < hi)
        if not sel.any():
            continue
        med = {}
        for name, est in estimates.items():
            e = np.asarray(est)[sel]
            ok = np.isfinite(e)
            med[name] = _f(np.median(np.abs(e[ok] - act[sel][ok]) / act[sel][ok])) if ok.any() else None
        rows.append({"lo": float(lo), "hi": _f(hi), "n": int(sel.sum()), "median_rel_err": med})
    return {"edges": [_f(e) for e in edges], "rows": rows}


# --------------------------------------------------------------------------- detections
@dataclass
class FrameRow:
    """One labelled image after detection."""

    image: str
    absent: bool
    actual_m: float | None
    view_angle_deg: float | None
    found: bool = False
    corners: np.ndarray | None = None
    score: float = 0.0
    inliers: int = 0
    det_ms: float = 0.0
    size: tuple[int, int] | None = None  # (width, height)
    error: str = ""
    wrong_region: bool = False
    label_intr: np.ndarray | None = None
    estimates: dict = field(default_factory=dict)


def _label_corners(rec: LabelRecord) -> np.ndarray | None:
    c = rec.get("corners_px")
    if c is None:
        return None
    a = np.asarray(c, dtype=np.float64)
    if a.shape != (4, 2) or not np.all(np.isfinite(a)):
        raise InputError(f"labels line {rec.line}: corners_px must be 4 [x, y] pairs")
    return a


def _label_intr(rec: LabelRecord) -> np.ndarray | None:
    vals = [rec.get(k) for k in ("fx", "fy", "cx", "cy")]
    if any(v is None for v in vals):
        return None
    return np.asarray(vals, dtype=np.float64)


def is_wrong_region(found: np.ndarray, label: np.ndarray) -> bool:
    """Mean corner distance above ``WRONG_REGION_FRAC`` of the labelled quad's size."""
    size = math.sqrt(max(float(marker_area(label, "quad")), 1e-9))
    return float(np.mean(np.linalg.norm(found - label, axis=1))) > WRONG_REGION_FRAC * size


def detect_frames(ranger, records: list[LabelRecord], progress=None, base=None) -> list[FrameRow]:
    """Detect the marker once per record; an unreadable image becomes a row with ``error``.
    Image names are kept relative to ``base`` (the labels file's folder) when given."""
    rows = []
    for rec in records:
        va = rec.get("view_angle_deg")
        name = relpath(rec.image, base) if base is not None else str(rec.image)
        row = FrameRow(name, rec.absent, rec.range_m, None if va is None else float(va))
        try:
            gray = read_image(rec.image, gray=not ranger.wants_colour)
            row.size = (gray.shape[1], gray.shape[0])
            t0 = time.perf_counter()
            det = ranger.detect(gray)
            row.det_ms = (time.perf_counter() - t0) * 1000.0
            row.label_intr = _label_intr(rec)
            row.found, row.score, row.inliers = bool(det.found), float(det.score), int(det.inliers)
            if det.found:
                row.corners = np.asarray(det.corners, dtype=np.float64).reshape(4, 2)
                lab = _label_corners(rec)
                row.wrong_region = (not rec.absent) and lab is not None and is_wrong_region(row.corners, lab)
        except MarkerDepthError as e:
            row.error = str(e)
        rows.append(row)
        if progress is not None:
            progress.update()
    return rows


def detection_summary(rows: list[FrameRow]) -> dict:
    """The thesis' detection table: false positives, missed detections, accuracy."""
    ok = [r for r in rows if not r.error]
    present = [r for r in ok if not r.absent]
    absent = [r for r in ok if r.absent]
    detected = sum(r.found for r in present)
    fa = sum(r.found for r in absent)
    wrong = sum(r.found and r.wrong_region for r in present)
    n = len(ok)
    correct = (detected - wrong) + (len(absent) - fa)
    ms = [r.det_ms for r in ok]
    return {"n_images": len(rows), "n_present": len(present), "n_absent": len(absent),
            "n_unreadable": len(rows) - n, "detected": detected, "missed": len(present) - detected,
            "false_alarms": fa, "wrong_region": wrong,
            "detect_rate": _f(detected / len(present)) if present else None,
            "false_alarm_rate": _f(fa / len(absent)) if absent else None,
            "false_positive_pct": _f(100.0 * (fa + wrong) / n) if n else None,
            "missed_pct": _f(100.0 * (len(present) - detected) / n) if n else None,
            "accuracy_pct": _f(100.0 * correct / n) if n else None,
            "ms_per_frame": _f(float(np.mean(ms))) if ms else None}


# --------------------------------------------------------------------------- baselines
def capture_corners(ranger, path) -> tuple[np.ndarray, np.ndarray, str]:
    """``(corners (N, 4, 2) px, ranges (N,) m, how)`` of the face-on captures in ``path``
    (labels.jsonl): the labelled ``corners_px`` when every present line has them (the thesis
    measured its training areas by hand), otherwise the model's detector on each image
    (captures where it finds nothing, or whose image cannot be read, are skipped: the fit uses the
    rest, and ``how`` counts the unreadable)."""
    recs = [r for r in read_labels(path, require_range=True) if not r.absent]
    if not recs:
        raise InputError(f"{path}: no captures with a range")
    corners = [_label_corners(r) for r in recs]
    if all(c is not None for c in corners):
        return np.stack(corners), np.array([r.range_m for r in recs]), "labelled corners_px"
    found, dists, unreadable = [], [], []
    for r in recs:
        try:
            img = read_image(r.image, gray=not ranger.wants_colour)
        except MarkerDepthError as e:  # one broken capture among 40 costs that capture, not the evaluation
            unreadable.append(str(e))
            continue
        det = ranger.detect(img)
        if det.found:
            found.append(np.asarray(det.corners, dtype=np.float64))
            dists.append(r.range_m)
    if not found:
        why = f" ({len(unreadable)} unreadable: {unreadable[0]})" if unreadable else ""
        raise InputError(f"{path}: the detector found the marker in none of the captures{why}")
    how = "detector on the capture images" + (f", {len(unreadable)} unreadable skipped (first: {unreadable[0]})"
                                              if unreadable else "")
    return np.stack(found), np.array(dists), how


def baseline_fits(ranger, fit_baseline, area: str) -> tuple[dict, dict]:
    """``({method: CurveFit | str(why failed)}, info)``; fits are in metres."""
    fits: dict = {}
    if fit_baseline is not None:
        corners, d, how = capture_corners(ranger, fit_baseline)
        for method, curve, kind in (("power_fit", "power", area), ("power_fit_quad", "power", "quad"),
                                    ("quadratic", "quadratic", area), ("rational", "rational", area)):
            if method == "power_fit_quad" and area == "quad":
                continue
            try:
                fits[method] = fit_curve(curve, marker_area(corners, kind), d, "m")
                fits[method].extra["area"] = kind
            except InputError as e:  # too few captures for this curve, etc.: a failed row
                fits[method] = str(e)
        return fits, {"source": f"{fit_baseline} ({how}, {area} area)", "n": int(d.size)}
    pf = (ranger.metadata or {}).get("power_fit")
    if pf:
        fit = CurveFit.from_json({"curve": "power", **pf}, "model metadata power_fit")
        scale = UNIT_TO_M.get(str(pf.get("unit", "m")), None)
        if scale is None:
            raise InputError(f"model metadata power_fit: unknown unit {pf.get('unit')!r}")
        fit.params["a"] *= scale
        fit.params["c"] *= scale
        fit.unit = "m"
        fit.extra["area"] = pf.get("area", "box")
        fits["power_fit"] = fit
        return fits, {"source": "model metadata (fitted at training time)", "n": int(pf.get("n", 0))}
    fits["power_fit"] = "no power fit: pass --fit-baseline CAPTURES/labels.jsonl (the model carries none)"
    return fits, {"source": None, "n": 0}


def _timed(fn, *args):
    t0 = time.perf_counter()
    v = fn(*args)
    return v, (time.perf_counter() - t0) * 1000.0


def run_methods(ranger, rows: list[FrameRow], fits: dict, area: str) -> dict:
    """Estimates of every method on the found, present rows: ``{method: (est (N,), ms) | str}``.

    Each method is timed per frame (batch of one), as ``infer`` would run it."""
    det = [r for r in rows if r.found and not r.absent and not r.error]
    w, h = ranger.marker.width_m, ranger.marker.height_m
    K = np.stack([ranger.intrinsics(*r.size) for r in det]) if det else np.zeros((0, 4))
    C = np.stack([r.corners for r in det]) if det else np.zeros((0, 4, 2))
    out: dict = {}

    def per_frame(fn):
        est, ms = np.full(len(det), np.nan), 0.0
        for i in range(len(det)):
            v, dt = _timed(fn, i)
            est[i], ms = v, ms + dt
        return est, ms

    out["learned"] = per_frame(lambda i: float(ranger.regress(C[i:i + 1], K[i:i + 1])["range_m"][0]))
    for method in ("power_fit", "power_fit_quad", "quadratic", "rational"):
        if method not in fits:
            continue
        fit = fits[method]
        if isinstance(fit, str):
            out[method] = fit
        elif not fit.converged:
            out[method] = f"{fit.curve} fit failed: {fit.message}"
        else:
            kind = "quad" if method == "power_fit_quad" else fit.extra.get("area", area)
            out[method] = per_frame(lambda i, f=fit, k=kind: float(f.predict(marker_area(C[i], k))[0]))
    out["formula"] = per_frame(lambda i: float(formula_range(C[i], K[i], w, h)[0]))
    out["thin_lens"] = per_frame(lambda i: float(thin_lens_range(C[i], K[i], w, h)[0]))
    Kp = np.stack([r.label_intr if r.label_intr is not None else K[j] for j, r in enumerate(det)]) if det else K
    out["pnp_ippe"] = per_frame(lambda i: float(pnp_range(C[i], Kp[i], w, h)["range_m"][0]))
    for name, v in out.items():
        if not isinstance(v, str):
            for r, e in zip(det, v[0]):
                r.estimates[name] = e
    return out


def evaluate_images(model, labels, out_dir, fit_baseline=None, hfov_deg=None, camera=None, area: str = "box",
                    progress_factory=silent) -> dict:
    """Run the whole image-mode evaluation and write its report into ``out_dir``.

    Returns the metrics dict (also written as ``metrics.json``); progress through
    ``progress_factory(desc, total)`` (``markerdepth.progress``).
    """
    from ..runtime.ranger import Ranger
    from . import report

    if area not in ("box", "quad"):
        raise InputError(f"--area: {area!r} is not one of box, quad")
    ranger = Ranger(model, hfov_deg=hfov_deg, camera=camera, threads=1)
    records = read_labels(labels, require_range=True)
    fits, fit_info = baseline_fits(ranger, fit_baseline, area)
    with progress_factory("detecting", len(records)) as bar:
        rows = detect_frames(ranger, records, bar, Path(labels).resolve().parent)
    if rows and all(r.error for r in rows):
        raise InputError(f"{labels}: none of its {len(rows)} images could be read (first: {rows[0].image}: "
                         f"{rows[0].error})")
    dsum = detection_summary(rows)
    results = run_methods(ranger, rows, fits, area)
    det = [r for r in rows if r.found and not r.absent and not r.error]
    actual = np.array([r.actual_m for r in det], dtype=np.float64)
    methods, estimates = {}, {}
    for name in METHODS:
        if name not in results:
            continue
        v = results[name]
        if isinstance(v, str):
            methods[name] = failed_method(v, dsum["n_present"], dsum["detected"], dsum["false_alarms"])
        else:
            methods[name] = method_metrics(v[0], actual, dsum["n_present"], dsum["detected"],
                                           dsum["false_alarms"], v[1])
            estimates[name] = v[0]
    angles = np.array([np.nan if r.view_angle_deg is None else r.view_angle_deg for r in det])
    metrics = {
        "schema": SCHEMA, "mode": "images", "model": str(model), "labels": str(labels),
        "marker": ranger.marker.to_json(),
        "camera": {"hfov_deg": ranger.hfov_deg, "source": "--camera" if camera is not None else
                   ("--hfov" if hfov_deg is not None else "model"),
                   "file": None if ranger.camera is None else ranger.camera.to_dict()},
        "detection": dsum,
        "baseline_fit": {**fit_info, "fits": {k: (v if isinstance(v, str) else v.to_json()) for k, v in fits.items()}},
        "methods": methods,
        "bins": {"range_m": binned_errors(actual, actual, estimates, RANGE_EDGES),
                 "view_angle_deg": binned_errors(angles, actual, estimates, ANGLE_EDGES)},
    }
    report.write_image_report(out_dir, metrics, rows, estimates, actual, angles, RANGE_EDGES, ANGLE_EDGES)
    return metrics
