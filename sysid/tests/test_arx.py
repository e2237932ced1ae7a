"""ArxModel: poles, zeros, gain, modes, residuals, simulation and frequency response against truth."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.signal

from sysid.arx import ArxModel, fit_diagnostics
from sysid.correlation import (
    autocorrelation,
    cross_correlation_test,
    lagged_products,
    ljung_box,
    residual_tests_inputs,
    welch_spectra,
)


def _second_order(dt: float = 0.01) -> ArxModel:
    # A = 1 - 1.5 q^-1 + 0.7 q^-2, B = 1 + 0.5 q^-1 (the FMLS paper's example)
    return ArxModel(order=2, a=np.array([1.0, -1.5, 0.7]), b=np.array([1.0, 0.5]), delay=1, loss=0.1, dt=dt)


def test_poles_zeros_gain_and_modes():
    m = _second_order(dt=0.01)
    p = np.sort_complex(m.poles)
    r, th = np.sqrt(0.7), np.arccos(1.5 / (2 * np.sqrt(0.7)))
    np.testing.assert_allclose(p, np.sort_complex(r * np.exp([-1j * th, 1j * th])), atol=1e-12)
    np.testing.assert_allclose(m.zeros, [-0.5], atol=1e-12)
    assert m.dc_gain == pytest.approx(1.5 / 0.2)
    (mode,) = m.modes
    s = np.log(r * np.exp(1j * th)) / 0.01
    assert mode.frequency_hz == pytest.approx(s.imag / (2 * np.pi))
    assert mode.damping_ratio == pytest.approx(-s.real / abs(s))
    assert m.is_stable


def test_residuals_of_noise_free_data_vanish_and_equal_equation_error():
    rng = np.random.default_rng(1)
    m = ArxModel(order=2, a=[1.0, -1.5, 0.7], b=[0.0, 1.0, 0.5], delay=2, dt=1.0)
    u = rng.standard_normal(300)
    e = 0.1 * rng.standard_normal(300)
    # y(t) = 1.5 y(t-1) - 0.7 y(t-2) + u(t-3) + 0.5 u(t-4) + e(t), by an explicit loop
    y = np.zeros(300)
    for t in range(300):
        y[t] = e[t]
        y[t] += 1.5 * y[t - 1] if t >= 1 else 0.0
        y[t] -= 0.7 * y[t - 2] if t >= 2 else 0.0
        y[t] += u[t - 3] if t >= 3 else 0.0
        y[t] += 0.5 * u[t - 4] if t >= 4 else 0.0
    assert m.initial_samples == 4
    np.testing.assert_allclose(m.one_step_residuals(u, y), e[4:], atol=1e-12)
    np.testing.assert_allclose(m.predict(u, y)[4:], y[4:] - e[4:], atol=1e-12)


def test_simulate_from_rest_and_from_initial_outputs():
    rng = np.random.default_rng(2)
    m = _second_order()
    u = rng.standard_normal(400)
    y = np.zeros(400)
    for t in range(400):
        y[t] = (1.5 * y[t - 1] - 0.7 * y[t - 2] if t >= 2 else (1.5 * y[0] if t == 1 else 0.0))
        y[t] += (u[t - 1] if t >= 1 else 0.0) + (0.5 * u[t - 2] if t >= 2 else 0.0)
    np.testing.assert_allclose(m.simulate(u), y, atol=1e-10)
    # started mid-record from two measured outputs, the run continues the same trajectory
    np.testing.assert_allclose(m.simulate(u[100:], y0=y[100:102]), y[100:], atol=1e-9)


def test_initial_state_is_lfiltic():
    from sysid.arx import _initial_state

    rng = np.random.default_rng(18)
    for n in (1, 2, 7, 20):
        # as simulate calls it: b with the delay's zeros, one input's or no past outputs, short past inputs
        for M, N, n_y, n_u in ((n + 1, n, n, n), (n, n, 0, n), (n + 3, n, n, 1), (0, n, n, 0)):
            b, a = rng.standard_normal(M + 1), np.r_[1.0, rng.standard_normal(N)]
            y, u = rng.standard_normal(n_y), rng.standard_normal(n_u)
            np.testing.assert_array_equal(_initial_state(b, a, y, u), scipy.signal.lfiltic(b, a, y, u))


def test_direct_calls_are_the_library_functions_bit_for_bit():
    """What the diagnostics call without the public wrappers gives those functions' numbers exactly."""
    import scipy.linalg

    from sysid.arx import _lfilter, _std, _time_axis
    from sysid.correlation import _solve_symmetric_toeplitz

    rng = np.random.default_rng(19)
    for na, nb, n in ((0, 3, 50), (1, 1, 1), (2, 3, 1000), (8, 9, 4096)):
        b, a, x = rng.standard_normal(nb), np.r_[1.0, rng.standard_normal(na)], rng.standard_normal(n)
        assert _lfilter(b, a, x).tobytes() == scipy.signal.lfilter(b, a, x).tobytes()
        zi = rng.standard_normal(max(na, nb - 1))
        for got, ref in zip(_lfilter(b, a, x, zi), scipy.signal.lfilter(b, a, x, zi=zi), strict=True):
            assert got.tobytes() == ref.tobytes()
    for x in (rng.standard_normal(10_001) * 1e-3 + 7.0, np.array([2.5]), np.array([1.0, np.nan])):
        assert np.array_equal(_std(x), float(np.std(x)), equal_nan=True)
    for t0, dt, n in ((0.0, 0.01, 10_000), (-3.25, 1 / 3, 777), (1e9, 1e-7, 5)):
        assert _time_axis(t0, dt, n).tobytes() == (t0 + dt * np.arange(n)).tobytes()
    for k in (1, 26, 101):
        c = np.r_[1.0, 0.9 ** np.arange(1, k)] * (1 + 0.01 * rng.standard_normal(k))
        c[0] = 1.0
        rhs = rng.standard_normal(k)
        ref = scipy.linalg.solve_toeplitz(c, rhs, check_finite=False)
        assert _solve_symmetric_toeplitz(c, rhs).tobytes() == ref.tobytes()
    # the Welch segments of a strided record (one input of several) are those of its contiguous copy
    U = rng.standard_normal((3000, 2))
    for got, ref in zip(welch_spectra(U[:, 0], U[:, 1], 256, 0.1),
                        welch_spectra(U[:, 0].copy(), U[:, 1].copy(), 256, 0.1), strict=True):
        assert got.tobytes() == ref.tobytes()


