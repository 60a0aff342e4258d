"""Inputs that used to give a silent wrong answer: deep pixels, NaN pixels, string booleans in
labels, a camera that makes the range non-finite. Each must give the right answer or a clear
refusal naming the input."""
import json
import math

import cv2
import numpy as np
import pytest

from helpers import default_template, random_pose, warp_scene
from markerdepth.geometry.camera import Camera, intrinsics_from_hfov
from markerdepth.errors import ImageReadError, InputError
from markerdepth.formats.imageio import read_image, sensor_bits, to_gray_u8
from markerdepth.formats.labels import read_labels
from markerdepth.runtime.ranger import Ranger


@pytest.mark.parametrize("bits", [10, 12, 16])
def test_deep_pixels_keep_their_brightness(bits, tmp_path):
    rng = np.random.default_rng(bits)
    img8 = rng.integers(0, 256, (40, 50), np.uint8)
    deep = (img8.astype(np.uint16) << (bits - 8)) | rng.integers(0, 1 << (bits - 8), img8.shape).astype(np.uint16)
    assert sensor_bits(deep) == bits
    assert np.array_equal(to_gray_u8(deep), img8)
    cv2.imwrite(str(tmp_path / "deep.png"), deep)
    assert np.array_equal(read_image(tmp_path / "deep.png"), img8)


def test_a_nan_pixel_does_not_darken_the_frame():
    img = np.random.default_rng(0).random((30, 40)).astype(np.float32)
    ref = to_gray_u8(img.copy())
    img[3, 4] = np.nan
    out = to_gray_u8(img)
    assert out[3, 4] == 0 and np.array_equal(np.delete(out.ravel(), 3 * 40 + 4), np.delete(ref.ravel(), 3 * 40 + 4))
    with pytest.raises(ImageReadError, match="no finite pixel"):
        to_gray_u8(np.full((30, 40), np.nan, np.float32), "frame.tiff")


@pytest.mark.parametrize("line, match", [
    ({"image": "a.jpg", "absent": "false"}, "absent 'false' is not true or false"),
    ({"image": "a.jpg", "range_m": "2.0"}, "range_m '2.0' is not a number"),
    ({"image": "a.jpg", "range_m": True}, "range_m True is not a number"),
    ({"image": 5, "range_m": 2.0}, "image 5 is not a file name")])
def test_label_fields_of_the_wrong_type_are_refused_naming_the_line(tmp_path, line, match):
    f = tmp_path / "labels.jsonl"
    f.write_text(json.dumps({"image": "ok.jpg", "range_m": 1.0}) + "\n" + json.dumps(line) + "\n", encoding="utf-8")
    with pytest.raises(InputError, match=match) as e:
        read_labels(f)
    assert f"{f}:2" in str(e.value)


def test_labels_that_are_not_utf8_are_refused(tmp_path):
    f = tmp_path / "labels.jsonl"
    f.write_bytes(b'{"image": "\xff.jpg", "range_m": 1.0}\n')
    with pytest.raises(InputError, match="not UTF-8"):
        read_labels(f)


def test_a_degenerate_camera_is_refused_and_a_non_finite_range_is_never_found(tiny_model, monkeypatch):
    """A camera whose numbers are no lens's is refused naming the field; and should the model
    ever return a non-finite number, the result is not found, with the reason, and strict JSON."""
    with pytest.raises(InputError, match="fx 1e\\+39 px is no camera"):
        Camera(640, 480, 1e39, 1e39, 319.5, 239.5, source="cam.yaml")
    with pytest.raises(InputError, match="principal point"):
        Camera(640, 480, 500, 500, 1e6, 239.5)
    rng = np.random.default_rng(3)
    R, t = random_pose(rng, 0.8, 1.5, max_angle=20)
    img, _ = warp_scene(default_template(), R, t, intrinsics_from_hfov(62, 640, 480))
    r = Ranger(tiny_model, hfov_deg=62)
    assert r.range(img)["found"]
    real = r.regress

    def nan_range(corners, intrinsics):
        out = real(corners, intrinsics)
        out["range_m"] = out["range_m"] * np.nan
        return out

    monkeypatch.setattr(r, "regress", nan_range)
    res = r.range(img)
    assert not res["found"] and res["range_m"] is None and "non-finite" in res["reason"]
    json.dumps(res.to_dict(), allow_nan=False)


