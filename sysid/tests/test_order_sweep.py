"""Order sweep (paper 000) against truth: simulated ARX systems with known parameters, numpy lstsq on the
same rows, and Monte-Carlo checks of order selection and standard errors."""

from __future__ import annotations

import importlib
import json
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import scipy.signal
import scipy.stats

import sysid
from sysid.order_sweep import _exact_fits, _regressor, _regressor_gram, required_samples

FLUTTER_DAT = Path(__file__).resolve().parents[3] / "shared" / "data" / "daisy" / "flutter.dat"


# --------------------------------------------------------------------------------------------------
# systems
def poly_from_modes(modes, real_poles=()) -> np.ndarray:
    """``a = [1, a1..an]`` with the given (frequency [cycles/sample], damping) pole pairs (dt = 1)."""
    poles = list(real_poles)
    for f, z in modes:
        wn = 2 * np.pi * f
        p = np.exp(-z * wn + 1j * wn * np.sqrt(1 - z * z))
        poles += [p, np.conj(p)]
    return np.real(np.poly(poles))


FLUTTER_MODES = [(0.05, 0.02), (0.12, 0.05)]  # a lightly damped 2-mode "flutter" system
SYSTEMS = {
    # name: (a, b, delay)
    "order1": (np.array([1.0, -0.8]), np.array([1.5]), 1),
    "order2_fmls": (np.array([1.0, -1.5, 0.7]), np.array([1.0, 0.5]), 1),
    "order3_delay3": (np.real(np.poly([0.9, 0.7 + 0.3j, 0.7 - 0.3j])), np.array([0.4, -0.2, 0.3]), 3),
    "flutter4": (poly_from_modes(FLUTTER_MODES), np.array([0.5, -0.3, 0.2, 0.1]), 1),
    "order5_delay0": (poly_from_modes([(0.08, 0.1), (0.2, 0.03)], [0.5]),
                      np.array([1.0, 0.4, -0.3, 0.2, -0.1]), 0),
    "order6_3modes": (poly_from_modes([(0.04, 0.03), (0.11, 0.02), (0.23, 0.06)]),
                      np.array([0.3, -0.1, 0.25, 0.05, -0.2, 0.1]), 2),
}


def simulate(a, b, delay, u, e=None) -> np.ndarray:
    """``A y = B u(t - delay) + e`` from rest (scipy.signal.lfilter)."""
    y = scipy.signal.lfilter(np.r_[np.zeros(delay), b], a, u)
    if e is not None:
        y = y + scipy.signal.lfilter([1.0], a, e)
    return y


def noisy_record(name: str, N: int, seed: int, snr: float = 10.0):
    """White input, white equation noise scaled so that var(noise-free y) / var(noise part of y) = snr."""
    a, b, d = SYSTEMS[name]
    rng = np.random.default_rng(seed)
    u = rng.standard_normal(N)
    yc = simulate(a, b, d, u)
    yn = scipy.signal.lfilter([1.0], a, rng.standard_normal(N))
    return u, yc + yn * np.sqrt(np.var(yc) / np.var(yn) / snr)


def regressor(y, u, n, delay, t0):
    """Independent construction: row t = [y(t-1), u(t-d), ..., y(t-n), u(t-d-n+1)], t = t0..N-1."""
    rows = []
    for t in range(t0, y.size):
        row = []
        for k in range(1, n + 1):
            row += [y[t - k], u[t - delay - k + 1]]
        rows.append(row)
    return np.array(rows)


def theta_of(m) -> np.ndarray:
    """Interleaved [-a1, b0, -a2, b1, ...] of a model."""
    th = np.empty(2 * m.order)
    th[0::2] = -m.a[1:]
    th[1::2] = m.b
    return th


# --------------------------------------------------------------------------------------------------
# exactness
@pytest.mark.parametrize("name", list(SYSTEMS))
def test_exact_recovers_noise_free_parameters(name):
    a, b, d = SYSTEMS[name]
    n0 = a.size - 1
    rng = np.random.default_rng(7)
    u = rng.standard_normal(2000)
    y = simulate(a, b, d, u)
    r = sysid.order_sweep(u, y, max_order=n0, delay=d, method="exact", detrend="none")
    m = r.models[-1]
    assert m.order == n0 and m.delay == d
    np.testing.assert_allclose(m.a, a, rtol=0, atol=1e-8)
    np.testing.assert_allclose(m.b, b, rtol=0, atol=1e-8)
    assert m.loss < 1e-20
    # beyond the true order the regressor is singular: still solved (minimum norm), still exact
    r2 = sysid.order_sweep(u, y, max_order=n0 + 2, delay=d, method="exact", detrend="none")
    assert set(r2.rank_deficient_orders) == {n0 + 1, n0 + 2}
    np.testing.assert_allclose(r2.models[n0 - 1].a, a, atol=1e-8)
    np.testing.assert_allclose(r2.models[n0 - 1].b, b, atol=1e-8)
    assert np.all(r2.loss[n0 - 1 :] < 1e-20)


@pytest.mark.parametrize("name", ["flutter4", "order6_3modes", "order3_delay3"])
def test_exact_gram_route_recovers_noise_free_parameters(name):
    """The long-record route (Gram matrix from correlation sums with end corrections, Cholesky)."""
    a, b, d = SYSTEMS[name]
    n0 = a.size - 1
    u = np.random.default_rng(8).standard_normal(3000)
    y = simulate(a, b, d, u)
    fits = _exact_fits(y, u, n0, d, solver="gram")
    assert fits.solver == "gram-cholesky"
    th = fits.theta[n0 - 1]
    np.testing.assert_allclose(-th[0::2], a[1:], atol=1e-8)
    np.testing.assert_allclose(th[1::2], b, atol=1e-8)


