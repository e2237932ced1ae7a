"""Tests of the LP check (paper 003) against simulated systems with known coefficients."""

from __future__ import annotations

import json
import sys
from math import factorial
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

import sysid
from sysid.integral_filters import cascade, default_bandwidth_hz, filtered_derivatives
from sysid.lad import lad
from sysid.lp_check import lp_check

_lp = sys.modules["sysid.lp_check"]  # the module (sysid.lp_check is also the function's name)

# --------------------------------------------------------------------------------------------------
# helpers

# Lightly damped second-order system with a zero: f_n = 1 Hz, zeta = 0.1, zero at s = -3 rad/s.
WN, ZETA, WZ = 2 * np.pi * 1.0, 0.1, 3.0
A_TRUE = np.array([1.0, 2 * ZETA * WN, WN**2])  # a_2, a_1, a_0
B0 = WN**2


def _b_true(sign: float = 1.0) -> np.ndarray:
    return np.array([B0, sign * B0 / WZ])  # b_0, b_1


def _record(N=2000, dt=0.02, seed=0, x0=None, b=None, fine=10):
    """Band-limited random input (white noise through a 3 Hz Butterworth), simulated on a 10x finer grid."""
    b = _b_true() if b is None else b
    rng = np.random.default_rng(seed)
    tf = np.arange(N * fine) * dt / fine
    bb, aa = signal.butter(4, 3.0, fs=fine / dt)
    uf = signal.lfilter(bb, aa, rng.standard_normal(tf.size))
    uf /= uf.std()
    _, yf, _ = signal.lsim((b[::-1], A_TRUE), uf, tf, X0=x0)
    return uf[::fine], yf[::fine]


def _noisy(y, level, seed):
    rng = np.random.default_rng(seed)
    return y + level * y.std() * rng.standard_normal(y.size)


def _max_rel_err(est_a, est_b, a, b):
    assert est_a.shape == a.shape and est_b.shape == b.shape, (est_a, est_b)
    return float(np.max(np.abs(np.concatenate([est_a / a, est_b / b]) - 1)))


def _paper_example():
    # 10 y''' + 30 y'' + 40 y' + 20 y = 10 u, unit step from rest; eq 12 with its constants exact.
    t = 0.2 * np.arange(25)
    y = 0.5 - np.exp(-t) + 0.5 * np.exp(-t) * (np.cos(t) - np.sin(t))
    return np.ones_like(t), y


# --------------------------------------------------------------------------------------------------
# the paper's example (Table 1)


def test_paper_solution_formula_matches_simulation():
    u, y = _paper_example()
    t = 0.2 * np.arange(25)
    _, y_sim = signal.step(([10.0], [10.0, 30.0, 40.0, 20.0]), T=t)
    np.testing.assert_allclose(y, y_sim, atol=1e-8)


def test_paper_p4_q0_detects_n3():
    u, y = _paper_example()
    res = lp_check(u, y, dt=0.2, p=4, q=0, b0=10.0)
    assert res.filter == "integral" and res.integration == "spline"
    assert res.detected_order == {"n": 3, "r": 0}
    assert res.order_too_low is False
    assert res.relative_magnitude["a"][0] <= 0.01 < res.relative_magnitude["a"][1]


def test_paper_p3_q2_detects_r0():
    u, y = _paper_example()
    res = lp_check(u, y, dt=0.2, p=3, q=2, b0=10.0)
    assert res.detected_order["r"] == 0
    assert res.detected_order["n"] == 3
    assert res.order_too_low is True  # a_3 is not zero: p = 3 cannot confirm n = 3


def test_paper_p3_q0_within_half_percent():
    u, y = _paper_example()
    res = lp_check(u, y, dt=0.2, p=3, q=0, b0=10.0)
    truth = np.array([10.0, 30.0, 40.0, 20.0])
    assert np.max(np.abs(res.a / truth - 1)) < 0.005
    np.testing.assert_allclose(res.b, [10.0])
    # the refit of the (4, 0) fit is this same (3, 0) fit
    res4 = lp_check(u, y, dt=0.2, p=4, q=0, b0=10.0)
    np.testing.assert_allclose(res4.refit.a, res.a, rtol=1e-9)
    # the trapezoid rule is the larger error (the paper's Table 1 is off by up to 1.6 %)
    trap = lp_check(u, y, dt=0.2, p=3, q=0, b0=10.0, integration="trapezoid")
    assert np.max(np.abs(trap.a / truth - 1)) > 0.02


def test_paper_nonnegative_standard_form():
    u, y = _paper_example()
    res = lp_check(u, y, dt=0.2, p=3, q=2, b0=10.0, nonnegative=True)
    assert np.all(res.a >= 0) and np.all(res.b >= 0)
    assert res.detected_order == {"n": 3, "r": 0}


# --------------------------------------------------------------------------------------------------
# long record: lightly damped system with a zero


def test_long_record_detects_2_1_and_refit_within_2_percent():
    u, y = _record(seed=0)
    yn = _noisy(y, 0.01, seed=100)
    res = lp_check(u, yn, dt=0.02, p=4, q=2, b0=B0)
    assert res.filter == "svf" and res.bandwidth_hz is not None
    assert res.detected_order == {"n": 2, "r": 1}
    assert res.order_too_low is False
    assert _max_rel_err(res.refit.a, res.refit.b, A_TRUE, _b_true()) < 0.02
    # modes: 1 Hz natural frequency, damping 0.1
    (mode,) = res.refit.modes
    assert mode.natural_frequency_hz == pytest.approx(1.0, rel=0.01)
    assert mode.damping_ratio == pytest.approx(0.1, rel=0.03)
    assert res.refit.dc_gain == pytest.approx(1.0, rel=0.01)
    assert res.refit.zeros[0].real == pytest.approx(-WZ, rel=0.02)
    assert res.refit.fit_percent > 95 and res.refit.stable


