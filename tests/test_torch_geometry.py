"""Tests of the differentiable marker geometry (markerdepth.models.torch_geometry)."""
from __future__ import annotations

import io
import math
import warnings

import numpy as np
import pytest
import torch

from markerdepth.geometry import planar as ng
from markerdepth.geometry.camera import intrinsics_from_hfov
from markerdepth.models import torch_geometry as g

torch.set_num_threads(1)

INTR = intrinsics_from_hfov(62.0, 640, 480)
POSE_KEYS = ("R", "t", "range", "depth", "view_angle_deg", "tilt_deg", "pan_deg", "normal", "scale_ratio")
ANGLE_KEYS = ("view_angle_deg", "tilt_deg", "pan_deg")


def sample_poses(n: int, seed: int, max_view_deg: float = 70.0, size: tuple[float, float] | None = None) -> dict:
    """``n`` random marker poses fully in view of a 640x480, hfov 62 camera.

    Range 0.3-10 m (log-uniform), marker 0.05-0.5 m wide, aspect 0.5-1.5, any roll, view
    angle up to ``max_view_deg`` (``size`` = (W, H) fixes the marker); ground truth from
    ``markerdepth.geometry.planar``."""
    rng = np.random.default_rng(seed)
    rows: list = []
    while len(rows) < n:
        w = rng.uniform(0.05, 0.5)
        h = w * rng.uniform(0.5, 1.5)
        if size is not None:
            w, h = size
        r = math.exp(rng.uniform(math.log(0.3), math.log(10.0)))
        d = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.4, 0.4), 1.0])
        t = r * d / np.linalg.norm(d)
        rot = ng.rotation_from_angles(rng.uniform(-75, 75), rng.uniform(-75, 75), rng.uniform(-180, 180))
        truth = ng.angles_from_pose(rot, t)
        if truth["view_angle_deg"] > max_view_deg or t[2] < 0.2:
            continue
        c = ng.project_points(ng.marker_object_points(w, h), rot, t, INTR)
        if c[:, 0].min() < 0 or c[:, 0].max() > 639 or c[:, 1].min() < 0 or c[:, 1].max() > 479:
            continue
        if ng.shoelace_area(c) < 16.0:  # at least ~4x4 px
            continue
        rows.append((c, w, h, rot, t, truth))
    return {
        "corners": torch.tensor(np.stack([r[0] for r in rows])),
        "intr": torch.tensor(INTR).reshape(1, 4).expand(n, 4).contiguous(),
        "w": torch.tensor([r[1] for r in rows], dtype=torch.float64),
        "h": torch.tensor([r[2] for r in rows], dtype=torch.float64),
        "R": np.stack([r[3] for r in rows]),
        "t": np.stack([r[4] for r in rows]),
        "truth": [r[5] for r in rows],
    }


@pytest.fixture(scope="module")
def poses() -> dict:
    return sample_poses(100, seed=7)


# ----------------------------------------------------------------------------- shapes & checks


@pytest.mark.parametrize("b", [1, 9])
def test_output_shapes(b):
    data = sample_poses(b, seed=b)
    c, k = data["corners"], data["intr"]
    assert g.normalize_corners(c, k).shape == (b, 4, 2)
    assert g.normalize_corners(c, k[:1]).shape == (b, 4, 2)  # (1, 4) broadcasts
    assert g.shoelace_area(c).shape == (b,)
    assert g.thesis_box_area(c).shape == (b,)
    assert g.edge_lengths(c).shape == (b, 4)
    assert g.diagonal_lengths(c).shape == (b, 2)
    assert g.square_to_quad_homography(c).shape == (b, 3, 3)
    assert g.rect_to_quad_homography(c, 0.3, 0.2).shape == (b, 3, 3)
    assert g.area_range(c, k, 0.3, 0.2).shape == (b,)
    for method in g.POSE_METHODS:
        out = g.pose_from_corners(c, k, data["w"], data["h"], method=method)
        assert set(out) == set(POSE_KEYS)
        assert out["R"].shape == (b, 3, 3) and out["t"].shape == (b, 3) and out["normal"].shape == (b, 3)
        for key in ("range", "depth", "view_angle_deg", "tilt_deg", "pan_deg", "scale_ratio"):
            assert out[key].shape == (b,), key
            assert out[key].dtype == torch.float64
    out = g.MarkerGeometry(0.3, 0.2)(c.float(), k.float())
    assert out["range"].shape == (b,) and out["range"].dtype == torch.float32


