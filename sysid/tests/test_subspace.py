"""Closed-loop recursive subspace identification (issue 6, paper 002).

The full 20-trial acceptance run of the two-link arm (three settings, ARM_SETTINGS, about 2 min) is
marked slow (``make test-slow``); ``make test`` runs 3 trials of one cell of each setting.
"""

from __future__ import annotations

import functools
import json
import os

import numpy as np
import pytest

from sysid.subspace import closed_loop_subspace
from sysid.subspace import examples as ex
from sysid.subspace.preprocess import batch_projection, hankel_columns, recursive_projection
from sysid.subspace.realisation import pole_modes, track_modes
from sysid.subspace.trackers import TRACKERS, SubspaceTracker

TABLE2 = ex.PAPER_TABLE2  # MAPE %, w_d1, zeta1, w_d2, zeta2


def _lti_data(seed=0, N=3000, M=6):
    rng = np.random.default_rng(seed)
    n = 4
    A = np.array([[0.9, 0.3, 0, 0], [-0.3, 0.9, 0, 0], [0, 0, 0.6, 0.5], [0, 0, -0.5, 0.6]])
    B = rng.standard_normal((n, 2))
    C = rng.standard_normal((3, n))
    u = rng.standard_normal((N, 2))
    x = np.zeros(n)
    y = np.empty((N, 3))
    for k in range(N):
        y[k] = C @ x
        x = A @ x + B @ u[k]
    return A, B, C, u, y


@pytest.mark.parametrize("lam", [1.0, 0.99])
def test_recursive_projection_matches_batch(lam):
    A, B, C, u, y = _lti_data(N=600)
    M = 6
    U, Y = hankel_columns(u, M), hankel_columns(y, M)
    K0 = 40  # start the recursion from the exact batch solution of the first K0 columns
    R0, G0 = batch_projection(U[:, :K0], Y[:, :K0], lam)
    wts = lam ** np.arange(K0 - 1, -1, -1)
    P0 = np.linalg.inv((U[:, :K0] * wts) @ U[:, :K0].T)
    Z, P, G = recursive_projection(U[:, K0:], Y[:, K0:], lam, P0=P0, G0=G0)
    K = Z.shape[1]
    R_rec = lam**K * R0 + (Z * lam ** np.arange(K - 1, -1, -1)) @ Z.T
    R_b, G_b = batch_projection(U, Y, lam)
    assert np.abs(R_rec - R_b).max() <= 1e-9 * np.abs(R_b).max()
    assert np.abs(G - G_b).max() <= 1e-9 * max(1.0, np.abs(G_b).max())
    wts = lam ** np.arange(U.shape[1] - 1, -1, -1)
    assert np.allclose(P, np.linalg.inv((U * wts) @ U.T), rtol=1e-8, atol=1e-12)
    # the projected output lies in the column space of the extended observability matrix
    Gamma = np.vstack([C @ np.linalg.matrix_power(A, i) for i in range(M)])
    Q = np.linalg.qr(Gamma)[0]
    assert np.linalg.norm(R_b - Q @ Q.T @ R_b @ Q @ Q.T) <= 1e-9 * np.linalg.norm(R_b)


def test_trackers_agree_on_lti_and_recover_eigenvalues():
    A, B, C, u, y = _lti_data(N=3000)
    M = 6
    Z, _, _ = recursive_projection(hankel_columns(u, M), hankel_columns(y, M), 0.99)
    Gamma = np.vstack([C @ np.linalg.matrix_power(A, i) for i in range(M)])
    Q = np.linalg.qr(Gamma)[0]
    bases = {}
    for name in TRACKERS:
        tr = SubspaceTracker(name, Z.shape[0], 4, 0.99)
        for k in range(Z.shape[1]):
            tr.update(Z[:, k])
        W = tr.basis.copy()
        cosines = np.linalg.svd(Q.T @ np.linalg.qr(W)[0], compute_uv=False)
        assert cosines.min() > 1 - 1e-9, name
        Ah = np.linalg.lstsq(W[:-3], W[3:], rcond=None)[0]
        assert np.allclose(np.sort_complex(np.linalg.eigvals(Ah)), np.sort_complex(np.linalg.eigvals(A)),
                           atol=1e-8), name
        bases[name] = W
    # API keeps W orthonormal and FAPI is the same iteration: the bases agree, not just the spans
    assert np.allclose(bases["api"].T @ bases["api"], np.eye(4), atol=1e-10)
    assert np.allclose(bases["api"], bases["fapi"], atol=1e-7)


def _lti_arm(f=20.0, N=4000, seed=0, snr=None):
    dt = 0.01
    _, _, _, C, F, _, _ = ex._arm_system(200, dt)
    A1, B1 = ex._zoh(*ex._arm_continuous(f), dt)
    Acl = A1 - B1 @ F
    rng = np.random.default_rng(seed)
    r = rng.standard_normal((N, 2))
    y = ex._simulate(np.broadcast_to(Acl, (N, 4, 4)), np.broadcast_to(B1, (N, 4, 2)), C, r)
    if snr:
        y = y + rng.standard_normal(y.shape) * y.std(axis=0) / snr
    return dt, r, y, r - y @ F.T, Acl, A1, B1, F


