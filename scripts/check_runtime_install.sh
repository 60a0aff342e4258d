#!/usr/bin/env bash
# Proves the runtime needs no torch: train a tiny model (learned detector included) with the
# full install (.venv), then range scenes from a fresh venv holding `pip install .` only
# (numpy, opencv, onnxruntime). Then the declared floors: a venv on the oldest Python that
# requires-python allows (3.10) with the oldest numpy, OpenCV and onnxruntime pyproject.toml
# declares (constraints-floors.txt) ranges the same frames within the tolerances below, and the
# README's full install resolves on that Python and the newer ones this machine has (pip
# --dry-run: torch from PyPI is a CUDA build of several GB there, too much to download in CI).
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
    --proposer-scenes 900 --proposer-epochs 6 --patch-steps 200 --max-roll 20 --fixed-roll > "$tmp/train.log" 2>&1 \
    || { tail -20 "$tmp/train.log" >&2; exit 1; }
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
from markerdepth.runtime.ranger import Ranger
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

# ---- floors, on Python 3.10 ----
if [ -z "${FLOORS_PYTHON:-}" ]; then  # the first Python 3.10 that runs (a pyenv shim may not)
    for c in python3.10 /root/.pyenv/versions/3.10*/bin/python /usr/local/bin/python3.10 /usr/bin/python3.10; do
        if "$c" -c "import sys; sys.exit(sys.version_info[:2] != (3, 10))" 2>/dev/null; then FLOORS_PYTHON=$c; break; fi
    done
fi
if [ -z "${FLOORS_PYTHON:-}" ] || ! "$FLOORS_PYTHON" -c "import sys; sys.exit(sys.version_info[:2] != (3, 10))" 2>/dev/null; then
    echo "check_runtime_install: no Python 3.10 found (set FLOORS_PYTHON): the floors were not checked" >&2; exit 1
fi
"$FLOORS_PYTHON" -m venv "$tmp/floors"
"$tmp/floors/bin/pip" install -q -c constraints-floors.txt . 2>&1 | grep -v "^WARNING: Location" || true
"$tmp/floors/bin/python" - <<'PY'
import sys
from importlib.metadata import version
want = dict(l.split("==") for l in open("constraints-floors.txt").read().split("\n") if l and not l.startswith("#"))
got = {k: version(k) for k in want}
print(f"floors: Python {sys.version.split()[0]}, {got}")
sys.exit(0 if got == want else 1)
PY
"$tmp/floors/bin/markerdepth" infer --model "$tmp/run/marker.onnx" --hfov 62 --out "$tmp/results_floors.jsonl" \
    "$tmp"/scenes/scene_*.jpg > "$tmp/floors.log" 2>&1 || { cat "$tmp/floors.log" >&2; exit 1; }
# Tolerances against the newest versions (the full install): OpenCV 4.8's and 5.x's
# warpPerspective / resize round their fixed-point bilinear weights differently (up to 3 grey
# levels on a pixel), so the photometric refiner lands a few hundredths of a pixel apart; the
# range follows the corners (about 1e-4 relative), and range_sigma_m, from corner
# perturbations and the fitted residual, moves by about 1 %.
"$tmp/floors/bin/python" - "$tmp/results_floors.jsonl" "$tmp/results_full.jsonl" <<'PY'
import json, sys
TOL = {"corners_px": 0.15, "range_m": 5e-4, "range_sigma_m": 0.03}
old = {r["image"]: r for r in map(json.loads, open(sys.argv[1]))}
new = {r["image"]: r for r in map(json.loads, open(sys.argv[2]))}
worst = {k: 0.0 for k in TOL}
for name, f in new.items():
    o = old[name]
    if o["found"] != f["found"]:
        print(f"floors: {name} found {o['found']} at the floors, {f['found']} with the newest"); sys.exit(1)
    if not f["found"]:
        continue
    worst["corners_px"] = max(worst["corners_px"], max(abs(a - b) for p, q in zip(o["corners_px"], f["corners_px"]) for a, b in zip(p, q)))
    for k in ("range_m", "range_sigma_m"):
        worst[k] = max(worst[k], abs(o[k] - f[k]) / f[k])
print(f"floors: {sum(r['found'] for r in new.values())}/{len(new)} found as with the newest; largest differences "
      + ", ".join(f"{k} {v:.2g} (tolerance {TOL[k]})" for k, v in worst.items()))
sys.exit(0 if all(worst[k] <= TOL[k] for k in TOL) else 1)
PY
# the README's install command resolves on Python 3.10 too (metadata only)
dry=$("$tmp/floors/bin/pip" install --dry-run --ignore-installed -c constraints.txt ".[train,test]" 2>&1) || true
grep -q "^Would install" <<<"$dry" || { grep -v "^WARNING: Location" <<<"$dry" | tail -5 >&2
    echo "check_runtime_install: the README install does not resolve on Python 3.10" >&2; exit 1; }
echo "floors: the README install (.[train,test] with constraints.txt) resolves on Python 3.10"
# ... and on the newer Pythons requires-python allows, where this machine has them
for c in /root/.pyenv/versions/3.1[2-9]*/bin/python python3.12 python3.13; do
    "$c" -c "import sys" 2>/dev/null || continue
    v=$("$c" -c "import sys; print('%d.%d' % sys.version_info[:2])")
    "$c" -m venv "$tmp/dry$v" || continue
    dry=$("$tmp/dry$v/bin/pip" install --dry-run --ignore-installed -c constraints.txt ".[train,test]" 2>&1) || true
    grep -q "^Would install" <<<"$dry" || { echo "check_runtime_install: the README install does not resolve on Python $v" >&2; exit 1; }
    echo "floors: the README install resolves on Python $v"
done
echo "check_runtime_install: ok"