@pytest.mark.parametrize("delays", [(0,), (1,), (3,), (1, 1), (0, 2), (2, 0, 1)])
def test_qr_regressor_is_the_interleaved_regressor_row_by_row(delays):
    # the QR route copies [Phi y] from one strided window of the interleaved channels; row t must be
    # [y(t-1), u_1(t-d_1), .., u_k(t-d_k), y(t-2), ...] and the last column y(t), built here sample by sample
    rng = np.random.default_rng(len(delays))
    N, n = 60, 4
    y, U = rng.standard_normal(N), rng.standard_normal((len(delays), N))
    t0 = n + max(max(d - 1 for d in delays), 0)
    Z = _regressor(y, U, n, delays, t0)
    ref = []
    for t in range(t0, N):
        row = []
        for k in range(1, n + 1):
            row += [y[t - k], *(U[i, t - d - k + 1] for i, d in enumerate(delays))]
        ref.append(row + [y[t]])
    assert Z.flags.f_contiguous
    np.testing.assert_array_equal(Z, np.array(ref))


@pytest.mark.parametrize("delays", [(0,), (1,), (3,), (1, 1), (0, 2), (2, 0, 1)])
@pytest.mark.parametrize("later_start", [0, 3])
def test_regressor_gram_from_lagged_sums_is_the_regressors_product(delays, later_start):
    # CholeskyQR2's first Gram comes from the channels' lagged sums minus the terms outside the rows;
    # it must be Z^T Z of the regressor itself, whichever row the range starts at
    module = importlib.import_module("sysid.order_sweep")
    rng = np.random.default_rng(7 + len(delays))
    for N, n in ((60, 4), (400, 9), (300, 1)):
        y, U = rng.standard_normal(N), rng.standard_normal((len(delays), N))
        t0 = n + max(max(d - 1 for d in delays), 0) + later_start
        X, s_off = module._channels(y, U, delays, pad_last=True)
        Z = _regressor(y, U, n, delays, t0)
        G = _regressor_gram(X, n, t0 - s_off)
        np.testing.assert_allclose(G, Z.T @ Z, rtol=0, atol=1e-13 * np.abs(Z.T @ Z).max())
        np.testing.assert_array_equal(G, G.T)


@pytest.mark.parametrize("delay", [0, 1, 3])
@pytest.mark.parametrize("solver", ["public", "gram"])
def test_every_order_matches_lstsq_on_the_same_rows(delay, solver):
    a, b, _ = SYSTEMS["flutter4"]
    rng = np.random.default_rng(delay)
    N, n_max = 1500, 7
    u = rng.standard_normal(N)
    y = simulate(a, b, delay, u, 0.3 * rng.standard_normal(N))
    t0 = n_max + max(delay - 1, 0)
    if solver == "public":
        r = sysid.order_sweep(u, y, max_order=n_max, delay=delay, method="exact", detrend="none")
        assert r.sample_range == (t0, N - 1) and r.n_equations == N - t0 and r.solver == "cholesky-qr2"
        thetas, losses = [theta_of(m) for m in r.models], r.loss
    else:
        fits = _exact_fits(y, u, n_max, delay, solver="gram")
        assert fits.solver == "gram-cholesky"
        thetas, losses = fits.theta, fits.loss
    Phi = regressor(y, u, n_max, delay, t0)
    for n in range(1, n_max + 1):
        ref, *_ = np.linalg.lstsq(Phi[:, : 2 * n], y[t0:], rcond=None)
        np.testing.assert_allclose(thetas[n - 1], ref, rtol=0, atol=1e-8 * np.abs(ref).max())
        sse = np.sum((y[t0:] - Phi[:, : 2 * n] @ ref) ** 2)
        assert losses[n - 1] == pytest.approx(sse / (N - t0), rel=1e-8)


# --------------------------------------------------------------------------------------------------
# the exact route's factor: CholeskyQR2, and the Householder QR where the regressor is ill-conditioned
def lagged_regressor(y, U, delays, n, t0):
    """Independent ``Phi_n`` and target, k inputs: row t = [y(t-1), u_1(t-d_1), .., u_k(t-d_k), ..]."""
    t = np.arange(t0, y.size)
    cols = []
    for k in range(1, n + 1):
        cols.append(y[t - k])
        cols += [u[t - d - k + 1] for u, d in zip(U, delays, strict=True)]
    return np.column_stack(cols), y[t0:]


def factor_errors(fits, y, U, delays, n_max):
    """Largest relative difference from numpy's lstsq over the orders: parameters (in units of the columns'
    norms, so a badly scaled record is measured fairly) and losses. The reference solves the problem with
    equilibrated columns (lstsq's SVD is not scale-invariant)."""
    mc = 1 + len(U)
    t0 = n_max + max(max(d - 1 for d in delays), 0)
    Phi, target = lagged_regressor(y, U, delays, n_max, t0)
    e_theta = e_loss = 0.0
    for n in range(1, n_max + 1):
        P = Phi[:, : mc * n]
        s = np.linalg.norm(P, axis=0)
        ref = np.linalg.lstsq(P / s, target, rcond=None)[0] / s
        loss = np.sum((target - P @ ref) ** 2) / target.size
        e_theta = max(e_theta, np.linalg.norm((fits.theta[n - 1] - ref) * s) / np.linalg.norm(ref * s))
        e_loss = max(e_loss, abs(fits.loss[n - 1] - loss) / loss)
    return e_theta, e_loss