@pytest.mark.parametrize("tracker", ["api", "past", "fapi", "trend"])
def test_realisation_matches_truth_on_lti_closed_loop(tracker):
    dt, r, y, u, Acl, A1, B1, F = _lti_arm()
    res = closed_loop_subspace(r, y, dt=dt, order=4, hankel_rows=20, tracker=tracker, u=u)
    k = len(r) - 1
    assert np.allclose(np.sort_complex(np.linalg.eigvals(res.A[k])), np.sort_complex(np.linalg.eigvals(Acl)),
                       atol=1e-6)
    # similarity-invariant check of B and C: Markov parameters C A^i B
    for i in range(4):
        h_true = np.linalg.matrix_power(Acl, i) @ B1
        h_est = res.C[k] @ np.linalg.matrix_power(res.A[k], i) @ res.B[k]
        assert np.allclose(h_est, h_true, atol=1e-5 * np.abs(h_true).max()), i
    fd, fn, z = pole_modes(np.linalg.eigvals(Acl), dt)
    up = np.linalg.eigvals(Acl).imag > 0
    order = np.argsort(fd[up])
    s = res.settled_index
    assert np.allclose(res.frequency_hz[s:], fd[up][order], rtol=1e-3)
    assert np.allclose(res.frequency_hz[-1], fd[up][order], rtol=1e-7)
    assert res.warnings == ()
    assert np.allclose(res.damping_ratio[s:], z[up][order], rtol=3e-2)
    assert np.allclose(res.damping_ratio[-1], z[up][order], rtol=1e-6)
    assert np.all(res.fit_percent > 99.0)
    assert np.allclose(res.feedback, F, atol=1e-9)
    fo, _, zo = pole_modes(np.linalg.eigvals(A1), dt)
    upo = np.linalg.eigvals(A1).imag > 0
    oo = np.argsort(fo[upo])
    assert np.allclose(res.open_loop["frequency_hz"][-1], fo[upo][oo], rtol=1e-4)
    assert np.allclose(res.open_loop["damping_ratio"][-1], zo[upo][oo], rtol=1e-3)


def test_markov_route_for_b_when_outputs_fewer_than_order():
    dt, r, y, u, Acl, A1, B1, F = _lti_arm()
    y2 = y[:, :2]  # angles only: m = 2 < n = 4
    res = closed_loop_subspace(r, y2, dt=dt, order=4, hankel_rows=20)
    assert res.params["b_route"] == "markov"
    k = len(r) - 1
    C2 = np.eye(4)[:2]
    for i in range(3):
        h_true = C2 @ np.linalg.matrix_power(Acl, i) @ B1
        h_est = res.C[k] @ np.linalg.matrix_power(res.A[k], i) @ res.B[k]
        assert np.allclose(h_est, h_true, atol=1e-4 * np.abs(h_true).max()), i
    assert np.all(res.fit_percent > 99.0)


# Settings of the arm acceptance: the paper's (API, M = 20, beta = 0.98), the trend tracker at the same
# forgetting, and the best trend setting measured (docs/subspace.md): a longer tracker memory (0.9875),
# a shorter projection memory (0.97) and a horizon of 21 samples for the lag after the tracker
ARM_SETTINGS = {
    "api": {"tracker": "api"},
    "trend": {"tracker": "trend"},
    "trend_tuned": {"tracker": "trend", "forgetting": 0.9875, "projection_forgetting": 0.97, "horizon": 21},
}


def _arm_trial(seed, snr, setting="api"):
    rec = ex.two_link_arm(seed, snr=snr)
    kw = {"forgetting": 0.98} | ARM_SETTINGS[setting]
    res = closed_loop_subspace(rec.r, rec.y, dt=rec.dt, order=4, hankel_rows=20, **kw)
    s = len(rec.r) // 20  # after the first 5 % of samples
    assert not np.isnan(res.frequency_hz[s:]).any()
    return rec.modal_mape(res.frequency_hz, res.damping_ratio)


def _arm_errors(snr, trials, setting="api"):
    return np.array([_arm_trial(seed, snr, setting) for seed in range(trials)])


def _check_arm(snr, trials, setting="api"):
    errs = _arm_errors(snr, trials, setting)
    paper = np.array(TABLE2[snr])
    assert np.all(errs <= paper), (snr, errs)  # no single trial worse than the paper
    mean = errs.mean(axis=0)
    # 5x below the paper: met for w_d2 and zeta2 at every SNR (all settings) and for zeta1 at SNR 50/30
    # (API); w_d1 carries the tracking lag (see test_arm_w_d1_five_times_below_paper, docs/subspace.md)
    assert mean[2] <= paper[2] / 5 and mean[3] <= paper[3] / 5, (snr, mean)
    if setting == "trend_tuned":  # 4.7-5.3x below the paper on every figure (5x missed by up to 7 %)
        assert np.all(mean <= paper / 4.5), (snr, mean)
    elif setting == "trend":  # lag removed: w_d1 3.8-4.1x, zeta1 3.9-5.3x below the paper
        assert mean[0] <= paper[0] / 3.5 and mean[1] <= paper[1] / 3.5, (snr, mean)
    else:
        assert mean[1] <= paper[1] / 4, (snr, mean)  # 5x at SNR 50 and 30, 4.3-4.5x noise-free and SNR 100
        assert mean[0] <= paper[0] / 1.5, (snr, mean)
    return mean, errs.max(axis=0)


@pytest.mark.xfail(strict=True, reason="w_d1 MAPE ~1.7 % (paper 2.84 %): tracking lag (~95 samples: 49 of "
                   "the beta = 0.98 window, ~45 of the pipeline, docs/subspace.md); 5x (0.57 %) not reached "
                   "(tracker='trend': 0.74 %; the tuned trend setting 0.58 %, ARM_SETTINGS)")
def test_arm_w_d1_five_times_below_paper():
    errs = _arm_errors(None, 2)
    assert errs[:, 0].mean() <= TABLE2[None][0] / 5


