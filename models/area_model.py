"""Area-only variant of the learned range model, for captured area tables (torch).

The thesis' tables give only ``(area_px, distance)`` pairs, so the learned model's tilt and
detector inputs are absent; what is left is the area-to-range law. The model starts from the
pinhole physics of a fronto-parallel marker, ``log d = log k - 0.5 log A``, and learns a small,
L2-regularised correction towards what the captured areas really do:

    d(A) = exp(log k + (beta - 0.5) (log A - m)) + c * d_med

* ``log k``: the camera/marker scale (free; started at its physics least-squares value);
* ``beta``: exponent correction (biased box areas, cropping, lens effects), penalised to 0;
* ``c``: additive distance offset in units of the table's median distance ``d_med``
  (distance measured from a point other than the optical centre), penalised to 0.

``m`` is the mean training ``log A`` (centring). The loss is the mean squared *relative*
residual ``(d_hat - d) / d`` (the error the thesis reports), summed over the rows, plus
``lam * (beta^2 + c^2)`` (a Gaussian prior: more rows, weaker pull towards the physics);
LBFGS in float64 from the physics start. With ``lam -> inf`` it is the physics law, with
``lam = 0`` a power fit ``a A^b + c`` weighted by ``1/d``; the default ``lam = 0.03`` is a
prior of roughly ``|beta|, |c| <~ 0.5`` at 10 % residual noise.

Torch is imported here only; the runtime never imports this module.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

DEFAULT_LAM = 0.03


class AreaRangeModel(nn.Module):
    """``forward(log_area: (N,)) -> distance: (N,)`` in the training table's unit."""

    def __init__(self, log_k: float, log_area_mean: float, d_med: float):
        super().__init__()
        self.log_k = nn.Parameter(torch.tensor(float(log_k), dtype=torch.float64))
        self.beta = nn.Parameter(torch.zeros((), dtype=torch.float64))
        self.c = nn.Parameter(torch.zeros((), dtype=torch.float64))
        self.register_buffer("m", torch.tensor(float(log_area_mean), dtype=torch.float64))
        self.register_buffer("d_med", torch.tensor(float(d_med), dtype=torch.float64))

    def forward(self, log_area: torch.Tensor) -> torch.Tensor:
        if log_area.ndim != 1:
            raise ValueError(f"log_area: expected shape (N,), got {tuple(log_area.shape)}")
        z = log_area.to(torch.float64) - self.m
        return torch.exp(self.log_k + (self.beta - 0.5) * z) + self.c * self.d_med

    def penalty(self) -> torch.Tensor:
        return self.beta**2 + self.c**2


def _check(area, distance) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(area, dtype=np.float64).reshape(-1)
    d = np.asarray(distance, dtype=np.float64).reshape(-1)
    if a.shape != d.shape:
        raise ValueError(f"area and distance differ in length ({a.size} vs {d.size})")
    if a.size < 2:
        raise ValueError(f"area model needs at least 2 rows, got {a.size}")
    if not (np.all(np.isfinite(a)) and np.all(a > 0) and np.all(np.isfinite(d)) and np.all(d > 0)):
        raise ValueError("area and distance must be positive and finite")
    return a, d


def fit_area_model(area, distance, lam: float = DEFAULT_LAM, max_iter: int = 200) -> AreaRangeModel:
    """Fit ``AreaRangeModel`` to ``area: (N,)`` px^2 and ``distance: (N,)`` (any unit)."""
    if not (lam >= 0 and math.isfinite(lam)):
        raise ValueError(f"lam must be a non-negative number, got {lam}")
    a, d = _check(area, distance)
    la = np.log(a)
    m = float(la.mean())
    # Physics start: least squares of log d = log k - 0.5 (log A - m).
    log_k0 = float(np.mean(np.log(d) + 0.5 * (la - m)))
    model = AreaRangeModel(log_k0, m, float(np.median(d)))
    x = torch.from_numpy(la)
    y = torch.from_numpy(d)
    opt = torch.optim.LBFGS(model.parameters(), lr=1.0, max_iter=max_iter, tolerance_grad=1e-12,
                            tolerance_change=1e-15, history_size=20, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = torch.sum(((model(x) - y) / y) ** 2) + lam * model.penalty()
        loss.backward()
        return loss

    opt.step(closure)
    if not all(torch.isfinite(p).all() for p in model.parameters()):
        raise ValueError("area model: training diverged (non-finite parameters)")
    return model


def predict_area_model(model: AreaRangeModel, area) -> np.ndarray:
    """Distances ``(N,)`` for ``area: (N,)`` px^2."""
    a = np.asarray(area, dtype=np.float64).reshape(-1)
    if a.size == 0 or not (np.all(np.isfinite(a)) and np.all(a > 0)):
        raise ValueError("area must be positive and finite")
    with torch.no_grad():
        return model(torch.from_numpy(np.log(a))).numpy().copy()


def describe(model: AreaRangeModel) -> dict:
    """The learned parameters as plain floats (``b`` is the effective exponent)."""
    v = {k: float(p.detach()) for k, p in model.named_parameters()}
    return {"log_k": v["log_k"], "b": v["beta"] - 0.5, "beta": v["beta"],
            "c": v["c"] * float(model.d_med), "log_area_mean": float(model.m)}
