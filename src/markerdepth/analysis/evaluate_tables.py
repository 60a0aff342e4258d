"""Area-table mode of ``markerdepth evaluate``: the thesis' power fit against the area-only
learned model (``markerdepth.models.area_model``) on captured area tables, by leave-one-out.

For each table and each row ``i``: fit both on the other rows, predict row ``i``. The same
rows, the same folds for both. By default the area model chooses its prior inside every fold
(``select_prior``: cross-validation on that fold's training rows only, so the leave-one-out
error of the whole procedure is honest); ``lam`` fixes the old pinhole prior instead.
``metrics.json`` (``"mode": "tables"``)::

    {"schema", "mode": "tables", "lam": float | null, "prior_selection": str,
     "tables": {name: {"path", "unit", "n", "power_fit": CurveFit.to_json() (all rows),
                       "area_model": {log_k, a, b, beta, b0, c, log_area_mean, prior,
                                      prior_choice} (all rows),
                       "loo": {"power_fit" | "area_model": LOO metrics},
                       "loo_interior": the same over the rows inside the table's area range,
                       "loo_folds_off_power_fit": folds whose chosen prior is not the power fit,
                       "rows": [{"area_px", "distance", "area_model_prior", "power_fit",
                                 "area_model"}]}},
     "methods": {"power_fit" | "area_model": LOO metrics pooled over all tables},
     "verdict": {"<table or 'pooled'>": {"mean_rel_err": bool, "median_rel_err": bool}}}

``prior_choice`` (see ``PriorChoice.to_json``): the chosen prior, its CV mean relative error,
the power fit's, the best candidate and its CV error, the standard error of its paired gain,
the number of CV folds and candidates, and why. LOO metrics: ``n``, ``failed`` (folds whose
fit failed), ``median_rel_err``, ``mean_rel_err``, ``p90_rel_err``, ``max_rel_err``
(fractions), ``mae`` (table unit; null when pooled), ``thesis_accuracy_pct``. ``verdict`` is
true where the area model is not worse than the power fit (within ``TIE_TOL``: the same fit
up to float rounding is a tie). Needs torch (the ``train`` extra), imported lazily.
"""
from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from ..atomic import atomic_write_text
from ..errors import InputError
from ..formats.labels import read_area_table
from .baselines import fit_power
from .metrics import finite_or_none, rel_error_summary

SCHEMA = "markerdepth-evaluate/1"
# Errors closer than this (fractions) are the same fit up to float rounding: a tie.
TIE_TOL = 1e-9


_f = finite_or_none


def loo_metrics(est, actual, with_mae: bool = True) -> dict:
    """Metrics of leave-one-out predictions ``est, actual: (N,)`` (NaN = failed fold)."""
    s = rel_error_summary(est, actual)
    keys = ("n", "failed", "median_rel_err", "mean_rel_err", "p90_rel_err", "max_rel_err", "mae", "thesis_accuracy_pct")
    return {**{k: s[k] for k in keys}, **({} if with_mae else {"mae": None})}


def loo_predict(area: np.ndarray, dist: np.ndarray, fit_predict) -> np.ndarray:
    """``fit_predict(train_area, train_dist, test_area) -> (1,)`` over every held-out row;
    ``(N,)``, NaN where the fold's fit failed (an ``InputError``)."""
    out = np.full(area.size, np.nan)
    for i in range(area.size):
        keep = np.arange(area.size) != i
        try:
            out[i] = float(fit_predict(area[keep], dist[keep], area[i:i + 1])[0])
        except InputError:
            continue
    return out


def _power_fp(a, d, x):
    fit = fit_power(a, d)
    return fit.predict(x)  # raises FitError (an InputError) when the fold did not converge


def _area_loo(a: np.ndarray, d: np.ndarray, lam) -> tuple[np.ndarray, list]:
    """Leave-one-out of the area model, its prior chosen inside each fold; ``(N,)`` predictions
    (NaN where the fold's fit failed) and the prior's name per fold (None where it failed)."""
    from ..models.area_model import fit_area_model, predict_area_model

    out, names = np.full(a.size, np.nan), [None] * a.size
    for i in range(a.size):
        keep = np.arange(a.size) != i
        try:
            model = fit_area_model(a[keep], d[keep], lam)
        except ValueError:  # InputError is a ValueError too
            continue
        out[i] = float(predict_area_model(model, a[i:i + 1])[0])
        names[i] = model.prior.name
    return out, names


