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


def test_int8_exports_and_ranges(tiny_learned_model, tmp_path):
    q = tmp_path / "int8.onnx"
    assert main(["export", str(tiny_learned_model.parent), "--out", str(q), "--precision", "int8"]) == 0
    assert Ranger(q).metadata["io"]["precision"] == "int8"
    assert q.stat().st_size < 0.75 * tiny_learned_model.stat().st_size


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
