"""Estimation/validation, several inputs, dead time and the defaults of the order sweep, in the library.

Truth: simulated records with known parameters; independent computations: numpy lstsq on the same rows
and scipy.signal.lfilter; the DaISy records for the default method's loss per order.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.signal

import sysid
from sysid.delay import estimate_delay
from sysid.validation import split_record, validate

DAISY = Path(__file__).resolve().parents[3] / "shared" / "data" / "daisy"
A2 = np.array([1.0, -1.5, 0.7])


def _arx(u: np.ndarray, b: np.ndarray, sigma: float, rng: np.random.Generator, a: np.ndarray = A2,
         ) -> np.ndarray:
    return scipy.signal.lfilter(b, a, u) + scipy.signal.lfilter([1.0], a, sigma * rng.standard_normal(u.size))


def test_validate_matches_an_independent_simulation_and_prediction():
    rng = np.random.default_rng(1)
    u = rng.standard_normal(3000) + 2.0
    y = _arx(u, np.array([0.0, 1.0, 0.5]), 0.1, rng) + 7.0
    r = sysid.order_sweep(u[:2000], y[:2000], max_order=6)
    m = r.model
    v = validate(m, u[2000:], y[2000:], k=3)
    # independent: lfilter of the validation input about the estimation means
    y_sim = scipy.signal.lfilter(m.b_delayed, m.a, u[2000:] - u[:2000].mean()) + y[:2000].mean()
    yv = y[2000:]
    fit = 100 * (1 - np.linalg.norm(yv - y_sim) / np.linalg.norm(yv - yv.mean()))
    assert v.fit_percent == pytest.approx(fit, abs=1e-9)
    np.testing.assert_allclose(v.simulated, y_sim, atol=1e-9)
    # the 3-step prediction lies between the one-step prediction and the simulation in quality
    v1 = validate(m, u[2000:], yv, k=1)
    assert v1.prediction_fit_percent > v.prediction_fit_percent > v.fit_percent - 1.0
    assert v.whiteness["passed"] and v.cross_correlation["passed"]
    assert set(v.curves()) == {"compare", "validation_residuals"}
    assert v.to_dict()["prediction_horizon"] == 3
    assert split_record(1000, fraction=0.3) == 700 and split_record(1000, start=250) == 250


def test_two_input_record_is_identified_to_one_percent_per_coefficient():
    rng = np.random.default_rng(2)
    N = 20_000
    u = rng.standard_normal((N, 2))
    b1, b2 = np.array([1.0, 0.5]), np.array([-0.8, 0.3])
    y = scipy.signal.lfilter(np.r_[0.0, b1], A2, u[:, 0]) + scipy.signal.lfilter(np.r_[0, 0, b2], A2, u[:, 1])
    y += scipy.signal.lfilter([1.0], A2, 0.05 * rng.standard_normal(N))
    for method in ("exact", "levinson"):
        r = sysid.order_sweep(u, y, max_order=6, delay=[1, 2], method=method)
        assert r.selected_order == 2, method
        m = r.model
        np.testing.assert_allclose(m.a, A2, rtol=0.01)
        np.testing.assert_allclose(m.b, np.vstack([b1, b2]), rtol=0.01)
        assert m.delays == (1, 2) and m.std_errors["b"].shape == (2, 2)
        # the truth lies within 4 standard errors
        assert np.all(np.abs(m.b - np.vstack([b1, b2])) < 4 * m.std_errors["b"])
    # the exact loss per order is lstsq's on the common rows
    t0 = 6 + 1
    for n in (1, 3, 6):
        cols = []
        for k in range(1, n + 1):
            cols += [y[t0 - k : N - k], u[t0 - k : N - k, 0], u[t0 - 1 - k : N - 1 - k, 1]]
        Phi = np.column_stack(cols)
        res = y[t0:] - Phi @ np.linalg.lstsq(Phi, y[t0:], rcond=None)[0]
        rr = sysid.order_sweep(u, y, max_order=6, delay=[1, 2], detrend="none")
        assert rr.loss[n - 1] == pytest.approx(np.mean(res**2), rel=1e-9)


def test_fmls_with_several_inputs_is_accepted():
    # (accuracy and the LS bound of multi-input FMLS: sysid/tests/test_fmls.py)
    rng = np.random.default_rng(3)
    u = rng.standard_normal((500, 2))
    y = u[:, 0] + u[:, 1] + 0.1 * rng.standard_normal(500)
    r = sysid.order_sweep(u, y, estimator="fmls", max_order=3)
    assert r.estimator == "fmls" and r.model.b.shape == (2, r.selected_order)


def test_dead_time_of_five_samples_gives_delay_five_and_order_two():
    hits = 0
    for seed in range(20):
        rng = np.random.default_rng(100 + seed)
        u = rng.standard_normal(2000)
        y = _arx(u, np.r_[np.zeros(5), 1.0, 0.5], 0.2, rng)
        r = sysid.order_sweep(u, y, delay="auto")
        hits += r.delay == 5 and r.selected_order == 2
        assert r.delay_estimate.delays == (r.delay,)
    assert hits >= 19, hits
    # with the delay given by hand as 1, the leading zero coefficients are named
    rng = np.random.default_rng(7)
    u = rng.standard_normal(2000)
    r = sysid.order_sweep(u, _arx(u, np.r_[np.zeros(5), 1.0, 0.5], 0.2, rng), max_order=8, criterion="aic")
    assert any("delay is likely" in w for w in r.warnings), r.warnings
    # several inputs: each delay
    U = rng.standard_normal((4000, 2))
    y2 = _arx(U[:, 0], np.r_[0, 0, 1.0, 0.5], 0.1, rng) + _arx(U[:, 1], np.r_[np.zeros(7), -1.0], 0.0, rng)
    assert estimate_delay(U, y2).delays == (2, 7)


def _walk_through_record() -> tuple[np.ndarray, np.ndarray]:
    """The README's curl walk-through record (2000 samples, a second-order ARX system)."""
    rng = np.random.default_rng(0)
    u = rng.standard_normal(2000)
    e = 0.02 * rng.standard_normal(2000)
    y = np.zeros(2000)
    for k in range(2000):
        y[k] = 1.5 * y[k - 1] - 0.7 * y[k - 2] + u[k - 1] + 0.5 * u[k - 2] + e[k] if k >= 2 else e[k]
    return u, y


