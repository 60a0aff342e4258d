"""Issue 15's "the refiner's iterations moved into the ONNX graph": would ONNX Runtime do one
Gauss-Newton iteration's per-pixel work faster than NumPy + OpenCV do it today?

The work timed is what ``QuadRefiner._stage`` does per iteration for every sampled template pixel,
at the refiner's sizes (600 pixels: the gated stages; 2000: the polish; 17 or 23 unknowns: 8 warp
parameters and the appearance): the template points mapped by the homography and the frame sampled
there (bilinear, border replicated), the warp Jacobian from the appearance's gradient basis, Tukey
weights from the residuals' median, and the weighted normal equations ``J^T W J``, ``J^T W r``.

* **NumPy + OpenCV**: the refiner's own calls (``cv2.perspectiveTransform``, ``cv2.remap``,
  ``np.partition`` for the median, float32 products).
* **ONNX Runtime**: the same computation as one graph run by one ``InferenceSession.run`` call
  (``MatMul``, ``GridSample`` bilinear with ``align_corners``, ``TopK`` for the median, elementwise
  ops, ``M`` and ``rhs`` from one ``MatMul``), one thread, the runtime's session settings. Both
  give the same ``M`` to float32 rounding (checked before timing).
* **ONNX Runtime, an empty graph** (one ``Identity``): the fixed cost of a ``run`` call.

Alternated in one process, one thread; each figure is the best of 5 repeats of ``--calls`` calls.
The solve of the small normal equations and the warp update are not included (NumPy either way).

    python benchmarks/bench_gn_iteration.py [--calls 2000] [--json OUT]
"""
from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # one thread for both sides: before NumPy / OpenCV / ONNX Runtime start their pools

import argparse  # noqa: E402
import sys  # noqa: E402
import timeit  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import host_info, md_table, num, write_json  # noqa: E402

cv2.setNumThreads(1)

FRAME = 160  # the stage image's side (px): the refiner's working frame is at most about this size
TUKEY = 4.0 * 1.4826  # Tukey threshold in robust standard deviations (1.4826 x the median)


