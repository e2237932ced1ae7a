"""FMLS (paper 001) against truth, against direct MSLS, and its m-sequence closed form against the solve."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.signal

from sysid.baselines_ls import cor_ls, ls_arx, msls, pem_ararx, regressor_matrix
from sysid.fmls import FmlsModel, detect_mseq, fmls, reduce_auxiliary
from sysid.order_sweep import order_sweep
from sysid.signals import prbs

# Paper 001's example: (1 - 1.5 q^-1 + 0.7 q^-2) y = (q^-1 + 0.5 q^-2) u + xi, (1 + 0.5 q^-1) xi = e.
A = np.array([1.0, -1.5, 0.7])
B = np.array([1.0, 0.5])  # delay 1
C = np.array([1.0, 0.5])
THETA = np.array([-1.5, 0.7, 1.0, 0.5])


def paper_record(N: int, seed: int, ratio: float = 0.47, bits: int = 7, warm: int = 300):
    """m-sequence input (random phase), output x + v with std(v) / std(x) = ratio over the record."""
    rng = np.random.default_rng(seed)
    Np = 2**bits - 1
    seq = prbs(bits, periods=(N + warm) // Np + 2).u
    start = int(rng.integers(Np))
    u = seq[start : start + N + warm]
    x = scipy.signal.lfilter(np.r_[0.0, B], A, u)[warm:]
    v = scipy.signal.lfilter([1.0], np.convolve(C, A), rng.standard_normal(N + warm))[warm:]
    v *= ratio * x.std() / v.std()
    return u[warm:].copy(), x + v


def rel_error(model) -> float:
    theta = np.concatenate([model.a[1:], model.b])
    return float(np.linalg.norm(theta - THETA) / np.linalg.norm(THETA))


# ---------------------------------------------------------------------------------------------------
# the paper's accuracy claims


def test_paper_example_n450_fmls_consistent_ls_biased():
    e_fmls, e_ls = [], []
    for seed in range(100):
        u, y = paper_record(450, seed)
        e_fmls.append(rel_error(fmls(u, y, order=2, noise_order=1)))
        e_ls.append(rel_error(ls_arx(u, y, order=2)))
    assert np.median(e_fmls) <= 0.06
    assert np.median(e_ls) > 0.09


def test_paper_example_n4500_fmls_within_2_5_percent():
    errs = [rel_error(fmls(*paper_record(4500, 1000 + s), order=2, noise_order=1)) for s in range(100)]
    assert np.median(errs) <= 0.025


def test_fmls_with_larger_noise_order_is_still_consistent():
    # m = n = 2 (the paper's tables use m = n): over-parameterised whitening filter
    errs = [rel_error(fmls(*paper_record(4500, 2000 + s), order=2, noise_order=2)) for s in range(30)]
    assert np.median(errs) <= 0.025


def test_noise_model_and_white_residuals():
    u, y = paper_record(60000, 7)
    m = fmls(u, y, order=2, noise_order=1)
    # C A v = e with C = 1 + 0.5 q^-1: the fitted AR noise model of A y - B u recovers C
    np.testing.assert_allclose(m.c, C, atol=0.03)
    eps = m.residuals
    assert eps.size == y.size - m.initial_samples
    np.testing.assert_allclose(m.one_step_residuals(u, y), eps, rtol=1e-10, atol=1e-12)
    assert m.loss == pytest.approx(np.mean(eps**2))
    r1 = np.dot(eps[1:], eps[:-1]) / np.dot(eps, eps)
    assert abs(r1) < 0.02  # white
    # ...whereas the plain equation error A y - B u = xi is coloured (AR(1), lag-1 correlation -0.5)
    w = scipy.signal.lfilter(m.a, [1.0], y) - scipy.signal.lfilter(np.r_[0.0, m.b], [1.0], u)
    w = w[2:]
    assert np.dot(w[1:], w[:-1]) / np.dot(w, w) < -0.4
    assert m.modes[0].damping_ratio > 0
    assert m.auxiliary.order == 3
    json.dumps(m.to_dict())


def test_noise_free_data_recovers_the_system_exactly():
    u = np.random.default_rng(3).standard_normal(400)
    y = scipy.signal.lfilter(np.r_[0.0, B], A, u)
    for f in (fmls, msls):
        mod = f(u, y, order=2, noise_order=0)
        np.testing.assert_allclose(mod.a, A, atol=1e-8)
        np.testing.assert_allclose(mod.b, B, atol=1e-8)
    # with a whitening filter on noise-free data E and F share an arbitrary factor: said, not guessed
    with pytest.raises(ValueError, match="singular"):
        fmls(u, y, order=2, noise_order=2)
    mod = ls_arx(u, y, order=2)
    np.testing.assert_allclose(mod.a, A, atol=1e-8)
    np.testing.assert_allclose(mod.b, B, atol=1e-8)
    # COR-LS works on biased correlation estimates (overlap sums): exact only up to end effects
    mod = cor_ls(u, y, order=2)
    np.testing.assert_allclose(np.r_[mod.a, mod.b], np.r_[A, B], atol=3e-3)


def test_cor_ls_is_consistent_under_coloured_noise():
    errs = [rel_error(cor_ls(*paper_record(4500, 3000 + s), order=2)) for s in range(30)]
    assert np.median(errs) <= 0.025


# ---------------------------------------------------------------------------------------------------
# FMLS == direct MSLS; closed form == solve; second stage


@pytest.mark.parametrize(("n", "m", "d"), [(1, 1, 1), (2, 1, 1), (2, 2, 0), (3, 3, 2), (3, 1, 1), (2, 0, 1)])
@pytest.mark.parametrize("input_kind", ["mseq", "gaussian"])
@pytest.mark.parametrize("engine", ["numba", "numpy"])
def test_fmls_equals_direct_msls(n, m, d, input_kind, engine):
    rng = np.random.default_rng(10 * n + m + d)
    N = 1500
    u = prbs(8, periods=7).u[:N] if input_kind == "mseq" else rng.standard_normal(N)
    a = np.poly(0.8 * np.exp(1j * np.linspace(0.3, 1.2, n)).real + 0.05 * np.arange(n))
    b = rng.uniform(0.5, 1.5, n)
    x = scipy.signal.lfilter(np.r_[np.zeros(d), b], a, u)
    y = x + scipy.signal.lfilter([1.0], [1.0, -0.6], 0.3 * rng.standard_normal(N))
    f = fmls(u, y, order=n, noise_order=m, delay=d, engine=engine)
    g = msls(u, y, order=n, noise_order=m, delay=d)
    th_f = np.concatenate([f.a, f.b])
    th_g = np.concatenate([g.a, g.b])
    assert np.linalg.norm(th_f - th_g) <= 1e-6 * np.linalg.norm(th_g)
    al_f = np.concatenate([f.auxiliary.a, f.auxiliary.b])
    al_g = np.concatenate([g.auxiliary.a, g.auxiliary.b])
    assert np.linalg.norm(al_f - al_g) <= 1e-6 * np.linalg.norm(al_g)
    assert f.auxiliary.loss == pytest.approx(g.auxiliary.loss, rel=1e-6)
    assert f.loss == pytest.approx(g.loss, rel=1e-6)
    assert f.n_used == g.n_used
    np.testing.assert_allclose(f.c, g.c, rtol=1e-6, atol=1e-9)
    assert f.estimator == "fmls" and g.estimator == "msls"


@pytest.mark.parametrize("window", ["exact", "correlation"])
@pytest.mark.parametrize("ruu", ["auto", "closed_form", "solve"])
def test_numba_kernel_equals_numpy_reference(window, ruu):
    u, y = paper_record(700, 4)
    k = fmls(u, y, order=2, noise_order=2, window=window, ruu=ruu, engine="numba")
    r = fmls(u, y, order=2, noise_order=2, window=window, ruu=ruu, engine="numpy")
    assert k.ruu_path == r.ruu_path
    for x, z in [
        (k.a, r.a),
        (k.b, r.b),
        (k.c, r.c),
        (k.auxiliary.a, r.auxiliary.a),
        (k.auxiliary.b, r.auxiliary.b),
    ]:
        np.testing.assert_allclose(x, z, rtol=1e-9, atol=1e-12)
    assert k.loss == pytest.approx(r.loss, rel=1e-9)
    assert k.auxiliary.loss == pytest.approx(r.auxiliary.loss, rel=1e-9)
    np.testing.assert_allclose(k.residuals, r.residuals, rtol=1e-9, atol=1e-12)
    if ruu == "closed_form":
        assert k.ruu_closed_form_deviation == pytest.approx(r.ruu_closed_form_deviation, rel=1e-9)


@pytest.mark.parametrize("engine", ["numba", "numpy"])
def test_mseq_closed_form_equals_general_solve(engine):
    bits, n, m = 7, 2, 1
    p = n + m
    Np = 2**bits - 1
    # the regression uses t = p .. N-1: make that exactly 5 whole periods of a periodic m-sequence
    N = p + 5 * Np
    seq = prbs(bits, amplitude=0.8, periods=7).u
    u = seq[40 : 40 + N].copy()
    y = scipy.signal.lfilter(np.r_[0.0, B], A, u) + 0.2 * np.random.default_rng(1).standard_normal(N)
    auto = fmls(u, y, order=n, noise_order=m, engine=engine)
    solve = fmls(u, y, order=n, noise_order=m, ruu="solve", engine=engine)
    assert auto.ruu_path == "mseq_closed_form"
    assert solve.ruu_path == "general_solve"
    assert auto.mseq_period == Np and auto.mseq_amplitude == pytest.approx(0.8)
    assert auto.ruu_closed_form_deviation < 1e-12
    np.testing.assert_allclose(auto.auxiliary.b, solve.auxiliary.b, rtol=1e-10)
    np.testing.assert_allclose(auto.auxiliary.a, solve.auxiliary.a, rtol=1e-10)
    np.testing.assert_allclose(np.r_[auto.a, auto.b], np.r_[solve.a, solve.b], rtol=1e-10)
    # and both equal direct MSLS
    g = msls(u, y, order=n, noise_order=m)
    np.testing.assert_allclose(np.r_[auto.a, auto.b], np.r_[g.a, g.b], rtol=1e-8)


def test_eq12_inverts_the_ideal_mseq_matrix():
    from sysid.fmls import _mseq_eta

    for a, Np, p in [(1.0, 7, 2), (0.3, 127, 6), (2.0, 1023, 4)]:
        ideal = a * a * ((1 + 1 / Np) * np.eye(p) - np.ones((p, p)) / Np)
        eta1, eta2 = _mseq_eta(a, Np, p)
        diag = Np - p + 2  # eq 12's printed matrix: N_p - p + 2 on the diagonal, 1 elsewhere
        printed = Np / (a * a * (Np + 1) * (Np + 1 - p)) * (np.ones((p, p)) + (diag - 1) * np.eye(p))
        np.testing.assert_allclose(eta2 * np.eye(p) + eta1 * np.ones((p, p)), printed, rtol=1e-12)
        np.testing.assert_allclose(printed @ ideal, np.eye(p), atol=1e-12)


def test_closed_form_paths_on_other_inputs():
    u, y = paper_record(450, 0)
    # a 450-sample record is not whole periods: auto falls back to the solve...
    assert fmls(u, y, order=2, noise_order=1).ruu_path == "general_solve"
    # ...while the paper's approximation (forced closed form) reports its deviation and stays close
    forced = fmls(u, y, order=2, noise_order=1, ruu="closed_form")
    assert forced.ruu_path == "mseq_closed_form" and forced.mseq_period == 127
    assert 0 < forced.ruu_closed_form_deviation < 0.1
    assert rel_error(forced) < 0.2
    assert detect_mseq(u) == (1.0, 127)
    g = np.random.default_rng(0).standard_normal(450)
    assert detect_mseq(g) is None
    with pytest.raises(ValueError, match="m-sequence"):
        fmls(g, y, order=2, noise_order=1, ruu="closed_form")
    # chips held 2 samples: not two-valued in R_uu -> solve
    u2 = prbs(7, clock=2, periods=3).u[:500]
    y2 = scipy.signal.lfilter(np.r_[0.0, B], A, u2) + 0.1 * np.random.default_rng(2).standard_normal(500)
    assert fmls(u2, y2, order=2, noise_order=1).ruu_path == "general_solve"


def test_second_stage_recovers_a_b_from_exact_auxiliary_model():
    for c in ([1.0, 0.5], [1.0, -0.3, 0.2], [1.0]):
        E = np.convolve(c, A)
        F = np.convolve(c, B)
        a, b = reduce_auxiliary(E, F, 2)
        np.testing.assert_allclose(a, A, atol=1e-12)
        np.testing.assert_allclose(b, B, atol=1e-12)


def test_second_stage_equals_explicit_g_lstsq():
    from sysid.baselines_ls import _g_matrix

    rng = np.random.default_rng(5)
    for n, p in [(1, 2), (2, 4), (3, 6), (3, 4)]:
        e = np.r_[1.0, rng.standard_normal(p)]
        f = rng.standard_normal(p)
        a, b = reduce_auxiliary(e, f, n)
        G, g = _g_matrix(e, f, n)
        theta = np.linalg.lstsq(G, g, rcond=None)[0]
        np.testing.assert_allclose(np.r_[a[1:], b], theta, rtol=1e-9, atol=1e-12)


def test_correlation_window_close_to_exact_on_long_records():
    u, y = paper_record(20000, 11)
    ex = fmls(u, y, order=2, noise_order=1)
    co = fmls(u, y, order=2, noise_order=1, window="correlation")
    assert co.window == "correlation"
    d = np.linalg.norm(np.r_[ex.a, ex.b] - np.r_[co.a, co.b]) / np.linalg.norm(np.r_[ex.a, ex.b])
    assert 0 < d < 2e-3


def test_regressor_matrix_layout():
    u = np.arange(10.0)
    y = 100 + np.arange(10.0)
    Phi = regressor_matrix(u, y, 2, 2, 1, 2)
    np.testing.assert_array_equal(Phi[0], [-101, -100, 1, 0])
    assert Phi.shape == (8, 4)


def test_model_shape_and_frozen():
    u, y = paper_record(450, 3)
    mod = fmls(u, y, order=2, noise_order=1, dt=0.01)
    assert isinstance(mod, FmlsModel)
    assert mod.order == 2 and mod.delay == 1 and mod.dt == 0.01 and mod.noise_order == 1
    with pytest.raises(AttributeError):
        mod.order = 3  # type: ignore[misc]
    with pytest.raises(ValueError):
        mod.residuals[0] = 1.0
    d = mod.to_dict()
    assert d["estimator"] == "fmls" and d["ruu_path"] == "general_solve"
    assert d["auxiliary"]["order"] == 3 and len(d["c"]) == 2
    light = fmls(u, y, order=2, noise_order=1, residuals=False)
    assert light.residuals.size == 0 and light.loss == pytest.approx(mod.loss, rel=1e-12)
    np.testing.assert_allclose(light.c, mod.c, rtol=1e-12)
    np.testing.assert_allclose(light.a, mod.a)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"order": 0, "noise_order": 1}, "order"),
        ({"order": 2, "noise_order": -1}, "noise_order"),
        ({"order": 2, "noise_order": 1, "delay": -1}, "delay"),
        ({"order": 2, "noise_order": 1, "window": "fft"}, "window"),
        ({"order": 2, "noise_order": 1, "ruu": "x"}, "ruu"),
        ({"order": 8, "noise_order": 8}, "too short"),
    ],
)
def test_bad_arguments(kwargs, match):
    u, y = paper_record(60, 0)
    with pytest.raises(ValueError, match=match):
        fmls(u, y, **kwargs)


@pytest.mark.parametrize("engine", ["numba", "numpy"])
def test_bad_records(engine):
    with pytest.raises(ValueError, match=r"y must have as many samples as u \(10\); got 11"):
        fmls(np.zeros(10), np.zeros(11), order=1, noise_order=1)
    y = np.ones(100)
    y[5] = np.nan
    with pytest.raises(ValueError, match="y must be finite; got nan at sample 5"):
        fmls(np.ones(100), y, order=1, noise_order=1)
    with pytest.raises(ValueError, match="persistently exciting"):
        fmls(
            np.zeros(200),
            np.random.default_rng(0).standard_normal(200),
            order=2,
            noise_order=1,
            engine=engine,
        )
    u = np.random.default_rng(3).standard_normal(400)
    y = scipy.signal.lfilter(np.r_[0.0, B], A, u)
    with pytest.raises(ValueError, match="singular"):
        fmls(u, y, order=2, noise_order=2, engine=engine)


def test_prewhitened_refinement_lowers_the_white_loss_and_keeps_consistency():
    e0, e1 = [], []
    for seed in range(40):
        u, y = paper_record(450, 4000 + seed)
        f0 = fmls(u, y, order=2, noise_order=1)
        f1 = fmls(u, y, order=2, noise_order=1, refine=1)
        f3 = fmls(u, y, order=2, noise_order=1, refine=3)
        assert f1.loss <= f0.loss * (1 + 1e-12) and f3.loss <= f1.loss * (1 + 1e-12)
        assert f1.refine_steps == 1 and f0.refine_steps == 0
        # the reported loss is the mean square of the returned residuals of the returned model
        assert f3.loss == pytest.approx(np.mean(f3.residuals**2), rel=1e-9)
        np.testing.assert_allclose(f3.one_step_residuals(u, y), f3.residuals, rtol=1e-9, atol=1e-12)
        e0.append(rel_error(f0))
        e1.append(rel_error(f1))
    assert np.median(e1) <= 0.06
    assert np.median(e1) <= np.median(e0) * 1.1


def test_required_samples_is_the_shortest_accepted_record():
    from sysid.fmls import required_samples

    for n, m, d in [(2, 1, 1), (3, 2, 0), (1, 0, 3)]:
        need = required_samples(n, m, d)
        u, y = paper_record(need, 1)
        fmls(u, y, order=n, noise_order=m, delay=d)
        with pytest.raises(ValueError, match="too short"):
            fmls(u[:-1], y[:-1], order=n, noise_order=m, delay=d)


def test_fmls_orders_share_one_sample_range():
    from sysid.fmls import fmls_orders

    u, y = paper_record(600, 8)
    models, M, rng = fmls_orders(u, y, max_order=5, noise_order=1, delay=1, refine=0)
    assert [mod.order for mod in models] == [1, 2, 3, 4, 5]
    assert M == 600 - 6 and rng == (6, 599)
    assert all(mod.n_used == M for mod in models)
    # order 2 is FMLS on the record with its first 3 samples dropped (its t0 = 3 -> common t0 = 6)
    ref = fmls(u[3:], y[3:], order=2, noise_order=1)
    np.testing.assert_allclose(models[1].a, ref.a)
    assert models[1].loss == pytest.approx(ref.loss)
    # and that loss is the white residual's mean square over t = 6..599 of the full record
    eps = ref.one_step_residuals(u, y)  # from t = initial_samples = 3
    assert models[1].loss == pytest.approx(np.mean(eps[3:] ** 2), rel=1e-9)


# ---------------------------------------------------------------------------------------------------
# the order sweep under FMLS (sysid.order_sweep, estimator="fmls")


def test_order_sweep_with_fmls_picks_the_paper_order_where_ls_overfits():
    from sysid.order_sweep import order_sweep

    picks_fmls, picks_ls = [], []
    for seed in range(20):
        u, y = paper_record(1000, 7000 + seed)
        r = order_sweep(u, y, max_order=6, estimator="fmls", noise_order=1)
        picks_fmls.append(r.selected_order)
        picks_ls.append(order_sweep(u, y, max_order=6, method="exact").selected_order)
    assert picks_fmls == [2] * 20
    # plain LS needs order 3 to whiten (1 + 0.5 q^-1) A y = (1 + 0.5 q^-1) B u + e: it over-fits
    assert np.median(picks_ls) >= 3
    # the result says which estimator ran, and its losses are white one-step errors
    assert r.estimator == "fmls" and r.noise_order == 1 and r.solver == "fmls"
    d = r.to_dict()
    assert d["estimator"] == "fmls" and d["noise_order"] == 1
    json.dumps(d)
    chosen = r.models[1]
    assert isinstance(chosen, FmlsModel)
    np.testing.assert_allclose(chosen.c, C, atol=0.15)
    assert r.model.whiteness["passed"]
    # every order's loss is over the same equations t = 7..N-1 (max_order 6 + m 1)
    assert r.n_equations == 1000 - 7 and tuple(r.sample_range) == (7, 999)
    assert np.all(np.isfinite(r.model.std_errors["a"])) and np.all(r.model.std_errors["b"] > 0)
    ls = order_sweep(u, y, max_order=6)
    assert ls.estimator == "ls" and ls.noise_order is None


def test_order_sweep_fmls_standard_errors_match_the_monte_carlo_spread():
    # prewhitened-LS (GLS) standard errors of the FMLS estimate, against 100 seeded records of the
    # paper's system: unbiased, and the spread within 0.8-1.3 of the reported error (measured 1.05-1.16
    # at N = 8000, 1.0-1.11 at N = 16 000: the estimated noise model adds a little at finite N)
    from sysid.order_sweep import order_sweep

    est, se = [], []
    for seed in range(100):
        u, y = paper_record(8000, 900 + seed)
        m = order_sweep(u, y, min_order=2, max_order=2, estimator="fmls", noise_order=1).model
        est.append(np.r_[m.a[1:], m.b])
        se.append(np.r_[m.std_errors["a"], m.std_errors["b"]])
    est, se = np.array(est), np.mean(se, axis=0)
    assert np.all(np.abs(est.mean(axis=0) - THETA) < 4 * se / np.sqrt(len(est))), (est.mean(axis=0), THETA)
    ratio = est.std(axis=0) / se
    assert np.all((ratio > 0.8) & (ratio < 1.3)), ratio


def test_order_sweep_fmls_units_and_record_length():
    from sysid.order_sweep import order_sweep, required_samples

    u, y = paper_record(800, 3)
    base = order_sweep(u, y, max_order=4, estimator="fmls", noise_order=1)
    scaled = order_sweep(1e3 * u, 1e-2 * y, max_order=4, estimator="fmls", noise_order=1)
    assert scaled.selected_order == base.selected_order
    m0, m1 = base.models[1], scaled.models[1]
    np.testing.assert_allclose(m1.a, m0.a, rtol=1e-8)
    np.testing.assert_allclose(m1.b, m0.b * 1e-5, rtol=1e-8)
    np.testing.assert_allclose(m1.c, m0.c, rtol=1e-8)
    assert m1.loss == pytest.approx(m0.loss * 1e-4, rel=1e-8)
    need = required_samples(4, 1, noise_order=2)
    assert need == 6 + 4 * 6 + 1
    order_sweep(u[:need], y[:need], max_order=4, estimator="fmls", noise_order=2)
    with pytest.raises(ValueError, match="too short"):
        order_sweep(u[: need - 1], y[: need - 1], max_order=4, estimator="fmls", noise_order=2)
    with pytest.raises(ValueError, match="estimator"):
        order_sweep(u, y, max_order=4, estimator="pem")


def test_fmls_never_builds_a_regressor_matrix():
    import tracemalloc

    u, y = paper_record(200_000, 2)
    fmls(u, y, order=3, noise_order=3)  # compile / warm up outside the measurement

    def peak(f):
        tracemalloc.start()
        f()
        _, pk = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return pk / (8.0 * y.size)  # in units of N float64 values

    # the estimate itself: O(p^2) memory; with the residual vector: a few N-vectors, never N x p
    assert peak(lambda: fmls(u, y, order=3, noise_order=3, residuals=False)) < 0.2
    assert peak(lambda: fmls(u, y, order=3, noise_order=3)) < 4.5
    assert peak(lambda: msls(u, y, order=3, noise_order=3, residuals=False)) > 12  # Phi is N x 12


# ---------------------------------------------------------------------------------------------------
# the white-loss minimiser (refine="pem") against an independent prediction-error fit and LS, on the
# paper's system and on measured records

DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
DAISY_SISO = {  # file -> (input column, output column)
    "flutter": (0, 1), "robot_arm": (0, 1), "dryer": (0, 1), "ballbeam": (0, 1), "exchanger": (1, 2),
    "heating_system": (1, 2),
}


def _daisy(name: str) -> tuple[np.ndarray, np.ndarray]:
    path = DATA / "daisy" / f"{name}.dat"
    if not path.exists():
        pytest.skip(f"{path} not available")
    cols = np.loadtxt(path)
    i, o = DAISY_SISO[name]
    return cols[:, i], cols[:, o]


def _cascaded_tanks() -> tuple[np.ndarray, ...]:
    path = DATA / "benchmarks" / "dataBenchmark.csv"
    if not path.exists():
        pytest.skip(f"{path} not available")
    t = np.genfromtxt(path, delimiter=",", skip_header=1)
    return t[:, 0], t[:, 2], t[:, 1], t[:, 3]  # uEst, yEst, uVal, yVal


def _ls_loss_on_rows(u, y, n, delay, t0):
    Phi = regressor_matrix(u, y, n, n, delay, t0)
    theta = np.linalg.lstsq(Phi, y[t0:], rcond=None)[0]
    return float(np.mean((y[t0:] - Phi @ theta) ** 2))


def test_pem_refinement_equals_an_independent_prediction_error_fit():
    for seed in range(3):
        u, y = paper_record(1000, 500 + seed)
        f = fmls(u, y, order=2, noise_order=1, refine="pem")
        g = pem_ararx(u, y, order=2, noise_order=1, first_row=3)
        # same rows t = 3..N-1, same criterion: the same minimum
        assert f.loss == pytest.approx(g.loss, rel=1e-9)
        np.testing.assert_allclose(np.r_[f.a, f.b, f.c], np.r_[g.a, g.b, g.c], atol=1e-5)
        assert f.loss == pytest.approx(np.mean(f.residuals**2), rel=1e-9)
        assert f.refinement == "pem" and f.start in ("fmls", "ls", "grid")
        # the paper's one-pass estimate is kept, and is no better than the minimum
        assert f.one_pass is not None and f.one_pass.loss >= f.loss
        assert f.least_squares.loss >= f.loss and f.least_squares.estimator == "ls"
        assert rel_error(f) < 0.1
        d = f.to_dict()
        assert d["one_pass"]["loss"] == pytest.approx(f.one_pass.loss) and d["refinement"] == "pem"
        assert len(d["std_errors"]["c"]) == 1 and d["dc_gain_std_error"] > 0
        json.dumps(d)


def test_pem_standard_errors_match_the_monte_carlo_spread():
    est, se = [], []
    for seed in range(60):
        f = fmls(*paper_record(4000, 800 + seed), order=2, noise_order=1, refine="pem", residuals=False)
        est.append(np.r_[f.a[1:], f.b, f.c[1:]])
        se.append(np.r_[f.std_errors["a"], f.std_errors["b"], f.std_errors["c"]])
    ratio = np.std(est, axis=0) / np.mean(se, axis=0)
    assert np.all((ratio > 0.75) & (ratio < 1.3)), ratio


def test_pem_where_the_one_pass_equations_are_singular_starts_from_least_squares():
    # noise-free data with a whitening filter: the one-pass FMLS refuses (E, F share a factor) ...
    u = np.random.default_rng(3).standard_normal(400)
    y = scipy.signal.lfilter(np.r_[0.0, B], A, u)
    with pytest.raises(ValueError, match="singular"):
        fmls(u, y, order=2, noise_order=2)
    # ... the minimiser does not: least squares solves it, and the fit is exact
    f = fmls(u, y, order=2, noise_order=2, refine="pem")
    assert f.one_pass is None and f.start == "ls"
    np.testing.assert_allclose(np.r_[f.a, f.b], np.r_[A, B], atol=1e-8)
    assert f.loss < 1e-20


@pytest.mark.parametrize("name", list(DAISY_SISO))
def test_sweep_white_loss_is_never_above_least_squares_on_daisy(name):
    u, y = _daisy(name)
    r = order_sweep(u, y, max_order=10, estimator="fmls", noise_order=1)  # flutter: no refusal at 8..10
    ud, yd = u - u.mean(), y - y.mean()
    t0 = r.sample_range[0]
    for n, loss, mod in zip(r.orders, r.loss, r.models, strict=True):
        ls = _ls_loss_on_rows(ud, yd, int(n), 1, t0)  # numpy lstsq, C = 1, the sweep's rows
        assert loss <= ls * (1 + 1e-9), (n, loss, ls)
        eps = mod.one_step_residuals(u, y)[t0 - mod.initial_samples :]  # the model holds the offsets
        assert loss == pytest.approx(np.mean(eps**2), rel=1e-6)  # the reported loss is the data's
        assert mod.least_squares.loss == pytest.approx(ls, rel=1e-6)
    if name == "flutter":
        assert any("one-pass normal equations of orders" in w for w in r.warnings)


def test_cascaded_tanks_fmls_model_validates_like_least_squares():
    ue, ye, uv, yv = _cascaded_tanks()
    r = order_sweep(ue, ye, dt=4.0, max_order=10, estimator="fmls", noise_order=1)
    ls = order_sweep(ue, ye, dt=4.0, max_order=10, method="exact")
    m, m_ls = r.models[r.selected_order - 1], ls.models[ls.selected_order - 1]

    def validation_fit(mod):  # simulated on the validation input, estimation offsets put back
        y_sim = scipy.signal.lfilter(np.r_[np.zeros(mod.delay), mod.b], mod.a, uv - ue.mean()) + ye.mean()
        return 100 * (1 - np.linalg.norm(yv - y_sim) / np.linalg.norm(yv - yv.mean()))

    assert validation_fit(m) >= 60.0, (r.selected_order, validation_fit(m))
    assert abs(m.dc_gain - m_ls.dc_gain) <= 0.2 * abs(m_ls.dc_gain), (m.dc_gain, m_ls.dc_gain)
    # against an independent prediction-error fit of the selected order on the same rows
    ud, yd = ue - ue.mean(), ye - ye.mean()
    g = pem_ararx(ud, yd, order=r.selected_order, noise_order=1, first_row=r.sample_range[0])
    assert m.loss <= g.loss * (1 + 1e-9)


def test_sweep_warns_when_fmls_and_least_squares_disagree_in_dc_gain():
    # coloured noise, long record: LS is biased (DC gain 8.06 for a true 7.5), FMLS is not
    u, y = paper_record(20000, 5, ratio=1.0)
    r = order_sweep(u, y, min_order=2, max_order=2, estimator="fmls", noise_order=1)
    m = r.models[0]
    assert abs(m.dc_gain - 7.5) < 3 * m.dc_gain_std_error
    assert any("disagree in DC gain at order 2" in w for w in r.warnings)
    # white equation noise (LS is right too): no such warning
    rng = np.random.default_rng(1)
    u = rng.standard_normal(20000)
    e = 0.3 * rng.standard_normal(u.size)
    y = scipy.signal.lfilter(np.r_[0.0, B], A, u) + scipy.signal.lfilter([1.0], A, e)
    r = order_sweep(u, y, min_order=2, max_order=2, estimator="fmls", noise_order=1)
    assert not any("DC gain" in w for w in r.warnings)


def test_sweep_with_a_five_sample_dead_time_picks_order_2():
    true = np.sort_complex(np.roots(A))
    picks, err, err_ls = [], [], []
    for seed in range(20):
        rng = np.random.default_rng(seed)
        u = np.sign(rng.standard_normal(1000))
        x = scipy.signal.lfilter(np.r_[np.zeros(5), B], A, u)
        v = scipy.signal.lfilter([1.0], np.convolve(A, C), rng.standard_normal(u.size))
        y = x + v * 0.3 * x.std() / v.std()
        r = order_sweep(u, y, max_order=6, delay=5, criterion="ftest", estimator="fmls", noise_order=1)
        ls = order_sweep(u, y, min_order=2, max_order=2, delay=5, method="exact")
        picks.append(r.selected_order)
        err.append(np.abs(np.sort_complex(r.models[1].poles) - true).max())
        err_ls.append(np.abs(np.sort_complex(ls.models[0].poles) - true).max())
    assert picks.count(2) >= 19, picks
    assert np.median(err) < 0.5 * np.median(err_ls), (np.median(err), np.median(err_ls))


def _ls_loss_miso(U, y, n, delays, t0):
    cols = [-y[t0 - i : y.size - i] for i in range(1, n + 1)]
    for u, d in zip(U.T, delays, strict=True):
        cols += [u[t0 - d - j : y.size - d - j] for j in range(n)]
    Phi = np.column_stack(cols)
    return float(np.mean((y[t0:] - Phi @ np.linalg.lstsq(Phi, y[t0:], rcond=None)[0]) ** 2))


def test_two_input_fmls_identifies_the_system_under_coloured_noise():
    B1, B2 = np.array([1.0, 0.5]), np.array([-0.6, 0.3])
    picks, picks_ls = [], []
    for seed in range(5):
        rng = np.random.default_rng(60 + seed)
        N = 4000
        U = rng.standard_normal((N, 2))
        x = scipy.signal.lfilter(np.r_[0.0, B1], A, U[:, 0])
        x += scipy.signal.lfilter(np.r_[0.0, 0.0, B2], A, U[:, 1])
        v = scipy.signal.lfilter([1.0], np.convolve(A, C), rng.standard_normal(N))
        y = x + 0.5 * x.std() / v.std() * v
        r = order_sweep(U, y, max_order=5, delay=[1, 2], estimator="fmls", noise_order=1)
        picks.append(r.selected_order)
        picks_ls.append(order_sweep(U, y, max_order=5, delay=[1, 2]).selected_order)
        m = r.models[1]
        se = m.std_errors
        assert m.b.shape == (2, 2) and se["b"].shape == (2, 2)
        assert np.all(np.abs(m.a[1:] - A[1:]) < 4 * se["a"]), (m.a, se["a"])
        assert np.all(np.abs(m.b - np.vstack([B1, B2])) < 4 * se["b"]), (m.b, se["b"])
        assert abs(m.c[1] - C[1]) < 4 * se["c"][0]
        # the one-pass estimate (both stages for two inputs) is close; the LS bound holds on the rows
        assert np.allclose(m.one_pass.a, A, atol=0.05)
        Ud, yd = U - U.mean(axis=0), y - y.mean()
        for n, loss in zip(r.orders, r.loss, strict=True):
            assert loss <= _ls_loss_miso(Ud, yd, int(n), (1, 2), r.sample_range[0]) * (1 + 1e-9)
    assert picks == [2] * 5 and min(picks_ls) >= 3, (picks, picks_ls)


def test_multi_input_one_pass_equals_the_single_input_fmls_for_one_input():
    from sysid.fmls import _one_pass_from_sqrt, _rows_sqrt

    u, y = paper_record(1500, 3)
    f = fmls(u, y, order=2, noise_order=1)
    S = _rows_sqrt(y, u[None, :], 3, (1,), 3)
    x, aux = _one_pass_from_sqrt(S, 2, 1, y.size - 3, (1,))
    np.testing.assert_allclose(x, np.r_[f.a[1:], f.b, f.c[1:]], rtol=1e-8)
    np.testing.assert_allclose(aux.a, f.auxiliary.a, rtol=1e-8)


def test_cd_player_arm_two_inputs_are_accepted_under_fmls():
    path = DATA / "daisy" / "CD_player_arm.dat"
    if not path.exists():
        pytest.skip(f"{path} not available")
    X = np.loadtxt(path)
    U, y = X[:, :2], X[:, 2]
    r = order_sweep(U, y, max_order=6, estimator="fmls", noise_order=1)
    assert r.model.b.shape == (2, r.selected_order)
    Ud, yd = U - U.mean(axis=0), y - y.mean()
    for n, loss in zip(r.orders, r.loss, strict=True):
        assert loss <= _ls_loss_miso(Ud, yd, int(n), (1, 1), r.sample_range[0]) * (1 + 1e-9)