def test_walk_through_record_gives_no_warning_with_the_defaults():
    u, y = _walk_through_record()
    r = sysid.order_sweep(u, y, dt=0.01, max_order=8)
    assert r.warnings == () and r.selected_order == 2 and r.method == "exact"


SISO = {"ballbeam": (0, 1), "dryer": (0, 1), "exchanger": (1, 2), "flutter": (0, 1),
        "heating_system": (1, 2), "robot_arm": (0, 1)}


@pytest.mark.parametrize("name", list(SISO))
def test_default_method_loss_per_order_is_lstsq_on_daisy(name: str):
    X = np.loadtxt(DAISY / f"{name}.dat")
    u, y = X[:, SISO[name][0]], X[:, SISO[name][1]]
    n_max = 20
    r = sysid.order_sweep(u, y, max_order=n_max)
    ud, yd = u - u.mean(), y - y.mean()
    N, t0 = y.size, n_max
    ref = []
    for n in range(1, n_max + 1):
        Phi = np.column_stack([c for k in range(1, n + 1) for c in (yd[t0 - k : N - k], ud[t0 - k : N - k])])
        res = yd[t0:] - Phi @ np.linalg.lstsq(Phi, yd[t0:], rcond=None)[0]
        ref.append(np.mean(res**2))
    np.testing.assert_allclose(r.loss, ref, rtol=1e-8)


def test_an_unstable_selection_reports_no_fit_number():
    X = np.loadtxt(DAISY / "ballbeam.dat")  # an unstable plant: the sweep's pick is unstable too
    r = sysid.order_sweep(X[:, 0], X[:, 1], max_order=10)
    assert not r.model.is_stable
    assert r.to_dict()["model"]["fit_percent"] is None
    assert any("diverges" in w for w in r.warnings)
