"""A generic starting point for the per-marker proposer network (issue 15: a marker learned in less
time).

The proposer (:class:`~markerdepth.models.proposer.MarkerProposer`) learns one marker from
scratch in ``train``. Started instead from weights trained once on scenes of 16 other planar
objects (procedural pictures, tag-like binary codes, textures; never the default marker or the
user's), it reaches the same validation recall in about two thirds of the steps (measured,
``docs/detector.md``, "A generic starting point for the proposer"), but end to end it found a few
held-out frames fewer, so it is an option (``train --proposer-init generic``), not the default.
Those weights ship with the package
(``training/weights/generic_proposer.npz``, 86 k float32 numbers) and are made by this
module::

    python -m markerdepth.training.generic_proposer --out training/weights/generic_proposer.npz

(10-14 minutes on 2 cores: 6000 scenes rendered, 2992 steps: a marker's training from
scratch). The file holds the state dict's arrays and a JSON record (``meta``: schema version
first, the recipe, the arrays' SHA-256), checked when it is loaded, and the package's own file
must also have the digest this code pins (``SHIPPED_SHA256``): a damaged, foreign or replaced
file is refused with the reason.

Nothing here is needed at run time: the runtime never sees these weights, only the marker's own
network trained from them.
"""
from __future__ import annotations

import argparse
import hashlib
import io
import json
import sys
import time
import zipfile
import zlib
from pathlib import Path

import numpy as np

from markerdepth.errors import TrainingError

WEIGHTS_SCHEMA_VERSION = 1
N_TEMPLATES = 16
TEMPLATE_SEED = 5150
SCENE_SEED = 900
EPOCHS = 16  # 2992 steps on 6000 scenes: what a marker from scratch takes
HFOV_DEG = 62.0
IMAGE_SIZE = (640, 480)
WEIGHTS = Path(__file__).resolve().parent / "weights" / "generic_proposer.npz"
# The digest of the arrays in WEIGHTS as released (``python -m markerdepth.training.generic_proposer``
# prints a new file's: a rebuilt file ships with its digest here)
SHIPPED_SHA256 = "47c37f667f6316227854bebb58a9a908e97fbe199283a9b04b25620db541c8f1"


def generic_templates(n: int = N_TEMPLATES, seed: int = TEMPLATE_SEED) -> list[tuple[np.ndarray, float, float]]:
    """``n`` planar objects ``[(BGR uint8 image, width_m, height_m)]``, none of them a marker a user
    trains: in turn two procedural pictures (``data_gen.backgrounds.procedural_picture``), a
    binary code of 4-8 cells in a white and a black border, and a texture (wood, tiles or noise)
    blended with a picture; 0.15-0.6 m wide, aspect 0.6-1.65."""
    import cv2

    from markerdepth.data_gen import backgrounds as bg

    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        w_m = float(np.exp(rng.uniform(np.log(0.15), np.log(0.6))))
        aspect = float(np.exp(rng.uniform(-0.5, 0.5)))
        h_m = w_m / aspect
        px = 360
        W, H = (px, int(px / aspect)) if aspect >= 1 else (int(px * aspect), px)
        kind = k % 4
        if kind in (0, 1):
            img = bg.procedural_picture(rng, W, H)
        elif kind == 2:
            cells = int(rng.integers(4, 9))
            bits = (rng.random((cells, cells)) < 0.5).astype(np.uint8) * 255
            code = np.full((cells + 4, cells + 4), 255, np.uint8)
            code[1:-1, 1:-1] = 0
            code[2:-2, 2:-2] = bits
            img = cv2.cvtColor(cv2.resize(code, (W, H), interpolation=cv2.INTER_NEAREST), cv2.COLOR_GRAY2BGR)
        else:
            fn = (bg.wood, bg.tiles, bg.noise_texture)[int(rng.integers(3))]
            img = np.clip(fn(rng, W, H), 0, 255).astype(np.uint8)
            img = cv2.addWeighted(img, 0.6, bg.procedural_picture(rng, W, H), 0.4, 0)
        out.append((np.ascontiguousarray(img), w_m, h_m))
    return out