def test_output_paths_are_checked_before_any_work(tmp_path, capsys):
    """A path that is a file where a folder is wanted (or the reverse), or a folder that cannot
    be written: every command refuses at once, naming the option, and trains nothing."""
    import time

    from markerdepth.cli import main

    blocker = tmp_path / "a_file"
    blocker.write_text("x", encoding="utf-8")
    t0 = time.perf_counter()
    assert main(["train", "--template", "nope.png", "--width-m", "0.4", "--height-m", "0.3", "--hfov", "62",
                 "--out", str(blocker)]) == 2
    assert "--out" in capsys.readouterr().err
    assert main(["infer", "--model", "m.onnx", "--out", str(tmp_path), "x.jpg"]) == 2
    assert "is a folder" in capsys.readouterr().err
    assert main(["infer", "--model", "m.onnx", "--annotate", str(blocker), "x.jpg"]) == 2
    assert "--annotate" in capsys.readouterr().err
    assert main(["evaluate", "--tables", "t.csv", "--out", str(blocker)]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert time.perf_counter() - t0 < 10


def test_infer_batch_goes_on_past_a_missing_path_and_keeps_every_annotation(tiny_model, tmp_path):
    from markerdepth.cli import main

    rng = np.random.default_rng(5)
    R, t = random_pose(rng, 0.8, 1.5, max_angle=20)
    img, _ = warp_scene(default_template(), R, t, intrinsics_from_hfov(62, 640, 480))
    for sub, name in (("a", "x.jpg"), ("a", "x.png"), ("b", "x.jpg")):
        (tmp_path / sub).mkdir(exist_ok=True)
        cv2.imwrite(str(tmp_path / sub / name), img)
    out, ann = tmp_path / "r.jsonl", tmp_path / "ann"
    inputs = [str(tmp_path / "a" / "x.jpg"), str(tmp_path / "nope.jpg"), str(tmp_path / "a" / "x.png"),
              str(tmp_path / "b" / "x.jpg")]
    assert main(["infer", "--model", str(tiny_model), "--hfov", "62", "--out", str(out), "--annotate", str(ann),
                 *inputs]) == 0
    rows = [json.loads(x) for x in out.read_text().splitlines()]
    assert [r["image"] for r in rows] == inputs and "error" in rows[1] and not rows[1]["found"]
    assert sum(r["found"] for r in rows) == 3
    assert len(list(ann.iterdir())) == 3  # one annotated copy each, none overwritten
    assert not (tmp_path / "r.jsonl.partial").exists()


def test_a_results_file_another_run_is_writing_is_refused(tiny_model, tmp_path, capsys):
    from markerdepth.cli import main

    out = tmp_path / "r.jsonl"
    out.write_text("old\n", encoding="utf-8")
    (tmp_path / "r.jsonl.partial").write_text("", encoding="utf-8")
    assert main(["infer", "--model", str(tiny_model), "--hfov", "62", "--out", str(out), str(tmp_path)]) == 2
    assert "another run" in capsys.readouterr().err and out.read_text() == "old\n"


@pytest.mark.parametrize("opt, val, match", [("--epochs", "0", "--epochs 0"), ("--patch-steps", "10", "--patch-steps"),
                                             ("--proposer-scenes", "200", "fewer than 20 training steps")])
def test_train_refuses_numbers_that_would_crash_later(tmp_path, capsys, opt, val, match):
    from markerdepth.cli import main

    from helpers import DEFAULT_MARKER

    extra = ["--proposer-epochs", "1"] if opt == "--proposer-scenes" else []
    assert main(["train", "--template", str(DEFAULT_MARKER), "--width-m", "0.4", "--height-m", "0.3", "--hfov", "62",
                 "--out", str(tmp_path / "run"), opt, val, *extra]) == 2
    assert match in capsys.readouterr().err


def test_training_refuses_an_unknown_precision_before_any_work(tmp_path):
    from markerdepth.errors import InputError
    from markerdepth.formats.labels import MarkerSpec
    from markerdepth.training.pipeline import TrainOptions, run_training

    from helpers import default_template

    with pytest.raises(InputError, match="precision 'int4'"):
        run_training(TrainOptions(template_bgr=default_template(), marker=MarkerSpec("m", 0.4, 0.3),
                                  out_dir=tmp_path / "run", hfov_deg=62.0, precision="int4"))
    with pytest.raises(InputError, match="--no-proposer"):  # int8 of no networks: refused, not silently fp32
        run_training(TrainOptions(template_bgr=default_template(), marker=MarkerSpec("m", 0.4, 0.3),
                                  out_dir=tmp_path / "run", hfov_deg=62.0, precision="int8", proposer=False))
    assert not (tmp_path / "run").exists()


def test_training_refuses_an_unknown_proposer_init_before_any_work(tmp_path):
    from markerdepth.errors import InputError
    from markerdepth.formats.labels import MarkerSpec
    from markerdepth.training.detector_nets import ProposerOptions
    from markerdepth.training.pipeline import TrainOptions, run_training

    from helpers import default_template

    with pytest.raises(InputError, match="proposer init 'imagenet'"):
        run_training(TrainOptions(template_bgr=default_template(), marker=MarkerSpec("m", 0.4, 0.3),
                                  out_dir=tmp_path / "run", hfov_deg=62.0,
                                  proposer_options=ProposerOptions(init="imagenet")))
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("areas", [(1e-300, 1e300, 5.0), (1e-300, 1e-299, 1e300, 1e301)])
def test_baseline_fit_with_extreme_areas_answers_or_says_why(tmp_path, capsys, areas):
    from markerdepth.cli import main

    f = tmp_path / "t.csv"
    f.write_text("area_px,distance_m\n" + "".join(f"{a},{i + 1}\n" for i, a in enumerate(areas)), encoding="utf-8")
    rc = main(["baseline", "fit", str(f)])
    err = capsys.readouterr().err
    assert rc in (0, 2) and "Traceback" not in err
    if rc == 2:
        assert str(f) in err or "power fit" in err


def test_evaluate_with_every_image_missing_fails(tiny_model, tmp_path, capsys):
    from markerdepth.cli import main

    lab = tmp_path / "labels.jsonl"
    lab.write_text("".join(json.dumps({"image": f"gone{i}.jpg", "range_m": 1.0}) + "\n" for i in range(3)),
                   encoding="utf-8")
    assert main(["evaluate", "--model", str(tiny_model), "--hfov", "62", "--labels", str(lab),
                 "--out", str(tmp_path / "rep")]) == 2
    assert "none of its 3 images could be read" in capsys.readouterr().err


@pytest.mark.parametrize("ext", [".tiff", ".bmp", ".webp", ".pgm", ".png", ".jpg", ".jp2", ".gif", ".ras", ".hdr",
                                 ".pfm"])
def test_image_size_is_read_from_the_header_for_every_common_format(tmp_path, ext):
    """The 100 MP limit is checked before decoding: the header's size must be right."""
    from markerdepth.formats.imageio import header_size

    img = np.random.default_rng(0).integers(0, 255, (37, 53), np.uint8)
    f = tmp_path / f"x{ext}"
    bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    cv2.imwrite(str(f), img if ext == ".pgm" else bgr.astype(np.float32) / 255 if ext in (".hdr", ".pfm") else bgr)
    assert header_size(np.fromfile(str(f), np.uint8)) == (53, 37)


def _huge(ext: str) -> bytes:
    """A small file of ``ext`` whose header claims 20000 x 20000 px (400 MP)."""
    import struct

    img = np.zeros((37, 53, 3), np.uint8)
    if ext == ".jpg":  # a frame header pushed beyond 64 KB by an APP segment (EXIF with a thumbnail, say)
        data = cv2.imencode(".jpg", img)[1].tobytes()
        app = b"\xff\xe1" + struct.pack(">H", 65000) + bytes(64998)
        i = data.find(b"\xff\xc0")
        data = data[:2] + app + app + data[2:i + 5] + struct.pack(">HH", 20000, 20000) + data[i + 9:]
        return data
    if ext == ".gif":
        return b"GIF89a" + struct.pack("<HH", 20000, 20000) + bytes(20)
    if ext == ".ras":
        return b"\x59\xa6\x6a\x95" + struct.pack(">IIIIIII", 20000, 20000, 24, 0, 1, 0, 0)
    if ext == ".pfm":
        return b"PF\n20000 20000\n-1\n" + bytes(64)
    if ext == ".hdr":
        return b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 20000 +X 20000\n" + bytes(64)
    if ext == ".jp2":
        data = cv2.imencode(".jp2", img)[1].tobytes()
        i = data.find(b"ihdr")
        return data[:i + 4] + struct.pack(">II", 20000, 20000) + data[i + 12:]
    if ext == ".exr":  # magic, version, one attribute: dataWindow box2i (0, 0)-(19999, 19999)
        return (b"\x76\x2f\x31\x01" + struct.pack("<I", 2) + b"dataWindow\x00box2i\x00" + struct.pack("<I", 16)
                + struct.pack("<iiii", 0, 0, 19999, 19999) + b"\x00")
    raise ValueError(ext)


@pytest.mark.parametrize("ext", [".jpg", ".gif", ".ras", ".pfm", ".hdr", ".jp2", ".exr"])
def test_a_small_file_of_a_huge_image_is_refused_before_decoding(tmp_path, ext):
    """Every format OpenCV reads: a header claiming 400 MP is refused by size, not decoded (a JPEG
    whose frame header lies beyond the first 64 KB included)."""
    f = tmp_path / f"huge{ext}"
    f.write_bytes(_huge(ext))
    with pytest.raises(ImageReadError, match="20000x20000 px, above the 100 MP limit"):
        read_image(f)


def test_a_small_tiff_of_a_huge_image_is_refused_before_decoding(tmp_path):
    """A TIFF header claiming 20000 x 20000 px (400 MP) in a file of a few bytes: refused by size,
    not decoded."""
    import struct

    ifd = [(256, 4, 1, 20000), (257, 4, 1, 20000), (258, 3, 1, 8), (259, 3, 1, 1), (262, 3, 1, 1), (273, 4, 1, 8),
           (277, 3, 1, 1), (278, 4, 1, 20000), (279, 4, 1, 400_000_000)]
    body = struct.pack("<H", len(ifd)) + b"".join(struct.pack("<HHII", *e) for e in ifd) + struct.pack("<I", 0)
    data = b"II*\x00" + struct.pack("<I", 8) + body
    f = tmp_path / "huge.tif"
    f.write_bytes(data)
    with pytest.raises(ImageReadError, match="20000x20000 px, above the 100 MP limit"):
        read_image(f)


# ---------------------------------------------------------------- round 27: a helper's audit
def _scene(seed=0, shape=(60, 80)):
    return np.random.default_rng(seed).random(shape).astype(np.float32)


def test_a_float_frame_overshooting_one_keeps_its_brightness():
    """A 0-1 frame resampled by a cubic filter reaches about 1.1; it was read as 0-255 (black)."""
    g = _scene()
    ref = to_gray_u8(g)
    over = g * np.float32(1.09)  # as a cubic resize overshoots
    assert abs(float(to_gray_u8(over).mean()) - 1.09 * float(ref.mean())) < 2.0
    assert (to_gray_u8(over)[over > 1.0] == 255).all() and (over > 1.0).any()  # the overshoot clipped to white
    for top in (255.0, 4095.0, 65535.0):  # 0-255 floats, a 12-bit and a 16-bit sensor's range as floats
        assert abs(float(to_gray_u8(g * np.float32(top)).mean()) - float(ref.mean())) < 1.0, top
    with pytest.raises(ImageReadError, match=r"frame.exr: float pixel values up to"):
        to_gray_u8(g * np.float32(1e7), "frame.exr")


def test_an_8bit_frame_copied_into_16_bits_is_not_darkened():
    img8 = (np.random.default_rng(1).random((40, 50)) * 255).astype(np.uint8)
    assert sensor_bits(img8.astype(np.uint16)) == 8
    np.testing.assert_array_equal(to_gray_u8(img8.astype(np.uint16)), img8)


@pytest.mark.parametrize("field, value, match", [
    ("view_angle_deg", True, "view_angle_deg: True is not a number"),
    ("view_angle_deg", "10", "view_angle_deg: '10' is not a number"),
    ("fx", "532.5", "fx: '532.5' is not a number"), ("fx", -5.0, "fx: -5.0 must be a positive"),
    ("width", "640", "width .*'640' is not a whole number"),
    ("corners_px", "[[1,2],[3,4],[5,6],[7,8]]", "corners_px"), ("corners_px", [[1, 2], [3, 4], [5, 6]], "4 x 2"),
    ("corners_px", [[1, 2], [3, True], [5, 6], [7, 8]], "corners_px"), ("dist", "0.1", "dist '0.1'"),
    ("dist", [0.1, "0"], "dist")])
def test_the_conventions_label_fields_are_typed(tmp_path, field, value, match):
    f = tmp_path / "labels.jsonl"
    f.write_text(json.dumps({"image": "a.jpg", "range_m": 1.0}) + "\n"
                 + json.dumps({"image": "b.jpg", "range_m": 1.0, field: value}) + "\n", encoding="utf-8")
    with pytest.raises(InputError, match=match) as e:
        read_labels(f)
    assert f"{f}:2" in str(e.value)


def test_labels_json_lines_keep_u2028_refuse_duplicate_keys_and_drop_a_bom(tmp_path):
    f = tmp_path / "labels.jsonl"
    f.write_text("\ufeff" + json.dumps({"image": "a.jpg", "range_m": 1.0, "note": "a\u2028b"}, ensure_ascii=False)
                 + "\n" + json.dumps({"image": "b.jpg", "range_m": 2.0, "unknown_key": [1]}) + "\n", encoding="utf-8")
    recs = read_labels(f)
    assert [r.range_m for r in recs] == [1.0, 2.0] and recs[0].get("note") == "a\u2028b"
    assert recs[1].get("unknown_key") == [1]  # the conventions: unknown keys are kept
    f.write_text('{"image": "a.jpg", "range_m": 1.0, "range_m": 9.0}\n', encoding="utf-8")
    with pytest.raises(InputError, match=r":1: key 'range_m' is given twice"):
        read_labels(f)
    f.write_text('{"image": "a.jpg", "range_m": NaN}\n', encoding="utf-8")
    with pytest.raises(InputError, match="NaN is not a JSON number"):
        read_labels(f)


@pytest.mark.parametrize("text, match", [
    ('{"width": 640, "height": 480, "fx": 500, "fy": 500, "cx": 320, "cy": 240, "dist": true}', "distortion"),
    ('{"width": 640, "height": 480, "fx": 500, "fy": 500, "cx": 320, "cy": 240, "dist": false}', "distortion"),
    ('{"width": 640, "height": 480, "fx": 500, "fy": 500, "cx": 320, "cy": 240, "dist": ["0.1", 0]}', "distortion"),
    ('{"width": 640, "height": 480, "fx": "500", "fy": 500, "cx": 320, "cy": 240}', "fx: '500' is not a number"),
    ('{"width": 640, "height": 480, "fx": 500, "fy": 500, "cx": 320, "cy": 240, "fz": 1}', "unknown key 'fz'"),
    ('{"width": 640, "height": 480, "fx": 500, "fx": 600, "fy": 500, "cx": 320, "cy": 240}', "'fx' is given twice"),
    ("[1, 2, 3]", "expected a JSON object, got a list"), ("", "empty"),
    ("just some words\n", "not a YAML, JSON or XML camera file"),
    ("image_width: '640'\nimage_height: 480\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
     "  data: [500, 0, 320, 0, 500, 240, 0, 0, 1]\n", "image_width is not a number"),
    ("image_width: 640\nimage_height: 480\ndistortion_model: 5\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
     "  data: [500, 0, 320, 0, 500, 240, 0, 0, 1]\n", "distortion_model is not a name")])
def test_camera_files_refuse_what_they_would_misread(tmp_path, text, match):
    from markerdepth.geometry.camera import load_camera_file

    f = tmp_path / ("cam.yaml" if "image_width" in text or "words" in text else "cam.json")
    f.write_text(text, encoding="utf-8")
    with pytest.raises(InputError, match=match) as e:
        load_camera_file(f)
    assert str(f) in str(e.value)


def _room(tmp_path, obj, raw=None):
    f = tmp_path / "room.json"
    f.write_text(raw if raw is not None else json.dumps(obj), encoding="utf-8")
    return f


@pytest.mark.parametrize("marker, top, match", [
    ({"position_m": [True, False, 1.5]}, {}, r"position_m: expected numbers, got \[True, False, 1.5\]"),
    ({"position_m": ["0", "0", "1.5"]}, {}, "position_m: expected numbers"),
    ({"position_m": [0, 0, 1.5], "normal": [0, 1, 0], "rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}, {},
     "normal .* and rotation disagree by 90.0 degrees"),
    ({"position_m": [0, 0, 1.5], "rotation": [["1", 0, 0], [0, 1, 0], [0, 0, 1]]}, {}, "rotation: expected numbers"),
    ({"position_m": [0, 0, 1.5], "normals": [0, 1, 0]}, {}, "unknown key 'normals'; did you mean 'normal'"),
    ({"position_m": [0, 0, 1.5]}, {"camera_heigth_m": 1.2}, "unknown key 'camera_heigth_m'; did you mean 'camera_height_m'"),
    ({"position_m": [0, 0, 1.5]}, {"camera_height_m": "1.2"}, "camera_height_m: '1.2' is not a number")])
def test_room_maps_refuse_what_they_would_misread(tmp_path, marker, top, match):
    from markerdepth.apps.locate import read_room_map

    with pytest.raises(InputError, match=match):
        read_room_map(_room(tmp_path, {"markers": [{"name": "clock", **marker}], **top}))


def test_room_map_duplicate_keys_and_agreeing_rotation_and_normal(tmp_path):
    from markerdepth.apps.locate import read_room_map

    with pytest.raises(InputError, match="'position_m' is given twice"):
        read_room_map(_room(tmp_path, None, '{"markers": [{"name": "c", "position_m": [0, 0, 1], "position_m": [9, 9, 9]}]}'))
    rot = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # its face normal -R[:, 2] = [0, -1, 0]... as the map's normal says
    room = read_room_map(_room(tmp_path, {"markers": [{"name": "c", "position_m": [0, 0, 1], "rotation": rot,
                                                       "normal": [0, -1, 0]}]}))
    np.testing.assert_allclose(room.markers[0].normal, [0, -1, 0])


def test_marker_json_fit_coefficients_and_angles_refuse_bools_and_strings(tmp_path):
    from markerdepth.analysis.baselines import CurveFit
    from markerdepth.formats.labels import read_marker_json
    from markerdepth.geometry.camera import check_hfov

    m = tmp_path / "marker.json"
    for obj, match in (({"name": "m", "width_m": 0.4, "height_m": True}, "True is not a number"),
                       ({"name": "m", "width_m": "0.4", "height_m": 0.3}, "'0.4' is not a number"),
                       ([0.4, 0.3], "expected a JSON object")):
        m.write_text(json.dumps(obj), encoding="utf-8")
        with pytest.raises(InputError, match=match):
            read_marker_json(m)
    m.write_bytes(b'{"name": "\xff", "width_m": 0.4, "height_m": 0.3}')
    with pytest.raises(InputError, match="not UTF-8"):
        read_marker_json(m)
    with pytest.raises(InputError, match="b: '-0.5' is not a number"):
        CurveFit.from_json({"curve": "power", "a": 1.0, "b": "-0.5", "c": 0.0})
    for bad in (True, "62"):
        with pytest.raises(InputError, match="is not a number of degrees"):
            check_hfov(bad)


def test_a_power_fit_that_overflows_is_refused_not_infinite():
    from markerdepth.analysis.baselines import FitError, fit_power

    with pytest.raises(FitError, match="overflow"):
        fit_power([1e-320, 2e-320, 3e-320], [4.0, 3.0, 2.0])  # subnormal areas (the audit's table)


def test_an_output_over_an_input_a_device_an_empty_path_or_a_folder_is_refused(tmp_path):
    from markerdepth.atomic import check_output_file

    img = tmp_path / "a.jpg"
    img.write_bytes(b"\xff\xd8 not really")
    with pytest.raises(InputError, match="is one of the inputs"):
        check_output_file(img, inputs=[tmp_path / "b.jpg", img])
    with pytest.raises(InputError, match="is one of the inputs"):  # the same file by another name
        check_output_file(tmp_path / "." / "a.jpg", inputs=[img])
    with pytest.raises(InputError, match="not a regular file"):
        check_output_file("/dev/null")
    with pytest.raises(InputError, match="an empty path"):
        check_output_file("")
    with pytest.raises(InputError, match="ends in a path separator"):
        check_output_file(f"{tmp_path}/new/sub/")
    assert check_output_file(tmp_path / "res.jsonl", inputs=[img]) == tmp_path / "res.jsonl"


def test_infer_refuses_to_write_its_results_over_an_input(tmp_path, capsys):
    from markerdepth.cli import main
    from markerdepth.export.onnx_export import export_physics_model

    from helpers import default_template

    model = export_physics_model(default_template(), "m", 0.4, 0.3, tmp_path / "m.onnx")
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.zeros((40, 40), np.uint8))
    before = img.read_bytes(), model.read_bytes()
    for out in (img, model):
        assert main(["infer", "--model", str(model), "--hfov", "62", "--out", str(out), str(img)]) == 2
        assert "is one of the inputs" in capsys.readouterr().err
    assert (img.read_bytes(), model.read_bytes()) == before


def test_a_folder_that_cannot_be_listed_is_one_error_of_the_batch(tmp_path, monkeypatch):
    import os
    from pathlib import Path

    from markerdepth.formats.labels import expand_image_inputs

    good = tmp_path / "ok.png"
    cv2.imwrite(str(good), np.zeros((40, 40), np.uint8))
    locked = tmp_path / "locked"
    locked.mkdir()
    real_iterdir, real_listdir = Path.iterdir, os.listdir

    def iterdir(self):
        if self == locked:
            raise PermissionError(13, "Permission denied")
        return real_iterdir(self)

    def listdir(p):
        if Path(p) == locked:
            raise PermissionError(13, "Permission denied")
        return real_listdir(p)

    monkeypatch.setattr(Path, "iterdir", iterdir)
    monkeypatch.setattr(os, "listdir", listdir)
    assert expand_image_inputs([good, locked], keep_missing=True) == [good, locked]
    with pytest.raises(ImageReadError, match="locked: a folder that cannot be listed"):
        read_image(locked)
    with pytest.raises(InputError, match="locked: the folder cannot be listed"):
        expand_image_inputs([locked])
    from markerdepth.formats.video import open_frames

    with pytest.raises(InputError, match="locked: the folder cannot be listed"):
        open_frames(locked)


def test_an_evaluation_of_absent_scenes_only_writes_its_report_without_plots(tiny_model, tmp_path, capsys):
    """Every line ``absent``: no range to plot (a log axis of nothing crashed after half the
    report was written); the numbers, the table and the report say so, and no plot is left."""
    pytest.importorskip("matplotlib")
    from markerdepth.cli import main

    lab = tmp_path / "labels.jsonl"
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"empty{i}.png"), np.full((120, 160, 3), 90 + 20 * i, np.uint8))
    lab.write_text("".join(json.dumps({"image": f"empty{i}.png", "absent": True}) + "\n" for i in range(3)),
                   encoding="utf-8")
    rep = tmp_path / "rep"
    assert main(["evaluate", "--model", str(tiny_model), "--hfov", "62", "--labels", str(lab), "--out", str(rep)]) == 0
    assert "Traceback" not in capsys.readouterr().err
    assert json.loads((rep / "metrics.json").read_text())["plots"] is False and not list(rep.glob("*.png"))
    assert "No plots: no labelled range" in (rep / "report.md").read_text()


