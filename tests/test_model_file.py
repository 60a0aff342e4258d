"""The model file describes itself; anything else is refused with a clear error."""
import json

import numpy as np
import pytest

from markerdepth.errors import ModelFileError
from markerdepth.contract import FORMAT, METADATA_KEY, SCHEMA_VERSION
from markerdepth.runtime.model_file import (decode_template, encode_template,
                                    load_session_and_metadata, validate_metadata)


def _meta(**over):
    m = {"schema_version": SCHEMA_VERSION, "format": FORMAT, "marker": {"name": "m", "width_m": 0.4, "height_m": 0.3},
         "template": {"png_base64": ""}, "detector": {"kind": "sift-magsac-ecc", "config": {}},
         "camera": {"mode": "hfov", "hfov_deg": 62.0, "image_size": [640, 480]},
         "io": {"inputs": {}, "outputs": ["range_m"]}}
    m.update(over)
    return m


def test_valid_metadata_passes():
    assert validate_metadata(_meta())["schema_version"] == SCHEMA_VERSION


@pytest.mark.parametrize("over,msg", [
    ({"schema_version": SCHEMA_VERSION + 1}, "newer"),
    ({"schema_version": "1"}, "schema_version"),
    ({"format": "yolo"}, "format"),
    ({"marker": {"name": "m", "width_m": -1, "height_m": 0.3}}, "width_m"),
    # the kinds of malformed metadata a user met (issue 12): one error naming the field each
    ({"camera": [640, 480]}, "camera is list"),
    ({"camera": {"mode": "hfov", "hfov_deg": "wide", "image_size": [640, 480]}}, "hfov_deg 'wide'"),
    ({"camera": {"mode": "calibrated", "intrinsics": [500, 500], "image_size": [640, 480]}}, "intrinsics"),
    ({"io": None}, "io is NoneType"),
    ({"io": {"inputs": {}, "outputs": []}}, "io.outputs"),
    ({"detector": {"kind": "sift-magsac-ecc", "config": [1, 2]}}, "detector.config is list"),
    ({"schema_version": 10 ** 5000}, "digits"),
    ({"marker": "m"}, "marker entry"),
    ({"template": {"png_base64": 5}}, "template"),
    ({"camera": {"mode": "magic", "image_size": [640, 480]}}, "camera mode"),
    ({"camera": {"mode": "hfov", "image_size": [640]}}, "image_size"),
    ({"detector": {"kind": "yolo"}}, "detector kind"),
    ({"detector": {"kind": "learned", "config": {}}}, "learned detector needs"),
])
def test_bad_metadata_is_refused(over, msg):
    with pytest.raises(ModelFileError, match=msg):
        validate_metadata(_meta(**over))


def test_version_1_files_still_load():
    assert validate_metadata(_meta(schema_version=1))["schema_version"] == 1


def test_schema_version_is_checked_first():
    with pytest.raises(ModelFileError, match="newer"):
        validate_metadata({"schema_version": 99})


def test_template_round_trip():
    g = (np.random.default_rng(0).random((30, 40)) * 255).astype(np.uint8)
    assert np.array_equal(decode_template(encode_template(g), "x"), g)


def test_not_onnx_and_missing_files(tmp_path):
    bad = tmp_path / "model.onnx"
    bad.write_bytes(b"this is not a protobuf")
    with pytest.raises(ModelFileError, match="not a loadable ONNX model"):
        load_session_and_metadata(bad)
    with pytest.raises(ModelFileError, match="not found"):
        load_session_and_metadata(tmp_path / "nope.onnx")


