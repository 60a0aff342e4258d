"""``markerdepth train``: render, detect, calibrate, fit, validate, export, report.

Library code: no printing. Progress is reported through ``progress_factory(desc, total)``
(``markerdepth.progress``: bars with ``update(k)`` and ``close()``; the CLI passes ``Progress``).
"""
from __future__ import annotations

import json
import platform
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from markerdepth.atomic import atomic_write_text
from markerdepth.contract import PRECISIONS
from markerdepth.detect import DetectorConfig, TemplateDetector
from markerdepth.detect.learned import ProposerConfig
from markerdepth.detect.refine import RefineConfig
from markerdepth.errors import InputError, TrainingError
from markerdepth.formats.labels import MarkerSpec
from markerdepth.geometry.camera import check_hfov, hfov_from_focal, intrinsics_from_hfov
from markerdepth.progress import silent

from .data import (DetectionSet, calibrate_focal, captured_detections, check_captured_files, make_detect,
                   synthetic_detections)
from .detector_nets import ProposerOptions, check_init
from .trainer import FitConfig, calibrate_sigma, fit, keep_correction_if_better, predict, rel_errors, sigma_coverage


@dataclass
class TrainOptions:
    template_bgr: np.ndarray
    marker: MarkerSpec
    out_dir: Path
    hfov_deg: float | None = None
    camera: object | None = None  # markerdepth.geometry.camera.Camera: a real camera (intrinsics, lens); its size wins
    image_size: tuple[int, int] = (640, 480)
    captured: list = field(default_factory=list)  # labels.jsonl files of real photos
    seed: int = 0
    n_train: int = 2000
    n_val: int = 400
    n_captures: int = 40  # synthetic face-on "captures" the power-fit baseline is fitted on
    range_m: tuple[float, float] | None = None  # None: data_gen.render.default_range_m(marker, camera)
    max_view_angle_deg: float = 60.0
    background_dir: str | None = None
    workers: int = 2
    epochs: int = 300
    captured_weight: float = 5.0
    proposer: bool = True  # train the learned detector's proposer network (else: classical detector only)
    any_roll: bool = True  # the learned detector also looks in the frame turned by quarter turns (portrait cameras)
    proposer_options: ProposerOptions = field(default_factory=ProposerOptions)
    precision: str = "fp32"  # the detector networks' weights in the model file (export/precision.py)


def _count_lines(path) -> int:
    with open(path, encoding="utf-8") as fh:
        return sum(1 for line in fh if line.strip())


def run_training(opt: TrainOptions, progress_factory=silent) -> dict:
    """Train a marker end to end; writes ``marker.onnx``, ``report.md`` and ``report.json``
    into ``opt.out_dir``. Returns the report dict."""
    import torch

    t_start = time.perf_counter()
    torch.manual_seed(opt.seed)
    captured_files = check_captured_files(opt.captured)
    if opt.camera is not None and opt.hfov_deg is not None:
        raise InputError("give --camera FILE or --hfov DEG, not both")
    if opt.hfov_deg is None and opt.camera is None and not captured_files:
        raise InputError(
            "the camera is unknown: pass --camera FILE (a camera file), --hfov DEG (the horizontal angle of view), "
            "or --captured LABELS.jsonl with 3+ photos at known ranges so the camera's scale can be calibrated")
    if opt.hfov_deg is not None:
        check_hfov(opt.hfov_deg)
    if opt.precision not in PRECISIONS:
        raise InputError(f"precision {opt.precision!r} is not one of {', '.join(PRECISIONS)}")
    if opt.precision != "fp32" and not opt.proposer:
        raise InputError(f"--precision {opt.precision} changes the learned detector's networks, which "
                         "--no-proposer does not train (the range model always stays float32)")
    check_init(opt.proposer_options.init)
    if opt.background_dir is not None:  # refused here, not in every worker's start (a pool respawns those forever)
        from markerdepth.data_gen.backgrounds import BackgroundPhotos

        BackgroundPhotos(opt.background_dir)
    if opt.proposer and opt.proposer_options.init == "generic":
        from .generic_proposer import generic_proposer

        generic_proposer()  # a damaged or missing weights file is refused now, not after the scenes are rendered
    det_cfg = DetectorConfig()
    detector = TemplateDetector(opt.template_bgr, det_cfg, name="template")  # raises on a textureless template
    tmp_dir = tempfile.TemporaryDirectory(prefix="markerdepth-train-")  # removed even on a crash
    try:
        return _run(opt, progress_factory, det_cfg, detector, captured_files, Path(tmp_dir.name), t_start)
    finally:
        tmp_dir.cleanup()


