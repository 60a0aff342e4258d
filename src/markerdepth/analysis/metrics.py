"""Error summaries of range estimates, in one place (torch-free).

Training's report, ``markerdepth evaluate``, the thesis-table evaluation and the benchmarks
all summarise relative range errors with :func:`rel_error_summary`; each keeps the keys its own
results file has always had by selecting (and, for two, renaming) from it.
"""
from __future__ import annotations

import numpy as np

REL_KEYS = ("n", "failed", "median_rel_err", "p90_rel_err", "max_rel_err", "mean_rel_err", "bias_rel", "mae",
            "thesis_accuracy_pct")


def finite_or_none(v) -> float | None:
    """A float for JSON, or None when missing or not finite."""
    return float(v) if v is not None and np.isfinite(v) else None


def rel_error_summary(est, actual) -> dict:
    """Relative errors ``|est - actual| / actual`` of ``est, actual: (N,)`` (any array-likes of
    that size; a non-finite ``est`` is a failed estimate, counted in ``failed``).

    Returns ``n`` (the estimates summarised), ``failed``, ``median_rel_err``, ``p90_rel_err``,
    ``max_rel_err``, ``mean_rel_err`` (fractions), ``bias_rel`` (mean signed relative error),
    ``mae`` (mean absolute error, the unit of ``actual``) and ``thesis_accuracy_pct`` (the
    thesis' accuracy, ``mean(100 (1 - rel))``); every statistic None when ``n`` is 0.
    """
    e = np.asarray(est, dtype=np.float64).reshape(-1)
    a = np.asarray(actual, dtype=np.float64).reshape(-1)
    if e.shape != a.shape:
        raise ValueError(f"est and actual differ in shape: {e.shape} vs {a.shape}")
    ok = np.isfinite(e)
    rel = np.abs(e[ok] - a[ok]) / a[ok]
    out = {"n": int(ok.sum()), "failed": int((~ok).sum())}
    if rel.size == 0:
        return {**out, **{k: None for k in REL_KEYS[2:]}}
    return {**out, "median_rel_err": finite_or_none(np.median(rel)),
            "p90_rel_err": finite_or_none(np.percentile(rel, 90)), "max_rel_err": finite_or_none(rel.max()),
            "mean_rel_err": finite_or_none(rel.mean()), "bias_rel": finite_or_none(np.mean((e[ok] - a[ok]) / a[ok])),
            "mae": finite_or_none(np.mean(np.abs(e[ok] - a[ok]))),
            "thesis_accuracy_pct": finite_or_none(np.mean(100.0 * (1.0 - rel)))}
