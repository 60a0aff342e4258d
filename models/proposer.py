"""A small per-marker network that proposes the marker's quadrilateral in a low-resolution
frame: a centre heatmap plus, at every cell, the four corners as offsets (CenterNet / FCOS
style). Trained on the synthetic scenes of one marker; exported to ONNX with the range model.

Layout of the output ``(B, 12, H / 8, W / 8)`` for an input ``(B, H, W, 3)`` (BGR, 0-255,
``H`` and ``W`` multiples of :data:`STRIDE`):

* channel 0: centre heatmap logit (the marker's centre, the image of its diagonals' crossing);
* channels 1-2: the centre minus the cell's centre, in cells;
* channel 3: ``log(size / SIZE_NORM)``, ``size`` the square root of the quad's area (input px);
* channels 4-11: the shape, ``(corner - centre) / size`` for TL, TR, BR, BL (x, y each).

Predicting the shape relative to the size makes the corner error scale-free: the loss
weighs a 10 px marker as much as a 200 px one.

Cell ``(i, j)`` covers input pixels ``8j .. 8j + 7`` and has its centre at
``(8j + 3.5, 8i + 3.5)`` (pixel-centre coordinates, as OpenCV).
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from markerdepth.contract import N_OUT, PATCH, PATCH_INNER, PATCH_OUT, SIZE_NORM, STRIDE  # noqa: F401 (re-exported)


def _cbr(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class MarkerProposer(nn.Module):
    """``(B, H, W, 3)`` float BGR 0-255 -> ``(B, 12, H / 8, W / 8)`` (see the module docstring).

    A 4x4 stride-4 stem, one stride-2 stage and three dilated 3x3 layers (receptive field about
    150 input px): about 85 k parameters, ~2 ms at 320 x 240 on one core with ONNX Runtime.
    ``stride`` and ``size_norm`` are what this network computes (the export records them).
    """

    stride = STRIDE  # the stem's 4 times the stride-2 stage's 2
    size_norm = SIZE_NORM

    def __init__(self, widths: tuple[int, int, int] = (24, 32, 48)):
        super().__init__()
        c0, c1, c2 = (int(w) for w in widths)
        self.widths = (c0, c1, c2)
        self.stem = nn.Sequential(nn.Conv2d(3, c0, 4, 4, bias=False), nn.BatchNorm2d(c0), nn.ReLU(inplace=True))
        self.body = nn.Sequential(_cbr(c0, c1), _cbr(c1, c2, 2), _cbr(c2, c2), _cbr(c2, c2, 1, 2), _cbr(c2, c2, 1, 4))
        self.head = nn.Conv2d(c2, N_OUT, 1)
        with torch.no_grad():  # start with a low centre prior (focal-loss practice)
            self.head.bias.zero_()
            self.head.bias[0] = -4.0

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if image.dim() != 4 or image.shape[-1] != 3:
            raise ValueError(f"image: expected (B, H, W, 3), got {tuple(image.shape)}")
        x = image.permute(0, 3, 1, 2) * (1.0 / 255.0) - 0.5
        return self.head(self.body(self.stem(x)))


def cell_centres(h: int, w: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """``(h, w, 2)`` input-pixel centres (x, y) of the output cells."""
    ys = torch.arange(h, device=device, dtype=dtype) * STRIDE + (STRIDE - 1) / 2
    xs = torch.arange(w, device=device, dtype=dtype) * STRIDE + (STRIDE - 1) / 2
    return torch.stack(torch.meshgrid(xs, ys, indexing="xy"), dim=-1)


def quad_centre(corners: torch.Tensor) -> torch.Tensor:
    """``(B, 4, 2)`` -> ``(B, 2)``: the crossing of the diagonals TL-BR and TR-BL (the image of
    the marker's centre). Falls back to the corner mean where the diagonals are parallel."""
    p, r = corners[:, 0], corners[:, 2] - corners[:, 0]
    q, s = corners[:, 1], corners[:, 3] - corners[:, 1]
    den = r[:, 0] * s[:, 1] - r[:, 1] * s[:, 0]
    ok = den.abs() > 1e-9
    safe = torch.where(ok, den, torch.ones_like(den))
    t = ((q - p)[:, 0] * s[:, 1] - (q - p)[:, 1] * s[:, 0]) / safe
    cross = p + t[:, None] * r
    return torch.where(ok[:, None], cross, corners.mean(1))


def make_targets(corners: torch.Tensor, present: torch.Tensor, h: int, w: int):
    """Training targets for :class:`MarkerProposer`.

    corners: ``(B, 4, 2)`` input px (ignored where ``present`` is False); present: ``(B,)`` bool.
    Returns ``heat (B, h, w)`` in [0, 1] (exactly 1 at the cell holding the centre), the
    regression target ``(B, 11, h, w)`` (channels 1-11 of the output) and its weight
    ``(B, h, w)`` (the heat where it exceeds 0.2).
    """
    if corners.dim() != 3 or corners.shape[1:] != (4, 2):
        raise ValueError(f"corners: expected (B, 4, 2), got {tuple(corners.shape)}")
    if present.shape != corners.shape[:1]:
        raise ValueError(f"present: expected ({corners.shape[0]},), got {tuple(present.shape)}")
    B = corners.shape[0]
    c = torch.nan_to_num(corners.to(torch.float32))
    grid = cell_centres(h, w, corners.device)  # (h, w, 2)
    centre = quad_centre(c)  # (B, 2)
    x, y = c[..., 0], c[..., 1]
    area = 0.5 * (x * y.roll(-1, 1) - y * x.roll(-1, 1)).sum(1).abs()
    size = area.clamp_min(1.0).sqrt()  # (B,)
    sigma = torch.clamp(0.12 * size, min=0.7 * STRIDE)  # px
    d2 = ((grid[None] - centre[:, None, None]) ** 2).sum(-1)  # (B, h, w)
    heat = torch.exp(-d2 / (2 * sigma[:, None, None] ** 2))
    idx = torch.clamp(torch.floor(centre / STRIDE).long(), min=0)
    ix, iy = idx[:, 0].clamp(max=w - 1), idx[:, 1].clamp(max=h - 1)
    heat[torch.arange(B), iy, ix] = 1.0
    heat = heat * present[:, None, None].to(heat.dtype)
    off = (centre[:, None, None, :] - grid[None]) / STRIDE  # (B, h, w, 2)
    log_size = torch.log(size / SIZE_NORM)[:, None, None, None].expand(B, h, w, 1)
    shape = ((c - centre[:, None]) / size[:, None, None]).reshape(B, 1, 1, 8).expand(B, h, w, 8)
    target = torch.cat([off, log_size, shape], dim=-1).permute(0, 3, 1, 2)
    weight = torch.where(heat > 0.2, heat, torch.zeros_like(heat))
    return heat, target, weight


def proposer_loss(out: torch.Tensor, heat: torch.Tensor, off: torch.Tensor, weight: torch.Tensor,
                  reg_weight: float = 1.0) -> tuple[torch.Tensor, dict]:
    """CenterNet focal loss on the heatmap plus a heat-weighted smooth-L1 on the regression.

    out: ``(B, 12, h, w)``; heat, weight: ``(B, h, w)``; off: ``(B, 11, h, w)`` (``make_targets``).
    """
    if out.shape[1] != N_OUT or out.shape[2:] != heat.shape[1:]:
        raise ValueError(f"out {tuple(out.shape)} does not match heat {tuple(heat.shape)}")
    logit = out[:, 0]
    p = torch.sigmoid(logit).clamp(1e-4, 1 - 1e-4)
    pos = heat >= 1.0
    n_pos = pos.sum().clamp(min=1).to(out.dtype)
    pos_loss = -(((1 - p) ** 2) * torch.log(p))[pos].sum()
    neg_loss = -(((1 - heat) ** 4) * (p ** 2) * torch.log(1 - p))[~pos].sum()
    focal = (pos_loss + neg_loss) / n_pos
    d = F.smooth_l1_loss(out[:, 1:], off, beta=0.02, reduction="none")
    reg = 0.5 * d[:, 0:2].sum(1) + d[:, 2] + 4.0 * d[:, 3:].sum(1)
    reg = (reg * weight).sum() / weight.sum().clamp(min=1e-6)
    return focal + reg_weight * reg, {"focal": float(focal.detach()), "reg": float(reg.detach())}


# ----------------------------------------------------------------- stage 2: the patch network


class PatchRefiner(nn.Module):
    """``(N, PATCH, PATCH, 3)`` float BGR 0-255 canonical patches -> ``(N, 8)`` corner corrections.

    A patch is the frame warped by the homography that maps the current corner estimate to the
    square ``[PATCH_INNER, PATCH - PATCH_INNER]^2``; the output is where the true corners lie in the patch minus
    those square corners (TL, TR, BR, BL; x, y), in patch pixels. Iterating it shrinks a coarse
    proposal's corner error to a few percent of the marker's size. About 0.2 ms per patch.
    ``patch`` and ``patch_inner`` are the patches it is trained on (the export records them).
    """

    patch = PATCH
    patch_inner = PATCH_INNER

    def __init__(self, widths: tuple[int, int, int, int] = (16, 32, 64, 64)):
        super().__init__()
        c0, c1, c2, c3 = (int(w) for w in widths)
        self.widths = (c0, c1, c2, c3)
        self.features = nn.Sequential(_cbr(3, c0, 2), _cbr(c0, c1, 2), _cbr(c1, c1), _cbr(c1, c2, 2),
                                      _cbr(c2, c3, 2))
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(c3 * (PATCH // 16) ** 2, 128), nn.ReLU(inplace=True),
                                nn.Linear(128, PATCH_OUT))
        with torch.no_grad():
            self.fc[-1].weight.mul_(0.1)
            self.fc[-1].bias.zero_()

    def forward(self, patch: torch.Tensor) -> torch.Tensor:
        if patch.dim() != 4 or tuple(patch.shape[1:]) != (PATCH, PATCH, 3):
            raise ValueError(f"patch: expected (N, {PATCH}, {PATCH}, 3), got {tuple(patch.shape)}")
        x = patch.permute(0, 3, 1, 2) * (1.0 / 255.0) - 0.5
        return self.fc(self.features(x))