def test_frequency_response_matches_direct_evaluation():
    m = ArxModel(order=2, a=[1.0, -1.5, 0.7], b=[1.0, 0.5], delay=3, dt=0.5)
    f = np.linspace(0, 1.0, 7)  # up to Nyquist 1 Hz
    z1 = np.exp(-2j * np.pi * f * 0.5)  # z^-1
    h = z1**3 * (1.0 + 0.5 * z1) / (1 - 1.5 * z1 + 0.7 * z1**2)
    np.testing.assert_allclose(m.frequency_response(f), h, rtol=1e-12)
    assert m.frequency_response([0.0])[0].real == pytest.approx(m.dc_gain)


def test_to_dict_is_json_and_model_is_immutable():
    m = ArxModel(order=1, a=[1.0, -0.5], b=[2.0], delay=1)
    d = m.to_dict()
    assert json.loads(json.dumps(d)) == {"order": 1, "a": [1.0, -0.5], "b": [2.0], "delay": 1,
                                         "loss": None, "dt": 1.0, "n_inputs": 1, "u_offset": 0.0,
                                         "y_offset": 0.0}
    with pytest.raises(ValueError):
        m.a[0] = 3.0
    with pytest.raises(AttributeError):
        m.order = 3  # type: ignore[misc]
    with pytest.raises(ValueError, match="starting with 1"):
        ArxModel(order=1, a=[2.0, 1.0], b=[1.0], delay=1)