def arx_example(N=10_000, seed=0, noise=0.05):
    """The ARX example of the benchmark job: A = 1 - 1.5 q^-1 + 0.7 q^-2, B = q^-1 + 0.5 q^-2, white u."""
    rng = np.random.default_rng(seed)
    u = rng.standard_normal(N)
    e = noise * rng.standard_normal(N)
    return u, scipy.signal.lfilter([0.0, 1.0, 0.5], [1.0, -1.5, 0.7], u) + scipy.signal.lfilter(
        [1.0], [1.0, -1.5, 0.7], e)


def factor_cases():
    u, y = arx_example()
    u2 = np.random.default_rng(99).standard_normal(u.size)
    y2 = y + scipy.signal.lfilter([0.0, 0.0, 0.3, -0.2], [1.0, -0.5], u2)
    u3, y3 = noisy_record("order2_fmls", required_samples(100, 1) + 200, 9)
    return {
        "arx": (y, [u], (1,), 20),
        "badly scaled": (1e-6 * y, [u], (1,), 20),  # u ~ 1, y ~ 1e-6, as recorded (no RMS scaling)
        "two inputs": (y2, [u, u2], (1, 2), 20),
        "max order 100, short record": (y3, [u3], (1,), 100),  # 601 x 201
    }


@pytest.mark.parametrize("case", ["arx", "badly scaled", "two inputs", "max order 100, short record"])
def test_cholesky_qr2_matches_lstsq_as_closely_as_householder(case):
    y, U, delays, n_max = factor_cases()[case]
    y, U = y - y.mean(), [u - u.mean() for u in U]
    fast = _exact_fits(y, np.array(U), n_max, delays, solver="qr")
    householder = _exact_fits(y, np.array(U), n_max, delays, solver="householder")
    assert fast.solver == "cholesky-qr2" and householder.solver == "qr"
    (t_fast, l_fast), (t_hh, l_hh) = (factor_errors(f, y, U, delays, n_max) for f in (fast, householder))
    print(f"{case}: parameters {t_fast:.2e} (householder {t_hh:.2e}), losses {l_fast:.2e} ({l_hh:.2e})")
    assert t_fast <= 5 * max(t_hh, 1e-15) and t_fast < 1e-11
    assert l_fast <= 5 * max(l_hh, 1e-15) and l_fast < 1e-12
    assert not fast.rank_deficient


def test_cholesky_qr2_leaves_the_sweep_and_its_selection_unchanged(monkeypatch):
    module = importlib.import_module("sysid.order_sweep")  # sysid.order_sweep is also the function
    u, y = arx_example()
    for criterion in ("bic", "aic", "ftest"):
        fast = sysid.order_sweep(u, y, max_order=20, criterion=criterion)
        with monkeypatch.context() as m:
            m.setattr(module, "_CHOLQR2_MAX_COND", 0.0)  # every factor by the Householder QR
            slow = sysid.order_sweep(u, y, max_order=20, criterion=criterion)
        assert (fast.solver, slow.solver) == ("cholesky-qr2", "qr")
        assert fast.selected_order == slow.selected_order == 2
        np.testing.assert_allclose(fast.loss, slow.loss, rtol=1e-12)
        for key in ("aic", "bic", "fpe"):
            np.testing.assert_allclose(fast.criteria[key], slow.criteria[key], rtol=1e-12)
        for mf, ms in zip(fast.models, slow.models, strict=True):
            np.testing.assert_allclose(mf.a, ms.a, rtol=0, atol=1e-11)
            np.testing.assert_allclose(mf.b, ms.b, rtol=0, atol=1e-11)
        np.testing.assert_allclose(fast.model.std_errors["b"], slow.model.std_errors["b"], rtol=1e-10)
        assert fast.warnings == slow.warnings



def test_a_failed_second_pass_falls_back_on_a_fresh_regressor(monkeypatch):
    # the TRSM has overwritten Z by then: the Householder QR must factor a rebuilt [Phi y], not Q1
    module = importlib.import_module("sysid.order_sweep")
    u, y = arx_example()
    y, U = y - y.mean(), np.array([u - u.mean()])
    householder = _exact_fits(y, U, 20, (1,), solver="householder")
    calls = []

    class SecondCholeskyFails:
        def __getattr__(self, name):
            return getattr(scipy.linalg.lapack, name)

        def dpotrf(self, a, **kwargs):
            calls.append(a.shape)
            c, info = scipy.linalg.lapack.dpotrf(a, **kwargs)
            return c, (info if len(calls) == 1 else 1)

    monkeypatch.setattr(module, "lapack", SecondCholeskyFails())
    fits = _exact_fits(y, U, 20, (1,), solver="qr")
    assert len(calls) == 2 and fits.solver == "qr"
    for th, th_hh in zip(fits.theta, householder.theta, strict=True):
        np.testing.assert_array_equal(th, th_hh)
    np.testing.assert_array_equal(fits.loss, householder.loss)

def ill_conditioned_cases():
    rng = np.random.default_rng(5)
    # a very smooth input (4th-order Butterworth at 0.01 of Nyquist): near-collinear lagged columns
    ul = scipy.signal.lfilter(*scipy.signal.butter(4, 0.01), rng.standard_normal(10_000))
    yl = scipy.signal.lfilter([0.0, 1.0, 0.5], [1.0, -1.5, 0.7], ul) + 1e-3 * rng.standard_normal(ul.size)
    # white input, almost no noise: y lies within 1e-7 of the regressors' span
    u, y = arx_example(noise=1e-7)
    cases = {"smooth input": (yl, [ul], (1,)), "almost noise-free": (y, [u], (1,))}
    if FLUTTER_DAT.exists():
        data = np.loadtxt(FLUTTER_DAT)
        cases["daisy flutter"] = (data[:, 1], [data[:, 0]], (1,))
    return cases


