"""``markerdepth export``: a model file rebuilt from the run's checkpoint ranges exactly as the
original (fp32), at another opset, and in fp16 / int8; bad checkpoints are refused by name."""

import numpy as np
import pytest

from helpers import camera, default_template, random_pose, warp_scene
from markerdepth.cli import main
from markerdepth.errors import ModelFileError
from markerdepth.runtime.ranger import Ranger


def _frames(n=4):
    rng = np.random.default_rng(11)
    return [warp_scene(default_template(), *random_pose(rng, 0.7, 1.6), camera(), seed=20 + i)[0] for i in range(n)]


def _results(model):
    r = Ranger(model, hfov_deg=62)
    return [r.range(f) for f in _frames()]


def test_checkpoint_written_beside_the_model(tiny_learned_model):
    assert (tiny_learned_model.parent / "checkpoint.pt").is_file()


def test_fp32_reexport_ranges_identically(tiny_learned_model, tmp_path, capsys):
    out = tmp_path / "again.onnx"
    assert main(["export", str(tiny_learned_model.parent), "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    a, b = _results(tiny_learned_model), _results(out)
    assert sum(r["found"] for r in a) >= 3
    for ra, rb in zip(a, b):
        assert ra["found"] == rb["found"]
        if ra["found"]:
            assert ra["range_m"] == rb["range_m"] and ra["corners_px"] == rb["corners_px"]
            assert ra["range_sigma_m"] == rb["range_sigma_m"]
    # the same graph: the same checksum
    assert Ranger(out).metadata["graph_sha256"] == Ranger(tiny_learned_model).metadata["graph_sha256"]


def test_other_opset_and_fp16(tiny_learned_model, tmp_path):
    o19 = tmp_path / "o19.onnx"
    assert main(["export", str(tiny_learned_model.parent / "checkpoint.pt"), "--out", str(o19), "--opset", "19"]) == 0
    assert Ranger(o19).metadata["io"]["opset"] == 19
    half = tmp_path / "fp16.onnx"
    assert main(["export", str(tiny_learned_model.parent), "--out", str(half), "--precision", "fp16", "--json"]) == 0
    assert Ranger(half).metadata["io"]["precision"] == "fp16"
    assert half.stat().st_size < 0.75 * tiny_learned_model.stat().st_size  # the template PNG in the metadata stays
    a, b = _results(tiny_learned_model), _results(half)
    assert [r["found"] for r in a] == [r["found"] for r in b]
    # the same frames ranged alike (a frame whose refinement sits on a flat optimum may move by
    # ~1 %: the median, not every frame; the held-out benchmark is bench_precision.py)
    rel = [abs(ra["range_m"] - rb["range_m"]) / ra["range_m"] for ra, rb in zip(a, b) if ra["found"]]
    assert float(np.median(rel)) < 1e-3


def _graph(model_path):
    """``(every node, {initializer name: tensor})`` of the file's graph and its ``If`` branches."""
    import onnx

    nodes, inits = [], {}

    def walk(g):
        inits.update({t.name: t for t in g.initializer})
        for n in g.node:
            nodes.append(n)
            for a in n.attribute:
                if a.type == onnx.AttributeProto.GRAPH:
                    walk(a.g)

    walk(onnx.load(str(model_path)).graph)
    return nodes, inits


def _ops(model_path):
    """Every node's op type in the file's graph and its ``If`` branches."""
    return [n.op_type for n in _graph(model_path)[0]]


def _layer_weights(model_path, prefix):
    """``(layer names in order, {layer: float32 weights}, {layer: int8 weights})`` of the Conv /
    Gemm nodes named ``prefix...`` anywhere in the file's graph."""
    from onnx import numpy_helper

    nodes, inits = _graph(model_path)
    made_by = {o: n for n in nodes for o in n.output}
    layers, float_w, int_w = [], {}, {}
    for n in nodes:
        if n.op_type not in ("Conv", "Gemm") or not n.name.startswith(prefix):
            continue
        layers.append(n.name)
        w = n.input[1]
        if w in inits:
            float_w[n.name] = numpy_helper.to_array(inits[w])
        elif w in made_by and made_by[w].op_type == "DequantizeLinear":
            int_w[n.name] = numpy_helper.to_array(inits[made_by[w].input[0]]).astype(np.int32)
    return layers, float_w, int_w


def test_int8_is_statically_quantized_and_ranges_alike(tiny_learned_model, tmp_path):
    q = tmp_path / "int8.onnx"
    assert main(["export", str(tiny_learned_model.parent), "--out", str(q), "--precision", "int8"]) == 0
    assert Ranger(q).metadata["io"]["precision"] == "int8"
    assert q.stat().st_size < 0.75 * tiny_learned_model.stat().st_size
    ops = _ops(q)
    # static QDQ (fixed activation scales), not the dynamic ConvInteger / DynamicQuantizeLinear
    assert "QuantizeLinear" in ops and "DequantizeLinear" in ops
    assert "DynamicQuantizeLinear" not in ops and "ConvInteger" not in ops
    for part in ("p1/", "p2/"):  # the proposer's and the patch network's branches (onnx_compose)
        layers, float_w, int_w = _layer_weights(q, part)
        assert len(layers) >= 3
        assert layers[-1] in float_w  # the head stays float32
        assert set(layers[:-1]) <= set(int_w)  # every other layer reads int8 weights ...
        assert all(-64 <= w.min() and w.max() <= 64 for w in int_w.values())  # ... in 7 bits (reduce_range)
    a, b = _results(tiny_learned_model), _results(q)
    assert [r["found"] for r in a] == [r["found"] for r in b]
    rel = [abs(ra["range_m"] - rb["range_m"]) / ra["range_m"] for ra, rb in zip(a, b) if ra["found"]]
    assert float(np.median(rel)) < 1e-2
    # the calibration is seeded: the same checkpoint exports the same graph
    again = tmp_path / "int8_again.onnx"
    assert main(["export", str(tiny_learned_model.parent), "--out", str(again), "--precision", "int8"]) == 0
    assert Ranger(again).metadata["graph_sha256"] == Ranger(q).metadata["graph_sha256"]


def test_calibration_feeds_are_what_the_detector_feeds(tiny_learned_model):
    from markerdepth.export.precision import calibration_feeds

    r = Ranger(tiny_learned_model)
    g = r.info.networks
    feeds = calibration_feeds(tiny_learned_model, n=6)
    assert len(feeds["proposal"]) >= 6  # one upright pass per scene at least, turned ones too
    for x in feeds["proposal"]:
        assert x.dtype == np.float32 and x.ndim == 4 and x.shape[0] == 1 and x.shape[3] == 3
        assert x.shape[1] % g.stride == 0 and x.shape[2] % g.stride == 0 and 0 <= x.min() and x.max() <= 255
    assert feeds["patch"] and all(p.shape[1:] == (g.patch, g.patch, 3) for p in feeds["patch"])
    from markerdepth.errors import TrainingError

    with pytest.raises(TrainingError, match="proposed nothing on 0 scenes"):  # a clear error, not a traceback
        calibration_feeds(tiny_learned_model, n=0)


def test_bad_checkpoints_are_refused(tmp_path, capsys):
    from markerdepth.export.checkpoint import load_checkpoint

    with pytest.raises(ModelFileError, match="no checkpoint"):
        load_checkpoint(tmp_path)
    bad = tmp_path / "checkpoint.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ModelFileError, match="not a readable checkpoint"):
        load_checkpoint(bad)
    assert main(["export", str(bad), "--out", str(tmp_path / "m.onnx")]) == 2
    assert "not a readable checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "m.onnx").exists()
    assert main(["export", str(tmp_path / "missing"), "--out", str(tmp_path / "m.onnx")]) == 2
    assert main(["export", str(bad), "--out", str(tmp_path / "m.txt")]) == 2


def test_one_shape_splits_batches_and_keeps_the_most_common_shape():
    from markerdepth.export.precision import one_shape

    up = [np.full((1, 8, 16, 3), v, np.float32) for v in (1, 2, 3)]
    turned = [np.zeros((1, 16, 8, 3), np.float32)]
    out = one_shape(up[:1] + turned + up[1:])
    assert [float(x[0, 0, 0, 0]) for x in out] == [1, 2, 3] and all(x.shape == (1, 8, 16, 3) for x in out)
    patches = one_shape([np.arange(2 * 4, dtype=np.float32).reshape(2, 2, 2, 1), np.ones((3, 2, 2, 1), np.float32)])
    assert len(patches) == 5 and all(p.shape == (1, 2, 2, 1) for p in patches)
    assert one_shape([]) == [] and one_shape([np.zeros((0, 2, 2, 1), np.float32)]) == []
