"""The training / runtime contract (``markerdepth.contract``): defined once, used by both sides."""
import re
from pathlib import Path

import numpy as np
import pytest

from markerdepth import contract
from markerdepth.contract import NetworkGeometry

ROOT = Path(__file__).resolve().parents[1]
NAMES = ("STRIDE", "SIZE_NORM", "N_OUT", "WORK_PIXELS", "PATCH", "PATCH_INNER", "PATCH_OUT", "SCHEMA_VERSION",
         "METADATA_KEY", "FORMAT", "PROPOSAL_OUTPUT", "PATCH_OUTPUT", "PART_INPUT", "PARTS", "PART_INPUTS",
         "IDLE_INPUTS", "PRECISIONS", "OPSETS", "DETECTOR_KINDS")


def test_every_contract_constant_is_defined_once():
    """No module of the package (networks, training, export, runtime) assigns a contract
    constant of its own: each is ``markerdepth.contract``'s, imported."""
    pattern = re.compile(rf"^\s*({'|'.join(NAMES)})\s*(:[^=]+)?=[^=]", re.M)
    found = {}
    for folder in ("src", "models", "training", "export", "data_gen"):
        for path in (ROOT / folder).rglob("*.py"):
            for m in pattern.finditer(path.read_text(encoding="utf-8")):
                found.setdefault(m.group(1), []).append(str(path.relative_to(ROOT)))
    assert set(found) == set(NAMES)
    assert {k: v for k, v in found.items() if v != ["src/markerdepth/contract.py"]} == {}


# src/markerdepth's layers, lowest first: a module may import its own layer and those below.
LAYERS = {"": 0, "formats": 1, "geometry": 2, "detect": 3, "runtime": 4, "analysis": 5, "apps": 6, "cli": 7}
TRAINING_SIDE = ("models", "training", "data_gen", "export")  # torch side: imported lazily by the tools


def _layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) >= 2 and parts[1] in LAYERS else ""


def _imports(path: Path, module: str):
    import ast

    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            targets = [name] if node.module else [f"{name}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        else:
            continue
        yield from (t for t in targets if t.startswith("markerdepth."))


def test_the_layers_import_downwards_only():
    """``formats`` < ``geometry`` < ``detect`` < ``runtime`` < ``analysis`` < ``apps`` < ``cli``,
    the shared top-level modules under all: no module imports a layer above its own."""
    src = ROOT / "src"
    upward = []
    for path in (src / "markerdepth").rglob("*.py"):
        module = ".".join(path.relative_to(src).with_suffix("").parts).removesuffix(".__init__")
        if module in ("markerdepth", "markerdepth.__main__"):
            continue  # the package's entry points: the lazy Ranger, the command line
        own = LAYERS[_layer(module)]
        for target in _imports(path, module):
            if target.split(".")[1] in TRAINING_SIDE:
                continue
            if LAYERS[_layer(target)] > own:
                upward.append(f"{module} imports {target}")
    assert upward == []
    assert {p.name for p in (src / "markerdepth").iterdir() if p.is_dir() and p.name != "__pycache__"} == \
        set(LAYERS) - {""} | {"assets"}


def test_the_contract_imports_no_torch():
    import subprocess
    import sys

    code = "import sys, markerdepth.contract, markerdepth.runtime.model_file; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_the_networks_compute_the_contract():
    """The proposer's output cells and channels, the patch network's input and output, are the
    contract's (a changed architecture would show here, not in a file that disagrees)."""
    import torch

    from markerdepth.models.proposer import MarkerProposer, PatchRefiner

    with torch.no_grad():
        out = MarkerProposer().eval()(torch.zeros(1, 12 * contract.STRIDE, 20 * contract.STRIDE, 3))
        delta = PatchRefiner().eval()(torch.zeros(2, contract.PATCH, contract.PATCH, 3))
    assert tuple(out.shape) == (1, contract.N_OUT, 12, 20)
    assert tuple(delta.shape) == (2, contract.PATCH_OUT)


def test_network_geometry_round_trip_and_strictness():
    g = NetworkGeometry(stride=16, size_norm=24.0, work_pixels=640 * 480, patch=96, patch_inner=16)
    assert NetworkGeometry.from_dict(g.to_dict()) == g
    with pytest.raises(ValueError, match=r"x: work_pixels True is not an integer"):
        NetworkGeometry.from_dict({**g.to_dict(), "work_pixels": True}, "x")
    with pytest.raises(ValueError, match="expected an object, got list"):
        NetworkGeometry.from_dict([8, 32.0])


def test_training_photometric_jitter_is_the_reference_formula():
    """The training crops' jitter (computed on one grey channel, then copied) equals the plain
    formula: grey by the crop's channel weights, times gain, plus bias, clipped."""
    from markerdepth.training.detector_nets import _photometric

    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 256, (16, 24, 32, 3), dtype=np.uint8)
    got = _photometric(imgs, np.random.default_rng(7), grey=True)
    r = np.random.default_rng(7)  # the same draws, in the same order
    w = np.tile(np.float64([0.114, 0.587, 0.299]), (16, 1))
    own = r.random(16) < 0.5
    w[own] = r.dirichlet((3.0, 6.0, 4.0), int(own.sum()))
    g, b = r.uniform(0.75, 1.25, (16, 1, 1, 1)), r.uniform(-20, 20, (16, 1, 1, 1))
    ref = np.clip((imgs * w[:, None, None, :]).sum(-1, keepdims=True) * g + b, 0, 255)
    assert got.shape == imgs.shape and got.dtype == np.float32
    np.testing.assert_allclose(got, np.repeat(ref, 3, axis=-1), atol=2e-3)
    colour = _photometric(imgs, np.random.default_rng(7), grey=False)
    r = np.random.default_rng(7)
    g, b = r.uniform(0.75, 1.25, (16, 1, 1, 1)), r.uniform(-20, 20, (16, 1, 1, 1))
    np.testing.assert_allclose(colour, np.clip(imgs * g + b, 0, 255), atol=2e-3)
