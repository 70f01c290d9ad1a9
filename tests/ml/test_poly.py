"""ml.poly: least-squares polynomials of time, windowed fits, derivatives."""

import numpy as np
import pytest

from ml.poly import Poly, fit_poly, local_poly_fit

T0 = 1_750_000_000.0  # Unix seconds: raw powers of these are singular in float64


def test_fit_recovers_cubic_of_unix_time() -> None:
    t = T0 + np.linspace(0, 60, 31)
    s = t - T0
    x = 2.0 + 0.5 * s - 0.03 * s**2 + 0.0004 * s**3
    poly = fit_poly(t, x, 3)
    tq = T0 + np.array([1.3, 17.0, 59.9])
    sq = tq - T0
    assert np.allclose(poly(tq), 2.0 + 0.5 * sq - 0.03 * sq**2 + 0.0004 * sq**3, atol=1e-8)
    assert np.allclose(poly(tq, 1), 0.5 - 0.06 * sq + 0.0012 * sq**2, atol=1e-9)
    assert np.allclose(poly(tq, 2), -0.06 + 0.0024 * sq, atol=1e-9)
    assert np.allclose(poly(tq, 3), 0.0024, atol=1e-9)
    assert np.allclose(poly(tq, 4), 0.0)
    assert poly.degree == 3


def test_multi_column_fit_keeps_columns_last() -> None:
    t = np.linspace(0, 7, 71)
    xy = np.stack((3 * t, -(t**2)), axis=1)
    poly = fit_poly(t, xy, 2)
    out = poly(np.array([1.0, 2.0]))
    assert out.shape == (2, 2)
    assert np.allclose(out, [[3.0, -1.0], [6.0, -4.0]])
    assert poly(1.5, 1).shape == (2,)


def test_through_origin_is_the_papers_formula() -> None:
    rng = np.random.default_rng(0)
    tau = np.linspace(0, 7, 15)
    x = 10 * tau + 0.2 * tau**2 + rng.normal(0, 0.5, tau.size)
    poly = fit_poly(tau, x, 3, through_origin=True, t0_s=0.0, scale_s=7.0)
    assert poly(0.0) == 0.0
    # a = (T^T T)^-1 T^T x with rows (t^3, t^2, t): the same optimum (well conditioned here).
    design = np.stack((tau**3, tau**2, tau), axis=1)
    a = np.linalg.inv(design.T @ design) @ design.T @ x
    tq = np.array([1.0, 4.0, 7.0])
    assert np.allclose(poly(tq), np.stack((tq**3, tq**2, tq), axis=1) @ a, atol=1e-8)


def test_weights_and_rank() -> None:
    t = np.arange(10.0)
    x = 2 * t
    x[4] = 1000.0
    w = np.ones(10)
    w[4] = 0.0
    assert np.allclose(fit_poly(t, x, 1, weights=w)(t), 2 * t)
    with pytest.raises(ValueError, match="rank"):
        fit_poly(np.ones(5), np.arange(5.0), 2)
    with pytest.raises(ValueError):
        fit_poly(t, x, 1, weights=-w)
    with pytest.raises(ValueError):
        Poly(np.ones(2), 0.0, 0.0)


def test_local_fit_is_exact_on_polynomials() -> None:
    rng = np.random.default_rng(1)
    t = np.sort(rng.uniform(0, 100, 300))
    x = 5 + 2 * t - 0.01 * t**2
    tq = np.array([10.0, 50.0, 99.0])
    fit = local_poly_fit(t, x, tq, half_window_s=4.0, degree=2)
    assert fit.derivs.shape == (3, 3, 1) and fit.ok.all()
    assert np.allclose(fit.derivs[:, 0, 0], 5 + 2 * tq - 0.01 * tq**2, atol=1e-8)
    assert np.allclose(fit.derivs[:, 1, 0], 2 - 0.02 * tq, atol=1e-8)
    assert np.allclose(fit.derivs[:, 2, 0], -0.02, atol=1e-8)


def test_local_fit_uses_rate_rows_and_flags_thin_windows() -> None:
    t = np.array([0.0, 10.0, 20.0, 21.0, 40.0])
    x = 3.0 * t
    rate = np.full(t.size, 3.0)
    tq = np.array([0.0, 20.5, 30.0])
    # Value rows alone cannot hold a line at t=0 (1 sample): the rate row makes it exact.
    fit = local_poly_fit(t, x, tq, half_window_s=2.0, degree=1, rate_t_s=t, rates=rate)
    assert fit.ok.tolist() == [True, True, False]
    assert np.allclose(fit.derivs[:2, 0, 0], 3.0 * tq[:2])
    assert np.allclose(fit.derivs[:2, 1, 0], 3.0)
    assert np.isnan(fit.derivs[2]).all()
