"""Area-only variant of the learned range model, for captured area tables (torch).

The thesis' tables give only ``(area_px, distance)`` pairs, so the learned model's tilt and
detector inputs are absent; what is left is the area-to-range law. The model is a power law
with a Gaussian prior on its exponent and offset:

    d(A) = s exp(log k + (b0 + beta) (log A - m)) + c d_med

* ``log k``: scale (free); ``s = +-1``: the amplitude's sign, fixed at the fit's start (+1 for
  the usual law that falls with the area);
* ``b0``: the prior's centre for the exponent; ``beta``: the learned deviation from it;
* ``c``: distance offset in units of the table's median distance ``d_med``;
* ``m``: the mean training ``log A`` (centring).

Loss: ``sum_i (w_i (d_hat_i - d_i))^2 + lam (beta^2 + c^2)`` with ``w_i = 1 / d_med`` for the
*absolute* weighting (the thesis' least squares on distance residuals) or ``w_i = 1 / d_i``
for the *relative* weighting (the error the thesis reports). A prior is the triple
(``lam``, centre, weighting); the centre is ``"pinhole"`` (``b0 = -0.5``: a fronto-parallel
marker's ``area ~ 1 / d^2``) or ``"loglog"`` (``b0`` = the slope of the table's own
``log d`` on ``log A`` line, the exponent of an offset-free power law). ``lam = 0`` is no
prior: with the absolute weighting that is exactly the thesis' power fit ``a A^b + c``
(``POWER_FIT``; ``s`` lets ``a`` take either sign, as ``baselines.fit_power`` does).

Prior selection (``select_prior``, NumPy, the default of ``fit_area_model``): every
candidate of ``candidate_priors()`` (the power fit; no prior with the relative weighting;
both weightings x both centres x ``LAM_GRID``) is scored by leave-one-out over the table's
*interior* rows (those whose area lies strictly inside the other rows' range: a table is
used within its range, and the end rows, predicted by extrapolation, reward stiff priors
that do worse in between) by the mean relative error ``|d_hat - d| / d``. The power fit is
kept unless the best candidate beats it on the same folds by more than ``MIN_GAIN`` and by
``SELECT_SE`` standard errors of the paired fold differences, over at least ``MIN_FOLDS``
folds (so a table of fewer than 5 rows keeps the power fit). With 5-17 rows a smaller,
noisier advantage is not evidence: in simulations adopting the CV minimum, or the usual
one-standard-error rule, made the model worse than the power fit on held-out rows about as
often as better, and a fixed prior (the former ``lam = 0.03`` pinhole prior), although
better on average, was worse on about 43 % of the tables. ``PriorChoice`` records the outcome and why.

Fitting: for a fixed exponent the model is linear in ``(s k, c)`` (penalised linear least
squares), so ``solve_numpy`` profiles the exponent on a grid over ``B_RANGE`` and refines it
(vectorised over the candidates; the selection is NumPy only). The torch model starts from
that solution, for ``POWER_FIT`` from ``baselines.fit_power``'s converged fit (so the two
predict the same to float rounding), and is polished by LBFGS in float64.

Torch is imported here only; the runtime never imports this module.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

PINHOLE_B = -0.5
DEFAULT_LAM = 0.03  # the fixed pinhole prior of ``fit_area_model(..., lam=...)`` (former default)
LAM_GRID = (0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0)
CENTRES = ("pinhole", "loglog")
WEIGHTINGS = ("absolute", "relative")
SELECT_SE = 2.0  # standard errors by which a candidate must beat the power fit
MIN_GAIN = 1e-3  # and by at least this mean relative error
MIN_FOLDS = 3  # interior folds needed before anything but the power fit can be chosen
B_RANGE = (-4.0, 4.0)  # exponents searched (as baselines.POWER_B_RANGE)
_B_GRID = np.linspace(*B_RANGE, 321)
_B_GRID = _B_GRID[np.abs(_B_GRID) > 1e-6]


@dataclass(frozen=True)
class Prior:
    """Prior strength ``lam``, exponent centre (``CENTRES``) and residual weighting (``WEIGHTINGS``)."""

    lam: float = 0.0
    centre: str = "pinhole"
    weighting: str = "absolute"

    def __post_init__(self):
        try:
            lam = float(self.lam)
        except (TypeError, ValueError):
            raise ValueError(f"lam must be a non-negative number, got {self.lam!r}") from None
        if not (math.isfinite(lam) and lam >= 0):
            raise ValueError(f"lam must be a non-negative number, got {self.lam!r}")
        object.__setattr__(self, "lam", lam)
        if self.centre not in CENTRES:
            raise ValueError(f"prior centre {self.centre!r} is not one of {', '.join(CENTRES)}")
        if self.weighting not in WEIGHTINGS:
            raise ValueError(f"weighting {self.weighting!r} is not one of {', '.join(WEIGHTINGS)}")

    @property
    def name(self) -> str:
        if self.lam == 0:
            return "power fit (no prior)" if self.weighting == "absolute" else "relative power fit (no prior)"
        return f"{self.weighting}, {self.centre} prior, lam={self.lam:g}"

    def to_json(self) -> dict:
        return {"name": self.name, "lam": float(self.lam), "centre": self.centre, "weighting": self.weighting}


POWER_FIT = Prior(0.0, "pinhole", "absolute")


def candidate_priors() -> list[Prior]:
    """The selection's candidates; ``POWER_FIT`` first, the rest in a fixed order."""
    out = [POWER_FIT, Prior(0.0, "pinhole", "relative")]
    out += [Prior(lam, c, w) for w in WEIGHTINGS for c in CENTRES for lam in LAM_GRID]
    return out