# Seeds of the pipeline's scene streams: ``opt.seed`` plus these offsets (disjoint, so that no
# validation scene repeats a training scene).
SEED_OFFSETS = {"range_train": 0, "range_val": 1_000_003, "captures": 2_000_003, "proposer_train": 3_000_017,
                "proposer_val": 4_000_037}


@dataclass
class CameraStage:
    """Stage 1's result: the camera trained for (the metadata's ``camera`` entry), its angle of
    view, and the captured photos' detections (None without ``--captured``)."""

    camera: dict
    hfov: float
    size: tuple[int, int]
    lens: dict | None
    captured: object | None


@dataclass
class DetectorStage:
    """Stage 2's result: the learned detector's networks (None: the classical detector only),
    what the scenes are detected with (a temporary model file, or the keypoint settings), and
    the captured photos detected with it."""

    proposer: object | None
    patch_net: object | None
    report: dict | None
    config: ProposerConfig
    detect_with: object
    captured: object | None


@dataclass
class RangeStage:
    """Stage 4's result: the range model fitted on the detections, with its validation."""

    model: object
    history: dict
    decision: dict
    coverage: dict


def _run(opt: TrainOptions, progress_factory, det_cfg, detector, captured_files, tmp: Path, t_start: float) -> dict:
    """The design's loop as named stages: the camera (1), the detector's networks trained and
    exported to a temporary file (2), synthetic scenes run through that real detector (3), the
    range model fitted on its corners (4), the thesis' power fit (5), the files written (6)."""
    from markerdepth.data_gen.render import SceneConfig

    cam = camera_stage(opt, det_cfg, captured_files, progress_factory)
    from markerdepth.data_gen.render import default_range_m

    span = tuple(opt.range_m) if opt.range_m is not None else \
        default_range_m(opt.marker.width_m, opt.marker.height_m, float(cam.camera["intrinsics"][0]))
    base = dict(image_size=cam.size, hfov_deg=(cam.hfov, cam.hfov), range_m=span,
                max_view_angle_deg=opt.max_view_angle_deg, background_dir=opt.background_dir, camera=cam.lens)
    if opt.proposer and not opt.any_roll:  # the learned detector finds rolls up to max_roll_deg: so is the regressor
        base["max_roll_deg"] = float(opt.proposer_options.max_roll_deg)
    # the scenes' settings checked now (a range of 1-inf m, a marker that cannot be placed at 1e6 m), before
    # the detector's networks are trained; each pool checks its own configuration again before it starts
    from markerdepth.data_gen.render import probe_config

    probe_config(opt.template_bgr, opt.marker.width_m, opt.marker.height_m, SceneConfig(**base), opt.seed)
    probe_export(opt, cam, det_cfg, detector, tmp)
    det = detector_stage(opt, cam, SceneConfig(**base), det_cfg, detector, captured_files, tmp, progress_factory)
    sets = scene_stage(opt, base, det.detect_with, progress_factory)
    rng = range_stage(opt, sets, det.captured, cam.camera, progress_factory)
    power, power_val = power_stage(sets["captures"], sets["val"])
    val = sets["val"]
    final = rel_errors(predict(rng.model, val.corners, val.intrinsics)["range_m"], val.range_m)
    report = {
        "marker": opt.marker.to_json(),
        "range_m": list(span),
        "camera": cam.camera,
        "data": {"train_scenes": opt.n_train, "train_detected": sets["train"].n, "val_scenes": opt.n_val,
                 "val_detected": val.n, "val_detect_rate": val.n / max(opt.n_val, 1),
                 "face_on_captures": sets["captures"].n,
                 "captured_used": 0 if det.captured is None else int(det.captured.corners.shape[0]),
                 "captured_errors": [] if det.captured is None else [f"{p}: {e}" for p, e in det.captured.errors]},
        "validation": {"learned": final, "analytic_pose": rng.decision["analytic"], "power_fit": power_val,
                       "correction_kept": rng.decision["correction_kept"], "sigma": rng.coverage,
                       "detector": "learned" if det.proposer is not None else "classical"},
        "proposer": det.report,
        "power_fit": power,
        "fit": {"epochs": rng.history["epochs"], "best_val_nll": rng.history["best_val_nll"]},
        "seconds": round(time.perf_counter() - t_start, 1),
        "seed": opt.seed,
        "host": {"python": platform.python_version(), "torch": _torch_version(), "workers": opt.workers},
    }
    return write_stage(opt, report, cam, det, det_cfg, detector, rng.model, power, t_start)


