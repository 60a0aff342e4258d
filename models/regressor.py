"""The range regressor: differentiable marker geometry + a small MLP correction.

``RangeRegressor(width_m, height_m)`` maps detected corners ``(B, 4, 2)`` px and intrinsics
``(B, 4)`` (fx, fy, cx, cy) to range, depth, view angle, tilt, pan, a 1-sigma range
uncertainty, the marker centre in the camera frame and the marker's rotation.

It starts from the physics: the closed-form planar pose (``models.geometry``) gives an
analytic range; the MLP predicts a correction of log range (zero at initialisation, so an
untrained model *is* the analytic estimate) and the log of the relative uncertainty. It
learns the rest from data: detector noise and bias, foreshortening, the size at which
corners get unreliable.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from markerdepth.contract import RANGE_OUTPUTS as OUTPUT_NAMES  # noqa: F401 (the range model's output names)

from .torch_geometry import area_range, check_corners_intrinsics, edge_lengths, pose_from_corners

N_FEATURES = 12


def geometry_features(corners: torch.Tensor, intrinsics: torch.Tensor, pose: dict,
                      width_m: float, height_m: float) -> torch.Tensor:
    """Scale-free features of the detected quad, ``(B, N_FEATURES)``.

    corners: (B, 4, 2) px; intrinsics: (B, 4); pose: ``pose_from_corners`` output.
    """
    eps = 1e-9
    edges = edge_lengths(corners).clamp_min(eps)  # (B, 4) px
    log_r = torch.log(pose["range"].clamp_min(eps))
    log_r_area = torch.log(area_range(corners, intrinsics, width_m, height_m).clamp_min(eps))
    va = pose["view_angle_deg"] * (math.pi / 180.0)
    f = intrinsics[:, 0:1].clamp_min(eps)
    centre = corners.mean(dim=1)  # (B, 2)
    off = (centre - intrinsics[:, 2:4]) / f  # normalised offset of the centre from the axis
    feats = [
        log_r,
        log_r_area - log_r,
        torch.cos(va),
        torch.sin(va),
        pose["tilt_deg"] * (math.pi / 180.0),
        pose["pan_deg"] * (math.pi / 180.0),
        torch.log(edges.min(dim=1).values),  # detector precision depends on pixel size
        torch.log(edges.max(dim=1).values),
        torch.log(edges[:, 0] / edges[:, 2]),  # foreshortening, top vs bottom
        torch.log(edges[:, 1] / edges[:, 3]),
        off[:, 0] ** 2 + off[:, 1] ** 2,  # lens effects grow off-axis
        torch.log(pose["scale_ratio"].clamp_min(eps)),
    ]
    return torch.stack(feats, dim=1)


class RangeRegressor(nn.Module):
    """Geometry + MLP range regressor (see module docstring). Exportable to ONNX."""

    def __init__(self, width_m: float, height_m: float, hidden: int = 32, sigma0: float = 0.02):
        super().__init__()
        if not (width_m > 0 and height_m > 0):
            raise ValueError(f"width_m and height_m must be positive, got {width_m}, {height_m}")
        self.width_m = float(width_m)
        self.height_m = float(height_m)
        self.register_buffer("feat_mean", torch.zeros(N_FEATURES))
        self.register_buffer("feat_std", torch.ones(N_FEATURES))
        # learned corrections are bounded: at most a factor exp(0.5) on range
        self.max_log_correction = 0.5
        self.mlp = nn.Sequential(
            nn.Linear(N_FEATURES, hidden), nn.SiLU(),
            nn.Linear(hidden, hidden), nn.SiLU(),
            nn.Linear(hidden, 2),
        )
        last = self.mlp[-1]
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        with torch.no_grad():
            last.bias[1] = math.log(sigma0)
        # 0/1 switch: training falls back to the pure analytic range if the correction does
        # not beat it on validation data ("never worse than the physics").
        self.register_buffer("use_correction", torch.ones(()))

    def set_feature_stats(self, feats: torch.Tensor) -> None:
        """Standardise features with the training set's statistics, feats: (N, N_FEATURES)."""
        with torch.no_grad():
            self.feat_mean.copy_(feats.mean(0))
            self.feat_std.copy_(feats.std(0).clamp_min(1e-6))

    def raw(self, corners: torch.Tensor, intrinsics: torch.Tensor):
        """Analytic pose, features and the MLP's two outputs (correction, log relative sigma)."""
        pose = pose_from_corners(corners, intrinsics, self.width_m, self.height_m)
        feats = geometry_features(corners, intrinsics, pose, self.width_m, self.height_m)
        z = (feats - self.feat_mean) / self.feat_std
        out = self.mlp(z)
        corr = self.max_log_correction * torch.tanh(out[:, 0] / self.max_log_correction) * self.use_correction
        log_sigma = out[:, 1].clamp(-7.0, 1.0)
        return pose, feats, corr, log_sigma

    def forward(self, corners: torch.Tensor, intrinsics: torch.Tensor):
        """corners: (B, 4, 2) px; intrinsics: (B, 4). Returns the tuple named by OUTPUT_NAMES:
        range_m (B,), depth_m (B,), view_angle_deg (B,), tilt_deg (B,), pan_deg (B,),
        range_sigma_m (B,), position_m (B, 3), rotation (B, 3, 3)."""
        check_corners_intrinsics(corners, intrinsics)
        pose, _, corr, log_sigma = self.raw(corners, intrinsics)
        return self.outputs(pose, corr, log_sigma)

    @staticmethod
    def outputs(pose: dict, corr: torch.Tensor, log_sigma: torch.Tensor) -> tuple:
        """The OUTPUT_NAMES tuple from ``raw``'s pose, log-range correction and log sigma."""
        rng = pose["range"] * torch.exp(corr)
        scale = rng / pose["range"].clamp_min(1e-9)
        position = pose["t"] * scale[:, None]
        sigma = rng * torch.exp(log_sigma)
        return (rng, position[:, 2], pose["view_angle_deg"], pose["tilt_deg"], pose["pan_deg"], sigma,
                position, pose["R"])

def gaussian_nll_log_range(log_pred: torch.Tensor, log_sigma: torch.Tensor, log_true: torch.Tensor) -> torch.Tensor:
    """Mean Gaussian negative log-likelihood of log range (sigma is relative range error)."""
    return (0.5 * ((log_true - log_pred) * torch.exp(-log_sigma)) ** 2 + log_sigma).mean()