def test_seeds_threads_and_backgrounds_are_refused_up_front(tmp_path, capsys):
    from markerdepth.cli import main
    from markerdepth.formats.labels import MarkerSpec
    from markerdepth.runtime.threads import check_threads
    from markerdepth.training.pipeline import TrainOptions, run_training

    from helpers import default_template

    with pytest.raises(SystemExit):
        main(["synth", "--out", str(tmp_path / "syn"), "--n", "2", "--seed", "-1"])
    assert "--seed: -1 is outside" in capsys.readouterr().err and not (tmp_path / "syn").exists()
    for bad in (0, -4, 100000, None, 2.0, True):
        with pytest.raises(InputError, match="threads"):
            check_threads(bad)
    assert check_threads(np.int64(2)) == 2
    with pytest.raises(InputError, match="--backgrounds: .*nowhere is not a folder"):
        run_training(TrainOptions(template_bgr=default_template(), marker=MarkerSpec("m", 0.4, 0.3),
                                  out_dir=tmp_path / "run", hfov_deg=62.0, background_dir=str(tmp_path / "nowhere")))
    assert not (tmp_path / "run").exists()


def test_the_python_api_refuses_bad_arguments_clearly(tmp_path):
    from markerdepth.export.onnx_export import export_physics_model

    from helpers import default_template

    model = export_physics_model(default_template(), "m", 0.4, 0.3, tmp_path / "m.onnx")
    for kw, match in ((dict(threads=None), "threads"), (dict(camera={"fx": 1}), "camera: expected a Camera"),
                      (dict(hfov_deg=True), "not a number of degrees")):
        with pytest.raises(InputError, match=match):
            Ranger(model, **kw)
    r = Ranger(model, hfov_deg=62.0)
    with pytest.raises(InputError, match="track hint"):
        r.set_track_hint([1, 2, 3])
    r.set_track_hint(np.zeros((4, 2), np.float32) + [[0, 0], [9, 0], [9, 9], [0, 9]])
    r.set_track_hint(None)
    huge = np.broadcast_to(np.zeros((1, 1), np.uint8), (10_001, 10_001))  # 100 MP and more, no memory
    with pytest.raises(InputError, match="frame.npy: 10001x10001 px is above the 100 MP limit"):
        r.range(huge, name="frame.npy")
    from markerdepth.errors import ModelFileError

    with pytest.raises(ModelFileError, match="is a folder, not a model file"):
        Ranger(tmp_path, hfov_deg=62.0)