def test_plain_integration_drifts_on_the_long_record():
    u, y = _record(seed=0)
    yn = _noisy(y, 0.01, seed=100)
    res = lp_check(u, yn, dt=0.02, p=4, q=2, b0=B0, filter="integral")
    assert res.detected_order != {"n": 2, "r": 1}


def _spiked(y, yn, seed):
    rng = np.random.default_rng(seed)
    ys = yn.copy()
    idx = rng.choice(y.size, y.size // 100, replace=False)  # 1 % of the samples
    ys[idx] += 2 * y.std() * rng.choice([-1.0, 1.0], idx.size)
    return ys


def _ls_same_filtered_equation(u, y, dt, lam, order, n, r, b0):
    Zu, Zy = cascade(u, dt, order, lam), cascade(y, dt, order, lam)
    Dy, Du = filtered_derivatives(Zy, lam, order, n), filtered_derivatives(Zu, lam, order, r)
    X = np.column_stack([Dy[i] for i in range(n, -1, -1)] + [-Du[j] for j in range(1, r + 1)])
    th = np.linalg.lstsq(X, b0 * Du[0], rcond=None)[0]
    a = th[: n + 1] / lam ** np.arange(n, -1, -1)
    b = np.concatenate([[b0], th[n + 1 :] / lam ** np.arange(1, r + 1)])
    return a, b


# Issue 5's outlier check, over spike patterns fixed in advance (two input/noise records x 10 patterns,
# pattern seeds 0..9 and 1000..1009; not picked to pass). "Spikes of 2 standard deviations" is read as
# 2 x the standard deviation of the output (``_spiked``): the other reading, 2 x the 1 % noise's, makes
# spikes of 0.02 output std, which leave least squares within 0.2 % -- there is nothing for L1 to resist.
OUTLIER_RECORDS = ((0, 100), (1, 201))  # (input seed, noise seed)
OUTLIER_PATTERNS = 10


def _outlier_cases():
    for input_seed, noise_seed in OUTLIER_RECORDS:
        u, y = _record(seed=input_seed)
        yn = _noisy(y, 0.01, seed=noise_seed)
        for k in range(OUTLIER_PATTERNS):
            yield u, _spiked(y, yn, seed=1000 * input_seed + k)


def test_outliers_detect_2_1_at_default_zero_tol_and_refit_within_4_percent():
    """Over every spike pattern, (4, 2) detects (2, 1) at zero_tol = 0.01 and the refit is within 4 %.

    The size rule alone (relative_magnitude) misses the order on most patterns: the spikes push the
    over-parameterised a_3 (and b_2) to 1-5 % of the largest term, because near the lightly damped
    resonance a_3 s^3 ~ -a_3 w_n^2 s stands in for the damping term. Dropping them and re-solving raises
    the objective by only ~0.05 % of the largest term and ~1 % of the objective (zero rule 2).

    Least squares on the same filtered equation (SVF order p + 1 = 5, same bandwidth, the true order) is
    off by 13-27 % over 200 patterns (median 19 %, 36 % of the patterns above 20 %; worst coefficient b_1):
    it is the equation-error bias of the spikes' power (1 % of samples at 2 output std: a disturbance of
    0.2 output rms), so "more than 20 %" is not a property of every pattern at this spike size (at 3 output
    std the median is 36 %, all patterns > 30 %). Asserted: what holds over the patterns -- median LS
    error > 15 %, and on every pattern LS is more than 5 times the L1 refit error (the least ratio over 200
    patterns was 6.7). Figures: ``python -m sysid.tests.test_lp_check 40``.
    """
    l1, ls, size_rule_misses = [], [], 0
    for u, ys in _outlier_cases():
        res = lp_check(u, ys, dt=0.02, p=4, q=2, b0=B0)
        assert res.detected_order == {"n": 2, "r": 1}
        assert res.order_too_low is False
        rel_a, rel_b = res.relative_magnitude["a"], res.relative_magnitude["b"]
        size_rule_misses += bool(max(rel_a[0], rel_a[1], rel_b[2]) > res.zero_tol)
        l1.append(_max_rel_err(res.refit.a, res.refit.b, A_TRUE, _b_true()))
        a_ls, b_ls = _ls_same_filtered_equation(u, ys, 0.02, 2 * np.pi * res.bandwidth_hz, 5, 2, 1, B0)
        ls.append(_max_rel_err(a_ls, b_ls, A_TRUE, _b_true()))
    l1, ls = np.array(l1), np.array(ls)
    assert l1.max() < 0.04 and np.median(l1) < 0.02
    assert np.median(ls) > 0.15 and np.all(ls > 5 * l1)
    assert size_rule_misses >= len(l1) // 2  # rule 2 is what finds the order


def test_order_tests_objective_rise_is_bounded_by_the_dropped_terms():
    # Triangle inequality: dropping terms with the rest held raises mean |e| by at most their sizes, and
    # re-solving only lowers it; so rule 2's rise never exceeds the dropped terms' relative magnitudes.
    u, ys = next(_outlier_cases())
    res = lp_check(u, ys, dt=0.02, p=4, q=2, b0=B0)
    rel_a, rel_b = res.relative_magnitude["a"], res.relative_magnitude["b"]  # a_4..a_0, b_0..b_2
    assert len(res.order_tests) >= 3
    for t in res.order_tests:
        bound = rel_a[: 4 - t["n"]].sum() + rel_b[t["r"] + 1 :].sum()
        assert 0 <= t["rise_vs_largest_term"] <= bound + 1e-9
        rise_obj, rise_term = t["rise_vs_objective"], t["rise_vs_largest_term"]
        small = rise_obj <= _lp.NOISE_SHARE and rise_term <= _lp.TERM_SHARE
        ok = rise_term <= _lp.INTEGRATION_FLOOR or small
        assert t["zero"] is ok
    # the refit is the accepted candidate (2, 1), and its objective is an independent LAD solve's
    (t21,) = [t for t in res.order_tests if (t["n"], t["r"]) == (2, 1)]
    assert t21["zero"] and res.refit.objective == pytest.approx(t21["objective"], rel=1e-12)
    d = _lp._ct_data(u, ys, 0.02, 4, 2 * np.pi * res.bandwidth_hz, "spline", B0, False, False)
    X, target, *_ = _lp._ct_design(d, 2, 1)
    assert lad(X, target, method="primal").objective == pytest.approx(t21["objective"], rel=1e-8)
    assert res.to_dict()["order_tests"][0].keys() == t21.keys()


def test_paper_a3_is_small_but_not_noise():
    # Dropping the paper's real a_3 raises the objective by < 1 % of the largest term (a 2nd-order model
    # nearly fits 25 samples of a step response), but by thousands of times the objective of the exact
    # noise-free fit: rule 2's second bound keeps it.
    u, y = _paper_example()
    res = lp_check(u, y, dt=0.2, p=4, q=0, b0=10.0)
    assert res.detected_order == {"n": 3, "r": 0}
    (t20,) = [t for t in res.order_tests if (t["n"], t["r"]) == (2, 0)]
    assert t20["rise_vs_largest_term"] < 0.01 and t20["rise_vs_objective"] > 1000 and not t20["zero"]


def test_not_at_rest_estimate_within_3_percent_zero_is_not():
    u, y = _record(N=500, seed=0, x0=[0.3, -0.2])
    yn = _noisy(y, 0.01, seed=7)
    zero = lp_check(u, yn, dt=0.02, p=2, q=1, b0=B0, filter="svf", detrend="none", initial_conditions="zero")
    est = lp_check(u, yn, dt=0.02, p=2, q=1, b0=B0, filter="svf", initial_conditions="estimate")
    assert _max_rel_err(zero.a, zero.b, A_TRUE, _b_true()) > 0.03  # the (2, 1) fit itself
    assert _max_rel_err(est.refit.a, est.refit.b, A_TRUE, _b_true()) < 0.03
    assert est.initial_condition_terms is not None and est.initial_condition_terms.size == 2
    assert est.refit.fit_percent > zero.refit.fit_percent


def test_not_at_rest_plain_integration_noise_free():
    u, y = _record(N=300, seed=0, x0=[0.3, -0.2])
    est = lp_check(u, y, dt=0.02, p=2, q=1, b0=B0, initial_conditions="estimate")
    zero = lp_check(u, y, dt=0.02, p=2, q=1, b0=B0, detrend="none", initial_conditions="zero")
    assert est.filter == "integral" and est.detrend == "none"
    assert _max_rel_err(est.refit.a, est.refit.b, A_TRUE, _b_true()) < 1e-3
    assert np.max(np.abs(zero.a / A_TRUE - 1)) > 0.5
    # the simulated output includes the estimated free response
    assert est.refit.fit_percent > 99.5 and zero.refit.fit_percent < 50


def test_non_minimum_phase_zero_with_free_signs():
    b_nmp = _b_true(sign=-1.0)
    u, y = _record(seed=1, b=b_nmp)
    yn = _noisy(y, 0.01, seed=101)
    res = lp_check(u, yn, dt=0.02, p=4, q=2, b0=B0)
    assert res.detected_order == {"n": 2, "r": 1}
    assert res.refit.b[1] < 0
    assert _max_rel_err(res.refit.a, res.refit.b, A_TRUE, b_nmp) < 0.02
    assert res.refit.zeros[0].real == pytest.approx(WZ, rel=0.02)
    # the paper's standard form cannot represent it
    nn = lp_check(u, yn, dt=0.02, p=2, q=1, b0=B0, nonnegative=True)
    assert nn.b[1] >= 0 and nn.refit.fit_percent < res.refit.fit_percent - 10


# --------------------------------------------------------------------------------------------------
# discrete domain


def test_discrete_l1_arx_detects_order_with_outliers():
    rng = np.random.default_rng(3)
    N = 3000
    a = np.array([1.0, -1.5, 0.7])
    b = np.array([0.0, 1.0, 0.5])  # one sample delay: b_0 = 0
    u = rng.choice([-1.0, 1.0], N)
    e = 0.02 * rng.standard_normal(N)
    idx = rng.choice(N, N // 100, replace=False)  # 1 % impulsive equation errors of 100 sigma
    e[idx] += 2.0 * rng.choice([-1.0, 1.0], idx.size)
    y_out = signal.lfilter(b, a, u) + signal.lfilter([1.0], a, e)  # ARX: A y = B u + e
    res = lp_check(u, y_out, dt=0.1, p=4, q=3, domain="discrete")
    assert res.domain == "discrete" and res.filter is None
    assert res.detected_order == {"n": 2, "r": 2}
    assert res.order_too_low is False
    np.testing.assert_allclose(res.refit.a, a, atol=0.02)
    np.testing.assert_allclose(res.refit.b, b, atol=0.03)
    # least squares on the same ARX equation is noisier (the impulsive errors are heavy-tailed)
    X = np.column_stack([-y_out[2:-1], -y_out[1:-2], u[3:], u[2:-1], u[1:-2]])
    th = np.linalg.lstsq(X, y_out[3:], rcond=None)[0]
    err_ls = np.max(np.abs(np.concatenate([th[:2] - a[1:], th[2:] - b])))
    err_l1 = np.max(np.abs(np.concatenate([res.refit.a - a, res.refit.b - b])))
    assert err_l1 < err_ls / 2
    (mode,) = res.refit.modes
    s = np.log(np.roots(a)[0]) / 0.1
    assert mode.natural_frequency_hz == pytest.approx(abs(s) / (2 * np.pi), rel=0.02)


# --------------------------------------------------------------------------------------------------
# LAD: dual vs primal


@pytest.mark.parametrize("nonneg", [False, True, "mixed"])
def test_lad_dual_matches_primal(nonneg):
    rng = np.random.default_rng(11)
    N, k = 400, 6
    X = rng.standard_normal((N, k)) @ rng.standard_normal((k, k))
    theta = np.array([1.5, -2.0, 0.5, 0.0, 3.0, -1.0])
    r = X @ theta + rng.laplace(size=N)
    r[rng.choice(N, 8, replace=False)] += 30
    mask = np.array([True, False, True, False, True, False]) if nonneg == "mixed" else nonneg
    d = lad(X, r, nonnegative=mask)
    p = lad(X, r, nonnegative=mask, method="primal")
    assert d.method == "dual" and p.method == "primal"
    assert d.objective == pytest.approx(p.objective, rel=1e-10)
    np.testing.assert_allclose(d.coef, p.coef, atol=1e-8)
    # an independent check of optimality: no coordinate move lowers the objective
    for j in range(k):
        for step in (1e-4, -1e-4):
            th = d.coef.copy()
            th[j] += step
            if np.any(np.asarray(mask)) and np.broadcast_to(mask, (k,))[j] and th[j] < 0:
                continue
            assert np.abs(r - X @ th).sum() >= d.objective - 1e-9


def test_lad_globbing_is_exact():
    rng = np.random.default_rng(12)
    N, k = 12000, 8
    X = np.cumsum(rng.standard_normal((N, k)), axis=0)
    r = X @ rng.standard_normal(k) + 0.1 * rng.standard_normal(N)
    r[rng.choice(N, 100, replace=False)] += 20
    g = lad(X, r)  # above 6000 rows: globbing
    f = lad(X, r, glob=False)
    assert g.method == "dual+glob" and g.lp_rows < N
    assert g.objective == pytest.approx(f.objective, rel=1e-10)
    np.testing.assert_allclose(g.coef, f.coef, rtol=1e-7, atol=1e-9)


# --------------------------------------------------------------------------------------------------
# filters and integration


def test_cascade_integrates_cubics_exactly():
    dt = 0.2
    t = dt * np.arange(25)
    Z = cascade(t**3, dt, 4, 0.0)
    for j in range(1, 5):
        np.testing.assert_allclose(Z[j], 6 * t ** (3 + j) / factorial(3 + j), rtol=1e-12, atol=1e-12)


def test_svf_matches_closed_form():
    lam, dt = 3.0, 0.05
    t = dt * np.arange(200)
    Z = cascade(t, dt, 2, lam)  # (lam/(s+lam)) t = t - (1 - e^-lam t)/lam
    np.testing.assert_allclose(Z[1], t - (1 - np.exp(-lam * t)) / lam, atol=1e-13)
    # a smooth signal through (s/lam)^i (lam/(s+lam))^2, against lsim on a 50x finer grid
    x = np.sin(2 * t)
    D = filtered_derivatives(cascade(x, dt, 2, lam), lam, 2, 2)
    tf = np.linspace(0, t[-1], 50 * (t.size - 1) + 1)
    for i in range(3):
        num = np.zeros(i + 1)
        num[0] = lam ** (2 - i)
        _, ref, _ = signal.lsim((num, np.poly([-lam, -lam])), np.sin(2 * tf), tf)
        np.testing.assert_allclose(D[i], ref[::50], atol=2e-5)


def test_default_bandwidth_ignores_spikes():
    u, y = _record(seed=0)
    ys = _spiked(y, y, seed=1)
    bw, bws = default_bandwidth_hz(y, 0.02), default_bandwidth_hz(ys, 0.02)
    assert 1.0 < bw < 4.0 and abs(bws - bw) < 0.1 * bw


# --------------------------------------------------------------------------------------------------
# result document and curves, errors


def test_result_document_and_curves():
    u, y = _record(N=600, seed=2)
    res = lp_check(u, _noisy(y, 0.01, 3), dt=0.02, p=3, q=1, b0=B0)
    doc = res.to_dict()
    json.dumps(doc)
    for key in ("a", "b", "objective", "detected_order", "order_too_low", "refit", "integration", "filter"):
        assert key in doc
    assert set(doc["detected_order"]) == {"n", "r"}
    for key in ("a", "b", "objective", "poles", "zeros", "dc_gain", "modes", "fit_percent"):
        assert key in doc["refit"]
    assert len(doc["a"]) == 4 and len(doc["b"]) == 2
    assert res.time.shape == res.equation_error.shape == res.simulated_output.shape == (600,)
    np.testing.assert_array_equal(res.measured_output, _noisy(y, 0.01, 3))
    assert res.coefficient_labels == ["a3", "a2", "a1", "a0", "b0", "b1"]
    assert res.coefficients_overparameterised.shape == res.coefficients_refit.shape == (6,)
    # simulated output is scipy.signal.lsim of the refit model
    _, ref, _ = signal.lsim((res.refit.b[::-1], res.refit.a), u, res.time)
    np.testing.assert_allclose(res.simulated_output, ref)
    assert sysid.lp_check is lp_check


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"p": 2, "q": 3}, "q must not exceed p"),
        ({"p": 0, "q": 0}, r"p must be an integer in \[1, 12\]; got 0"),
        ({"p": 2.5, "q": 0}, "p must be an integer"),
        ({"p": 2.0, "q": 0}, r"p must be an integer in \[1, 12\]; got 2.0"),
        ({"p": True, "q": 0}, "p must be an integer"),
        ({"p": 2, "q": 1, "integration": "simpson38"}, "integration must be one of"),
        ({"p": 2, "q": 1, "initial_conditions": "guess"}, "initial_conditions must be one of"),
        ({"p": 2, "q": 1, "domain": "z"}, "domain must be one of"),
        ({"p": 2, "q": 1, "zero_tol": 1.5}, "zero_tol"),
        ({"p": 2, "q": 1, "b0": 0.0}, "b0"),
        ({"p": 2, "q": 1, "filter": "svf", "bandwidth_hz": 100.0}, r"bandwidth_hz must be .* \(0, 25\)"),
        ({"p": 2, "q": 1, "filter": "integral", "bandwidth_hz": 1.0}, "state-variable filter only"),
        ({"p": 2, "q": 1, "dt": -1.0}, "dt must be a finite number > 0; got -1.0"),
        ({"p": 2, "q": 1, "refit": 1}, "refit must be True or False; got 1"),
    ],
)
def test_bad_input_raises(kwargs, match):
    u, y = _record(N=300, seed=0)
    kw = {"dt": 0.02, **kwargs}
    with pytest.raises(ValueError, match=match):
        lp_check(u, y, **kw)


