"""Camera position from several markers: multilateration, one-marker pose, robustness, room maps."""
from __future__ import annotations

import json

import numpy as np
import pytest

from markerdepth.errors import InputError
from markerdepth.geometry.planar import rotation_from_angles
from markerdepth.apps.locate import (Observation, chi2_ppf, linear_starts, locate_camera, observation_from_result,
                                parse_room_map, pose_from_marker, read_room_map, rotation_from_normal)

# A 5 x 4 x 2.6 m room (z up); four markers on the walls at different heights.
ROOM = {
    "markers": [
        {"name": "clock", "position_m": [2.5, 0.0, 2.0], "normal": [0, 1, 0]},
        {"name": "poster", "position_m": [5.0, 2.0, 1.4], "normal": [-1, 0, 0]},
        {"name": "switch", "position_m": [1.2, 4.0, 1.1], "normal": [0, -1, 0]},
        {"name": "picture", "position_m": [0.0, 1.5, 1.7], "normal": [1, 0, 0]},
        {"name": "tag", "position_m": [3.8, 4.0, 0.6], "normal": [0, -1, 0]},
    ],
    "bounds_m": {"min": [0, 0, 0], "max": [5, 4, 2.6]},
}


def _observe(room, p, yaw_deg, rng, names, range_rel_sigma=0.01, angle_sigma=0.002, with_dirs=True):
    """Simulated detections from a camera at ``p``: ranges with a 1 % sigma (the model's
    calibrated sigma, also reported), directions with ~2 mrad noise (about 1 px)."""
    R_cr = rotation_from_angles(0.0, yaw_deg, 0.0)  # some camera -> room rotation
    obs = []
    for name in names:
        m = room.get(name)
        d = m.position - p
        r = float(np.linalg.norm(d))
        sig = range_rel_sigma * r
        u = R_cr.T @ (d / r) + rng.normal(0, angle_sigma, 3)
        obs.append(Observation(name, r + rng.normal(0, sig), sig, u / np.linalg.norm(u) if with_dirs else None))
    return obs


@pytest.mark.parametrize("bearings", [True, False])
def test_four_wall_markers_median_error_under_2_percent_of_range(bearings):
    """With directions (the runtime's position_m): free camera height. Ranges only: the
    markers' heights differ too little to fix the camera's height, so it is given (a robot's
    camera, +-5 cm), as the thesis' robot would know it."""
    spec = dict(ROOM, camera_height_m=None if bearings else 1.0)
    room = parse_room_map(spec)
    rng = np.random.default_rng(11)
    names = ["clock", "poster", "switch", "picture"]
    errs, ranges, covered = [], [], 0
    for _ in range(150):
        lo_z, hi_z = (0.4, 1.6) if bearings else (0.95, 1.05)
        p = rng.uniform([1.0, 1.0, lo_z], [4.0, 3.0, hi_z])
        obs = _observe(room, p, rng.uniform(0, 360), rng, names, with_dirs=bearings)
        res = locate_camera(room, obs)
        assert res.method == ("multilateration+bearings" if bearings else "multilateration")
        e = np.linalg.norm(res.position - p)
        errs.append(e)
        ranges.append(np.mean([o.range_m for o in obs]))
        covered += int(np.all(np.abs(res.position - p) <= 3 * res.sigma + 1e-9))
    rel = np.median(np.array(errs) / np.array(ranges))
    assert rel <= (0.005 if bearings else 0.02), f"median error {rel:.4f} of the mean range"
    # The covariance means something: 3-sigma boxes hold the truth most of the time.
    assert covered / 150 >= 0.9


