"""Run a model file in onnxruntime-node / onnxruntime-web (wasm) through ``tests/node/run_model.js``
on feeds recorded from Python, for the cross-runtime test and benchmark.

The JS packages are installed on first use into ``tests/node/node_modules`` (``npm ci`` from the
committed lock file, ``--ignore-scripts``: the CPU binding ships inside the package)."""
from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np

NODE_DIR = Path(__file__).resolve().parent / "node"


class Unavailable(RuntimeError):
    """node / npm missing, or the install failed: the reason, for a skip message."""


def ensure_installed(package: str = "onnxruntime-node") -> Path:
    """``tests/node`` with ``package`` installed (installed now if missing)."""
    if shutil.which("node") is None or shutil.which("npm") is None:
        raise Unavailable("node and npm are not on PATH")
    if not (NODE_DIR / "node_modules" / package / "package.json").is_file():
        r = subprocess.run(["npm", "ci", "--ignore-scripts", "--no-audit", "--no-fund"], cwd=NODE_DIR,
                           capture_output=True, text=True, timeout=600)
        if r.returncode != 0 or not (NODE_DIR / "node_modules" / package).is_dir():
            raise Unavailable(f"npm ci in {NODE_DIR} failed: {(r.stderr or r.stdout).strip()[-300:]}")
    return NODE_DIR


class Recorder:
    """Stands in for an ``onnxruntime.InferenceSession``, recording every ``run``'s feeds."""

    def __init__(self, session):
        self._session = session
        self.calls: list[tuple[list[str], dict[str, np.ndarray]]] = []

    def run(self, names, feed):
        self.calls.append((list(names), {k: np.array(v) for k, v in feed.items()}))
        return self._session.run(names, feed)

    def __getattr__(self, name):
        return getattr(self._session, name)


def run_js(model: Path, calls, work: Path, backend: str = "node") -> dict:
    """Run ``calls`` ([(output names, feeds)]) on ``model`` in the JS ``backend``. Returns
    ``{"inputs": [...], "metadata": {...}, "runs": [{name: array}, ...], "ms": [...]}`` (the
    metadata as the script read it from the file's bytes, without an ONNX library)."""
    ensure_installed("onnxruntime-node" if backend == "node" else "onnxruntime-web")
    work.mkdir(parents=True, exist_ok=True)
    runs = []
    for i, (names, feed) in enumerate(calls):
        entry = {}
        for k, v in feed.items():
            a = np.ascontiguousarray(v)
            dtype = {np.dtype(np.float32): "float32", np.dtype(np.int64): "int64"}[a.dtype]
            f = work / f"feed{i}_{k}.bin"
            a.astype(a.dtype.newbyteorder("<")).tofile(f)
            entry[k] = {"dtype": dtype, "shape": list(a.shape), "file": str(f)}
        runs.append({"feeds": entry, "outputs": names})
    manifest = work / "manifest.json"
    manifest.write_text(json.dumps({"model": str(model), "runs": runs}))
    out = work / f"out_{backend}"
    r = subprocess.run(["node", str(NODE_DIR / "run_model.js"), backend, str(manifest), str(out)], cwd=NODE_DIR,
                       capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        raise RuntimeError(f"run_model.js ({backend}) failed: {r.stderr.strip()[-2000:]}")
    res = json.loads((out / "result.json").read_text())
    arrays = []
    for entry in res["runs"]:
        got = {}
        for name, o in entry.items():
            if name == "ms":
                continue
            dt = {"float32": np.float32, "int64": np.int64}[o["dtype"]]
            got[name] = np.fromfile(o["file"], dtype=np.dtype(dt).newbyteorder("<")).reshape(o["shape"])
        arrays.append(got)
    return {"inputs": res["inputs"], "metadata": res["metadata"], "runs": arrays, "ms": [e["ms"] for e in res["runs"]]}


def compare(calls, py_outputs, js_runs) -> list[tuple[str, int, float, float]]:
    """Per call and output: ``(name, call index, max abs difference, output scale)``, where
    the scale is the output's largest absolute value (at least 1e-6). Shapes must agree."""
    rows = []
    for i, ((names, _), ref, got) in enumerate(zip(calls, py_outputs, js_runs)):
        for name, a in zip(names, ref):
            b = got[name]
            if tuple(a.shape) != tuple(b.shape):
                raise AssertionError(f"call {i} output {name}: Python shape {a.shape}, JS shape {b.shape}")
            diff = float(np.abs(a.astype(np.float64) - b).max()) if a.size else 0.0
            scale = max(float(np.abs(a).max()) if a.size else 0.0, 1e-6)
            rows.append((name, i, diff, scale))
    return rows
