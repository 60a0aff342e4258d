"""Issue 13: the model file in onnxruntime-node and onnxruntime-web (wasm) against Python ONNX
Runtime, on the feeds of real ``Ranger.range`` calls over held-out frames.

Every call the runtime made (proposer, patch network, range model) is recorded, replayed in
each JS runtime through ``tests/node/run_model.js``, and compared output by output: the
largest absolute difference over the output's scale (its largest absolute value), per part,
and the median time per call of each runtime (Python ORT timed in this process on the same
feeds; one thread everywhere). The JS packages come from ``tests/node`` (``npm ci``).

    python benchmarks/bench_js_runtimes.py --model run/marker.onnx --frames /tmp/frames --n 20
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path


sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import node_ort  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--frames", required=True, help="folder of frames (bench_runtime_env.py frames)")
    ap.add_argument("--n", type=int, default=20, help="frames to range (default 20)")
    ap.add_argument("--hfov", type=float, default=62.0)
    ap.add_argument("--json")
    args = ap.parse_args()

    import cv2

    from markerdepth.runtime.ranger import Ranger

    r = Ranger(args.model, hfov_deg=args.hfov, threads=1)
    rec = node_ort.Recorder(r.session)
    r.session = rec
    found = sum(bool(r.range(cv2.imread(str(p), cv2.IMREAD_COLOR))["found"])
                for p in sorted(Path(args.frames).glob("*.png"))[: args.n])
    calls = rec.calls
    sess = rec._session
    py, py_ms = [], []
    for names, feed in calls:
        t = time.perf_counter()
        py.append(sess.run(names, feed))
        py_ms.append((time.perf_counter() - t) * 1000)
    io = r.metadata["io"]
    part_of = {v: k for k, v in io.get("parts", {"range": -1}).items()}

    def part(feed):
        return part_of[int(feed[io["part_input"]])] if io.get("part_input") else "range"

    rows, out = [], {"model": args.model, "frames": args.n, "found": found, "calls": len(calls), "runtimes": {}}
    for backend in ("node", "web"):
        with tempfile.TemporaryDirectory() as d:
            js = node_ort.run_js(Path(args.model), calls, Path(d), backend)
        if sorted(js["inputs"]) != sorted(io["inputs"]):
            raise SystemExit(f"{backend}: the session lists inputs {js['inputs']}, the metadata {sorted(io['inputs'])}")
        by_part: dict[str, dict] = {}
        for (name, i, diff, scale) in node_ort.compare(calls, py, js["runs"]):
            p = part(calls[i][1])
            e = by_part.setdefault(p, {"worst_rel": 0.0, "worst_output": "", "worst_abs": 0.0, "ms": [], "py_ms": []})
            if diff / scale > e["worst_rel"]:
                e.update(worst_rel=diff / scale, worst_output=name, worst_abs=diff)
        for i, (_, feed) in enumerate(calls):
            e = by_part[part(feed)]
            e["ms"].append(js["ms"][i])
            e["py_ms"].append(py_ms[i])
        for p, e in sorted(by_part.items()):
            rows.append([backend, p, len(e["ms"]), f"{e['worst_rel']:.2g}",
                         f"{e['worst_output']} ({e['worst_abs']:.2g})" if e["worst_output"] else "-",
                         f"{statistics.median(e['ms']):.2f}",
                         f"{statistics.median(e['py_ms']):.2f}"])
        out["runtimes"][backend] = {p: {"calls": len(e["ms"]), "max_abs_diff_over_scale": e["worst_rel"],
                                        "worst_output": e["worst_output"], "worst_abs_diff": e["worst_abs"],
                                        "median_ms": statistics.median(e["ms"]),
                                        "python_median_ms": statistics.median(e["py_ms"])} for p, e in by_part.items()}
    print(f"{args.model}: {args.n} frames, marker found in {found}, {len(calls)} recorded calls\n")
    print("| runtime | part | calls | max abs diff / output scale | worst output (abs diff) | median ms (JS) | "
          "median ms (Python ORT) |")
    print("|---|---|---|---|---|---|---|")
    for row in rows:
        print("| " + " | ".join(str(v) for v in row) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