def test_a_frame_too_small_for_the_learned_detector_is_named(tiny_learned_model):
    r = Ranger(tiny_learned_model, hfov_deg=62.0)
    with pytest.raises(InputError, match="small.png: 20x24 px is too small for the learned detector"):
        r.range(np.zeros((24, 20, 3), np.uint8), name="small.png")


def test_locate_and_export_refuse_an_output_over_their_inputs(tmp_path, capsys):
    from markerdepth.cli import main

    img = tmp_path / "view.png"
    cv2.imwrite(str(img), np.zeros((40, 40), np.uint8))
    room = _room(tmp_path, {"markers": [{"name": "m", "position_m": [0, 0, 1], "model": "m.onnx"}]})
    ckpt = tmp_path / "run" / "checkpoint.pt"
    ckpt.parent.mkdir()
    ckpt.write_bytes(b"not really a checkpoint")
    model = tmp_path / "m.onnx"
    model.write_bytes(b"not really a model")
    before = {p: p.read_bytes() for p in (img, room, ckpt, model)}
    for argv in (["locate", str(img), "--map", str(room), "--hfov", "62", "--out", str(img)],
                 ["locate", str(img), "--map", str(room), "--hfov", "62", "--out", str(room)],
                 ["locate", str(img), "--map", str(room), "--hfov", "62", "--out", str(model)],  # the map's model
                 ["export", str(ckpt.parent), "--out", str(ckpt)]):
        assert main(argv) == 2, argv
        assert "is one of the inputs" in capsys.readouterr().err, argv
    assert {p: p.read_bytes() for p in before} == before


