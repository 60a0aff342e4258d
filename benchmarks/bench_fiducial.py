"""Issue 4's fiducial benchmark: this project's detector, the classical reference and AprilTag 3,
in one run on the same frames, on ONE core.

Two runs, each on frames rendered by this project's renderer (640x480 JPEG 60-95, hfov 62 deg,
view angle up to 55 deg, roll any, the renderer's default clutter, occluders, blur, noise):

* **tag**: a printed AprilTag tag36h11 (``--tag-id``, made with OpenCV's
  ``cv2.aruco.generateImageMarker``: 8 x 8 cells of black border and code, plus one white cell of
  quiet zone all round, as printed), ``--tag-size-m`` (0.16 m) wide *including* the white border;
  range chosen so the tag's shortest side spans about 15-150 px. Our corners (and the labels')
  are the template's outer boundary, the white border's outer edge. AprilTag returns the black
  square's corners (inside the white border), so its corners are compared with the projection of
  that square (the labelled outer quad mapped by the plane homography to the square's 0.1 / 0.9
  fractions). AprilTag's pixel convention puts pixel centres at +0.5 (AprilRobotics/apriltag
  issue 121): its corners are shifted by -0.5 px into OpenCV's (origin at the top-left pixel's
  centre); the "raw" column shows the error without that shift. Its corner order is fixed once
  per run on clean renders ("clean check"); roll any then tests that it follows the tag.
  Detectors: ``Ranger.range(frame)`` (the whole markerdepth runtime path: detector + ONNX range
  model, an untrained physics model from ``export_physics_model``), the classical reference
  (``_common.ClassicalReference``: SIFT, ratio 0.8, MAGSAC 3 px, >= 10 inliers) and AprilTag 3
  (``pupil_apriltags.Detector(families="tag36h11", nthreads=1)``, library defaults, at each
  ``--apriltag-decimate``; the first is the peer the ratios refer to).
* **photo**: the bundled default marker (``src/markerdepth/assets/default_marker.png``, 0.40 x
  0.30 m) at issue 2's held-out range 0.6-6 m; our runtime vs the classical reference (AprilTag
  cannot find a photograph).

Each run has ``--*-frames`` scenes with the marker and ``--*-absent`` scenes without it (false
alarms: any detection there; for AprilTag any tag36h11 decode). Reported per detector: detected,
correct corners (mean corner distance under 25 % of the marker's size, else "wrong region"),
correct detections by the marker's true shortest side (< 40, 40-60, >= 60 px; for the tag the
printed tag's side, border included) and view angle, corner RMS error against the labelled
corners (median, p90; also on the frames every detector got right), and time per frame (decode
excluded, grey conversion included) on one core: ``OMP_NUM_THREADS=1``, ``cv2.setNumThreads(1)``,
ONNX Runtime with 1 thread, AprilTag ``nthreads=1``. The detectors are timed frame by frame, the
order rotating every frame, so a load change on the shared machine hits all; median / p90 / p99
over all frames of the run (present and absent), each frame's time the median of ``--repeats``.

AprilTag is a benchmark-only dependency, not in ``pyproject.toml``::

    /work/venv/bin/pip install pupil-apriltags     # without it the AprilTag columns are skipped

    python benchmarks/bench_fiducial.py [--json out.json]      # about 2 minutes on 2 cores
"""
from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # before NumPy / OpenCV / ONNX Runtime / torch start their pools

import argparse
import math
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (HFOV_DEG, IMAGE_SIZE, ClassicalReference, default_marker, heldout_config,  # noqa: E402
                     host_info, md_table, num, pct, rate, render_set, stderr_progress, summary_ms, write_json)

cv2.setNumThreads(1)