def test_bad_signals_raise():
    u, y = _record(N=300, seed=0)
    with pytest.raises(ValueError, match=r"y must have as many samples as u \(300\); got 299"):
        lp_check(u, y[:-1], dt=0.02, p=2, q=1)
    y_nan = y.copy()
    y_nan[17] = np.nan
    with pytest.raises(ValueError, match="y must be finite; got nan at sample 17"):
        lp_check(u, y_nan, dt=0.02, p=2, q=1)
    with pytest.raises(ValueError, match="too few"):
        lp_check(u[:10], y[:10], dt=0.02, p=4, q=2)
    with pytest.raises(ValueError, match="y must vary"):
        lp_check(u, np.ones_like(y), dt=0.02, p=2, q=1)
    with pytest.raises(ValueError, match="the discrete domain takes one input; got 2"):
        lp_check(np.c_[u, u], y, dt=0.02, p=2, q=1, domain="discrete")
    with pytest.raises(ValueError, match=r"q must hold one order per input \(2\); got 3"):
        lp_check(np.c_[u, u], y, dt=0.02, p=2, q=[1, 1, 1])
    with pytest.raises(ValueError, match="at least one input's b_0"):
        lp_check(np.c_[u, u], y, dt=0.02, p=2, q=1, b0=[None, None])
    with pytest.raises(ValueError, match="input 1 of u is zero everywhere"):
        lp_check(np.c_[u, 0 * u], y, dt=0.02, p=2, q=1)


