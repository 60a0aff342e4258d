"""The model file contract: one ONNX file whose metadata (key ``markerdepth``, JSON) carries
everything the runtime needs. Torch-free; validated on load, schema version first.

Metadata schema, version 5 (version 1 files, which have no proposer, and versions 2 to 4
still load); the names and constants are ``markerdepth.contract``'s::

    {
      "schema_version": 5,
      "format": "markerdepth-range-model",
      "package_version": "0.1.0",
      "created_utc": "...",
      "marker": {"name": str, "width_m": float, "height_m": float},
      "template": {"png_base64": str, "width": int, "height": int},   # PNG (grey, or BGR since v2)
      "detector": {"kind": "sift-magsac-ecc", "config": {...DetectorConfig}}
               | {"kind": "learned", "config": {...DetectorConfig}, "proposer": {...ProposerConfig},
                  "refine": {...RefineConfig},
                  "networks": {"stride": 8, "size_norm": 32.0, "work_pixels": 76800, "patch": 64,
                               "patch_inner": 12}},   # the trained networks' geometry (since v5)
      "camera": {"mode": "hfov" | "calibrated" | "file", "image_size": [W, H],
                 "hfov_deg": float | null, "intrinsics": [fx, fy, cx, cy] | null,
                 "lens": {"width", "height", "fx", "fy", "cx", "cy", "dist": [k1, k2, p1, p2, k3...],
                          "model": "pinhole" | "fisheye"}   # mode "file": the camera trained for},
      "io": {"inputs": {"corners": "(B, 4, 2) float32 px", "intrinsics": "(B, 4) float32 fx,fy,cx,cy",
                        "image": "(1, H, W, 3) float32 BGR", "patch": "(N, 64, 64, 3) float32 BGR"
                        # these two: learned detector only},
             "outputs": [names...],
             "proposal_output": "proposal", "patch_output": "patch_delta",
             "part_input": "part", "parts": {"range": 0, "proposal": 1, "patch": 2},
             "part_inputs": {"range": ["corners", "intrinsics"], "proposal": ["image"], "patch": ["patch"]},
             "idle_inputs": {"corners": [0, 4, 2], "intrinsics": [0, 4], "image": [1, 8, 8, 3],
                             "patch": [0, 64, 64, 3]}   # these five: learned detector only},
      "power_fit": {"a", "b", "c", "area": "box", "unit": "m", "n": int} | null,
      "training": {...summary: sizes, seconds, validation errors},
      "graph_sha256": "hex"   # SHA-256 of the serialized graph (nodes and weights), checked at load
    }

With a learned detector the graph holds three parts: the range model (``corners``,
``intrinsics`` -> the range outputs), the proposer network (``image`` -> ``proposal``) and the
patch network (``patch`` -> ``patch_delta``). Since version 3 they are branches of ``If`` nodes
chosen by the int64 scalar input ``part`` (``io.parts``, range-checked in the graph), and a
call runs only the chosen part; the other outputs come back empty. Every input is fed on every
call: those of the chosen part (``io.part_inputs``) with data, the others as zero-filled float32
tensors of the shapes ``io.idle_inputs`` gives (they are never read). Version 4 has no input
defaults (version 3 gave every input a default value, which onnxruntime-node and -web take for a
constant); ``docs/model_file.md`` shows the calls from other languages. In version 2 (which added
the learned detector) the parts sat side by side and the runtime feeds a small dummy to the parts
it does not need. Up to version 4 the proposer's stride, size unit and working pixels sat among
its settings (``detector.proposer``); on load they are moved to ``detector.networks``.
"""
from __future__ import annotations

import base64
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..contract import (DETECTOR_KINDS, FORMAT, IDLE_INPUTS, LEGACY_PROPOSER_GEOMETRY, LEGACY_SETTINGS, METADATA_KEY,
                        PART_INPUTS, PARTS, PATCH, PRECISIONS, SCHEMA_VERSION, NetworkGeometry)
from ..errors import ModelFileError

REQUIRED = ("marker", "template", "detector", "camera", "io")


def encode_template(gray: np.ndarray) -> dict:
    ok, buf = cv2.imencode(".png", gray)
    if not ok:
        raise ModelFileError("cannot encode the template as PNG")
    return {"png_base64": base64.b64encode(buf.tobytes()).decode("ascii"),
            "width": int(gray.shape[1]), "height": int(gray.shape[0])}