# Scene seeds of this benchmark, disjoint from _common's and from the training pipeline's.
SEED_TAG, SEED_TAG_ABSENT = 8_500_013, 8_600_017
SEED_PHOTO, SEED_PHOTO_ABSENT = 8_700_019, 8_800_023
SEED_CLEAN = 8_900_029
SIDE_BINS = ((0.0, 40.0, "side < 40 px"), (40.0, 60.0, "side 40-60 px"), (60.0, math.inf, "side >= 60 px"))
ANGLE_BINS = ((0.0, 20.0, "angle 0-20"), (20.0, 40.0, "angle 20-40"), (40.0, 90.0, "angle 40-55"))
QUIET_CELLS = 1  # white quiet zone, in cells, around the tag's 8 x 8 cells
TAG_CELLS = 8
APRILTAG_PX_SHIFT = -0.5  # AprilTag pixel centres at +0.5 -> OpenCV's
TARGETS = {"detect_rate_min": 0.95, "detect_rate_side_ge60_min": 0.99, "detect_rate_side_40_60_min": 0.90,
           "corner_rms_median_max_px": 0.5, "false_alarms_max": 0, "frame_ms_median_max": 10.0,
           "frame_ms_p99_max": 20.0}


# --------------------------------------------------------------------------- the tag
def make_tag_template(tag_id: int, cell_px: int) -> np.ndarray:
    """tag36h11 ``tag_id`` as printed: ``(10 * cell_px, 10 * cell_px)`` uint8, the 8 x 8 cells of
    black border and code (OpenCV's ``generateImageMarker``) inside one white cell of quiet zone."""
    if cell_px < 2:
        raise ValueError(f"cell_px: {cell_px} must be at least 2")
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    inner = cv2.aruco.generateImageMarker(d, int(tag_id), TAG_CELLS * cell_px, borderBits=1)
    q = QUIET_CELLS * cell_px
    return cv2.copyMakeBorder(inner, q, q, q, q, cv2.BORDER_CONSTANT, value=255)


def black_square(outer: np.ndarray) -> np.ndarray:
    """The tag's black square ``(4, 2)`` px, TL TR BR BL, from the outer quad ``outer: (4, 2)``
    (the white border's outer edge) by the plane homography: fractions f and 1 - f of the side,
    f = quiet zone / total cells."""
    f = QUIET_CELLS / (TAG_CELLS + 2 * QUIET_CELLS)
    unit = np.float32([[0, 0], [1, 0], [1, 1], [0, 1]])
    H = cv2.getPerspectiveTransform(unit, np.asarray(outer, np.float32)).astype(np.float64)
    p = np.array([[f, f, 1], [1 - f, f, 1], [1 - f, 1 - f, 1], [f, 1 - f, 1]]) @ H.T
    return p[:, :2] / p[:, 2:3]


class AprilTagPeer:
    """AprilTag 3 via ``pupil_apriltags`` on one thread. ``run`` is the timed call (grey
    conversion + detection); ``corners`` picks the target tag's corners afterwards."""

    def __init__(self, tag_id: int, decimate: float):
        import pupil_apriltags

        self.det = pupil_apriltags.Detector(families="tag36h11", nthreads=1, quad_decimate=float(decimate))
        self.tag_id, self.decimate = int(tag_id), float(decimate)
        self.perm: np.ndarray | None = None  # AprilTag corner index of our TL, TR, BR, BL

    def run(self, frame: np.ndarray) -> list:
        gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
        return self.det.detect(gray)

    def corners(self, dets: list, raw: bool = False) -> np.ndarray | None:
        """The target id's best detection as ``(4, 2)`` px TL TR BR BL (OpenCV convention unless
        ``raw``), or None."""
        mine = [d for d in dets if d.tag_id == self.tag_id]
        if not mine:
            return None
        c = np.asarray(max(mine, key=lambda d: d.decision_margin).corners, np.float64)
        c = c if self.perm is None else c[self.perm]
        return c if raw else c + APRILTAG_PX_SHIFT


def _rms(c: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((np.asarray(c) - truth) ** 2, axis=1))))


CANDIDATE_PERMS = [np.roll(base, k) for base in (np.arange(4), np.arange(4)[::-1]) for k in range(4)]