# --------------------------------------------------------------------------------------------------
# figures for docs/lp_check.md: python -m sysid.tests.test_lp_check [patterns per record]


def outlier_figures(patterns: int = 40, records: int = 5) -> dict[str, float]:
    """The outlier check over ``records`` input/noise realisations x ``patterns`` spike patterns.

    "Before" is the size rule alone (the over-parameterised fit is the same, so its relative_magnitude
    gives the pre-rule-2 detection in the same run).
    """
    l1, ls, hits, size_hits = [], [], 0, 0
    for input_seed in range(records):
        u, y = _record(seed=input_seed)
        yn = _noisy(y, 0.01, seed=100 if input_seed == 0 else 200 + input_seed)
        for k in range(patterns):
            ys = _spiked(y, yn, seed=1000 * input_seed + k)
            res = lp_check(u, ys, dt=0.02, p=4, q=2, b0=B0)
            rel_a, rel_b = res.relative_magnitude["a"], res.relative_magnitude["b"]
            size_hits += bool(max(rel_a[0], rel_a[1], rel_b[2]) <= res.zero_tol)
            a_ls, b_ls = _ls_same_filtered_equation(u, ys, 0.02, 2 * np.pi * res.bandwidth_hz, 5, 2, 1, B0)
            ls.append(_max_rel_err(a_ls, b_ls, A_TRUE, _b_true()))
            if res.detected_order == {"n": 2, "r": 1}:
                hits += 1
                l1.append(_max_rel_err(res.refit.a, res.refit.b, A_TRUE, _b_true()))
    n, l1, ls = records * patterns, np.array(l1), np.array(ls)
    q = np.quantile
    print(f"{n} records ({records} input/noise realisations x {patterns} spike patterns), zero_tol = 0.01")
    print(f"detected (2, 1): {hits}/{n} (size rule alone, as before rule 2: {size_hits}/{n})")
    print(f"L1 refit max rel. error: median {np.median(l1):.4f}, 95 % {q(l1, 0.95):.4f}, max {l1.max():.4f}")
    print(
        f"LS, same filtered equation: min {ls.min():.3f}, 5 % {q(ls, 0.05):.3f}, median {np.median(ls):.3f},"
        f" 95 % {q(ls, 0.95):.3f}, max {ls.max():.3f}; share > 20 %: {np.mean(ls > 0.2):.2f}"
    )
    return {
        "detected": hits / n,
        "size_rule": size_hits / n,
        "l1_max": float(l1.max()),
        "ls_median": float(np.median(ls)),
    }