@pytest.mark.parametrize("case", ["smooth input", "almost noise-free", "daisy flutter"])
def test_ill_conditioned_regressor_falls_back_to_householder(case):
    cases = ill_conditioned_cases()
    if case not in cases:
        pytest.skip("DaISy flutter record not present")
    y, U, delays = cases[case]
    y, U = y - y.mean(), [u - u.mean() for u in U]
    n_max = 20
    t0 = n_max + max(max(d - 1 for d in delays), 0)
    Phi, target = lagged_regressor(y, U, delays, n_max, t0)
    Z = np.column_stack([Phi, target])
    assert np.linalg.cond(Z / np.linalg.norm(Z, axis=0)) > 1e8  # beyond CholeskyQR2's kappa <~ u^-1/2
    fits = _exact_fits(y, np.array(U), n_max, delays, solver="qr")
    householder = _exact_fits(y, np.array(U), n_max, delays, solver="householder")
    assert fits.solver == "qr"
    for th, th_hh in zip(fits.theta, householder.theta, strict=True):
        np.testing.assert_array_equal(th, th_hh)  # the same factor
    np.testing.assert_array_equal(fits.loss, householder.loss)
    t_err, l_err = factor_errors(fits, y, U, delays, n_max)
    print(f"{case}: parameters {t_err:.2e}, losses {l_err:.2e}")
    assert t_err < 1e-4 and l_err < 1e-7


def test_noise_free_record_takes_householder_and_reaches_the_rounding_floor():
    # y lies in the regressors' span from the true order on: [Phi y] is singular, CholeskyQR2 cannot apply
    from sysid.order_sweep import LOSS_ROUNDING_FLOOR

    u, y = arx_example(noise=0.0)  # (no detrend: removing the means leaves an offset no ARX model fits)
    for max_order in (2, 20):
        r = sysid.order_sweep(u, y, max_order=max_order, detrend="none")
        assert r.solver == "qr" and r.selected_order == 2 and r.noise_free
        assert np.all(r.loss[1:] <= LOSS_ROUNDING_FLOOR * np.mean(y**2))
        np.testing.assert_allclose(r.model.a, [1.0, -1.5, 0.7], rtol=0, atol=1e-12)
        np.testing.assert_allclose(r.model.b, [1.0, 0.5], rtol=0, atol=1e-12)


def test_levinson_agrees_with_exact_within_one_percent():
    """N >= 1e4, SNR 10: relative parameter difference below 1 % (true and higher orders at 1e4,
    every order at 1e5, where the taper's different weighting of a misfitting order 1 also fades)."""
    for name, N, first in (("flutter4", 10_000, 4), ("order2_fmls", 10_000, 2), ("flutter4", 100_000, 1)):
        for seed in range(3):
            u, y = noisy_record(name, N, seed)
            lev = sysid.order_sweep(u, y, method="levinson")
            ex = sysid.order_sweep(u, y, method="exact")
            for ml, me in zip(lev.models[first - 1 :], ex.models[first - 1 :], strict=True):
                dev = np.linalg.norm(theta_of(ml) - theta_of(me)) / np.linalg.norm(theta_of(me))
                assert dev < 0.01, (name, N, seed, ml.order, dev)


def test_levinson_recursion_solves_its_block_toeplitz_normal_equations():
    """Eqs 4-9 against a direct solve of the tapered windowed normal equations of every order."""
    from sysid.order_sweep import LEVINSON_TAPER

    u, y = noisy_record("order3_delay3", 4000, 3)
    d = 3
    fits = sysid.order_sweep(u, y, delay=d, max_order=6, method="levinson", detrend="none")
    x = np.vstack([y[d - 1 :], u[: u.size - d + 1]])  # x(s) = [y(s), u(s - d + 1)]
    w = scipy.signal.windows.tukey(x.shape[1], LEVINSON_TAPER)
    xw = x * w
    L = xw.shape[1]

    def corr(i):  # R(i) = sum_s x(s) x(s-i)^T / sum w^2, by plain dot products
        return np.array([[xw[p, i:] @ xw[q, : L - i] for q in range(2)] for p in range(2)]) / np.sum(w**2)

    for n in range(1, 7):
        T = np.block([[corr(j - i) if j >= i else corr(i - j).T for j in range(n)] for i in range(n)])
        V = np.concatenate([corr(k)[0] for k in range(1, n + 1)])
        theta = np.linalg.solve(T, V)
        tol = 1e-9 * np.abs(theta).max()
        np.testing.assert_allclose(theta_of(fits.models[n - 1]), theta, rtol=0, atol=tol)
        # the loss is that theta's mean squared one-step error on the common range t0..N-1
        t0 = 6 + d - 1
        e = fits.models[n - 1].one_step_residuals(u, y)[-(y.size - t0) :]
        assert fits.loss[n - 1] == pytest.approx(np.mean(e**2), rel=1e-9)


def test_levinson_does_not_overfit_a_clean_record():
    """High SNR: the recursion's own loss keeps falling with order; scored on the data it does not."""
    rng = np.random.default_rng(0)
    N = 2000
    u = rng.standard_normal(N)
    y0 = scipy.signal.lfilter([0.0, 1.0, 0.5], [1.0, -1.5, 0.7], u)
    y = y0 + 0.02 * scipy.signal.lfilter([1.0], [1.0, -1.5, 0.7], rng.standard_normal(N))
    for method in ("levinson", "exact"):
        assert sysid.order_sweep(u, y, method=method).selected_order == 2, method