def test_trend_tracker_removes_the_window_lag():
    # on a constant-rate drift the lag of an estimate is (truth - estimate) / (d truth / dk) samples; API's
    # is beta/(1-beta) = 49 plus ~45 of the pipeline (docs/subspace.md), the trend tracker's basis is
    # the one at sample k, so only the pipeline's part remains (~37), and a horizon of h samples takes
    # about h off that
    rec, _ = ex.two_link_arm_ramp()  # force ramped 20 -> 10 N over 10-40 s: a constant drift rate
    dt, r, y, (fd, _) = rec.dt, rec.r, rec.y, rec.true_modes()
    slope = np.gradient(fd[:, 0])
    lags = {}
    for tracker, horizon in (("api", 0), ("trend", 0), ("trend", 20)):
        res = closed_loop_subspace(r, y, dt=dt, order=4, hankel_rows=20, forgetting=0.98, tracker=tracker,
                                   horizon=horizon)
        lags[tracker, horizon] = np.mean((fd[2000:3500, 0] - res.frequency_hz[2000:3500, 0])
                                         / slope[2000:3500])
    assert 85 < lags["api", 0] < 105, lags
    assert lags["trend", 0] < 40, lags
    assert 15 < lags["trend", 0] - lags["trend", 20] < 25, lags


def test_trend_tracker_on_the_arm():
    # noise-free, 2 trials: w_d1 MAPE 1.7 % (API) -> ~0.7 %; w_d2 and zeta2 stay 5x below the paper
    mean = _arm_errors(None, 2, "trend").mean(axis=0)
    paper = np.array(TABLE2[None])
    assert mean[0] <= 0.85 and mean[1] <= paper[1] / 4, mean
    assert mean[2] <= paper[2] / 5 and mean[3] <= paper[3] / 5, mean


@pytest.mark.parametrize(
    ("snr", "setting"), [(None, "api"), (30, "api"), (50, "trend_tuned"), (100, "trend")]
)
def test_two_link_arm_reduced(snr, setting):
    # 3 trials of a cell of each setting: the fast subset of the acceptance table in `make test`
    _check_arm(snr, 3, setting)


@pytest.mark.slow  # every cell, 20 trials: `make test-slow`
@pytest.mark.skipif(bool(os.environ.get("SYSID_QUICK")), reason="full 20-trial acceptance run (SYSID_QUICK)")
@pytest.mark.parametrize("setting", list(ARM_SETTINGS))
@pytest.mark.parametrize("snr", [None, 100, 50, 30])
def test_two_link_arm_acceptance(snr, setting):
    mean, worst = _check_arm(snr, 20, setting)
    print(setting, "SNR", snr, "mean", np.round(mean, 3), "worst trial", np.round(worst, 3))


def test_track_modes_no_swap_no_nyquist_pick():
    dt = 0.01
    N = 300
    s1 = -0.3 + 2j * np.pi * 1.0
    s2 = -0.5 + 2j * np.pi * 2.0
    poles = np.tile(np.exp(np.array([s1, np.conj(s1), s2, np.conj(s2)]) * dt), (N, 1))
    # pair 1 briefly lost: two real eigenvalues, one of them negative (would read as a Nyquist mode)
    poles[100:105, 0] = 0.97
    poles[100:105, 1] = -0.5
    # the arrays come in an arbitrary order each sample
    poles[200:] = poles[200:, ::-1]
    fd, fn, z = track_modes(poles, dt, 2, 10)
    assert np.all(np.isnan(fd[:10]))
    assert np.all(np.isnan(fd[100:105, 0])) and np.allclose(fd[100:105, 1], 2.0)
    ok = np.r_[10:100, 105:N]
    assert np.allclose(fd[ok, 0], 1.0) and np.allclose(fd[ok, 1], 2.0)
    assert np.allclose(z[ok, 0], 0.3 / np.abs(s1))


def test_result_document_is_json_and_small():
    dt, r, y, u, *_ = _lti_arm(N=1500, snr=50)
    res = closed_loop_subspace(r, y, dt=dt, order=4, hankel_rows=10, u=u)
    doc = res.to_dict()
    text = json.dumps(doc, allow_nan=False)
    assert len(text) < 5000
    assert doc["params"]["tracker"] == "api" and len(doc["modes"]) == 2
    assert set(doc["modes"][0]) >= {"mean_frequency_hz", "min_frequency_hz", "max_frequency_hz",
                                    "mean_damping_ratio"}
    assert doc["open_loop"]["modes"][0]["mean_frequency_hz"] > 0
    full = res.to_dict(include_arrays=True)
    json.dumps(full, allow_nan=False)
    assert len(full["frequency_hz"]) == len(r)
    assert res.residuals.shape == y.shape and np.isnan(res.simulated_output[0]).all()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"dt": 0.0}, "dt"),
        ({"order": 0}, "order"),
        ({"order": 4.0}, "order must be an integer"),
        ({"hankel_rows": True}, "hankel_rows must be an integer"),
        ({"forgetting": "0.9"}, "forgetting must be a number"),
        ({"shift": 10}, "shift must be an integer in"),
        ({"hankel_rows": 1}, "hankel_rows"),
        ({"forgetting": 1.5}, "forgetting"),
        ({"tracker": "svd"}, "tracker"),
        ({"hankel_rows": 2, "order": 8}, "hankel_rows"),
        ({"u": np.zeros((10, 2))}, "samples"),
        ({"feedback": np.zeros((3, 3))}, "feedback"),
        ({"b_route": "direct", "order": 6, "hankel_rows": 5}, "outputs >= order"),
        ({"horizon": 10}, "horizon needs tracker='trend'"),
        ({"tracker": "trend", "horizon": -1.0}, "horizon must be"),
        ({"tracker": "trend", "horizon": float("nan")}, "horizon must be"),
    ],
)
def test_bad_input(kwargs, message):
    dt, r, y, *_ = _lti_arm(N=1000)
    args = {"dt": dt, "order": 4, "hankel_rows": 10} | kwargs
    with pytest.raises(ValueError, match=message):
        closed_loop_subspace(r, y, **args)