def detection_sweep(seeds: int = 10) -> None:
    """Detection rate over records of other systems and noise levels (no spikes): where the zero test is
    right and where not (docs/lp_check.md). Band-limited input as in ``_record``; output noise in % of the
    output std; the wanted order is the true one."""
    w2 = [1.0, 2 * ZETA * WN, WN**2]
    cases = [
        *[
            (f"2nd, zero -3, noise {lv:g} %", w2, [B0 / WZ, B0], 0.02, lv, 4, 2, (2, 1))
            for lv in (0, 1, 5, 10)
        ],
        ("2nd, far zero -30, noise 5 %", w2, [B0 / 30, B0], 0.02, 5, 4, 2, (2, 1)),
        ("3rd (pole -20), noise 1 %", np.polymul([1, 20.0], w2), [20 * B0], 0.02, 1, 5, 2, (3, 0)),
        ("3rd (pole -20), noise 5 %", np.polymul([1, 20.0], w2), [20 * B0], 0.02, 5, 5, 2, (3, 0)),
        ("3rd (pole -3), noise 1 %", np.polymul([1, 3.0], w2), [3 * B0], 0.02, 1, 5, 2, (3, 0)),
    ]
    for name, a, b_desc, dt, level, p, q, want in cases:
        hits = {}
        for seed in range(seeds):
            rng = np.random.default_rng(seed)
            tf = np.arange(20000) * dt / 10
            bb, aa = signal.butter(4, 3.0, fs=10 / dt)
            uf = signal.lfilter(bb, aa, rng.standard_normal(tf.size))
            uf /= uf.std()
            _, yf, _ = signal.lsim((b_desc, a), uf, tf)
            u, y = uf[::10], yf[::10]
            y = y + level / 100 * y.std() * rng.standard_normal(y.size)
            res = lp_check(u, y, dt=dt, p=p, q=q, b0=float(b_desc[-1]))
            key = (res.detected_order["n"], res.detected_order["r"])
            hits[key] = hits.get(key, 0) + 1
        print(f"{name:<30} (p, q) = ({p}, {q}), want {want}: {hits.get(want, 0)}/{seeds}  {hits}")


