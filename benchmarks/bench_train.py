"""Time of a default training run (issue 2: at most 10 minutes on 2 cores), from the
``report.json`` a training run writes (its ``seconds``: render + detect, fit, validation,
export and verification, end to end).

    python benchmarks/bench_train.py --run RUN_DIR [--run RUN_DIR ...]   # runs already made
    python benchmarks/bench_train.py --train OUT_DIR [--seed S]          # train one now (hfov 62)

Prints one Markdown row per run: seconds, scenes, detections, validation errors.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import HFOV_DEG, default_marker, host_info, md_table, pct, stderr_progress, write_json  # noqa: E402

TARGET_S = 600.0


def read_run(run_dir: Path) -> dict:
    """The timing-relevant part of ``run_dir/report.json``; raises ``SystemExit`` if absent."""
    p = Path(run_dir) / "report.json"
    if not p.is_file():
        raise SystemExit(f"{p}: no training report here")
    r = json.loads(p.read_text(encoding="utf-8"))
    return {"run": str(run_dir), "seconds": r["seconds"], "camera": r["camera"]["mode"],
            "workers": r.get("host", {}).get("workers"), "data": r["data"],
            "val_learned": r["validation"]["learned"], "val_power_fit": r["validation"].get("power_fit")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", action="append", default=[], help="a training run folder with report.json")
    ap.add_argument("--train", help="train the default marker now (default TrainOptions, hfov 62) into this folder")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write the numbers as JSON here")
    args = ap.parse_args(argv)
    runs = [Path(r) for r in args.run]
    if args.train:
        from markerdepth.training.pipeline import TrainOptions, run_training

        template, marker = default_marker()
        run_training(TrainOptions(template_bgr=template, marker=marker, out_dir=Path(args.train), hfov_deg=HFOV_DEG,
                                  seed=args.seed), progress_factory=stderr_progress)
        runs.append(Path(args.train))
    if not runs:
        ap.error("give --run RUN_DIR or --train OUT_DIR")
    rows, out = [], []
    for run in runs:
        r = read_run(run)
        out.append(r)
        d = r["data"]
        pf = r["val_power_fit"] or {}
        rows.append([r["run"], r["camera"], r["workers"], f"{r['seconds']:.0f}",
                     "met" if r["seconds"] <= TARGET_S else "**MISSED**",
                     f"{d['train_detected']}/{d['train_scenes']}", f"{d['val_detected']}/{d['val_scenes']}",
                     pct(r["val_learned"]["median_rel_err"], 2), pct(r["val_learned"]["p90_rel_err"], 2),
                     pct(pf.get("median_rel_err"), 2)])
    h = host_info()
    print("## bench_train: default training time (from report.json)\n")
    print(md_table(["run", "camera", "workers", "seconds", "<= 600 s", "train detected", "val detected",
                    "val median", "val p90", "val power fit median"], rows))
    print(f"\nHost: {h['cpu']} ({h['cpu_count']} CPUs, shared), load average now {h['loadavg_1_5_15']}; {h['date']}.")
    if args.json:
        write_json(args.json, {"benchmark": "bench_train", "target_s": TARGET_S, "runs": out, "host": h})
    return 0


if __name__ == "__main__":
    sys.exit(main())