def clean_check(peers: list, ranger, template_gray: np.ndarray, size_m: float, n: int = 8) -> dict:
    """On ``n`` clean renders (flat background, no damage, view <= 30 deg, roll any) fix each
    AprilTag's corner order (majority vote) and measure its mean signed offset from the black
    square in OpenCV's convention (raw: about +0.5 px) and its RMS error after the shift; our
    runtime's RMS against the outer quad."""
    from markerdepth.data_gen.render import SceneConfig, SceneRenderer

    cfg = SceneConfig(image_size=IMAGE_SIZE, hfov_deg=(HFOV_DEG, HFOV_DEG), range_m=(4 * size_m, 8 * size_m),
                      max_view_angle_deg=30.0, max_roll_deg=180.0, flat_background=True)
    ren = SceneRenderer(cv2.cvtColor(template_gray, cv2.COLOR_GRAY2BGR), size_m, size_m, cfg, seed=SEED_CLEAN)
    frames = []
    for i in range(n):
        rng = np.random.default_rng([SEED_CLEAN, i])
        pose = ren.sample_pose(rng)
        img, lab = ren.render([pose], rng, intrinsics=pose["intrinsics"], damage=False, distractors=False)
        frames.append((img, np.asarray(lab["corners_px"], np.float64)))
    out = {"frames": n, "apriltag": {}}
    for p in peers:
        votes, pairs = [], []
        for img, outer in frames:
            c = p.corners(p.run(img), raw=True)  # AprilTag's order and pixel convention
            if c is not None:
                sq = black_square(outer)  # OpenCV's convention
                err = [np.abs(c[perm] + APRILTAG_PX_SHIFT - sq).sum() for perm in CANDIDATE_PERMS]
                votes.append(int(np.argmin(err)))
                pairs.append((c, sq))
        key = f"{p.decimate:g}"
        if not votes:
            out["apriltag"][key] = {"detected": 0}
            continue
        k = max(set(votes), key=votes.count)
        p.perm = CANDIDATE_PERMS[k]
        out["apriltag"][key] = {
            "detected": len(votes), "perm": p.perm.tolist(), "perm_agree": votes.count(k),
            "mean_raw_offset_px": np.mean([(c[p.perm] - sq).mean(0) for c, sq in pairs], 0).round(3).tolist(),
            "rms_shifted_median_px": float(np.median([_rms(c[p.perm] + APRILTAG_PX_SHIFT, sq) for c, sq in pairs]))}
    if ranger is not None:
        rms = []
        for img, outer in frames:
            r = ranger.range(img)
            if r["found"]:
                rms.append(_rms(r["corners_px"], outer))
        out["ours"] = {"detected": len(rms), "rms_median_px": float(np.median(rms)) if rms else None}
    return out


# --------------------------------------------------------------------------- frames, timing


def time_rotating(fns: dict, frames: list, repeats: int, desc: str) -> tuple[dict, dict]:
    """Run every ``fns[name](frame)`` on every frame, the order rotating frame by frame.

    Returns ``({name: ms (N,)}, {name: [output of the first run]})``; each frame's time is the
    median of ``repeats`` runs."""
    names = list(fns)
    n, k = len(frames), len(names)
    ms = {m: np.zeros((repeats, n)) for m in names}
    outs = {m: [None] * n for m in names}
    bar = stderr_progress(desc, n * repeats)
    for r in range(repeats):
        for i, f in enumerate(frames):
            for j in range(k):
                m = names[(i + r + j) % k]
                t0 = time.perf_counter_ns()
                y = fns[m](f)
                ms[m][r, i] = (time.perf_counter_ns() - t0) / 1e6
                if r == 0:
                    outs[m][i] = y
            bar.update(1)
    bar.close()
    return {m: np.median(v, 0) for m, v in ms.items()}, outs