def test_bad_data():
    dt, r, y, *_ = _lti_arm(N=1000)
    with pytest.raises(ValueError, match="samples"):
        closed_loop_subspace(r, y[:-1], dt=dt, order=4, hankel_rows=10)
    y2 = y.copy()
    y2[17, 2] = np.nan
    with pytest.raises(ValueError, match="sample 17, channel 2"):
        closed_loop_subspace(r, y2, dt=dt, order=4, hankel_rows=10)
    r2 = r.copy()
    r2[:, 1] = 3.0
    with pytest.raises(ValueError, match="constant"):
        closed_loop_subspace(r2, y, dt=dt, order=4, hankel_rows=10)
    with pytest.raises(ValueError, match="too few"):
        closed_loop_subspace(r[:100], y[:100], dt=dt, order=4, hankel_rows=10)


def _followed(err, k, window=50, tol=2.0):
    """Samples after k until every mode's error stays below tol % for `window` samples."""
    ok = np.all(err < tol, axis=1)
    for j in range(k, len(ok) - window):
        if ok[j:j + window].all():
            return j - k
    return len(ok)


def test_spring_mass_noise_free_tracks_the_jumps():
    rec = ex.spring_mass(0)
    res = closed_loop_subspace(rec.r, rec.y, dt=rec.dt, order=4, hankel_rows=10, forgetting=0.85)
    fd, _ = rec.true_modes()
    s = len(rec.r) // 20
    err = 100 * np.abs(res.frequency_hz - fd) / fd
    tracked = np.isfinite(res.frequency_hz[s:])
    assert tracked.mean(axis=0).min() >= 0.95
    assert np.all(np.nanmean(err[s:], axis=0) <= 2.0)
    for tj in ex.SPRING_MASS_JUMPS:
        k = int(np.floor(tj / rec.dt)) + 1  # first sample of the new stiffness
        assert _followed(np.nan_to_num(err, nan=100.0), k) * rec.dt <= 0.05, tj


def test_tv_era_and_sliding_moesp_on_lti():
    from sysid.subspace.baselines import sliding_moesp, tv_era

    rng = np.random.default_rng(3)
    A = np.array([[0.5, 0.4, 0, 0], [-0.4, 0.5, 0, 0], [0, 0, 0.2, 0.5], [0, 0, -0.5, 0.2]])
    B = rng.standard_normal((4, 2))
    C = rng.standard_normal((2, 4))
    ne, N = 150, 120  # lags p = 10 + 20 - 1 = 29 cover the memory (|eig| <= 0.64)
    r = rng.standard_normal((ne, N, 2))
    x = np.zeros((4, ne))
    y = np.empty((ne, N, 2))
    for k in range(N):
        y[:, k] = (C @ x).T
        x = A @ x + B @ r[:, k].T
    true = np.sort_complex(np.linalg.eigvals(A))
    era = tv_era(r, y, dt=0.1, order=4, hankel_rows=10, hankel_cols=20)
    assert np.allclose(np.sort_complex(np.linalg.eigvals(era.A[-1])), true, atol=1e-4)
    fd, _, z = pole_modes(true[true.imag > 0], 0.1)
    assert np.allclose(np.nanmean(era.frequency_hz, axis=0), np.sort(fd), rtol=1e-4)
    mo = sliding_moesp(r[0], y[0], dt=0.1, order=4, hankel_rows=5, window=100, step=10)
    assert np.allclose(np.sort_complex(np.linalg.eigvals(mo.A[-1])), true, atol=1e-8)
    with pytest.raises(ValueError, match="experiments"):
        tv_era(r[:10], y[:10], dt=0.1, order=4, hankel_rows=5, hankel_cols=5)


def test_jump_detection_shortens_the_recovery():
    rec = ex.spring_mass(0)
    fd, _ = rec.true_modes()
    times = {}
    for kappa in (None, 4.0):
        res = closed_loop_subspace(rec.r, rec.y, dt=rec.dt, order=4, hankel_rows=10, forgetting=0.98,
                                   jump_detection=kappa, fast_forgetting=0.85)
        err = np.nan_to_num(100 * np.abs(res.frequency_hz - fd) / fd, nan=100.0)
        starts = [int(np.floor(tj / rec.dt)) + 1 for tj in ex.SPRING_MASS_JUMPS]
        times[kappa] = [_followed(err, k) * rec.dt for k in starts]
    assert max(times[None]) > 0.06  # the long memory alone is slow ...
    assert max(times[4.0]) <= 0.05  # ... and the detected jumps are followed within 0.05 s


def test_shift_invariance_with_a_larger_shift():
    dt, r, y, u, Acl, *_ = _lti_arm()
    res = closed_loop_subspace(r, y, dt=dt, order=4, hankel_rows=20, shift=5)
    assert np.allclose(np.sort_complex(np.linalg.eigvals(res.A[-1])), np.sort_complex(np.linalg.eigvals(Acl)),
                       atol=1e-6)
    with pytest.raises(ValueError, match="shift"):
        closed_loop_subspace(r, y, dt=dt, order=4, hankel_rows=20, shift=20)


# SNR 50 spring-mass: the paper's M = 10 spans 2 ms, 0.6 % of the slow mode's period; the velocity
# directions of the observability matrix scale with M dt w and drown in the noise. M = 60 (12 ms) raises
# them sixfold; forgetting 0.998 (0.1 s memory) averages the noise in the tracked covariance and in the
# 121-dimensional projection. The price: settling takes 0.31 s and each stiffness jump costs ~0.2 s of
# recovery, in which the slow mode is off by 25-45 % or briefly lost (NaN).
SNR50 = {"hankel_rows": 60, "forgetting": 0.998}


@functools.cache
def _spring_snr50(forget_at: tuple[float, ...] | None = None) -> tuple[np.ndarray, np.ndarray]:
    rec = ex.spring_mass(0, snr=50)
    res = closed_loop_subspace(rec.r, rec.y, dt=rec.dt, order=4, forget_at=forget_at, **SNR50)
    fd, _ = rec.true_modes()
    s = len(rec.r) // 20
    err = 100 * np.abs(res.frequency_hz - fd) / fd
    return np.nanmean(err[s:], axis=0), np.isfinite(res.frequency_hz[s:]).mean(axis=0)