def _torch_version() -> str:
    import torch

    return torch.__version__


def camera_stage(opt: TrainOptions, det_cfg, captured_files, progress_factory) -> CameraStage:
    """Stage 1: the camera, told (``--camera``, ``--hfov``) or calibrated from the captured
    photos at known ranges (their focal length); the captured photos detected by keypoints."""
    W, H = opt.image_size if opt.camera is None else opt.camera.size
    lens = None if opt.camera is None else opt.camera.to_dict()
    captured = None
    if captured_files:
        bar = progress_factory("detect captured", sum(_count_lines(f) for f in captured_files))
        captured = captured_detections(captured_files, make_detect(opt.template_bgr, det_cfg, lens),
                                       progress=bar.update)
        bar.close()
        if captured.corners.shape[0] == 0:
            raise TrainingError(f"the marker was found in none of the captured photos ({len(captured.errors)} tried): "
                                + "; ".join(f"{p}: {e}" for p, e in captured.errors[:3]))
    if opt.camera is not None:
        camera = {"mode": "file", "hfov_deg": None, "image_size": [W, H], "intrinsics": opt.camera.intrinsics.tolist(),
                  "lens": lens, "source": opt.camera.source}
        hfov = opt.camera.hfov_deg
    elif opt.hfov_deg is not None:
        camera = {"mode": "hfov", "hfov_deg": float(opt.hfov_deg), "image_size": [W, H],
                  "intrinsics": intrinsics_from_hfov(opt.hfov_deg, W, H).tolist()}
        hfov = float(opt.hfov_deg)
    else:
        W, H = (int(v) for v in captured.sizes[0])
        f = calibrate_focal(captured, opt.marker.width_m, opt.marker.height_m)
        hfov = hfov_from_focal(f, W)
        camera = {"mode": "calibrated", "hfov_deg": None, "image_size": [W, H],
                  "intrinsics": [f, f, (W - 1) / 2, (H - 1) / 2], "calibrated_hfov_deg": hfov,
                  "calibrated_from": len(captured.range_m)}
    return CameraStage(camera, hfov, (W, H), lens, captured)


