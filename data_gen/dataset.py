"""Write a synthetic dataset: ``scene_00000.jpg ...``, ``labels.jsonl``, ``template.png``,
``marker.json`` (the layout of the conventions' "Labelled images")."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from markerdepth.atomic import atomic_write_bytes, atomic_write_text
from markerdepth.errors import InputError
from markerdepth.formats.labels import MarkerSpec, write_jsonl

from .render import SceneConfig, SceneRenderer


def scene_name(index: int, n: int) -> str:
    """``scene_00042.jpg`` (at least 5 digits, more when ``n`` needs them)."""
    return f"scene_{index:0{max(5, len(str(max(n - 1, 0))))}d}.jpg"


def write_synth_dataset(out_dir, template_bgr: np.ndarray, marker: MarkerSpec, n: int,
                        config: SceneConfig | None = None, seed: int = 0,
                        progress: Callable[[int], None] | None = None,
                        renderer: SceneRenderer | None = None) -> Path:
    """Render ``n`` scenes of the marker into ``out_dir`` and return the ``labels.jsonl`` path.

    Each image file holds the JPEG bytes of the damaged render (no second compression) and is
    written atomically; ``labels.jsonl`` (image paths relative to it) is written last, also
    atomically, so a dataset with a labels file is complete. Scene ``k`` is
    ``SceneRenderer(template_bgr, marker.width_m, marker.height_m, config, seed).render_index(k)``.
    ``progress(k)`` is called after each scene with the number of scenes just finished (1).
    A prepared ``renderer`` may be passed to reuse one (its template/marker/config/seed win).
    """
    if int(n) < 1:
        raise InputError(f"--n: {n} must be at least 1")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out: {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    r = renderer or SceneRenderer(template_bgr, marker.width_m, marker.height_m, config, seed)
    ok, png = cv2.imencode(".png", template_bgr)
    if not ok:
        raise InputError("template: cannot be encoded as PNG")
    atomic_write_bytes(out / "template.png", png.tobytes())
    atomic_write_text(out / "marker.json", json.dumps(marker.to_json(), indent=2) + "\n")
    rows = []
    for k in range(int(n)):
        jpeg, label = r.render_index_jpeg(k)
        name = scene_name(k, int(n))
        atomic_write_bytes(out / name, jpeg)
        rows.append({"image": name, **label})
        if progress is not None:
            progress(1)
    labels = out / "labels.jsonl"
    write_jsonl(labels, rows)
    return labels
