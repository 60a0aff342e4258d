"""Smaller model files for small CPUs: the detector networks' weights in half precision or
8-bit integers, applied part by part before the parts are composed (``export_onnx``'s
``transform``). The range part always stays float32: it is a few kilobytes, and its outputs
are the product.

* ``fp32``: as trained.
* ``fp16``: the proposer's and patch network's weights stored as float16 and cast back to
  float32 in the graph (about half the file; computed in float32, so any CPU runs it at
  float32 speed).
* ``int8``: ONNX Runtime's static quantization of the two networks (QDQ: int8 weights per
  output channel, uint8 activations with fixed scales; ONNX Runtime fuses them into
  ``QLinearConv``). The activation scales are calibrated (entropy, :func:`weights_int8`) on what
  the detector itself feeds the networks (its upright working frames and its canonical patches)
  while the fp32 file ranges ``CALIBRATION_SCENES`` scenes rendered of the marker, for its camera, a
  quarter of them without it (:func:`calibration_feeds`); seeded, so an export is repeatable on one
  machine and ONNX Runtime version (the fp32 detector's own numbers pick the inputs). ONNX
  Runtime's histogram calibrator keeps every activation of those inputs: about 1 GB at the peak.
  Weights are quantized to 7 bits (``reduce_range``): x86 CPUs without VNNI multiply uint8 by
  int8 with 16-bit saturating sums, which 8-bit weights can overflow.

``benchmarks/bench_precision.py`` measures each against fp32 (size, time per frame on one core,
detection and range errors on held-out scenes).
"""
from __future__ import annotations

import contextlib
import io
import tempfile
from pathlib import Path

import numpy as np

from markerdepth.contract import PRECISIONS
from markerdepth.errors import InputError, TrainingError

# parts whose weights a precision changes (the range part stays float32)
NETWORK_PARTS = ("proposal", "patch")
MIN_ELEMENTS = 64  # smaller float tensors (biases, batch-norm leftovers) stay float32 in fp16


class _Transform:
    """``(part name, ModelProto) -> ModelProto`` with the tolerance ``export_onnx`` checks the
    result against torch with (relative, absolute)."""

    def __init__(self, fn, rtol: float, atol: float, calibrated: bool = False):
        self.fn, self.rtol, self.atol, self.calibrated = fn, rtol, atol, calibrated
        self.feeds: dict[str, list[np.ndarray]] = {}  # calibrated: each part's inputs, set by the exporter

    def __call__(self, name, proto):
        if name not in NETWORK_PARTS:
            return proto
        return self.fn(proto, self.feeds[name]) if self.calibrated else self.fn(proto)


def transform_for(precision: str):
    """The ``export_onnx`` transform of ``precision`` (None for fp32)."""
    if precision == "fp32":
        return None
    if precision == "fp16":
        return _Transform(weights_fp16, rtol=2e-2, atol=2e-2)
    if precision == "int8":
        return _Transform(weights_int8, rtol=0.5, atol=1.0, calibrated=True)
    raise ValueError(f"precision {precision!r} is not one of {', '.join(PRECISIONS)}")


def weights_fp16(model):
    """A copy of ``model`` whose float32 initializers of at least ``MIN_ELEMENTS`` values are
    stored as float16, each read through a ``Cast`` back to float32."""
    from onnx import TensorProto, helper, numpy_helper

    out = type(model)()
    out.CopyFrom(model)
    g = out.graph
    casts = []
    keep = []
    for t in g.initializer:
        if t.data_type == TensorProto.FLOAT and int(np.prod(t.dims)) >= MIN_ELEMENTS:
            half = numpy_helper.from_array(numpy_helper.to_array(t).astype(np.float16), t.name + "/fp16")
            keep.append(half)
            casts.append(helper.make_node("Cast", [half.name], [t.name], name=f"{t.name}/to_fp32",
                                          to=TensorProto.FLOAT))
        else:
            keep.append(t)
    del g.initializer[:]
    g.initializer.extend(keep)
    nodes = casts + list(g.node)
    del g.node[:]
    g.node.extend(nodes)
    return out


LAYER_OPS = ("Conv", "Gemm", "MatMul")