@dataclass
class PriorChoice:
    """The outcome of ``select_prior``; CV errors are mean relative errors (fractions)."""

    prior: Prior
    cv_mean_rel_err: float | None
    power_fit_cv_mean_rel_err: float | None
    best: Prior
    best_cv_mean_rel_err: float | None
    best_gain_se: float | None  # standard error of the best candidate's paired gain
    n_folds: int
    n_candidates: int
    reason: str

    def to_json(self) -> dict:
        def f(v):
            return None if v is None else float(v)

        return {"prior": self.prior.to_json(), "cv_mean_rel_err": f(self.cv_mean_rel_err),
                "power_fit_cv_mean_rel_err": f(self.power_fit_cv_mean_rel_err),
                "best": self.best.to_json(), "best_cv_mean_rel_err": f(self.best_cv_mean_rel_err),
                "best_gain_se": f(self.best_gain_se), "n_folds": int(self.n_folds),
                "n_candidates": int(self.n_candidates), "reason": self.reason}


class AreaRangeModel(nn.Module):
    """``forward(log_area: (N,)) -> distance: (N,)`` in the training table's unit."""

    def __init__(self, log_k: float, log_area_mean: float, d_med: float, b0: float = PINHOLE_B,
                 sign: float = 1.0, beta: float = 0.0, c: float = 0.0):
        super().__init__()
        if sign not in (1.0, -1.0):
            raise ValueError(f"sign must be +1 or -1, got {sign!r}")
        self.log_k = nn.Parameter(torch.tensor(float(log_k), dtype=torch.float64))
        self.beta = nn.Parameter(torch.tensor(float(beta), dtype=torch.float64))
        self.c = nn.Parameter(torch.tensor(float(c), dtype=torch.float64))
        for name, v in (("m", log_area_mean), ("d_med", d_med), ("b0", b0), ("sign", sign)):
            self.register_buffer(name, torch.tensor(float(v), dtype=torch.float64))
        self.prior = Prior(0.0, "pinhole", "relative")
        self.prior_choice: PriorChoice | None = None

    def forward(self, log_area: torch.Tensor) -> torch.Tensor:
        if log_area.ndim != 1:
            raise ValueError(f"log_area: expected shape (N,), got {tuple(log_area.shape)}")
        z = log_area.to(torch.float64) - self.m
        return self.sign * torch.exp(self.log_k + (self.b0 + self.beta) * z) + self.c * self.d_med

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
    if np.ptp(a) <= 1e-12 * np.max(a):
        raise ValueError("area: all areas are equal, the area-to-range law is undetermined")
    return a, d


