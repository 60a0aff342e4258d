"""The area-only model's data-chosen prior (markerdepth.models.area_model): the power fit is
one of its candidates and is kept without clear cross-validated evidence against it."""
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from markerdepth.analysis.baselines import fit_power  # noqa: E402
from markerdepth.models.area_model import (POWER_FIT, Prior, candidate_priors, cv_errors, describe,  # noqa: E402
                                           fit_area_model, interior_folds, predict_area_model, select_prior,
                                           solve_numpy)

SHARED = Path(__file__).resolve().parents[2] / "shared"
TABLES = {n: SHARED / "data" / "thesis_tables" / f"{n}.csv" for n in ("clock", "scenery", "art_box")}
TIE = 1e-9  # accuracy points: the same fit up to float rounding


def _table(name):
    x = np.loadtxt(TABLES[name], delimiter=",", skiprows=1)
    return x[:, 0], x[:, 1]


def _accuracy(est, actual) -> float:
    return float(np.mean(100.0 * (1.0 - np.abs(est - actual) / actual)))


def test_power_fit_prior_is_the_thesis_power_fit():
    rng = np.random.default_rng(3)
    area = np.geomspace(8e3, 9e5, 11)
    d = 84.0 * area**-0.19 - 6.0 + rng.normal(0, 0.1, area.size)
    model = fit_area_model(area, d, prior=POWER_FIT)
    pf = fit_power(area, d)
    x = np.geomspace(5e3, 1e6, 40)
    assert np.allclose(predict_area_model(model, x), pf.predict(x), rtol=1e-12)
    p = describe(model)
    assert p["b"] == pytest.approx(pf.params["b"], abs=1e-12) and p["c"] == pytest.approx(pf.params["c"], abs=1e-10)
    # the NumPy profile solver reaches the same minimum
    sol = solve_numpy(area, d, POWER_FIT)
    assert sol["b"] == pytest.approx(pf.params["b"], abs=1e-5)


def test_fixed_lam_is_the_former_pinhole_prior():
    area = np.geomspace(5e3, 5e5, 9)
    d = 300.0 * area**-0.5
    model = fit_area_model(area, d, lam=0.03)
    assert model.prior == Prior(0.03, "pinhole", "relative") and model.prior_choice is None
    assert describe(model)["b"] == pytest.approx(-0.5, abs=1e-6)
    with pytest.raises(ValueError, match="lam"):
        fit_area_model(area, d, lam=-1.0)
    with pytest.raises(ValueError, match="centre"):
        Prior(0.1, "nowhere")


def test_candidates_and_folds():
    c = candidate_priors()
    assert c[0] == POWER_FIT and len(set(c)) == len(c)
    assert interior_folds([5.0, 1.0, 3.0, 9.0, 2.0]) == [0, 2, 4]
    area = np.geomspace(1e4, 1e6, 7)
    E = cv_errors(area, 300.0 * area**-0.5, c[:3])
    assert E.shape == (3, 5) and np.all(E < 1e-6)


def test_too_few_rows_keep_the_power_fit():
    ch = select_prior([4e5, 1e5, 4e4, 2e4], [2.0, 4.0, 6.0, 8.0])
    assert ch.prior == POWER_FIT and ch.n_folds == 2 and "too few" in ch.reason


def test_clear_evidence_adopts_a_prior():
    # pinhole law; the five far rows carry +-15 % errors that pull the (absolute) power fit
    d = np.arange(2.0, 19.0)
    noise = np.zeros(d.size)
    noise[-5:] = [0.15, -0.15, 0.15, -0.15, 0.15]
    area = (300.0 / (d * (1 + noise))) ** 2
    ch = select_prior(area, d)
    assert ch.prior != POWER_FIT and ch.prior.weighting == "relative"
    assert ch.cv_mean_rel_err < ch.power_fit_cv_mean_rel_err - 2 * ch.best_gain_se
    dt = np.linspace(2.5, 13.5, 12)  # new, exact rows in the range the noise does not reach
    at = (300.0 / dt) ** 2
    model = fit_area_model(area, d)
    assert describe(model)["prior_choice"]["prior"]["name"] == ch.prior.name
    assert _accuracy(predict_area_model(model, at), dt) > _accuracy(fit_power(area, d).predict(at), dt)


@pytest.mark.slow  # several seconds of real work: not in the fast tier
@pytest.mark.skipif(not all(p.is_file() for p in TABLES.values()), reason="shared thesis tables not present")
def test_thesis_tables_choose_the_power_fit_and_predict_held_out_rows_as_well():
    for name in TABLES:
        a, d = _table(name)
        ch = select_prior(a, d)
        # no candidate beats the power fit by 2 standard errors on these tables
        assert ch.prior == POWER_FIT, (name, ch.reason)
        assert ch.cv_mean_rel_err == ch.power_fit_cv_mean_rel_err
        # held out: each interior row and each pair of neighbouring interior rows
        inner = interior_folds(a)
        for out in [[i] for i in inner] + [[i, j] for i, j in zip(inner, inner[1:])]:
            keep = np.ones(a.size, bool)
            keep[out] = False
            if keep.sum() < 4:
                continue
            est = predict_area_model(fit_area_model(a[keep], d[keep]), a[out])
            ref = fit_power(a[keep], d[keep]).predict(a[out])
            assert _accuracy(est, d[out]) >= _accuracy(ref, d[out]) - TIE, (name, out)


def _synthetic_table(rng, n):
    """A power law ``d = a A^b + c`` with b in [-0.6, -0.15], an offset and 2-10 % noise."""
    dist = np.arange(2.0, 2.0 + n)
    b = rng.uniform(-0.6, -0.15)
    c = min(rng.uniform(-1.0, 0.3) * np.median(dist), 0.8 * dist.min())
    sigma = rng.uniform(0.02, 0.10)
    a0 = 5e5**-b * (2.0 - c)

    def area_of(x):
        return ((x - c) / a0) ** (1.0 / b)

    area = area_of(dist * (1 + sigma * rng.standard_normal(n)))
    d_test = rng.uniform(dist.min(), dist.max(), 10)
    return area, dist, area_of(d_test * (1 + sigma * rng.standard_normal(10))), d_test


def test_seeded_synthetic_set_not_worse_than_the_power_fit():
    rng = np.random.default_rng(20160)
    acc_model, acc_power = [], []
    for n in (5, 9, 17) * 3:
        a, d, at, dt = _synthetic_table(rng, n)
        acc_model.append(_accuracy(predict_area_model(fit_area_model(a, d), at), dt))
        acc_power.append(_accuracy(fit_power(a, d).predict(at), dt))
    acc_model, acc_power = np.array(acc_model), np.array(acc_power)
    assert acc_model.mean() >= acc_power.mean() - TIE
    assert np.mean(acc_model >= acc_power - TIE) >= 0.8