def weights_int8(model, feeds: list[np.ndarray]):
    """``model`` (one network, one input) statically quantized by ONNX Runtime: QDQ, int8 weights
    per output channel in 7 bits, uint8 activations whose ranges are calibrated on ``feeds``
    (arrays for its input, :func:`one_shape`) by entropy: the range that keeps each activation's
    histogram closest (KL divergence) to the float one, so that a few extreme values do not take
    the 256 levels from the many. The last layer (the head: heat, corners, offsets) stays
    float32, so the outputs keep their resolution.

    Measured against min / max ranges (round 24, default marker, 300 held-out frames + 100
    absent, x86 without VNNI): 290 found against 289 (fp32: 291), corners 0.180 / 0.711 px
    median / p90 against 0.179 / 0.737 (fp32 0.179 / 0.711); on absent frames 660 patch-network
    calls against 988 (fp32 824: min / max ranges coarsen the heat's small values, and more
    clutter peaks clear ``min_score``), 0.78x against 0.98x fp32's time per frame."""
    import onnx
    from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType,
                                          quantize_static)
    from onnxruntime.quantization.shape_inference import quant_pre_process

    feeds = one_shape(feeds)
    if not feeds:
        raise ValueError("weights_int8: no calibration inputs")
    name = model.graph.input[0].name

    class _Reader(CalibrationDataReader):
        def __init__(self):
            self._it = iter(feeds)

        def get_next(self):
            x = next(self._it, None)
            return None if x is None else {name: x}

    head = [n.name for n in model.graph.node if n.op_type in LAYER_OPS][-1:]
    with tempfile.TemporaryDirectory() as d:
        src, pre, dst = Path(d) / "in.onnx", Path(d) / "pre.onnx", Path(d) / "out.onnx"
        onnx.save(model, str(src))
        quant_pre_process(str(src), str(pre))  # shapes inferred and the graph folded, as ONNX Runtime advises
        try:
            with contextlib.redirect_stdout(io.StringIO()):  # the entropy calibrator prints its progress
                quantize_static(str(pre), str(dst), _Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                                reduce_range=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                                calibrate_method=CalibrationMethod.Entropy, nodes_to_exclude=head)
        except ImportError as e:  # older ONNX Runtime releases import scipy for the entropy calibration
            raise InputError(f"int8: ONNX Runtime's quantization tools need a module that is missing ({e}); "
                             "pip install scipy, or a newer onnxruntime") from None
        return onnx.load(str(dst))


def one_shape(feeds: list[np.ndarray]) -> list[np.ndarray]:
    """``feeds`` as arrays of one shape, as the histogram calibrators need: each split into single
    items ``(1, ...)``, then those of the most common shape kept (the proposer: the upright
    working frame; its turned copies hold the same pixels)."""
    items = [x[i:i + 1] for x in feeds for i in range(len(x))]
    if not items:
        return []
    shapes = [x.shape for x in items]
    common = max(dict.fromkeys(shapes), key=shapes.count)  # the first of the most common
    return [x for x in items if x.shape == common]


CALIBRATION_SCENES = 32    # scenes ranged to calibrate int8 activations (about 50 upright proposer inputs kept)
CALIBRATION_ABSENT = 0.25  # share of them without the marker
CALIBRATION_SEED = 8_008_001


def calibration_feeds(model_path, n: int = CALIBRATION_SCENES, seed: int = CALIBRATION_SEED) -> dict[str, list]:
    """What the learned detector of the model file at ``model_path`` feeds its networks while it
    ranges ``n`` scenes rendered of its marker for its camera (``CALIBRATION_ABSENT`` of them
    without the marker): ``{"proposal": [(1, h, w, 3) float32, ...], "patch": [(N, 64, 64, 3), ...]}``."""
    import cv2

    from markerdepth.data_gen.render import SceneConfig, SceneRenderer
    from markerdepth.runtime.ranger import Ranger

    ranger = Ranger(model_path, threads=1)
    if ranger.learned is None:
        raise ValueError(f"{model_path}: no learned detector to calibrate")
    W, H = ranger.metadata["camera"]["image_size"]
    # the camera the file ranges with; a pinhole one is rendered from its angle of view (centred, square
    # pixels): enough for the activations' ranges
    camera = ranger.camera_for(W, H)
    lens = camera.to_dict() if camera.has_distortion else None
    cfg = SceneConfig(image_size=(W, H), hfov_deg=(camera.hfov_deg,) * 2, camera=lens, absent_fraction=CALIBRATION_ABSENT)
    ren = SceneRenderer(ranger.info.template, ranger.marker.width_m, ranger.marker.height_m, cfg, seed=seed)
    feeds: dict[str, list] = {"proposal": [], "patch": []}
    det = ranger.learned
    run_proposer, run_patch = det.run_proposer, det.run_patch

    def proposer(x):
        feeds["proposal"].append(np.array(x, np.float32))
        return run_proposer(x)

    def patch(p):
        feeds["patch"].append(np.array(p, np.float32))
        return run_patch(p)

    det.run_proposer, det.run_patch = proposer, patch
    for i in range(n):
        jpeg, _ = ren.render_index_jpeg(i)
        ranger.range(cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR))
    if not feeds["patch"]:
        raise TrainingError(f"int8: the detector proposed nothing on {n} scenes rendered of its marker, so its "
                            "networks' activations cannot be calibrated; export fp32 or fp16 instead "
                            "(markerdepth export RUN --precision fp16: RUN/checkpoint.pt holds the weights), "
                            "or train longer")
    return feeds
