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
"$VENV/bin/markerdepth" train --template src/markerdepth/assets/default_marker.png --width-m 0.4 --height-m 0.3 \
    --hfov 62 --out "$tmp/run" --n-train 150 --n-val 40 --epochs 10 --range-m 0.5 3 \
    --proposer-scenes 900 --proposer-epochs 4 --patch-steps 200 --max-roll 20 > /dev/null
python3 -m venv "$tmp/rt"
"$tmp/rt/bin/pip" install -q -c constraints.txt .
if "$tmp/rt/bin/python" -c "import torch" 2>/dev/null; then
    echo "check_runtime_install: torch is importable in the runtime-only venv" >&2; exit 1
fi
"$tmp/rt/bin/markerdepth" infer --model "$tmp/run/marker.onnx" --hfov 62 --out "$tmp/results.jsonl" "$tmp"/scenes/scene_*.jpg
"$tmp/rt/bin/python" - "$tmp/results.jsonl" "$tmp/scenes/labels.jsonl" "$tmp/run/marker.onnx" <<'PY'
import json, sys
from markerdepth.runtime import Ranger
kind = Ranger(sys.argv[3]).detector_kind
print(f"runtime-only install: detector {kind}")
if kind != "learned":
    sys.exit(1)
res = [json.loads(l) for l in open(sys.argv[1])]
lab = {json.loads(l)["image"]: json.loads(l) for l in open(sys.argv[2])}
found = [r for r in res if r["found"]]
errs = [abs(r["range_m"] - lab[r["image"].split("/")[-1]]["range_m"]) / lab[r["image"].split("/")[-1]]["range_m"] for r in found]
print(f"runtime-only install: {len(found)}/{len(res)} found, relative range errors {[round(e, 4) for e in errs]}")
sys.exit(0 if len(found) >= 3 and max(errs) < 0.05 else 1)
PY
echo "check_runtime_install: ok"
