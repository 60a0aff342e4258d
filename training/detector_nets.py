"""Train the per-marker proposer network (``markerdepth.models.proposer``) on synthetic scenes.

Scenes are rendered at the working size (about 320 x 240, the frame's aspect) by the scene
renderer in a spawn pool, kept in memory as uint8, and the network is trained on random crops
(a fully convolutional net: crops are cheaper and the same net runs on the whole frame).
Validation decodes the full working frames with the runtime's own decoder.
"""
from __future__ import annotations

import math
import multiprocessing as mp
import time
from dataclasses import dataclass, replace

import numpy as np

from markerdepth.detect.proposals import decode_proposals
from markerdepth.errors import InputError
from markerdepth.geometry.planar import shoelace_area, side_lengths

from .prefetch import prefetched
from .workers import raise_init_error, run_guarded

_STATE: dict = {}


# the proposer's starts (ProposerOptions.init), each one's default epochs: the one list of starts
EPOCHS_BY_INIT = {"scratch": 16, "generic": 11}


@dataclass
class ProposerOptions:
    n_train: int = 6000
    n_val: int = 400
    epochs: int | None = None  # None: 16 from random weights (init), 11 from the generic ones (grey networks from
    # scratch need the steps: 8 epochs 96.0 %, 16 epochs 97.7 % detected, round 21). docs/detector.md, "A generic
    # starting point for the proposer"
    batch: int = 32
    patch_steps: int = 1000  # training steps of the patch network (batches of 128 patches)
    crop: tuple[int, int] = (160, 128)  # (w, h) training crops, multiples of 8
    lr: float = 3e-3
    absent_fraction: float = 0.12
    max_roll_deg: float = 45.0  # the networks' rolls; others are found by turning the frame (ProposerConfig.any_roll)
    grey: bool = True  # the networks see grey frames (replicated to BGR): colour and mono cameras alike
    hfov_spread: float = 0.25  # scenes use hfov * (1 -+ spread): the net must not learn one lens
    seed: int = 0
    init: str = "scratch"  # the proposer's starting weights: "scratch" (random) or "generic" (generic_proposer.py:
    # 0.65x the proposer's time, but 283 / 289 held-out frames of 300 against 290 / 291 from scratch, and 1 false
    # alarm in 5000 hard absent scenes against 0; docs/detector.md, "A generic starting point for the proposer")

    def __post_init__(self):
        check_init(self.init)
        if self.epochs is None:
            self.epochs = EPOCHS_BY_INIT[self.init]


def check_init(init: str) -> None:
    """Refuse a proposer start that is not one of :data:`EPOCHS_BY_INIT` (``InputError``, naming it)."""
    if init not in EPOCHS_BY_INIT:
        raise InputError(f"proposer init {init!r} is not one of {', '.join(map(repr, EPOCHS_BY_INIT))}")


@dataclass
class SceneStack:
    images: np.ndarray   # (N, h, w, 3) uint8 BGR
    corners: np.ndarray  # (N, 4, 2) float32 working px (nan where absent)
    present: np.ndarray  # (N,) bool
    min_side: np.ndarray  # (N,) float32 working px (nan where absent)


def _init(template_bgr, width_m, height_m, config, seed):
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    from markerdepth.data_gen.render import SceneRenderer

    _STATE["renderer"] = SceneRenderer(template_bgr, width_m, height_m, config, seed)


def _init_guarded(*args):
    run_guarded(_STATE, _init, *args)


def _render(index: int):
    raise_init_error(_STATE)
    img, label = _STATE["renderer"].render_index(index)
    c = None if label.get("absent") else np.asarray(label["corners_px"], np.float32)
    return img, c


