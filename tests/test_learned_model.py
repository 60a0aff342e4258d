"""A model with the learned detector, trained by the real pipeline (briefly): the file, the
runtime's choice of detector, and detection on rendered scenes with exact labels."""
import json
import math

import numpy as np
import pytest

from helpers import default_template
from markerdepth.contract import SCHEMA_VERSION, WORK_PIXELS, NetworkGeometry
from markerdepth.errors import InputError
from markerdepth.models.proposer import MarkerProposer, PatchRefiner
from markerdepth.runtime.ranger import Ranger


def _scenes(n, seed, absent=False):
    from markerdepth.data_gen.render import SceneConfig, SceneRenderer

    cfg = SceneConfig(hfov_deg=(62.0, 62.0), range_m=(0.7, 1.6), max_view_angle_deg=25.0, max_roll_deg=10.0,
                      distractors=(1, 3), occlusion_prob=0.0, motion_blur_prob=0.0,
                      absent_fraction=1.0 if absent else 0.0)
    ren = SceneRenderer(default_template(), 0.40, 0.30, cfg, seed=seed)
    return [ren.render_index(i) for i in range(n)]


def test_the_file_carries_the_learned_detector(tiny_learned_model):
    import json

    r = Ranger(tiny_learned_model, hfov_deg=62)
    assert r.detector_kind == "learned"
    assert r.metadata["schema_version"] == SCHEMA_VERSION and r.metadata["detector"]["kind"] == "learned"
    # the file records the geometry of the networks it holds (what the runtime then uses)
    assert r.metadata["detector"]["networks"] == {"stride": MarkerProposer.stride, "size_norm": MarkerProposer.size_norm,
                                                  "work_pixels": WORK_PIXELS, "patch": PatchRefiner.patch,
                                                  "patch_inner": PatchRefiner.patch_inner}
    assert r.learned.geometry == NetworkGeometry.from_dict(r.metadata["detector"]["networks"])
    assert {"image", "patch", "part"} <= set(r.metadata["io"]["inputs"])
    report = json.loads((tiny_learned_model.parent / "report.json").read_text())
    assert report["export"]["checked_proposer"] is True
    assert report["validation"]["detector"] == "learned"
    assert report["proposer"]["validation"]["recall_top3"] > 0.5


def test_one_call_runs_only_the_part_asked_for(tiny_learned_model):
    """The `part` input picks one branch; the outputs of the others come back empty. Every input
    must be fed (no defaults: onnxruntime-node would take them for constants), the idle ones as
    the metadata's ``idle_inputs``; a `part` out of range fails."""
    r = Ranger(tiny_learned_model, hfov_deg=62)
    io, sess = r.metadata["io"], r.session
    names = [o.name for o in sess.get_outputs()]
    idle = {k: np.zeros(v, np.float32) for k, v in io["idle_inputs"].items()}

    def feed(part, **own):
        return {io["part_input"]: np.array(io["parts"][part], np.int64), **{**idle, **own}}

    rng = np.random.default_rng(0)
    img = rng.uniform(0, 255, (1, 48, 64, 3)).astype(np.float32)
    out = dict(zip(names, sess.run(names, feed("proposal", image=img))))
    assert out[io["proposal_output"]].shape == (1, 12, 6, 8)
    assert out[io["patch_output"]].shape == (0, 8) and out["range_m"].shape[0] == 0
    with pytest.raises(Exception):
        sess.run(names, {io["part_input"]: np.array(io["parts"]["proposal"], np.int64), "image": img})
    with pytest.raises(Exception, match="part_check|out of|bounds"):
        sess.run(names, {**feed("proposal", image=img), io["part_input"]: np.array(3, np.int64)})
    patches = rng.uniform(0, 255, (2, 64, 64, 3)).astype(np.float32)
    out = dict(zip(names, sess.run(names, feed("patch", patch=patches))))
    assert out[io["patch_output"]].shape == (2, 8) and np.all(np.isfinite(out[io["patch_output"]]))
    assert out[io["proposal_output"]].shape == (1, 12, 0, 0)
    c = np.array([[[200, 150], [440, 150], [440, 330], [200, 330]]], np.float32)
    res = r.regress(c, r.intrinsics(640, 480)[None])
    assert res["range_m"].shape == (1,) and 0.3 < res["range_m"][0] < 3.0
    empty = r.regress(np.zeros((0, 4, 2)), np.zeros((0, 4)))  # answered without running the graph
    assert empty["range_m"].shape == (0,) and empty["rotation"].shape == (0, 3, 3)


