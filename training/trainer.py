"""Fitting the range regressor: Gaussian NLL on log range, early stopping on validation
data, and a final check that the learned correction beats the analytic range it starts from."""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
import torch

from markerdepth.analysis.metrics import rel_error_summary
from markerdepth.geometry.uncertainty import (N_PERTURBED, perturbed_corners, propagated_variance,
                                              sigma_coverage as _coverage)
from markerdepth.models.regressor import RangeRegressor, gaussian_nll_log_range


@dataclass
class FitConfig:
    epochs: int = 300
    batch_size: int = 256
    lr: float = 3e-3
    weight_decay: float = 1e-4
    patience: int = 60
    seed: int = 0


def rel_errors(pred: np.ndarray, true: np.ndarray) -> dict:
    """Relative-error summary of range predictions (N,) against truth (N,) metres: the training
    report's keys of ``markerdepth.analysis.metrics.rel_error_summary``."""
    s = rel_error_summary(pred, true)
    return {"n": s["n"], "median_rel_err": s["median_rel_err"], "p90_rel_err": s["p90_rel_err"],
            "max_rel_err": s["max_rel_err"], "mae_m": s["mae"]}


def _tensors(corners, intr, rng):
    return (torch.as_tensor(corners, dtype=torch.float32), torch.as_tensor(intr, dtype=torch.float32),
            torch.log(torch.as_tensor(rng, dtype=torch.float32)))


@torch.no_grad()
def predict(model: RangeRegressor, corners, intr, corner_cov=None) -> dict:
    """Range, sigma and analytic range of (N, 4, 2) corners, as NumPy arrays. With the corners'
    covariance ``corner_cov (N, 8, 8)`` px^2 the sigma also holds the corners' share, as the
    runtime computes it (``markerdepth.geometry.uncertainty``)."""
    model.eval()
    c, k, _ = _tensors(corners, intr, np.ones(len(corners)))
    pose, _, corr, log_sigma = model.raw(c, k)  # one geometry pass for both answers
    out = model.outputs(pose, corr, log_sigma)
    res = {"range_m": out[0].numpy().astype(np.float64), "range_sigma_m": out[5].numpy().astype(np.float64),
           "analytic_range_m": pose["range"].numpy().astype(np.float64)}
    if corner_cov is not None:
        res["range_sigma_m"] = np.hypot(res["range_sigma_m"], corner_range_sigma(model, corners, intr, corner_cov))
    return res


@torch.no_grad()
def corner_range_sigma(model: RangeRegressor, corners, intr, corner_cov) -> np.ndarray:
    """The corners' share ``(N,)`` m of the range's sigma: ``corner_cov (N, 8, 8)`` px^2
    propagated through the model (``markerdepth.geometry.uncertainty``, as the runtime does)."""
    n = len(corners)
    if n == 0:
        return np.zeros(0)
    model.eval()
    pc = perturbed_corners(np.asarray(corners, np.float64)).reshape(n * N_PERTURBED, 4, 2)
    pk = np.repeat(np.asarray(intr, np.float64), N_PERTURBED, axis=0)
    c, k, _ = _tensors(pc, pk, np.ones(n * 9))
    pose, _, corr, log_sigma = model.raw(c, k)
    rng = model.outputs(pose, corr, log_sigma)[0].numpy().astype(np.float64).reshape(n, N_PERTURBED)
    return np.sqrt(propagated_variance(rng, corner_cov))


def fit(model: RangeRegressor, train, val, cfg: FitConfig = FitConfig(), sample_weight=None, progress=None) -> dict:
    """Train ``model`` in place on ``train`` (DetectionSet-like: corners, intrinsics, range_m),
    early-stopping on ``val``. ``progress(epoch, train_loss, val_loss)`` is called each epoch."""
    torch.manual_seed(cfg.seed)
    c, k, y = _tensors(train.corners, train.intrinsics, train.range_m)
    vc, vk, vy = _tensors(val.corners, val.intrinsics, val.range_m)
    w = torch.ones(len(y)) if sample_weight is None else torch.as_tensor(sample_weight, dtype=torch.float32)
    with torch.no_grad():
        pose = model.raw(c, k)[0]
        from markerdepth.models.regressor import geometry_features

        model.set_feature_stats(geometry_features(c, k, pose, model.width_m, model.height_m))
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs)
    gen = torch.Generator().manual_seed(cfg.seed)
    best, best_loss, since = copy.deepcopy(model.state_dict()), math.inf, 0
    history = []
    for epoch in range(cfg.epochs):
        model.train()
        perm = torch.randperm(len(y), generator=gen)
        tot = 0.0
        for i in range(0, len(y), cfg.batch_size):
            idx = perm[i:i + cfg.batch_size]
            pose, _, corr, log_sigma = model.raw(c[idx], k[idx])
            log_pred = torch.log(pose["range"].clamp_min(1e-9)) + corr
            nll = 0.5 * ((y[idx] - log_pred) * torch.exp(-log_sigma)) ** 2 + log_sigma
            loss = (nll * w[idx]).sum() / w[idx].sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
            tot += loss.item() * len(idx)
        sched.step()
        vloss = _val_loss(model, vc, vk, vy)
        history.append((epoch, tot / len(y), vloss))
        if progress:
            progress(epoch, tot / len(y), vloss)
        if vloss < best_loss - 1e-5:
            best_loss, best, since = vloss, copy.deepcopy(model.state_dict()), 0
        else:
            since += 1
            if since > cfg.patience:
                break
    model.load_state_dict(best)
    return {"epochs": len(history), "best_val_nll": best_loss, "history": history}