def render_scenes(template_bgr, width_m: float, height_m: float, config, n: int, seed: int, workers: int = 2,
                  progress=None, store=None) -> SceneStack:
    """Render ``n`` scenes of ``config`` (whose ``image_size`` is the working size) into memory;
    with ``store`` (a path), into a ``.npy`` file there, memory-mapped (another process can then
    read the same images: :class:`PatchTraining`)."""
    from markerdepth.data_gen.render import probe_config

    probe_config(template_bgr, width_m, height_m, config, seed)  # here, not in the workers' start (respawned forever)
    W, H = config.image_size
    images = np.zeros((n, H, W, 3), np.uint8) if store is None else \
        np.lib.format.open_memmap(store, mode="w+", dtype=np.uint8, shape=(n, H, W, 3))
    corners = np.full((n, 4, 2), np.nan, np.float32)
    args = (template_bgr, width_m, height_m, config, seed)
    if workers <= 1:
        _init(*args)
        it = map(_render, range(n))
        pool = None
    else:
        pool = mp.get_context("spawn").Pool(workers, initializer=_init_guarded, initargs=args)
        it = pool.imap(_render, range(n), chunksize=16)
    try:
        for i, (img, c) in enumerate(it):
            images[i] = img
            if c is not None:
                corners[i] = c
            if progress:
                progress(1)
    finally:
        if pool is not None:  # every scene read, or an error: nothing left worth waiting for (as Pool.__exit__)
            pool.terminate()
            pool.join()
    if store is not None:
        images.flush()  # on disk before another process maps the file
    present = np.isfinite(corners[:, 0, 0])
    sides = side_lengths(corners).min(axis=1)  # NaN where absent
    return SceneStack(images, corners, present, sides)


def proposer_scene_config(base, work_size: tuple[int, int], hfov_deg: float, opt: ProposerOptions):
    """The training scenes: the pipeline's scene config at the working size, a spread of
    fields of view around the camera's, roll up to ``opt.max_roll_deg``, some absent scenes."""
    # the spread stays within the renderer's 1-150 degrees (a valid --hfov 1.2 must not become 0.9)
    lo, hi = max(1.0, hfov_deg * (1 - opt.hfov_spread)), min(150.0, hfov_deg * (1 + opt.hfov_spread))
    scale = work_size[0] / base.image_size[0]
    camera = None
    if base.camera is not None:  # the same lens at the working size (its intrinsics scaled)
        from markerdepth.geometry.camera import scale_intrinsics

        fx, fy, cx, cy = scale_intrinsics([base.camera[k] for k in ("fx", "fy", "cx", "cy")], base.image_size,
                                          tuple(work_size))
        camera = {**base.camera, "width": int(work_size[0]), "height": int(work_size[1]), "fx": fx, "fy": fy,
                  "cx": cx, "cy": cy}
    return replace(base, image_size=tuple(work_size), hfov_deg=(lo, hi), max_roll_deg=opt.max_roll_deg, camera=camera,
                   absent_fraction=opt.absent_fraction, min_side_px=max(4.0, base.min_side_px * scale),
                   max_motion_px=base.max_motion_px * scale, edge_margin_px=0.0, allow_cut=True,
                   min_visible_frac=0.7)


def _crop_batch(stack: SceneStack, idx: np.ndarray, crop: tuple[int, int], rng: np.random.Generator):
    cw, ch = crop
    N, H, W, _ = stack.images.shape
    imgs = np.empty((len(idx), ch, cw, 3), np.uint8)
    corners = np.zeros((len(idx), 4, 2), np.float32)
    for k, i in enumerate(idx):
        if stack.present[i] and rng.random() < 0.85:  # a crop holding the marker's centre
            c = stack.corners[i].mean(0)
            x0 = int(np.clip(rng.uniform(c[0] - cw + 8, c[0] - 8), 0, W - cw))
            y0 = int(np.clip(rng.uniform(c[1] - ch + 8, c[1] - 8), 0, H - ch))
        else:
            x0, y0 = int(rng.integers(0, W - cw + 1)), int(rng.integers(0, H - ch + 1))
        imgs[k] = stack.images[i, y0:y0 + ch, x0:x0 + cw]
        corners[k] = np.nan_to_num(stack.corners[i]) - np.float32([x0, y0])
    # present in the crop = its centre inside the crop
    centre = corners.mean(1)
    inside = (centre[:, 0] >= 0) & (centre[:, 0] < cw) & (centre[:, 1] >= 0) & (centre[:, 1] < ch)
    return imgs, corners, stack.present[idx] & inside