# --------------------------------------------------------------------------------------------------
# order selection and standard errors (Monte Carlo, the acceptance check)
@pytest.mark.parametrize("method", ["levinson", "exact"])
def test_order_selection_in_100_seeded_runs(method):
    """Flutter-like 4th-order system, white equation noise, SNR 10, N = 10 000, orders 1..10.

    Asymptotically AIC picks the true order with probability ~0.80 here (eight 2-parameter steps above
    it); BIC with ~0.9999 and the F-test at alpha = 0.01 with ~0.99.
    """
    a, b, _ = SYSTEMS["flutter4"]
    n0 = 4
    hits = {"bic": 0, "ftest": 0, "aic": 0}
    estimates, std_errors = [], []
    for seed in range(100):
        u, y = noisy_record("flutter4", 10_000, seed)
        r = sysid.order_sweep(u, y, method=method, criterion="bic")
        hits["bic"] += r.selected_order == n0
        # the other rules, from the same criteria arrays (AIC: argmin; F-test: first non-significant step)
        hits["aic"] += int(r.orders[np.argmin(r.criteria["aic"])]) == n0
        p = r.criteria["ftest_p"]
        first_ns = next((int(r.orders[i]) for i in range(len(p) - 1) if p[i] >= r.alpha), int(r.orders[-1]))
        hits["ftest"] += first_ns == n0
        if seed < 5:  # the public criterion option applies the same rules
            for crit in ("aic", "ftest"):
                assert sysid.order_sweep(u, y, method=method, criterion=crit).selected_order == (
                    int(r.orders[np.argmin(r.criteria["aic"])]) if crit == "aic" else first_ns)
        m4 = r.models[n0 - 1]
        estimates.append(theta_of(m4))
        if r.selected_order == n0:
            std_errors.append(np.ravel(np.column_stack([r.model.std_errors["a"], r.model.std_errors["b"]])))
    print(f"{method}: true order picked in 100 runs: {hits}")
    assert hits["bic"] >= 95, hits
    assert hits["ftest"] >= 95, hits
    assert hits["aic"] >= 80, hits
    # unbiased, and the reported standard errors match the Monte-Carlo spread
    est = np.array(estimates)
    se = np.mean(std_errors, axis=0)
    truth = np.ravel(np.column_stack([-a[1:], b]))
    assert np.all(np.abs(est.mean(axis=0) - truth) < 4 * se / np.sqrt(len(est)) + 1e-12)
    ratio = est.std(axis=0) / se
    assert np.all((ratio > 0.75) & (ratio < 1.33)), ratio


def test_selected_model_diagnostics_against_truth():
    u, y = noisy_record("flutter4", 20_000, 11)
    r = sysid.order_sweep(u, y, dt=0.01)
    m = r.model
    assert r.selected_order == 4
    # modes of the true poles (frequency in Hz from dt = 0.01 s)
    (f1, z1), (f2, z2) = FLUTTER_MODES
    freqs = [md.frequency_hz for md in m.modes]
    damp = [md.damping_ratio for md in m.modes]
    damped = [f1 * 100 * np.sqrt(1 - z1**2), f2 * 100 * np.sqrt(1 - z2**2)]
    np.testing.assert_allclose(freqs, damped, rtol=2e-3)
    np.testing.assert_allclose(damp, [z1, z2], rtol=0.1)
    # true model: white residuals, independent of the input
    assert m.whiteness["passed"] and m.cross_correlation["passed"]
    assert m.whiteness["lags"] == 25 and m.residual_acf[0] == 1.0 and m.acf_lags[-1] == 25
    assert m.acf_confidence == pytest.approx(scipy.stats.norm.ppf(0.995) / np.sqrt(m.residuals.size))
    # Ljung-Box statistic by its formula
    n = m.residuals.size
    k = np.arange(1, 26)
    q = n * (n + 2) * np.sum(m.residual_acf[1:26] ** 2 / (n - k))
    assert m.whiteness["statistic"] == pytest.approx(q)
    # arrays for the curves
    N = y.size
    assert m.time.size == m.measured_output.size == m.simulated_output.size == N
    assert m.time[1] == pytest.approx(0.01)
    assert m.residual_time.size == m.residuals.size == N - 4
    np.testing.assert_allclose(m.measured_output, y)  # record units: the operating point is the model's
    # fit: the simulation error is the noise part of y (SNR 10 -> about 100 (1 - 1/sqrt(11)) = 69.8 %)
    fit = 100 * (1 - np.linalg.norm(m.measured_output - m.simulated_output)
                 / np.linalg.norm(m.measured_output - m.measured_output.mean()))
    assert m.fit_percent == pytest.approx(fit)
    assert 60 < m.fit_percent < 75
    # frequency responses: model vs the true system; empirical H1 vs truth where coherent
    fr = m.frequency_data
    assert fr.frequency_hz[0] == 0 and fr.frequency_hz[-1] == pytest.approx(50.0)
    a, b, d = SYSTEMS["flutter4"]
    _, h_true = scipy.signal.freqz(np.r_[np.zeros(d), b], a, worN=2 * np.pi * fr.frequency_hz * 0.01)
    assert np.median(np.abs(fr.model - h_true) / np.abs(h_true)) < 0.02
    good = fr.coherence > 0.9
    assert good.sum() > 10
    assert np.median(np.abs(fr.empirical[good] - h_true[good]) / np.abs(h_true[good])) < 0.1


