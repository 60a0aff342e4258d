"""Issue 4's sub-pixel refinement: ``markerdepth.detect.refine.QuadRefiner`` beside the classical
detector's ECC refinement (``TemplateDetector._refine``), on ONE core.

Scenes: the held-out setting (``_common.heldout_config()``, the bundled default marker, 0.40 x
0.30 m), rendered with ``SceneRenderer(...).render_index(i)`` from this script's own seeds:

* **damaged**: the held-out setting as is (clutter, occluders, blur, motion blur, noise, JPEG);
* **motion blur**: the same with ``motion_blur_prob=1.0`` (streaks of 2-9 px);
* **clean**: no blur, motion blur, occluders, noise or illumination gradient, JPEG 95 (bias);
* **absent**: no marker; random quads (shortest side 20-300 px, up to 35 % foreshortening,
  roll +-20 deg) give the correlation score of a wrong region (the false-alarm threshold).

Every refiner starts from the same initial corners: the true corners, each moved 3 px in a
random direction, the quad scaled about its centroid by 1 +- 0.03 (seeded). Reported per set and
refiner: median / p90 of the corner RMS error against the true corners (a refused refinement
counts with its initial corners), "converged" (RMS < 1 px), refused, the mean signed radial error
(along centroid -> true corner; negative = the quad shrinks), and time per call: median, p99,
``cv2.setNumThreads(1)`` and 1 BLAS thread, the refiners timed alternately frame by frame (compare
the ratio: the machine is shared). Refiners: ``ecc-old``: ``TemplateDetector(template_gray)._refine``
(OpenCV ``findTransformECC``, homography, template <= 160 px); ``refine-bgr``: ``QuadRefiner``
with the BGR template (colour-cast invariant appearance model); ``refine-grey``: with the grey one.

    python benchmarks/bench_refine.py [--n 200] [--json out.json]     # about 1-2 minutes
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # before NumPy / OpenCV start their pools

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (
    default_marker,
    heldout_config,
    host_info,
    md_table,
    num,
    pct,
    write_json,
)

SEED_REFINE = 8_600_001  # scene seeds of this benchmark (disjoint from the others in _common)
CLEAN = {"blur_prob": 0.0, "motion_blur_prob": 0.0, "occlusion_prob": 0.0, "noise_sigma": (0.0, 0.0),
         "jpeg_quality": (95, 95), "max_illumination": 0.0, "max_vignette": 0.0}


def perturb(corners: np.ndarray, rng: np.random.Generator, px: float = 3.0, scale: float = 0.03) -> np.ndarray:
    """``corners (4, 2)`` scaled about the centroid by ``1 +- scale``, each moved ``px`` in a random direction."""
    ang = rng.uniform(0.0, 2.0 * np.pi, 4)
    m = corners.mean(0)
    return m + (corners - m) * (1.0 + scale * rng.choice([-1.0, 1.0])) + px * np.stack([np.cos(ang), np.sin(ang)], 1)


def corner_errors(est: np.ndarray, true: np.ndarray) -> tuple[float, float]:
    """``(RMS corner distance, mean signed radial error)`` of ``est (4, 2)`` against ``true (4, 2)``."""
    e = est - true
    u = true - true.mean(0)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return float(np.sqrt((e ** 2).sum(1).mean())), float((e * u).sum(1).mean())


def random_quad(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A plausible marker-like quad inside the frame: 4:3, shortest side 20-300 px, corners
    jittered by up to 12 % of the side (perspective), roll +-20 deg; TL TR BR BL ``(4, 2)``."""
    from markerdepth.detect.refine import quad_problem

    while True:
        side = float(np.exp(rng.uniform(np.log(20.0), np.log(300.0))))
        base = np.array([[-2.0, -1.5], [2.0, -1.5], [2.0, 1.5], [-2.0, 1.5]]) * side / 3.0
        base += rng.uniform(-0.12, 0.12, (4, 2)) * side
        a = np.radians(rng.uniform(-20, 20))
        base = base @ np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
        lo, hi = -base.min(0) + 3, np.array([width, height]) - base.max(0) - 4
        if np.all(hi > lo) and not quad_problem(base, 15.0):
            return base + rng.uniform(lo, hi)


