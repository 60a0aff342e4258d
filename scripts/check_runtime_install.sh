#!/usr/bin/env bash
# Proves the runtime needs no torch: train a tiny model (learned detector included) with the
# full install (.venv), then range scenes from a fresh venv holding `pip install .` only
# (numpy, opencv, onnxruntime).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$VENV/bin/markerdepth" synth --n 6 --out "$tmp/scenes" --seed 3 --range-m 0.8 2.0 --max-view-angle 30 --max-roll 15
# a tiny model for a smoke check of the torch-free runtime (near markers, small rolls: the few
# steps of a tiny proposer; --fixed-roll keeps the regressor's scenes at those rolls too)
"$VENV/bin/markerdepth" train --template src/markerdepth/assets/default_marker.png --width-m 0.4 --height-m 0.3 \
    --hfov 62 --out "$tmp/run" --n-train 150 --n-val 40 --epochs 10 --range-m 0.5 2.5 --max-view-angle 40 \
    --proposer-scenes 900 --proposer-epochs 6 --patch-steps 200 --max-roll 20 --fixed-roll > /dev/null
python3 -m venv "$tmp/rt"
"$tmp/rt/bin/pip" install -q -c constraints.txt .
if "$tmp/rt/bin/python" -c "import torch" 2>/dev/null; then
    echo "check_runtime_install: torch is importable in the runtime-only venv" >&2; exit 1
fi
"$tmp/rt/bin/markerdepth" infer --model "$tmp/run/marker.onnx" --hfov 62 --out "$tmp/results.jsonl" "$tmp"/scenes/scene_*.jpg
# the same frames with the full install, for the comparison below (its output shown only if it fails)
"$VENV/bin/markerdepth" infer --model "$tmp/run/marker.onnx" --hfov 62 --out "$tmp/results_full.jsonl" \
    "$tmp"/scenes/scene_*.jpg > "$tmp/full.log" 2>&1 || { cat "$tmp/full.log" >&2; exit 1; }
"$tmp/rt/bin/python" - "$tmp/results.jsonl" "$tmp/scenes/labels.jsonl" "$tmp/run/marker.onnx" "$tmp/results_full.jsonl" <<'PY'
import json, sys
from markerdepth.runtime import Ranger
kind = Ranger(sys.argv[3]).detector_kind
print(f"runtime-only install: detector {kind}")
if kind != "learned":
    sys.exit(1)
res = [json.loads(l) for l in open(sys.argv[1])]
full = {r["image"]: r for r in map(json.loads, open(sys.argv[4]))}
lab = {json.loads(l)["image"]: json.loads(l) for l in open(sys.argv[2])}
# 1. the torch-free install gives what the full install gives, frame by frame
for r in res:
    f = full[r["image"]]
    if r["found"] != f["found"] or (r["found"] and abs(r["range_m"] - f["range_m"]) > 1e-6 * f["range_m"]):
        print(f"runtime-only install: {r['image']} differs from the full install: {r} vs {f}")
        sys.exit(1)
# 2. and it ranges. The model is tiny (150 scenes, 10 epochs) and the scenes carry occluders:
# scene 4 has 14 % of the marker covered, over one corner, and is ranged 6-7 % short by
# this model and by the demo's; so the bound is on the median, with every scene reported.
found = [r for r in res if r["found"]]
errs = [abs(r["range_m"] - lab[r["image"].split("/")[-1]]["range_m"]) / lab[r["image"].split("/")[-1]]["range_m"] for r in found]
med = sorted(errs)[len(errs) // 2] if errs else float("inf")
print(f"runtime-only install: {len(found)}/{len(res)} found, same as the full install; relative range errors "
      f"{[round(e, 4) for e in errs]}, median {med:.4f}")
sys.exit(0 if len(found) >= 4 and med < 0.02 and max(errs) < 0.15 else 1)
PY
echo "check_runtime_install: ok"