def _graph(m: int, k: int):
    """The ONNX model of one iteration's per-pixel work for ``m`` pixels, ``k`` appearance columns."""
    from onnx import TensorProto as T
    from onnx import helper as h

    f = T.FLOAT
    shapes = {"img": [1, 1, FRAME, FRAME], "Hm": [3, 3], "pts": [m, 3], "Kx": [m, k - 3], "Ky": [m, k - 3],
              "X1": [m, 8], "X2": [m, 8], "B": [m, k], "coef": [k - 3, 1], "gscale": [2], "goff": [2]}
    nodes = [
        h.make_node("Transpose", ["Hm"], ["Ht"], perm=[1, 0]),
        h.make_node("MatMul", ["pts", "Ht"], ["ph"]),
        h.make_node("Split", ["ph"], ["px", "py", "pz"], axis=1, num_outputs=3),
        h.make_node("Div", ["px", "pz"], ["x"]), h.make_node("Div", ["py", "pz"], ["y"]),
        h.make_node("Concat", ["x", "y"], ["xy"], axis=1),
        h.make_node("Mul", ["xy", "gscale"], ["g0"]), h.make_node("Add", ["g0", "goff"], ["g1"]),
        h.make_node("Unsqueeze", ["g1", "ax01"], ["grid"]),
        h.make_node("GridSample", ["img", "grid"], ["samp"], align_corners=1, mode="bilinear", padding_mode="border"),
        h.make_node("Reshape", ["samp", "col"], ["Iw"]),
        h.make_node("MatMul", ["Kx", "coef"], ["gx"]), h.make_node("MatMul", ["Ky", "coef"], ["gy"]),
        h.make_node("Mul", ["gx", "X1"], ["a1"]), h.make_node("Mul", ["gy", "X2"], ["a2"]),
        h.make_node("Add", ["a1", "a2"], ["J8"]), h.make_node("Concat", ["J8", "B"], ["J"], axis=1),
        h.make_node("Abs", ["Iw"], ["ae"]), h.make_node("Reshape", ["ae", "row"], ["ae_r"]),
        h.make_node("TopK", ["ae_r", "half"], ["low", "low_i"], largest=0),  # the m // 2 + 1 smallest
        h.make_node("ReduceMax", ["low"], ["med"], keepdims=0),  # their largest: the (upper) median
        h.make_node("Mul", ["med", "tukey"], ["c"]), h.make_node("Add", ["c", "tiny"], ["c1"]),
        h.make_node("Div", ["ae", "c1"], ["r"]), h.make_node("Min", ["r", "one"], ["rc"]),
        h.make_node("Mul", ["rc", "rc"], ["r2"]), h.make_node("Sub", ["one", "r2"], ["t"]),
        h.make_node("Mul", ["t", "t"], ["w"]), h.make_node("Mul", ["J", "w"], ["JW"]),
        h.make_node("Transpose", ["JW"], ["JWt"], perm=[1, 0]),
        h.make_node("Concat", ["J", "Iw"], ["JI"], axis=1),
        h.make_node("MatMul", ["JWt", "JI"], ["Mr"]),  # (8 + k, 9 + k): J^T W J and J^T W r together
    ]
    inits = [h.make_tensor("ax01", T.INT64, [2], [0, 1]), h.make_tensor("col", T.INT64, [2], [m, 1]),
             h.make_tensor("row", T.INT64, [2], [1, m]), h.make_tensor("half", T.INT64, [1], [m // 2 + 1]),
             h.make_tensor("one", f, [1], [1.0]), h.make_tensor("tukey", f, [1], [TUKEY]),
             h.make_tensor("tiny", f, [1], [1e-6])]
    return _model(h.make_graph(nodes, "gn_iteration", [h.make_tensor_value_info(n, f, s) for n, s in shapes.items()],
                               [h.make_tensor_value_info("Mr", f, [8 + k, 9 + k])], inits))


def _identity():
    from onnx import TensorProto as T
    from onnx import helper as h

    x, y = (h.make_tensor_value_info(n, T.FLOAT, [1]) for n in ("x", "y"))
    return _model(h.make_graph([h.make_node("Identity", ["x"], ["y"])], "empty", [x], [y]))


def _model(graph):
    """``graph`` as a checked opset-18 model (IR 8: ONNX Runtime 1.17, the runtime's floor, reads it)."""
    import onnx
    from onnx import helper as h

    model = h.make_model(graph, opset_imports=[h.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def _session(model):
    import onnxruntime as ort

    so = ort.SessionOptions()  # the runtime's settings (markerdepth.runtime.model_file)
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])


def case(m: int, k: int, calls: int, seed: int = 0) -> dict:
    """Both ways of one iteration for ``m`` pixels and ``k`` appearance columns: times (us) and agreement."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random((FRAME, FRAME), np.float32), (0, 0), 2.0)
    img[rng.random(img.shape) < 0.05] = 5.0  # outliers beyond the Tukey threshold: the clamp is exercised too
    pts = np.concatenate([rng.random((m, 2)) * 100 + 20, np.ones((m, 1))], 1).astype(np.float32)
    Hm = np.array([[1.02, 0.03, 4.0], [-0.02, 0.98, 6.0], [1e-4, -2e-4, 1.0]])
    feed = {"img": img[None, None], "Hm": Hm.astype(np.float32), "pts": pts,
            "Kx": rng.normal(size=(m, k - 3)).astype(np.float32), "Ky": rng.normal(size=(m, k - 3)).astype(np.float32),
            "X1": rng.normal(size=(m, 8)).astype(np.float32), "X2": rng.normal(size=(m, 8)).astype(np.float32),
            "B": rng.normal(size=(m, k)).astype(np.float32), "coef": rng.normal(size=(k - 3, 1)).astype(np.float32),
            "gscale": np.full(2, 2.0 / (FRAME - 1), np.float32), "goff": np.full(2, -1.0, np.float32)}
    pts2 = np.ascontiguousarray(pts[:, None, :2])
    coef = feed["coef"][:, 0]

    def numpy_iter():
        p = cv2.perspectiveTransform(pts2, Hm)
        Iw = cv2.remap(img, p, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel()
        gx, gy = feed["Kx"] @ coef, feed["Ky"] @ coef
        J = np.empty((m, 8 + k), np.float32)
        J[:, 8:] = feed["B"]
        np.multiply(gx[:, None], feed["X1"], out=J[:, :8])
        J[:, :8] += gy[:, None] * feed["X2"]
        ae = np.abs(Iw)
        scale = float(np.partition(ae, m // 2)[m // 2]) * TUKEY + 1e-6
        r = np.minimum(ae * np.float32(1.0 / scale), 1.0)
        Jw = J * ((1.0 - r * r) ** 2)[:, None]
        return (Jw.T @ J).astype(np.float64), (Jw.T @ Iw).astype(np.float64), r

    graph = _graph(m, k)
    sess, empty = _session(graph), _session(_identity())
    M_np, rhs_np, r_np = numpy_iter()
    Mr = sess.run(None, feed)[0].astype(np.float64)
    ref = float(np.abs(M_np).max())
    agree = max(float(np.abs(Mr[:, :-1] - M_np).max()), float(np.abs(Mr[:, -1] - rhs_np).max())) / ref
    x1 = {"x": np.zeros(1, np.float32)}
    fns = {"numpy": numpy_iter, "ort": lambda: sess.run(None, feed), "ort_empty": lambda: empty.run(None, x1)}
    best = {n: float("inf") for n in fns}
    for _ in range(5):  # alternated: a drift in the machine's speed hits all three alike
        for n, fn in fns.items():
            best[n] = min(best[n], timeit.timeit(fn, number=calls) / calls * 1e6)
    return {"pixels": m, "unknowns": 8 + k, "tukey_clamped_share": float(np.mean(r_np >= 1.0)),
            "numpy_us": best["numpy"], "ort_us": best["ort"],
            "ort_empty_run_us": best["ort_empty"], "ratio_ort_vs_numpy": best["ort"] / best["numpy"],
            "max_rel_diff_normal_equations": agree, "graph_nodes": len(graph.graph.node)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--calls", type=int, default=2000, help="calls per timed repeat (default 2000)")
    ap.add_argument("--json", help="also write the numbers as JSON here")
    args = ap.parse_args()
    if args.calls < 1:
        ap.error("--calls must be >= 1")
    cases = [case(600, 9, args.calls), case(2000, 15, max(1, args.calls // 3))]
    rows = [[c["pixels"], c["unknowns"], c["graph_nodes"], num(c["numpy_us"], 1), num(c["ort_us"], 1),
             num(c["ort_empty_run_us"], 1), num(c["ratio_ort_vs_numpy"]), f"{c['max_rel_diff_normal_equations']:.1e}"]
            for c in cases]
    print(md_table(["pixels", "unknowns", "graph nodes", "NumPy + OpenCV us", "ONNX Runtime us",
                    "ORT empty run us", "ORT / NumPy", "normal equations, max rel. diff"], rows))
    if args.json:
        write_json(args.json, {"benchmark": "bench_gn_iteration", "host": host_info(), "cases": cases})
    return 0


if __name__ == "__main__":
    sys.exit(main())
