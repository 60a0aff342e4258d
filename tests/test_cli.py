"""CLI runs on tiny real data: help, errors that name the input, infer with a broken file."""
import json

import cv2
import numpy as np
import pytest

from markerdepth.cli import COMMANDS, main

from helpers import DEFAULT_MARKER, camera, default_template, random_pose, warp_scene


@pytest.mark.parametrize("cmd", [[]] + [[c] for c in COMMANDS])
def test_help(cmd, capsys):
    with pytest.raises(SystemExit) as e:
        main(cmd + ["--help"])
    assert e.value.code == 0
    assert "usage" in capsys.readouterr().out


def _train(args):
    return main(["train", "--template", str(DEFAULT_MARKER), "--width-m", "0.4", "--height-m", "0.3"] + args)


def test_train_without_camera_says_why(tmp_path, capsys):
    assert _train(["--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "--hfov" in err and "--captured" in err
    assert not (tmp_path / "r" / "marker.onnx").exists()


@pytest.mark.parametrize("args,msg", [
    (["--hfov", "0.5"], "outside 1-179"),
    (["--hfov", "200"], "outside 1-179"),
    (["--hfov", "62", "--image-size", "640by480"], "WIDTHxHEIGHT"),
    (["--hfov", "62", "--captured", "missing.jsonl"], "missing.jsonl"),
])
def test_train_bad_arguments(tmp_path, capsys, args, msg):
    assert _train(args + ["--out", str(tmp_path / "r")]) == 2
    assert msg in capsys.readouterr().err


def test_train_bad_sizes_and_template(tmp_path, capsys):
    assert main(["train", "--template", str(DEFAULT_MARKER), "--width-m", "0", "--height-m", "0.3", "--hfov", "62",
                 "--out", str(tmp_path / "r")]) == 2
    assert "--width-m" in capsys.readouterr().err
    flat = tmp_path / "flat.png"
    cv2.imwrite(str(flat), np.full((200, 300), 128, np.uint8))
    assert main(["train", "--template", str(flat), "--width-m", "0.3", "--height-m", "0.2", "--hfov", "62",
                 "--out", str(tmp_path / "r")]) == 2
    assert "too little texture" in capsys.readouterr().err
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG broken")
    assert main(["train", "--template", str(broken), "--width-m", "0.3", "--height-m", "0.2", "--hfov", "62",
                 "--out", str(tmp_path / "r")]) == 2
    assert "broken.png" in capsys.readouterr().err


def test_captured_labels_without_ranges_are_refused(tmp_path, capsys):
    lab = tmp_path / "labels.jsonl"
    lab.write_text(json.dumps({"image": "a.jpg"}) + "\n")
    assert _train(["--captured", str(lab), "--out", str(tmp_path / "r")]) == 2
    assert "missing range_m" in capsys.readouterr().err
    lab.write_text(json.dumps({"image": "a.jpg", "range_m": -2}) + "\n")
    assert _train(["--captured", str(lab), "--out", str(tmp_path / "r")]) == 2
    assert "positive" in capsys.readouterr().err


def test_infer_folder_with_a_broken_image(tiny_model, tmp_path, capsys):
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    rng = np.random.default_rng(12)
    for i in range(2):
        R, t = random_pose(rng, 0.7, 1.8, 25)
        img, _ = warp_scene(default_template(), R, t, camera(), seed=i)
        cv2.imwrite(str(imgs / f"scene_{i}.jpg"), img)
    (imgs / "scene_9.jpg").write_bytes(b"\xff\xd8\xff garbage")
    cv2.imwrite(str(imgs / "tiny.png"), np.zeros((1, 1), np.uint8))
    cv2.imwrite(str(imgs / "blank.png"), np.full((480, 640, 3), 200, np.uint8))
    out = tmp_path / "results.jsonl"
    ann = tmp_path / "ann"
    rc = main(["infer", "--model", str(tiny_model), "--hfov", "62", "--out", str(out), "--annotate", str(ann), str(imgs)])
    assert rc == 0
    rows = {r["image"].split("/")[-1]: r for r in map(json.loads, out.read_text().splitlines())}
    assert set(rows) == {"scene_0.jpg", "scene_1.jpg", "scene_9.jpg", "blank.png", "tiny.png"}
    assert "too small" in rows["tiny.png"]["error"]
    assert rows["scene_0.jpg"]["found"] and rows["scene_1.jpg"]["found"]
    assert "error" in rows["scene_9.jpg"] and rows["scene_9.jpg"]["range_m"] is None
    assert rows["blank.png"]["found"] is False and rows["blank.png"]["range_m"] is None
    assert len(list(ann.glob("*_annotated.jpg"))) == 3
    assert "scene_9.jpg" in capsys.readouterr().err


def test_infer_with_a_model_that_is_not_ours(tmp_path, capsys):
    bad = tmp_path / "x.onnx"
    bad.write_bytes(b"nope")
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.zeros((64, 64), np.uint8))
    assert main(["infer", "--model", str(bad), str(img)]) == 2
    assert "not a loadable ONNX model" in capsys.readouterr().err


def test_infer_several_models_one_line_each(tiny_model, tmp_path):
    rng = np.random.default_rng(14)
    R, t = random_pose(rng, 0.7, 1.2, 20)
    img, _ = warp_scene(default_template(), R, t, camera(), seed=7)
    p = tmp_path / "a.jpg"
    cv2.imwrite(str(p), img)
    out = tmp_path / "r.jsonl"
    assert main(["infer", "--model", str(tiny_model), "--model", str(tiny_model), "--out", str(out), str(p)]) == 0
    rows = [json.loads(x) for x in out.read_text().splitlines()]
    assert len(rows) == 2 and all(r["found"] and r["marker"] == "default" for r in rows)
