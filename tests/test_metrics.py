"""One relative-error summary (``markerdepth.analysis.metrics``) behind every results file's keys."""
import numpy as np
import pytest

from markerdepth.analysis.metrics import rel_error_summary


def test_known_values_and_failed_estimates():
    s = rel_error_summary([1.1, 1.8, np.nan, 4.0], [1.0, 2.0, 3.0, 4.0])
    assert (s["n"], s["failed"]) == (3, 1)
    assert s["median_rel_err"] == pytest.approx(0.1) and s["max_rel_err"] == pytest.approx(0.1)
    assert s["mean_rel_err"] == pytest.approx(0.2 / 3) and s["bias_rel"] == pytest.approx(0.0)
    assert s["mae"] == pytest.approx(0.1) and s["thesis_accuracy_pct"] == pytest.approx(100 * (1 - 0.2 / 3))
    assert s["p90_rel_err"] == pytest.approx(np.percentile([0.1, 0.1, 0.0], 90))


def test_nothing_to_summarise_and_bad_shapes():
    s = rel_error_summary([np.nan, np.inf], [1.0, 2.0])
    assert (s["n"], s["failed"]) == (0, 2) and all(s[k] is None for k in s if k not in ("n", "failed"))
    with pytest.raises(ValueError, match=r"differ in shape: \(2,\) vs \(3,\)"):
        rel_error_summary([1.0, 2.0], [1.0, 2.0, 3.0])


def test_each_results_file_keeps_its_keys():
    """Training's report, evaluate's methods, the thesis-table folds and the benchmarks select
    their own keys from the one summary, with the same numbers."""
    import sys
    from pathlib import Path

    from markerdepth.analysis.evaluate import method_metrics
    from markerdepth.analysis.evaluate_tables import loo_metrics
    from markerdepth.training.trainer import rel_errors

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from _common import rel_err_summary

    est, act = np.array([1.1, 1.8, 4.0]), np.array([1.0, 2.0, 4.0])
    s = rel_error_summary(est, act)
    assert rel_errors(est, act) == {"n": 3, "median_rel_err": s["median_rel_err"], "p90_rel_err": s["p90_rel_err"],
                                    "max_rel_err": s["max_rel_err"], "mae_m": s["mae"]}
    m = method_metrics(est, act, n_present=4, n_detected=3, false_alarms=0, ms_total=6.0)
    assert (m["median_rel_err"], m["mae_m"], m["ms_per_frame"], m["detect_rate"]) == (s["median_rel_err"], s["mae"], 2.0, 0.75)
    assert loo_metrics(est, act, with_mae=False)["mae"] is None and loo_metrics(est, act)["mae"] == s["mae"]
    assert rel_err_summary(est, act) == {"n": 3, "median": s["median_rel_err"], "p90": s["p90_rel_err"],
                                         "max": s["max_rel_err"]}