if __name__ == "__main__":
    if sys.argv[1:2] == ["sweep"]:
        detection_sweep(int(sys.argv[2]) if len(sys.argv) > 2 else 10)
    else:
        outlier_figures(int(sys.argv[1]) if len(sys.argv) > 1 else 40)


# --------------------------------------------------------------------------------------------------
# issue 13: both p and q above the truth, offsets, short records, warnings (the whole accuracy table is
# bench/lp_check_orders.py; this is a representative subset of its cells and seeds)


def _orders_bench():
    import importlib.util

    path = Path(__file__).resolve().parents[2] / "bench" / "lp_check_orders.py"
    spec = importlib.util.spec_from_file_location("lp_check_orders", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize(
    ("system", "p", "q", "noise"),
    [("S3", 6, 3, 0.0), ("S3", 8, 4, 0.05), ("S2z", 8, 4, 0.0), ("S2z", 6, 3, 0.01)],
)
def test_both_orders_too_high_find_the_true_order(system, p, q, noise):
    bench = _orders_bench()
    truth = bench.SYSTEMS[system][1]
    for seed in range(2):
        u, y = bench.record(system, seed, noise)
        res = lp_check(u, y, dt=bench.DT, p=p, q=q, b0=bench.b0_of(system))
        assert (res.detected_order["n"], res.detected_order["r"]) == truth
        assert res.order_too_low is False and res.refit.stable and res.warnings == ()
        assert res.refit.fit_percent > 100 * (1 - 2 * noise) - 1


def test_order_too_low_means_raising_p_and_q_finds_the_order():
    bench = _orders_bench()
    u, y = bench.record("S3", 0, 0.01)
    low = lp_check(u, y, dt=bench.DT, p=2, q=1, b0=bench.b0_of("S3"))
    assert low.order_too_low and any("raise p" in w for w in low.warnings)
    high = lp_check(u, y, dt=bench.DT, p=4, q=2, b0=bench.b0_of("S3"))
    assert high.order_too_low is False and high.detected_order == {"n": 3, "r": 0}


def _daisy(name):
    root = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
    return np.loadtxt(root / "daisy" / f"{name}.dat")


def test_solver_trouble_on_a_long_plain_integral_is_gone():
    # 400 samples of 2 s integrated 4 times: |target| ~ 1e7, which made HiGHS' dual simplex give up
    # ("numerical difficulties") before lad scaled the right-hand side.
    h = _daisy("heating_system")
    res = lp_check(h[:400, 1], h[:400, 2], dt=2.0, p=4, q=2)
    assert res.filter == "integral" and res.detrend == "mean" and res.refit is not None


def test_offsets_warn_without_detrend_and_are_put_back():
    u, y = _record(N=600, seed=0)
    res = lp_check(u + 3.0, y + 10.0, dt=0.02, p=3, q=1, b0=B0, detrend="none")
    assert any("does not start at rest" in w for w in res.warnings)
    det = lp_check(u + 3.0, y + 10.0, dt=0.02, p=3, q=1, b0=B0)
    assert det.detrend == "mean" and det.offsets["y"] == pytest.approx(np.mean(y) + 10.0)
    assert det.to_dict()["warnings"] == list(det.warnings)
    # the simulated curve is of the raw record: the offsets are put back
    assert np.mean(det.simulated_output) == pytest.approx(np.mean(y) + 10.0, rel=0.05)


@pytest.mark.parametrize("domain", ["continuous", "discrete"])
def test_progress_reports_every_order_test(domain):
    rng = np.random.default_rng(2)
    u = rng.standard_normal(600)
    y = signal.lfilter([0, 1.0, 0.5], [1, -1.5, 0.7], u)
    seen = []
    res = lp_check(u, y, dt=0.01, p=4, q=3, domain=domain, progress=lambda f, s: seen.append((f, s)))
    fractions = [f for f, _ in seen]
    assert fractions == sorted(fractions) and fractions[0] > 0 and fractions[-1] < 1
    tests = [s for _, s in seen if s.startswith("testing order")]
    assert len(tests) == len(res.order_tests) >= 1  # one report per LP solved for the zero test
    assert seen[-1][1].startswith("refitting at the detected order")


def test_heating_system_short_record_is_first_order():
    # 400 samples: plain integration; the record starts in a transient (not at rest), so auto detrends by
    # the mean and estimates the initial state. Reference: OE(1) converted to continuous time, -0.0159.
    h = _daisy("heating_system")
    res = lp_check(h[:400, 1], h[:400, 2], dt=2.0, p=3, q=1)
    assert res.filter == "integral" and res.initial_conditions == "estimate"
    assert res.detected_order["n"] == 1 and res.refit.stable
    assert res.refit.poles[0].real == pytest.approx(-0.0159, rel=0.1)
    assert res.refit.fit_percent > 80


def test_cascaded_tanks_raw_offsets_do_not_become_dynamics():
    root = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "benchmarks"
    d = np.genfromtxt(root / "dataBenchmark.csv", delimiter=",", skip_header=1, usecols=(0, 2))
    res = lp_check(d[:, 0], d[:, 1], dt=4.0, p=4, q=2)
    assert res.detrend == "mean" and res.detected_order in ({"n": 2, "r": 0}, {"n": 2, "r": 1})
    assert np.all(np.abs(res.refit.poles.imag) == 0) and res.refit.stable
    assert res.refit.dc_gain == pytest.approx(4.8, rel=0.1)
    assert res.refit.fit_percent > 65 and res.warnings == ()
    raw = lp_check(d[:, 0], d[:, 1], dt=4.0, p=4, q=2, detrend="none")
    assert any("does not start at rest" in w for w in raw.warnings)


def test_refit_exports_to_scipy_and_reproduces_the_simulated_curve():
    u, y = _record(N=1000, seed=3)
    res = lp_check(u + 1.0, _noisy(y, 0.01, 4) + 2.0, dt=0.02, p=4, q=2, b0=B0)
    sys_ = res.refit.to_scipy()
    assert isinstance(sys_, signal.lti)
    _, y_sim, _ = signal.lsim(sys_, u + 1.0 - res.offsets["u"], res.time)
    np.testing.assert_allclose(y_sim + res.offsets["y"], res.simulated_output, rtol=1e-6, atol=1e-9)
    t, ystep = res.refit.step_response(np.linspace(0, 30, 3001))
    assert ystep[-1] == pytest.approx(res.refit.dc_gain, rel=1e-3)  # settled: the DC gain
    _, h = res.refit.impulse_response(t)
    from scipy.integrate import cumulative_trapezoid

    np.testing.assert_allclose(cumulative_trapezoid(h, t, initial=0), ystep, atol=1e-3)  # step = int impulse
    # discrete domain: a dlti whose dlsim is the refit's lfilter simulation
    dres = lp_check(u, y, dt=0.02, p=2, q=1, domain="discrete")
    dsys = dres.refit.to_scipy()
    assert isinstance(dsys, signal.dlti) and dsys.dt == 0.02
    _, yd = signal.dlsim(dsys, u)
    np.testing.assert_allclose(yd[:, 0], dres.simulated_output, rtol=1e-8, atol=1e-10)
    _, ydstep = dres.refit.step_response(50)
    assert ydstep.shape == (50,)


def test_two_inputs_known_system():
    # y = G1 u1 + G2 u2 with a common denominator: G1 = B0 (1 + s/WZ) / A, G2 = (20 - 5 s) / A; b0 fixes
    # the first input's b_0 (the normalisation), the second input's b_0 is estimated.
    rng = np.random.default_rng(5)
    dt, N, fine = 0.02, 2000, 10
    tf = np.arange(N * fine) * dt / fine
    bb, aa = signal.butter(4, 3.0, fs=fine / dt)
    uf = signal.lfilter(bb, aa, rng.standard_normal((2, tf.size)), axis=1)
    uf /= uf.std(axis=1, keepdims=True)
    b2 = np.array([20.0, -5.0])
    y = signal.lsim((_b_true()[::-1], A_TRUE), uf[0], tf)[1] + signal.lsim((b2[::-1], A_TRUE), uf[1], tf)[1]
    U, y = uf[:, ::fine].T, _noisy(y[::fine], 0.01, 6)
    res = lp_check(U, y, dt=dt, p=4, q=[2, 2], b0=B0)
    assert res.detected_order == {"n": 2, "r": [1, 1]} and res.order_too_low is False
    assert res.q == [2, 2] and res.b0 == [B0, None] and len(res.b) == 2
    ref = res.refit
    assert np.max(np.abs(ref.a / A_TRUE - 1)) < 0.02
    np.testing.assert_allclose(ref.b[0], _b_true(), rtol=0.02)
    np.testing.assert_allclose(ref.b[1], b2, rtol=0.03)
    assert ref.fit_percent > 95
    assert res.coefficient_labels[5:] == [f"u{k}.b{j}" for k in (0, 1) for j in range(3)]
    # the exported models (one lti per input) reproduce the simulated curve
    systems = ref.to_scipy()
    sim = sum(signal.lsim(sk, U[:, k] - res.offsets["u"][k], res.time)[1] for k, sk in enumerate(systems))
    np.testing.assert_allclose(sim + res.offsets["y"], res.simulated_output, rtol=1e-6, atol=1e-9)
    t, steps = ref.step_response(np.linspace(0, 30, 1501))
    np.testing.assert_allclose(steps[-1], ref.dc_gain, rtol=1e-3)
    assert json.loads(json.dumps(res.to_dict()))["detected_order"]["r"] == [1, 1]


# --------------------------------------------------------------------------------------------------
# issue 13, speed: rejected candidates settled by a weak-duality bound, the refit simulated by lfilter


@pytest.mark.parametrize("nonnegative", [False, True])
def test_lad_lower_bound_is_below_the_optimum_and_close_to_it(nonnegative):
    rng = np.random.default_rng(5)
    for trial in range(6):
        N, k = 400, 2 + trial
        X = rng.standard_normal((N, k)) * np.logspace(0, 3, k)  # unequal column scales
        theta = rng.uniform(0.5, 2.0, k) / np.logspace(0, 3, k)
        # a model error (a column the fit lacks) plus heavy-tailed noise
        r = X @ theta + 0.8 * np.sin(np.arange(N) / 7.0) + 0.1 * rng.laplace(size=N)
        best = lad(X, r, nonnegative=nonnegative, method="primal").objective
        low = _lp.lad_lower_bound(X, r)
        assert 0.7 * best <= low <= best * (1 + 1e-12)
    # an exact fit: the bound (like the optimum) is zero
    assert _lp.lad_lower_bound(X, X @ theta) == pytest.approx(0.0, abs=1e-9 * np.abs(X @ theta).sum())


@pytest.mark.parametrize(("system", "p", "q", "noise"), [("S3", 6, 3, 0.01), ("S2z", 8, 4, 0.0)])
def test_duality_bound_rejects_exactly_the_candidates_the_lps_reject(system, p, q, noise):
    # the step-down with the bound and with an LP for every candidate: the same candidates, decisions
    # and detected order; each bound is below the candidate's LP objective
    bench = _orders_bench()
    u, y = bench.record(system, 0, noise)
    lam = 2 * np.pi * default_bandwidth_hz(y, bench.DT)
    d = _lp._ct_data(u, y, bench.DT, p, lam, "spline", (bench.b0_of(system),), False, False)
    over = _lp._fit_ct(d, p, (q,))

    def fit(nc, rc):
        return _lp._fit_ct(d, nc, rc, same_rows=True)

    def bound(nc, rc):
        return _lp.lad_lower_bound(*_lp._ct_design(d, nc, rc, same_rows=True)[:2])

    n_lp, r_lp, tests_lp, fits_lp = _lp._detect_order(over, fit, p, (q,), 0.01, proper=True)
    n_b, r_b, tests_b, fits_b = _lp._detect_order(over, fit, p, (q,), 0.01, proper=True, bound=bound)
    assert (n_b, r_b) == (n_lp, r_lp) == (bench.SYSTEMS[system][1][0], (bench.SYSTEMS[system][1][1],))
    assert [(t["n"], t["r"], t["zero"]) for t in tests_b] == [(t["n"], t["r"], t["zero"]) for t in tests_lp]
    by_bound = [t for t in tests_b if t["settled_by"] == "duality_bound"]
    assert by_bound and all(not t["zero"] and t["objective"] is None for t in by_bound)
    for tb, tl in zip(tests_b, tests_lp, strict=True):
        assert tl["settled_by"] == "lp" and tl["objective_lower_bound"] is None
        if tb["settled_by"] == "duality_bound":
            assert 0.5 * tl["objective"] < tb["objective_lower_bound"] <= tl["objective"]
            assert tb["rise_vs_largest_term"] <= tl["rise_vs_largest_term"]
        else:
            assert tb["objective"] == tl["objective"]
    assert len(fits_b) == len(fits_lp) - len(by_bound)  # one LP fewer per bound-settled candidate


def test_foh_simulation_matches_lsim_at_high_order():
    # the refit's simulation (first-order hold run by lfilter in Schur coordinates) against lsim, up to
    # order 12 with clustered lightly damped poles (the transfer-function form overflows from order 8)
    rng = np.random.default_rng(1)
    dt, N = 0.01, 3000
    u = signal.lfilter(*signal.butter(4, 0.1), rng.standard_normal(N))
    t = dt * np.arange(N)
    clustered = np.concatenate([-0.3 + 1j * np.arange(1, 7), -0.3 - 1j * np.arange(1, 7)])
    cases = [
        ([3.0], [2.0]),  # static
        ([1.0, 2.0], [1.0, 0.5, 4.0]),
        ([0.5, 1.0, 2.0, 3.0], np.poly(-np.linspace(0.5, 3.0, 8))),  # proper numerator degree 3
        ([1.0, 2.0, 3.0], np.poly(clustered).real),
        (np.poly([-1.0, -2.0]), np.poly([-1.5, -3.0])),  # biproper: a direct term
    ]
    for num, den in cases:
        ref = signal.lsim((num, den), u, t)[1]
        got = _lp._simulate_foh(np.asarray(num, float), np.asarray(den, float), u, dt)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-10 * np.abs(ref).max())


