"""``markerdepth baseline``: fit the thesis' curves to (area, distance) pairs and evaluate them."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ..errors import InputError

HELP = """\
Fit the 2016 thesis' curve distance = f(area) to captured data, the way its curve-fitting
tool did (least squares on the distances, 95 % confidence intervals from the Jacobian):
  power      d = a * area^b + c                       (the thesis' choice, the baseline)
  quadratic  d = p1 area^2 + p2 area + p3
  rational   d = (p1 area^2 + p2 area + p3) / (area^2 + q1 area + q2)

Input: an area table (CSV with area_px and one distance_<unit> column; distances stay in
that unit) or a labels.jsonl whose lines carry corners_px and range_m (area from the corners,
distance in m). Area of a quadrilateral: --area box (the thesis' axis-aligned box
(x_TR - x_TL) * (y_BL - y_TL), default) or quad (the true shoelace area).

examples:
  markerdepth baseline fit shared/data/thesis_tables/clock.csv --json > clock_fit.json
  markerdepth baseline predict --coeffs clock_fit.json 50000 20000
  markerdepth baseline predict --coeffs clock_fit.json --table new_areas.csv
"""


def register(sub) -> None:
    p = sub.add_parser("baseline", help="fit / evaluate the thesis' power-fit baseline",
                       description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    bsub = p.add_subparsers(dest="baseline_command", metavar="ACTION")
    f = bsub.add_parser("fit", help="fit a curve to an area table or labels.jsonl",
                        description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    f.add_argument("data", help="TABLE.csv (area_px, distance_<unit>) or LABELS.jsonl (corners_px, range_m)")
    f.add_argument("--curve", default="power", choices=("power", "quadratic", "rational"))
    f.add_argument("--area", default="box", choices=("box", "quad"),
                   help="area of labelled corners (labels.jsonl only): thesis box (default) or true quad")
    f.add_argument("--json", action="store_true",
                   help='print {"curve", coefficients..., "ci95": {...}, "n", "rmse", "unit"}')
    f.set_defaults(func=run_fit)
    q = bsub.add_parser("predict", help="evaluate a fitted curve on new areas",
                        description="Evaluate a curve written by `baseline fit --json` on areas (px^2). "
                                    "Prints one 'area distance' line per area, distance in the fit's unit.")
    q.add_argument("--coeffs", required=True, help="FIT.json written by `markerdepth baseline fit --json`")
    q.add_argument("areas", nargs="*", type=float, help="areas in px^2")
    q.add_argument("--table", help="CSV with an area_px column (other columns ignored)")
    q.add_argument("--json", action="store_true", help='print {"unit", "area_px": [...], "distance": [...]}')
    q.set_defaults(func=run_predict)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def load_pairs(path, area: str = "box") -> tuple[np.ndarray, np.ndarray, str]:
    """``(areas, distances, unit)`` from an area table (.csv) or a labels.jsonl."""
    from ..analysis.baselines import marker_area
    from ..formats.labels import read_area_table, read_labels

    p = Path(path)
    if p.suffix.lower() == ".jsonl":
        recs = [r for r in read_labels(p, require_range=True) if not r.absent]
        areas, dists = [], []
        for r in recs:
            c = r.get("corners_px")
            if c is None:
                raise InputError(f"{p}:{r.line}: no corners_px, so no area for image {r.image.name!r}")
            try:
                a = float(marker_area(np.asarray(c, dtype=np.float64).reshape(4, 2), area))
            except (ValueError, TypeError):
                raise InputError(f"{p}:{r.line}: corners_px must be 4 [x, y] pairs") from None
            areas.append(a)
            dists.append(r.range_m)
        if not areas:
            raise InputError(f"{p}: no lines with a marker (all absent)")
        return np.array(areas), np.array(dists), "m"
    t = read_area_table(p)
    return np.asarray(t.area_px, float), np.asarray(t.distance, float), t.unit


def format_fit(fit) -> str:
    """Human-readable fit: formula, coefficients with 95 % intervals, n, rmse."""
    forms = {"power": "d = a * area^b + c", "quadratic": "d = p1 area^2 + p2 area + p3",
             "rational": "d = (p1 area^2 + p2 area + p3) / (area^2 + q1 area + q2)"}
    lines = [f"{fit.curve} fit: {forms[fit.curve]}   (distance in {fit.unit or 'table units'}, area in px^2)"]
    for k, v in fit.params.items():
        ci = fit.ci95.get(k)
        lines.append(f"  {k:>3} = {v: .6g}" + (f"   95 % CI [{ci[0]:.6g}, {ci[1]:.6g}]" if ci else "   (no interval)"))
    lines.append(f"  n = {fit.n}, rmse = {fit.rmse:.4g} {fit.unit}")
    if fit.message:
        lines.append(f"  note: {fit.message}")
    return "\n".join(lines)


def run_fit(args) -> int:
    from ..analysis.baselines import FitError, fit_curve

    areas, dists, unit = load_pairs(args.data, args.area)
    fit = fit_curve(args.curve, areas, dists, unit)
    if not fit.converged:
        raise FitError(f"{args.data}: {fit.curve} fit failed: {fit.message}")
    print(json.dumps(fit.to_json(), allow_nan=False) if args.json else format_fit(fit))
    return 0


def run_predict(args) -> int:
    from ..analysis.baselines import CurveFit

    from ..config import loads_json
    from ..formats.labels import read_text

    p = Path(args.coeffs)
    obj = loads_json(read_text(p, "fit JSON"), f"--coeffs {p}")  # a key twice, NaN: refused
    fit = CurveFit.from_json(obj, f"--coeffs {p}")
    areas = list(args.areas)
    if args.table:
        areas += _areas_from_csv(args.table)
    if not areas:
        raise InputError("baseline predict: give areas on the command line or --table CSV")
    with np.errstate(all="ignore"):
        dist = fit.predict(areas)
    # a distance is positive and finite, or none: a curve evaluated beyond its data (a negative
    # power-fit distance, a rational fit's pole) gives no guess
    ok = np.isfinite(dist) & (dist > 0)
    if args.json:
        print(json.dumps({"unit": fit.unit, "area_px": [float(a) for a in areas],
                          "distance": [float(d) if g else None for d, g in zip(dist, ok)]}, allow_nan=False))
    else:
        for a, d, g in zip(areas, dist, ok):
            print(f"{a:g} {d:.4f}" if g else f"{a:g} n/a")
    if not ok.all():
        print(f"markerdepth baseline: {int((~ok).sum())} of {len(areas)} areas give no positive finite distance "
              "on this curve (n/a): outside the range of areas it was fitted on", file=sys.stderr)
    return 0


def _areas_from_csv(path) -> list[float]:
    import csv

    from ..formats.labels import read_text

    p = Path(path)
    rows = list(csv.reader(read_text(p, "--table area table").splitlines()))  # a BOM (Excel) dropped
    if not rows or "area_px" not in [h.strip() for h in rows[0]]:
        raise InputError(f"--table {p}: needs a header with an area_px column")
    i = [h.strip() for h in rows[0]].index("area_px")
    out = []
    for n, r in enumerate(rows[1:], 2):
        if not r or all(not c.strip() for c in r):
            continue
        try:
            out.append(float(r[i]))
        except (ValueError, IndexError):
            raise InputError(f"--table {p}:{n}: area_px {r} is not a number") from None
    return out
