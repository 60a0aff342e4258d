"""Issue 2's "What it must show", on this project's renderer at the held-out setting.

Scenes (rendered once into ``--work-dir``, reused while their settings are unchanged; seeds
disjoint from the training pipeline's): ``--n-test`` 640x480 JPEG scenes of the bundled
default marker (0.40 x 0.30 m photo-like picture) at hfov 62 deg, range 0.6-6 m, view angle up
to 55 deg, roll up to 20 deg, with clutter, blur, noise and JPEG 60-95; ``--n-absent`` scenes of
the same kind without the marker; 40 face-on "captures" at 0.6-6 m.

Two models, each trained with the default ``TrainOptions`` unless given:

* (a) ``hfov``: trained with ``hfov_deg=62`` and ranged with ``--hfov 62``;
* (b) ``captured``: trained with no field of view, only ``captured=[captures/labels.jsonl]``,
  and ranged with the camera the model calibrated (no ``--hfov``).

For each: detection rate, false alarms, median / p90 relative range error on the detected
scenes for the learned model, the closed-form IPPE pose on the model's camera, and the
thesis' power fit ``a * area^b + c`` fitted on the captures' detected box areas (the same
detections); detection rate by the marker's shortest side and by view angle; the calibrated
focal length against the true one. Optionally (default on) the issue's classical reference
detector (plain SIFT, ratio 0.8, MAGSAC 3 px, >= 10 inliers) on the same scenes. The issue's
targets are printed beside the numbers.

    python benchmarks/heldout_check.py --work-dir DIR [--model-hfov A.onnx] [--model-captured B.onnx]

Training a model takes about 6-7 minutes on 2 cores; it is written to DIR/model_hfov62/ and
DIR/model_captured/ so a later run can pass them back with --model-hfov / --model-captured.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (HFOV_DEG, IMAGE_SIZE, SEED_ABSENT, SEED_CAPTURES, SEED_TEST, ClassicalReference,  # noqa: E402
                     captures_config, default_marker, heldout_config, host_info, md_table, num, pct, rate,
                     rel_err_summary, stderr_progress, write_json)

SIDE_BINS = ((0.0, 40.0, "< 40 px"), (40.0, 60.0, "40-60 px"), (60.0, math.inf, ">= 60 px"))
ANGLE_BINS = ((0.0, 20.0, "0-20 deg"), (20.0, 40.0, "20-40 deg"), (40.0, 55.0 + 1e-9, "40-55 deg"))
TARGETS = {"detect_rate_min": 0.70, "false_alarms_max": 0, "hfov_median_max": 0.01, "hfov_p90_max": 0.03,
           "captured_median_max": 0.02, "power_over_learned_median_min": 8.0}


# --------------------------------------------------------------------------- data
def ensure_dataset(out_dir: Path, config, n: int, seed: int) -> Path:
    """Render ``n`` scenes into ``out_dir`` unless a dataset of the same settings is there;
    returns its ``labels.jsonl``."""
    from markerdepth.atomic import atomic_write_text
    from markerdepth.data_gen.dataset import write_synth_dataset

    stamp = json.loads(json.dumps({"config": asdict(config), "n": n, "seed": seed}))
    stamp_file, labels = out_dir / "bench_stamp.json", out_dir / "labels.jsonl"
    if labels.is_file() and stamp_file.is_file() and json.loads(stamp_file.read_text()) == stamp:
        return labels
    template, marker = default_marker()
    bar = stderr_progress(f"render {out_dir.name}", n)
    labels = write_synth_dataset(out_dir, template, marker, n, config, seed=seed, progress=bar.update)
    bar.close()
    atomic_write_text(stamp_file, json.dumps(stamp, indent=2) + "\n")
    return labels


def train_model(kind: str, out_dir: Path, captures: Path, seed: int) -> Path:
    """Train model ``kind`` ("hfov" or "captured") with default options into ``out_dir``."""
    from markerdepth.training.pipeline import TrainOptions, run_training

    template, marker = default_marker()
    opt = TrainOptions(template_bgr=template, marker=marker, out_dir=out_dir, seed=seed,
                       hfov_deg=HFOV_DEG if kind == "hfov" else None,
                       captured=[] if kind == "hfov" else [captures])
    run_training(opt, progress_factory=stderr_progress)
    return out_dir / "marker.onnx"


# --------------------------------------------------------------------------- evaluation
def _bin_rates(found: np.ndarray, key: np.ndarray, bins) -> list[dict]:
    """Share of ``found: (N,)`` bool per bin of ``key: (N,)``."""
    rows = []
    for lo, hi, name in bins:
        sel = (key >= lo) & (key < hi)
        rows.append({"bin": name, "n": int(sel.sum()), "detected": int(found[sel].sum()),
                     "detect_rate": rate(int(found[sel].sum()), int(sel.sum()))})
    return rows


def detection_block(found, correct, side, angle, absent_found) -> dict:
    """Detection numbers of one detector. All ``(N,)`` bool / float over the present scenes;
    ``absent_found: (M,)`` bool over the absent scenes."""
    found, correct = np.asarray(found, bool), np.asarray(correct, bool)
    n = int(found.size)
    return {"n_present": n, "detected": int(found.sum()), "detect_rate": rate(int(found.sum()), n),
            "correct": int(correct.sum()), "correct_rate": rate(int(correct.sum()), n),
            "wrong_region": int((found & ~correct).sum()),
            "n_absent": int(np.size(absent_found)), "false_alarms": int(np.sum(absent_found)),
            "by_shortest_side": _bin_rates(correct, np.asarray(side, float), SIDE_BINS),
            "by_view_angle": _bin_rates(correct, np.asarray(angle, float), ANGLE_BINS)}


def _present_truth(recs) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    rng = np.array([r.range_m for r in recs], float)
    side = np.array([r.get("min_side_px") for r in recs], float)
    angle = np.array([r.get("view_angle_deg") for r in recs], float)
    return rng, side, angle, [np.asarray(r.get("corners_px"), float) for r in recs]


def evaluate_model(name: str, model: Path, hfov, test_recs, absent_recs, cap_recs) -> dict:
    """Range every scene with ``model`` (``hfov`` None = the model's own camera)."""
    from markerdepth.analysis.baselines import FitError, fit_power, marker_area, pnp_range
    from markerdepth.geometry.camera import focal_from_hfov
    from markerdepth.analysis.evaluate import is_wrong_region
    from markerdepth.formats.imageio import read_image
    from markerdepth.runtime.ranger import Ranger

    ranger = Ranger(model, hfov_deg=hfov, threads=1)
    actual, side, angle, true_c = _present_truth(test_recs)
    n = len(test_recs)
    found = np.zeros(n, bool)
    correct = np.zeros(n, bool)
    est = np.full(n, np.nan)
    corners = np.full((n, 4, 2), np.nan)
    ms = []
    bar = stderr_progress(f"range test ({name})", n + len(absent_recs) + len(cap_recs))
    for i, rec in enumerate(test_recs):
        img = read_image(rec.image, gray=not ranger.wants_colour)
        t0 = time.perf_counter()
        r = ranger.range(img, name=str(rec.image))
        ms.append((time.perf_counter() - t0) * 1000)
        if r["found"]:
            found[i] = True
            corners[i] = np.asarray(r["corners_px"], float)
            est[i] = r["range_m"]
            correct[i] = not is_wrong_region(corners[i], true_c[i])
        bar.update(1)
    absent_found = []
    for rec in absent_recs:
        absent_found.append(bool(ranger.detect(read_image(rec.image, gray=not ranger.wants_colour)).found))
        bar.update(1)
    cap_c, cap_r = [], []
    for rec in cap_recs:
        det = ranger.detect(read_image(rec.image, gray=not ranger.wants_colour))
        if det.found:
            cap_c.append(det.corners)
            cap_r.append(rec.range_m)
        bar.update(1)
    bar.close()

    det_c, det_a = corners[found], actual[found]
    K = ranger.intrinsics(*IMAGE_SIZE)
    methods = {"learned": rel_err_summary(est[found], det_a)}
    methods["pnp_ippe"] = rel_err_summary(pnp_range(det_c, K, ranger.marker.width_m, ranger.marker.height_m)["range_m"]
                                          if found.any() else np.zeros(0), det_a)
    power = {"captures": len(cap_recs), "captures_detected": len(cap_c)}
    try:
        fit = fit_power(marker_area(np.asarray(cap_c, float).reshape(-1, 4, 2), "box"), np.asarray(cap_r, float), "m")
        if not fit.converged:
            raise FitError(fit.message)
        power.update(a=fit.params["a"], b=fit.params["b"], c=fit.params["c"])
        p_est = fit.predict(marker_area(det_c, "box")) if found.any() else np.zeros(0)
        methods["power_fit"] = rel_err_summary(p_est, det_a)
    except FitError as e:  # a FitError is an InputError: too few captures or no convergence
        power["failed"] = str(e)
        methods["power_fit"] = rel_err_summary(np.zeros(0), np.zeros(0))
    lm, pm = methods["learned"]["median"], methods["power_fit"]["median"]
    meta_cam = ranger.metadata["camera"]
    f_true = focal_from_hfov(HFOV_DEG, IMAGE_SIZE[0])
    # learned error by bin (detected scenes)
    err = np.abs(est - actual) / actual
    err_bins = {}
    for key, vals, bins in (("by_shortest_side", side, SIDE_BINS), ("by_view_angle", angle, ANGLE_BINS)):
        err_bins[key] = []
        for lo, hi, bname in bins:
            sel = found & (vals >= lo) & (vals < hi)
            err_bins[key].append({"bin": bname, "n": int(sel.sum()),
                                  "median": float(np.median(err[sel])) if sel.any() else None})
    train_report = {}
    rj = Path(model).with_name("report.json")
    if rj.is_file():
        tr = json.loads(rj.read_text())
        train_report = {"seconds": tr.get("seconds"), "val": tr.get("validation", {}).get("learned"),
                        "val_detect_rate": tr.get("data", {}).get("val_detect_rate"),
                        "correction_kept": tr.get("validation", {}).get("correction_kept")}
    return {
        "model": str(model), "ranged_with_hfov": hfov,
        "camera": {"mode": meta_cam.get("mode"), "focal_px": float(K[0]), "true_focal_px": f_true,
                   "focal_rel_err": float(K[0] / f_true - 1.0),
                   "calibrated_hfov_deg": meta_cam.get("calibrated_hfov_deg")},
        "detection": detection_block(found, correct, side, angle, absent_found),
        "methods": methods, "power_fit": power,
        "power_over_learned_median": None if lm is None or pm is None or lm <= 0 else pm / lm,
        "learned_error_bins": err_bins,
        "ms_per_frame_median": float(np.median(ms)) if ms else None,
        "training": train_report,
    }


def evaluate_reference(test_recs, absent_recs, template_gray) -> dict:
    """The classical reference detector on the same scenes."""
    from markerdepth.analysis.evaluate import is_wrong_region
    from markerdepth.formats.imageio import read_image

    ref = ClassicalReference(template_gray)
    _, side, angle, true_c = _present_truth(test_recs)
    found, correct = [], []
    bar = stderr_progress("reference detector", len(test_recs) + len(absent_recs))
    for rec, tc in zip(test_recs, true_c):
        d = ref.detect(read_image(rec.image, gray=True))
        found.append(d.found)
        correct.append(d.found and not is_wrong_region(d.corners, tc))
        bar.update(1)
    absent_found = []
    for rec in absent_recs:
        absent_found.append(ref.detect(read_image(rec.image, gray=True)).found)
        bar.update(1)
    bar.close()
    return {"detection": detection_block(found, correct, side, angle, absent_found)}


# --------------------------------------------------------------------------- report
def _ok(flag: bool) -> str:
    return "met" if flag else "**MISSED**"


def render_markdown(res: dict) -> str:
    a, b, ref = res["models"]["hfov"], res["models"]["captured"], res.get("reference")
    T = TARGETS
    cols = [("(a) hfov 62", a), ("(b) captured, no hfov", b)]
    out = [f"## heldout_check: issue 2 on the held-out setting ({res['n_test']} scenes with the marker, "
           f"{res['n_absent']} without, {res['n_captures']} face-on captures)\n"]
    for note in res["notes"]:
        out.append(f"Note: {note}.\n")
    # detection
    rows = []
    dets = [(n, m["detection"]) for n, m in cols] + ([("classical reference", ref["detection"])] if ref else [])
    for name, d in dets:
        rows.append([name, f"{d['detected']}/{d['n_present']} ({pct(d['detect_rate'])})",
                     f"{d['correct']} ({pct(d['correct_rate'])})", d["wrong_region"],
                     f"{d['false_alarms']}/{d['n_absent']}"]
                    + [f"{pct(x['detect_rate'], 0)} (n={x['n']})" for x in d["by_shortest_side"]]
                    + [f"{pct(x['detect_rate'], 0)} (n={x['n']})" for x in d["by_view_angle"]])
    out.append("### Detection\n")
    out.append(md_table(["detector", "detected", "correct corners", "wrong region", "false alarms"]
                        + [f"side {x[2]}" for x in SIDE_BINS] + [f"angle {x[2]}" for x in ANGLE_BINS], rows))
    out.append("\n(a) and (b) use the same detector settings; \"correct\": mean corner distance under 25 % of the "
               "marker's size. The bins are shares of correct detections, by the true shortest side of the "
               "marker's quadrilateral and the true view angle.\n")
    # range
    rows = []
    for name, m in cols:
        for meth, label in (("learned", "learned (ONNX)"), ("pnp_ippe", "closed-form IPPE, model's camera"),
                            ("power_fit", "power fit a*area^b+c (captures' box areas)")):
            e = m["methods"][meth]
            rows.append([name, label, e["n"], pct(e["median"], 2), pct(e["p90"], 2), pct(e["max"], 1)])
    out.append("### Relative range error on the detected scenes\n")
    out.append(md_table(["model", "method", "n", "median", "p90", "max"], rows))
    out.append("")
    rows = []
    for name, m in cols:
        eb = m["learned_error_bins"]
        rows.append([name] + [f"{pct(x['median'], 2)} (n={x['n']})" for x in eb["by_shortest_side"]]
                    + [f"{pct(x['median'], 2)} (n={x['n']})" for x in eb["by_view_angle"]])
    out.append(md_table(["learned median error"] + [f"side {x[2]}" for x in SIDE_BINS]
                        + [f"angle {x[2]}" for x in ANGLE_BINS], rows))
    out.append("")
    rows = []
    for name, m in cols:
        c, p, tr = m["camera"], m["power_fit"], m["training"]
        fit = (f"a={p['a']:.4g}, b={p['b']:.4f}, c={p['c']:.4f} ({p['captures_detected']}/{p['captures']} captures)"
               if "a" in p else f"failed: {p.get('failed')}")
        rows.append([name, c["mode"], f"{c['focal_px']:.1f} vs {c['true_focal_px']:.1f} ({pct(c['focal_rel_err'], 2)})",
                     fit, num(tr.get("seconds"), 0) if tr else "n/a", num(m["ms_per_frame_median"], 1)])
    out.append("### Camera, power fit, training time\n")
    out.append(md_table(["model", "camera", "focal px (used vs true)", "power fit", "training s", "ms/frame (median)"],
                        rows))
    # targets
    da, db = a["detection"], b["detection"]
    ea, eb_ = a["methods"]["learned"], b["methods"]["learned"]
    ra, rb = a["power_over_learned_median"], b["power_over_learned_median"]
    det_rate = min(da["detect_rate"] or 0.0, db["detect_rate"] or 0.0)
    fa = max(da["false_alarms"], db["false_alarms"])
    rows = [
        ["detection rate", f">= {pct(T['detect_rate_min'], 0)}", f"(a) {pct(da['detect_rate'])}, (b) {pct(db['detect_rate'])}",
         _ok(det_rate >= T["detect_rate_min"])],
        ["false alarms in absent scenes",
         f"0 in {res['n_absent']} scenes" + ("" if res["n_absent"] >= 200 else " (issue: 200)"),
         f"(a) {da['false_alarms']}, (b) {db['false_alarms']}",
         _ok(fa <= T["false_alarms_max"])],
        ["(a) median rel. error", f"<= {pct(T['hfov_median_max'], 0)}", pct(ea["median"], 2),
         _ok(ea["median"] is not None and ea["median"] <= T["hfov_median_max"])],
        ["(a) p90 rel. error", f"<= {pct(T['hfov_p90_max'], 0)}", pct(ea["p90"], 2),
         _ok(ea["p90"] is not None and ea["p90"] <= T["hfov_p90_max"])],
        ["(b) median rel. error", f"<= {pct(T['captured_median_max'], 0)}", pct(eb_["median"], 2),
         _ok(eb_["median"] is not None and eb_["median"] <= T["captured_median_max"])],
        ["power fit median / learned median", f">= {T['power_over_learned_median_min']:.0f}x",
         f"(a) {num(ra, 1)}x, (b) {num(rb, 1)}x",
         _ok(ra is not None and rb is not None and min(ra, rb) >= T["power_over_learned_median_min"])],
    ]
    out.append("\n### Issue 2 targets\n")
    out.append(md_table(["what", "target", "measured", ""], rows))
    h = res["host"]
    out.append(f"\nHost: {h['cpu']} ({h['cpu_count']} CPUs, shared), load average at the start {h['loadavg_1_5_15']}; "
               f"{h['date']}; total {res['seconds']:.0f} s.")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work-dir", default="/tmp/markerdepth_heldout", help="scenes and trained models go here")
    ap.add_argument("--model-hfov", help="reuse this model (a), trained with hfov 62")
    ap.add_argument("--model-captured", help="reuse this model (b), trained from the captures without hfov")
    ap.add_argument("--n-test", type=int, default=300, help="held-out scenes with the marker (default 300)")
    ap.add_argument("--n-absent", type=int, default=200, help="held-out scenes without it (default 200)")
    ap.add_argument("--n-captures", type=int, default=40, help="face-on captures (default 40)")
    ap.add_argument("--seed", type=int, default=0, help="training seed; offset of the scene seeds (default 0)")
    ap.add_argument("--no-reference", action="store_true", help="skip the classical reference detector")
    ap.add_argument("--json", help="also write the numbers as JSON here")
    args = ap.parse_args(argv)
    if args.n_test < 1 or args.n_absent < 0 or args.n_captures < 3:
        ap.error("--n-test >= 1, --n-absent >= 0 and --n-captures >= 3 are needed")
    from markerdepth.formats.labels import read_labels

    t0 = time.perf_counter()
    host = host_info()
    work = Path(args.work_dir)
    notes = []
    test_l = ensure_dataset(work / "test", heldout_config(), args.n_test, SEED_TEST + args.seed)
    absent_l = (ensure_dataset(work / "absent", heldout_config(absent_fraction=1.0), args.n_absent,
                               SEED_ABSENT + args.seed) if args.n_absent else None)
    cap_l = ensure_dataset(work / "captures", captures_config(), args.n_captures, SEED_CAPTURES + args.seed)
    models = {}
    for kind, given, sub in (("hfov", args.model_hfov, "model_hfov62"), ("captured", args.model_captured, "model_captured")):
        if given:
            models[kind] = Path(given)
            notes.append(f"model ({'a' if kind == 'hfov' else 'b'}) reused: {given}")
        else:
            t1 = time.perf_counter()
            models[kind] = train_model(kind, work / sub, cap_l, args.seed)
            notes.append(f"model ({'a' if kind == 'hfov' else 'b'}) trained here in {time.perf_counter() - t1:.0f} s "
                         f"-> {models[kind]}")
    test_recs = read_labels(test_l)
    absent_recs = read_labels(absent_l, require_range=False) if absent_l else []
    cap_recs = read_labels(cap_l)
    res = {"benchmark": "heldout_check", "n_test": len(test_recs), "n_absent": len(absent_recs),
           "n_captures": len(cap_recs), "seeds": {"test": SEED_TEST + args.seed, "absent": SEED_ABSENT + args.seed,
                                                  "captures": SEED_CAPTURES + args.seed, "train": args.seed},
           "scene_config": json.loads(json.dumps(asdict(heldout_config()))), "targets": TARGETS, "notes": notes,
           "models": {"hfov": evaluate_model("a", models["hfov"], HFOV_DEG, test_recs, absent_recs, cap_recs),
                      "captured": evaluate_model("b", models["captured"], None, test_recs, absent_recs, cap_recs)},
           "host": host}
    if not args.no_reference:
        from markerdepth.runtime.ranger import Ranger

        tpl = Ranger(models["hfov"]).detector.template
        res["reference"] = evaluate_reference(test_recs, absent_recs, tpl)
    res["seconds"] = time.perf_counter() - t0
    print(render_markdown(res))
    if args.json:
        write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