@pytest.mark.parametrize(
    "corners, intr, needle",
    [
        (torch.zeros(3, 4), None, "corners must be (B, 4, 2), got (3, 4)"),
        (torch.zeros(2, 3, 2), None, "got (2, 3, 2)"),
        (torch.zeros(2, 4, 2, 1), None, "got (2, 4, 2, 1)"),
        (torch.zeros(2, 4, 2, dtype=torch.int64), None, "floating-point"),
        (np.zeros((2, 4, 2)), None, "torch.Tensor"),
        (torch.zeros(2, 4, 2), torch.zeros(2, 3), "intrinsics must be (B, 4) = (fx, fy, cx, cy), got (2, 3)"),
        (torch.zeros(2, 4, 2), torch.zeros(4), "got (4,)"),
        (torch.zeros(2, 4, 2), torch.zeros(3, 4), "B = 2 as in corners (2, 4, 2), got (3, 4)"),
    ],
)
def test_bad_shapes_raise(corners, intr, needle):
    with pytest.raises(ValueError) as err:
        g.check_corners_intrinsics(corners, intr)
    assert needle in str(err.value)
    if intr is not None and isinstance(corners, torch.Tensor) and corners.is_floating_point():
        with pytest.raises(ValueError, match="intrinsics"):
            g.pose_from_corners(corners, intr, 0.3, 0.2)
    elif intr is None:
        with pytest.raises(ValueError, match="corners"):
            g.shoelace_area(corners)


def test_bad_sizes_and_options_raise():
    c = torch.rand(2, 4, 2) * 100
    k = torch.tensor([[500.0, 500.0, 320.0, 240.0]])
    for bad in (0.0, -1.0, float("nan"), "wide"):
        with pytest.raises(ValueError, match="width_m must be a positive number"):
            g.rect_to_quad_homography(c, bad, 0.2)
        with pytest.raises(ValueError, match="width_m"):
            g.MarkerGeometry(bad, 0.2)
    with pytest.raises(ValueError, match=r"height_m must be .* got shape \(3,\)"):
        g.pose_from_corners(c, k, 0.3, torch.ones(3))
    with pytest.raises(ValueError, match="method must be one of"):
        g.pose_from_corners(c, k, 0.3, 0.2, method="svd")
    with pytest.raises(ValueError, match="lambda_mode must be one of"):
        g.pose_from_corners(c, k, 0.3, 0.2, method="homography", lambda_mode="median")


# ----------------------------------------------------------------------------- values


def test_2d_measures_match_numpy(poses):
    c = poses["corners"]
    cn = c.numpy()
    np.testing.assert_allclose(g.shoelace_area(c).numpy(), ng.shoelace_area(cn), rtol=1e-12)
    np.testing.assert_allclose(g.thesis_box_area(c).numpy(), ng.thesis_box_area(cn), rtol=1e-12)
    np.testing.assert_allclose(g.edge_lengths(c).numpy(), ng.edge_lengths(cn), rtol=1e-12)
    diag = np.stack([np.linalg.norm(cn[:, 2] - cn[:, 0], axis=-1), np.linalg.norm(cn[:, 3] - cn[:, 1], axis=-1)], -1)
    np.testing.assert_allclose(g.diagonal_lengths(c).numpy(), diag, rtol=1e-12)
    # a 40 x 20 axis-aligned rectangle, either orientation
    rect = torch.tensor([[[10.0, 5.0], [50.0, 5.0], [50.0, 25.0], [10.0, 25.0]]], dtype=torch.float64)
    for quad in (rect, rect.flip(1)):
        assert g.shoelace_area(quad).item() == pytest.approx(800.0)
        assert g.thesis_box_area(rect).item() == pytest.approx(800.0)
    assert g.edge_lengths(rect)[0].tolist() == pytest.approx([40.0, 20.0, 40.0, 20.0])
    assert g.diagonal_lengths(rect)[0].tolist() == pytest.approx([math.hypot(40, 20)] * 2)