def test_spring_mass_snr50():
    mape, tracked = _spring_snr50()
    assert tracked.min() >= 0.8, tracked  # NaN before settling (0.31 s) and in jump transients
    assert mape[1] <= 5.0 and mape[0] <= 12.0, mape


def test_known_change_points_cut_the_straddling_memory():
    # forget_at = the jump times: the slow mode no longer averages old and new stiffness (10.7 -> 7.2 %);
    # this is also the bound of any jump detector with this setting (it cannot know the jumps better)
    plain, _ = _spring_snr50()
    cut, tracked = _spring_snr50(ex.SPRING_MASS_JUMPS)
    assert tracked.min() >= 0.75, tracked
    assert cut[0] <= 0.75 * plain[0] and cut[0] <= 7.5 and cut[1] <= 2.0, (plain, cut)


def test_known_change_points_noise_free():
    rec = ex.spring_mass(0)
    fd, _ = rec.true_modes()
    starts = [int(np.floor(tj / rec.dt)) + 1 for tj in ex.SPRING_MASS_JUMPS]
    out = {}
    for forget_at in (None, ex.SPRING_MASS_JUMPS):
        res = closed_loop_subspace(rec.r, rec.y, dt=rec.dt, order=4, hankel_rows=10, forgetting=0.98,
                                   forget_at=forget_at)
        err = 100 * np.abs(res.frequency_hz - fd) / fd
        out[forget_at is None] = (np.nanmean(err[len(err) // 20:, 0]),
                                  [_followed(np.nan_to_num(err, nan=100.0), k) for k in starts])
        assert res.params["forget_at"] == (None if forget_at is None else list(forget_at))
    (cut_mape, cut_follow), (plain_mape, plain_follow) = out[False], out[True]
    assert cut_mape <= 0.75 * plain_mape, out
    assert all(c < p for c, p in zip(cut_follow, plain_follow, strict=True)), out
    for bad in ([-0.1], [2.0], [np.nan], [[0.1]], ["0.3"], [True], "x"):
        with pytest.raises(ValueError, match="forget_at"):
            closed_loop_subspace(rec.r, rec.y, dt=rec.dt, order=4, hankel_rows=10, forget_at=bad)


def test_forget_at_outside_the_columns_changes_nothing():
    # before the first column's end there is no past to discount; after the last sample no column
    dt, r, y, *_ = _lti_arm(N=1000, snr=50)
    plain = closed_loop_subspace(r, y, dt=dt, order=4, hankel_rows=10)
    for edge in ([0.0, 9 * dt], [(1000 - 0.5) * dt], []):
        res = closed_loop_subspace(r, y, dt=dt, order=4, hankel_rows=10, forget_at=edge)
        np.testing.assert_array_equal(res.A, plain.A)
        assert res.params["forget_at"] == edge


@pytest.mark.xfail(strict=True, reason="slow mode ~10 % MAPE at SNR 50 (5 % not reached): jump transients "
                   "under the 0.1 s memory dominate")
def test_spring_mass_snr50_five_percent():
    mape, _ = _spring_snr50()
    assert mape.max() <= 5.0


@pytest.mark.parametrize("tracker", ["api", "trend"])
def test_long_record_stays_accurate(tracker):
    # 1e5 samples with noise: the recursions stay symmetric and bounded, the last estimates are as good
    # as the early ones
    dt, r, y, *_, Acl, _, _, _ = _lti_arm(N=100_000, snr=50)
    res = closed_loop_subspace(r, y, dt=dt, order=4, hankel_rows=10, tracker=tracker)
    p = np.linalg.eigvals(Acl)
    fd, _, _ = pole_modes(p[p.imag > 0], dt)
    true = np.sort(fd)
    err = np.abs(res.frequency_hz - true) / true
    s = res.settled_index
    early, late = np.mean(err[s:s + 10_000], axis=0), np.mean(err[-10_000:], axis=0)
    assert np.all(np.isfinite(res.A[s:])) and not np.isnan(res.frequency_hz[s:]).any()
    assert np.all(late < 0.01) and np.all(late < 2 * early + 1e-3), (early, late)


@pytest.mark.parametrize("tracker", ["api", "trend"])
def test_chunked_loop_is_one_run_and_reports_progress(monkeypatch, tracker):
    # the per-sample loop runs in chunks (progress between them); the state carried from chunk to chunk
    # makes the result identical to one uninterrupted run, jump detection and a forget_at included
    import sysid.subspace as subspace

    dt, r, y, *_ = _lti_arm(N=3000, snr=50)
    kwargs = {"dt": dt, "order": 4, "hankel_rows": 10, "tracker": tracker, "forget_at": [12.3],
              "jump_detection": 3.0}
    whole = closed_loop_subspace(r, y, **kwargs)
    monkeypatch.setattr(subspace, "PROGRESS_CHUNK", 7)  # 20 chunks of 150 samples
    seen: list[float] = []
    chunked = closed_loop_subspace(r, y, progress=seen.append, **kwargs)
    for name in ("A", "B", "C", "frequency_hz", "damping_ratio", "simulated_output"):
        np.testing.assert_array_equal(getattr(chunked, name), getattr(whole, name), err_msg=name)
    assert len(seen) == 20 and seen[-1] == 1.0 and np.all(np.diff(seen) > 0)


def test_returned_realisation_runs_with_its_basis_changes():
    # what a user downloads (A, B, C, basis_change, physical units) simulates the drifting arm: a plain
    # numpy loop from a zero state at the settled sample follows the clean output once the start-up
    # transient has died out, as closely as the library's own validation simulation (fit_percent)
    rec = ex.two_link_arm(0, snr=50, n_samples=6000)
    res = closed_loop_subspace(rec.r, rec.y, dt=rec.dt, order=4, hankel_rows=10)
    assert res.basis_change.shape == res.A.shape and np.array_equal(res.basis_change[0], np.eye(4))
    x = np.zeros(4)
    out = np.zeros_like(rec.y)
    for t in range(res.settled_index, len(rec.r)):
        out[t] = res.C[t] @ x
        x = res.A[t] @ x + res.B[t] @ rec.r[t]
        if t + 1 < len(rec.r):
            x = res.basis_change[t + 1] @ x
    tail = slice(res.settled_index + 500, None)
    clean = rec.y_clean[tail] - rec.y_clean[tail].mean(axis=0)
    fit = 100 * (1 - np.linalg.norm(clean - (out[tail] - out[tail].mean(axis=0)), axis=0)
                 / np.linalg.norm(clean, axis=0))
    assert np.all(fit > 85.0) and np.all(fit > res.fit_percent - 5.0), (fit, res.fit_percent)
    assert "basis_change" in res.to_dict(include_arrays=True)


def test_warnings_say_what_makes_the_estimates_doubtful():
    # the paper's spring-mass window: 2 ms of a 2-3 Hz mode (fine noise-free, but the free-run validation
    # diverges where A(k) leaves the unit circle); at SNR 50 the modes are lost
    rec = ex.spring_mass(0)
    res = closed_loop_subspace(rec.r, rec.y, dt=rec.dt, order=4, hankel_rows=10, forgetting=0.85)
    text = " | ".join(res.warnings)
    assert "spans 0.53 % of the slowest mode's period (2.67 Hz)" in text and "outside the unit circle" in text
    assert res.to_dict()["warnings"] == list(res.warnings)
    rec = ex.spring_mass(0, snr=50)
    res = closed_loop_subspace(rec.r, rec.y, dt=rec.dt, order=4, hankel_rows=10, forgetting=0.98)
    assert any(w.startswith("mode 1 has no estimate on 75 %") for w in res.warnings), res.warnings
    # the fit rules alone (no unstable samples), a diverged (non-finite) fit included
    from sysid.subspace import _diagnose

    mode = {"mode": 1, "mean_frequency_hz": 1.0, "tracked_fraction": 1.0}
    assert _diagnose([mode], np.array([90.0, 80.0]), 0, 100, 10, 0.01, 10, 1000) == ()
    (note,) = _diagnose([mode], np.array([90.0, 30.0]), 0, 100, 10, 0.01, 10, 1000)
    assert note.startswith("the identified model reproduces outputs [1] poorly"), note
    (note,) = _diagnose([mode], np.array([-np.inf, np.nan]), 5, 100, 10, 0.01, 10, 1000)
    assert "on 5 samples of the validation run (5.0 %)" in note and "outputs [0, 1]" in note, note
    # a record too short for the memory: settling eats most of it
    dt, r, y, *_ = _lti_arm(N=1200)
    res = closed_loop_subspace(r, y, dt=dt, order=4, hankel_rows=10, forgetting=0.995)
    assert any("settling takes" in w for w in res.warnings), res.warnings


# ---- mode="batch": one time-invariant estimate (sysid.subspace.batch) ----

@pytest.mark.parametrize("weighting", ["cva", "n4sid"])
def test_batch_mode_recovers_the_lti_closed_loop(weighting):
    dt, r, y, u, Acl, A1, B1, F = _lti_arm(N=4000, snr=None)
    res = closed_loop_subspace(r, y[:, :2], dt=dt, order=4, hankel_rows=10, mode="batch", weighting=weighting,
                               validation_start=3000 * dt)
    assert res.A.shape == (4, 4) and res.params["mode"] == "batch" and res.estimation_stop == 3000
    # noise-free, so exact up to rounding; CVA's inverse square roots of the nearly singular noise-free
    # covariances amplify it to ~2e-6 on some BLAS kernels (1e-5 still rules out any modelling error)
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(res.A)),
                               np.sort_complex(np.linalg.eigvals(Acl)), atol=1e-5)
    C2 = np.eye(4)[:2]
    for i in range(4):  # Markov parameters: similarity-invariant check of B and C
        h_true = C2 @ np.linalg.matrix_power(Acl, i) @ B1
        h_est = res.C @ np.linalg.matrix_power(res.A, i) @ res.B
        np.testing.assert_allclose(h_est, h_true, atol=1e-3 * np.abs(h_true).max())
    assert np.all(res.fit_percent > 99.9) and not res.dropped_modes
    fd, _, z = pole_modes(np.linalg.eigvals(Acl), dt)
    up = np.linalg.eigvals(Acl).imag > 0
    got = sorted((m["mean_frequency_hz"], m["mean_damping_ratio"]) for m in res.modes)
    # the slow pair sits 0.006 inside the unit circle: a 2e-6 eigenvalue error is 3e-4 of its damping
    np.testing.assert_allclose(got, sorted(zip(fd[up], z[up], strict=True)), rtol=1e-3)
    assert all(m["supported"] for m in res.modes) and sum(m["share"] for m in res.modes) > 0.5
    json.dumps(res.to_dict(include_arrays=True), allow_nan=False)