def decode_template(entry: dict, source: str) -> np.ndarray:
    """The template as stored: grey ``(h, w)`` or BGR ``(h, w, 3)`` uint8."""
    try:
        raw = base64.b64decode(entry["png_base64"], validate=True)
    except (KeyError, TypeError, ValueError) as e:
        raise ModelFileError(f"{source}: template in metadata is not base64 PNG ({e})") from None
    img = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint8 or img.ndim not in (2, 3):
        raise ModelFileError(f"{source}: template in metadata does not decode")
    return img


def _number(v, name: str, source: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    from ..config import is_real  # the one test of "a number": not a bool, not a string

    if not is_real(v) or not math.isfinite(float(v)) or not lo <= v <= hi:
        raise ModelFileError(f"{source}: {name} {v!r} is not a number in [{lo:g}, {hi:g}]")
    return float(v)


def _check_camera(cam, source: str) -> None:
    if not isinstance(cam, dict):
        raise ModelFileError(f"{source}: camera is {type(cam).__name__}, not an object")
    if cam.get("mode") not in ("hfov", "calibrated", "file"):
        raise ModelFileError(f"{source}: camera mode {cam.get('mode')!r} is not 'hfov', 'calibrated' or 'file'")
    size = cam.get("image_size")
    if not (isinstance(size, list) and len(size) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and 8 <= v <= 65536 for v in size)):
        raise ModelFileError(f"{source}: camera image_size malformed: {size!r}")
    if cam.get("hfov_deg") is not None or cam["mode"] == "hfov":
        _number(cam.get("hfov_deg"), "camera hfov_deg", source, 1.0, 179.0)
    intr = cam.get("intrinsics")
    if intr is not None or cam["mode"] != "hfov":
        if not (isinstance(intr, list) and len(intr) == 4):
            raise ModelFileError(f"{source}: camera intrinsics {intr!r} are not [fx, fy, cx, cy]")
        for name, v in zip(("fx", "fy", "cx", "cy"), intr):
            _number(v, f"camera intrinsics {name}", source, 1e-6 if name in ("fx", "fy") else -math.inf)
    if cam.get("lens") is not None or cam["mode"] == "file":
        from ..errors import InputError
        from ..geometry.camera import Camera

        try:
            Camera.from_dict(cam.get("lens"), f"{source}: camera.lens")
        except InputError as e:
            raise ModelFileError(str(e)) from None


def _check_io(io, learned: bool, version: int, source: str) -> None:
    if not isinstance(io, dict):
        raise ModelFileError(f"{source}: io is {type(io).__name__}, not an object")
    outs = io.get("outputs")
    if not (isinstance(outs, list) and outs and all(isinstance(o, str) and o for o in outs)):
        raise ModelFileError(f"{source}: io.outputs {outs!r} is not a list of output names")
    if not isinstance(io.get("inputs"), dict):
        raise ModelFileError(f"{source}: io.inputs is not an object")
    if io.get("precision", "fp32") not in PRECISIONS:
        raise ModelFileError(f"{source}: io.precision {io.get('precision')!r} is not one of {', '.join(PRECISIONS)}")
    if not learned:
        return
    if not {"image", "patch"} <= set(io["inputs"]) or not isinstance(io.get("proposal_output"), str) \
            or not isinstance(io.get("patch_output"), str):
        raise ModelFileError(f"{source}: a learned detector needs 'image' and 'patch' inputs, io.proposal_output "
                             "and io.patch_output")
    parts = io.get("parts")
    if version >= 3 and (not isinstance(io.get("part_input"), str) or not isinstance(parts, dict)
                         or set(parts) != set(PARTS)
                         or not all(isinstance(v, int) and not isinstance(v, bool) for v in parts.values())):
        raise ModelFileError(f"{source}: a version-3 learned detector needs io.part_input and io.parts "
                             "(range, proposal, patch: integers)")
    if version >= 4:
        pin, idle = io.get("part_inputs"), io.get("idle_inputs")
        if not (isinstance(pin, dict) and set(pin) == set(parts)
                and all(isinstance(v, list) and all(isinstance(n, str) for n in v) for v in pin.values())):
            raise ModelFileError(f"{source}: io.part_inputs must list each part's input names")
        names = {n for v in pin.values() for n in v}
        if not (isinstance(idle, dict) and set(idle) == names
                and all(isinstance(v, list) and all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= 4096
                                                    for d in v) for v in idle.values())):
            raise ModelFileError(f"{source}: io.idle_inputs must give a shape (small non-negative integers) for "
                                 f"each of the inputs {sorted(names)}")