def _photometric(imgs: np.ndarray, rng: np.random.Generator, grey: bool = False) -> np.ndarray:
    """Cheap extra brightness / contrast jitter per crop (the renderer already damages scenes).
    ``grey``: every crop made grey in all three channels, as the runtime feeds grey networks
    (``grey_view``); half of them with random channel weights instead of BT.601's, as a mono
    sensor weighs the spectrum its own way. ``imgs`` (N, h, w, 3) uint8 -> float32 in [0, 255]
    (the grey level is computed and jittered once per pixel, then copied to the three channels:
    an 8x cheaper batch than jittering three channels)."""
    n = len(imgs)
    if grey:
        w = np.tile(np.float32([0.114, 0.587, 0.299]), (n, 1))  # B, G, R: OpenCV's BGR2GRAY
        own = rng.random(n) < 0.5
        w[own] = rng.dirichlet((3.0, 6.0, 4.0), int(own.sum())).astype(np.float32)
    g = rng.uniform(0.75, 1.25, (n, 1, 1, 1)).astype(np.float32)
    b = rng.uniform(-20, 20, (n, 1, 1, 1)).astype(np.float32)
    if grey:
        x = np.matmul(imgs.reshape(n, -1, 3).astype(np.float32), w[:, :, None]).reshape(*imgs.shape[:3], 1)
    else:
        x = imgs.astype(np.float32)
    x *= g
    x += b
    np.clip(x, 0, 255, out=x)
    return np.repeat(x, 3, axis=-1) if grey else x


def evaluate_proposer(model, stack: SceneStack, batch: int = 32, grey: bool = False) -> dict:
    """Top-1 proposals on full working frames: recall (centre within 25 % of the marker's size),
    median / p90 corner RMS error (working px) of the recalled ones, and the best peak's score on
    absent scenes (what the false-alarm threshold is set against)."""
    import torch

    model.eval()
    scores_absent, errs, hits, n_present, top_present = [], [], 0, 0, []
    with torch.no_grad():
        for s in range(0, len(stack.images), batch):
            x = stack.images[s:s + batch]
            if grey:
                from markerdepth.detect.learned import grey_view

                x = np.stack([grey_view(im) for im in x])
            out = model(torch.from_numpy(x.astype(np.float32))).numpy()
            for k in range(out.shape[0]):
                i = s + k
                o = out[k].copy()
                o[0] = 1.0 / (1.0 + np.exp(-o[0]))
                props = decode_proposals(o, model.stride, model.size_norm, min_score=0.0, max_candidates=3)
                if not stack.present[i]:
                    scores_absent.append(props[0][0] if props else 0.0)
                    continue
                n_present += 1
                truth = stack.corners[i].astype(np.float64)
                size = math.sqrt(max(1e-9, float(shoelace_area(truth))))
                best = None
                for sc, c in props:
                    if np.linalg.norm(c.mean(0) - truth.mean(0)) < 0.25 * size:
                        best = (sc, c)
                        break
                if best is not None:
                    hits += 1
                    top_present.append(best[0])
                    errs.append(float(np.sqrt(((best[1] - truth) ** 2).sum(1).mean())))
    errs_a = np.asarray(errs) if errs else np.full(1, np.nan)
    return {"recall_top3": hits / max(1, n_present), "n_present": n_present, "n_absent": len(scores_absent),
            "corner_rms_median_px": float(np.median(errs_a)), "corner_rms_p90_px": float(np.percentile(errs_a, 90)),
            "absent_max_score": float(max(scores_absent)) if scores_absent else 0.0,
            "absent_scores": [float(v) for v in scores_absent], "present_scores": [float(v) for v in top_present]}