def test_one_wrong_marker_is_rejected():
    room = parse_room_map(ROOM)
    rng = np.random.default_rng(5)
    p = np.array([2.2, 1.8, 0.9])
    # Five markers, ranges only: one range 40 % off.
    obs = _observe(room, p, 30.0, rng, ["clock", "poster", "switch", "picture", "tag"], with_dirs=False)
    obs[2].range_m *= 1.4
    res = locate_camera(room, obs)
    assert res.markers_rejected == ["switch"] and "switch" not in res.markers_used
    # Ranges only from wall markers: the height is weak (sigma_m says so), the floor plan is not.
    assert np.linalg.norm(res.position[:2] - p[:2]) < 0.1
    assert np.all(np.abs(res.position - p) <= 3 * res.sigma)
    # Four markers with directions: the wrong one (another picture elsewhere) is identified too.
    obs = _observe(room, p, 30.0, rng, ["clock", "poster", "switch", "picture"])
    obs[1].range_m *= 0.7
    obs[1].direction = rotation_from_angles(0, 25, 0) @ obs[1].direction
    res = locate_camera(room, obs)
    assert res.markers_rejected == ["poster"]
    assert np.linalg.norm(res.position - p) < 0.1 and res.consistent
    # Consistent data: nothing rejected, chi2 within its test.
    obs = _observe(room, p, 30.0, rng, ["clock", "poster", "switch", "picture"])
    res = locate_camera(room, obs)
    assert res.markers_rejected == [] and res.chi2 <= chi2_ppf(0.99, res.dof)


def test_three_markers_mirror_resolved_by_room_side():
    rng = np.random.default_rng(2)
    p = np.array([2.0, 2.5, 1.0])
    # Three markers on one wall: the mirror image lies behind it, ruled out by the normals.
    wall = parse_room_map({"markers": [
        {"name": "a", "position_m": [1.0, 0.0, 1.5], "normal": [0, 1, 0]},
        {"name": "b", "position_m": [3.0, 0.0, 2.0], "normal": [0, 1, 0]},
        {"name": "c", "position_m": [4.0, 0.0, 1.0], "normal": [0, 1, 0]}]})
    obs = _observe(wall, p, 0.0, rng, ["a", "b", "c"], range_rel_sigma=0.002, with_dirs=False)
    res = locate_camera(wall, obs)
    assert np.linalg.norm(res.position - p) < 0.05 and res.dof == 0
    # Three markers on three walls at similar heights: both mirror images are in front of
    # every marker and inside the room: a clear error ...
    room = parse_room_map(ROOM)
    names = ["clock", "poster", "picture"]
    obs = _observe(room, p, 0.0, rng, names, range_rel_sigma=0.002, with_dirs=False)
    with pytest.raises(InputError, match="mirror-image"):
        locate_camera(room, obs)
    # ... unless the camera's height is known
    high = parse_room_map(dict(ROOM, camera_height_m=1.0))
    assert np.linalg.norm(locate_camera(high, obs).position - p) < 0.05
    # ... or the directions are known: the handedness of the triple resolves it, no room rule.
    bare = parse_room_map({"markers": [{"name": m["name"], "position_m": m["position_m"]} for m in ROOM["markers"]]})
    obs = _observe(room, p, 40.0, rng, names, range_rel_sigma=0.002)
    assert np.linalg.norm(locate_camera(bare, obs).position - p) < 0.05


def test_linear_starts_exact_for_noise_free_ranges():
    M = np.array([[0, 0, 0], [4, 0, 1], [0, 3, 2], [4, 3, 0.5]], float)
    p = np.array([1.0, 1.2, 1.5])
    rho = np.linalg.norm(M - p, axis=1)
    assert np.min([np.linalg.norm(s - p) for s in linear_starts(M, rho)]) < 1e-9