def _check_networks(det: dict, version: int, source: str) -> None:
    """``detector.networks`` checked (version 5 on); an older file's geometry, kept among the
    proposer's settings, moved there (the defaults where it had none: they were the only values)."""
    if version < 5 and "networks" not in det:  # (not when validated twice: the geometry moved already)
        old = {k: det["proposer"].pop(k) for k in LEGACY_PROPOSER_GEOMETRY if k in det["proposer"]}
        det["networks"] = {**NetworkGeometry().to_dict(), **old}
    try:
        NetworkGeometry.from_dict(det.get("networks"), f"{source}: detector.networks")
    except ValueError as e:
        raise ModelFileError(str(e)) from None


def network_geometry(meta: dict) -> NetworkGeometry:
    """The detector networks' geometry of validated metadata (a learned detector's)."""
    return NetworkGeometry.from_dict(meta["detector"]["networks"])


def part_feeds(io: dict) -> dict[str, dict[str, np.ndarray]]:
    """Per part of a learned-detector model (``io`` validated): the feed entries besides the
    part's own inputs, i.e. ``part`` and the idle tensors of the other parts' inputs."""
    if io.get("part_input"):
        pin = io.get("part_inputs") or PART_INPUTS  # version 3: not listed, the same as its defaults
        idle = io.get("idle_inputs") or IDLE_INPUTS
        return {k: {io["part_input"]: np.array(v, np.int64),
                    **{n: np.zeros(idle[n], np.float32) for n in idle if n not in pin[k]}}
                for k, v in io["parts"].items()}
    # version 2: the parts side by side; zero-sized batches where the graph allows it
    dummy = {"image": np.zeros((1, 16, 16, 3), np.float32), "patch": np.zeros((0, PATCH, PATCH, 3), np.float32),
             "corners": np.zeros((0, 4, 2), np.float32), "intrinsics": np.zeros((0, 4), np.float32)}
    return {k: {n: a for n, a in dummy.items() if n not in v} for k, v in PART_INPUTS.items()}