def _weights(d: np.ndarray, weighting: str) -> np.ndarray:
    d_med = float(np.median(d))
    return np.full_like(d, 1.0 / d_med) if weighting == "absolute" else 1.0 / d


def prior_centre(prior: Prior, area, distance) -> float:
    """The exponent ``b0`` the prior pulls towards, for this table."""
    if prior.centre == "pinhole":
        return PINHOLE_B
    la, ld = np.log(np.asarray(area, float)), np.log(np.asarray(distance, float))
    return float(np.polyfit(la - la.mean(), ld, 1)[0])


def _profile(b, z, d, w, lam, b0, d_med):
    """Penalised loss minimised over ``(K, C)`` at exponents ``b: (P, G)`` for ``P`` priors
    (``w: (P, n)``, ``lam, b0: (P,)``); ``(L, K, C)``, each ``(P, G)``."""
    u = np.exp(b[:, :, None] * z)
    w2 = (w * w)[:, None, :]
    suu, su1, sud = (w2 * u * u).sum(2), (w2 * u).sum(2), (w2 * u * d).sum(2)
    s11 = (w2.sum(2) + (lam / d_med**2)[:, None])
    s1d = (w2 * d).sum(2)
    with np.errstate(all="ignore"):
        det = suu * s11 - su1**2
        K = (s11 * sud - su1 * s1d) / det
        C = (suu * s1d - su1 * sud) / det
        r = w[:, None, :] * (K[:, :, None] * u + C[:, :, None] - d)
        L = (r * r).sum(2) + lam[:, None] * ((C / d_med) ** 2 + (b - b0[:, None]) ** 2)
    L[~np.isfinite(L) | ~np.isfinite(K) | (K == 0)] = np.inf
    return L, K, C


def solve_numpy(area, distance, prior: Prior) -> dict:
    """The prior's fit by exponent profiling (NumPy): ``{K, b, C, m, b0, d_med}`` with
    ``d = K exp(b (log A - m)) + C``."""
    return solve_numpy_batch(area, distance, [prior])[0]


def solve_numpy_batch(area, distance, priors) -> list[dict]:
    """``solve_numpy`` for several priors at once (vectorised over the priors)."""
    a, d = _check(area, distance)
    if a.size < 3 and any(p.lam == 0 for p in priors):
        raise ValueError(f"area model without a prior needs at least 3 rows, got {a.size}")
    z = np.log(a)
    m = float(z.mean())
    z = z - m
    d_med = float(np.median(d))
    b0 = np.array([prior_centre(p, a, d) for p in priors])
    w = np.stack([_weights(d, p.weighting) for p in priors])
    lam = np.array([p.lam for p in priors])
    rows = np.arange(len(priors))
    grid = np.broadcast_to(_B_GRID, (len(priors), _B_GRID.size))
    best_L, best = np.full(len(priors), np.inf), np.zeros((len(priors), 3))
    for _ in range(5):  # grid, then four finer grids around each minimum
        L, K, C = _profile(grid, z, d, w, lam, b0, d_med)
        j = np.argmin(L, axis=1)
        better = L[rows, j] <= best_L
        best_L = np.where(better, L[rows, j], best_L)
        best[better] = np.stack([K[rows, j], grid[rows, j], C[rows, j]], axis=1)[better]
        lo, hi = grid[rows, np.maximum(j - 1, 0)], grid[rows, np.minimum(j + 1, grid.shape[1] - 1)]
        grid = lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, 41)
        grid = np.where(np.abs(grid) > 1e-9, grid, 1e-9)
    out = []
    for k, p in enumerate(priors):
        if not np.isfinite(best_L[k]):
            raise ValueError(f"area model ({p.name}): no finite fit (degenerate areas or distances)")
        out.append({"K": float(best[k, 0]), "b": float(best[k, 1]), "C": float(best[k, 2]), "m": m,
                    "b0": float(b0[k]), "d_med": d_med})
    return out