def _plain_onnx(path, meta=None):
    import onnx
    from onnx import TensorProto, helper

    node = helper.make_node("Identity", ["x"], ["y"])
    g = helper.make_graph([node], "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
    model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if meta is not None:
        e = model.metadata_props.add()
        e.key, e.value = METADATA_KEY, meta
    onnx.save(model, str(path))


def test_onnx_that_is_not_ours(tmp_path):
    p = tmp_path / "other.onnx"
    _plain_onnx(p)
    with pytest.raises(ModelFileError, match="not a markerdepth model"):
        load_session_and_metadata(p)


def test_onnx_of_unknown_schema(tmp_path):
    p = tmp_path / "future.onnx"
    _plain_onnx(p, json.dumps({"schema_version": 7}))
    with pytest.raises(ModelFileError, match="schema version 7"):
        load_session_and_metadata(p)
    _plain_onnx(p, "{not json")
    with pytest.raises(ModelFileError, match="not valid JSON"):
        load_session_and_metadata(p)


def test_a_model_whose_weights_changed_is_refused(tmp_path):
    """A few bytes of the weights changed (here: one weight edited, the metadata kept): the
    graph's SHA-256 in the metadata no longer matches, and loading refuses it."""
    import onnx
    from onnx import numpy_helper

    from helpers import default_template
    from markerdepth.export.onnx_export import export_physics_model
    from markerdepth.runtime.model_file import graph_digest, load_session_and_metadata

    path = export_physics_model(default_template(), "m", 0.4, 0.3, tmp_path / "m.onnx")
    data = path.read_bytes()
    _, meta = load_session_and_metadata(path)
    assert meta["graph_sha256"] == graph_digest(data) and len(meta["graph_sha256"]) == 64
    proto = onnx.load_from_string(data)
    init = max(proto.graph.initializer, key=lambda t: numpy_helper.to_array(t).size)
    arr = numpy_helper.to_array(init).copy()
    arr.flat[arr.size // 2] += 1.0
    init.CopyFrom(numpy_helper.from_array(arr, init.name))
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(proto.SerializeToString())
    with pytest.raises(ModelFileError, match="checksum"):
        load_session_and_metadata(bad)
    assert graph_digest(b"\x00\x01garbage") is None
    # the same damage with the checksum taken out of the metadata: a schema-5 file always has one
    prop = next(p for p in proto.metadata_props if p.key == METADATA_KEY)
    edited = json.loads(prop.value)
    del edited["graph_sha256"]
    prop.value = json.dumps(edited)
    bad.write_bytes(proto.SerializeToString())
    with pytest.raises(ModelFileError, match="lacks graph_sha256"):
        load_session_and_metadata(bad)


@pytest.mark.parametrize("power_fit, msg", [
    ([1, 2, 3], "power_fit is list"), ({"a": "x", "b": -0.5, "c": 0.0}, "power_fit: a: 'x' is not a number"),
    ({"a": 1.0, "b": True, "c": 0.0}, "power_fit: b: True"), ({"a": 1.0, "b": -0.5, "c": 0.0, "unit": "parsec"},
                                                            "power_fit.unit 'parsec'"),
    ({"a": 1.0, "b": -0.5, "c": 0.0, "n": "x"}, "n \\(a count\\): 'x' is not a whole number"),
    ({"a": 1.0, "b": -0.5, "c": 0.0, "rmse": "0.5"}, "rmse: '0.5' is not a number"),
    ({"a": 1.0, "b": -0.5, "c": 0.0, "ci95": [1, 2]}, "ci95 is list")])
def test_a_malformed_power_fit_is_refused_at_load(power_fit, msg):
    with pytest.raises(ModelFileError, match=msg):
        validate_metadata(_meta(power_fit=power_fit))
    assert validate_metadata(_meta(power_fit={"a": 172.1, "b": -0.49, "c": -0.04, "unit": "m"}))


def _learned_io(networks=None, **over):
    io = {"inputs": {"corners": "", "intrinsics": "", "image": "", "patch": "", "part": ""},
          "outputs": ["range_m"], "proposal_output": "proposal", "patch_output": "patch_delta",
          "part_input": "part", "parts": {"range": 0, "proposal": 1, "patch": 2},
          "part_inputs": {"range": ["corners", "intrinsics"], "proposal": ["image"], "patch": ["patch"]},
          "idle_inputs": {"corners": [0, 4, 2], "intrinsics": [0, 4], "image": [1, 8, 8, 3], "patch": [0, 64, 64, 3]}}
    io.update(over)
    from markerdepth.contract import NetworkGeometry

    det = {"kind": "learned", "config": {}, "proposer": {}, "refine": {},
           "networks": NetworkGeometry().to_dict() if networks is None else networks}
    return _meta(io=io, detector=det)


@pytest.mark.parametrize("networks, msg", [
    ("missing", "expected an object"),
    ({"stride": 8, "size_norm": 32.0, "work_pixels": 76800, "patch": 64}, r"missing keys \['patch_inner'\]"),
    ({"stride": 8, "size_norm": 32.0, "work_pixels": 76800, "patch": 64, "patch_inner": 12, "strid": 8},
     r"unknown keys \['strid'\]"),
    ({"stride": 8.0, "size_norm": 32.0, "work_pixels": 76800, "patch": 64, "patch_inner": 12},
     "stride 8.0 is not an integer"),
    ({"stride": 8, "size_norm": "32", "work_pixels": 76800, "patch": 64, "patch_inner": 12},
     "size_norm .32. is not a number"),
    ({"stride": 8, "size_norm": 32.0, "work_pixels": 76800, "patch": 64, "patch_inner": 32}, "patch_inner 32 leaves no square"),
])
def test_networks_geometry_is_checked(networks, msg):
    """Since schema 5 a learned detector's file names its networks' geometry; malformed: one
    error naming the field."""
    meta = _learned_io()
    if networks == "missing":
        del meta["detector"]["networks"]
    else:
        meta["detector"]["networks"] = networks
    with pytest.raises(ModelFileError, match="detector.networks: " + msg):
        validate_metadata(meta)


def test_version_4_geometry_moves_from_the_proposer_settings_to_networks():
    """A version-4 file kept stride, size unit and working pixels among the proposer's settings
    (which are now strict): on load they become ``detector.networks`` (patch defaults: the only
    values then), and the settings no longer hold them."""
    from markerdepth.runtime.model_file import network_geometry

    meta = _learned_io()
    meta["schema_version"] = 4
    del meta["detector"]["networks"]
    meta["detector"]["proposer"] = {"stride": 8, "size_norm": 32.0, "work_pixels": 320 * 240, "min_score": 0.3}
    got = validate_metadata(meta)
    assert got["detector"]["proposer"] == {"min_score": 0.3}
    g = network_geometry(got)
    assert (g.stride, g.size_norm, g.work_pixels, g.patch, g.patch_inner) == (8, 32.0, 76800, 64, 12)


def test_detector_settings_an_older_file_lacks_keep_its_behaviour():
    """A file keeps the refiner and proposer settings it stores; a key it lacks gets the current
    default, but a setting added later whose default changes what is detected (``LEGACY_SETTINGS``:
    the corner prior, the screened first proposal) gets the value the file was measured with; a
    mistyped one is an error naming it."""
    from markerdepth.detect.learned import ProposerConfig
    from markerdepth.detect.refine import RefineConfig
    from markerdepth.runtime.model_file import model_info

    tpl = encode_template(np.full((30, 40, 3), 128, np.uint8))
    meta = {**_learned_io(), "template": tpl}
    meta["detector"]["refine"] = {"polish_iters": 2, "max_pixels": 500}
    got = model_info(meta).refine_config
    assert (got.polish_iters, got.max_pixels, got.corner_prior_frac) == (2, 500, 0.0)
    assert got.fine_iters == RefineConfig().fine_iters and RefineConfig().corner_prior_frac == 0.05
    meta = {**_learned_io(), "template": tpl}
    meta["detector"]["refine"] = {**RefineConfig().to_dict()}
    assert model_info(meta).refine_config == RefineConfig()
    meta["detector"]["refine"]["corner_prior_frac"] = "0.05"
    with pytest.raises(ModelFileError, match="detector.refine.*corner_prior_frac"):
        model_info(meta)
    meta = {**_learned_io(), "template": tpl}
    meta["detector"]["proposer"] = {"min_score": 0.4}
    got = model_info(meta).proposer_config
    assert (got.min_score, got.screen_first_below) == (0.4, 0.0) and ProposerConfig().screen_first_below > 0
    meta["detector"]["proposer"] = ProposerConfig().to_dict()
    assert model_info(meta).proposer_config == ProposerConfig()


@pytest.mark.parametrize("over, msg", [
    ({"idle_inputs": {"corners": [0, 4, 2]}}, "idle_inputs"),
    ({"idle_inputs": {"corners": [0, 4, -2], "intrinsics": [0, 4], "image": [1, 8, 8, 3], "patch": [0, 64, 64, 3]}},
     "idle_inputs"),
    ({"part_inputs": {"range": ["corners"]}}, "part_inputs"),
    ({"part_inputs": None}, "part_inputs"),
    ({"precision": "fp8"}, "precision"),
])
def test_version_4_learned_io_is_checked(over, msg):
    validate_metadata(_learned_io())
    with pytest.raises(ModelFileError, match=msg):
        validate_metadata(_learned_io(**over))


def test_part_feeds_give_every_other_input_its_idle_tensor():
    from markerdepth.runtime.model_file import part_feeds

    io = validate_metadata(_learned_io())["io"]
    feeds = part_feeds(io)
    assert set(feeds["proposal"]) == {"part", "corners", "intrinsics", "patch"}
    assert feeds["proposal"]["patch"].shape == (0, 64, 64, 3) and int(feeds["proposal"]["part"]) == 1
    assert set(feeds["range"]) == {"part", "image", "patch"} and feeds["range"]["image"].shape == (1, 8, 8, 3)
    # a version-3 file (inputs with defaults, no idle_inputs listed): the same feeds
    v3 = {k: v for k, v in io.items() if k not in ("idle_inputs", "part_inputs")}
    assert {k: set(v) for k, v in part_feeds(v3).items()} == {k: set(v) for k, v in feeds.items()}


def test_model_info_reads_the_metadata_once_into_typed_settings(tmp_path):
    """``load_model``: the session and a ``ModelInfo`` (marker, template, typed detector
    settings, camera, output names); a bad settings entry is refused at load, naming it."""
    import onnx

    from helpers import default_template
    from markerdepth.detect.classical import DetectorConfig
    from markerdepth.export.onnx_export import export_physics_model
    from markerdepth.runtime.model_file import load_model

    path = export_physics_model(default_template(), "m", 0.4, 0.3, tmp_path / "m.onnx")
    sess, info = load_model(path)
    assert info.marker.width_m == 0.4 and info.marker.height_m == 0.3 and not info.learned
    assert isinstance(info.detector_config, DetectorConfig) and info.proposer_config is None
    assert info.outputs[0] == "range_m" and info.template.dtype == np.uint8 and info.camera is not None
    proto = onnx.load(str(path))
    entry = next(p for p in proto.metadata_props if p.key == METADATA_KEY)
    meta = json.loads(entry.value)
    meta["detector"]["config"]["ratio_test"] = 0.8  # a misspelt setting
    entry.value = json.dumps(meta)
    bad = tmp_path / "bad.onnx"
    onnx.save(proto, str(bad))
    with pytest.raises(ModelFileError, match="detector.config"):
        load_model(bad)


def test_a_version_4_file_validated_twice_keeps_its_geometry():
    meta = _learned_io()
    meta["schema_version"] = 4
    del meta["detector"]["networks"]
    meta["detector"]["proposer"] = {"stride": 16, "size_norm": 24.0}
    validate_metadata(meta)
    validate_metadata(meta)
    assert meta["detector"]["networks"]["stride"] == 16 and meta["detector"]["networks"]["size_norm"] == 24.0