def train_proposer(train: SceneStack, opt: ProposerOptions, progress=None):
    """Fit a :class:`MarkerProposer` on ``train``; returns ``(model, history)``.

    Adam with a one-cycle learning rate, ``opt.epochs`` passes of random crops, from random
    weights or (``opt.init == "generic"``) the package's generic ones (``generic_proposer``)."""
    import torch

    from markerdepth.models.proposer import MarkerProposer, make_targets, proposer_loss

    check_init(opt.init)  # again: the options may have been changed since they were built
    torch.manual_seed(opt.seed)
    rng = np.random.default_rng([opt.seed, 77])
    start = {}
    if opt.init == "generic":
        from .generic_proposer import generic_proposer

        model, meta = generic_proposer()
        start = {"init_sha256": meta["sha256"]}
    else:
        model = MarkerProposer()
    steps_per_epoch = max(1, len(train.images) // opt.batch)
    total = steps_per_epoch * opt.epochs
    optim = torch.optim.AdamW(model.parameters(), lr=opt.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(optim, max_lr=opt.lr, total_steps=total, pct_start=0.15)
    cw, ch = opt.crop
    hist = {"loss": [], "focal": [], "reg": []}
    perm = np.empty(0, np.int64)

    def batch(k: int):  # step k's batch; each epoch's order drawn at its first step (the same sequence as inline)
        nonlocal perm
        s = k % steps_per_epoch
        if s == 0:
            perm = rng.permutation(len(train.images))
        imgs, corners, present = _crop_batch(train, perm[s * opt.batch:(s + 1) * opt.batch], opt.crop, rng)
        x = torch.from_numpy(_photometric(imgs, rng, opt.grey))
        return (x, *make_targets(torch.from_numpy(corners), torch.from_numpy(present), ch // 8, cw // 8))

    t0 = time.perf_counter()
    model.train()
    run = {"loss": 0.0, "focal": 0.0, "reg": 0.0}
    for k, (x, heat, off, wgt) in enumerate(prefetched(batch, total)):
        out = model(x)
        loss, parts = proposer_loss(out, heat, off, wgt)
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
        sched.step()
        run["loss"] += float(loss.detach())
        run["focal"] += parts["focal"]
        run["reg"] += parts["reg"]
        if progress:
            progress(1)
        if (k + 1) % steps_per_epoch == 0:
            for key in run:
                hist[key].append(run[key] / steps_per_epoch)
            run = dict.fromkeys(run, 0.0)
    hist["seconds"] = time.perf_counter() - t0
    hist["steps"] = total
    hist.update(start)
    model.eval()
    return model, hist


# ------------------------------------------------------------------ stage 2: patch network
def _perturb(corners: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A coarse estimate of ``corners`` (4, 2): shift, scale and per-corner errors of a random
    magnitude (1-22 % of the marker's size), like the proposer's and smaller."""
    c = corners.astype(np.float64)
    size = math.sqrt(max(1.0, float(shoelace_area(c))))
    mag = rng.uniform(0.01, 0.22) * size
    centre = c.mean(0)
    scale = math.exp(rng.normal(0.0, 0.5 * mag / size))
    return centre + (c - centre) * scale + rng.normal(0.0, 0.6 * mag, 2) + rng.normal(0.0, 0.5 * mag, (4, 2))


def patch_batch(stack: SceneStack, idx: np.ndarray, rng: np.random.Generator):
    """``(patches (N, PATCH, PATCH, 3) float32, target (N, 8) float32)`` from perturbed true corners."""
    from markerdepth.contract import PATCH, PATCH_INNER, PATCH_OUT
    from markerdepth.detect.proposals import extract_patches, patch_square

    truth = [stack.corners[i].astype(np.float64) for i in idx]
    starts = np.stack([_perturb(t, rng) for t in truth])
    patches = np.empty((len(idx), PATCH, PATCH, 3), np.float32)
    target = np.empty((len(idx), PATCH_OUT), np.float32)
    sq = patch_square(PATCH, PATCH_INNER)
    for k, i in enumerate(idx):
        p, Hs = extract_patches(stack.images[i], starts[k][None], PATCH, PATCH_INNER)
        patches[k] = p[0]
        Hinv = np.linalg.inv(Hs[0])
        t = np.concatenate([truth[k], np.ones((4, 1))], 1) @ Hinv.T
        target[k] = (t[:, :2] / t[:, 2:3] - sq).reshape(PATCH_OUT)
    return patches, target


def train_patch_net(train: SceneStack, opt: ProposerOptions, steps: int = 2000, batch: int = 128, progress=None):
    """Fit a :class:`PatchRefiner` on perturbed corners of ``train``'s scenes; ``(model, history)``."""
    import torch
    import torch.nn.functional as F

    from markerdepth.models.proposer import PatchRefiner

    torch.manual_seed(opt.seed + 1)
    rng = np.random.default_rng([opt.seed, 78])
    present = np.nonzero(train.present)[0]
    if len(present) < 10:
        raise ValueError(f"train_patch_net: {len(present)} scenes with the marker; need at least 10")
    model = PatchRefiner()
    optim = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(optim, max_lr=2e-3, total_steps=steps, pct_start=0.1)

    def make(_k: int):
        p, t = patch_batch(train, rng.choice(present, size=batch), rng)
        return torch.from_numpy(_photometric(p, rng, opt.grey)), torch.from_numpy(t)

    t0 = time.perf_counter()
    losses = []
    model.train()
    for x, t in prefetched(make, steps):
        out = model(x)
        loss = F.smooth_l1_loss(out, t, beta=0.5)
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
        sched.step()
        losses.append(float(loss.detach()))
        if progress:
            progress(1)
    model.eval()
    return model, {"seconds": time.perf_counter() - t0, "steps": steps, "loss_first": float(np.mean(losses[:50])),
                   "loss_last": float(np.mean(losses[-50:]))}


class PatchTraining:
    """:func:`train_patch_net` in a process of its own (one thread) while this one trains the
    proposer: the proposer's two threads leave about a third of the second core idle (small
    convolutions), and the two networks need only the same scenes. ``stack.images`` must be
    the ``.npy`` file ``store`` (``render_scenes(..., store=...)``), which the process maps.

    :meth:`poll` reports the process's steps to a progress callback, :meth:`result` waits for
    the trained network; :meth:`stop` ends the process (always call it: ``finally``). The network
    is the one ``train_patch_net`` trains with one thread in this process, bit for bit."""

    def __init__(self, store, stack: SceneStack, opt: ProposerOptions, steps: int):
        ctx = mp.get_context("spawn")
        self._queue = ctx.Queue()
        self._done = None
        self._proc = ctx.Process(target=_patch_worker, name="markerdepth-patch-network", daemon=True,
                                 args=(str(store), stack.corners, stack.present, stack.min_side, opt, steps,
                                       self._queue))
        self._proc.start()

    def poll(self, progress=None) -> None:
        """Report the steps made since the last call (``progress(k)``); raises if the process failed."""
        import queue

        while self._done is None:
            try:
                msg = self._queue.get_nowait()
            except queue.Empty:
                return
            self._handle(msg, progress)

    def result(self, progress=None):
        """``(PatchRefiner, history)`` once the process has trained it (reporting its steps)."""
        import queue

        from markerdepth.errors import TrainingError

        while self._done is None:
            try:
                msg = self._queue.get(timeout=0.5)
            except queue.Empty:
                if not self._proc.is_alive():
                    raise TrainingError(f"training the patch network: its process ended without a result "
                                        f"(exit code {self._proc.exitcode})") from None
                continue
            self._handle(msg, progress)
        self._proc.join()
        from markerdepth.models.proposer import PatchRefiner

        import torch

        state, widths, hist = self._done
        model = PatchRefiner(tuple(widths))
        model.load_state_dict({k: torch.from_numpy(v) for k, v in state.items()})
        return model.eval(), hist

    def stop(self) -> None:
        if self._proc.is_alive():
            self._proc.terminate()
        self._proc.join()

    def _handle(self, msg, progress) -> None:
        from markerdepth.errors import TrainingError

        kind = msg[0]
        if kind == "steps":
            if progress:
                progress(msg[1])
        elif kind == "done":
            self._done = msg[1:]
        else:
            raise TrainingError(f"training the patch network: {msg[1]}")


def _patch_worker(store: str, corners, present, min_side, opt: ProposerOptions, steps: int, out) -> None:
    """:class:`PatchTraining`'s process: the scenes mapped from ``store``, the network trained
    with one thread, progress every 10 steps, then ``("done", state, widths, history)`` (or
    ``("error", message)``) on ``out``."""
    try:
        import cv2
        import torch

        torch.set_num_threads(1)
        cv2.setNumThreads(1)
        stack = SceneStack(np.load(store, mmap_mode="r"), corners, present, min_side)
        pending = [0]

        def tick(k: int) -> None:
            pending[0] += k
            if pending[0] >= 10:
                out.put(("steps", pending[0]))
                pending[0] = 0

        model, hist = train_patch_net(stack, opt, steps=steps, progress=tick)
        if pending[0]:
            out.put(("steps", pending[0]))
        # as NumPy arrays: tensors on a queue travel by file descriptors that end with this process
        out.put(("done", {k: v.numpy().copy() for k, v in model.state_dict().items()}, list(model.widths), hist))
    except BaseException as e:  # reported to the training process, which raises it
        out.put(("error", f"{type(e).__name__}: {e}"))