def test_a_track_hint_takes_opencv_and_flat_corner_shapes(tmp_path):
    from markerdepth.export.onnx_export import export_physics_model

    from helpers import default_template

    r = Ranger(export_physics_model(default_template(), "m", 0.4, 0.3, tmp_path / "m.onnx"), hfov_deg=62.0)
    quad = np.array([[0, 0], [9, 0], [9, 9], [0, 9]], np.float32)
    for shape in ((4, 2), (4, 1, 2), (8,)):
        r.set_track_hint(quad.reshape(shape))
        np.testing.assert_array_equal(r._hint, quad)
    with pytest.raises(InputError, match=r"shape \(3, 2\)"):
        r.set_track_hint(quad[:3])


def test_json_numbers_python_cannot_hold_are_refused_by_name(tmp_path):
    f = tmp_path / "labels.jsonl"
    f.write_text('{"image": "a.jpg", "range_m": 1.0, "depth_m": 1' + "0" * 400 + "}\n", encoding="utf-8")
    with pytest.raises(InputError, match=r":1: depth_m: .* is not finite"):
        read_labels(f)
    f.write_text('{"image": "a.jpg", "range_m": 1' + "0" * 5000 + "}\n", encoding="utf-8")
    with pytest.raises(InputError, match=r":1: cannot be read as JSON"):
        read_labels(f)


