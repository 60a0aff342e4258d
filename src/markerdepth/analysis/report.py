"""Rendering of ``markerdepth evaluate`` results: Markdown, per-image CSV, PNG plots.

``format_comparison_table(metrics) -> str`` is the one table the README and the CLI print.
Matplotlib (Agg backend) is imported lazily, only when plots are written.
"""
from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from ..atomic import atomic_write_bytes, atomic_write_text

METHOD_LABELS = {
    "learned": "learned (ONNX regressor)",
    "power_fit": "power fit a·A^b+c (thesis, box area)",
    "power_fit_quad": "power fit, true quad area",
    "quadratic": "quadratic fit (thesis)",
    "rational": "rational fit (thesis)",
    "formula": "pinhole formula (thesis)",
    "thin_lens": "thin lens v=(1+m)f/m (GFV)",
    "pnp_ippe": "calibrated PnP (IPPE)",
    "area_model": "area-only learned model",
}


def _pct(v, digits: int = 1) -> str:
    return "—" if v is None else f"{100.0 * v:.{digits}f} %"


def _num(v, fmt: str = ".3f") -> str:
    return "—" if v is None else format(v, fmt)


def format_comparison_table(metrics: dict) -> str:
    """The comparison table (GitHub Markdown) of ``metrics["methods"]``; a failed method
    shows ``FAILED`` and why. In area-table mode, one block of rows per table."""
    if metrics.get("mode") == "tables":
        head = ("| table | method | n | LOO median rel. err | LOO mean rel. err | LOO p90 | LOO max "
                "| thesis accuracy |\n|---|---|---:|---:|---:|---:|---:|---:|")
        lines = [head]
        blocks = list(metrics["tables"].items()) + [("all tables (pooled)", {"loo": metrics["methods"]})]
        for tname, t in blocks:
            for m, r in t["loo"].items():
                lines.append(f"| {tname} | {METHOD_LABELS.get(m, m)} | {r['n']} | {_pct(r['median_rel_err'])} | "
                             f"{_pct(r['mean_rel_err'])} | {_pct(r['p90_rel_err'])} | {_pct(r['max_rel_err'])} | "
                             f"{_num(r['thesis_accuracy_pct'], '.1f')} % |")
        return "\n".join(lines)
    lines = ["| method | detected | false alarms | n | median rel. err | p90 rel. err | max rel. err "
             "| MAE (m) | thesis accuracy | ms/frame |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for m, r in metrics["methods"].items():
        name = METHOD_LABELS.get(m, m)
        det = _pct(r.get("detect_rate"))
        if r["status"] != "ok":
            lines.append(f"| {name} | {det} | {r['false_alarms']} | 0 | FAILED: {r['message']} | | | | | |")
            continue
        acc = _num(r["thesis_accuracy_pct"], ".1f") + " %"
        lines.append(f"| {name} | {det} | {r['false_alarms']} | {r['n']} | {_pct(r['median_rel_err'], 2)} | "
                     f"{_pct(r['p90_rel_err'], 2)} | {_pct(r['max_rel_err'], 1)} | {_num(r['mae_m'])} | {acc} | "
                     f"{_num(r['ms_per_frame'], '.3f')} |")
    return "\n".join(lines)


def _bins_table(bins: dict, unit: str) -> str:
    rows = bins["rows"]
    if not rows:
        return "_no labelled values to bin by_\n"
    methods = list(rows[0]["median_rel_err"])
    out = [f"| {unit} | n | " + " | ".join(METHOD_LABELS.get(m, m).split(" (")[0] for m in methods) + " |",
           "|---|---:|" + "---:|" * len(methods)]
    for r in rows:
        hi = "∞" if r["hi"] is None else f"{r['hi']:g}"
        out.append(f"| {r['lo']:g}–{hi} | {r['n']} | " + " | ".join(_pct(r["median_rel_err"][m]) for m in methods) + " |")
    return "\n".join(out) + "\n"


def render_image_report(metrics: dict) -> str:
    """``report.md`` of image mode."""
    d = metrics["detection"]
    fit = metrics["baseline_fit"]
    m = metrics["marker"]
    cam = metrics["camera"]
    cam_txt = f"horizontal angle of view {cam['hfov_deg']:g}° (from {cam['source']})" if cam["hfov_deg"] else "the camera stored in the model"
    parts = [
        "# Ranging evaluation\n",
        f"Model `{metrics['model']}` on `{metrics['labels']}`: marker **{m['name']}** "
        f"({m['width_m']:g} m × {m['height_m']:g} m), {cam_txt}.\n",
        "Every method ranges the **same detections** (one detector run per image). Relative error is "
        "|estimated − actual| / actual range; the thesis' accuracy is 100 × (1 − relative error), "
        "averaged. Lower error is better.\n",
        "## Comparison\n", format_comparison_table(metrics), "",
        f"Detection time: {_num(d['ms_per_frame'], '.1f')} ms per frame (not included in ms/frame above).",
        f"Power fit source: {fit['source'] or 'none'}" + (f", {fit['n']} captures." if fit["n"] else "."),
    ]
    pf = fit["fits"].get("power_fit")
    if isinstance(pf, dict):
        ci = pf.get("ci95") or {}
        def cis(k):
            v = ci.get(k)
            return "" if not v else f" (95 % CI {v[0]:.4g} … {v[1]:.4g})"
        parts.append(f"Power fit: distance_m = {pf['a']:.5g}{cis('a')} · area^{pf['b']:.4f}{cis('b')} "
                     f"+ {pf['c']:.4g}{cis('c')}, rmse {pf['rmse']:.3g} m on its {pf['n']} captures.")
    parts += [
        "\n## Detection (the thesis' table)\n",
        "| images | with marker | without | detected | missed | false alarms | wrong region | false positives | missed detections | accuracy |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        f"| {d['n_images']} | {d['n_present']} | {d['n_absent']} | {d['detected']} | {d['missed']} | {d['false_alarms']} | "
        f"{d['wrong_region']} | {_num(d['false_positive_pct'], '.1f')} % | {_num(d['missed_pct'], '.1f')} % | "
        f"{_num(d['accuracy_pct'], '.1f')} % |",
        "",
        "False alarms: detections in images marked `absent`. Wrong region: detections whose corners are "
        "far from the labelled ones. False positives % = (false alarms + wrong region) / images."
        + (f" {d['n_unreadable']} unreadable image(s) are left out (see per_image.csv)." if d["n_unreadable"] else ""),
        "\n## Median relative error by range\n", _bins_table(metrics["bins"]["range_m"], "range (m)"),
        "## Median relative error by view angle\n", _bins_table(metrics["bins"]["view_angle_deg"], "view angle (°)"),
        "## Plots\n",
    ]
    if metrics.get("plots", True):
        parts += ["![estimated vs actual](est_vs_actual.png)\n",
                  "![relative error vs range](rel_err_vs_range.png)\n",
                  "![relative error vs view angle](rel_err_vs_view_angle.png)\n",
                  "![error histogram](error_hist.png)\n"]
    elif not have_matplotlib():
        parts.append("_Plots skipped: matplotlib is not installed (`pip install markerdepth[plots]`)._\n")
    else:
        parts.append("_No plots: no labelled range in the test set (every line absent)._\n")
    parts += [
        "Per-image numbers: `per_image.csv`; all numbers: `metrics.json` (schema in docs/evaluate.md).\n",
    ]
    return "\n".join(parts)


def per_image_csv(rows, methods) -> str:
    """CSV text: one line per labelled image, every method's estimate and relative error."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["image", "absent", "found", "wrong_region", "score", "inliers", "detect_ms", "actual_range_m",
                "view_angle_deg"] + [f"{m}_range_m" for m in methods] + [f"{m}_rel_err" for m in methods] + ["error"])
    for r in rows:
        est = [r.estimates.get(m) for m in methods]
        rel = [abs(e - r.actual_m) / r.actual_m if (e is not None and np.isfinite(e) and r.actual_m) else None for e in est]
        w.writerow([r.image, int(r.absent), int(r.found), int(r.wrong_region), f"{r.score:.4f}", r.inliers,
                    f"{r.det_ms:.2f}", "" if r.actual_m is None else f"{r.actual_m:.4f}",
                    "" if r.view_angle_deg is None else f"{r.view_angle_deg:.2f}"]
                   + ["" if (e is None or not np.isfinite(e)) else f"{e:.4f}" for e in est]
                   + ["" if v is None else f"{v:.5f}" for v in rel] + [r.error])
    return buf.getvalue()


# --------------------------------------------------------------------------- plots
def have_matplotlib() -> bool:
    """Plots need matplotlib (the ``plots`` or ``train`` extra); everything else does not."""
    import importlib.util

    return importlib.util.find_spec("matplotlib") is not None


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())


def _grid(plt, n: int, panel=(3.3, 3.1)):
    cols = min(4, max(1, n))
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(panel[0] * cols, panel[1] * rows), squeeze=False)
    flat = list(axes.ravel())
    for ax in flat[n:]:
        ax.set_visible(False)
    return fig, flat[:n]


def plot_est_vs_actual(path, actual, estimates: dict, unit: str = "m") -> None:
    """One panel per method: estimate against actual range, with the ideal line (like the
    thesis' figures 4.6-4.8)."""
    plt = _pyplot()
    act = np.asarray(actual, dtype=np.float64)
    amax = float(act.max(initial=1.0))
    fig, axes = _grid(plt, max(1, len(estimates)))
    for k, (ax, (name, est)) in enumerate(zip(axes, estimates.items())):
        e = np.asarray(est, dtype=np.float64)
        hi = 1.1 * max(amax, min(float(np.nanmax(e, initial=0.0)), 2.0 * amax))
        ax.plot([0, hi], [0, hi], "k--", lw=1, label="ideal")
        ax.scatter(act, np.clip(e, 0, hi), s=12, alpha=0.75, color=f"C{k}", label="detections")
        ax.set_xlim(0, hi)
        ax.set_ylim(0, hi)
        ax.set_title(METHOD_LABELS.get(name, name), fontsize=9)
        ax.set_xlabel(f"actual range ({unit})", fontsize=8)
        ax.set_ylabel(f"estimated range ({unit})", fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left")
    fig.suptitle("Estimated against actual range, per method (same detections)")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def plot_rel_err_vs(path, x, actual, estimates: dict, xlabel: str, title: str, edges) -> None:
    """Median relative error (%) per bin of ``x`` for each method (lines), over the faint
    scatter of the individual detections; log y axis."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.6, 4.8))
    x = np.asarray(x, dtype=np.float64)
    act = np.asarray(actual, dtype=np.float64)
    finite_edges = [e for e in edges if np.isfinite(e)]
    for k, (name, est) in enumerate(estimates.items()):
        rel = 100.0 * np.abs(np.asarray(est) - act) / act
        ok = np.isfinite(rel) & np.isfinite(x)
        ax.scatter(x[ok], np.maximum(rel[ok], 1e-3), s=6, alpha=0.18, color=f"C{k}")
        cx, cy = [], []
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = ok & (x >= lo) & (x < hi)
            if sel.any():
                cx.append(float(np.median(x[sel])))
                cy.append(max(float(np.median(rel[sel])), 1e-3))
        ax.plot(cx, cy, "-o", ms=4, lw=1.6, color=f"C{k}", label=METHOD_LABELS.get(name, name))
    xs = x[np.isfinite(x)]
    if xs.size:
        lo, hi = min(finite_edges[0], float(xs.min())), float(xs.max()) * 1.03
        ax.set_xlim(lo, hi if hi > lo else lo + 1.0)
    if any(len(line.get_xdata()) for line in ax.get_lines()) or ax.collections:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("relative range error (%)")
    ax.set_title(title + " (lines: median per bin; dots: detections)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    _save(fig, path)
    plt.close(fig)


def plot_error_hist(path, actual, estimates: dict) -> None:
    """One panel per method: histogram of signed relative errors (%), common bins."""
    plt = _pyplot()
    act = np.asarray(actual, dtype=np.float64)
    rels = {n: 100.0 * (np.asarray(e) - act) / act for n, e in estimates.items()}
    allv = np.concatenate([v[np.isfinite(v)] for v in rels.values()] or [np.zeros(1)])
    lim = max(1.0, float(np.percentile(np.abs(allv), 98))) if allv.size else 1.0
    bins = np.linspace(-lim, lim, 41)
    fig, axes = _grid(plt, max(1, len(rels)), panel=(3.3, 2.6))
    for k, (ax, (name, v)) in enumerate(zip(axes, rels.items())):
        ax.hist(np.clip(v[np.isfinite(v)], -lim, lim), bins=bins, color=f"C{k}", alpha=0.85)
        ax.axvline(0, color="k", lw=0.8)
        ax.set_title(METHOD_LABELS.get(name, name), fontsize=9)
        ax.set_xlabel("signed relative error (%)", fontsize=8)
        ax.set_ylabel("detections", fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle(f"Error histograms (errors beyond ±{lim:.0f} % piled at the ends)")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def write_image_report(out_dir, metrics: dict, rows, estimates: dict, actual, angles,
                       range_edges=(0.0, 1.0, 2.0, 4.0, 8.0, np.inf), angle_edges=(0, 15, 30, 45, 60, 90)) -> None:
    """Write metrics.json, report.md, per_image.csv and the four PNG plots into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # no plots of nothing: a test set of absent scenes only has no range to plot (and a log axis of
    # no data fails): the numbers and the per-image table are the report
    metrics["plots"] = have_matplotlib() and np.asarray(actual).size > 0
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2, allow_nan=False) + "\n")
    atomic_write_text(out / "per_image.csv", per_image_csv(rows, list(estimates)))
    atomic_write_text(out / "report.md", render_image_report(metrics))
    if not metrics["plots"]:
        return
    ranges = np.asarray(actual)
    plot_est_vs_actual(out / "est_vs_actual.png", ranges, estimates)
    plot_rel_err_vs(out / "rel_err_vs_range.png", ranges, ranges, estimates, "actual range (m)",
                    "Relative error against range", range_edges)
    plot_rel_err_vs(out / "rel_err_vs_view_angle.png", angles, ranges, estimates,
                    "view angle (degrees, 0 = face-on)", "Relative error against view angle", angle_edges)
    plot_error_hist(out / "error_hist.png", ranges, estimates)