def _table_entry(p, t, a, d, lam, preds, fold_priors) -> dict:
    from ..models.area_model import POWER_FIT, describe, fit_area_model, interior_folds

    full = fit_power(a, d, t.unit)
    interior = interior_folds(a)
    return {
        "path": str(p), "unit": t.unit, "n": int(a.size), "power_fit": full.to_json(),
        "area_model": describe(fit_area_model(a, d, lam)),
        "loo": {m: loo_metrics(v, d) for m, v in preds.items()},
        "loo_interior": {m: loo_metrics(v[interior], d[interior]) for m, v in preds.items()},
        "loo_folds_off_power_fit": int(sum(q not in (None, POWER_FIT.name) for q in fold_priors)),
        "rows": [{"area_px": float(a[i]), "distance": float(d[i]), "area_model_prior": fold_priors[i],
                  **{m: _f(v[i]) for m, v in preds.items()}} for i in range(a.size)],
    }


def _verdict(tables: dict, methods: dict) -> dict:
    """Per table and pooled: is the area model's error not above the power fit's (ties within
    ``TIE_TOL``, float rounding of the same fit, count as not worse)?"""
    verdict = {}
    for name, loo in [(k, v["loo"]) for k, v in tables.items()] + [("pooled", methods)]:
        verdict[name] = {k: bool(loo["area_model"][k] is not None and loo["power_fit"][k] is not None
                                 and loo["area_model"][k] <= loo["power_fit"][k] + TIE_TOL)
                         for k in ("mean_rel_err", "median_rel_err")}
    return verdict


def evaluate_tables(paths, out_dir=None, lam: float | None = None) -> dict:
    """Compare the power fit and the area-only model on each table; write the report.

    ``lam`` None (default): the area model's prior is chosen by cross-validation inside every
    fold (``select_prior``, nested in the leave-one-out); a number: the fixed pinhole prior."""
    try:
        import torch

        from ..models import area_model  # noqa: F401
    except ImportError as e:
        raise InputError(f"area-table mode needs the 'train' extra (torch): {e}") from None
    torch.set_num_threads(1)
    if lam is not None:
        lam = float(lam)
        if not (np.isfinite(lam) and lam >= 0):
            raise InputError(f"--lam: must be a non-negative number, got {lam!r}")
    if not paths:
        raise InputError("--tables: give at least one area table (CSV)")
    tables, pooled = {}, {"power_fit": ([], []), "area_model": ([], [])}
    for p in paths:
        t = read_area_table(p)
        a, d = np.asarray(t.area_px, float), np.asarray(t.distance, float)
        name = Path(p).stem
        if name in tables:
            name = str(p)
        if a.size < 4:
            raise InputError(f"{p}: leave-one-out needs at least 4 rows (3 to fit the power curve), got {a.size}")
        am, fold_priors = _area_loo(a, d, lam)
        preds = {"power_fit": loo_predict(a, d, _power_fp), "area_model": am}
        tables[name] = _table_entry(p, t, a, d, lam, preds, fold_priors)
        for m, v in preds.items():
            pooled[m][0].append(v)
            pooled[m][1].append(d)
    methods = {m: loo_metrics(np.concatenate(e), np.concatenate(d), with_mae=False) for m, (e, d) in pooled.items()}
    metrics = {"schema": SCHEMA, "mode": "tables", "lam": lam,
               "prior_selection": "cross-validation" if lam is None else "fixed pinhole prior",
               "tables": tables, "methods": methods, "verdict": _verdict(tables, methods)}
    if out_dir is not None:
        write_tables_report(out_dir, metrics)
    return metrics


def _prior_lines(metrics: dict) -> list[str]:
    from .report import _pct

    lines = ["## The area model's prior, chosen on all rows\n",
             "Candidates: the power fit; no prior with relative weighting; absolute or relative weighting x "
             "pinhole (b0 = -0.5) or log-log centre x λ. Cross-validation: leave-one-out over the rows inside "
             "the table's area range, mean relative error. The power fit is kept unless a candidate beats it "
             "by more than 2 standard errors of the paired fold differences.\n",
             "| table | chosen prior | its CV mean rel. err | power fit CV | best candidate | best CV | SE of gain "
             "| folds | LOO folds off the power fit | why |",
             "|---|---|---:|---:|---|---:|---:|---:|---:|---|"]
    for name, t in metrics["tables"].items():
        pc = t["area_model"].get("prior_choice")
        if pc is None:
            lines.append(f"| {name} | {t['area_model']['prior']['name']} (fixed) | | | | | | | | |")
            continue
        lines.append(f"| {name} | {pc['prior']['name']} | {_pct(pc['cv_mean_rel_err'], 2)} | "
                     f"{_pct(pc['power_fit_cv_mean_rel_err'], 2)} | {pc['best']['name']} | "
                     f"{_pct(pc['best_cv_mean_rel_err'], 2)} | {_pct(pc['best_gain_se'], 2)} | {pc['n_folds']} | "
                     f"{t['loo_folds_off_power_fit']} of {t['n']} | {pc['reason']} |")
    return lines + [""]