def detector_stage(opt: TrainOptions, cam: CameraStage, scenes, det_cfg, detector, captured_files, tmp: Path,
                   progress_factory) -> DetectorStage:
    """Stage 2: the learned detector's networks trained on ``scenes`` (a ``SceneConfig``) and
    exported to a temporary model file in ``tmp``, which then detects everything the range
    model learns from (the captured photos again, with it). Without ``opt.proposer``: the
    keypoint detector's settings."""
    from markerdepth.export.onnx_export import export_onnx
    from markerdepth.models.regressor import RangeRegressor

    pcfg = ProposerConfig(any_roll=bool(opt.proposer) and opt.any_roll, grey_networks=bool(opt.proposer_options.grey))
    if not opt.proposer:
        return DetectorStage(None, None, None, pcfg, det_cfg, cam.captured)
    proposer, patch_net, report = train_proposer_stage(opt, scenes, cam.hfov, progress_factory, tmp)
    meta = _metadata(opt, cam, det_cfg, detector, pcfg.to_dict(), {"stage": "proposer"})
    detect_with = tmp / "proposer.onnx"
    export_onnx(RangeRegressor(opt.marker.width_m, opt.marker.height_m), meta, detect_with, proposer=proposer,
                patch_net=patch_net)
    captured = cam.captured
    if captured_files:
        bar = progress_factory("detect captured (learned)", sum(_count_lines(f) for f in captured_files))
        captured = captured_detections(captured_files, make_detect(opt.template_bgr, detect_with),
                                       progress=bar.update)
        bar.close()
    return DetectorStage(proposer, patch_net, report, pcfg, detect_with, captured)


def scene_stage(opt: TrainOptions, base: dict, detect_with, progress_factory) -> dict:
    """Stage 3: the range model's synthetic scenes rendered and run through the real detector
    (``detect_with``): ``{"train", "val", "captures": DetectionSet}`` (the face-on captures
    are the power fit's data, the thesis' way)."""
    from markerdepth.data_gen.render import SceneConfig

    sets = {}
    for split, n, seed, extra in (("train", opt.n_train, SEED_OFFSETS["range_train"], {}),
                                  ("val", opt.n_val, SEED_OFFSETS["range_val"], {}),
                                  ("captures", opt.n_captures, SEED_OFFSETS["captures"],
                                   {"face_on": True, "max_view_angle_deg": 0.0, "max_roll_deg": 0.0})):
        bar = progress_factory(f"render+detect {split}", n)
        sets[split] = synthetic_detections(opt.template_bgr, opt.marker.width_m, opt.marker.height_m,
                                           SceneConfig(**{**base, **extra}), n, opt.seed + seed, detect_with,
                                           workers=opt.workers, progress=bar.update)
        bar.close()
    if sets["train"].n < 50 or sets["val"].n < 20:
        raise TrainingError(f"the detector found the marker in only {sets['train'].n}/{opt.n_train} training and "
                            f"{sets['val'].n}/{opt.n_val} validation scenes; the template may be too plain or too small")
    return sets


def range_stage(opt: TrainOptions, sets: dict, captured, camera: dict, progress_factory) -> RangeStage:
    """Stage 4: the range model fitted on the detected training scenes (and the captured photos,
    weighted ``opt.captured_weight``), its learned correction kept only when it beats the
    analytic pose, its sigmas calibrated on the validation scenes."""
    from markerdepth.models.regressor import RangeRegressor

    train, val = sets["train"], sets["val"]
    weights = np.ones(train.n)
    if captured is not None and captured.corners.shape[0]:
        ck = np.tile(np.asarray(camera["intrinsics"], float), (captured.corners.shape[0], 1))
        cap_set = DetectionSet(captured.corners, ck, captured.range_m, [{} for _ in captured.paths], len(captured.paths))
        train = DetectionSet.concat([train, cap_set])
        weights = np.concatenate([weights, np.full(cap_set.n, opt.captured_weight)])
    model = RangeRegressor(opt.marker.width_m, opt.marker.height_m)
    bar = progress_factory("train", opt.epochs)
    hist = fit(model, train, val, FitConfig(epochs=opt.epochs, seed=opt.seed), sample_weight=weights,
               progress=lambda *a: bar.update(1))
    bar.close()
    decision = keep_correction_if_better(model, val)
    sigma_factor = calibrate_sigma(model, val)
    coverage = sigma_coverage(model, val)
    coverage["calibration_factor"] = sigma_factor
    return RangeStage(model, hist, decision, coverage)


