"""The corners' share of the range sigma (``markerdepth.geometry.uncertainty``): exact on linear
functions, shapes checked, and the training side agrees with the formula."""
import numpy as np
import pytest

from markerdepth.errors import InputError
from markerdepth.geometry.uncertainty import N_PERTURBED, corner_sigmas, perturbed_corners, propagated_variance


def _quads(n, seed):
    rng = np.random.default_rng(seed)
    base = np.array([[100.0, 100.0], [300.0, 110.0], [290.0, 260.0], [95.0, 250.0]])
    return base + rng.normal(0, 5, (n, 4, 2))


def _covs(n, seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(0, 0.4, (n, 8, 8))
    return A @ A.transpose(0, 2, 1) + 0.05 * np.eye(8)


def test_perturbed_corners_moves_one_coordinate_each():
    c = _quads(3, 0)
    p = perturbed_corners(c, step=0.5)
    assert p.shape == (3, N_PERTURBED, 4, 2)
    d = (p - c[:, None]).reshape(3, N_PERTURBED, 8)
    assert np.all(d[:, 0] == 0)
    assert np.allclose(d[:, 1:9], 0.5 * np.eye(8)[None]) and np.allclose(d[:, 9:], -0.5 * np.eye(8)[None])


def test_propagation_is_exact_for_a_linear_quantity():
    """``values = a . corners + b``: the variance is ``a C a^T`` whatever the step."""
    n = 5
    c, cov = _quads(n, 1), _covs(n, 2)
    a = np.random.default_rng(3).normal(0, 1, 8)
    for step in (0.25, 2.0):
        v = perturbed_corners(c, step).reshape(n, N_PERTURBED, 8) @ a + 7.0
        assert np.allclose(propagated_variance(v, cov, step), np.einsum("i,nij,j->n", a, cov, a), rtol=1e-9)


def test_propagation_matches_monte_carlo_for_the_quad_area():
    """A non-linear quantity (the quad's area): the linearised sigma against 20000 draws of
    corners from the covariance, within 3 %."""
    c, cov = _quads(1, 4), _covs(1, 5)

    def area(q):
        x, y = q[..., 0], q[..., 1]
        return 0.5 * np.abs((x * np.roll(y, -1, -1) - y * np.roll(x, -1, -1)).sum(-1))

    sd = np.sqrt(propagated_variance(area(perturbed_corners(c)), cov))[0]
    draws = np.random.default_rng(6).multivariate_normal(c[0].ravel(), cov[0], 20000).reshape(-1, 4, 2)
    assert sd == pytest.approx(area(draws).std(), rel=0.03)


def test_corner_sigmas_and_bad_shapes():
    cov = np.diag(np.arange(1.0, 9.0))[None]
    assert np.allclose(corner_sigmas(cov)[0], np.sqrt([3, 7, 11, 15]))
    with pytest.raises(InputError, match=r"\(N, 4, 2\)"):
        perturbed_corners(np.zeros((4, 2)))
    with pytest.raises(InputError, match=r"\(N, 17\)"):
        propagated_variance(np.zeros((2, 8)), np.zeros((2, 8, 8)))
    with pytest.raises(InputError, match="corner_cov"):
        propagated_variance(np.zeros((2, N_PERTURBED)), np.zeros((3, 8, 8)))


def test_training_side_uses_the_same_propagation():
    """``trainer.corner_range_sigma`` on the (untrained: the physics) torch model equals the
    formula applied to the model's own ranges at the nudged corners, and zero covariance adds
    nothing to ``predict``'s sigma."""
    from markerdepth.models.regressor import RangeRegressor
    from markerdepth.training.trainer import corner_range_sigma, predict

    m = RangeRegressor(0.40, 0.30)
    c, cov = _quads(4, 7), _covs(4, 8)
    k = np.tile([530.0, 530.0, 319.5, 239.5], (4, 1))
    g = corner_range_sigma(m, c, k, cov)
    rng = predict(m, perturbed_corners(c).reshape(-1, 4, 2), np.repeat(k, N_PERTURBED, 0))["range_m"].reshape(4, N_PERTURBED)
    assert np.allclose(g, np.sqrt(propagated_variance(rng, cov)), rtol=1e-6) and np.all(g > 0)
    base = predict(m, c, k)["range_sigma_m"]
    assert np.allclose(predict(m, c, k, np.zeros((4, 8, 8)))["range_sigma_m"], base)
    assert np.allclose(predict(m, c, k, cov)["range_sigma_m"], np.hypot(base, g), rtol=1e-6)


def test_calibration_accounts_for_the_corners_share():
    """``calibrate_sigma`` with corner covariances: afterwards 68.3 % of the errors lie within
    the combined sigma (as the runtime computes it); the factor it picks is smaller than
    without them (the corners already explain part of the errors)."""
    import copy
    from types import SimpleNamespace

    from markerdepth.models.regressor import RangeRegressor
    from markerdepth.training.trainer import calibrate_sigma, predict, sigma_coverage

    n = 400
    m = RangeRegressor(0.40, 0.30)
    c, cov = _quads(n, 9), 0.3 * _covs(n, 10)
    k = np.tile([530.0, 530.0, 319.5, 239.5], (n, 1))
    r0 = predict(m, c, k)["range_m"]
    truth = r0 * (1 + np.random.default_rng(11).normal(0, 0.01, n))
    val = SimpleNamespace(corners=c, intrinsics=k, range_m=truth, corner_cov=cov)
    m_plain = copy.deepcopy(m)
    f = calibrate_sigma(m, val)
    f_plain = calibrate_sigma(m_plain, SimpleNamespace(corners=c, intrinsics=k, range_m=truth, corner_cov=None))
    assert 0 < f < f_plain
    assert sigma_coverage(m, val)["within_1_sigma"] == pytest.approx(0.683, abs=0.01)
    assert sigma_coverage(m_plain, SimpleNamespace(corners=c, intrinsics=k, range_m=truth,
                                                   corner_cov=None))["within_1_sigma"] == pytest.approx(0.683, abs=0.01)


def test_sigma_coverage_counts_against_known_z():
    """Errors of 0.5, 1.5, 2.5 and 6 sigma: a quarter within each of 1, 2, 3 sigma cumulatively,
    one beyond 5; the median sigma relative to the estimate."""
    from markerdepth.geometry.uncertainty import sigma_coverage

    est = np.full(4, 10.0)
    s = sigma_coverage(est, est - np.array([0.5, 1.5, 2.5, 6.0]) * 0.1, np.full(4, 0.1))
    assert s["n"] == 4 and s["beyond_5_sigma"] == 1 and s["median_sigma_rel"] == pytest.approx(0.01)
    assert (s["within_1_sigma"], s["within_2_sigma"], s["within_3_sigma"]) == (0.25, 0.5, 0.75)
    assert sigma_coverage([], [], []) == {"n": 0}
