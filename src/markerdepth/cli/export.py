"""``markerdepth export``: rebuild a model file from a training run's checkpoint."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..contract import OPSETS, PRECISIONS
from ..errors import InputError

HELP = """\
Rebuild a model file from the weights `markerdepth train` saved (RUN/checkpoint.pt), without
training again: another ONNX opset, or smaller weights for a small CPU. The metadata (marker,
template, camera, detector settings, training summary) is the run's own; the file is checked
(onnx.checker) and compared with torch on random inputs, and written atomically.

Precisions (the detector networks' weights; the range model always stays float32):
  fp32  as trained (default; with the default opset the file ranges exactly as the original)
  fp16  weights stored in half precision, computed in float32: about half the file
  int8  ONNX Runtime static quantization (QDQ): int8 weights per channel in 7 bits, activation
        scales calibrated (entropy) on what the detector feeds its networks while the fp32 file
        ranges 32 scenes rendered of the marker for its camera (seeded: the same file again on
        one machine and ONNX Runtime version; adds about 15 s and needs about 1 GB of memory);
        the networks' last layers stay float32. The smallest file; on an x86 CPU without VNNI a
        proposer pass takes 0.7x fp32's time, a frame 0.97x with the marker and 0.79x without
        (one held-out frame in 300 fewer found: not the default)
Measured on the default marker (benchmarks/README.md, bench_precision.py): fp16 and int8 detect,
reject and range within 10 % of fp32's errors.

examples:
  markerdepth export run/ --out run/marker_opset19.onnx --opset 19
  markerdepth export run/checkpoint.pt --precision fp16 --out marker_fp16.onnx
"""


def register(sub) -> None:
    p = sub.add_parser("export", help="rebuild a model file from a run's checkpoint (opset, precision)",
                       description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", metavar="RUN", help="training run folder (holding checkpoint.pt) or the checkpoint file")
    p.add_argument("--out", required=True, help="model file to write (.onnx)")
    p.add_argument("--opset", type=int, default=17, help=f"ONNX opset, {OPSETS[0]}-{OPSETS[1]} (default 17)")
    p.add_argument("--precision", choices=PRECISIONS, default="fp32",
                   help="the detector networks' weights (default fp32)")
    p.add_argument("--json", action="store_true", help="print the verification report as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..atomic import check_output_file

    run_path = Path(args.run)
    out = check_output_file(args.out, inputs=[run_path / "checkpoint.pt" if run_path.is_dir() else run_path])
    if out.suffix.lower() != ".onnx":
        raise InputError(f"--out {args.out}: a model file ends in .onnx")
    if not OPSETS[0] <= args.opset <= OPSETS[1]:
        raise InputError(f"--opset {args.opset}: this export is tested with opsets {OPSETS[0]}-{OPSETS[1]}")
    src = Path(args.run)
    if not src.exists():
        raise InputError(f"{src}: no such run folder or checkpoint")
    try:
        from markerdepth.export.onnx_export import export_checkpoint
    except ImportError as e:
        raise InputError(f"export needs the 'train' extra (pip install 'markerdepth[train]'): {e}") from None
    report = export_checkpoint(src, out, opset=args.opset, precision=args.precision)
    if args.precision != "fp32" and not report.get("checked_proposer"):
        print(f"note: {src} has no detector networks (a keypoint-detector model): --precision {args.precision} "
              "changes nothing (the range model always stays float32)", file=sys.stderr)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(f"wrote {out} ({report['bytes'] / 1024:.0f} KiB, opset {args.opset}, {args.precision}); "
              f"ONNX Runtime matches torch within {report['max_rel_diff']:.2g} (relative)", file=sys.stdout)
    return 0