# ---------------------------------------------------------------- round 27: the second audit
def test_a_corrupt_frame_in_a_video_is_that_frames_error_not_the_end(tmp_path):
    from markerdepth.formats.video import open_frames

    rng = np.random.default_rng(0)
    path = tmp_path / "v.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (96, 64))
    for _ in range(10):
        vw.write((rng.random((64, 96, 3)) * 255).astype(np.uint8))
    vw.release()
    data = bytearray(path.read_bytes())
    starts = [i for i in range(len(data) - 3) if data[i:i + 3] == b"\xff\xd8\xff"]  # each frame's JPEG
    assert len(starts) == 10
    data[starts[4]:starts[4] + 400] = bytes(400)
    bad = tmp_path / "bad.avi"
    bad.write_bytes(bytes(data))
    src = open_frames(bad)
    frames = list(src)
    assert [f.index for f in frames] == list(range(10)) and not src.ended_early
    assert [f.index for f in frames if f.image is None] == [4] and "cannot be decoded" in frames[4].error
    cut = tmp_path / "cut.avi"  # a truncated file: its missing tail ends the video, reported as such
    cut.write_bytes(bytes(data[:starts[7]]))
    src = open_frames(cut)
    frames = list(src)
    assert src.ended_early and [f.index for f in frames if f.image is None] == [4] and len(frames) < 10


def _no_work(*_a, **_k):
    raise AssertionError("the work started: the bad argument was not refused up front")


def test_synth_refuses_a_folder_holding_a_dataset_or_its_own_inputs(tmp_path, capsys, monkeypatch):
    from markerdepth.cli import main

    monkeypatch.setattr("markerdepth.data_gen.dataset.write_synth_dataset", _no_work)  # a revert fails, not renders
    out = tmp_path / "set"
    out.mkdir()
    (out / "labels.jsonl").write_text('{"image": "scene_00000.jpg", "range_m": 9.3}\n', encoding="utf-8")
    assert main(["synth", "--out", str(out), "--n", "1"]) == 2
    assert "already holds a dataset" in capsys.readouterr().err
    tpl = tmp_path / "mine" / "template.png"
    tpl.parent.mkdir()
    cv2.imwrite(str(tpl), (np.random.default_rng(0).random((60, 80, 3)) * 255).astype(np.uint8))
    before = tpl.read_bytes()
    assert main(["synth", "--template", str(tpl), "--width-m", "0.4", "--height-m", "0.3", "--out", str(tpl.parent),
                 "--n", "1"]) == 2
    assert "is the folder of an input" in capsys.readouterr().err and tpl.read_bytes() == before
    assert main(["synth", "--out", "", "--n", "1"]) == 2
    assert "an empty path" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path / "x"), "--n", "99999999999999999999"]) == 2
    assert "--n" in capsys.readouterr().err and not (tmp_path / "x").exists()


def test_a_template_with_transparent_pixels_is_refused(tmp_path):
    from markerdepth.formats.imageio import read_template

    img = np.full((40, 50, 4), 200, np.uint8)
    img[..., 3] = 255
    cv2.imwrite(str(tmp_path / "opaque.png"), img)
    assert read_template(tmp_path / "opaque.png").shape == (40, 50, 3)
    img[:5, :, 3] = 0
    cv2.imwrite(str(tmp_path / "logo.png"), img)
    with pytest.raises(ImageReadError, match=r"logo.png: 250 of its 2000 pixels \(12.5 %\) are transparent"):
        read_template(tmp_path / "logo.png")
    deep = np.zeros((40, 50, 4), np.uint16)
    deep[..., :3], deep[..., 3] = 30000, 65535  # 16-bit, opaque
    cv2.imwrite(str(tmp_path / "deep.png"), deep)
    assert read_template(tmp_path / "deep.png").shape == (40, 50, 3)
    deep[..., 3] = 4095  # 16-bit colour, alpha 6 %: transparent, whatever the alpha's own maximum
    cv2.imwrite(str(tmp_path / "faint.png"), deep)
    with pytest.raises(ImageReadError, match=r"2000 of its 2000 pixels \(100.0 %\)"):
        read_template(tmp_path / "faint.png")
    deep[..., :3], deep[..., 3] = 120, 255  # 8-bit values in a 16-bit PNG: opaque at 255, colour kept
    cv2.imwrite(str(tmp_path / "copy.png"), deep)
    assert (read_template(tmp_path / "copy.png") == 120).all()
    deep[..., 3] = 65535  # 8-bit colour, a 16-bit opaque alpha: the colour's scale, not the alpha's (was black)
    cv2.imwrite(str(tmp_path / "mixed.png"), deep)
    assert (read_template(tmp_path / "mixed.png") == 120).all()


def test_evaluate_and_track_refuse_an_output_folder_that_is_an_input_folder(tmp_path, capsys):
    from markerdepth.cli import main

    lab = tmp_path / "test" / "labels.jsonl"
    lab.parent.mkdir()
    lab.write_text('{"image": "a.jpg", "range_m": 1.0}\n', encoding="utf-8")
    assert main(["evaluate", "--model", "m.onnx", "--labels", str(lab), "--out", str(lab.parent)]) == 2
    assert "is the folder of an input" in capsys.readouterr().err
    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "f0.png"), np.zeros((40, 40, 3), np.uint8))
    assert main(["track", "--model", "m.onnx", "--hfov", "62", str(frames), "--out", str(frames)]) == 2
    assert "is the folder of an input" in capsys.readouterr().err
    assert main(["track", "--model", "m.onnx", "--hfov", "62", str(frames), "--out", ""]) == 2
    assert "an empty path" in capsys.readouterr().err
    assert sorted(p.name for p in frames.iterdir()) == ["f0.png"]