def test_duality_bound_keeps_the_discrete_step_down():
    from sysid.arx import regressor_matrix

    rng = np.random.default_rng(4)
    u = rng.standard_normal(1500)
    y = signal.lfilter([0.0, 1.0, 0.5], [1.0, -1.5, 0.7], u) + 0.02 * rng.standard_normal(1500)
    p, q = 5, 4
    over = _lp._fit_dt(u, y, p, q, False)

    def fit(nc, rc):
        return _lp._fit_dt(u, y, nc, rc[0], False, first_row=p)

    def bound(nc, rc):
        return _lp.lad_lower_bound(regressor_matrix(u, y, nc, rc[0] + 1, 0, p), y[p:])

    got_lp = _lp._detect_order(over, fit, p, (q,), 0.01, proper=False)
    got_b = _lp._detect_order(over, fit, p, (q,), 0.01, proper=False, bound=bound)
    assert got_b[:2] == got_lp[:2] == (2, (2,))  # b = [0, 1, 0.5]: b_0 .. b_2
    assert [(t["n"], t["r"], t["zero"]) for t in got_b[2]] == [(t["n"], t["r"], t["zero"]) for t in got_lp[2]]
    assert any(t["settled_by"] == "duality_bound" for t in got_b[2])
    res = lp_check(u, y, dt=0.01, p=p, q=q, domain="discrete")
    assert res.detected_order == {"n": 2, "r": 2}
    np.testing.assert_allclose(res.refit.a, [1.0, -1.5, 0.7], atol=0.01)