def validate_metadata(meta, source: str = "model") -> dict:
    """Check a metadata dict completely (schema version first); returns it or raises one
    ``ModelFileError`` naming the field. The detector's settings are checked, strictly, when
    the runtime reads them (``markerdepth.config``)."""
    if not isinstance(meta, dict):
        raise ModelFileError(f"{source}: metadata is not a JSON object")
    version = meta.get("schema_version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise ModelFileError(f"{source}: metadata has no integer schema_version")
    if version > SCHEMA_VERSION:
        shown = version if version < 10 ** 6 else f"of about {int(version.bit_length() * 0.30103) + 1} digits"
        raise ModelFileError(f"{source}: schema version {shown} is newer than this markerdepth understands "
                             f"({SCHEMA_VERSION}); upgrade markerdepth")
    if version < 1:
        raise ModelFileError(f"{source}: unknown schema version {version}")
    if meta.get("format") != FORMAT:
        raise ModelFileError(f"{source}: metadata format is {meta.get('format')!r}, not {FORMAT!r}")
    missing = [k for k in REQUIRED if k not in meta]
    if missing:
        raise ModelFileError(f"{source}: metadata lacks {', '.join(missing)}")
    m = meta["marker"]
    if not isinstance(m, dict):
        raise ModelFileError(f"{source}: marker entry malformed: {m!r}")
    _number(m.get("width_m"), "marker width_m", source, 1e-6)
    _number(m.get("height_m"), "marker height_m", source, 1e-6)
    t = meta["template"]
    if not (isinstance(t, dict) and isinstance(t.get("png_base64"), str)):
        raise ModelFileError(f"{source}: template entry malformed (no png_base64 text)")
    det = meta["detector"]
    if not isinstance(det, dict) or det.get("kind") not in DETECTOR_KINDS:
        kind = det.get("kind") if isinstance(det, dict) else det
        raise ModelFileError(f"{source}: detector kind {kind!r} is not one of {', '.join(DETECTOR_KINDS)}")
    for key in ("config", "proposer", "refine"):
        if det.get(key) is not None and not isinstance(det[key], dict):
            raise ModelFileError(f"{source}: detector.{key} is {type(det[key]).__name__}, not an object")
    if det["kind"] == "learned" and not isinstance(det.get("proposer"), dict):
        raise ModelFileError(f"{source}: a learned detector needs detector.proposer")
    if det["kind"] == "learned":
        _check_networks(det, version, source)
    _check_io(meta["io"], det["kind"] == "learned", version, source)
    _check_camera(meta["camera"], source)
    if meta.get("graph_sha256") is not None and not isinstance(meta["graph_sha256"], str):
        raise ModelFileError(f"{source}: graph_sha256 is not text")
    _check_power_fit(meta.get("power_fit"), source)
    return meta


def _check_power_fit(pf, source: str) -> None:
    """The thesis' power fit the file carries (``evaluate``'s baseline): None, or an object with
    the numbers ``a``, ``b``, ``c`` and a length unit."""
    if pf is None:
        return
    if not isinstance(pf, dict):
        raise ModelFileError(f"{source}: power_fit is {type(pf).__name__}, not an object")
    from ..errors import InputError
    from ..formats.fit_record import read_fit_record  # the one reader of a fit record (evaluate's too)

    try:
        read_fit_record(pf, ("a", "b", "c"), f"{source}: power_fit")
    except InputError as e:
        raise ModelFileError(str(e)) from None
    if pf.get("unit", "m") not in ("m", "cm", "ft", "in", "mm"):
        raise ModelFileError(f"{source}: power_fit.unit {pf.get('unit')!r} is not a length unit")


GRAPH_FIELD = 7  # ModelProto.graph: the nodes and every weight


def graph_digest(data: bytes) -> str | None:
    """SHA-256 (hex) of the serialized ``ModelProto.graph`` inside ONNX file bytes: the wire
    format's top-level fields are walked (no ONNX library needed), so the digest covers every
    node and weight and none of the metadata. None when the bytes are not a protobuf with one
    graph field."""
    import hashlib

    def varint(i):
        shift = value = 0
        while True:
            if i >= len(data) or shift > 63:
                raise ValueError("truncated varint")
            b = data[i]
            value |= (b & 0x7F) << shift
            i += 1
            if not b & 0x80:
                return value, i
            shift += 7

    i, found = 0, None
    try:
        while i < len(data):
            key, i = varint(i)
            field, wire = key >> 3, key & 7
            if wire == 0:
                _, i = varint(i)
            elif wire == 1:
                i += 8
            elif wire == 5:
                i += 4
            elif wire == 2:
                n, i = varint(i)
                if i + n > len(data):
                    return None
                if field == GRAPH_FIELD:
                    if found is not None:
                        return None
                    found = hashlib.sha256(data[i:i + n]).hexdigest()
                i += n
            else:
                return None
    except ValueError:
        return None
    return found


def load_session_and_metadata(path, threads: int = 1):
    """Open a markerdepth ONNX file: ``(onnxruntime.InferenceSession, metadata dict)``.

    The session is set up for small CPUs: ``threads`` intra-op threads, one inter-op
    thread, sequential execution and no spinning thread pools.
    """
    import onnxruntime as ort

    p = Path(path)
    if not p.is_file():
        raise ModelFileError(f"{p}: {'is a folder, not a model file' if p.is_dir() else 'model file not found'}")
    from .threads import check_threads

    so = ort.SessionOptions()
    so.intra_op_num_threads = int(check_threads(threads))
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    so.log_severity_level = 3
    try:
        data = p.read_bytes()
    except OSError as e:
        raise ModelFileError(f"{p}: cannot be read ({e.strerror})") from None
    try:
        sess = ort.InferenceSession(data, sess_options=so, providers=["CPUExecutionProvider"])
    except Exception as e:  # ORT raises its own pybind exception types; report them as ours
        raise ModelFileError(f"{p}: not a loadable ONNX model ({str(e).splitlines()[0][:200]})") from None
    custom = sess.get_modelmeta().custom_metadata_map
    if METADATA_KEY not in custom:
        raise ModelFileError(f"{p}: an ONNX file, but not a markerdepth model (no '{METADATA_KEY}' metadata)")
    from ..config import loads_json  # the one strict JSON reader: a key twice, NaN, 5000 digits refused
    from ..errors import InputError

    try:
        meta = loads_json(custom[METADATA_KEY], f"{p}: markerdepth metadata")
    except InputError as e:
        raise ModelFileError(str(e)) from None
    validate_metadata(meta, str(p))
    want = meta.get("graph_sha256")
    if want is None and meta["schema_version"] >= 5:  # every exporter of schema 5 wrote it: its loss is damage
        raise ModelFileError(f"{p}: metadata lacks graph_sha256, the weights' checksum every schema-5 file "
                             "carries (the file was edited); export it again")
    if want is not None and graph_digest(data) != want:
        raise ModelFileError(f"{p}: the model's weights do not match their checksum (the file is corrupted or "
                             "was edited); export it again")
    names = [o.name for o in sess.get_outputs()]
    wanted = list(meta["io"].get("outputs", []))
    if meta["detector"]["kind"] == "learned":
        wanted += [meta["io"]["proposal_output"], meta["io"]["patch_output"]]
    missing = [n for n in wanted if n not in names]
    if missing:
        raise ModelFileError(f"{p}: outputs {missing} named in metadata are missing from the graph")
    listed = set(meta["io"]["inputs"]) | ({meta["io"]["part_input"]} if meta["io"].get("part_input") else set())
    unlisted = sorted({i.name for i in sess.get_inputs()} - listed)
    if unlisted:
        raise ModelFileError(f"{p}: the graph takes inputs {unlisted} that its metadata does not list")
    return sess, meta


@dataclass(frozen=True)
class ModelInfo:
    """A model file's metadata read once, typed (:func:`load_model`). ``metadata`` is the JSON
    as validated (older schemas upgraded in place); the rest is read from it: the marker, the
    template as stored (grey or BGR uint8), the detector's kind and settings (strictly: a bad
    entry is a ``ModelFileError`` naming it), the networks' geometry (a learned detector's, else
    None), the camera trained for (None for an ``hfov`` camera, built per frame size), the range
    outputs' names and the learned graph's output names and part feeds."""

    source: str
    metadata: dict
    marker: object  # markerdepth.formats.labels.MarkerSpec
    template: np.ndarray
    detector_kind: str
    detector_config: object  # DetectorConfig
    proposer_config: object | None  # ProposerConfig (learned)
    refine_config: object | None  # RefineConfig (learned)
    networks: NetworkGeometry | None
    camera: object | None  # markerdepth.geometry.camera.Camera
    outputs: tuple
    proposal_output: str | None
    patch_output: str | None
    part_feeds: dict

    @property
    def learned(self) -> bool:
        return self.detector_kind == "learned"


def _settings(cls, det: dict, key: str, source: str):
    """``det[key]`` as the typed config ``cls``, strictly (``ModelFileError`` naming the field): the
    file's settings, the current defaults for keys it lacks, but ``LEGACY_SETTINGS``' value for a key
    added after it was written (its behaviour)."""
    from ..errors import InputError

    try:
        return cls.from_dict({**LEGACY_SETTINGS.get(key, {}), **(det.get(key) or {})}, f"{source}: detector.{key}")
    except InputError as e:
        raise ModelFileError(str(e)) from None


def model_info(meta: dict, source: str = "model", validated: bool = False) -> ModelInfo:
    """:class:`ModelInfo` of a metadata dict (validated here first unless ``validated``)."""
    from ..detect.classical import DetectorConfig
    from ..detect.learned import ProposerConfig
    from ..detect.refine import RefineConfig
    from ..formats.labels import MarkerSpec
    from ..geometry.camera import camera_from_metadata

    if not validated:
        validate_metadata(meta, source)
    m, det, io = meta["marker"], meta["detector"], meta["io"]
    learned = det["kind"] == "learned"
    return ModelInfo(
        source=source, metadata=meta,
        marker=MarkerSpec(str(m.get("name", "marker")), float(m["width_m"]), float(m["height_m"])),
        template=decode_template(meta["template"], source), detector_kind=det["kind"],
        detector_config=_settings(DetectorConfig, det, "config", source),
        proposer_config=_settings(ProposerConfig, det, "proposer", source) if learned else None,
        refine_config=_settings(RefineConfig, det, "refine", source) if learned else None,
        networks=network_geometry(meta) if learned else None,
        camera=camera_from_metadata(meta["camera"], source), outputs=tuple(io["outputs"]),
        proposal_output=io.get("proposal_output") if learned else None,
        patch_output=io.get("patch_output") if learned else None,
        part_feeds=part_feeds(io) if learned else {})


def load_model(path, threads: int = 1):
    """Open a markerdepth ONNX file: ``(onnxruntime.InferenceSession, ModelInfo)`` (the
    metadata validated, checksum checked, read into typed settings once)."""
    sess, meta = load_session_and_metadata(path, threads)
    return sess, model_info(meta, str(path), validated=True)