def test_pose_from_one_marker_exact_and_fewer_than_three_errors():
    room = parse_room_map(ROOM)
    m = room.get("poster")  # on the x = 5 wall, facing -x
    p = np.array([3.0, 1.2, 1.0])
    R_cr = rotation_from_angles(0.0, 70.0, 0.0) @ rotation_from_angles(10.0, 0, 0)  # camera -> room
    # Marker pose in the camera frame: R = R_cr^T R_m, t = R_cr^T (m - p).
    R = R_cr.T @ m.rotation
    t = R_cr.T @ (m.position - p)
    obs = Observation("poster", float(np.linalg.norm(t)), 0.02, t / np.linalg.norm(t), R)
    res = locate_camera(room, [obs, None])
    assert res.method == "marker-pose"
    np.testing.assert_allclose(res.position, p, atol=1e-9)
    assert np.all(res.sigma > 0)
    # Two posed markers are fused; their covariance shrinks.
    m2 = room.get("clock")
    t2 = R_cr.T @ (m2.position - p)
    obs2 = Observation("clock", float(np.linalg.norm(t2)), 0.02, t2 / np.linalg.norm(t2), R_cr.T @ m2.rotation)
    fused = locate_camera(room, [obs, obs2])
    np.testing.assert_allclose(fused.position, p, atol=1e-9)
    assert fused.method == "marker-pose-fused" and np.all(fused.sigma <= res.sigma + 1e-12)
    # Ranges only, two markers: not enough.
    bare = parse_room_map({"markers": [{"name": "a", "position_m": [0, 0, 1]}, {"name": "b", "position_m": [1, 0, 1]}]})
    with pytest.raises(InputError, match="fewer than three usable markers"):
        locate_camera(bare, [Observation("a", 2.0, 0.02), Observation("b", 2.1, 0.02)])
    with pytest.raises(InputError, match="fewer than three"):
        locate_camera(bare, [None, None])
    with pytest.raises(InputError, match="no orientation"):
        pose_from_marker(bare.get("a"), obs)


def test_rotation_from_normal_is_upright():
    R = rotation_from_normal([0, 1, 0])  # wall at y = 0 facing +y
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 2], [0, -1, 0])  # z into the face
    np.testing.assert_allclose(R[:, 1], [0, 0, -1])  # y down
    with pytest.raises(InputError, match="straight up"):
        rotation_from_normal([0, 0, 1])


def test_malformed_room_files_name_the_key(tmp_path):
    cases = {
        "nomarkers.json": ({"things": []}, "missing key 'markers'"),
        "noname.json": ({"markers": [{"position_m": [0, 0, 0]}]}, "'name'"),
        "nopos.json": ({"markers": [{"name": "a"}]}, "'position_m'"),
        "badpos.json": ({"markers": [{"name": "a", "position_m": [0, 0]}]}, "position_m"),
        "badrot.json": ({"markers": [{"name": "a", "position_m": [0, 0, 0], "rotation": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}]}, "rotation"),
        "dup.json": ({"markers": [{"name": "a", "position_m": [0, 0, 0]}, {"name": "a", "position_m": [1, 0, 0]}]}, "duplicate"),
        "bounds.json": ({"markers": [{"name": "a", "position_m": [0, 0, 0]}], "bounds_m": {"min": [0, 0, 0]}}, "bounds_m"),
    }
    for fname, (obj, msg) in cases.items():
        f = tmp_path / fname
        f.write_text(json.dumps(obj))
        with pytest.raises(InputError, match=msg):
            read_room_map(f)
    bad = tmp_path / "broken.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        read_room_map(bad)
    with pytest.raises(InputError, match="cannot read"):
        read_room_map(tmp_path / "missing.json")
    room = read_room_map(_write(tmp_path / "ok.json", ROOM))
    with pytest.raises(InputError, match="no marker named 'door'"):
        locate_camera(room, [Observation("door", 2.0, 0.02)] * 3)


def _write(path, obj):
    path.write_text(json.dumps(obj))
    return path


def test_observation_from_result_and_chi2():
    assert observation_from_result("a", {"found": False, "range_m": None}) is None
    o = observation_from_result("a", {"found": True, "range_m": 2.0, "range_sigma_m": 0.03,
                                      "position_m": [0, 0, 2.0], "rotation": np.eye(3).tolist()})
    assert o.range_sigma_m == 0.03 and np.allclose(o.direction, [0, 0, 1])
    assert chi2_ppf(0.99, 1) == pytest.approx(6.635, rel=0.03)
    assert chi2_ppf(0.99, 6) == pytest.approx(16.81, rel=0.01)