def test_warnings_name_what_went_wrong():
    u, y = noisy_record("flutter4", 10_000, 12)
    for method in ("levinson", "exact"):
        good = sysid.order_sweep(u, y, method=method)
        assert good.selected_order == 4 and good.warnings == () and good.rank_deficient_orders == ()
    # a sinusoidal input excites two parameters only
    t = np.arange(2000)
    u = np.sin(0.1 * t)
    a, b, d = SYSTEMS["order2_fmls"]
    y = simulate(a, b, d, u)
    ex = sysid.order_sweep(u, y, method="exact")
    assert ex.rank_deficient_orders and ex.rank_deficient_orders[-1] == 10
    assert any("singular regressor" in w for w in ex.warnings)
    lev = sysid.order_sweep(u, y, method="levinson")
    assert any("Use method='exact'" in w for w in lev.warnings)
    assert "Warning:" in lev.summary()
    # criterion still falling at max_order
    u, y = noisy_record("order6_3modes", 5000, 1)
    r = sysid.order_sweep(u, y, max_order=3)
    assert r.selected_order == 3 and any("max_order=3" in w for w in r.warnings)
    assert r.to_dict()["warnings"] == list(r.warnings)


def test_underfit_model_fails_whiteness():
    u, y = noisy_record("flutter4", 10_000, 2)
    r = sysid.order_sweep(u, y, min_order=2, max_order=2)
    assert r.selected_order == 2
    assert not r.model.whiteness["passed"]


def test_noise_free_fit_is_100_percent_and_responses_match():
    a, b, d = SYSTEMS["order2_fmls"]
    u = np.random.default_rng(3).standard_normal(4096)
    y = simulate(a, b, d, u)
    r = sysid.order_sweep(u, y, min_order=2, max_order=2, method="exact", detrend="none")
    assert r.model.fit_percent == pytest.approx(100.0, abs=1e-6)
    fr = r.model.frequency_data
    _, h = scipy.signal.freqz(np.r_[0.0, b], a, worN=2 * np.pi * fr.frequency_hz)
    np.testing.assert_allclose(fr.model, h, rtol=1e-7)
    assert np.median(np.abs(fr.empirical - h) / np.abs(h)) < 0.05