def render_tables_report(metrics: dict) -> str:
    from .report import _pct, format_comparison_table

    lam = metrics.get("lam")
    how = ("chosen by cross-validation inside every fold" if lam is None
           else f"fixed: pinhole centre, relative weighting, λ = {lam:g}")
    lines = ["# Area tables: power fit against the area-only learned model (leave-one-out)\n",
             "Each row of each table is predicted by both methods fitted on the table's other rows "
             "(same folds). Relative error is |estimated − actual| / actual; the thesis' accuracy is "
             "100 × (1 − relative error), averaged.\n",
             format_comparison_table(metrics), "",
             "Area-only model: d = ±exp(log k + b (log A − m)) + c, b = b0 + β; β and c are learned under an "
             f"L2 prior λ (β² + (c / d_med)²) whose strength, centre b0 and residual weighting are {how}.\n",
             "Rows inside each table's area range only (interpolation, what a table is used for):\n",
             "| table | power fit mean / median rel. err | area model mean / median rel. err |", "|---|---:|---:|"]
    for name, t in metrics["tables"].items():
        li = t["loo_interior"]
        lines.append(f"| {name} | {_pct(li['power_fit']['mean_rel_err'])} / {_pct(li['power_fit']['median_rel_err'])} | "
                     f"{_pct(li['area_model']['mean_rel_err'])} / {_pct(li['area_model']['median_rel_err'])} |")
    lines += [""] + _prior_lines(metrics)
    lines += ["## Fits on all rows\n",
              "| table | unit | n | power a | power b | power c | power rmse | model a | model b | model c |",
              "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, t in metrics["tables"].items():
        pf, am = t["power_fit"], t["area_model"]
        lines.append(f"| {name} | {t['unit']} | {t['n']} | {pf['a']:.5g} | {pf['b']:.4f} | {pf['c']:.4g} | "
                     f"{pf['rmse']:.3g} | {am['a']:.5g} | {am['b']:.4f} | {am['c']:.4g} |")
    lines += ["", "## Verdict: is the area model not worse than the power fit?\n",
              "| table | by mean rel. err | by median rel. err |", "|---|---|---|"]
    for name, v in metrics["verdict"].items():
        lines.append(f"| {name} | {'yes' if v['mean_rel_err'] else 'NO'} | {'yes' if v['median_rel_err'] else 'NO'} |")
    lines += ["", "![leave-one-out predictions](loo_est_vs_actual.png)\n",
              "Per-row predictions: `loo_rows.csv`; all numbers: `metrics.json`.\n"]
    return "\n".join(lines)


def write_tables_report(out_dir, metrics: dict) -> None:
    """metrics.json, report.md, loo_rows.csv and loo_est_vs_actual.png into ``out_dir``."""
    from .report import METHOD_LABELS, _pyplot, _save

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2, allow_nan=False) + "\n")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["table", "unit", "area_px", "distance", "power_fit_loo", "area_model_loo", "area_model_prior"])
    for name, t in metrics["tables"].items():
        for r in t["rows"]:
            w.writerow([name, t["unit"], r["area_px"], r["distance"], r["power_fit"], r["area_model"],
                        r["area_model_prior"]])
    atomic_write_text(out / "loo_rows.csv", buf.getvalue())
    atomic_write_text(out / "report.md", render_tables_report(metrics))
    plt = _pyplot()
    n = len(metrics["tables"])
    fig, axes = plt.subplots(1, n, figsize=(4.6 * n, 4.4), squeeze=False)
    for ax, (name, t) in zip(axes[0], metrics["tables"].items()):
        d = np.array([r["distance"] for r in t["rows"]])
        hi = 1.15 * d.max()
        ax.plot([0, hi], [0, hi], "k--", lw=1, label="ideal")
        for m, mk in (("power_fit", "o"), ("area_model", "s")):
            e = np.array([np.nan if r[m] is None else r[m] for r in t["rows"]])
            ax.scatter(d, e, marker=mk, s=26, alpha=0.8, label=METHOD_LABELS.get(m, m))
        ax.set_xlim(0, hi)
        ax.set_ylim(0, hi)
        ax.set_xlabel(f"actual distance ({t['unit']})")
        ax.set_ylabel(f"leave-one-out estimate ({t['unit']})")
        ax.set_title(name)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
    _save(fig, out / "loo_est_vs_actual.png")
    plt.close(fig)