def test_learned_detector_finds_near_markers_to_subpixel(tiny_learned_model):
    r = Ranger(tiny_learned_model, hfov_deg=62)
    errs, range_errs, found = [], [], 0
    scenes = _scenes(10, seed=11)
    for img, label in scenes:
        res = r.range(img)
        if not res["found"]:
            continue
        found += 1
        t = np.asarray(label["corners_px"])
        errs.append(math.sqrt(((np.asarray(res["corners_px"]) - t) ** 2).sum(1).mean()))
        range_errs.append(abs(res["range_m"] - label["range_m"]) / label["range_m"])
    assert found >= 8, f"found {found}/10"
    assert np.median(errs) < 1.0
    assert np.median(range_errs) < 0.03


def test_range_sigma_holds_the_corners_share(tiny_learned_model):
    """The learned detector's corner covariance reaches the result: ``corner_sigma_px`` (4
    positive px) and ``range_sigma_m`` = the model's sigma and the corners' share in
    quadrature, the share recomputed here independently (central differences of 1 px through
    ``regress``) to 5 %; the training report's coverage counts it too."""
    r = Ranger(tiny_learned_model, hfov_deg=62)
    img, _ = _scenes(1, seed=11)[0]
    det = r.detect(img)
    assert det.found and det.corner_cov.shape == (8, 8)
    res = r.range(img)
    k = r.intrinsics(img.shape[1], img.shape[0])[None]
    c = det.corners.ravel()
    J = np.empty(8)
    for i in range(8):
        d = np.zeros(8)
        d[i] = 1.0
        J[i] = (r.regress((c + d).reshape(1, 4, 2), k)["range_m"][0] - r.regress((c - d).reshape(1, 4, 2), k)["range_m"][0]) / 2
    share = math.sqrt(J @ det.corner_cov @ J)
    model_sigma = r.regress(det.corners[None], k)["range_sigma_m"][0]
    assert res["range_sigma_m"] == pytest.approx(math.hypot(model_sigma, share), rel=0.05)
    assert share > 0 and res["range_sigma_m"] > model_sigma
    assert len(res["corner_sigma_px"]) == 4 and all(0 < s < 5 for s in res["corner_sigma_px"])
    assert np.allclose(res["corner_sigma_px"], np.sqrt(np.diag(det.corner_cov).reshape(4, 2).sum(1)), atol=1e-3)
    report = json.loads((tiny_learned_model.parent / "report.json").read_text())
    assert 0.4 < report["validation"]["sigma"]["within_1_sigma"] < 0.95


def test_learned_detector_no_false_alarms(tiny_learned_model):
    r = Ranger(tiny_learned_model, hfov_deg=62)
    hits = [r.range(img)["found"] for img, _ in _scenes(8, seed=12, absent=True)]
    assert not any(hits)


def test_detector_choice(tiny_learned_model, tiny_model):
    img, label = _scenes(1, seed=13)[0]
    classical = Ranger(tiny_learned_model, hfov_deg=62, detector="classical")
    assert classical.detector_kind == "classical" and classical.learned is None
    assert classical.range(img)["found"]
    with pytest.raises(InputError, match="no learned detector"):
        Ranger(tiny_model, detector="learned")
    with pytest.raises(InputError, match="not 'auto'"):
        Ranger(tiny_model, detector="yolo")


def test_cli_infer_with_the_learned_detector(tiny_learned_model, tiny_model, tmp_path, capsys):
    import cv2

    from markerdepth.cli import main

    folder = tmp_path / "imgs"
    folder.mkdir()
    for i, (img, _) in enumerate(_scenes(3, seed=11)):
        cv2.imwrite(str(folder / f"s{i}.jpg"), img)
    p = folder / "s0.jpg"
    out = tmp_path / "r.jsonl"
    assert main(["infer", "--model", str(tiny_learned_model), "--hfov", "62", "--detector", "learned",
                 "--out", str(out), str(folder)]) == 0
    rows = [json.loads(x) for x in out.read_text().splitlines()]
    assert len(rows) == 3 and sum(r["found"] for r in rows) >= 2
    assert main(["infer", "--model", str(tiny_model), "--detector", "learned", str(p)]) == 2
    assert "no learned detector" in capsys.readouterr().err


