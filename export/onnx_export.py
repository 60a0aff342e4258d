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


class _ExportWrapper(torch.nn.Module):
    def __init__(self, model: RangeRegressor):
        super().__init__()
        self.model = model

    def forward(self, corners, intrinsics):
        return self.model(corners, intrinsics)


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


def export_onnx(model: RangeRegressor, metadata: dict, path) -> dict:
    """Export, embed metadata, verify, write atomically. Returns a verification report."""
    import onnx

    model = model.eval()
    metadata = dict(metadata)
    metadata.setdefault("io", {})
    metadata["io"] = {
        "inputs": {"corners": "(B, 4, 2) float32 px, TL TR BR BL", "intrinsics": "(B, 4) float32 fx, fy, cx, cy px"},
        "outputs": list(OUTPUT_NAMES),
        "opset": OPSET,
    }
    validate_metadata(metadata, "export metadata")
    c, k = random_valid_inputs(8, model.width_m, model.height_m)
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            _ExportWrapper(model), (torch.from_numpy(c), torch.from_numpy(k)), buf,
            input_names=["corners", "intrinsics"], output_names=list(OUTPUT_NAMES),
            dynamic_axes={n: {0: "batch"} for n in ["corners", "intrinsics", *OUTPUT_NAMES]},
            opset_version=OPSET, dynamo=False,
        )
    proto = onnx.load_from_string(buf.getvalue())
    entry = proto.metadata_props.add()
    entry.key = METADATA_KEY
    entry.value = json.dumps(metadata, allow_nan=False)
    proto.producer_name = "markerdepth"
    proto.doc_string = f"markerdepth range model for marker {metadata['marker'].get('name')!r}"
    onnx.checker.check_model(proto, full_check=True)
    data = proto.SerializeToString()
    report = verify_against_torch(model, data)
    atomic_write_bytes(Path(path), data)
    report["bytes"] = len(data)
    return report


def verify_against_torch(model: RangeRegressor, onnx_bytes: bytes) -> dict:
    """Compare ONNX Runtime with torch on random valid inputs at batch 1 and 64; raise on mismatch."""
    import onnxruntime as ort

    sess = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    worst = 0.0
    for n, seed in ((1, 1), (64, 2)):
        c, k = random_valid_inputs(n, model.width_m, model.height_m, seed=seed)
        with torch.no_grad():
            ref = [t.numpy() for t in model(torch.from_numpy(c), torch.from_numpy(k))]
        got = sess.run(list(OUTPUT_NAMES), {"corners": c, "intrinsics": k})
        for name, a, b in zip(OUTPUT_NAMES, ref, got):
            if a.shape != b.shape:
                raise RuntimeError(f"ONNX output {name} has shape {b.shape}, torch {a.shape}")
            err = np.abs(a - b) - RTOL * np.abs(a)
            if np.any(err > ATOL):
                raise RuntimeError(f"ONNX output {name} differs from torch by up to {np.abs(a - b).max():.3g} (batch {n})")
            worst = max(worst, float((np.abs(a - b) / (np.abs(a) + ATOL)).max()))
    return {"checked_batches": [1, 64], "max_rel_diff": worst, "rtol": RTOL, "atol": ATOL}


def build_metadata(template_gray: np.ndarray, marker: dict, camera: dict, detector_config: dict,
                   power_fit: dict | None = None, training: dict | None = None) -> dict:
    """The metadata dict of a model file (schema in ``markerdepth.model_file``)."""
    from datetime import datetime, timezone

    from markerdepth import __version__
    from markerdepth.model_file import FORMAT, SCHEMA_VERSION, encode_template

    return {
        "schema_version": SCHEMA_VERSION, "format": FORMAT, "package_version": __version__,
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "marker": dict(marker),
        "template": encode_template(template_gray),
        "detector": {"kind": "sift-magsac-ecc", "config": dict(detector_config)},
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