@torch.no_grad()
def _val_loss(model, vc, vk, vy) -> float:
    model.eval()
    pose, _, corr, log_sigma = model.raw(vc, vk)
    log_pred = torch.log(pose["range"].clamp_min(1e-9)) + corr
    return float(gaussian_nll_log_range(log_pred, log_sigma, vy))


def keep_correction_if_better(model: RangeRegressor, val) -> dict:
    """Disable the learned correction when it does not beat the analytic range on ``val``
    (median and 90th percentile relative error). Returns both summaries and the decision."""
    pred = predict(model, val.corners, val.intrinsics)
    learned = rel_errors(pred["range_m"], val.range_m)
    analytic = rel_errors(pred["analytic_range_m"], val.range_m)
    keep = learned["n"] > 0 and (learned["median_rel_err"] <= analytic["median_rel_err"] * 1.001
                                 and learned["p90_rel_err"] <= analytic["p90_rel_err"] * 1.02)
    if not keep:
        model.use_correction.fill_(0.0)
    return {"learned": learned, "analytic": analytic, "correction_kept": bool(keep)}


def sigma_coverage(model: RangeRegressor, val) -> dict:
    """Share of validation estimates within 1, 2 and 3 sigma of the truth (ideal 0.683, 0.954,
    0.997; ``markerdepth.geometry.uncertainty.sigma_coverage``), the corners' share of the sigma included
    where ``val`` has their covariance."""
    pred = predict(model, val.corners, val.intrinsics, getattr(val, "corner_cov", None))
    return _coverage(pred["range_m"], val.range_m, pred["range_sigma_m"])


@torch.no_grad()
def calibrate_sigma(model: RangeRegressor, val) -> float:
    """Rescale the predicted sigmas so that 68.3 % of validation errors fall within 1 sigma.

    Gaussian NLL on heavy-tailed detector errors (a few bad corner sets) inflates every sigma;
    one scale factor, folded into the sigma head's bias, restores the 1-sigma meaning. Where
    ``val`` has the corners' covariance, their share of the sigma (added in quadrature at run
    time) is part of the sigma the factor is chosen for. The model's log sigma is clamped at -7
    (``RangeRegressor.raw``), so where the factor would take it lower the coverage ends up above
    68.3 %. Returns the factor applied.
    """
    model.eval()
    c, k, y = _tensors(val.corners, val.intrinsics, val.range_m)
    pose, _, corr, log_sigma = model.raw(c, k)
    log_pred = (torch.log(pose["range"].clamp_min(1e-9)) + corr).numpy().astype(np.float64)
    e = np.abs(y.numpy().astype(np.float64) - log_pred)
    sm = torch.exp(log_sigma).numpy().astype(np.float64)
    if e.size < 10:
        return 1.0
    cov = getattr(val, "corner_cov", None)
    g = np.zeros_like(e) if cov is None else (corner_range_sigma(model, val.corners, val.intrinsics, cov)
                                              / np.exp(log_pred))
    # log-range errors against sqrt((s sm)^2 + g^2): the 68.3 % quantile falls as s grows; bisect on log s
    lo, hi = math.log(1e-3), math.log(1e3)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        q = float(np.quantile(e / np.sqrt((math.exp(mid) * sm) ** 2 + g ** 2 + 1e-30), 0.6827))
        lo, hi = (mid, hi) if q > 1.0 else (lo, mid)
    factor = math.exp(0.5 * (lo + hi))
    model.mlp[-1].bias[1] += math.log(factor)
    return factor