def test_batch_mode_check_drops_a_mode_the_data_do_not_support():
    # a 4-state closed loop at SNR 30 fitted with order 6: the third pair is noise; it moves with the
    # Hankel rows (or carries no output) and is dropped, the refitted order-4 model keeps the true modes
    dt, r, y, u, Acl, *_ = _lti_arm(N=6000, snr=30)
    full = closed_loop_subspace(r, y, dt=dt, order=6, hankel_rows=10, mode="batch", mode_check=False,
                                validation_start=4000 * dt)
    res = closed_loop_subspace(r, y, dt=dt, order=6, hankel_rows=10, mode="batch", validation_start=4000 * dt)
    assert len(full.modes) == 3 and not full.dropped_modes
    assert len(res.modes) == 2 and len(res.dropped_modes) == 1 and res.A.shape == (4, 4)
    assert res.dropped_modes[0]["reason"] and any("dropped 1 mode" in w for w in res.warnings)
    fd, _, _ = pole_modes(np.linalg.eigvals(Acl), dt)
    true = np.sort(fd[np.linalg.eigvals(Acl).imag > 0])
    np.testing.assert_allclose(sorted(m["mean_frequency_hz"] for m in res.modes), true, rtol=5e-3)
    assert np.all(res.fit_percent >= full.fit_percent - 0.5) and np.all(res.fit_percent > 90)


