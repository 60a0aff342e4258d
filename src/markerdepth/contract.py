"""The training / runtime contract, in one place (torch-free).

Everything both sides of a model file must agree on is defined here once and imported by
``models/`` (the networks), ``training/``, ``export/`` (which writes it into the file) and the
runtime (which reads it back from the file): the networks' geometry, the graph's input and
output names, and the metadata schema's version and fixed names. The metadata schema itself
(fields, validation) is documented and checked in ``markerdepth.runtime.model_file``.

Network geometry (:class:`NetworkGeometry`): the proposer sees the frame resized to about
``work_pixels`` pixels and answers on cells of ``stride`` input px, sizes in units of
``size_norm`` px (``log(size / size_norm)``); the patch network sees ``patch`` x ``patch``
canonical patches in which the current corner estimate lies on the square
``[patch_inner, patch - patch_inner]``. An exported file records the values of the networks it
holds (``detector.networks``, schema version 5); the runtime uses the file's values.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields

# ------------------------------------------------------------------------ network geometry
STRIDE = 8              # proposer output cell, input px (a stride-4 stem and one stride-2 stage)
SIZE_NORM = 32.0        # proposer size unit, input px
N_OUT = 12              # proposer output channels: heat, centre offset (2), log size, shape (8)
WORK_PIXELS = 320 * 240  # the proposer's working frame, pixels (the aspect of the camera's frame)
PATCH = 64              # the patch network's canonical patch side, px
PATCH_INNER = 12        # the corner estimate maps to [PATCH_INNER, PATCH - PATCH_INNER] in the patch
PATCH_OUT = 8           # the patch network's output: where the four true corners are, patch px (x, y each)


@dataclass(frozen=True)
class NetworkGeometry:
    """The detector networks' geometry as recorded in a model file (``detector.networks``)."""

    stride: int = STRIDE
    size_norm: float = SIZE_NORM
    work_pixels: int = WORK_PIXELS
    patch: int = PATCH
    patch_inner: int = PATCH_INNER

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d, source: str = "detector.networks") -> "NetworkGeometry":
        """Strictly: every field present, integers where integers are meant, in a sane range
        (``ValueError`` naming the field)."""
        if not isinstance(d, dict):
            raise ValueError(f"{source}: expected an object, got {type(d).__name__}")
        names = [f.name for f in fields(cls)]
        unknown = sorted(set(d) - set(names))
        missing = [n for n in names if n not in d]
        if unknown or missing:
            raise ValueError(f"{source}: " + "; ".join(
                ([f"unknown keys {unknown}"] if unknown else []) + ([f"missing keys {missing}"] if missing else [])))
        ranges = {"stride": (1, 64), "size_norm": (1.0, 4096.0), "work_pixels": (1024, 1 << 26),
                  "patch": (8, 1024), "patch_inner": (0, 511)}
        for n, (lo, hi) in ranges.items():
            v = d[n]
            integral = isinstance(lo, int)
            ok = not isinstance(v, bool) and (isinstance(v, int) if integral else isinstance(v, (int, float)))
            if not ok or not lo <= v <= hi:
                raise ValueError(f"{source}: {n} {v!r} is not {'an integer' if integral else 'a number'} in "
                                 f"[{lo}, {hi}]")
        if 2 * d["patch_inner"] >= d["patch"]:
            raise ValueError(f"{source}: patch_inner {d['patch_inner']} leaves no square in a {d['patch']} px patch")
        return cls(**{n: (float(d[n]) if n == "size_norm" else int(d[n])) for n in names})


# Keys that version-4 and older files kept in ``detector.proposer`` (the proposer's settings); since
# version 5 they are the networks' geometry (``detector.networks``).
LEGACY_PROPOSER_GEOMETRY = ("stride", "size_norm", "work_pixels")

# Detector settings added after files began to store them (``detector.refine``, ``detector.proposer``),
# whose new default would change an older file's detections: a file without the key gets the value it
# was measured with. (Settings that only refine the corners kept, or found more without more false
# alarms, take the new default.)
LEGACY_SETTINGS = {
    "refine": {"corner_prior_frac": 0.0},  # the prior wants the 4-iteration polish newer files store
    "proposer": {"screen_first_below": 0.0},  # a screened first proposal may be one a file found
}

# ------------------------------------------------------------------------ graph names
RANGE_INPUTS = ("corners", "intrinsics")  # (B, 4, 2) px TL TR BR BL; (B, 4) fx, fy, cx, cy px
RANGE_OUTPUTS = ("range_m", "depth_m", "view_angle_deg", "tilt_deg", "pan_deg", "range_sigma_m",
                 "position_m", "rotation")  # the range model's outputs, in this order
IMAGE_INPUT = "image"    # (1, H, W, 3) float32 BGR 0-255, H and W multiples of STRIDE
PATCH_INPUT = "patch"    # (N, PATCH, PATCH, 3) float32 BGR 0-255
PROPOSAL_OUTPUT = "proposal"
PATCH_OUTPUT = "patch_delta"
PART_INPUT = "part"      # int64 scalar: which part of a learned-detector graph runs
PARTS = {"range": 0, "proposal": 1, "patch": 2}
# A learned-detector file's parts: the inputs each reads, and what a caller feeds to the inputs of
# the parts it does not run (zero-filled float32 of these shapes; an idle part never runs).
PART_INPUTS = {"range": list(RANGE_INPUTS), "proposal": [IMAGE_INPUT], "patch": [PATCH_INPUT]}
IDLE_INPUTS = {"corners": [0, 4, 2], "intrinsics": [0, 4], IMAGE_INPUT: [1, STRIDE, STRIDE, 3],
               PATCH_INPUT: [0, PATCH, PATCH, 3]}

# ------------------------------------------------------------------------ metadata
METADATA_KEY = "markerdepth"  # the ONNX metadata_props key holding the JSON metadata
FORMAT = "markerdepth-range-model"
SCHEMA_VERSION = 5  # 5: detector.networks (the networks' geometry, from the trained networks)
DETECTOR_KINDS = ("sift-magsac-ecc", "learned")
PRECISIONS = ("fp32", "fp16", "int8")  # io.precision: the detector networks' weights
OPSETS = (14, 21)  # the ONNX opsets (io.opset) the export is tested with, inclusive
