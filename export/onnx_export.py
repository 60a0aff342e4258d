"""Export a trained ``RangeRegressor`` to one self-contained ONNX file and verify it.

The file holds the differentiable geometry and the MLP (opset 17, no external data) and a
``markerdepth`` metadata entry (JSON, see ``markerdepth.model_file``). After export the file
is checked with ``onnx.checker`` and ONNX Runtime's outputs are compared with torch's on
random valid inputs at batch sizes 1 and 64. It is written atomically: an interrupted export
leaves no file behind.
"""
from __future__ import annotations

import io
import json
import warnings
from pathlib import Path

import numpy as np
import torch

from markerdepth.atomic import atomic_write_bytes
from markerdepth.model_file import METADATA_KEY, validate_metadata
from markerdepth.models.regressor import OUTPUT_NAMES, RangeRegressor

OPSET = 17
# float32 graph vs float32 torch: relative tolerance on every output
RTOL = 1e-3
ATOL = 1e-4


PROPOSAL_OUTPUT = "proposal"
PATCH_OUTPUT = "patch_delta"
DUMMY_IMAGE_HW = (16, 16)  # the image fed when only the range outputs are wanted


class _ExportWrapper(torch.nn.Module):
    def __init__(self, model: RangeRegressor):
        super().__init__()
        self.model = model

    def forward(self, corners, intrinsics):
        return self.model(corners, intrinsics)


class _CombinedWrapper(torch.nn.Module):
    """Range model, proposer and patch network in one graph: inputs ``corners``,
    ``intrinsics``, ``image``, ``patch``; outputs the range names, ``proposal``
    ``(1, 12, h/8, w/8)`` (heat as a probability) and ``patch_delta`` ``(N, 8)``. The parts share
    no node; the runtime feeds a small dummy to the parts it does not need."""

    def __init__(self, model: RangeRegressor, proposer: torch.nn.Module, patch_net: torch.nn.Module):
        super().__init__()
        self.model = model
        self.proposer = proposer
        self.patch_net = patch_net

    def forward(self, corners, intrinsics, image, patch):
        out = self.proposer(image)
        proposal = torch.cat([torch.sigmoid(out[:, :1]), out[:, 1:]], dim=1)
        return (*self.model(corners, intrinsics), proposal, self.patch_net(patch))


def random_valid_inputs(n: int, width_m: float, height_m: float, image_size=(640, 480), hfov_deg=62.0,
                        seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Corners of ``n`` random in-view marker poses and their intrinsics (float32)."""
    import math

    from markerdepth.camera import intrinsics_from_hfov
    from markerdepth.geometry import marker_object_points, project_points, rotation_from_angles

    rng = np.random.default_rng(seed)
    K = intrinsics_from_hfov(hfov_deg, *image_size)
    cs, ks = [], []
    while len(cs) < n:
        r = math.exp(rng.uniform(math.log(0.3), math.log(10)))
        R = rotation_from_angles(*rng.uniform(-50, 50, 2), rng.uniform(-180, 180))
        t = np.array([rng.uniform(-0.3, 0.3) * r, rng.uniform(-0.2, 0.2) * r, r])
        c = project_points(marker_object_points(width_m, height_m), R, t, K)
        if np.linalg.norm(c[0] - c[1]) < 6:
            continue
        cs.append(c)
        ks.append(K)
    return np.asarray(cs, np.float32), np.asarray(ks, np.float32)


def export_onnx(model: RangeRegressor, metadata: dict, path, proposer: torch.nn.Module | None = None,
                patch_net: torch.nn.Module | None = None) -> dict:
    """Export, embed metadata, verify, write atomically. Returns a verification report.

    With ``proposer`` and ``patch_net`` (``markerdepth.models.proposer``'s ``MarkerProposer``
    and ``PatchRefiner``) the graph also takes ``image`` ``(1, H, W, 3)`` and ``patch``
    ``(N, 64, 64, 3)`` float32 BGR 0-255 and returns ``proposal`` and ``patch_delta``; the
    metadata's detector entry must then be of kind ``learned``."""
    import onnx

    model = model.eval()
    metadata = dict(metadata)
    metadata.setdefault("io", {})
    inputs = {"corners": "(B, 4, 2) float32 px, TL TR BR BL", "intrinsics": "(B, 4) float32 fx, fy, cx, cy px"}
    names = ["corners", "intrinsics"]
    outputs = list(OUTPUT_NAMES)
    dyn = {n: {0: "batch"} for n in ["corners", "intrinsics", *OUTPUT_NAMES]}
    c, k = random_valid_inputs(8, model.width_m, model.height_m)
    args = (torch.from_numpy(c), torch.from_numpy(k))
    wrapper: torch.nn.Module = _ExportWrapper(model).eval()
    if (proposer is None) != (patch_net is None):
        raise ValueError("export_onnx: give both the proposer and the patch network, or neither")
    if proposer is not None:
        proposer, patch_net = proposer.eval(), patch_net.eval()
        inputs["image"] = "(1, H, W, 3) float32 BGR 0-255, H and W multiples of 8"
        inputs["patch"] = "(N, 64, 64, 3) float32 BGR 0-255 canonical patches"
        names += ["image", "patch"]
        dyn["image"] = {1: "height", 2: "width"}
        dyn["patch"] = {0: "patches"}
        dyn[PROPOSAL_OUTPUT] = {2: "cells_y", 3: "cells_x"}
        dyn[PATCH_OUTPUT] = {0: "patches"}
        args = (*args, torch.zeros(1, 240, 320, 3), torch.zeros(2, 64, 64, 3))
        # a wrapper left in training mode exports batch norm wrongly
        wrapper = _CombinedWrapper(model, proposer, patch_net).eval()
    metadata["io"] = {"inputs": inputs, "outputs": outputs, "opset": OPSET}
    if proposer is not None:
        metadata["io"]["proposal_output"] = PROPOSAL_OUTPUT
        metadata["io"]["patch_output"] = PATCH_OUTPUT
    validate_metadata(metadata, "export metadata")
    if (proposer is not None) != (metadata["detector"].get("kind") == "learned"):
        raise ValueError("export_onnx: a proposer needs a detector entry of kind 'learned', and only then")
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            wrapper, args, buf, input_names=names,
            output_names=outputs + ([PROPOSAL_OUTPUT, PATCH_OUTPUT] if proposer is not None else []),
            dynamic_axes=dyn, opset_version=OPSET, dynamo=False,
        )
    proto = onnx.load_from_string(buf.getvalue())
    entry = proto.metadata_props.add()
    entry.key = METADATA_KEY
    entry.value = json.dumps(metadata, allow_nan=False)
    proto.producer_name = "markerdepth"
    proto.doc_string = f"markerdepth range model for marker {metadata['marker'].get('name')!r}"
    onnx.checker.check_model(proto, full_check=True)
    data = proto.SerializeToString()
    report = verify_against_torch(model, data, proposer, patch_net)
    atomic_write_bytes(Path(path), data)
    report["bytes"] = len(data)
    return report