def train_generic_proposer(opt=None, workers: int = 2, progress_factory=None):
    """Render ``opt.n_train`` scenes (``ProposerOptions``; the defaults but ``EPOCHS``) split evenly over
    :func:`generic_templates`, at the working size of a 640 x 480 camera of 62 deg, and train a
    :class:`MarkerProposer` on them as ``train`` trains one marker's. Returns ``(model, recipe dict)``."""
    from dataclasses import replace

    from markerdepth.data_gen.render import SceneConfig
    from markerdepth.detect.proposals import working_size
    from markerdepth.progress import silent

    from .detector_nets import ProposerOptions, SceneStack, proposer_scene_config, render_scenes, train_proposer

    opt = replace(opt or ProposerOptions(epochs=EPOCHS), init="scratch")
    progress_factory = progress_factory or silent
    w, h, _, _ = working_size(*IMAGE_SIZE)
    base = SceneConfig(image_size=IMAGE_SIZE, hfov_deg=(HFOV_DEG, HFOV_DEG), range_m=(0.3, 10.0),
                       max_view_angle_deg=60.0, max_roll_deg=float(opt.max_roll_deg))
    cfg = proposer_scene_config(base, (w, h), HFOV_DEG, opt)
    per = opt.n_train // N_TEMPLATES
    t0 = time.perf_counter()
    bar = progress_factory("render generic scenes", per * N_TEMPLATES)
    stacks = [render_scenes(img, wm, hm, cfg, per, SCENE_SEED + i, workers=workers, progress=bar.update)
              for i, (img, wm, hm) in enumerate(generic_templates())]
    bar.close()
    stack = SceneStack(*(np.concatenate([getattr(s, f) for s in stacks])
                         for f in ("images", "corners", "present", "min_side")))
    t_render = time.perf_counter() - t0
    steps = max(1, len(stack.images) // opt.batch) * opt.epochs
    bar = progress_factory("train generic proposer", steps)
    model, hist = train_proposer(stack, opt, progress=bar.update)
    bar.close()
    recipe = {"templates": N_TEMPLATES, "template_seed": TEMPLATE_SEED, "scene_seed": SCENE_SEED,
              "hfov_deg": HFOV_DEG, "image_size": list(IMAGE_SIZE), "scenes": int(len(stack.images)),
              "steps": int(hist["steps"]), "epochs": int(opt.epochs), "max_roll_deg": float(opt.max_roll_deg),
              "grey": bool(opt.grey), "seed": int(opt.seed), "final_loss": float(hist["loss"][-1]),
              "seconds_render": round(t_render, 1), "seconds_train": round(hist["seconds"], 1)}
    return model, recipe


def _digest(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(k.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_generic_weights(model, recipe: dict, path) -> None:
    """``model``'s state dict and the record (``meta``) into ``path``, written atomically."""
    import torch

    from markerdepth.atomic import atomic_write_bytes

    arrays = {k: v.detach().cpu().numpy() for k, v in model.state_dict().items()
              if isinstance(v, torch.Tensor)}
    meta = {"schema_version": WEIGHTS_SCHEMA_VERSION, "kind": "markerdepth generic proposer",
            "widths": list(model.widths), "sha256": _digest(arrays), "torch": torch.__version__, **recipe}
    buf = io.BytesIO()
    np.savez(buf, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8), **arrays)
    atomic_write_bytes(path, buf.getvalue())


def load_generic_weights(path=None) -> tuple[dict, dict]:
    """``(state dict of torch tensors, meta)`` of a file :func:`save_generic_weights` wrote
    (``path`` None: the package's own, ``WEIGHTS``, which must also have the digest
    ``SHIPPED_SHA256`` this code was released with). Raises ``TrainingError`` naming the file
    when it is missing, unreadable or damaged (a broken zip, arrays that do not match their
    recorded SHA-256), of another schema, or its record lacks the network's widths."""
    import torch

    own = path is None
    path = Path(WEIGHTS if own else path)
    hint = " (train with --proposer-init scratch to do without it)" if own else ""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as e:
        raise TrainingError(f"{path}: cannot read the generic proposer weights: {e}{hint}") from None
    try:
        meta = json.loads(arrays.pop("meta").tobytes().decode())
    except (KeyError, ValueError, UnicodeDecodeError):
        raise TrainingError(f"{path}: not a generic proposer file (no readable 'meta' record){hint}") from None
    version = meta.get("schema_version") if isinstance(meta, dict) else meta
    if type(version) is not int or version != WEIGHTS_SCHEMA_VERSION:
        raise TrainingError(f"{path}: schema_version {version!r}, this version reads {WEIGHTS_SCHEMA_VERSION}{hint}")
    widths = meta.get("widths")
    if not (isinstance(widths, list) and len(widths) == 3 and all(type(w) is int and w > 0 for w in widths)):
        raise TrainingError(f"{path}: 'widths' {widths!r} is not three positive integers{hint}")
    digest = _digest(arrays)
    if digest != meta.get("sha256"):
        raise TrainingError(f"{path}: the weights do not match their recorded SHA-256 (a damaged file){hint}")
    if own and digest != SHIPPED_SHA256:
        raise TrainingError(f"{path}: SHA-256 {digest[:16]}..., not the {SHIPPED_SHA256[:16]}... this version "
                            f"ships (a file replaced after installing){hint}")
    return {k: torch.from_numpy(np.array(v)) for k, v in arrays.items()}, meta


def generic_proposer(path=None):
    """A :class:`MarkerProposer` holding the generic weights: ``(model, meta)``; ``path`` as
    :func:`load_generic_weights`."""
    from markerdepth.models.proposer import MarkerProposer

    state, meta = load_generic_weights(path)
    model = MarkerProposer(tuple(meta["widths"]))
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise TrainingError(f"{WEIGHTS if path is None else path}: the weights do not fit the proposer network: "
                            f"{e}") from None
    return model, meta


def main(argv=None) -> int:
    from markerdepth.progress import Progress

    p = argparse.ArgumentParser(prog="python -m markerdepth.training.generic_proposer",
                                description="Train the generic proposer weights that `markerdepth train --proposer-init "
                                            "generic` starts a marker's proposer from (10-14 minutes on 2 cores). "
                                            "Shipping a new file means writing its sha256 into SHIPPED_SHA256.")
    p.add_argument("--out", required=True, help="the .npz file to write (the package's: "
                                                "training/weights/generic_proposer.npz)")
    p.add_argument("--workers", type=int, default=2, help="render worker processes (default 2)")
    args = p.parse_args(argv)
    model, recipe = train_generic_proposer(workers=max(1, args.workers), progress_factory=Progress)
    save_generic_weights(model, recipe, args.out)
    print(json.dumps({"out": str(args.out), **recipe}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