def predict_numpy(sol: dict, area) -> np.ndarray:
    return sol["K"] * np.exp(sol["b"] * (np.log(np.asarray(area, float)) - sol["m"])) + sol["C"]


def interior_folds(area) -> list[int]:
    """Rows whose area lies strictly inside the range of the other rows' areas."""
    a = np.asarray(area, dtype=np.float64).reshape(-1)
    out = []
    for i in range(a.size):
        rest = np.delete(a, i)
        if rest.size and rest.min() < a[i] < rest.max():
            out.append(i)
    return out


def cv_errors(area, distance, priors) -> np.ndarray:
    """Relative errors ``(len(priors), len(interior_folds))`` of leave-one-out predictions
    (``inf`` where a fold's fit fails)."""
    a, d = _check(area, distance)
    folds = interior_folds(a)
    E = np.full((len(priors), len(folds)), np.inf)
    for j, i in enumerate(folds):
        keep = np.arange(a.size) != i
        try:
            sols = solve_numpy_batch(a[keep], d[keep], priors)
        except ValueError:
            sols = []
            for p in priors:
                try:
                    sols.append(solve_numpy(a[keep], d[keep], p))
                except ValueError:
                    sols.append(None)
        for k, sol in enumerate(sols):
            e = np.nan if sol is None else predict_numpy(sol, a[i:i + 1])[0]
            if np.isfinite(e):
                E[k, j] = abs(e - d[i]) / d[i]
    return E


def select_prior(area, distance) -> PriorChoice:
    """Choose the prior by interior leave-one-out (see the module docstring)."""
    a, d = _check(area, distance)
    cands = candidate_priors()
    folds = interior_folds(a) if a.size >= 4 else []
    if len(folds) < MIN_FOLDS:
        return PriorChoice(POWER_FIT, None, None, POWER_FIT, None, None, len(folds), len(cands),
                           f"{len(folds)} interior row(s) of {a.size}: too few to cross-validate, "
                           f"need {MIN_FOLDS}; the power fit is kept")
    E = cv_errors(a, d, cands)
    mu = E.mean(axis=1)
    j = int(np.argmin(mu))
    diff = E[j] - E[0]

    def f(v):
        return float(v) if np.isfinite(v) else None

    if not np.isfinite(mu[j]):
        return PriorChoice(POWER_FIT, None, None, POWER_FIT, None, None, len(folds), len(cands),
                           "every candidate failed in some fold; the power fit is kept")
    if not np.isfinite(mu[0]):
        return PriorChoice(cands[j], f(mu[j]), None, cands[j], f(mu[j]), None, len(folds), len(cands),
                           "the power fit failed in some fold; the best candidate is taken")
    gain = -float(diff.mean())
    se = float(diff.std(ddof=1) / math.sqrt(diff.size))
    adopt = j != 0 and gain > MIN_GAIN and gain > SELECT_SE * se
    if j == 0:
        why = "the power fit has the lowest CV error"
    elif adopt:
        why = f"beats the power fit by {gain:.4f} > {SELECT_SE:g} SE ({SELECT_SE * se:.4f}) and {MIN_GAIN:g}"
    else:
        why = (f"best candidate's gain {gain:.4f} is not above {SELECT_SE:g} SE ({SELECT_SE * se:.4f}) "
               f"and {MIN_GAIN:g}; the power fit is kept")
    k = j if adopt else 0
    return PriorChoice(cands[k], f(mu[k]), f(mu[0]), cands[j], f(mu[j]), f(se), len(folds), len(cands), why)