def _lens_scenes(n, seed, cam):
    """Scenes rendered through ``cam``'s lens, and the same poses for its ideal (distortion-free) twin."""
    from markerdepth.data_gen.render import SceneConfig, SceneRenderer

    out = []
    for c in (cam, cam.with_(dist=[])):
        cfg = SceneConfig(hfov_deg=(c.hfov_deg,) * 2, camera=c.to_dict(), range_m=(0.7, 1.6), max_view_angle_deg=25.0,
                          max_roll_deg=10.0, distractors=(1, 3), occlusion_prob=0.0, motion_blur_prob=0.0)
        ren = SceneRenderer(default_template(), 0.40, 0.30, cfg, seed=seed)
        out.append([ren.render_index(i) for i in range(n)])
    return out


def test_a_camera_file_ranges_distorted_frames_as_well_as_undistorted_ones(tiny_learned_model, tmp_path):
    """Frames through a k1 = -0.3 lens, ranged with the camera's file, against the same poses
    seen by its ideal twin: the same accuracy (the lens costs nothing); ranged as if the lens
    were ideal (the camera matrix alone), they are biased."""
    from markerdepth.geometry.camera import Camera, save_camera_file

    cam = Camera(640, 480, 520.0, 520.0, 331.0, 236.0, [-0.3, 0.08, 0.0, 0.0, 0.0])
    save_camera_file(cam, tmp_path / "cam.yaml")
    lens, ideal = _lens_scenes(8, 21, cam)
    with_file = Ranger(tiny_learned_model, camera=tmp_path / "cam.yaml")
    no_lens = Ranger(tiny_learned_model, camera=cam.with_(dist=[]))
    errs = {"lens": [], "ideal": [], "ignored": []}
    corner_errs = []
    for (img, lab), (img0, lab0) in zip(lens, ideal):
        for key, r, frame, label in (("lens", with_file, img, lab), ("ideal", no_lens, img0, lab0),
                                     ("ignored", no_lens, img, lab)):
            res = r.range(frame)
            if res["found"]:
                errs[key].append(abs(res["range_m"] - label["range_m"]) / label["range_m"])
                if key == "lens":  # corners stay raw, as the image shows them
                    corner_errs.append(np.sqrt(((np.asarray(res["corners_px"]) - lab["corners_px"]) ** 2).sum(1).mean()))
    assert len(errs["lens"]) >= 6 and len(errs["ideal"]) >= 6
    assert np.median(corner_errs) < 1.0
    assert np.median(errs["lens"]) < max(0.01, 1.5 * np.median(errs["ideal"]))
    assert not errs["ignored"] or np.median(errs["ignored"]) > np.median(errs["lens"])


def test_grey_frames_are_found_like_colour_ones(tiny_learned_model):
    import cv2

    r = Ranger(tiny_learned_model, hfov_deg=62)
    scenes = _scenes(10, seed=11)
    colour = sum(r.range(img)["found"] for img, _ in scenes)
    grey = sum(r.range(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))["found"] for img, _ in scenes)
    assert grey >= colour - 1, f"grey {grey} / colour {colour} of 10"


def test_ranger_takes_whole_typed_detection_configs(tiny_learned_model):
    """The file's detection settings are the default; a whole ProposerConfig / RefineConfig
    given to Ranger replaces them (no swapping of a built detector's parts by hand)."""
    from markerdepth.detect.learned import ProposerConfig
    from markerdepth.detect.refine import RefineConfig

    own = Ranger(tiny_learned_model, hfov_deg=62)
    assert own.learned.config == ProposerConfig.from_dict(own.metadata["detector"]["proposer"])
    strict = ProposerConfig.from_dict({**own.learned.config.to_dict(), "min_score": 0.99})
    fewer = RefineConfig(max_pixels=300)
    r = Ranger(tiny_learned_model, hfov_deg=62, proposer_config=strict, refine_config=fewer)
    assert r.learned.config.min_score == 0.99 and r.learned.refiner.config.max_pixels == 300
    with pytest.raises(InputError, match="did you mean 'min_score'"):
        ProposerConfig.from_dict({"min_scor": 0.5})