def render(template_bgr, spec, cfg, seed: int, n: int) -> list[tuple[np.ndarray, dict]]:
    from markerdepth.data_gen.render import SceneRenderer

    ren = SceneRenderer(template_bgr, spec.width_m, spec.height_m, cfg, seed)
    out = []
    for i in range(n):
        img, lab = ren.render_index(i)
        out.append((cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), lab))
    return out


def make_refiners(template_bgr) -> dict:
    """``{name: f(gray, corners) -> (corners or None, score or None)}``."""
    from markerdepth.detect.classical import TemplateDetector
    from markerdepth.detect.refine import QuadRefiner, RefineConfig

    gray_t = cv2.cvtColor(template_bgr, cv2.COLOR_BGR2GRAY)
    det = TemplateDetector(gray_t)
    start_far = RefineConfig.coarse_start()  # from perturbed true corners, up to 12 px off
    q_bgr, q_grey = QuadRefiner(template_bgr, start_far), QuadRefiner(gray_t, start_far)

    def old(gray, c):
        H = cv2.getPerspectiveTransform(det.outline.astype(np.float32), c.astype(np.float32))
        return det.refine_ecc(gray, H, c)

    def new(q):
        def f(gray, c):
            r = q.refine(gray, c)
            return (r.corners if r.ok else None), r.ecc
        return f

    return {"ecc-old": old, "refine-bgr": new(q_bgr), "refine-grey": new(q_grey)}


def run_set(refiners: dict, scenes, seed: int) -> dict:
    """Per refiner: arrays of RMS error, radial error, refused flag, ms, score (per scene)."""
    rng = np.random.default_rng(seed)
    names = list(refiners)
    res = {k: {"rms": [], "rad": [], "refused": [], "ms": [], "score": []} for k in names}
    init = []
    for i, (gray, lab) in enumerate(scenes):
        true = np.asarray(lab["corners_px"], np.float64)
        c0 = perturb(true, rng)
        init.append(corner_errors(c0, true)[0])
        for k in names[i % len(names):] + names[:i % len(names)]:  # rotate the order every frame
            t = time.perf_counter()
            corners, score = refiners[k](gray, c0)
            res[k]["ms"].append((time.perf_counter() - t) * 1000.0)
            e = corner_errors(c0 if corners is None else corners, true)
            res[k]["rms"].append(e[0])
            res[k]["rad"].append(e[1] if corners is not None else np.nan)
            res[k]["refused"].append(corners is None)
            res[k]["score"].append(np.nan if score is None else float(score))
    out = {k: {m: np.asarray(v, np.float64) for m, v in d.items()} for k, d in res.items()}
    out["_init"] = np.asarray(init)
    return out


def run_absent(refiners: dict, scenes, seed: int) -> dict:
    """Per refiner: the scores ``(n,)`` of the random quads whose refinement was accepted (NaN
    where it was refused: no detection there whatever the score)."""
    rng = np.random.default_rng(seed)
    scores = {k: [] for k in refiners}
    for gray, _ in scenes:
        q = random_quad(rng, gray.shape[1], gray.shape[0])
        for k, f in refiners.items():
            c, s = f(gray, q)
            scores[k].append(np.nan if s is None or c is None else float(s))
    return {k: np.asarray(v) for k, v in scores.items()}