def dummy_feeds() -> dict:
    """What a combined graph is fed for the parts whose outputs are not wanted."""
    return {"image": np.zeros((1, *DUMMY_IMAGE_HW, 3), np.float32), "patch": np.zeros((1, 64, 64, 3), np.float32)}


def verify_against_torch(model: RangeRegressor, onnx_bytes: bytes, proposer: torch.nn.Module | None = None,
                         patch_net: torch.nn.Module | None = None) -> dict:
    """Compare ONNX Runtime with torch on random valid inputs at batch 1 and 64 (and, with the
    detector's networks, on random frames of two sizes and 5 random patches); raise on mismatch."""
    import onnxruntime as ort

    sess = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    worst = 0.0
    pairs = []
    for n, seed in ((1, 1), (64, 2)):
        c, k = random_valid_inputs(n, model.width_m, model.height_m, seed=seed)
        with torch.no_grad():
            ref = [t.numpy() for t in model(torch.from_numpy(c), torch.from_numpy(k))]
        feed = {"corners": c, "intrinsics": k}
        if proposer is not None:
            feed.update(dummy_feeds())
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
            got = sess.run([PROPOSAL_OUTPUT], {"corners": c, "intrinsics": k, "image": img,
                                               "patch": dummy_feeds()["patch"]})[0]
            pairs.append((PROPOSAL_OUTPUT, ref, got, 1))
        patch = rng.uniform(0, 255, (5, 64, 64, 3)).astype(np.float32)
        with torch.no_grad():
            ref = patch_net(torch.from_numpy(patch)).numpy()
        got = sess.run([PATCH_OUTPUT], {"corners": c, "intrinsics": k, "patch": patch, **{
            "image": dummy_feeds()["image"]}})[0]
        pairs.append((PATCH_OUTPUT, ref, got, 5))
    for name, a, b, n in pairs:
        if a.shape != b.shape:
            raise RuntimeError(f"ONNX output {name} has shape {b.shape}, torch {a.shape}")
        err = np.abs(a - b) - RTOL * np.abs(a)
        if np.any(err > ATOL):
            raise RuntimeError(f"ONNX output {name} differs from torch by up to {np.abs(a - b).max():.3g} (batch {n})")
        worst = max(worst, float((np.abs(a - b) / (np.abs(a) + ATOL)).max()))
    return {"checked_batches": [1, 64], "checked_proposer": proposer is not None, "max_rel_diff": worst,
            "rtol": RTOL, "atol": ATOL}


def build_metadata(template_gray: np.ndarray, marker: dict, camera: dict, detector_config: dict,
                   power_fit: dict | None = None, training: dict | None = None,
                   proposer_config: dict | None = None, refine_config: dict | None = None) -> dict:
    """The metadata dict of a model file (schema in ``markerdepth.model_file``)."""
    from datetime import datetime, timezone

    from markerdepth import __version__
    from markerdepth.model_file import FORMAT, SCHEMA_VERSION, encode_template

    return {
        "schema_version": SCHEMA_VERSION, "format": FORMAT, "package_version": __version__,
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "marker": dict(marker),
        "template": encode_template(template_gray),
        "detector": ({"kind": "sift-magsac-ecc", "config": dict(detector_config)} if proposer_config is None else
                     {"kind": "learned", "config": dict(detector_config), "proposer": dict(proposer_config),
                      "refine": dict(refine_config or {})}),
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
    from markerdepth.camera import intrinsics_from_hfov
    from markerdepth.detect import DetectorConfig, TemplateDetector

    det = TemplateDetector(template_bgr, DetectorConfig(), name=name)
    camera = {"mode": "hfov", "hfov_deg": float(hfov_deg), "image_size": list(image_size),
              "intrinsics": intrinsics_from_hfov(hfov_deg, *image_size).tolist()}
    meta = build_metadata(det.template, {"name": name, "width_m": width_m, "height_m": height_m}, camera,
                          DetectorConfig().to_dict(), training={"untrained": True})
    export_onnx(RangeRegressor(width_m, height_m), meta, path)
    return Path(path)
