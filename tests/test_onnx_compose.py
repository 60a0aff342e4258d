"""``export/onnx_compose.compose_parts``: separately exported graphs as branches of one graph,
run one at a time by the ``part`` input, against torch; bad compositions are refused."""
import io
import warnings

import numpy as np
import pytest
import torch
from markerdepth.export.onnx_compose import PART_INPUT, compose_parts


class _Affine(torch.nn.Module):
    def forward(self, x):  # (B, 3) -> (B, 3)
        return x * 2.0 + 1.0


class _Conv(torch.nn.Module):
    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.conv = torch.nn.Conv2d(1, 2, 3, padding=1)

    def forward(self, img):  # (1, 1, H, W) -> (1, 2, H, W)
        return self.conv(img)


def _export(module, arg, inp, out, dyn):
    import onnx

    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module.eval(), (arg,), buf, input_names=[inp], output_names=[out],
                          dynamic_axes=dyn, opset_version=17, dynamo=False)
    return onnx.load_from_string(buf.getvalue())


@pytest.fixture(scope="module")
def parts():
    a = _export(_Affine(), torch.zeros(2, 3), "x", "y", {"x": {0: "b"}, "y": {0: "b"}})
    conv = _Conv()
    b = _export(conv, torch.zeros(1, 1, 5, 6), "img", "feat", {"img": {2: "h", 3: "w"}, "feat": {2: "h", 3: "w"}})
    return a, b, conv


def _session(model):
    import onnx
    import onnxruntime as ort

    onnx.checker.check_model(model, full_check=True)
    so = ort.SessionOptions()
    so.log_severity_level = 3
    return ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])


IDLE = {"x": np.zeros((0, 3), np.float32), "img": np.zeros((1, 1, 3, 3), np.float32)}


def test_each_part_runs_alone_and_matches_torch(parts):
    a, b, conv = parts
    model = compose_parts([a, b], 17)
    sess = _session(model)
    assert sess.get_inputs()[0].name == PART_INPUT
    assert [o.name for o in sess.get_outputs()] == ["y", "feat"]
    x = np.random.default_rng(0).normal(size=(4, 3)).astype(np.float32)
    y, feat = sess.run(None, {PART_INPUT: np.array(0, np.int64), "x": x, "img": IDLE["img"]})
    # the idle part's output keeps its fixed dimensions (batch 1, 2 channels), the named ones 0
    assert np.allclose(y, x * 2 + 1) and feat.shape == (1, 2, 0, 0)
    img = np.random.default_rng(1).normal(size=(1, 1, 7, 9)).astype(np.float32)
    y, feat = sess.run(None, {PART_INPUT: np.array(1, np.int64), "img": img, "x": IDLE["x"]})
    with torch.no_grad():
        ref = conv(torch.from_numpy(img)).numpy()
    assert y.shape == (0, 3) and np.allclose(feat, ref, atol=1e-5)


def test_no_input_has_a_default_and_axes_are_named(parts):
    """Initializers named like inputs are what onnxruntime-node takes for constants: none."""
    a, b, _ = parts
    model = compose_parts([a, b], 17)
    assert not {i.name for i in model.graph.initializer} & {i.name for i in model.graph.input}
    sess = _session(model)
    with pytest.raises(Exception, match="[Mm]issing|x"):
        sess.run(None, {PART_INPUT: np.array(1, np.int64), "img": IDLE["img"]})
    shapes = {o.name: o.shape for o in sess.get_outputs()}
    assert shapes == {"y": ["b", 3], "feat": [1, 2, "h", "w"]}


@pytest.mark.parametrize("bad", [2, 3, -1, -2, 1 << 40])
def test_part_out_of_range_fails(parts, bad):
    a, b, _ = parts
    sess = _session(compose_parts([a, b], 17))
    with pytest.raises(Exception, match="part_check|out of|bounds"):
        sess.run(None, {PART_INPUT: np.array(bad, np.int64), **IDLE})


def test_three_parts_nest(parts):
    a, b, _ = parts
    import onnx

    c = onnx.load_from_string(a.SerializeToString())  # a copy of part 0 with its own names
    for vi in list(c.graph.input) + list(c.graph.output):
        vi.name = vi.name + "2"
    for n in c.graph.node:
        n.input[:] = [i + "2" if i in ("x",) else i for i in n.input]
        n.output[:] = [o + "2" if o in ("y",) else o for o in n.output]
    sess = _session(compose_parts([a, b, c], 17))
    x = np.ones((2, 3), np.float32)
    out = dict(zip(["y", "feat", "y2"], sess.run(None, {PART_INPUT: np.array(2, np.int64), "x2": x, **IDLE})))
    assert np.allclose(out["y2"], 3.0) and out["y"].shape[0] == 0 and out["feat"].shape[2] == 0


def test_bad_compositions_are_refused(parts):
    a, _, _ = parts
    with pytest.raises(ValueError, match="overlap"):
        compose_parts([a, a], 17)