def summarise(r: dict) -> dict:
    rms, rad = r["rms"], r["rad"]
    return {"n": int(rms.size), "median_rms": float(np.median(rms)), "p90_rms": float(np.percentile(rms, 90)),
            "converged": float(np.mean(rms < 1.0)), "refused": int(r["refused"].sum()),
            "radial_bias": float(np.nanmean(rad)) if np.isfinite(rad).any() else None,
            "median_ms": float(np.median(r["ms"])), "p99_ms": float(np.percentile(r["ms"], 99))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=200, help="damaged scenes (default 200)")
    ap.add_argument("--n-motion", type=int, default=100, help="motion-blur scenes (default 100)")
    ap.add_argument("--n-clean", type=int, default=100, help="clean scenes (default 100)")
    ap.add_argument("--n-absent", type=int, default=200, help="absent scenes, one random quad each (default 200)")
    ap.add_argument("--warmup", type=int, default=10, help="untimed scenes first (caches; default 10)")
    ap.add_argument("--seed", type=int, default=0, help="offset added to every scene seed (default 0)")
    ap.add_argument("--json", help="also write the numbers as JSON here")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    tpl, spec = default_marker()
    s0 = SEED_REFINE + args.seed
    sets = {"damaged": (heldout_config(), s0, args.n),
            "motion blur": (heldout_config(motion_blur_prob=1.0), s0 + 1, args.n_motion),
            "clean": (heldout_config(**CLEAN), s0 + 2, args.n_clean)}
    refiners = make_refiners(tpl)
    t0 = time.time()
    if args.warmup > 0:
        run_set(refiners, render(tpl, spec, heldout_config(), s0 + 9, args.warmup), s0 + 19)
    results, rows, js = {}, [], {"host": host_info(), "args": vars(args), "sets": {}}
    for name, (cfg, seed, n) in sets.items():
        if n <= 0:
            continue
        r = run_set(refiners, render(tpl, spec, cfg, seed, n), seed + 10)
        results[name] = r
        js["sets"][name] = {"initial_median_rms": float(np.median(r["_init"]))}
        for k in refiners:
            s = summarise(r[k])
            js["sets"][name][k] = s
            rows.append([name, f"`{k}`", s["n"], num(float(np.median(r["_init"]))), num(s["median_rms"], 3),
                         num(s["p90_rms"], 3), pct(s["converged"]), s["refused"],
                         "n/a" if s["radial_bias"] is None else f"{s['radial_bias']:+.3f}",
                         num(s["median_ms"]), num(s["p99_ms"])])
    print("#### Corner refinement from perturbed corners (3 px per corner + 3 % scale)\n")
    print(md_table(["set", "refiner", "n", "initial median RMS px", "median RMS px", "p90 RMS px", "converged (<1 px)",
                    "refused", "radial bias px", "median ms", "p99 ms"], rows))
    if args.n_absent > 0:
        ab = run_absent(refiners, render(tpl, spec, heldout_config(absent_fraction=1.0), s0 + 3, args.n_absent), s0 + 13)
        print("\n#### Correlation score: true marker (refined from the perturbed corners) vs random quads on "
              f"scenes without it whose refinement was accepted (n={args.n_absent})\n")
        srows = []
        for k in refiners:
            a = ab[k][np.isfinite(ab[k])]
            ap_ = float(np.max(a)) if a.size else float("nan")
            p99 = float(np.percentile(a, 99)) if a.size else float("nan")
            true_all = np.concatenate([results[s][k]["score"] for s in results])
            ok_all = ~np.concatenate([results[s][k]["refused"] for s in results]).astype(bool)
            t_ok = true_all[ok_all & np.isfinite(true_all)]
            d = results.get("damaged")
            td = d[k]["score"][~d[k]["refused"].astype(bool)] if d is not None else np.array([])
            td = td[np.isfinite(td)]
            srows.append([f"`{k}`", f"{a.size}/{ab[k].size}", num(float(np.median(a)) if a.size else None, 3),
                          num(p99, 3), num(ap_, 3),
                          num(float(np.percentile(td, 1)) if td.size else None, 3),
                          num(float(np.percentile(td, 5)) if td.size else None, 3),
                          pct(float(np.mean(t_ok > ap_))) if t_ok.size else "n/a"])
            js.setdefault("absent", {})[k] = {"n_scored": int(a.size), "median": float(np.median(a)) if a.size else None,
                                              "p99": p99, "max": ap_,
                                              "true_damaged_p1": float(np.percentile(td, 1)) if td.size else None,
                                              "true_above_absent_max": float(np.mean(t_ok > ap_)) if t_ok.size else None}
        print(md_table(["refiner", "absent accepted", "absent median", "absent p99", "absent max",
                        "true (damaged) p1", "true (damaged) p5", "true (all sets) above absent max"], srows))
    print(f"\n{time.time() - t0:.0f} s; host load {host_info()['loadavg_1_5_15']}")
    if args.json:
        write_json(args.json, js)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
