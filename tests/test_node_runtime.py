"""The model file outside Python: a freshly trained (tiny) learned-detector model run in
onnxruntime-node gives the same outputs as Python ONNX Runtime on the feeds of real
``Ranger.range`` calls, every part, with every input listed and none defaulted.

Needs node and npm (onnxruntime-node is installed from the committed lock file on first use,
``tests/node``); skipped with the reason where they are absent."""
import numpy as np
import pytest

from helpers import camera, default_template, random_pose, warp_scene
from markerdepth.runtime.ranger import Ranger

import node_ort

TOL = 1e-4  # of each output's scale (its largest absolute value)


@pytest.fixture(scope="module")
def node_ready():
    try:
        node_ort.ensure_installed("onnxruntime-node")
    except node_ort.Unavailable as e:
        pytest.skip(f"onnxruntime-node unavailable: {e}")


def _recorded_calls(model_path):
    r = Ranger(model_path, hfov_deg=62)
    rec = node_ort.Recorder(r.session)
    r.session = rec
    rng = np.random.default_rng(5)
    found = 0
    for i in range(3):
        R, t = random_pose(rng, 0.7, 1.6)
        img, _ = warp_scene(default_template(), R, t, camera(), seed=i)
        found += bool(r.range(img)["found"])
    r.range(warp_scene(default_template(), *random_pose(rng, 40, 50), camera(), seed=9)[0])  # marker too small
    return r, rec.calls, found


def test_every_part_agrees_with_python_ort(tiny_learned_model, node_ready, tmp_path):
    r, calls, found = _recorded_calls(tiny_learned_model)
    assert found >= 2
    io = r.metadata["io"]
    parts_run = {int(f[io["part_input"]]) for _, f in calls}
    assert parts_run == set(io["parts"].values())  # the proposer, the patch network and the range model
    py = [r.session._session.run(names, feed) for names, feed in calls]
    js = node_ort.run_js(tiny_learned_model, calls, tmp_path, "node")
    # every input is a real input to Node (version 3 files listed only `part`: the others had defaults)
    assert sorted(js["inputs"]) == sorted([i.name for i in r.session.get_inputs()])
    assert sorted(js["inputs"]) == sorted([*io["inputs"]])
    assert js["metadata"] == r.metadata  # read from the protobuf bytes in JS, no ONNX library
    rows = node_ort.compare(calls, py, js["runs"])
    assert len(rows) >= len(calls)
    worst = max(rows, key=lambda row: row[2] / row[3])
    assert worst[2] <= TOL * worst[3], f"output {worst[0]} (call {worst[1]}) differs by {worst[2]:.3g} at scale {worst[3]:.3g}"


def test_range_only_model_agrees(tiny_model, node_ready, tmp_path):
    """A model without the learned detector (no `part` input) runs in Node too."""
    r = Ranger(tiny_model, hfov_deg=62)
    rng = np.random.default_rng(1)
    c = np.stack([np.array([[200, 150], [440, 152], [438, 330], [202, 328]], np.float32) + rng.normal(0, 2, (4, 2))
                  for _ in range(18)]).astype(np.float32)
    k = np.tile(r.intrinsics(640, 480).astype(np.float32), (18, 1))
    calls = [(list(r.output_names), {"corners": c, "intrinsics": k})]
    py = [r.session.run(*calls[0])]
    js = node_ort.run_js(tiny_model, calls, tmp_path, "node")
    for name, _, diff, scale in node_ort.compare(calls, py, js["runs"]):
        assert diff <= TOL * scale, (name, diff, scale)
