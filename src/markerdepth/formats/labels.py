"""Readers and writers for the project's data formats (see README "Data formats").

* ``labels.jsonl``: one JSON object per line, image paths relative to the file.
* ``marker.json``: ``{"name", "width_m", "height_m"}``.
* area tables: CSV with ``area_px`` and one ``distance_<unit>`` column (ft, m, cm, in).
"""
from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

from ..config import loads_json, real, reals, whole
from ..errors import InputError

UNIT_TO_M = {"m": 1.0, "cm": 0.01, "ft": 0.3048, "in": 0.0254, "mm": 0.001}
# Units the conventions name for area tables.
TABLE_UNITS = ("ft", "m", "cm", "in")


@dataclass
class LabelRecord:
    """One line of a ``labels.jsonl`` file."""

    image: Path  # absolute path
    absent: bool = False
    range_m: float | None = None
    extra: dict = field(default_factory=dict)  # every other key of the line, unchanged
    line: int = 0

    def get(self, key, default=None):
        return self.extra.get(key, default)


def read_labels(path, require_range: bool = True) -> list[LabelRecord]:
    """Read a ``labels.jsonl`` file.

    Lines marked ``"absent": true`` need no range. With ``require_range`` every other line
    must carry a positive finite ``range_m``; a line that does not raises ``InputError``
    naming the file and the line.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: labels file not found")
    base = p.parent
    out: list[LabelRecord] = []
    # JSON Lines: lines end at "\n" only (a U+2028 inside a string is text, not a line break);
    # a leading byte-order mark (Excel's, Notepad's "UTF-8") is not part of the first line
    lines = read_text(p, "labels file").split("\n")
    for i, raw in enumerate(lines, 1):
        raw = raw.strip()
        if not raw:
            continue
        obj = loads_json(raw, f"{p}:{i}")
        if not isinstance(obj, dict) or "image" not in obj:
            raise InputError(f"{p}:{i}: each line must be an object with an 'image' key")
        if not isinstance(obj["image"], str) or not obj["image"]:
            raise InputError(f"{p}:{i}: image {obj['image']!r} is not a file name")
        absent = obj.get("absent", False)
        if not isinstance(absent, bool):  # "false" is a string, and truthy: never guess
            raise InputError(f"{p}:{i}: absent {absent!r} is not true or false")
        rng = obj.get("range_m")
        if rng is not None:
            if isinstance(rng, bool) or not isinstance(rng, (int, float)):
                raise InputError(f"{p}:{i}: range_m {obj.get('range_m')!r} is not a number")
            rng = float(rng)
            if not math.isfinite(rng) or rng <= 0:
                raise InputError(f"{p}:{i}: range_m must be positive, got {obj.get('range_m')!r}")
        elif require_range and not absent:
            raise InputError(f"{p}:{i}: missing range_m for image {obj['image']!r}")
        for k, v in obj.items():  # the conventions' optional fields, typed (unknown keys are kept as they are)
            check_label_field(k, v, f"{p}:{i}")
        extra = {k: v for k, v in obj.items() if k not in ("image", "absent", "range_m")}
        out.append(LabelRecord(image=(base / str(obj["image"])).resolve(), absent=absent,
                               range_m=rng, extra=extra, line=i))
    if not out:
        raise InputError(f"{p}: no labelled images")
    return out


# The conventions' optional label fields and their types (shared/design/conventions.md, "Labelled images")
_LABEL_REALS = ("depth_m", "view_angle_deg", "tilt_deg", "pan_deg", "roll_deg", "fx", "fy", "cx", "cy", "hfov_deg")
_LABEL_POSITIVE = ("depth_m", "fx", "fy", "hfov_deg")
_LABEL_INTS = ("width", "height")


def check_label_field(key: str, value, where: str) -> None:
    """Refuse a conventions' label field of the wrong type (``InputError`` naming ``where`` and the
    field): a bool or a string is no number (``"view_angle_deg": true`` would read as 1 degree),
    ``corners_px`` is 4 [x, y] pairs, ``dist`` a list of numbers, ``width`` / ``height`` positive
    integers. Null is "not known". Other keys are not looked at."""
    if value is None:
        return
    if key in _LABEL_REALS:
        real(value, f"{where}: {key}", positive=key in _LABEL_POSITIVE)
    elif key in _LABEL_INTS:
        whole(value, f"{where}: {key} (a positive integer)", lo=1)
    elif key == "corners_px":
        reals(value, f"{where}: corners_px (4 [x, y] pairs)", shape=(4, 2))
    elif key == "dist":
        if not isinstance(value, list):
            raise InputError(f"{where}: dist {value!r} is not a list of numbers")
        reals(value, f"{where}: dist")


def read_text(path, what: str) -> str:
    """A UTF-8 text file's contents (a leading byte-order mark dropped); ``InputError`` naming the
    file when it cannot be read or is not UTF-8."""
    p = Path(path)
    try:
        return p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as e:
        raise InputError(f"{p}: not UTF-8 text (byte {e.start})") from None
    except OSError as e:
        raise InputError(f"{p}: cannot read the {what} ({e.strerror or e})") from None


def write_jsonl(path, rows) -> None:
    """Write rows as JSON lines atomically."""
    from ..atomic import atomic_write

    with atomic_write(path, "w") as fh:
        for r in rows:
            fh.write(json.dumps(r, allow_nan=False) + "\n")


@dataclass
class MarkerSpec:
    name: str
    width_m: float
    height_m: float

    def to_json(self) -> dict:
        return {"name": self.name, "width_m": self.width_m, "height_m": self.height_m}


def make_marker_spec(name: str, width_m, height_m) -> MarkerSpec:
    from ..config import check_positive

    return MarkerSpec(str(name), check_positive(width_m, "--width-m"), check_positive(height_m, "--height-m"))


def read_marker_json(path) -> MarkerSpec:
    p = Path(path)
    obj = loads_json(read_text(p, "marker description"), f"{p}")
    if not isinstance(obj, dict):
        raise InputError(f"{p}: expected a JSON object with width_m and height_m, got a {type(obj).__name__}")
    if "name" in obj and (not isinstance(obj["name"], str) or not obj["name"]):
        raise InputError(f"{p}: name {obj['name']!r} is not a non-empty string")
    for k in ("width_m", "height_m"):
        if k not in obj:
            raise InputError(f"{p}: missing {k!r}")
    return make_marker_spec(obj.get("name", p.parent.name), obj["width_m"], obj["height_m"])


MIN_AREA_PX = 1e-6  # an area table's smallest area: no image has a marker of less (and 1e-320 overflows a fit)


@dataclass
class AreaTable:
    area_px: list[float]
    distance: list[float]  # in ``unit``
    unit: str
    path: Path

    @property
    def distance_m(self) -> list[float]:
        return [d * UNIT_TO_M[self.unit] for d in self.distance]


def read_area_table(path) -> AreaTable:
    """Read a thesis-style CSV area table (``area_px``, ``distance_<unit>``)."""
    p = Path(path)
    text = read_text(p, "area table")  # Excel's "CSV UTF-8" starts with a byte-order mark: dropped
    rows = list(csv.reader(text.splitlines()))
    if not rows:
        raise InputError(f"{p}: empty area table")
    header = [h.strip() for h in rows[0]]
    if "area_px" not in header:
        raise InputError(f"{p}: header must contain 'area_px', got {header}")
    dist_cols = [h for h in header if h.startswith("distance_")]
    if len(dist_cols) != 1:
        raise InputError(f"{p}: need exactly one distance_<unit> column, got {dist_cols or 'none'}")
    unit = dist_cols[0][len("distance_"):]
    if unit not in TABLE_UNITS:
        raise InputError(f"{p}: unit {unit!r} of column {dist_cols[0]!r} is not one of {', '.join(TABLE_UNITS)}")
    ia, idist = header.index("area_px"), header.index(dist_cols[0])
    areas, dists = [], []
    for lineno, r in enumerate(rows[1:], 2):
        if not r or all(not c.strip() for c in r):
            continue
        try:
            a, d = float(r[ia]), float(r[idist])
        except (ValueError, IndexError):
            raise InputError(f"{p}:{lineno}: not numbers: {r}") from None
        if not (math.isfinite(a) and a >= MIN_AREA_PX):  # a subnormal area would overflow the power fit
            raise InputError(f"{p}:{lineno}: area_px must be at least {MIN_AREA_PX:g} px, got {r[ia]!r}")
        if not (math.isfinite(d) and d > 0):
            raise InputError(f"{p}:{lineno}: {dist_cols[0]} must be positive, got {r[idist]!r}")
        areas.append(a)
        dists.append(d)
    if not areas:
        raise InputError(f"{p}: no data rows")
    return AreaTable(areas, dists, unit, p)


IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm"}


def expand_image_inputs(inputs, keep_missing: bool = False) -> list[Path]:
    """Files and folders (searched non-recursively, sorted) to a list of image paths.

    Files are kept whatever their extension (so a broken file is reported, not skipped);
    folders contribute files with image extensions. A missing path, or a folder that cannot be
    listed (no permission), raises ``InputError``, or with ``keep_missing`` is kept (its reading
    then fails naming it, and a batch reports it and goes on with the rest).
    """
    out: list[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            try:
                out.extend(sorted(q for q in p.iterdir() if q.is_file() and q.suffix.lower() in IMAGE_EXTS))
            except OSError as e:
                if not keep_missing:
                    raise InputError(f"{p}: the folder cannot be listed ({e.strerror or e})") from None
                out.append(p)
        elif p.exists() or keep_missing:
            out.append(p)
        else:
            raise InputError(f"{p}: no such file or folder")
    return out


def unique_names(paths, suffix: str) -> list[str]:
    """One output file name per input path: ``stem + suffix``, with as many parent folders (and
    the extension) as it takes to keep inputs that share a stem apart (``a/x.jpg``, ``a/x.png``,
    ``b/x.jpg`` -> ``a__x.jpg`` ...)."""
    paths = [Path(p) for p in paths]
    names = [p.stem for p in paths]
    for depth in range(0, 64):
        counts: dict[str, int] = {}
        for n in names:
            counts[n] = counts.get(n, 0) + 1
        clash = {n for n, c in counts.items() if c > 1}
        if not clash:
            break
        for i, p in enumerate(paths):
            if names[i] in clash:
                parts = p.resolve().parts
                names[i] = "__".join([*parts[max(1, len(parts) - 1 - depth):-1], p.name])
    return [n + suffix for n in names]


def relpath(p, start) -> str:
    try:
        return os.path.relpath(p, start)
    except ValueError:
        return str(p)