# ----------------------------------------------------------------- CLI, real pipeline
def physics_model(template, name: str, path):
    """A real exported ONNX file for ``template`` (the regressor at its physics start)."""
    pytest.importorskip("torch")
    from markerdepth.export.onnx_export import export_physics_model

    return export_physics_model(template, name, 0.4, 0.3, path)


@pytest.mark.slow  # several seconds of real work: not in the fast tier
def test_locate_cli_end_to_end_on_a_rendered_room(tmp_path, capsys):
    import cv2

    from helpers import default_template
    from markerdepth.geometry.camera import intrinsics_from_hfov
    from markerdepth.cli import main
    from markerdepth.data_gen.render import SceneConfig, SceneRenderer
    from markerdepth.data_gen.sequences import WallMarker, camera_in_room, room_view

    tpl = default_template()
    gray = cv2.cvtColor(tpl, cv2.COLOR_BGR2GRAY)
    tpls = {"landscape": tpl, "jet": cv2.flip(cv2.applyColorMap(gray, cv2.COLORMAP_JET), 1),
            "ocean": cv2.flip(cv2.applyColorMap(gray, cv2.COLORMAP_OCEAN), 0)}
    cfg = SceneConfig(image_size=(640, 480), distractors=(0, 1), occlusion_prob=0.0, blur_prob=0.0,
                      motion_blur_prob=0.0, noise_sigma=(0.0, 1.0), jpeg_quality=(92, 95), frame_prob=0.0,
                      shadow_prob=0.0)
    rens = {k: SceneRenderer(v, 0.4, 0.3, cfg, seed=i) for i, (k, v) in enumerate(tpls.items())}
    # Three markers on the far wall (x = 3.5) at different heights; the camera looks at it.
    spec = {"markers": [{"name": "landscape", "position_m": [3.5, 0.6, 1.6], "normal": [-1, 0, 0], "model": "landscape.onnx"},
                        {"name": "jet", "position_m": [3.5, -0.5, 1.1], "normal": [-1, 0, 0], "model": "jet.onnx"},
                        {"name": "ocean", "position_m": [3.5, 0.1, 2.1], "normal": [-1, 0, 0], "model": "ocean.onnx"}],
            "bounds_m": {"min": [0, -2, 0], "max": [3.5, 2, 2.6]}}
    room = parse_room_map(spec)
    for k, v in tpls.items():
        physics_model(v, k, tmp_path / f"{k}.onnx")
    (tmp_path / "room.json").write_text(json.dumps(spec))
    cam = np.array([1.6, 0.1, 1.3])
    marks = [WallMarker(m.name, m.position, m.rotation, 0.4, 0.3) for m in room.markers]
    img, labels = room_view(rens, marks, cam, camera_in_room(cam, 0.0, 5.0), intrinsics_from_hfov(62, 640, 480),
                            np.random.default_rng(4))
    assert set(labels) == set(tpls)
    cv2.imwrite(str(tmp_path / "view.png"), img)
    rc = main(["locate", "--map", str(tmp_path / "room.json"), str(tmp_path / "view.png"),
               "--out", str(tmp_path / "where.json")])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out == json.loads((tmp_path / "where.json").read_text())
    assert set(out["markers_used"]) <= set(tpls) and len(out["markers_used"]) >= 3
    assert out["method"] == "multilateration+bearings"
    # Untrained (physics-start) models, one image: within 5 % of the mean range (about 2 m).
    assert np.linalg.norm(np.array(out["position_m"]) - cam) < 0.1
    # A model whose marker is not in the map, a broken map: errors that say so.
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"markers": [{"name": "door", "position_m": [0, 0, 1]}]}))
    assert main(["locate", "--map", str(bad), "--model", str(tmp_path / "jet.onnx"), str(tmp_path / "view.png")]) == 2
    assert "'jet' is not in" in capsys.readouterr().err
    bad.write_text(json.dumps({"markers": [{"name": "jet"}]}))
    assert main(["locate", "--map", str(bad), "--model", str(tmp_path / "jet.onnx"), str(tmp_path / "view.png")]) == 2
    assert "position_m" in capsys.readouterr().err
