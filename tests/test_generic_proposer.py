"""The generic proposer weights that ``train`` starts each marker's proposer from
(``markerdepth.training.generic_proposer``): the shipped file, its checks, and their use."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from markerdepth.errors import TrainingError  # noqa: E402
from markerdepth.models.proposer import MarkerProposer  # noqa: E402
from markerdepth.training import generic_proposer as gp  # noqa: E402


def test_the_shipped_weights_load_verified_and_run():
    model, meta = gp.generic_proposer()
    assert list(meta)[0] == "schema_version" and meta["schema_version"] == gp.WEIGHTS_SCHEMA_VERSION
    assert tuple(meta["widths"]) == MarkerProposer().widths
    assert meta["sha256"] == gp.SHIPPED_SHA256  # the file released with this code
    assert meta["templates"] == gp.N_TEMPLATES and meta["steps"] > 1000
    x = torch.from_numpy(np.random.default_rng(0).uniform(0, 255, (1, 240, 320, 3)).astype(np.float32))
    with torch.no_grad():
        out = model.eval()(x)
    assert out.shape == (1, 12, 30, 40) and torch.isfinite(out).all()
    # trained, not random: its weights are not a fresh network's
    fresh = MarkerProposer().state_dict()
    assert not torch.allclose(model.state_dict()["head.weight"], fresh["head.weight"])


def test_generic_templates_are_repeatable_and_varied():
    a, b = gp.generic_templates(), gp.generic_templates()
    assert len(a) == gp.N_TEMPLATES
    for (ia, wa, ha), (ib, wb, hb) in zip(a, b):
        assert ia.dtype == np.uint8 and ia.ndim == 3 and ia.shape[2] == 3
        assert np.array_equal(ia, ib) and (wa, ha) == (wb, hb)
        assert 0.15 <= wa <= 0.6 and 0.59 <= wa / ha <= 1.66
        assert ia.std() > 5  # textured, as a marker must be
    assert len({ia.tobytes() for ia, _, _ in a}) == gp.N_TEMPLATES


def test_save_and_load_round_trip(tmp_path):
    torch.manual_seed(3)
    m = MarkerProposer()
    path = tmp_path / "g.npz"
    gp.save_generic_weights(m, {"steps": 7}, path)
    state, meta = gp.load_generic_weights(path)
    assert meta["steps"] == 7 and list(meta)[0] == "schema_version"
    for k, v in m.state_dict().items():
        assert torch.equal(state[k], v), k


def _rewrite(src, dst, edit):
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k].copy() for k in z.files}
    edit(arrays)
    np.savez(dst, **arrays)


def test_a_damaged_or_foreign_file_is_refused(tmp_path):
    src = tmp_path / "ok.npz"
    shutil.copy(gp.WEIGHTS, src)

    def flip(arrays):
        arrays["head.weight"].reshape(-1)[3] += 1e-3

    _rewrite(src, tmp_path / "damaged.npz", flip)
    with pytest.raises(TrainingError, match="damaged.npz.*SHA-256"):
        gp.generic_proposer(tmp_path / "damaged.npz")

    def newer(arrays):
        meta = json.loads(arrays["meta"].tobytes())
        arrays["meta"] = np.frombuffer(json.dumps({**meta, "schema_version": 99}).encode(), np.uint8)

    _rewrite(src, tmp_path / "newer.npz", newer)
    with pytest.raises(TrainingError, match="schema_version 99"):
        gp.generic_proposer(tmp_path / "newer.npz")

    def no_widths(arrays):
        meta = json.loads(arrays["meta"].tobytes())
        arrays["meta"] = np.frombuffer(json.dumps({**meta, "widths": None}).encode(), np.uint8)

    _rewrite(src, tmp_path / "nowidths.npz", no_widths)
    with pytest.raises(TrainingError, match="'widths' None"):
        gp.generic_proposer(tmp_path / "nowidths.npz")

    _rewrite(src, tmp_path / "nometa.npz", lambda a: a.pop("meta"))
    with pytest.raises(TrainingError, match="no readable 'meta'"):
        gp.generic_proposer(tmp_path / "nometa.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(TrainingError, match="junk.npz: cannot read"):
        gp.generic_proposer(tmp_path / "junk.npz")
    with pytest.raises(TrainingError, match="missing.npz: cannot read"):
        gp.generic_proposer(tmp_path / "missing.npz")


@pytest.mark.parametrize("damage", ["flip", "truncate", "empty"])
def test_a_file_damaged_on_disk_is_refused_naming_it(tmp_path, damage):
    raw = bytearray(gp.WEIGHTS.read_bytes())
    if damage == "flip":
        raw[len(raw) // 2] ^= 0x10  # inside an array's stored bytes: the zip's CRC or the digest catches it
    elif damage == "truncate":
        raw = raw[: len(raw) // 3]
    else:
        raw = bytearray()
    bad = tmp_path / "bad.npz"
    bad.write_bytes(bytes(raw))
    with pytest.raises(TrainingError, match="bad.npz"):
        gp.generic_proposer(bad)


def test_the_package_file_must_be_the_released_one(tmp_path, monkeypatch):
    other = tmp_path / "other.npz"
    torch.manual_seed(5)
    gp.save_generic_weights(MarkerProposer(), {}, other)  # a well-formed file, but not the one released
    assert gp.load_generic_weights(other)[1]["sha256"] != gp.SHIPPED_SHA256  # read as a named file: fine
    monkeypatch.setattr(gp, "WEIGHTS", other)
    with pytest.raises(TrainingError, match="not the 47c37f66.*--proposer-init scratch"):
        gp.generic_proposer()


def test_training_refuses_a_bad_weights_file_before_any_work(tmp_path, monkeypatch):
    from markerdepth.formats.labels import MarkerSpec
    from markerdepth.training.detector_nets import ProposerOptions
    from markerdepth.training.pipeline import TrainOptions, run_training

    from helpers import default_template

    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"\x00" * 100)
    monkeypatch.setattr(gp, "WEIGHTS", junk)
    with pytest.raises(TrainingError, match="junk.npz: cannot read.*--proposer-init scratch"):
        run_training(TrainOptions(template_bgr=default_template(), marker=MarkerSpec("m", 0.4, 0.3),
                                  out_dir=tmp_path / "run", hfov_deg=62.0,
                                  proposer_options=ProposerOptions(init="generic")))
    assert not (tmp_path / "run").exists()


def test_the_default_epochs_follow_the_start():
    from markerdepth.training.detector_nets import EPOCHS_BY_INIT, ProposerOptions

    assert ProposerOptions().init == "scratch" and ProposerOptions().epochs == EPOCHS_BY_INIT["scratch"] == 16
    assert ProposerOptions(init="generic").epochs == EPOCHS_BY_INIT["generic"] == 11
    assert ProposerOptions(init="scratch", epochs=3).epochs == 3


@pytest.mark.parametrize("argv, init, epochs", [([], "scratch", 16), (["--proposer-init", "generic"], "generic", 11),
                                                (["--proposer-init", "scratch", "--proposer-epochs", "5"], "scratch", 5)])
def test_train_cli_passes_the_start_on(tmp_path, monkeypatch, argv, init, epochs):
    import markerdepth.training.pipeline as pipeline
    from markerdepth.cli import main

    from helpers import DEFAULT_MARKER

    seen = {}

    class Stop(Exception):
        pass

    def fake(opt, progress_factory=None):
        seen["opt"] = opt.proposer_options
        raise Stop

    monkeypatch.setattr(pipeline, "run_training", fake)
    with pytest.raises(Stop):
        main(["train", "--template", str(DEFAULT_MARKER), "--width-m", "0.4", "--height-m", "0.3", "--hfov", "62",
              "--out", str(tmp_path / "run"), *argv])
    assert (seen["opt"].init, seen["opt"].epochs) == (init, epochs)


def _tiny_stack(n=8):
    from markerdepth.training.detector_nets import SceneStack

    rng = np.random.default_rng(1)
    images = rng.integers(0, 256, (n, 128, 160, 3), dtype=np.uint8)
    corners = np.tile(np.float32([[40, 30], [110, 32], [108, 95], [42, 92]]), (n, 1, 1))
    present = np.ones(n, bool)
    return SceneStack(images, corners, present, np.full(n, 60.0, np.float32))


def test_train_proposer_starts_from_the_generic_weights():
    from markerdepth.training.detector_nets import ProposerOptions, train_proposer

    generic = gp.generic_proposer()[0].state_dict()
    opt = ProposerOptions(batch=4, epochs=2, lr=1e-12, init="generic")
    model, hist = train_proposer(_tiny_stack(), opt)
    assert hist["steps"] == 4 and hist["init_sha256"] == gp.SHIPPED_SHA256
    for k, v in model.state_dict().items():
        if k.endswith("weight") and v.dim() > 1:  # conv weights: unchanged by a 1e-12 learning rate
            assert torch.allclose(v, generic[k], atol=1e-6), k
    scratch, shist = train_proposer(_tiny_stack(), ProposerOptions(batch=4, epochs=2, lr=1e-12, init="scratch"))
    assert "init_sha256" not in shist
    assert not torch.allclose(scratch.state_dict()["head.weight"], generic["head.weight"])
    with pytest.raises(ValueError, match="'imagenet'"):
        train_proposer(_tiny_stack(), ProposerOptions(batch=4, epochs=1, init="imagenet"))


def test_a_trained_model_reports_its_start(tiny_learned_model):
    report = json.loads((tiny_learned_model.parent / "report.json").read_text())
    assert report["proposer"]["init"] == "scratch" and "init_sha256" not in report["proposer"]
    assert "from random weights" in (tiny_learned_model.parent / "report.md").read_text()