# --------------------------------------------------------------------------------------------------
# correlation helpers behind the diagnostics (sysid.correlation)
def test_lagged_products_match_plain_dot_products():
    rng = np.random.default_rng(4)
    for L, K in ((1000, 7), (37, 20), (5, 9), (70_001, 21), (3000, 400), (300, 600)):
        X = rng.standard_normal((2, L))
        C = lagged_products(X, K)
        for p in range(2):
            for q in range(2):
                ref = [X[p, k:] @ X[q, : L - k] if k < L else 0.0 for k in range(K + 1)]
                np.testing.assert_allclose(C[p, q], ref, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize(("n", "nperseg"), [(20_000, 512), (300_001, 16)])  # one batch / three batches
def test_welch_spectra_match_scipy(n, nperseg):
    rng = np.random.default_rng(5)
    u = rng.standard_normal(n) + 0.5
    y = scipy.signal.lfilter([0, 1, 0.5], [1, -1.5, 0.7], u) + rng.standard_normal(u.size)
    f, Puu, Pyy, Puy = welch_spectra(u, y, nperseg, 0.01)
    f2, Puy2 = scipy.signal.csd(u, y, fs=100.0, nperseg=nperseg)
    _, Puu2 = scipy.signal.welch(u, fs=100.0, nperseg=nperseg)
    _, Pyy2 = scipy.signal.welch(y, fs=100.0, nperseg=nperseg)
    np.testing.assert_allclose(f, f2)
    np.testing.assert_allclose(Puy, Puy2, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(Puu, Puu2, rtol=1e-10)
    np.testing.assert_allclose(Pyy, Pyy2, rtol=1e-10)


def test_residual_tests_have_their_nominal_size_and_detect_dependence():
    rng = np.random.default_rng(6)
    n, reps = 2000, 300
    rej_lb = rej_cc = 0
    for _ in range(reps):
        e = rng.standard_normal(n)
        u = scipy.signal.lfilter([1.0], [1, -0.9], rng.standard_normal(n))  # coloured input
        rej_lb += not ljung_box(autocorrelation(e, 25), n, 25, alpha=0.05)["passed"]
        rej_cc += not cross_correlation_test(e, u, 25, alpha=0.05)[0]["passed"]
    # 5 % tests: rejection counts within binomial(300, 0.05) +- 3 sd (15 +- 11)
    assert 4 <= rej_lb <= 27, rej_lb
    assert 4 <= rej_cc <= 27, rej_cc
    # dependence is detected
    u = rng.standard_normal(n)
    e = rng.standard_normal(n) + 0.2 * np.r_[0.0, 0.0, u[:-2]]
    res, rho = cross_correlation_test(e, u, 25)
    assert not res["passed"] and np.argmax(np.abs(rho)) == 2
    ar = scipy.signal.lfilter([1.0], [1, -0.3], rng.standard_normal(n))
    assert not ljung_box(autocorrelation(ar, 25), n, 25)["passed"]


@pytest.mark.parametrize("n", [3000, 70_001])  # lags by dot products (record in cache) / blocked products
def test_residual_tests_match_a_direct_computation(n):
    import scipy.linalg
    import scipy.stats

    rng = np.random.default_rng(16)
    U = np.vstack([rng.standard_normal(n), scipy.signal.lfilter([1.0], [1, -0.8], rng.standard_normal(n))])
    e = rng.standard_normal(n) + 0.05 * np.r_[0.0, U[1, :-1]] + 0.3
    L = 12
    t = residual_tests_inputs(e, U, L, alpha=0.05)

    def sums(a, b):  # sum_{s >= k} a(s) b(s - k) of the centred records
        a, b = a - a.mean(), b - b.mean()
        return np.array([np.sum(a[k:] * b[: n - k]) for k in range(L + 1)])

    ree = sums(e, e)
    acf = ree / ree[0]
    np.testing.assert_allclose(t["acf"], acf, rtol=1e-12, atol=1e-14)
    q = n * (n + 2) * np.sum(acf[1:] ** 2 / (n - np.arange(1, L + 1)))
    assert t["whiteness"]["statistic"] == pytest.approx(q, rel=1e-11)
    assert t["whiteness"]["p_value"] == pytest.approx(scipy.stats.chi2.sf(q, L), rel=1e-10)
    stats, rhos = [], []
    for u in U:
        ruu = sums(u, u)
        rho = sums(e, u) / np.sqrt(ree[0] * ruu[0])
        rhos.append(rho)
        stats.append(n * rho @ scipy.linalg.solve(scipy.linalg.toeplitz(ruu / ruu[0]), rho))
    worst = int(np.argmin([scipy.stats.chi2.sf(s, L + 1) for s in stats]))
    cc = t["cross_correlation"]
    assert worst == 1 and cc["input"] == 1 and not cc["passed"]
    assert cc["statistic"] == pytest.approx(stats[worst], rel=1e-10)
    assert cc["p_value"] == pytest.approx(scipy.stats.chi2.sf(stats[worst], L + 1), rel=1e-8, abs=1e-300)
    assert cc["max_abs_correlation"] == pytest.approx(np.max(np.abs(rhos[worst])), rel=1e-12)
    np.testing.assert_allclose(t["ccf"], rhos[worst], rtol=1e-10, atol=1e-14)
    one = residual_tests_inputs(e, U[0], L)  # a single input: no "input" key
    assert "input" not in one["cross_correlation"]
    assert one["cross_correlation"]["statistic"] == pytest.approx(stats[0], rel=1e-10)


def test_fit_diagnostics_of_the_true_model():
    rng = np.random.default_rng(7)
    m = ArxModel(order=2, a=[1.0, -1.5, 0.7], b=[1.0, 0.5], delay=1, dt=0.1)
    u = rng.standard_normal(8000)
    e = 0.5 * rng.standard_normal(8000)
    y = m.simulate(u) + scipy.signal.lfilter([1.0], m.a, e)
    fit = fit_diagnostics(m, u, y)
    np.testing.assert_allclose(fit.residuals, e[2:], atol=1e-10)
    assert fit.whiteness["passed"] and fit.cross_correlation["passed"]
    assert fit.frequency_data.frequency_hz[-1] == pytest.approx(5.0)
    assert fit.arx_model.to_dict() == m.to_dict()
    d = fit.to_dict()
    json.dumps(d, allow_nan=False)
    assert "residuals" not in d and d["fit_percent"] == pytest.approx(fit.fit_percent)


# --------------------------------------------------------------------------------------------------
# several inputs, operating point, k-step prediction, export
def _miso() -> ArxModel:
    # y(t) = 1.5 y(t-1) - 0.7 y(t-2) + u1(t-1) + 0.5 u1(t-2) - 0.8 u2(t-3) + 0.3 u2(t-4), around (2, -1; 5)
    return ArxModel(order=2, a=[1.0, -1.5, 0.7], b=[[1.0, 0.5], [-0.8, 0.3]], delay=(1, 3), dt=0.1,
                    u_offset=[2.0, -1.0], y_offset=5.0)


def _miso_loop(u: np.ndarray, e: np.ndarray) -> np.ndarray:
    du = u - np.array([2.0, -1.0])
    dy = np.zeros(len(u))
    for t in range(len(u)):
        def past(x: np.ndarray, k: int, t: int = t) -> float:
            return x[t - k] if t >= k else 0.0
        dy[t] = (1.5 * past(dy, 1) - 0.7 * past(dy, 2) + past(du[:, 0], 1) + 0.5 * past(du[:, 0], 2)
                 - 0.8 * past(du[:, 1], 3) + 0.3 * past(du[:, 1], 4) + e[t])
    return dy + 5.0


def test_miso_model_simulates_predicts_and_keeps_offsets():
    rng = np.random.default_rng(11)
    m = _miso()
    u = rng.standard_normal((500, 2)) + [2.0, -1.0]
    e = 0.05 * rng.standard_normal(500)
    y_free = _miso_loop(u, np.zeros(500))
    np.testing.assert_allclose(m.simulate(u), y_free, atol=1e-10)
    y = _miso_loop(u, e)
    assert m.initial_samples == 4
    np.testing.assert_allclose(m.one_step_residuals(u, y), e[4:], atol=1e-12)
    np.testing.assert_allclose(m.predict(u, y)[4:], y[4:] - e[4:], atol=1e-12)
    # simulated from measured initial outputs: the noise-free trajectory continues exactly
    np.testing.assert_allclose(m.simulate(u[200:], y0=y_free[200:204]), y_free[200:], atol=1e-9)
    assert m.n_inputs == 2 and m.delays == (1, 3) and m.nb == 2
    np.testing.assert_allclose(m.dc_gain, [1.5 / 0.2, -0.5 / 0.2])
    assert m.frequency_response([0.0, 1.0]).shape == (2, 2)


def test_k_step_prediction_matches_a_brute_force_recursion():
    rng = np.random.default_rng(12)
    m = _miso()
    u = rng.standard_normal((300, 2)) + [2.0, -1.0]
    y = _miso_loop(u, 0.3 * rng.standard_normal(300))
    dy, du = y - 5.0, u - [2.0, -1.0]
    for k in (1, 2, 5):
        p = m.predict(u, y, k)
        for t in (40, 120, 299):
            # iterate the model from measured outputs up to t - k
            z = dy.copy()
            for s in range(t - k + 1, t + 1):
                z[s] = (1.5 * z[s - 1] - 0.7 * z[s - 2] + du[s - 1, 0] + 0.5 * du[s - 2, 0]
                        - 0.8 * du[s - 3, 1] + 0.3 * du[s - 4, 1])
            assert p[t] == pytest.approx(z[t] + 5.0, abs=1e-10)
    # a long horizon is the simulation (the memory of the measured start decays)
    np.testing.assert_allclose(m.predict(u, y, 150)[200:], m.simulate(u)[200:], atol=1e-6)


def test_export_state_space_scipy_and_dict_round_trip():
    rng = np.random.default_rng(13)
    m = _miso()
    u = rng.standard_normal((400, 2)) + [2.0, -1.0]
    A, B, C, D = m.to_ss()
    _, yss, _ = scipy.signal.dlsim((A, B, C, D, m.dt), u - [2.0, -1.0])
    np.testing.assert_allclose(yss[:, 0] + 5.0, m.simulate(u), atol=1e-9)
    tfs = m.to_scipy()
    ysum = sum(scipy.signal.dlsim(tf, u[:, i] - [2.0, -1.0][i])[1][:, 0] for i, tf in enumerate(tfs))
    np.testing.assert_allclose(ysum + 5.0, m.simulate(u), atol=1e-9)
    back = ArxModel.from_dict(json.loads(json.dumps(m.to_dict())))
    np.testing.assert_allclose(back.simulate(u), m.simulate(u), rtol=1e-15)
    assert back.delays == m.delays and back.y_offset == 5.0
    s = _second_order()
    (_, st), (_, im) = s.step_response(200), s.impulse_response(200)
    assert st[-1] == pytest.approx(s.dc_gain, rel=1e-6) and im[0] == 0.0 and im[1] == 1.0
    np.testing.assert_allclose(np.cumsum(im), st, atol=1e-12)
    _, ys1 = scipy.signal.dlsim(s.to_scipy(), np.ones(200))
    np.testing.assert_allclose(ys1[:, 0], st, atol=1e-10)


def test_frequency_band_matches_monte_carlo_of_the_parameters():
    rng = np.random.default_rng(14)
    m = _second_order(dt=0.1)
    u = rng.standard_normal(4000)
    y = m.simulate(u) + scipy.signal.lfilter([1.0], m.a, 0.5 * rng.standard_normal(4000))
    P = np.diag([1e-4, 1e-4, 4e-4, 4e-4])
    fit = fit_diagnostics(m, u, y, covariance=P)
    f = np.array([0.2, 1.0, 3.0])
    band = fit.frequency_band(f)
    draws = rng.multivariate_normal(np.r_[m.a[1:], m.b], P, 4000)
    mags = np.array([np.abs(ArxModel(order=2, a=np.r_[1.0, d[:2]], b=d[2:], delay=1, dt=0.1)
                            .frequency_response(f)) for d in draws])
    np.testing.assert_allclose(band["magnitude_std"], mags.std(axis=0), rtol=0.1)
    assert set(fit.curves()) >= {"step_response", "impulse_response", "frequency_response"}
    assert "model_magnitude_db_upper" in fit.curves()["frequency_response"]["series"]


def test_frequency_band_of_two_inputs_matches_a_numerical_jacobian():
    # delays 0 and 2: the band's derivatives of B_i start at e^{-jw nk_i}; H_i does not depend on B_j
    m = ArxModel(order=2, a=np.array([1.0, -1.2, 0.5]), b=np.array([[0.8, 0.3], [-0.4, 0.6]]), delay=(0, 2),
                 dt=0.05)
    rng = np.random.default_rng(17)
    u = rng.standard_normal((3000, 2))
    y = m.simulate(u) + 0.1 * rng.standard_normal(3000)
    Araw = rng.standard_normal((6, 6))
    P = 1e-4 * (Araw @ Araw.T + np.eye(6))
    fit = fit_diagnostics(m, u, y, covariance=P)
    f = np.linspace(0.0, 10.0, 41)
    band = fit.frequency_band(f)
    H = m.frequency_response(f)
    theta = np.r_[m.a[1:], m.b.ravel()]

    def response(th):
        return ArxModel(order=2, a=np.r_[1.0, th[:2]], b=th[2:].reshape(2, 2), delay=(0, 2),
                        dt=0.05).frequency_response(f)

    h = 1e-6  # central differences; dH is (parameter, frequency, input)
    dH = np.array([(response(theta + h * d) - response(theta - h * d)) / (2 * h) for d in np.eye(6)])
    g = np.real(np.conj(H)[None] / np.abs(H)[None] * dH)
    ph = np.imag(dH / H[None])
    np.testing.assert_allclose(band["magnitude"], np.abs(H), rtol=1e-13)
    np.testing.assert_allclose(band["phase_rad"], np.unwrap(np.angle(H), axis=0), rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(band["magnitude_std"], np.sqrt(np.einsum("pfi,pq,qfi->fi", g, P, g)),
                               rtol=1e-6)
    np.testing.assert_allclose(band["phase_std_rad"], np.sqrt(np.einsum("pfi,pq,qfi->fi", ph, P, ph)),
                               rtol=1e-6)
    given = fit.frequency_band(f, response=H)  # the response passed in: the same band
    for k in ("magnitude", "magnitude_std", "phase_rad", "phase_std_rad"):
        np.testing.assert_allclose(given[k], band[k], rtol=1e-13, atol=1e-15)


def test_diverging_simulation_gives_no_fit_number():
    rng = np.random.default_rng(15)
    m = ArxModel(order=1, a=[1.0, -1.2], b=[1.0], delay=1)
    u = rng.standard_normal(5000)
    fit = fit_diagnostics(m, u, rng.standard_normal(5000))
    assert np.isnan(fit.fit_percent) and fit.to_dict()["fit_percent"] is None
