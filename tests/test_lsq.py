"""The one least-squares toolkit (``markerdepth.geometry.lsq``): LM, reweighted LM, covariance, t."""
import math

import numpy as np
import pytest

from markerdepth.geometry.lsq import (covariance, damped_step, levenberg_marquardt, normal_inverse,
                                      reweighted_levenberg_marquardt, student_t_cdf, student_t_ppf)


@pytest.mark.parametrize("df,q", [(1, 12.7062047), (2, 4.3026527), (6, 2.4469119), (10, 2.2281389),
                                  (30, 2.0422725), (1e6, 1.959966)])
def test_student_t_quantile_matches_tables(df, q):
    assert student_t_ppf(0.975, df) == pytest.approx(q, rel=1e-6)
    assert student_t_cdf(student_t_ppf(0.9, df), df) == pytest.approx(0.9, abs=1e-10)
    assert student_t_ppf(0.025, df) == pytest.approx(-q, rel=1e-6)


def _line(p, x):
    return p[0] + p[1] * x + p[2] * np.sin(p[3] * x)


def _line_jac(p, x):
    return np.stack([np.ones_like(x), x, np.sin(p[3] * x), p[2] * x * np.cos(p[3] * x)], axis=1)


def test_levenberg_marquardt_recovers_a_known_curve():
    x = np.linspace(0, 4, 40)
    truth = np.array([0.5, -1.2, 0.8, 1.7])
    y = _line(truth, x)
    fit = levenberg_marquardt(lambda p: _line(p, x) - y, lambda p: _line_jac(p, x), [0.0, 0.0, 0.5, 1.5])
    assert fit.converged
    np.testing.assert_allclose(fit.params, truth, atol=1e-8)


def test_damped_step_is_gauss_newton_without_damping_and_shrinks_with_it():
    rng = np.random.default_rng(0)
    J, r = rng.normal(size=(20, 4)), rng.normal(size=20)
    gn = np.linalg.lstsq(J, -r, rcond=None)[0]
    np.testing.assert_allclose(damped_step(J.T @ J, J.T @ r, 0.0), gn, atol=1e-12)
    assert np.linalg.norm(damped_step(J.T @ J, J.T @ r, 1e3)) < 0.01 * np.linalg.norm(gn)
    A = np.zeros((2, 2))  # a column of zeros: the floored diagonal keeps it solvable once damped
    np.testing.assert_allclose(damped_step(A + np.diag([1.0, 0.0]), np.array([1.0, 0.0]), 1.0), [-0.5, 0.0])


def test_normal_inverse_and_covariance():
    rng = np.random.default_rng(1)
    J = rng.normal(size=(30, 3)) * np.array([1e-3, 1.0, 1e4])  # very different column scales
    np.testing.assert_allclose(normal_inverse(J), np.linalg.inv(J.T @ J), rtol=1e-9)
    np.testing.assert_allclose(covariance(J, 6.0, 3), 2.0 * np.linalg.inv(J.T @ J), rtol=1e-9)
    assert covariance(J, 1.0, 0) is None
    rank2 = np.column_stack([J[:, 0], J[:, 1], 2.0 * J[:, 1]])
    assert normal_inverse(rank2) is None
    assert normal_inverse(np.column_stack([J[:, :2], np.zeros(30)])) is None
    assert normal_inverse(J, rcond=0.99) is None  # any conditioning refused


def _cauchy(r, w, c=3.0):
    scale = max(1.4826 * float(np.median(np.abs(r))), 1e-6)
    return 1.0 / (1.0 + (r / (c * scale)) ** 2)


def test_reweighted_lm_ignores_gross_outliers_that_plain_lm_follows():
    rng = np.random.default_rng(2)
    x = np.linspace(0, 4, 60)
    truth = np.array([0.5, -1.2, 0.8, 1.7])
    y = _line(truth, x) + rng.normal(0, 0.01, x.size)
    y[::10] += 3.0  # six gross outliers
    p0 = [0.0, 0.0, 0.5, 1.5]

    def evaluate(p):
        return _line(p, x) - y, _line_jac(p, x)

    fit = reweighted_levenberg_marquardt(evaluate, _cauchy, p0, iterations=50)
    plain = levenberg_marquardt(lambda p: evaluate(p)[0], lambda p: evaluate(p)[1], p0)
    assert np.max(np.abs(fit.params - truth)) < 0.02
    assert np.max(np.abs(plain.params - truth)) > 0.1
    assert np.all(fit.weights[::10] < 0.01) and np.median(fit.weights) > 0.9
    np.testing.assert_allclose(fit.residuals, evaluate(fit.params)[0])
    np.testing.assert_allclose(fit.jacobian, evaluate(fit.params)[1])


def test_reweighted_lm_rejects_steps_outside_the_domain_and_refuses_a_bad_start():
    x = np.linspace(1, 2, 10)
    y = np.log(x * 0.3)

    def evaluate(p):  # log(p x): outside the domain for p <= 0
        if p[0] <= 0:
            return np.full(x.size, np.inf), None
        return np.log(p[0] * x) - y, (1.0 / p[0]) * np.ones((x.size, 1))

    fit = reweighted_levenberg_marquardt(evaluate, lambda r, w: np.ones_like(r), [5.0], iterations=100)
    assert fit.params[0] == pytest.approx(0.3, rel=1e-6)
    with pytest.raises(ValueError, match="not finite"):
        reweighted_levenberg_marquardt(evaluate, lambda r, w: np.ones_like(r), [-1.0])
    assert math.isfinite(fit.params[0])
