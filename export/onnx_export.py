"""Export a trained ``RangeRegressor`` to one self-contained ONNX file and verify it.

The file holds the differentiable geometry and the MLP (opset 17, no external data) and a
``markerdepth`` metadata entry (JSON, see ``markerdepth.runtime.model_file``). With a learned
detector it also holds the proposer and the patch network: each part is exported alone and
the three become branches of one graph, selected by the ``part`` input
(``export/onnx_compose.py``), so that a call runs only the part it needs. After export the
file is checked with ``onnx.checker`` and ONNX Runtime's outputs are compared with torch's on
random valid inputs at batch sizes 1 and 64 (and each detector part on random frames and
patches). It is written atomically: an interrupted export leaves no file behind.
"""
from __future__ import annotations

import io
import json
import warnings
from pathlib import Path

import numpy as np
import torch

from markerdepth.atomic import atomic_write_bytes
from markerdepth.contract import (IDLE_INPUTS, IMAGE_INPUT, LEGACY_PROPOSER_GEOMETRY, METADATA_KEY, OPSETS, PART_INPUT,
                                  PART_INPUTS, PARTS, PATCH_INPUT, PATCH_OUTPUT, PROPOSAL_OUTPUT, RANGE_INPUTS,
                                  WORK_PIXELS, NetworkGeometry)
from markerdepth.models.regressor import OUTPUT_NAMES, RangeRegressor
from markerdepth.runtime.model_file import part_feeds, validate_metadata

from .onnx_compose import compose_parts

OPSET = 17
# float32 graph vs float32 torch: relative tolerance on every output
RTOL = 1e-3
ATOL = 1e-4



class _ExportWrapper(torch.nn.Module):
    def __init__(self, model: RangeRegressor):
        super().__init__()
        self.model = model

    def forward(self, corners, intrinsics):
        return self.model(corners, intrinsics)


class _ProposerWrapper(torch.nn.Module):
    """The proposer with its heat as a probability: ``(1, H, W, 3)`` -> ``(1, 12, H/8, W/8)``."""

    def __init__(self, proposer: torch.nn.Module):
        super().__init__()
        self.proposer = proposer

    def forward(self, image):
        out = self.proposer(image)
        return torch.cat([torch.sigmoid(out[:, :1]), out[:, 1:]], dim=1)


def _to_onnx(module: torch.nn.Module, args: tuple, names: list[str], outputs: list[str], dyn: dict,
             opset: int = OPSET):
    """``module`` (in eval mode: a wrapper left in training mode exports batch norm wrongly)
    exported alone, as an ``onnx.ModelProto``."""
    import onnx

    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module.eval(), args, buf, input_names=names, output_names=outputs,
                          dynamic_axes={k: v for k, v in dyn.items() if k in names + outputs},
                          opset_version=opset, dynamo=False)
    return onnx.load_from_string(buf.getvalue())