def test_batch_mode_bad_input():
    dt, r, y, *_ = _lti_arm(N=1000)
    for kwargs, message in (({"mode": "bulk"}, "mode"), ({"mode": "batch", "weighting": "pca"}, "weighting"),
                            ({"mode": "batch", "validation_start": 100 * dt}, "estimation samples"),
                            ({"mode": "batch", "validation_start": 995 * dt}, "validation needs")):
        with pytest.raises(ValueError, match=message):
            closed_loop_subspace(r, y, dt=dt, order=4, hankel_rows=10, **kwargs)


def _robot_arm():
    path = os.path.join(os.path.dirname(__file__), "..", "..", "..", "shared", "data", "daisy",
                        "robot_arm.dat")
    if not os.path.exists(path):
        pytest.skip("DaISy robot_arm not available")
    return np.loadtxt(path)


# the batch peers on the same splits, 20 block rows (OPENBLAS_NUM_THREADS=1 <venv with sippy-unipi and
# nfoursid>/bin/python bench/subspace_peers.py --peers): validation fit %, (damped Hz, damping) per mode
ROBOT_ARM_PEERS = {
    "sippy_N4SID": (94.7, [(0.05813, 0.00637), (0.1268, 0.0044), (0.4538, 0.0348)]),
    "sippy_MOESP": (87.2, [(0.05786, 0.0100), (0.1269, 0.00502), (0.4427, 0.0642)]),
    "sippy_CVA": (90.0, [(0.05793, 0.0179), (0.1268, 0.0046), (0.4363, 0.0594)]),
    "nfoursid": (94.8, [(0.05812, 0.00651), (0.1268, 0.00445), (0.4538, 0.0348)]),
}
CD_PLAYER_PEERS = {"sippy_N4SID": (67.3, 77.7), "nfoursid": (66.3, 78.4)}  # MOESP and CVA diverge


def _peer_spread(mode: int, what: int) -> tuple[float, float]:
    values = [modes[mode][what] for _, modes in ROBOT_ARM_PEERS.values()]
    return min(values), max(values)


def test_batch_mode_on_robot_arm_meets_the_batch_peers():
    # DaISy robot_arm, estimation 0:600, validation 600:1024, order 6, 20 block rows, the defaults (CVA,
    # mode check, feedthrough): 96.3 % (92.6 % without the direct term), above every peer; the
    # recursive tracker's final realisation (forgetting 1) 82.9 %
    ra = _robot_arm()
    res = closed_loop_subspace(ra[:, 0], ra[:, 1], dt=1.0, order=6, hankel_rows=20, mode="batch",
                               validation_start=600.0)
    assert res.fit_percent[0] >= max(fit for fit, _ in ROBOT_ARM_PEERS.values()) + 1, res.fit_percent
    assert res.D.shape == (1, 1) and abs(res.D[0, 0]) > 0  # torque -> acceleration: a direct term
    got = sorted((m["mean_frequency_hz"], m["mean_damping_ratio"]) for m in res.modes)
    assert len(got) == 2  # the peers' third mode (0.44-0.45 Hz) comes out as two real poles here
    for k in (0, 1):  # frequencies within the peers' spread, widened by 0.2 %
        lo, hi = _peer_spread(k, 0)
        assert 0.998 * lo <= got[k][0] <= 1.002 * hi, (k, got)
    lo, hi = _peer_spread(1, 1)
    assert lo <= got[1][1] <= hi, got  # mode 2's damping 0.0047 in 0.0044-0.0050


@pytest.mark.xfail(strict=True, reason="robot_arm mode 1's damping 0.0028 (refine without feedthrough "
                   "0.0057) against the peers' 0.0064-0.018: the data do not pin it down (0.0012-0.0057 on "
                   "segments, validation fit within 0.4 points over 0.002-0.010; docs/subspace.md)")
def test_robot_arm_mode1_damping_within_the_peers_spread():
    ra = _robot_arm()
    res = closed_loop_subspace(ra[:, 0], ra[:, 1], dt=1.0, order=6, hankel_rows=20, mode="batch",
                               validation_start=600.0)
    z1 = min(res.modes, key=lambda m: m["mean_frequency_hz"])["mean_damping_ratio"]
    lo, hi = _peer_spread(0, 1)
    assert lo <= z1 <= hi, z1


def test_batch_feedthrough_on_the_cd_player_arm_beats_n4sid():
    # DaISy CD player arm (2 x 2), estimation 0:1024, validation 1024:2048, n = 4, M = 20: 69.5 / 78.6 %
    # with the direct term (default), 64.3 / 74.3 % without; refine=True 72.4 / 83.3 %
    path = os.path.join(os.path.dirname(__file__), "..", "..", "..", "shared", "data", "daisy",
                        "CD_player_arm.dat")
    if not os.path.exists(path):
        pytest.skip("DaISy CD_player_arm not available")
    cd = np.loadtxt(path)
    kw = {"dt": 1.0, "order": 4, "hankel_rows": 20, "mode": "batch", "validation_start": 1024.0}
    res = closed_loop_subspace(cd[:, :2], cd[:, 2:], **kw)
    best = np.max([fits for fits in CD_PLAYER_PEERS.values()], axis=0)
    assert np.all(res.fit_percent >= best), (res.fit_percent, best)
    assert res.D.shape == (2, 2) and np.abs(res.D).max() > 0.1 * np.abs(res.C @ res.B).max()
    plain = closed_loop_subspace(cd[:, :2], cd[:, 2:], feedthrough=False, **kw)
    assert np.all(plain.D == 0) and np.all(plain.fit_percent < best), plain.fit_percent
    refined = closed_loop_subspace(cd[:, :2], cd[:, 2:], refine=True, **kw)
    assert np.all(refined.fit_percent >= res.fit_percent + 2), refined.fit_percent