def test_normalize_corners_values():
    c = torch.tensor([[[319.5, 239.5], [819.5, 39.5], [0.0, 0.0], [100.0, 400.0]]], dtype=torch.float64)
    k = torch.tensor([[500.0, 400.0, 319.5, 239.5]], dtype=torch.float64)
    expect = (c - torch.tensor([319.5, 239.5], dtype=torch.float64)) / torch.tensor([500.0, 400.0], dtype=torch.float64)
    torch.testing.assert_close(g.normalize_corners(c, k), expect, rtol=0, atol=1e-15)
    assert g.normalize_corners(c, k)[0, 1].tolist() == pytest.approx([1.0, -0.5])


def _apply(hom: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) homographies applied to (B, N, 2) points."""
    ph = torch.cat([pts, torch.ones_like(pts[..., :1])], -1) @ hom.transpose(1, 2)
    return ph[..., :2] / ph[..., 2:]


def test_homographies_map_corners_exactly(poses):
    c = poses["corners"]
    b = c.shape[0]
    hsq = g.square_to_quad_homography(c)
    unit = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], dtype=torch.float64).expand(b, 4, 2)
    torch.testing.assert_close(_apply(hsq, unit), c, rtol=0, atol=1e-9)
    torch.testing.assert_close(hsq[:, 2, 2], torch.ones(b, dtype=torch.float64), rtol=0, atol=1e-12)
    hr = g.rect_to_quad_homography(c, poses["w"], poses["h"])
    obj = torch.stack([torch.tensor(ng.marker_object_points(w, h)[:, :2]) for w, h in zip(poses["w"].tolist(), poses["h"].tolist())])
    torch.testing.assert_close(_apply(hr, obj), c, rtol=0, atol=1e-9)
    # an interior point: the marker centre maps to the projection of the centre
    centre = torch.tensor(np.stack([ng.project_points(np.zeros((1, 3)), r, t, INTR) for r, t in zip(poses["R"], poses["t"])]))
    torch.testing.assert_close(_apply(hr, torch.zeros(b, 1, 2, dtype=torch.float64)), centre, rtol=0, atol=1e-8)
    # float width equals per-sample tensor width
    torch.testing.assert_close(g.rect_to_quad_homography(c[:1], float(poses["w"][0]), float(poses["h"][0])), hr[:1])


@pytest.mark.parametrize("method", g.POSE_METHODS)
def test_pose_round_trip_matches_ground_truth(poses, method):
    out = g.pose_from_corners(poses["corners"], poses["intr"], poses["w"], poses["h"], method=method)
    np.testing.assert_allclose(out["R"].numpy(), poses["R"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(out["t"].numpy(), poses["t"], rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(out["normal"].numpy(), poses["R"][:, :, 2], rtol=0, atol=1e-9)
    truth = poses["truth"]
    for key, tkey in [("range", "range_m"), ("depth", "depth_m")]:
        np.testing.assert_allclose(out[key].numpy(), [d[tkey] for d in truth], rtol=1e-9)
    for key in ANGLE_KEYS:
        np.testing.assert_allclose(out[key].numpy(), [d[key] for d in truth], rtol=0, atol=1e-7)
    np.testing.assert_allclose(out["scale_ratio"].numpy(), 1.0, rtol=1e-9)
    det = torch.linalg.det(out["R"]).numpy()
    np.testing.assert_allclose(det, 1.0, rtol=0, atol=1e-12)
    assert float(out["view_angle_deg"].max()) > 45.0  # the sample covers oblique views


def test_ippe_agrees_with_opencv_on_noisy_corners():
    data = sample_poses(60, seed=11)
    noisy = data["corners"] + 0.5 * torch.randn(data["corners"].shape, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    out = g.pose_from_corners(noisy, data["intr"], data["w"], data["h"])
    for i in range(noisy.shape[0]):
        rot, t = ng.pose_ippe(noisy[i].numpy(), INTR, float(data["w"][i]), float(data["h"][i]))
        np.testing.assert_allclose(out["R"][i].numpy(), rot, rtol=0, atol=1e-6)
        np.testing.assert_allclose(out["t"][i].numpy(), t, rtol=1e-7, atol=1e-9)


def test_ippe_beats_homography_decomposition_under_noise():
    data = sample_poses(300, seed=5)
    noise = 0.3 * torch.randn(data["corners"].shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    truth = torch.tensor([d["range_m"] for d in data["truth"]])
    err = {}
    for method in g.POSE_METHODS:
        out = g.pose_from_corners(data["corners"] + noise, data["intr"], data["w"], data["h"], method=method)
        err[method] = ((out["range"] - truth) / truth).abs().median().item()
    assert err["ippe"] < 0.01  # ~0.3 % measured
    assert err["ippe"] < 0.5 * err["homography"]


def test_area_range_face_on_on_axis():
    for z in (0.5, 2.0, 9.0):
        c = ng.project_points(ng.marker_object_points(0.4, 0.3), np.eye(3), np.array([0.0, 0.0, z]), INTR)
        ct = torch.tensor(c)[None]
        k = torch.tensor(INTR)[None]
        assert g.area_range(ct, k, 0.4, 0.3).item() == pytest.approx(z, rel=1e-12)
        for method in g.POSE_METHODS:
            out = g.pose_from_corners(ct, k, 0.4, 0.3, method=method)
            assert out["range"].item() == pytest.approx(z, rel=1e-10)
            # face on, IPPE takes sin(view) from a sqrt of a rounding-level difference (~4e-8 rad)
            assert out["view_angle_deg"].item() == pytest.approx(0.0, abs=1e-5)


def test_marker_geometry_module(poses):
    mod = g.MarkerGeometry(0.25, 0.15)
    assert mod.width_m.item() == 0.25 and mod.height_m.dtype == torch.float64 and {n for n, _ in mod.named_buffers()} == {"width_m", "height_m"}
    c = poses["corners"][:5]
    k = poses["intr"][:5]
    ref = g.pose_from_corners(c, k, 0.25, 0.15)
    out = mod.double()(c, k)
    for key in POSE_KEYS:
        torch.testing.assert_close(out[key], ref[key])
    assert "width_m=0.25" in repr(mod)
    hom = g.MarkerGeometry(0.25, 0.15, method="homography").double()(c, k)
    torch.testing.assert_close(hom["range"], g.pose_from_corners(c, k, 0.25, 0.15, method="homography")["range"])
    with pytest.raises(ValueError, match="method"):
        g.MarkerGeometry(0.25, 0.15, method="pnp")


# ----------------------------------------------------------------------------- gradients


def _valid_batch(n: int = 3, seed: int = 21) -> dict:
    data = sample_poses(n, seed=seed, max_view_deg=60.0)
    data["corners"] = data["corners"].clone().requires_grad_(True)
    return data


def test_gradcheck_2d_measures_and_homographies():
    data = _valid_batch()
    c = data["corners"]
    for fn in (g.shoelace_area, g.thesis_box_area, g.edge_lengths, g.diagonal_lengths, g.square_to_quad_homography):
        assert torch.autograd.gradcheck(fn, (c,), eps=1e-6, atol=1e-6, rtol=1e-5), fn.__name__
    assert torch.autograd.gradcheck(lambda x: g.rect_to_quad_homography(x, 0.3, 0.2), (c,), eps=1e-6, atol=1e-6)
    k = data["intr"].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(g.normalize_corners, (c, k), eps=1e-6, atol=1e-6)
    assert torch.autograd.gradcheck(lambda x: g.area_range(x, data["intr"], 0.3, 0.2), (c,), eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("method", g.POSE_METHODS)
def test_gradcheck_pose(method):
    data = _valid_batch()

    def fn(corners, intr, w):
        out = g.pose_from_corners(corners, intr, w, data["h"], method=method)
        return out["range"], out["view_angle_deg"], out["tilt_deg"], out["pan_deg"], out["t"]

    k = data["intr"].clone().requires_grad_(True)
    w = data["w"].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(fn, (data["corners"], k, w), eps=1e-6, atol=1e-5, rtol=1e-4)


DEGENERATE = {
    "all_equal": [[100, 100]] * 4,
    "all_at_principal_point": [[319.5, 239.5]] * 4,
    "three_collinear": [[100, 100], [200, 100], [300, 100], [100, 200]],
    "all_collinear": [[100, 100], [200, 100], [300, 100], [400, 100]],
    "zero_area_pairs": [[100, 100], [100, 100], [200, 200], [200, 200]],
    "two_equal": [[100, 100], [100, 100], [200, 200], [100, 200]],
    "bowtie": [[100, 100], [200, 200], [200, 100], [100, 200]],
    "extreme_perspective": [[0, 0], [1, 0], [1000, 1000], [0, 1]],
}


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_degenerate_quads_finite_values_and_gradients(dtype):
    k = torch.tensor(INTR, dtype=dtype).reshape(1, 4)
    for name, quad in DEGENERATE.items():
        c = torch.tensor([quad], dtype=dtype, requires_grad=True)
        outputs = {
            "shoelace": g.shoelace_area(c), "box": g.thesis_box_area(c), "edges": g.edge_lengths(c),
            "diagonals": g.diagonal_lengths(c), "square_h": g.square_to_quad_homography(c),
            "rect_h": g.rect_to_quad_homography(c, 0.3, 0.2), "area_range": g.area_range(c, k, 0.3, 0.2),
        }
        for method in g.POSE_METHODS:
            for key, val in g.pose_from_corners(c, k, 0.3, 0.2, method=method).items():
                outputs[f"{method}.{key}"] = val
        for key, val in outputs.items():
            assert torch.isfinite(val).all(), f"{name}: {key} value {val}"
            (grad,) = torch.autograd.grad(val.sum(), c, retain_graph=True)
            assert torch.isfinite(grad).all(), f"{name}: {key} gradient {grad}"


# ----------------------------------------------------------------------------- ONNX


@pytest.mark.parametrize("method", g.POSE_METHODS)
def test_onnx_export_matches_torch(method):
    ort = pytest.importorskip("onnxruntime")
    onnx = pytest.importorskip("onnx")
    mod = g.MarkerGeometry(0.3, 0.2, method=method).eval()
    data = sample_poses(64, seed=3, size=(0.3, 0.2))
    corners, intr = data["corners"].float(), data["intr"].float()
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the legacy exporter's deprecation notices
        torch.onnx.export(
            mod, (corners[:2], intr[:2]), buf, dynamo=False, opset_version=17,
            input_names=["corners", "intrinsics"], output_names=list(POSE_KEYS),
            dynamic_axes={"corners": {0: "B"}, "intrinsics": {0: "B"}, **{n: {0: "B"} for n in POSE_KEYS}},
        )
    model = onnx.load_from_string(buf.getvalue())
    ops = {node.op_type for node in model.graph.node}
    assert not ops & {"Loop", "If", "Scan", "Einsum"}, ops
    sess = ort.InferenceSession(buf.getvalue(), providers=["CPUExecutionProvider"])
    for b in (1, 64):
        got = sess.run(list(POSE_KEYS), {"corners": corners[:b].numpy(), "intrinsics": intr[:b].numpy()})
        ref = mod(corners[:b], intr[:b])
        for key, val in zip(POSE_KEYS, got):
            assert val.shape == tuple(ref[key].shape), key
            # degrees near 0; the rotation's float32 entries (a pose solved through the homography: on an
            # AMD EPYC one entry of 576 differed by 1.6e-5 between torch and ONNX Runtime); metres
            atol = 2e-3 if key in ANGLE_KEYS else 5e-5 if key == "R" else 1e-5
            np.testing.assert_allclose(val, ref[key].numpy(), rtol=1e-4, atol=atol, err_msg=key)
        # and float32 is still close to the float64 ground truth
        np.testing.assert_allclose(got[2], [d["range_m"] for d in data["truth"][:b]], rtol=1e-3)
