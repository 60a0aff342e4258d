"""Issue 11's "same numbers before and after": range the held-out frames of ``heldout_check``'s
seeds (``--frames`` with the marker, a third as many without, and grey copies of the first
third) with one model file and write every result line, sorted JSON without the timing field,
to ``--out``. Run it before and after a change and compare the two files byte for byte:

    python benchmarks/dump_heldout_results.py --model RUN/marker.onnx --out before.jsonl
    ... change ...
    python benchmarks/dump_heldout_results.py --model RUN/marker.onnx --out after.jsonl
    cmp before.jsonl after.jsonl
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import SEED_ABSENT, SEED_TEST, heldout_config, render_set  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--detector", default="auto", choices=("auto", "learned", "classical"),
                    help="the Ranger's detector (default: the model's)")
    args = ap.parse_args(argv)
    from markerdepth.runtime.ranger import Ranger

    r = Ranger(args.model, threads=1, detector=args.detector)
    tpl, m = r.info.template, r.marker
    tpl = tpl if tpl.ndim == 3 else cv2.cvtColor(tpl, cv2.COLOR_GRAY2BGR)
    hfov = float(r.metadata["camera"].get("hfov_deg") or r.metadata["camera"].get("calibrated_hfov_deg") or 62.0)
    k = m.width_m / 0.40
    frames, _ = render_set(tpl, m.width_m, m.height_m, heldout_config(hfov_deg=(hfov, hfov), range_m=(0.6 * k, 6.0 * k)),
                           args.frames, SEED_TEST, "render scenes")
    absent, _ = render_set(tpl, m.width_m, m.height_m, heldout_config(hfov_deg=(hfov, hfov), absent_fraction=1.0),
                           args.frames // 3, SEED_ABSENT, "render absent scenes")
    grey = [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in frames[:args.frames // 3]]
    with open(args.out, "w", encoding="utf-8") as fh:
        for f in frames + absent + grey:
            d = r.range(f).to_dict()
            d.pop("ms", None)
            fh.write(json.dumps(d, sort_keys=True) + "\n")
    print(f"wrote {len(frames) + len(absent) + len(grey)} results to {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
