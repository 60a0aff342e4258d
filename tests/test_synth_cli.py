"""``markerdepth synth`` end to end on tiny datasets, and its error cases."""
from __future__ import annotations

import argparse
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from markerdepth.cli import synth
from markerdepth.errors import MarkerDepthError
from markerdepth.formats.labels import read_labels, read_marker_json


def run_synth(argv: list[str]) -> int:
    """Parse and run like ``markerdepth.cli.main`` does, with only the synth command registered."""
    parser = argparse.ArgumentParser(prog="markerdepth")
    synth.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["synth", *argv])
    try:
        return int(args.func(args) or 0)
    except MarkerDepthError as e:
        print(f"markerdepth synth: error: {e}", file=sys.stderr)
        return 2


@pytest.fixture()
def template(tmp_path):
    rng = np.random.default_rng(0)
    img = cv2.resize(rng.integers(0, 256, (20, 30, 3), dtype=np.uint8), (300, 200), interpolation=cv2.INTER_CUBIC)
    p = tmp_path / "poster.png"
    cv2.imwrite(str(p), img)
    return p


def test_synth_writes_a_readable_dataset(tmp_path, template, capsys):
    out = tmp_path / "ds"
    rc = run_synth(["--template", str(template), "--width-m", "0.4", "--height-m", "0.3", "--out", str(out),
                    "--n", "3", "--seed", "4", "--range-m", "0.6", "6", "--max-view-angle", "55", "--max-roll", "20"])
    assert rc == 0
    assert "wrote 3 scenes" in capsys.readouterr().out
    recs = read_labels(out / "labels.jsonl")
    assert [r.image.name for r in recs] == ["scene_00000.jpg", "scene_00001.jpg", "scene_00002.jpg"]
    for r in recs:
        img = cv2.imread(str(r.image))
        assert img.shape == (480, 640, 3)
        assert 0.6 <= r.range_m <= 6.0
        assert r.get("view_angle_deg") <= 55 + 1e-6 and abs(r.get("roll_deg")) <= 20 + 1e-6
        assert np.asarray(r.get("corners_px")).shape == (4, 2) and 60 <= r.get("jpeg_quality") <= 95
    m = read_marker_json(out / "marker.json")
    assert (m.name, m.width_m, m.height_m) == ("poster", 0.4, 0.3)
    assert cv2.imread(str(out / "template.png")).shape == (200, 300, 3)
    assert not list(out.glob(".*.part"))  # atomic writes leave no temporaries
    # Same seed -> same bytes.
    out2 = tmp_path / "ds2"
    assert run_synth(["--template", str(template), "--width-m", "0.4", "--height-m", "0.3", "--out", str(out2),
                      "--n", "3", "--seed", "4", "--range-m", "0.6", "6", "--max-view-angle", "55",
                      "--max-roll", "20"]) == 0
    assert (out / "scene_00002.jpg").read_bytes() == (out2 / "scene_00002.jpg").read_bytes()


def test_synth_options_face_on_absent_size_and_backgrounds(tmp_path, template):
    photos = tmp_path / "photos"
    photos.mkdir()
    rng = np.random.default_rng(1)
    for i in range(2):
        cv2.imwrite(str(photos / f"room{i}.jpg"), rng.integers(0, 256, (240, 320, 3), dtype=np.uint8))
    (photos / "broken.jpg").write_bytes(b"not an image")
    out = tmp_path / "ds"
    rc = run_synth(["--template", str(template), "--width-m", "0.4", "--height-m", "0.3", "--out", str(out),
                    "--n", "4", "--face-on", "--image-size", "320x240", "--hfov", "50", "--absent-fraction", "0.5",
                    "--backgrounds", str(photos), "--name", "pic", "--range-m", "1", "3"])
    assert rc == 0
    recs = read_labels(out / "labels.jsonl")
    for r in recs:
        assert cv2.imread(str(r.image)).shape == (240, 320, 3)
        assert r.get("hfov_deg") == pytest.approx(50.0)
        if not r.absent:
            assert r.get("tilt_deg") == 0.0 and r.get("pan_deg") == 0.0 and r.get("roll_deg") == 0.0
    assert json.loads((out / "marker.json").read_text())["name"] == "pic"


def test_synth_default_marker(tmp_path):
    out = tmp_path / "ds"
    assert run_synth(["--out", str(out), "--n", "1"]) == 0
    m = read_marker_json(out / "marker.json")
    assert (m.width_m, m.height_m) == (0.40, 0.30)


@pytest.mark.parametrize("extra,message", [
    (["--n", "0"], "--n"),
    (["--hfov", "200"], "--hfov"),
    (["--width-m", "-0.4"], "--width-m"),
    (["--range-m", "3", "1"], "--range-m"),
    (["--absent-fraction", "1.5"], "--absent-fraction"),
    (["--image-size", "640by480"], "--image-size"),
])
def test_synth_bad_values(tmp_path, template, capsys, extra, message):
    base = {"--template": str(template), "--width-m": "0.4", "--height-m": "0.3", "--out": str(tmp_path / "o")}
    for i in range(0, len(extra), 2):
        base.pop(extra[i], None)
    argv = [a for kv in base.items() for a in kv] + extra
    assert run_synth(argv) == 2
    err = capsys.readouterr().err
    assert message in err
    assert not (tmp_path / "o" / "labels.jsonl").exists()


def test_synth_unreadable_template(tmp_path, capsys):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"\x89PNG garbage")
    assert run_synth(["--template", str(bad), "--width-m", "0.4", "--height-m", "0.3", "--out", str(tmp_path / "o")]) == 2
    assert "bad.png" in capsys.readouterr().err
    assert run_synth(["--template", str(tmp_path / "missing.png"), "--width-m", "0.4", "--height-m", "0.3",
                      "--out", str(tmp_path / "o")]) == 2
    assert run_synth(["--template", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "--width-m and --height-m are required" in capsys.readouterr().err


def test_synth_module_imports_without_torch():
    code = ("import sys; import markerdepth.cli.synth as s; "
            "assert 'torch' not in sys.modules and 'kornia' not in sys.modules, sorted(sys.modules)")
    subprocess.run([sys.executable, "-c", code], check=True)