# --------------------------------------------------------------------------- scoring
def score(corners: list, truths: list, labels: list, absent_found: list, ms: np.ndarray) -> dict:
    """One detector on one run. ``corners``: per present frame ``(4, 2)`` or None, in the same
    convention as ``truths`` ``(4, 2)``; ``absent_found``: bools; ``ms``: all frames' times."""
    from markerdepth.analysis.evaluate import is_wrong_region

    n = len(labels)
    found = np.array([c is not None for c in corners])
    correct = np.array([c is not None and not is_wrong_region(np.asarray(c), t) for c, t in zip(corners, truths)])
    rms = np.array([_rms(c, t) if ok else np.nan for c, t, ok in zip(corners, truths, correct)])
    side = np.array([lab["min_side_px"] for lab in labels])
    angle = np.array([lab["view_angle_deg"] for lab in labels])
    occl = np.array([lab.get("occluded_frac", 0.0) > 0 for lab in labels])

    def bins(key, spec):
        return [{"bin": name, "n": int(s.sum()), "correct": int(correct[s].sum()),
                 "rate": rate(int(correct[s].sum()), int(s.sum()))}
                for lo, hi, name in spec for s in [(key >= lo) & (key < hi)]]

    ok_rms = rms[correct]
    return {
        "n": n, "detected": int(found.sum()), "correct": int(correct.sum()),
        "wrong_region": int((found & ~correct).sum()),
        "detect_rate": rate(int(correct.sum()), n),
        "absent_n": len(absent_found), "false_alarms": int(sum(absent_found)),
        "by_shortest_side": bins(side, SIDE_BINS), "by_view_angle": bins(angle, ANGLE_BINS),
        "occluded": {"n": int(occl.sum()), "correct": int(correct[occl].sum())},
        "corner_rms_px": {"n": int(ok_rms.size),
                          "median": float(np.median(ok_rms)) if ok_rms.size else None,
                          "p90": float(np.percentile(ok_rms, 90)) if ok_rms.size else None},
        "frame_ms": summary_ms(ms), "_correct": correct, "_rms": rms, "_corners": corners, "_truths": truths,
    }


def common_subset(scores: dict) -> None:
    """Add each detector's median RMS on the frames every detector got right (in place)."""
    both = np.logical_and.reduce([s["_correct"] for s in scores.values()])
    for s in scores.values():
        v = s["_rms"][both]
        s["corner_rms_px"]["common_n"] = int(both.sum())
        s["corner_rms_px"]["common_median"] = float(np.median(v)) if v.size else None


def _public(s: dict) -> dict:
    return {k: v for k, v in s.items() if not k.startswith("_")}


def det_rows(scores: dict) -> list[list]:
    rows = []
    for name, s in scores.items():
        n = s["n"]
        rows.append([name, f"{s['detected']}/{n}", f"{s['correct']}/{n} ({pct(s['detect_rate'])})", s["wrong_region"],
                     f"{s['false_alarms']}/{s['absent_n']}",
                     *[f"{pct(b['rate'], 0)} (n={b['n']})" for b in s["by_shortest_side"] + s["by_view_angle"]],
                     f"{s['occluded']['correct']}/{s['occluded']['n']}"])
    return rows


DET_HEADER = ["detector", "detected", "correct corners", "wrong region", "false alarms",
              *[b[2] for b in SIDE_BINS], *[b[2] + " deg" for b in ANGLE_BINS], "occluded: correct"]


def time_rows(scores: dict, peer: str) -> list[list]:
    rows = []
    p = scores[peer]["frame_ms"]
    for name, s in scores.items():
        t = s["frame_ms"]
        ratios = " / ".join(num(t[k] / p[k], 2) if p[k] else "n/a" for k in ("median", "p90", "p99"))
        rows.append([name, num(t["median"], 1), num(t["p90"], 1), num(t["p99"], 1), ratios,
                     num(s.get("per_frame_ratio"), 2)])
    return rows


@dataclass
class Entry:
    """One detector of a run: ``fn(frame)`` is timed; ``corners(output)`` -> ``(4, 2)`` px or
    None; ``truth(label)`` -> the true ``(4, 2)`` px in the same convention; ``fired(output)``
    -> bool, a detection in a scene without the marker (default: ``corners`` not None)."""

    fn: Callable
    corners: Callable
    truth: Callable
    fired: Callable | None = None


