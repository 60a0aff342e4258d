"""The learned detector's networks: targets, decoding, patches, loss, ONNX agreement."""
import numpy as np
import pytest
import torch

from markerdepth.detect.proposals import (apply_patch_correction, decode_proposals, extract_patches, patch_square,
                                          to_frame_px, working_size)
from markerdepth.errors import InputError
from markerdepth.models.proposer import (N_OUT, SIZE_NORM, STRIDE, MarkerProposer, PatchRefiner, make_targets,
                                         proposer_loss, quad_centre)


def _quad(cx=100.0, cy=80.0, w=60.0, h=40.0):
    return np.array([[cx - w / 2, cy - h / 2], [cx + w / 2, cy - h / 2 + 4], [cx + w / 2 - 3, cy + h / 2],
                     [cx - w / 2, cy + h / 2]], np.float32)


def test_targets_decode_back_to_the_corners():
    """A network output equal to the targets decodes to the true corners (round trip)."""
    q = _quad()
    heat, reg, weight = make_targets(torch.from_numpy(q)[None], torch.tensor([True]), 20, 25)
    assert heat.shape == (1, 20, 25) and reg.shape == (1, 11, 20, 25) and weight.shape == (1, 20, 25)
    assert float(heat.max()) == 1.0
    out = torch.cat([heat[:, None], reg], dim=1)[0].numpy()
    props = decode_proposals(out, STRIDE, SIZE_NORM, min_score=0.5, max_candidates=3)
    assert len(props) == 1
    score, corners = props[0]
    assert score == pytest.approx(1.0)
    np.testing.assert_allclose(corners, q, atol=1e-3)
    centre = quad_centre(torch.from_numpy(q)[None].double())[0].numpy()
    iy, ix = np.unravel_index(np.argmax(out[0]), out[0].shape)
    assert (ix, iy) == (int(centre[0] // STRIDE), int(centre[1] // STRIDE))


def test_absent_scene_has_no_target():
    heat, _, weight = make_targets(torch.zeros(1, 4, 2), torch.tensor([False]), 10, 10)
    assert float(heat.sum()) == 0.0 and float(weight.sum()) == 0.0


def test_two_peaks_are_two_candidates_best_first():
    out = np.zeros((N_OUT, 12, 16), np.float32)
    out[0, 3, 4], out[0, 8, 12] = 0.6, 0.9
    props = decode_proposals(out, STRIDE, SIZE_NORM, min_score=0.3)
    assert [round(s, 2) for s, _ in props] == [0.9, 0.6]
    assert decode_proposals(out, STRIDE, SIZE_NORM, min_score=0.95) == []


def test_bad_shapes_are_refused():
    with pytest.raises(InputError, match="expected"):
        decode_proposals(np.zeros((9, 4, 4)), STRIDE, SIZE_NORM)
    with pytest.raises(ValueError, match="corners"):
        make_targets(torch.zeros(2, 3, 2), torch.ones(2, dtype=torch.bool), 4, 4)
    with pytest.raises(ValueError, match="image"):
        MarkerProposer()(torch.zeros(1, 3, 64, 64))
    with pytest.raises(ValueError, match="patch"):
        PatchRefiner()(torch.zeros(1, 32, 32, 3))
    with pytest.raises(InputError, match="too small"):
        working_size(20, 200)


@pytest.mark.parametrize("size,expect", [((640, 480), (320, 240)), ((1280, 720), (368, 208)),
                                         ((480, 640), (240, 320)), ((160, 120), (320, 240))])
def test_working_size_keeps_aspect_and_stride(size, expect):
    w, h, sx, sy = working_size(*size)
    assert (w, h) == expect and w % 8 == 0 and h % 8 == 0
    # pixel-centre mapping back to the frame is exact for the frame's corners
    np.testing.assert_allclose(to_frame_px(np.array([[-0.5, -0.5], [w - 0.5, h - 0.5]]), sx, sy),
                               [[-0.5, -0.5], [size[0] - 0.5, size[1] - 0.5]], atol=1e-9)


def test_patch_round_trip():
    """A zero correction keeps the corners; the true corners' patch position is what the
    correction must be to land on them."""
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (240, 320, 3), np.uint8)
    q = _quad()[None].astype(np.float64)
    patches, Hs = extract_patches(img, q)
    assert patches.shape == (1, 64, 64, 3) and patches.dtype == np.float32
    np.testing.assert_allclose(apply_patch_correction(Hs, np.zeros((1, 8))), q, atol=1e-6)
    truth = q + rng.normal(0, 2, q.shape)
    Hinv = np.linalg.inv(Hs[0])
    t = np.concatenate([truth[0], np.ones((4, 1))], 1) @ Hinv.T
    delta = (t[:, :2] / t[:, 2:3] - patch_square()).reshape(1, 8)
    np.testing.assert_allclose(apply_patch_correction(Hs, delta), truth, atol=1e-6)


def test_loss_is_finite_and_trains():
    torch.manual_seed(0)
    net = MarkerProposer()
    img = torch.rand(2, 64, 96, 3) * 255
    q = torch.from_numpy(np.stack([_quad(40, 30, 30, 20), _quad(50, 30, 40, 30)]))
    heat, reg, wgt = make_targets(q, torch.tensor([True, False]), 8, 12)
    opt = torch.optim.Adam(net.parameters(), 1e-2)
    losses = []
    for _ in range(15):
        loss, parts = proposer_loss(net(img), heat, reg, wgt)
        opt.zero_grad()
        loss.backward()
        assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)
        opt.step()
        losses.append(float(loss.detach()))
    assert np.isfinite(losses).all() and losses[-1] < 0.5 * losses[0]
