"""Issue 5 must-show, end to end: the camera's position from four markers on the walls of a
room. Four different pictures hang on two walls (heights 1.0-2.1 m); views from cameras
inside the room are rendered (``data_gen.sequences.room_view``), each marker is ranged by its
own model, ``markerdepth.apps.locate`` gives the position. Reports the median error over the views
as a share of the mean range, beside the ranges-only variant.

    python benchmarks/locate_room.py [--views 30] [--models DIR]

Without --models, physics-start models (the untrained regressor, torch needed) are exported
for the four pictures; with --models DIR, DIR/<name>.onnx are used (names below).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]


def templates() -> dict:
    """Four different pictures: the bundled landscape and three more from its generator with
    other seeds (colour maps or rotations of one picture would fool the rotation-invariant
    detector into finding one marker's model on another)."""
    from markerdepth.data_gen.default_marker import make_default_marker

    tpl = cv2.imread(str(REPO / "src/markerdepth/assets/default_marker.png"), cv2.IMREAD_COLOR)
    return {"landscape": tpl, "jet": make_default_marker(seed=7), "ocean": make_default_marker(seed=11),
            "hot": make_default_marker(seed=23)}


ROOM = {"markers": [  # a 3.5 x 3 m room; two walls seen from near the opposite corner
    {"name": "landscape", "position_m": [3.5, 1.9, 1.7], "normal": [-1, 0, 0]},
    {"name": "jet", "position_m": [3.5, 1.0, 1.0], "normal": [-1, 0, 0]},
    {"name": "ocean", "position_m": [3.2, 3.0, 2.0], "normal": [0, -1, 0]},
    {"name": "hot", "position_m": [2.9, 3.0, 1.3], "normal": [0, -1, 0]}],
    "bounds_m": {"min": [0, 0, 0], "max": [3.5, 3.0, 2.6]}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=30)
    ap.add_argument("--models")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="/tmp/markerdepth_bench_room")
    args = ap.parse_args()

    from markerdepth import Ranger
    from markerdepth.geometry.camera import intrinsics_from_hfov
    from markerdepth.data_gen.render import SceneConfig, SceneRenderer
    from markerdepth.data_gen.sequences import WallMarker, camera_in_room, room_view
    from markerdepth.errors import InputError
    from markerdepth.apps.locate import locate_camera, observation_from_result, parse_room_map

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tpls = templates()
    mdir = Path(args.models) if args.models else out / "models"
    if not args.models:
        from markerdepth.export.onnx_export import export_physics_model

        mdir.mkdir(exist_ok=True)
        for k, v in tpls.items():
            export_physics_model(v, k, 0.4, 0.3, mdir / f"{k}.onnx")
    rangers = {k: Ranger(mdir / f"{k}.onnx", hfov_deg=62.0) for k in tpls}
    cfg = SceneConfig(image_size=(640, 480), distractors=(1, 3), occlusion_prob=0.0, frame_prob=0.3)
    rens = {k: SceneRenderer(v, 0.4, 0.3, cfg, seed=i) for i, (k, v) in enumerate(tpls.items())}
    room = parse_room_map(ROOM)
    marks = [WallMarker(m.name, m.position, m.rotation, 0.4, 0.3) for m in room.markers]
    intr = intrinsics_from_hfov(62.0, 640, 480)
    rng = np.random.default_rng(args.seed)
    rows = []
    t0 = time.perf_counter()
    tries = 0
    while len(rows) < args.views:
        tries += 1
        if tries > 50 * args.views:
            raise SystemExit("no camera sees all four markers: check ROOM")
        cam = rng.uniform([0.7, 0.6, 0.8], [1.3, 1.2, 1.6])
        aim = np.mean([m["position_m"] for m in ROOM["markers"]], axis=0)
        yaw = np.degrees(np.arctan2(aim[1] - cam[1], aim[0] - cam[0])) + rng.uniform(-4, 4)
        try:
            img, labels = room_view(rens, marks, cam, camera_in_room(cam, yaw, rng.uniform(0, 8)), intr, rng)
        except InputError:
            continue
        if len(labels) < 4:
            continue
        obs = [observation_from_result(k, r.range(img, name=k)) for k, r in rangers.items()]
        row = {"camera": cam.tolist(), "found": sum(o is not None for o in obs),
               "mean_range_m": float(np.mean([lab["range_m"] for lab in labels.values()]))}
        for bearings in (True, False):
            key = "bearings" if bearings else "ranges_only"
            try:
                res = locate_camera(room, obs, use_bearings=bearings)
                row[key] = {"error_m": float(np.linalg.norm(res.position - cam)), "method": res.method,
                            "rejected": res.markers_rejected, "sigma_m": res.sigma.tolist()}
            except InputError as e:
                row[key] = {"error_m": None, "why": str(e)}
        rows.append(row)
        if len(rows) == 1:
            cv2.imwrite(str(out / "view_0.jpg"), img)
    res = {"views": len(rows), "tries": tries, "seconds": round(time.perf_counter() - t0, 1), "models": str(mdir)}
    for key in ("bearings", "ranges_only"):
        rel = [r[key]["error_m"] / r["mean_range_m"] for r in rows if r[key]["error_m"] is not None]
        rel4 = [r[key]["error_m"] / r["mean_range_m"] for r in rows if r[key]["error_m"] is not None and r["found"] == 4]
        res[key] = {"solved": len(rel), "median_error_over_mean_range": float(np.median(rel)) if rel else None,
                    "p90": float(np.percentile(rel, 90)) if rel else None,
                    "views_with_all_four_found": len(rel4),
                    "median_error_over_mean_range_all_four": float(np.median(rel4)) if rel4 else None,
                    "median_error_m": float(np.median([r[key]["error_m"] for r in rows if r[key]["error_m"] is not None])) if rel else None}
    res["mean_range_m"] = float(np.mean([r["mean_range_m"] for r in rows]))
    res["markers_found_per_view"] = float(np.mean([r["found"] for r in rows]))
    print(json.dumps(res, indent=2))
    (out / "result.json").write_text(json.dumps({"summary": res, "rows": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