def test_train_refuses_ranges_it_cannot_render_and_absurd_worker_counts_up_front(tmp_path, capsys, monkeypatch):
    from markerdepth.cli import main
    from markerdepth.formats.labels import MarkerSpec
    from markerdepth.training import detector_nets
    from markerdepth.training.pipeline import TrainOptions, run_training

    from helpers import default_template

    class NoPool:  # a worker pool started from a bad configuration respawns its workers forever: never start one
        def Pool(self, *a, **k):
            _no_work()

    monkeypatch.setattr(detector_nets.mp, "get_context", lambda *_: NoPool())
    for rng, match in (((1.0, math.inf), "range_m"), ((1e6, 1e7), "cannot place")):
        with pytest.raises(InputError, match=match):
            run_training(TrainOptions(template_bgr=default_template(), marker=MarkerSpec("m", 0.4, 0.3),
                                      out_dir=tmp_path / "run", hfov_deg=62.0, range_m=rng))
    # each pool checks its own scenes before it starts (the pipeline's check covers only its base scenes)
    from markerdepth.data_gen.render import SceneConfig

    with pytest.raises(InputError, match="cannot place"):
        detector_nets.render_scenes(default_template(), 0.4, 0.3, SceneConfig(image_size=(320, 240), range_m=(1e6, 1e7)),
                                    4, 0, workers=2)
    cfg = detector_nets.proposer_scene_config(SceneConfig(hfov_deg=(1.2, 1.2)), (320, 240), 1.2,
                                              detector_nets.ProposerOptions())
    assert cfg.hfov_deg == (1.0, 1.5)  # a valid --hfov 1.2 spread within the renderer's range, not to 0.9
    assert not (tmp_path / "run").exists()
    monkeypatch.setattr("markerdepth.training.pipeline.run_training", _no_work)  # a revert fails, not spawns
    tpl = tmp_path / "t.png"
    cv2.imwrite(str(tpl), default_template())
    assert main(["train", "--template", str(tpl), "--width-m", "0.4", "--height-m", "0.3", "--hfov", "62",
                 "--out", str(tmp_path / "r2"), "--workers", "100000"]) == 2
    assert "--workers 100000" in capsys.readouterr().err


def test_the_regressor_and_detector_api_refuse_what_they_would_misread(tmp_path):
    from markerdepth.export.onnx_export import export_physics_model

    from helpers import default_template

    r = Ranger(export_physics_model(default_template(), "m", 0.4, 0.3, tmp_path / "m.onnx"), hfov_deg=62.0)
    k = r.intrinsics(640, 480)
    quad = np.array([[300.0, 200.0], [360.0, 200.0], [360.0, 245.0], [300.0, 245.0]])
    good = float(r.regress(quad, k)["range_m"][0])
    assert 0.5 < good < 10
    for corners, intr, match in ((quad.astype(str), k, "expected numbers"), (np.ones((4, 2)), k, "has no area"),
                                 (np.ones((4, 4)), k, r"got shape \(4, 4\)"), (quad, -k, "must be positive"),
                                 (np.full((4, 2), np.nan), k, "finite"), (quad, k[:3], "intrinsics"),
                                 (quad.tolist(), [True, 500.0, 320.0, 240.0], "expected numbers")):
        with pytest.raises(InputError, match=match):
            r.regress(corners, intr)
    for img in (None, "frame.png", np.zeros(10, np.uint8), np.zeros((2, 3, 4, 5), np.uint8)):
        with pytest.raises(InputError):
            r.detect(img)
    with pytest.raises(InputError, match="check_shape"):
        Ranger(tmp_path / "m.onnx", hfov_deg=62.0, check_shape="no")
    with pytest.raises(InputError, match="model: expected a model file's path"):
        Ranger(None)


def test_locate_refuses_impossible_or_mistyped_observations_and_flags_ranges_that_cannot_hold():
    from markerdepth.apps.locate import Observation, locate_camera, observation_from_result, parse_room_map

    room = parse_room_map({"markers": [{"name": n, "position_m": p} for n, p in
                                       (("a", [0, 0, 1]), ("b", [4, 0, 1]), ("c", [0, 4, 1]))]})
    res = locate_camera(room, [Observation(n, 0.1, 0.01) for n in "abc"])  # 0.1 m from markers 4 m apart
    assert res.consistent is False and "cannot all hold" in res.notes[-1]
    level = parse_room_map({"markers": [{"name": n, "position_m": p} for n, p in
                                        (("a", [0, 0, 1]), ("b", [4, 0, 1]), ("c", [0, 4, 1]))], "camera_height_m": 0.0})
    ok = locate_camera(level, [Observation("a", float(np.linalg.norm([2, 2, -1])), 0.01),  # ranges of (2, 2, 0)
                               Observation("b", float(np.linalg.norm([-2, 2, -1])), 0.01),
                               Observation("c", float(np.linalg.norm([2, -2, -1])), 0.01)])
    assert ok.consistent and np.allclose(ok.position, [2, 2, 0], atol=1e-3)
    for kw, match in ((dict(range_m=-2.0), "range_m: -2.0 must be a positive"), (dict(range_m=True), "True is not"),
                      (dict(range_sigma_m=0.0), "range_sigma_m"), (dict(rotation=5 * np.eye(3)), "not a rotation")):
        with pytest.raises(InputError, match=match):
            Observation(**{"name": "a", "range_m": 2.0, "range_sigma_m": 0.02, **kw})
    with pytest.raises(InputError, match="'a' is seen twice"):
        locate_camera(room, [Observation("a", 2.0, 0.02)] * 2 + [Observation("b", 2.0, 0.02)])
    with pytest.raises(InputError, match="angle_sigma_rad"):
        locate_camera(room, [Observation(n, 3.0, 0.02) for n in "abc"], angle_sigma_rad=0.0)
    with pytest.raises(InputError, match="found 'false' is not true or false"):
        observation_from_result("a", {"found": "false", "range_m": 2.0})
    with pytest.raises(InputError, match="range_m: '2.5' is not a number"):
        observation_from_result("a", {"found": True, "range_m": "2.5"})