def test_batch_refinement_lowers_the_output_error_on_robot_arm():
    # output-error refinement of the poles and C (held-out acceptance), without the direct term: robot_arm
    # validation fit 92.6 -> 96.5 % (SIPPY N4SID 94.7, nfoursid 94.8), mode-1 damping 0.0028 -> 0.0057
    # (peers 0.0064-0.018). With the direct term (default) the refinement is refused there (the held-out
    # error does not fall; 96.3 % either way)
    ra = _robot_arm()
    kw = {"dt": 1.0, "order": 6, "hankel_rows": 20, "mode": "batch", "validation_start": 600.0,
          "feedthrough": False}
    plain = closed_loop_subspace(ra[:, 0], ra[:, 1], **kw)
    res = closed_loop_subspace(ra[:, 0], ra[:, 1], refine=True, **kw)
    loss = res.info["output_error_loss"]
    assert plain.info["output_error_loss"] is None and loss["refined"] < loss["subspace"]
    assert res.fit_percent[0] >= 95.0 and res.fit_percent[0] > plain.fit_percent[0] + 2, res.fit_percent
    assert np.all(np.abs(np.linalg.eigvals(res.A)) < 1)
    z = sorted((m["mean_frequency_hz"], m["mean_damping_ratio"]) for m in res.modes)
    assert z[0][0] == pytest.approx(0.0582, abs=5e-4) and 0.004 < z[0][1] < 0.008


# ---- forgetting="auto": a stationarity test chooses the batch estimate or the tracker ----

def test_forgetting_auto_picks_the_batch_estimate_on_robot_arm():
    # the estimation part (600 samples) in two windows of 300: modes within 0.2 % of the whole part's
    ra = _robot_arm()
    kw = {"dt": 1.0, "order": 6, "hankel_rows": 20, "validation_start": 600.0}
    res = closed_loop_subspace(ra[:, 0], ra[:, 1], forgetting="auto", **kw)
    batch = closed_loop_subspace(ra[:, 0], ra[:, 1], mode="batch", **kw)
    st = res.info["stationarity"]
    assert st["stationary"] is True and st["choice"] == "batch" and st["windows"] == 2
    assert st["max_move"] < 0.01 and len(st["modes"]) == 2
    # the halves pin the frequencies to 0.02 % but mode 1's damping only to a factor ~3 (0.0033 / 0.0012)
    m1 = min(st["modes"], key=lambda md: md["frequency_hz"])
    assert np.ptp(m1["window_frequency_hz"]) < 1e-3 * m1["frequency_hz"]
    assert max(m1["window_damping_ratio"]) > 2 * min(m1["window_damping_ratio"])
    assert res.params["mode"] == "batch" and res.params["forgetting"] == "auto"
    np.testing.assert_allclose(res.A, batch.A)
    np.testing.assert_allclose(res.fit_percent, batch.fit_percent)
    assert res.fit_percent[0] >= 90.0
    json.dumps(res.to_dict(), allow_nan=False)


def test_forgetting_auto_tracks_the_time_varying_arm():
    # the paper's arm (w_d1 0.72 -> 0.90 -> 0.42 -> 0.90 Hz): its quarters' first mode lies 30 % from the
    # whole record's; the tracker runs with AUTO_FORGETTING and meets the paper's Table 2 at SNR 30
    from sysid.subspace import AUTO_FORGETTING

    rec = ex.two_link_arm(0, snr=30)
    res = closed_loop_subspace(rec.r, rec.y, dt=rec.dt, order=4, hankel_rows=20, forgetting="auto")
    st = res.info["stationarity"]
    assert st["stationary"] is False and st["choice"] == "recursive" and st["windows"] == 4
    assert st["max_move"] > 0.15 and st["forgetting"] == AUTO_FORGETTING == 0.98
    assert res.params["forgetting"] == 0.98 and res.params["forgetting_choice"] == "auto"
    assert res.A.ndim == 3
    errs = rec.modal_mape(res.frequency_hz, res.damping_ratio)
    assert np.all(errs <= np.array(TABLE2[30])), errs


def test_forgetting_auto_on_the_spring_mass_is_recursive():
    rec = ex.spring_mass(0, snr=50)
    st = closed_loop_subspace(rec.r, rec.y, dt=rec.dt, order=4, hankel_rows=60,
                              forgetting="auto").info["stationarity"]
    assert st["stationary"] is False and st["max_move"] > 0.1, st


def test_forgetting_auto_lti_and_short_records():
    dt, r, y, _, Acl, _, _, _ = _lti_arm(N=4000, snr=30)
    res = closed_loop_subspace(r, y[:, :2], dt=dt, order=4, hankel_rows=10, forgetting="auto")
    assert res.info["stationarity"]["stationary"] is True and res.info["stationarity"]["max_move"] < 0.01
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(res.A)),
                               np.sort_complex(np.linalg.eigvals(Acl)), atol=2e-3)
    # too short for two windows of twice a batch estimate's samples (2 x 100): batch, and said so
    res = closed_loop_subspace(r[:300], y[:300, :2], dt=dt, order=4, hankel_rows=10, forgetting="auto")
    assert res.info["stationarity"]["stationary"] is None and res.A.ndim == 2
    assert any("too short to cut into two windows" in w for w in res.warnings)
    with pytest.raises(ValueError, match="forgetting must be a number"):
        closed_loop_subspace(r, y, dt=dt, order=4, hankel_rows=10, forgetting="fast")