def fit_area_model(area, distance, lam: float | None = None, max_iter: int = 200,
                   prior: Prior | None = None) -> AreaRangeModel:
    """Fit ``AreaRangeModel`` to ``area: (N,)`` px^2 and ``distance: (N,)`` (any unit).

    ``prior`` given: that prior; else ``lam`` given: the fixed pinhole prior of strength
    ``lam`` with relative weighting; else (default) the prior ``select_prior`` chooses,
    kept in ``model.prior_choice``.
    """
    a, d = _check(area, distance)
    choice = None
    if prior is None and lam is None:
        choice = select_prior(a, d)
        prior = choice.prior
    elif prior is None:
        prior = Prior(lam, "pinhole", "relative")
    sol = _start(a, d, prior)
    sign = 1.0 if sol["K"] > 0 else -1.0
    model = AreaRangeModel(math.log(abs(sol["K"])), sol["m"], sol["d_med"], sol["b0"], sign,
                           sol["b"] - sol["b0"], sol["C"] / sol["d_med"])
    model.prior, model.prior_choice = prior, choice
    _polish(model, np.log(a), d, _weights(d, prior.weighting), prior.lam, max_iter)
    return model


def _start(a: np.ndarray, d: np.ndarray, prior: Prior) -> dict:
    """``solve_numpy``'s solution; for ``POWER_FIT`` the baseline's own converged fit
    (``markerdepth.analysis.baselines.fit_power``) where it is at least as good, so that the two agree."""
    sol = solve_numpy(a, d, prior)
    if prior != POWER_FIT:
        return sol
    from markerdepth.analysis.baselines import fit_power
    from markerdepth.errors import InputError

    try:
        pf = fit_power(a, d)
    except InputError:
        return sol
    if not pf.converged:
        return sol
    pa, pb, pc = pf.params["a"], pf.params["b"], pf.params["c"]
    ssr_pf = float(np.sum((pf.predict(a) - d) ** 2))
    ssr_np = float(np.sum((predict_numpy(sol, a) - d) ** 2))
    if ssr_pf <= ssr_np * (1 + 1e-9) and pa != 0:
        sol = dict(sol, K=pa * math.exp(pb * sol["m"]), b=pb, C=pc)
    return sol


def _polish(model: AreaRangeModel, log_a: np.ndarray, d: np.ndarray, w: np.ndarray, lam: float,
            max_iter: int) -> None:
    """LBFGS (float64) from the profiled solution; keeps the start if it does not improve."""
    x, y, wt = torch.from_numpy(log_a), torch.from_numpy(d), torch.from_numpy(w)
    opt = torch.optim.LBFGS(model.parameters(), lr=1.0, max_iter=max_iter, tolerance_grad=1e-12,
                            tolerance_change=1e-15, history_size=20, line_search_fn="strong_wolfe")

    def loss_fn():
        return torch.sum((wt * (model(x) - y)) ** 2) + lam * model.penalty()

    def closure():
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        return loss

    start = [p.detach().clone() for p in model.parameters()]
    with torch.no_grad():
        loss0 = float(loss_fn())
    opt.step(closure)
    with torch.no_grad():
        ok = all(torch.isfinite(p).all() for p in model.parameters()) and float(loss_fn()) <= loss0
        if not ok:
            for p, s in zip(model.parameters(), start):
                p.copy_(s)


def predict_area_model(model: AreaRangeModel, area) -> np.ndarray:
    """Distances ``(N,)`` for ``area: (N,)`` px^2."""
    a = np.asarray(area, dtype=np.float64).reshape(-1)
    if a.size == 0 or not (np.all(np.isfinite(a)) and np.all(a > 0)):
        raise ValueError("area must be positive and finite")
    with torch.no_grad():
        return model(torch.from_numpy(np.log(a))).numpy().copy()


def describe(model: AreaRangeModel) -> dict:
    """The learned parameters as plain floats (``b`` is the effective exponent, ``a`` the
    amplitude of ``a A^b + c``), the prior used and, when selected, the selection."""
    v = {k: float(p.detach()) for k, p in model.named_parameters()}
    b0, m, sign = float(model.b0), float(model.m), float(model.sign)
    b = b0 + v["beta"]
    out = {"log_k": v["log_k"], "a": sign * math.exp(v["log_k"] - b * m), "b": b, "beta": v["beta"],
           "b0": b0, "c": v["c"] * float(model.d_med), "log_area_mean": m, "prior": model.prior.to_json()}
    if model.prior_choice is not None:
        out["prior_choice"] = model.prior_choice.to_json()
    return out