def test_track_path_refuses_mistyped_or_impossible_settings():
    from markerdepth.apps.tracking import FrameLog, track_path

    log = FrameLog()
    quad = [[100.0, 100.0], [200.0, 100.0], [200.0, 180.0], [100.0, 180.0]]
    for i in range(5):
        log.add(i, quad, [0.1] * 4, np.eye(3), [0.0, 0.0, 1.5])
    intr = [500.0, 500.0, 320.0, 240.0]
    for kw, match in ((dict(width_m=True), "width_m: True"), (dict(width_m=-0.4), "width_m: -0.4 must be"),
                      (dict(fusion_window="31"), "fusion window"), (dict(fusion_degree=3.7), "fusion degree"),
                      (dict(max_reject=float("nan")), "max_reject"), (dict(gates="3,4"), "gates"),
                      (dict(rotation_window=-5), "rotation window"), (dict(intr=["500", 500, 320, 240]), "intrinsics"),
                      (dict(intr=[500.0, 500.0, 320.0]), "intrinsics")):
        args = {"intr": intr, "width_m": 0.4, "height_m": 0.3, **kw}
        with pytest.raises(InputError, match=match):
            track_path(log, args.pop("intr"), args.pop("width_m"), args.pop("height_m"), **args)
    with pytest.raises(InputError, match="corner sigma"):
        log.add(5, quad, [-0.1] * 4, np.eye(3), [0.0, 0.0, 1.5])


def test_baseline_predict_gives_no_distance_where_the_curve_gives_none(tmp_path, capsys):
    from markerdepth.cli import main

    co = tmp_path / "fit.json"
    co.write_text(json.dumps({"curve": "power", "a": 10.0, "b": -0.5, "c": -1.0, "unit": "m"}), encoding="utf-8")
    assert main(["baseline", "predict", "--coeffs", str(co), "--json", "25", "1000000"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["distance"] == [1.0, None]  # 10 / 5 - 1, and 10 / 1000 - 1 < 0: none
    assert "1 of 2 areas give no positive finite distance" in out.err
    co.write_text(json.dumps({"curve": "power", "a": 10.0, "b": -0.5, "c": -1.0, "converged": False}), encoding="utf-8")
    assert main(["baseline", "predict", "--coeffs", str(co), "100"]) == 2
    assert "did not converge" in capsys.readouterr().err


def test_valid_forms_the_strict_readers_keep_taking():
    """What the strict checks must still take: lists of NumPy arrays, NumPy scalars, 640.0 as a
    size, max_reject 1 (as the CLI); and integers too large for any count are refused by name."""
    from markerdepth.apps.tracking import FrameLog, track_path
    from markerdepth.config import reals, whole
    from markerdepth.geometry.camera import Camera

    quad = np.array([[100.0, 100.0], [200.0, 100.0], [200.0, 180.0], [100.0, 180.0]])
    np.testing.assert_array_equal(reals([quad], "q"), quad[None])
    np.testing.assert_array_equal(reals(list(quad.astype(np.float32)), "q"), quad)
    assert whole(np.int64(640), "w") == 640 and whole(640.0, "w") == 640 and whole(np.float32(8), "w") == 8
    with pytest.raises(InputError, match="too large"):
        whole(10 ** 400, "max_features")
    cam = Camera.from_dict({"width": 640.0, "height": 480, "fx": np.float32(500), "fy": 500, "cx": 320, "cy": 240})
    assert cam.size == (640, 480)
    log = FrameLog()
    for i in range(6):
        log.add(i, list(quad + i), np.full(4, 0.1, np.float32), np.eye(3), np.array([0.0, 0.0, 1.5]))
    track_path(log, [500.0, 500.0, 320.0, 240.0], 0.4, 0.3, max_reject=1.0)
    track_path(log, np.array([500.0, 500.0, 320.0, 240.0]), 0.4, 0.3, fusion="none", max_reject=1)


def test_train_exports_a_probe_of_its_model_file_before_any_training(tmp_path, monkeypatch):
    """What the last stage's export needs of the marker and the camera is tried first: an
    export that would fail (here its check inputs raise) fails before the detector's networks
    are trained (a 1 m poster's export had crashed after 6 minutes of training); a 2.6 x 2.0 m
    mural's probe exports, and the run goes on to the networks."""
    from markerdepth.export import onnx_export
    from markerdepth.formats.labels import MarkerSpec
    from markerdepth.training import pipeline
    from markerdepth.training.pipeline import TrainOptions, run_training

    from helpers import default_template

    monkeypatch.setattr(pipeline, "detector_stage", _no_work)  # the networks' training: never reached here
    real = onnx_export.random_valid_inputs

    def broken(*_a, **_k):
        raise ValueError("the export's check inputs failed")

    monkeypatch.setattr(onnx_export, "random_valid_inputs", broken)
    opts = dict(template_bgr=default_template(), out_dir=tmp_path / "run", hfov_deg=50.0, image_size=(800, 640))
    with pytest.raises(ValueError, match="check inputs failed"):
        run_training(TrainOptions(marker=MarkerSpec("m", 0.4, 0.3), **opts))
    monkeypatch.setattr(onnx_export, "random_valid_inputs", real)
    with pytest.raises(AssertionError, match="the work started"):  # the probe passed: on to the networks
        run_training(TrainOptions(marker=MarkerSpec("mural", 2.6, 2.0), **opts))
    assert not (tmp_path / "run").exists()


_POOL_SCRIPT = r"""
import sys, tempfile, pathlib
sys.path.insert(0, sys.argv[1])
from helpers import default_template
from markerdepth.data_gen.render import SceneConfig
from markerdepth.training.data import synthetic_detections
from markerdepth.training.detector_nets import render_scenes

if __name__ == "__main__":
    d = pathlib.Path(tempfile.mkdtemp())
    (d / "notes.txt").write_text("no photos here")
    calls = {"render_scenes": lambda: render_scenes(default_template(), 0.4, 0.3, SceneConfig(
                 image_size=(320, 240), background_dir=str(d)), 8, 0, workers=2),
             "synthetic_detections": lambda: synthetic_detections(default_template(), 0.4, 0.3, SceneConfig(), 8, 0,
                                                                  str(d / "missing.onnx"), workers=2)}
    for name, call in calls.items():
        try:
            call()
            print(name, "no error")
        except Exception as exc:
            print(name, type(exc).__name__, exc)
"""


@pytest.mark.slow  # two worker pools started for real (about 15 s)
def test_a_worker_pool_whose_start_fails_raises_in_the_caller(tmp_path):
    """A pool worker whose start fails (a background folder without photos, a detector file that
    is not there) hands its error to the caller of ``render_scenes`` / ``synthetic_detections``
    (``training/workers.py``). Before, the pool respawned the failing workers forever and the call
    never returned; run in a process of its own, so that a revert fails by its timeout."""
    import subprocess
    import sys

    from helpers import REPO

    script = tmp_path / "pools.py"
    script.write_text(_POOL_SCRIPT)
    r = subprocess.run([sys.executable, str(script), str(REPO / "tests")], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "render_scenes InputError --backgrounds: no readable" in r.stdout
    assert "synthetic_detections ModelFileError" in r.stdout and "model file not found" in r.stdout