def power_stage(caps, val) -> tuple[dict | None, dict | None]:
    """Stage 5: the thesis' baseline ``a * area^b + c`` fitted on the face-on captures (box
    area) and its errors on the validation scenes: ``(power-fit entry, validation errors)``."""
    from markerdepth.analysis.baselines import FitError, fit_power, marker_area

    if caps.n < 3:
        return None, None
    try:
        pf = fit_power(marker_area(caps.corners, "box"), caps.range_m, unit="m")
    except FitError as e:
        return {"failed": str(e)}, None
    power = {**pf.to_json(), "area": "box", "fitted_on": f"{caps.n} synthetic face-on captures"}
    return power, rel_errors(pf.predict(marker_area(val.corners, "box")), val.range_m)


def write_stage(opt: TrainOptions, report: dict, cam: CameraStage, det: DetectorStage, det_cfg, detector, model,
                power, t_start: float) -> dict:
    """Stage 6: the checkpoint (the weights: ``markerdepth export`` rebuilds the model file
    from them), then the model file (exported and verified against torch), then the reports;
    each written atomically. Returns the report."""
    from markerdepth.export.checkpoint import FILE_NAME as CHECKPOINT_NAME, save_checkpoint
    from markerdepth.export.onnx_export import export_onnx

    metadata = _metadata(opt, cam, det_cfg, detector, det.config.to_dict() if det.proposer is not None else None,
                         {k: report[k] for k in ("data", "validation", "seconds", "seed")},
                         power_fit=power if power and "failed" not in power else None)
    out = Path(opt.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_checkpoint(out / CHECKPOINT_NAME, model, metadata, proposer=det.proposer, patch_net=det.patch_net)
    report["export"] = export_onnx(model, metadata, out / "marker.onnx", proposer=det.proposer,
                                   patch_net=det.patch_net, precision=opt.precision)
    report["seconds"] = round(time.perf_counter() - t_start, 1)
    atomic_write_text(out / "report.json", json.dumps(report, indent=2, allow_nan=False))
    atomic_write_text(out / "report.md", render_report_md(report))
    return report


def _metadata(opt: TrainOptions, cam: CameraStage, det_cfg, detector, proposer_config: dict | None, training: dict,
              power_fit: dict | None = None) -> dict:
    """The model file's metadata for this run (``build_metadata``): the temporary detector file's,
    the export probe's and the final file's."""
    from markerdepth.export.onnx_export import build_metadata

    return build_metadata(_template_for_file(opt.template_bgr, detector), opt.marker.to_json(), cam.camera,
                          det_cfg.to_dict(), power_fit=power_fit, training=training, proposer_config=proposer_config,
                          refine_config=RefineConfig().to_dict())


def probe_export(opt: TrainOptions, cam: CameraStage, det_cfg, detector, tmp: Path) -> None:
    """Export an untrained range model of this marker into ``tmp`` (about 2 s), before any
    training: what the last stage's export needs of the marker (its size, through the check
    inputs, which are drawn for a 640x480 62 deg camera) and of the run's metadata (the camera,
    the template) then fails now, not after the networks are trained (a 1 m poster's export had
    crashed after 6 minutes of training). The detector networks' part of the export is not
    probed: it does not depend on the marker."""
    import torch

    from markerdepth.export.onnx_export import export_onnx
    from markerdepth.models.regressor import RangeRegressor

    with torch.random.fork_rng(devices=[]):  # the probe's random weights leave the run's random stream as it was
        export_onnx(RangeRegressor(opt.marker.width_m, opt.marker.height_m),
                    _metadata(opt, cam, det_cfg, detector, None, {"stage": "probe"}), tmp / "probe.onnx")


def _template_for_file(template_bgr: np.ndarray, detector: TemplateDetector) -> np.ndarray:
    """The colour template at the detector's template size (what the model file stores)."""
    import cv2

    bgr = template_bgr if template_bgr.ndim == 3 else cv2.cvtColor(template_bgr, cv2.COLOR_GRAY2BGR)
    if bgr.shape[2] == 4:
        bgr = cv2.cvtColor(bgr, cv2.COLOR_BGRA2BGR)
    return cv2.resize(bgr, (detector.tw, detector.th), interpolation=cv2.INTER_AREA)


def train_proposer_stage(opt: TrainOptions, base, hfov: float, progress_factory, tmp: Path | None = None):
    """Render the proposer's scenes at the working size, train it, validate it on scenes of
    the camera's own field of view; train the patch network on the same scenes, at the same
    time in a process of its own when there are two workers or more and a folder ``tmp`` for
    the scenes (:class:`~markerdepth.training.detector_nets.PatchTraining`). Returns
    ``(proposer, patch network, report dict)``."""
    from dataclasses import replace

    from markerdepth.detect.proposals import working_size

    from .detector_nets import (PatchTraining, evaluate_proposer, proposer_scene_config, render_scenes,
                                train_patch_net, train_proposer)

    popt = opt.proposer_options
    w, h, _, _ = working_size(*base.image_size)
    t0 = time.perf_counter()
    cfg = proposer_scene_config(base, (w, h), hfov, popt)
    bar = progress_factory("render proposer scenes", popt.n_train + popt.n_val)
    store = Path(tmp) / "proposer_scenes.npy" if tmp is not None and opt.workers >= 2 else None
    train = render_scenes(opt.template_bgr, opt.marker.width_m, opt.marker.height_m, cfg, popt.n_train,
                          opt.seed + SEED_OFFSETS["proposer_train"], workers=opt.workers, progress=bar.update,
                          store=store)
    vcfg = replace(cfg, hfov_deg=(hfov, hfov), max_roll_deg=min(20.0, popt.max_roll_deg), absent_fraction=0.25,
                   allow_cut=False)
    val = render_scenes(opt.template_bgr, opt.marker.width_m, opt.marker.height_m, vcfg, popt.n_val,
                        opt.seed + SEED_OFFSETS["proposer_val"], workers=opt.workers, progress=bar.update)
    bar.close()
    t_render = time.perf_counter() - t0
    steps = max(1, popt.n_train // popt.batch) * popt.epochs
    if store is None:
        bar = progress_factory("train proposer", steps)
        model, hist = train_proposer(train, popt, progress=bar.update)
        bar.close()
        bar = progress_factory("train patch network", popt.patch_steps)
        patch_net, phist = train_patch_net(train, popt, steps=popt.patch_steps, progress=bar.update)
        bar.close()
    else:  # both at once: the patch network in its own process, one thread (measured: the two 4-13 % faster)
        bar = progress_factory("train proposer + patch network", steps + popt.patch_steps)
        job = PatchTraining(store, train, popt, popt.patch_steps)
        try:
            def step(k: int) -> None:
                bar.update(k)
                job.poll(bar.update)

            model, hist = train_proposer(train, popt, progress=step)
            t_wait = time.perf_counter()
            patch_net, phist = job.result(bar.update)
            phist["seconds_after_proposer"] = round(time.perf_counter() - t_wait, 1)  # its share of the wall time
        finally:
            job.stop()
        bar.close()
    ev = evaluate_proposer(model, val, grey=popt.grey)
    absent, present = ev.pop("absent_scores"), ev.pop("present_scores")
    report = {"working_size": [w, h], "scenes": popt.n_train, "epochs": popt.epochs, "steps": steps,
              "init": popt.init, **({"init_sha256": hist["init_sha256"]} if "init_sha256" in hist else {}),
              "seconds_render": round(t_render, 1), "seconds_train": round(hist["seconds"], 1),
              "final_loss": hist["loss"][-1], "validation": ev,
              "patch_net": {"steps": phist["steps"], "seconds": round(phist["seconds"], 1),
                            "concurrent": store is not None,
                            "seconds_after_proposer": phist.get("seconds_after_proposer"),
                            "loss_first": phist["loss_first"], "loss_last": phist["loss_last"]},
              "absent_score_p99": float(np.percentile(absent, 99)) if absent else None,
              "present_score_p05": float(np.percentile(present, 5)) if present else None}
    return model, patch_net, report


def _proposer_line(p: dict) -> str:
    start = "the package's generic weights" if p.get("init") == "generic" else "random weights"
    return (f"- proposer network: {p['steps']} steps from {start} on {p['scenes']} scenes, {p['seconds_train']} s; "
            f"validation top-3 recall {100 * p['validation']['recall_top3']:.1f} %")


def _pct(v) -> str:
    return "n/a" if v is None else f"{100 * v:.2f} %"


def render_report_md(r: dict) -> str:
    v = r["validation"]
    rows = [("learned (ONNX model)", v["learned"]), ("analytic pose (closed form)", v["analytic_pose"])]
    if v.get("power_fit"):
        rows.append(("power fit a*area^b+c (thesis)", v["power_fit"]))
    d = r["data"]
    lines = [
        f"# Training report: {r['marker']['name']}",
        "",
        f"Marker {r['marker']['width_m']} m x {r['marker']['height_m']} m; camera {r['camera']['mode']} "
        f"({'hfov %.2f deg' % r['camera']['hfov_deg'] if r['camera'].get('hfov_deg') else 'f = %.1f px' % r['camera']['intrinsics'][0]}), "
        f"image {r['camera']['image_size'][0]}x{r['camera']['image_size'][1]}; scenes at "
        f"{r['range_m'][0]:.3g}-{r['range_m'][1]:.3g} m. Trained in {r['seconds']} s.",
        "",
        "## Data",
        "",
        f"- synthetic training scenes: {d['train_scenes']} rendered, marker detected in {d['train_detected']}",
        f"- synthetic validation scenes: {d['val_scenes']} rendered, detected in {d['val_detected']} "
        f"({100 * d['val_detect_rate']:.1f} %)",
        f"- face-on captures for the power fit: {d['face_on_captures']}",
        f"- captured photos used: {d['captured_used']}" + (f" ({len(d['captured_errors'])} unusable)" if d["captured_errors"] else ""),
        *([_proposer_line(r["proposer"])] if r.get("proposer") else []),
        "",
        "## Validation (held-out synthetic scenes, same detections for every method)",
        "",
        "| method | n | median rel. error | p90 rel. error | max rel. error |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, m in rows:
        lines.append(f"| {name} | {m['n']} | {_pct(m['median_rel_err'])} | {_pct(m['p90_rel_err'])} | {_pct(m['max_rel_err'])} |")
    s = v["sigma"]
    lines += [
        "",
        f"Learned correction kept: {v['correction_kept']} (it is dropped when it does not beat the analytic pose).",
        f"Uncertainty: {100 * s['within_1_sigma']:.1f} % of estimates within 1 sigma (ideal 68.3 %), "
        f"{100 * s['within_2_sigma']:.1f} % within 2 sigma (ideal 95.4 %); median sigma {100 * s['median_sigma_rel']:.2f} % of range "
        f"(sigmas rescaled by {s.get('calibration_factor', 1.0):.3f} on validation data).",
        "The validation scenes span the whole training distribution (any roll, up to the largest view angle), "
        "where the thesis' axis-aligned box area degenerates; `markerdepth evaluate` compares all methods on a test set.",
    ]
    if r.get("power_fit") and "a" in r["power_fit"]:
        p = r["power_fit"]
        lines.append(f"Power fit: distance_m = {p['a']:.5g} * area^{p['b']:.4f} + {p['c']:.4f} ({p['fitted_on']}).")
    if r.get("export"):
        prec = r["export"].get("precision", "fp32")
        lines.append(f"ONNX export ({prec}) verified against torch: max relative difference "
                     f"{r['export']['max_rel_diff']:.2e} at batch sizes {r['export']['checked_batches']}; "
                     f"{r['export']['bytes']} bytes." + ("" if prec == "fp32" else
                     " The detection numbers above were measured with the float32 networks."))
    return "\n".join(lines) + "\n"