def run_set(entries: dict, frames, labels, absent, repeats: int, peer: str, desc: str) -> dict:
    """Warm up, time all ``entries`` on present + absent frames, score them; per-frame time
    ratios against ``peer`` and the corner error on the frames all got right are added."""
    for f in frames[:3]:  # lazy allocations, ECC template cache, ORT first run
        for e in entries.values():
            e.fn(f)
    ms, outs = time_rotating({k: e.fn for k, e in entries.items()}, frames + absent, repeats, desc)
    n, scores = len(frames), {}
    for name, e in entries.items():
        fired = e.fired or (lambda o, e=e: e.corners(o) is not None)
        scores[name] = score([e.corners(o) for o in outs[name][:n]], [e.truth(lab) for lab in labels], labels,
                             [bool(fired(o)) for o in outs[name][n:]], ms[name])
    for name in entries:
        scores[name]["per_frame_ratio"] = float(np.median(ms[name] / ms[peer]))
    common_subset(scores)
    return scores


# --------------------------------------------------------------------------- main
def _ranger_for(template_bgr, name, w_m, h_m, out_dir: Path, notes: list):
    """A Ranger on an untrained physics model of this marker, or None (reason in ``notes``)."""
    from markerdepth.errors import TrainingError
    from markerdepth.export.onnx_export import export_physics_model
    from markerdepth.runtime.ranger import Ranger

    try:
        path = export_physics_model(template_bgr, name, w_m, h_m, out_dir / f"{name}.onnx", hfov_deg=HFOV_DEG)
    except TrainingError as e:
        notes.append(f"markerdepth refused the {name} template: {e}")
        return None
    return Ranger(path, hfov_deg=HFOV_DEG, threads=1)


def _outer(lab: dict) -> np.ndarray:
    return np.asarray(lab["corners_px"], np.float64)


def _trained_rangers(path: str | None) -> dict:
    """A trained model's learned detector and, from the same file, its keypoint detector."""
    from markerdepth.runtime.ranger import Ranger

    if not path:
        return {}
    learned = Ranger(path, hfov_deg=HFOV_DEG, threads=1)
    if learned.detector_kind != "learned":
        raise SystemExit(f"{path}: no learned detector in this model")
    return {"markerdepth learned": learned,
            "markerdepth keypoints": Ranger(path, hfov_deg=HFOV_DEG, threads=1, detector="classical")}


def _common_entries(ranger, template_gray: np.ndarray, trained: dict | None = None) -> dict:
    """Our runtime (a trained model's two detectors, or the physics model's keypoint
    detector when it accepted the template) and the classical reference."""
    out = {}
    for name, r in (trained or {}).items():
        out[name] = Entry(r.range, lambda o: np.asarray(o["corners_px"], np.float64) if o["found"] else None, _outer)
    if ranger is not None and not trained:
        out["markerdepth runtime"] = Entry(ranger.range, lambda r: np.asarray(r["corners_px"], np.float64)
                                           if r["found"] else None, _outer)
    out["classical reference"] = Entry(ClassicalReference(template_gray).detect,
                                       lambda r: r.corners if r.found else None, _outer)
    return out