def test_record_scale_does_not_matter():
    """The fit runs in RMS units: scaling u and y scales b and the loss, nothing else."""
    u, y = noisy_record("flutter4", 5000, 6)
    ref = sysid.order_sweep(u, y, method="exact")
    for cu, cy in ((1e-120, 1e-130), (1e100, 1.0), (3.0, 1e-9)):
        for method in ("exact", "levinson"):
            r = sysid.order_sweep(cu * u, cy * y, method=method)
            base = ref if method == "exact" else sysid.order_sweep(u, y, method=method)
            assert r.selected_order == base.selected_order
            np.testing.assert_allclose(r.model.a, base.model.a, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(r.model.b, base.model.b * cy / cu, rtol=1e-9)
            np.testing.assert_allclose(r.loss, base.loss * cy**2, rtol=1e-9)
            se, se0 = r.model.std_errors["b"], base.model.std_errors["b"]
            np.testing.assert_allclose(se, se0 * cy / cu, rtol=1e-9)
            e, e0 = r.model.residuals, base.model.residuals
            np.testing.assert_allclose(e, e0 * cy, rtol=1e-7, atol=1e-9 * cy * np.std(e0))
            fr, fb = r.model.frequency_data, base.model.frequency_data
            np.testing.assert_allclose(fr.model, fb.model * cy / cu, rtol=1e-8)
            np.testing.assert_allclose(fr.empirical, fb.empirical * cy / cu, rtol=1e-8)
            assert r.model.fit_percent == pytest.approx(base.model.fit_percent, rel=1e-9)
            assert r.model.whiteness["p_value"] == pytest.approx(base.model.whiteness["p_value"], rel=1e-6)


def test_detrend_removes_offsets_and_trends():
    u, y = noisy_record("order2_fmls", 10_000, 5)
    ref = sysid.order_sweep(u, y, method="exact", detrend="none")
    t = np.arange(y.size)
    off = sysid.order_sweep(u + 3.0, y + 7.0, method="exact", detrend="mean")
    lin = sysid.order_sweep(u + 3.0 + 1e-4 * t, y - 2.0 + 5e-4 * t, method="exact", detrend="linear")
    for r in (off, lin):
        assert r.selected_order == ref.selected_order == 2
        np.testing.assert_allclose(theta_of(r.models[1]), theta_of(ref.models[1]), atol=5e-3)


# --------------------------------------------------------------------------------------------------
# the result document
def test_result_document_and_summary():
    u, y = noisy_record("flutter4", 5000, 4)
    r = sysid.order_sweep(u, y, dt=0.5, max_order=8, criterion="ftest")
    d = r.to_dict()
    text = json.dumps(d, allow_nan=False)  # JSON-ready: NaN became None
    assert len(text) < 60_000
    for key in ("orders", "loss", "criteria", "selected_order", "criterion", "method", "detrend", "n_samples",
                "dt", "models", "model"):
        assert key in d
    assert d["orders"] == list(range(1, 9)) and d["criterion"] == "ftest" and d["method"] == "exact"
    assert set(d["criteria"]) == {"aic", "fpe", "bic", "ftest_p"}
    assert d["criteria"]["ftest_p"][-1] is None and np.isnan(r.criteria["ftest_p"][-1])
    assert len(d["models"]) == 8 and d["models"][3]["a"][0] == 1.0
    md = d["model"]
    assert md["order"] == r.selected_order
    for key in ("a", "b", "delay", "loss", "dt", "std_errors", "poles", "zeros", "dc_gain", "modes",
                "fit_percent", "acf_confidence", "whiteness", "cross_correlation", "frequency_response"):
        assert key in md
    for key in ("time", "measured_output", "simulated_output", "residual_time", "residuals"):
        assert key not in md

    def longest_list(v):
        if isinstance(v, dict):
            return max((longest_list(x) for x in v.values()), default=0)
        if isinstance(v, list):
            return max([len(v)] + [longest_list(x) for x in v])
        return 0

    assert longest_list(d) < 100  # no per-sample or frequency-grid arrays
    assert isinstance(r.model, sysid.ArxFit)
    assert isinstance(r.model.frequency_data, sysid.FrequencyResponse)
    curves = r.curves()
    assert set(curves) >= {"order_criteria", "simulation", "residuals", "residual_acf", "frequency_response"}
    assert len(curves["simulation"]["x"]) == 5000
    s = r.summary()
    assert "Selected order" in s and "Ljung-Box" in s and f"{r.selected_order}" in s
    with pytest.raises(AttributeError):
        r.selected_order = 3  # type: ignore[misc]


def test_summary_of_a_multi_input_sweep_lists_each_inputs_coefficients():
    """Two inputs: the b rows of each input (b0_i, b1_i) with their standard errors, one DC gain each."""
    rng = np.random.default_rng(3)
    u = rng.standard_normal((3000, 2))
    y = np.zeros(3000)
    for t in range(2, 3000):
        y[t] = 1.2 * y[t - 1] - 0.5 * y[t - 2] + u[t - 1, 0] + 0.5 * u[t - 1, 1]
    y += 0.01 * rng.standard_normal(3000)
    r = sysid.order_sweep(u, y, dt=0.1, max_order=3)
    s = r.summary()
    m = r.model
    for j in range(2):
        for i in range(m.b.shape[1]):
            assert f"b{j}_{i} " in s
    assert f"{m.b[1, 0]:14.6g}{m.std_errors['b'][1][0]:14.4g}" in s
    assert "DC gain: " + ", ".join(f"{g:.6g}" for g in m.dc_gain) in s


# --------------------------------------------------------------------------------------------------
# input errors
GOOD_U = np.random.default_rng(0).standard_normal(500)
GOOD_Y = simulate(*SYSTEMS["order2_fmls"][:2], 1, GOOD_U)


@pytest.mark.parametrize(
    ("u", "y", "kwargs", "match"),
    [
        (GOOD_U, GOOD_Y[:-1], {}, r"y must have as many samples as u \(500\); got 499"),
        (np.r_[GOOD_U[:9], np.nan, GOOD_U[10:]], GOOD_Y, {}, r"u must be finite; got nan at sample 9 \(1 of"),
        (GOOD_U, np.r_[GOOD_Y[:-1], np.inf], {}, "y must be finite; got inf at sample 499"),
        (GOOD_U[:40], GOOD_Y[:40], {}, r"too short: 40 samples.*max_order=10.*needs at least 51 samples"),
        (GOOD_U[:100], GOOD_Y[:100], {"max_order": 20, "delay": 4}, "needs at least 104 samples"),
        (np.full(500, 2.0), GOOD_Y, {}, "u must vary.*every sample at 2"),
        (GOOD_U, np.zeros(500), {}, "y must vary.*every sample at 0"),
        (GOOD_U, GOOD_Y, {"method": "burg"}, "method must be one of 'exact', 'levinson'; got 'burg'"),
        (GOOD_U, GOOD_Y, {"criterion": "mdl"}, "criterion must be one of"),
        (GOOD_U, GOOD_Y, {"detrend": "quadratic"}, "detrend must be one of"),
        (GOOD_U, GOOD_Y, {"alpha": 1.5}, r"alpha must be a number in \(0, 1\); got 1.5"),
        (GOOD_U, GOOD_Y, {"dt": 0.0}, "dt must be a finite number > 0; got 0.0"),
        (GOOD_U, GOOD_Y, {"dt": float("nan")}, "dt must be a finite number > 0; got nan"),
        (GOOD_U, GOOD_Y, {"dt": "0.1"}, "dt must be a finite number > 0; got '0.1'"),
        (GOOD_U, GOOD_Y, {"min_order": 5, "max_order": 3}, r"min_order \(5\) must not exceed max_order"),
        (GOOD_U, GOOD_Y, {"max_order": 101}, r"max_order must be an integer in \[1, 100\]; got 101"),
        (GOOD_U, GOOD_Y, {"min_order": 0}, "min_order must be an integer >= 1; got 0"),
        (GOOD_U, GOOD_Y, {"delay": -1}, "delay must be an integer >= 0; got -1"),
        (GOOD_U, GOOD_Y, {"max_order": 2.5}, "max_order must be an integer"),
        (GOOD_U, GOOD_Y, {"max_order": 6.0}, r"max_order must be an integer in \[1, 100\]; got 6.0"),
        (GOOD_U, GOOD_Y, {"lags": True}, "lags must be an integer >= 1; got True"),
        (GOOD_U, np.vstack([GOOD_Y, GOOD_Y]), {}, r"y must be .*; got shape \(2, 500\)"),
        (GOOD_U * 1e200, GOOD_Y, {}, "channel u has values up to .*rescale the record"),
    ],
)
def test_bad_input_raises_a_clear_value_error(u, y, kwargs, match):
    with pytest.raises(ValueError, match=match):
        sysid.order_sweep(u, y, **kwargs)


def test_required_samples_is_the_threshold():
    need = required_samples(10, 1)
    assert need == 51
    sysid.order_sweep(GOOD_U[:need], GOOD_Y[:need], method="exact")  # exactly enough works
    sysid.order_sweep(GOOD_U[:need], GOOD_Y[:need], method="levinson")
    with pytest.raises(ValueError, match=f"needs at least {need} samples"):
        sysid.order_sweep(GOOD_U[: need - 1], GOOD_Y[: need - 1])


def test_max_order_100_runs():
    u, y = noisy_record("order2_fmls", required_samples(100, 1) + 200, 9)
    for method in ("levinson", "exact"):
        r = sysid.order_sweep(u, y, max_order=100, min_order=95, method=method)
        assert r.orders[0] == 95 and r.orders[-1] == 100 and len(r.models) == 6
        assert np.all(np.isfinite(r.loss))


# --------------------------------------------------------------------------------------------------
# the DaISy flutter record (dt not stated: dt = 1, frequencies in cycles per sample)
@pytest.mark.skipif(not FLUTTER_DAT.exists(), reason="DaISy flutter record not present")
def test_daisy_flutter_record():
    data = np.loadtxt(FLUTTER_DAT)
    u, y = data[:, 0], data[:, 1]
    r = sysid.order_sweep(u, y, method="exact", max_order=20)
    m = r.model
    assert r.solver == "qr"
    assert 1 <= r.selected_order <= 20
    assert np.all(np.diff(r.loss) <= 1e-12 * r.loss[0])  # nested orders on one range: loss never rises
    assert m.modes and all(0 < md.frequency_hz < 0.5 for md in m.modes)
    assert m.fit_percent > 70
    assert any("not white" in w for w in r.warnings)  # ARX's white-noise assumption does not hold here
    lev = sysid.order_sweep(u, y, method="levinson", max_order=20)
    if lev.rank_deficient_orders:  # this record is ill-conditioned enough to break the windowed recursion
        assert lev.selected_order < lev.rank_deficient_orders[0]
        assert any("recursion broke down" in w for w in lev.warnings)
    # the input is highly coloured, the record very smooth: the exact QR reproduces lstsq on it too
    t0 = r.sample_range[0]
    n = r.selected_order
    Phi = regressor(y - y.mean(), u - u.mean(), n, 1, t0)
    ref, *_ = np.linalg.lstsq(Phi, (y - y.mean())[t0:], rcond=None)
    resid_ref = np.sum(((y - y.mean())[t0:] - Phi @ ref) ** 2) / (y.size - t0)
    assert m.loss == pytest.approx(resid_ref, rel=1e-6)


def test_noise_free_record_selects_the_smallest_exact_order():
    # orders at or above the true one fit a noise-free record to rounding; which of them rounds lowest is
    # chance (7 of these 20 seeds picked a higher order before the loss floor), so the criteria see the
    # floor and the smallest exact order wins, with a note saying so
    for seed in range(20):
        rng = np.random.default_rng(seed)
        u = rng.standard_normal(1000)
        y = scipy.signal.lfilter([0.0, 1.0, 0.5], [1.0, -1.5, 0.7], u)
        for criterion in ("bic", "aic", "fpe", "ftest"):
            r = sysid.order_sweep(u, y, max_order=6, method="exact", detrend="none", criterion=criterion)
            assert r.selected_order == 2, (seed, criterion, r.loss)
        assert r.warnings[0].startswith("the record looks noise-free: order 2 fits it to rounding")
        assert not any("not white" in w for w in r.warnings)
    noisy = y + 1e-3 * rng.standard_normal(y.size)
    assert not any("noise-free" in w for w in sysid.order_sweep(u, noisy, max_order=6).warnings)


def test_progress_reports_named_stages_with_rising_fractions():
    rng = np.random.default_rng(4)
    u = rng.standard_normal(1000)
    y = scipy.signal.lfilter([0, 1.0, 0.5], [1, -1.5, 0.7], u) + 0.05 * rng.standard_normal(1000)
    for estimator in ("ls", "fmls"):
        seen: list[tuple[float, str]] = []
        sysid.order_sweep(u, y, max_order=6, estimator=estimator, progress=lambda *a, s=seen: s.append(a))
        fractions = [f for f, _ in seen]
        assert fractions == sorted(fractions) and len(set(fractions)) == len(seen) >= 3
        assert [s.split(" ")[0] for _, s in seen] == ["fitting", "selecting", "diagnostics"]


def test_result_document_values_are_plain_json():
    # arrays become lists of Python numbers (non-finite -> None) whichever path jsonable takes
    from sysid._jsonable import jsonable

    a = np.array([[1.5, np.nan], [np.inf, -2.0]])
    assert jsonable(a) == [[1.5, None], [None, -2.0]]
    assert jsonable(np.arange(3)) == [0, 1, 2] and all(type(v) is int for v in jsonable(np.arange(3)))
    assert jsonable(np.array([True, False])) == [True, False]
    assert jsonable(np.float64("nan")) is None and type(jsonable(np.float64(2.5))) is float
    assert jsonable(np.array([1 + 2j])) == [{"real": 1.0, "imag": 2.0}]
    u, y = noisy_record("order2_fmls", 2000, 5)
    doc = sysid.order_sweep(u, y, max_order=5).to_dict()
    text = json.dumps(doc, allow_nan=False)  # no numpy type, no NaN left
    assert json.loads(text) == doc
    assert doc["criteria"]["ftest_p"][-1] is None and len(doc["models"]) == 5
    assert list(doc)[-2:] == ["models", "model"]
