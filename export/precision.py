"""Smaller model files for small CPUs: the detector networks' weights in half precision or
8-bit integers, applied part by part before the parts are composed (``export_onnx``'s
``transform``). The range part always stays float32: it is a few kilobytes, and its outputs
are the product.

* ``fp32``: as trained.
* ``fp16``: the proposer's and patch network's weights stored as float16 and cast back to
  float32 in the graph (about half the file; computed in float32, so any CPU runs it at
  float32 speed).
* ``int8``: ONNX Runtime's dynamic quantization of the two networks (int8 weights, uint8
  activations quantized per call; ``ConvInteger`` / ``MatMulInteger``).

``benchmarks/bench_precision.py`` measures each against fp32 (size, time per frame on one core,
detection and range errors on held-out scenes).
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from markerdepth.contract import PRECISIONS

# parts whose weights a precision changes (the range part stays float32)
NETWORK_PARTS = ("proposal", "patch")
MIN_ELEMENTS = 64  # smaller float tensors (biases, batch-norm leftovers) stay float32 in fp16


class _Transform:
    """``(part name, ModelProto) -> ModelProto`` with the tolerance ``export_onnx`` checks the
    result against torch with (relative, absolute)."""

    def __init__(self, fn, rtol: float, atol: float):
        self.fn, self.rtol, self.atol = fn, rtol, atol

    def __call__(self, name, proto):
        return self.fn(proto) if name in NETWORK_PARTS else proto


def transform_for(precision: str):
    """The ``export_onnx`` transform of ``precision`` (None for fp32)."""
    if precision == "fp32":
        return None
    if precision == "fp16":
        return _Transform(weights_fp16, rtol=2e-2, atol=2e-2)
    if precision == "int8":
        return _Transform(weights_int8, rtol=0.5, atol=1.0)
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


def weights_int8(model):
    """``model`` dynamically quantized by ONNX Runtime (int8 weights, per tensor)."""
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    with tempfile.TemporaryDirectory() as d:
        src, dst = Path(d) / "in.onnx", Path(d) / "out.onnx"
        onnx.save(model, str(src))
        quantize_dynamic(str(src), str(dst), weight_type=QuantType.QInt8)
        return onnx.load(str(dst))