def tag_corner_extras(scores: dict) -> None:
    """Per detector, the median RMS on the black square's corners (the same physical points for
    all) and, for AprilTag, without the half-pixel shift (in place)."""
    for name, s in scores.items():
        ok = [(c, t) for c, t, good in zip(s["_corners"], s["_truths"], s["_correct"]) if good]
        april = name.startswith("AprilTag")
        sq = [_rms(c, t) if april else _rms(black_square(c), black_square(t)) for c, t in ok]
        s["corner_rms_px"]["black_square_median"] = float(np.median(sq)) if sq else None
        if april:
            raw = [_rms(c - APRILTAG_PX_SHIFT, t) for c, t in ok]
            s["corner_rms_px"]["raw_median"] = float(np.median(raw)) if raw else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tag-frames", type=int, default=150, help="tag run: scenes with the tag (default 150)")
    ap.add_argument("--tag-absent", type=int, default=100, help="tag run: scenes without it (default 100)")
    ap.add_argument("--photo-frames", type=int, default=150, help="photo run: scenes with it (default 150; 0: no photo run)")
    ap.add_argument("--photo-absent", type=int, default=100, help="photo run: scenes without it (default 100)")
    ap.add_argument("--tag-id", type=int, default=0, help="tag36h11 id (default 0)")
    ap.add_argument("--tag-size-m", type=float, default=0.16, help="tag side incl. the white border (default 0.16)")
    ap.add_argument("--cell-px", type=int, default=40, help="template px per tag cell (default 40: 400 px)")
    ap.add_argument("--apriltag-decimate", type=float, nargs="+", default=[2.0, 1.0],
                    help="AprilTag quad_decimate values; the first is the peer of the ratios (default 2 1)")
    ap.add_argument("--repeats", type=int, default=1, help="timed runs per frame, their median counts (default 1)")
    ap.add_argument("--seed", type=int, default=0, help="offset added to every scene seed (default 0)")
    ap.add_argument("--tag-model", help="a model trained on the tag (markerdepth train): its learned and "
                                        "keypoint detectors are measured instead of the physics model's")
    ap.add_argument("--photo-model", help="the same for the photo run (a model of the default marker)")
    ap.add_argument("--json", help="also write the numbers as JSON here")
    args = ap.parse_args(argv)
    if min(args.tag_frames, args.repeats) < 1 or min(args.tag_absent, args.photo_frames, args.photo_absent) < 0:
        ap.error("--tag-frames and --repeats must be >= 1, the other counts >= 0")
    if not 0 < args.tag_size_m < 10 or args.cell_px < 4 or any(d < 1 for d in args.apriltag_decimate):
        ap.error("--tag-size-m must be in (0, 10), --cell-px >= 4, --apriltag-decimate values >= 1")
    import torch

    from markerdepth.geometry.camera import intrinsics_from_hfov

    torch.set_num_threads(1)  # the renderer's kornia warps
    t_start, notes = time.perf_counter(), []
    out = {"benchmark": "bench_fiducial", "targets_issue4": TARGETS, "repeats": args.repeats,
           "host_before": host_info()}
    tmp = tempfile.TemporaryDirectory(prefix="markerdepth_bench_fiducial_")

    # ---- tag run
    tag = make_tag_template(args.tag_id, args.cell_px)
    tag_bgr, size = cv2.cvtColor(tag, cv2.COLOR_GRAY2BGR), args.tag_size_m
    f_px = intrinsics_from_hfov(HFOV_DEG, *IMAGE_SIZE)[0]
    rng_m = (round(f_px * size / 150, 3), round(f_px * size / 17, 3))  # face-on side 150 .. 17 px
    ranger = _ranger_for(tag_bgr, f"tag36h11_{args.tag_id}", size, size, Path(tmp.name), notes)
    cv2.setNumThreads(1)
    peers = []
    try:
        peers = [AprilTagPeer(args.tag_id, d) for d in args.apriltag_decimate]
    except ImportError:
        notes.append("pupil_apriltags is not installed (`pip install pupil-apriltags`): AprilTag skipped")
    clean = clean_check(peers, ranger, tag, size)
    for p in [p for p in peers if p.perm is None]:
        notes.append(f"AprilTag (decimate {p.decimate:g}) found no tag in the clean check: skipped")
        peers.remove(p)
    tag_cfg = heldout_config(range_m=rng_m, max_roll_deg=180.0, min_side_px=15.0)
    frames, labels = render_set(tag_bgr, size, size, tag_cfg, args.tag_frames, SEED_TAG + args.seed, "render tag scenes")
    absent, _ = render_set(tag_bgr, size, size, heldout_config(absent_fraction=1.0), args.tag_absent,
                           SEED_TAG_ABSENT + args.seed, "render absent scenes")
    entries = _common_entries(ranger, tag, _trained_rangers(args.tag_model))
    for p in peers:
        entries[f"AprilTag 3 (decimate {p.decimate:g})"] = Entry(
            p.run, p.corners, lambda lab: black_square(_outer(lab)), lambda o: len(o) > 0)
    peer = next((k for k in entries if k.startswith("AprilTag")), "classical reference")
    tag_scores = run_set(entries, frames, labels, absent, args.repeats, peer, "time tag run")
    tag_corner_extras(tag_scores)
    out["tag"] = {"tag_id": args.tag_id, "size_m": size, "template_px": list(tag.shape[::-1]), "range_m": list(rng_m),
                  "frames": args.tag_frames, "absent": args.tag_absent, "peer": peer, "clean_check": clean,
                  "seeds": [SEED_TAG + args.seed, SEED_TAG_ABSENT + args.seed],
                  "detectors": {k: _public(v) for k, v in tag_scores.items()}}

    # ---- photo run
    photo_scores = None
    if args.photo_frames:
        tpl, marker = default_marker()
        w_m, h_m = marker.width_m, marker.height_m
        pr = _ranger_for(tpl, "default_marker", w_m, h_m, Path(tmp.name), notes)
        cv2.setNumThreads(1)
        pframes, plabels = render_set(tpl, w_m, h_m, heldout_config(max_roll_deg=180.0), args.photo_frames,
                                      SEED_PHOTO + args.seed, "render photo scenes")
        pabsent, _ = render_set(tpl, w_m, h_m, heldout_config(absent_fraction=1.0), args.photo_absent,
                                SEED_PHOTO_ABSENT + args.seed, "render absent scenes")
        gray = pr.detector.template if pr is not None else cv2.cvtColor(tpl, cv2.COLOR_BGR2GRAY)
        photo_scores = run_set(_common_entries(pr, gray, _trained_rangers(args.photo_model)), pframes, plabels,
                               pabsent, args.repeats, "classical reference", "time photo run")
        out["photo"] = {"marker": "default_marker.png", "size_m": [w_m, h_m], "range_m": [0.6, 6.0],
                        "frames": args.photo_frames, "absent": args.photo_absent, "peer": "classical reference",
                        "seeds": [SEED_PHOTO + args.seed, SEED_PHOTO_ABSENT + args.seed],
                        "detectors": {k: _public(v) for k, v in photo_scores.items()}}
    out["notes"], out["host_after"] = notes, host_info()
    out["total_s"] = round(time.perf_counter() - t_start, 1)
    if args.json:
        write_json(args.json, out)
    report(out, tag_scores, photo_scores)
    tmp.cleanup()
    return 0