def random_valid_inputs(n: int, width_m: float, height_m: float, image_size=(640, 480), hfov_deg=62.0,
                        seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Corners of ``n`` random in-view marker poses and their intrinsics (float32).

    Ranges are drawn from 0.3-10 m times the marker's diagonal over 0.5 m (at least 1: the
    default marker's span), so that a large marker (a 1 m poster, a mural) is not seen from
    inside it; a pose that still brings a corner within 5 % of the range to the camera's plane
    is drawn again (a point behind the camera had crashed `train` after its networks were
    trained)."""
    import math

    from markerdepth.geometry.camera import intrinsics_from_hfov
    from markerdepth.geometry.planar import marker_object_points, project_points, rotation_from_angles

    rng = np.random.default_rng(seed)
    K = intrinsics_from_hfov(hfov_deg, *image_size)
    obj = marker_object_points(width_m, height_m)
    grow = max(1.0, math.hypot(width_m, height_m) / 0.5)
    cs, ks = [], []
    for _ in range(1000 * (n + 100)):
        if len(cs) == n:
            break
        r = grow * math.exp(rng.uniform(math.log(0.3), math.log(10)))
        R = rotation_from_angles(*rng.uniform(-50, 50, 2), rng.uniform(-180, 180))
        t = np.array([rng.uniform(-0.3, 0.3) * r, rng.uniform(-0.2, 0.2) * r, r])
        if float((obj @ R.T + t)[:, 2].min()) <= 0.05 * r:
            continue
        c = project_points(obj, R, t, K)
        if np.linalg.norm(c[0] - c[1]) < 6:
            continue
        cs.append(c)
        ks.append(K)
    if len(cs) < n:
        raise ValueError(f"random_valid_inputs: a {width_m} x {height_m} m marker is never 6 px wide at "
                         f"{0.3 * grow:.3g}-{10 * grow:.3g} m")
    return np.asarray(cs, np.float32), np.asarray(ks, np.float32)


def export_onnx(model: RangeRegressor, metadata: dict, path, proposer: torch.nn.Module | None = None,
                patch_net: torch.nn.Module | None = None, opset: int = OPSET, precision: str = "fp32") -> dict:
    """Export, embed metadata, verify, write atomically. Returns a verification report.

    With ``proposer`` and ``patch_net`` (``markerdepth.models.proposer``'s ``MarkerProposer``
    and ``PatchRefiner``) the graph also takes ``image`` ``(1, H, W, 3)`` and ``patch``
    ``(N, 64, 64, 3)`` float32 BGR 0-255 and returns ``proposal`` and ``patch_delta``; the
    metadata's detector entry must then be of kind ``learned`` and gets ``networks``, the
    geometry of these networks (:func:`networks_entry`). ``opset``: the ONNX opset
    (17 by default). ``precision``: ``fp32``, or ``fp16`` / ``int8`` for the detector networks'
    weights (``export/precision.py``; the comparison with torch then uses that precision's
    tolerance), recorded as ``io.precision``."""
    from markerdepth.contract import SCHEMA_VERSION

    from .precision import transform_for

    if not OPSETS[0] <= int(opset) <= OPSETS[1]:
        raise ValueError(f"opset {opset} is outside {OPSETS[0]}-{OPSETS[1]} (the opsets this export is tested with)")
    transform = transform_for(precision)

    if (proposer is None) != (patch_net is None):
        raise ValueError("export_onnx: give both the proposer and the patch network, or neither")
    model = model.eval()
    proposer, patch_net = (None, None) if proposer is None else (proposer.eval(), patch_net.eval())
    metadata = dict(metadata)
    metadata["schema_version"] = SCHEMA_VERSION  # the graph is this version's, whatever the checkpoint's age
    outputs, dyn, args = _io_entry(metadata, model, proposer, patch_net, opset, precision)
    validate_metadata(metadata, "export metadata")
    if (proposer is not None) != (metadata["detector"].get("kind") == "learned"):
        raise ValueError("export_onnx: a proposer needs a detector entry of kind 'learned', and only then")
    parts = {"range": _to_onnx(_ExportWrapper(model), args[:2], list(RANGE_INPUTS), outputs, dyn, opset)}
    if proposer is not None:
        parts["proposal"] = _to_onnx(_ProposerWrapper(proposer), args[2:3], [IMAGE_INPUT], [PROPOSAL_OUTPUT], dyn, opset)
        parts["patch"] = _to_onnx(patch_net, args[3:], [PATCH_INPUT], [PATCH_OUTPUT], dyn, opset)
    if getattr(transform, "calibrated", False) and proposer is not None:
        transform.feeds = _calibration(parts, metadata, opset)
    tf = transform or (lambda name, proto: proto)
    parts = [tf(name, p) for name, p in parts.items()]
    proto = parts[0] if len(parts) == 1 else compose_parts(parts, opset)
    data = _with_metadata(proto, metadata)
    report = verify_against_torch(model, data, proposer, patch_net, rtol=getattr(transform, "rtol", RTOL),
                                  atol=getattr(transform, "atol", ATOL))
    atomic_write_bytes(Path(path), data)
    report["bytes"], report["precision"] = len(data), precision
    return report


def _io_entry(metadata: dict, model, proposer, patch_net, opset: int, precision: str):
    """Write ``metadata["io"]`` (and, with the detector's networks, ``detector.networks``) for
    the graph about to be exported; ``(range outputs, dynamic axes, example inputs)``."""
    corners_in, intrinsics_in = RANGE_INPUTS
    inputs = {corners_in: "(B, 4, 2) float32 px, TL TR BR BL", intrinsics_in: "(B, 4) float32 fx, fy, cx, cy px"}
    outputs = list(OUTPUT_NAMES)
    dyn = {n: {0: "batch"} for n in [*RANGE_INPUTS, *OUTPUT_NAMES]}
    c, k = random_valid_inputs(8, model.width_m, model.height_m)
    args = (torch.from_numpy(c), torch.from_numpy(k))
    if proposer is not None:
        geometry = networks_entry(metadata, proposer, patch_net)
        side = geometry.patch
        inputs[IMAGE_INPUT] = f"(1, H, W, 3) float32 BGR 0-255, H and W multiples of {geometry.stride}"
        inputs[PATCH_INPUT] = f"(N, {side}, {side}, 3) float32 BGR 0-255 canonical patches"
        dyn[IMAGE_INPUT] = {1: "height", 2: "width"}
        dyn[PATCH_INPUT] = {0: "patches"}
        dyn[PROPOSAL_OUTPUT] = {2: "cells_y", 3: "cells_x"}
        dyn[PATCH_OUTPUT] = {0: "patches"}
        args = (*args, torch.zeros(1, 240, 320, 3), torch.zeros(2, side, side, 3))
        inputs[PART_INPUT] = "int64 scalar: which part runs (io.parts)"
    metadata["io"] = {"inputs": inputs, "outputs": outputs, "opset": int(opset), "precision": precision}
    if proposer is not None:
        metadata["io"].update(proposal_output=PROPOSAL_OUTPUT, patch_output=PATCH_OUTPUT, part_input=PART_INPUT,
                              parts=dict(PARTS), part_inputs={k: list(v) for k, v in PART_INPUTS.items()},
                              idle_inputs={k: list(v) for k, v in IDLE_INPUTS.items()})
    return outputs, dyn, args


def _calibration(parts: dict, metadata: dict, opset: int) -> dict[str, list[np.ndarray]]:
    """The networks' inputs that calibrate a quantized export (``precision.calibration_feeds``),
    recorded with the fp32 file these ``parts`` make (written to a temporary folder)."""
    import tempfile

    from .precision import calibration_feeds

    meta = json.loads(json.dumps(metadata))
    meta["io"]["precision"] = "fp32"
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "fp32.onnx"
        path.write_bytes(_with_metadata(compose_parts(list(parts.values()), opset), meta))
        return calibration_feeds(path)


def _with_metadata(proto, metadata: dict) -> bytes:
    """The graph's SHA-256 into ``metadata``, the metadata into the model, the model checked
    (``onnx.checker``, full); the file's bytes."""
    import onnx

    from markerdepth.runtime.model_file import graph_digest

    metadata["graph_sha256"] = graph_digest(proto.SerializeToString())
    entry = proto.metadata_props.add()
    entry.key = METADATA_KEY
    entry.value = json.dumps(metadata, allow_nan=False)
    proto.producer_name = "markerdepth"
    proto.doc_string = f"markerdepth range model for marker {metadata['marker'].get('name')!r}"
    onnx.checker.check_model(proto, full_check=True)
    data = proto.SerializeToString()
    if graph_digest(data) != metadata["graph_sha256"]:
        raise RuntimeError("export_onnx: the graph's checksum changed when the metadata was added")
    return data


def networks_entry(metadata: dict, proposer: torch.nn.Module, patch_net: torch.nn.Module) -> NetworkGeometry:
    """Write ``detector.networks`` into ``metadata`` (a shallow copy's detector entry is
    replaced) from the networks being exported: their stride, size unit and patch geometry; the
    working frame's pixels as training recorded them. The same keys, which files before schema
    5 kept among the proposer's settings, are taken out of those. Returns the geometry."""
    det = dict(metadata["detector"])
    settings = dict(det.get("proposer") or {})
    recorded = {**NetworkGeometry().to_dict(), **{k: settings.pop(k) for k in LEGACY_PROPOSER_GEOMETRY if k in settings},
                **(det.get("networks") or {})}
    geometry = NetworkGeometry(stride=int(proposer.stride), size_norm=float(proposer.size_norm),
                               work_pixels=int(recorded["work_pixels"]), patch=int(patch_net.patch),
                               patch_inner=int(patch_net.patch_inner))
    det["proposer"], det["networks"] = settings, geometry.to_dict()
    metadata["detector"] = det
    return geometry


def export_checkpoint(checkpoint, path, opset: int = OPSET, precision: str = "fp32") -> dict:
    """Rebuild a model file from a training checkpoint (``export/checkpoint.py``; a run folder
    or the file): the same metadata as training wrote, the graph at ``opset`` and
    ``precision``, verified against torch and written atomically as ``export_onnx`` does."""
    from .checkpoint import load_checkpoint

    model, proposer, patch_net, metadata = load_checkpoint(checkpoint)
    return export_onnx(model, metadata, path, proposer=proposer, patch_net=patch_net, opset=opset, precision=precision)


def part_feed(name: str, **feeds: np.ndarray) -> dict[str, np.ndarray]:
    """The whole feed of one part of a learned-detector graph this module exports: the given
    inputs, plus ``part`` and the idle tensors of the other parts' inputs (``part_feeds``)."""
    io = {"part_input": PART_INPUT, "parts": PARTS, "part_inputs": PART_INPUTS, "idle_inputs": IDLE_INPUTS}
    return {**part_feeds(io)[name], **feeds}


def verify_against_torch(model: RangeRegressor, onnx_bytes: bytes, proposer: torch.nn.Module | None = None,
                         patch_net: torch.nn.Module | None = None, rtol: float = RTOL, atol: float = ATOL) -> dict:
    """Compare ONNX Runtime with torch on random valid inputs at batch 1 and 64 (and, with the
    detector's networks, on random frames of two sizes and 5 random patches); raise on mismatch."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.log_severity_level = 3
    sess = ort.InferenceSession(onnx_bytes, sess_options=so, providers=["CPUExecutionProvider"])
    worst = 0.0
    pairs = []
    for n, seed in ((1, 1), (64, 2)):
        c, k = random_valid_inputs(n, model.width_m, model.height_m, seed=seed)
        with torch.no_grad():
            ref = [t.numpy() for t in model(torch.from_numpy(c), torch.from_numpy(k))]
        feed = part_feed("range", corners=c, intrinsics=k) if proposer is not None else {"corners": c, "intrinsics": k}
        got = sess.run(list(OUTPUT_NAMES), feed)
        pairs += [(name, a, b, n) for name, a, b in zip(OUTPUT_NAMES, ref, got)]
    if proposer is not None:
        rng = np.random.default_rng(3)
        c, k = random_valid_inputs(1, model.width_m, model.height_m, seed=4)
        for hw in ((240, 320), (184, 328)):
            img = rng.uniform(0, 255, (1, *hw, 3)).astype(np.float32)
            with torch.no_grad():
                out = proposer(torch.from_numpy(img))
                ref = torch.cat([torch.sigmoid(out[:, :1]), out[:, 1:]], dim=1).numpy()
            got = sess.run([PROPOSAL_OUTPUT], part_feed("proposal", image=img))[0]
            pairs.append((PROPOSAL_OUTPUT, ref, got, 1))
        patch = rng.uniform(0, 255, (5, patch_net.patch, patch_net.patch, 3)).astype(np.float32)
        with torch.no_grad():
            ref = patch_net(torch.from_numpy(patch)).numpy()
        got = sess.run([PATCH_OUTPUT], part_feed("patch", patch=patch))[0]
        pairs.append((PATCH_OUTPUT, ref, got, 5))
    for name, a, b, n in pairs:
        if a.shape != b.shape:
            raise RuntimeError(f"ONNX output {name} has shape {b.shape}, torch {a.shape}")
        err = np.abs(a - b) - rtol * np.abs(a)
        if np.any(err > atol):
            raise RuntimeError(f"ONNX output {name} differs from torch by up to {np.abs(a - b).max():.3g} (batch {n})")
        worst = max(worst, float((np.abs(a - b) / (np.abs(a) + atol)).max()))
    return {"checked_batches": [1, 64], "checked_proposer": proposer is not None, "max_rel_diff": worst,
            "rtol": rtol, "atol": atol}


def build_metadata(template_gray: np.ndarray, marker: dict, camera: dict, detector_config: dict,
                   power_fit: dict | None = None, training: dict | None = None,
                   proposer_config: dict | None = None, refine_config: dict | None = None,
                   work_pixels: int = WORK_PIXELS) -> dict:
    """The metadata dict of a model file (schema in ``markerdepth.runtime.model_file``); ``work_pixels``:
    the proposer's working frame in training (the rest of ``detector.networks`` is written at
    export, from the networks)."""
    from datetime import datetime, timezone

    from markerdepth import __version__
    from markerdepth.contract import FORMAT, SCHEMA_VERSION
    from markerdepth.runtime.model_file import encode_template

    return {
        "schema_version": SCHEMA_VERSION, "format": FORMAT, "package_version": __version__,
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "marker": dict(marker),
        "template": encode_template(template_gray),
        "detector": ({"kind": "sift-magsac-ecc", "config": dict(detector_config)} if proposer_config is None else
                     {"kind": "learned", "config": dict(detector_config), "proposer": dict(proposer_config),
                      "refine": dict(refine_config or {}), "networks": NetworkGeometry(work_pixels=work_pixels).to_dict()}),
        "camera": dict(camera),
        "power_fit": power_fit,
        "training": dict(training or {}),
    }


def export_physics_model(template_bgr: np.ndarray, name: str, width_m: float, height_m: float, path,
                         hfov_deg: float = 62.0, image_size=(640, 480)) -> Path:
    """Export an untrained model: the closed-form pose range with the default 2 % sigma.

    No rendering or training (a second or two): for tests, benchmarks of the runtime path,
    and as the physics reference a trained model must beat.
    """
    from markerdepth.detect import DetectorConfig, TemplateDetector
    from markerdepth.geometry.camera import intrinsics_from_hfov

    det = TemplateDetector(template_bgr, DetectorConfig(), name=name)
    camera = {"mode": "hfov", "hfov_deg": float(hfov_deg), "image_size": list(image_size),
              "intrinsics": intrinsics_from_hfov(hfov_deg, *image_size).tolist()}
    meta = build_metadata(det.template, {"name": name, "width_m": width_m, "height_m": height_m}, camera,
                          DetectorConfig().to_dict(), training={"untrained": True})
    export_onnx(RangeRegressor(width_m, height_m), meta, path)
    return Path(path)