# --------------------------------------------------------------------------- report
TIME_HEADER = ["detector", "median ms", "p90 ms", "p99 ms", "ratio vs {} (median / p90 / p99)",
               "median per-frame ratio"]


def _corner_rows(scores: dict, tag: bool) -> list[list]:
    rows = []
    for name, s in scores.items():
        c = s["corner_rms_px"]
        what = "black square (shifted -0.5 px)" if tag and name.startswith("AprilTag") else "outer boundary"
        rows.append([name, what, c["n"], num(c["median"], 3), num(c["p90"], 3),
                     f"{num(c['common_median'], 3)} (n={c['common_n']})"]
                    + ([num(c.get("black_square_median"), 3), num(c["raw_median"], 3) if "raw_median" in c else "-"]
                       if tag else []))
    return rows


def _targets_rows(runs: dict) -> list[list]:
    """Issue 4's targets against our runtime in each run: [what, target, cell per run]."""
    t, bins = TARGETS, lambda k: lambda s: s["by_shortest_side"][k]["rate"]
    checks = [  # what, target text, value, >= or <=, limit, format
        ("detection, all scenes", lambda s: s["detect_rate"], ">=", t["detect_rate_min"], pct),
        ("detection, side >= 60 px", bins(2), ">=", t["detect_rate_side_ge60_min"], pct),
        ("detection, side 40-60 px", bins(1), ">=", t["detect_rate_side_40_60_min"], pct),
        ("corner RMS, median (px)", lambda s: s["corner_rms_px"]["median"], "<=", t["corner_rms_median_max_px"],
         lambda v: num(v, 3)),
        ("false alarms (in 1000 scenes)", lambda s: s["false_alarms"], "<=", t["false_alarms_max"], str),
        ("ms per frame, median", lambda s: s["frame_ms"]["median"], "<=", t["frame_ms_median_max"], lambda v: num(v, 1)),
        ("ms per frame, p99", lambda s: s["frame_ms"]["p99"], "<=", t["frame_ms_p99_max"], lambda v: num(v, 1)),
    ]
    rows = []
    for what, get, op, limit, fmt in checks:
        cells = []
        for s in runs.values():
            v = get(s)
            ok = v is not None and (v >= limit if op == ">=" else v <= limit)
            extra = f" in {s['absent_n']}" if what.startswith("false") else ""
            cells.append(f"{fmt(v)}{extra} ({'met' if ok else 'MISSED'})")
        rows.append([what, f"{op} {fmt(limit) if fmt is pct else limit}", *cells])
    return rows


def _print_run(scores: dict, peer: str, tag: bool) -> None:
    print(md_table(DET_HEADER, det_rows(scores)))
    print("\n\"correct\": mean corner distance under 25 % of the marker's size; the bins are shares of correct "
          "detections by the marker's true shortest side" + (" (the printed tag, border included)" if tag else "")
          + " and the true view angle; false alarms: any detection" + (" (AprilTag: any tag36h11 decode)" if tag else "")
          + " in the scenes without the marker.\n")
    extra = ["black-square corners, median", "AprilTag raw (no shift), median"] if tag else []
    print(md_table(["detector", "corners compared", "n", "median RMS px", "p90 RMS px",
                    "median on frames all got right", *extra], _corner_rows(scores, tag)))
    print("\n" + md_table([h.format(peer) for h in TIME_HEADER], time_rows(scores, peer)) + "\n")


def report(out: dict, tag_scores: dict, photo_scores: dict | None) -> None:
    """Markdown tables of ``out`` on stdout."""
    tg, cc = out["tag"], out["tag"]["clean_check"]
    print("## bench_fiducial: issue 4's detectors on the same frames, one core\n")
    for note in out["notes"]:
        print(f"Note: {note}.\n")
    print(f"### Tag run: tag36h11 id {tg['tag_id']}, {tg['size_m']:g} m including the white border "
          f"({tg['template_px'][0]} px template), range {tg['range_m'][0]:g}-{tg['range_m'][1]:g} m, "
          f"{tg['frames']} scenes with the tag, {tg['absent']} without\n")
    parts = [f"AprilTag decimate {d}: {v['detected']}/{cc['frames']} found, corner order {v.get('perm')} "
             f"({v.get('perm_agree', 0)}/{v['detected']} agree), raw mean offset {v.get('mean_raw_offset_px')} px, "
             f"RMS after the -0.5 px shift {num(v.get('rms_shifted_median_px'), 3)} px"
             for d, v in cc["apriltag"].items()]
    if "ours" in cc:
        parts.append(f"markerdepth runtime: {cc['ours']['detected']}/{cc['frames']} found, RMS "
                     f"{num(cc['ours']['rms_median_px'], 3)} px")
    print("Clean check (flat background, no blur/noise/JPEG, view <= 30 deg, medians over frames): "
          + "; ".join(parts) + ".\n")
    _print_run(tag_scores, tg["peer"], True)
    ours = next((k for k in ("markerdepth learned", "markerdepth runtime") if k in tag_scores), None)
    runs = {"tag run": tag_scores[ours]} if ours else {}
    if photo_scores is not None:
        ph = out["photo"]
        print(f"### Photo run: default marker ({ph['size_m'][0]:g} x {ph['size_m'][1]:g} m), range 0.6-6 m, "
              f"{ph['frames']} scenes with it, {ph['absent']} without\n")
        _print_run(photo_scores, ph["peer"], False)
        ours_p = next((k for k in ("markerdepth learned", "markerdepth runtime") if k in photo_scores), None)
        if ours_p:
            runs["photo run"] = photo_scores[ours_p]
    if runs:
        print(f"### Issue 4's targets, {ours or 'markerdepth'}\n")
        print(md_table(["what", "target", *runs], _targets_rows(runs)))
    hb, ha = out["host_before"], out["host_after"]
    print(f"\nHost: {hb['cpu']} ({hb['cpu_count']} CPUs, shared), load average before {hb['loadavg_1_5_15']}, "
          f"after {ha['loadavg_1_5_15']}; {hb['date']}; total {out['total_s']:.0f} s.")


if __name__ == "__main__":
    sys.exit(main())
